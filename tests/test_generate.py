"""Dataset generation (dtlib.data.generate): determinism, resumability, attempts log, bad input.

A fake expert (a pure function of the seed, failing one attempt in four) stands in for the
simulator so these tests are fast and independent of it.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import fake_episode
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dtlib.core.config import sim_record
from dtlib.core.paths import ROOT
from dtlib.data import generate as G
from dtlib.data.episode import list_episodes, read_episode

TASKS = ["peg_in_hole", "usb_insert"]


def fake_rollout(task, seed, preset, engine="mujoco"):
    """Deterministic stand-in for dtlib.sim.rollout.run_expert_episode."""
    steps = 4 + seed % 5
    if seed % 4 == 0:
        return None, {"success": False, "failure_reason": "fake: seed divisible by 4", "steps": steps}
    arrays, attrs = fake_episode(T=steps, seed=seed, task=task, engine=engine, preset=preset.name)
    if seed % 4 == 1 and seed % 3 == 0:
        arrays["action"][0, 0] = np.nan  # a modality blew up: the episode must be dropped
    # wall_s differs between runs: it must not reach the file (same seed -> same bytes)
    return arrays, {**attrs, "failure_reason": "", "steps": steps, "wall_s": time.perf_counter()}


def _tree(out: Path) -> dict[str, str]:
    return {str(p.relative_to(out)): hashlib.md5(p.read_bytes()).hexdigest() for p in list_episodes(out)}


def _expected(task: str, n: int, seed: int) -> list[int]:
    """The first n successful attempt indices, by running the fake expert sequentially."""
    kept, i = [], 0
    while len(kept) < n:
        s = G.attempt_seed(seed, task, i)
        if s % 4 != 0 and not (s % 4 == 1 and s % 3 == 0):
            kept.append(i)
        i += 1
    return kept


def test_generates_first_n_successes_and_logs_attempts(tmp_path):
    counts = G.generate("mujoco", TASKS, 3, 7, "smoke", tmp_path, rollout=fake_rollout, progress=False)
    assert {t: c["episodes"] for t, c in counts.items()} == {t: 3 for t in TASKS}
    for task in TASKS:
        names = sorted(p.name for p in (tmp_path / "mujoco" / task).iterdir())
        assert names == [G.episode_name(task, 7, i) for i in _expected(task, 3, 7)]
        for name in names:
            ep = read_episode(tmp_path / "mujoco" / task / name)
            attempt = int(name[-8:-3])
            assert ep.attrs["seed"] == G.attempt_seed(7, task, attempt) and ep.attrs["task"] == task
    rows = G.read_attempts(tmp_path / G.ATTEMPTS_CSV)
    assert len(rows) == sum(c["attempts"] for c in counts.values())
    assert sum(r.success for r in rows) == 6
    assert all(r.file == "" and r.failure_reason for r in rows if not r.success)
    for r in rows:
        assert r.seed == G.attempt_seed(7, r.task, r.attempt) and r.preset == "smoke"
        assert (tmp_path / r.file).is_file() == r.success


def test_invalid_episodes_are_dropped_with_reason(tmp_path):
    # find a (seed, attempt) whose fake episode has a NaN action
    task, base = "peg_in_hole", 0
    i = next(i for i in range(200) if (s := G.attempt_seed(base, task, i)) % 4 == 1 and s % 3 == 0)
    a = G.run_attempt("mujoco", task, G.get_preset("smoke"), base, i, str(tmp_path), fake_rollout)
    assert not a.success and a.failure_reason.startswith("invalid episode: action holds 1 non-finite")
    assert a.file == "" and not list(tmp_path.rglob("*.h5*"))


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    G.generate("mujoco", TASKS, 3, 1, "smoke", tmp_path / "a", rollout=fake_rollout, progress=False)
    G.generate("mujoco", TASKS, 3, 1, "smoke", tmp_path / "b", workers=2, rollout=fake_rollout,
               progress=False)
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert a == b and len(a) == 6
    G.generate("mujoco", TASKS, 3, 2, "smoke", tmp_path / "c", rollout=fake_rollout, progress=False)
    assert set(_tree(tmp_path / "c").values()).isdisjoint(a.values())


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n1=st.integers(1, 4), n2=st.integers(1, 6), seed=st.integers(0, 1000))
def test_rerun_with_other_count_completes_the_same_set(tmp_path_factory, n1, n2, seed):
    out = tmp_path_factory.mktemp("resume")
    G.generate("mujoco", ["usb_insert"], n1, seed, "smoke", out, rollout=fake_rollout, progress=False)
    G.generate("mujoco", ["usb_insert"], n2, seed, "smoke", out, rollout=fake_rollout, progress=False)
    names = sorted(p.name for p in list_episodes(out))
    want = _expected("usb_insert", max(n1, n2), seed)
    assert names == [G.episode_name("usb_insert", seed, i) for i in want]
    rows = G.read_attempts(out / G.ATTEMPTS_CSV)
    keys = [(r.task, r.attempt) for r in rows]
    assert len(keys) == len(set(keys)), "an attempt was run twice"
    assert len(rows) == want[-1] + 1


KILL_SCRIPT = """
import os, sys, h5py
sys.path.insert(0, {tests!r})
from test_generate import fake_rollout
from dtlib.data.generate import generate
orig = h5py.Group.create_dataset
n = [0]
def dying(self, *a, **k):
    n[0] += 1
    if n[0] == {kill_at}:
        os._exit(9)  # like SIGKILL: no cleanup, no csv row for the attempt being written
    return orig(self, *a, **k)
h5py.Group.create_dataset = dying
generate("mujoco", {tasks!r}, 4, 3, "smoke", {out!r}, rollout=fake_rollout, progress=False)
"""


@pytest.mark.parametrize("kill_at", [3, 40, 77])
def test_killed_run_leaves_no_episode_and_rerun_completes(tmp_path, kill_at):
    out = tmp_path / "killed"
    script = KILL_SCRIPT.format(tests=str(Path(__file__).parent), kill_at=kill_at, tasks=TASKS, out=str(out))
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()
    tmps = list(out.rglob(".*.tmp*"))
    assert len(tmps) == 1  # the file being written when killed, under a name loaders ignore
    for path in list_episodes(out):
        read_episode(path)  # every file a loader sees is complete and valid
    assert (out / G.LOCK_NAME).exists()  # stale lock of the dead process
    G.generate("mujoco", TASKS, 4, 3, "smoke", out, rollout=fake_rollout, progress=False)
    assert not list(out.rglob(".*.tmp*")) and not (out / G.LOCK_NAME).exists()
    fresh = tmp_path / "fresh"
    G.generate("mujoco", TASKS, 4, 3, "smoke", fresh, rollout=fake_rollout, progress=False)
    assert _tree(out) == _tree(fresh)
    rows = G.read_attempts(out / G.ATTEMPTS_CSV)
    assert len({(r.task, r.attempt) for r in rows}) == len(rows)
    assert sorted(r.file for r in rows if r.success) == sorted(_tree(fresh))


def test_file_written_but_not_logged_is_logged_on_rerun(tmp_path):
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path, rollout=fake_rollout, progress=False)
    csv_path = tmp_path / G.ATTEMPTS_CSV
    lines = csv_path.read_text().splitlines(keepends=True)
    csv_path.write_text("".join(lines[:-1]) + lines[-1][:7])  # torn last line (killed mid-append)
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path, rollout=fake_rollout, progress=False)
    rows = G.read_attempts(csv_path)
    assert sum(r.success for r in rows) == 2 and len(rows) == len(lines) - 1


def test_corrupted_existing_file_is_reported_not_skipped(tmp_path):
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path, rollout=fake_rollout, progress=False)
    victim = list_episodes(tmp_path)[0]
    victim.write_bytes(victim.read_bytes()[:300])
    with pytest.raises(ValueError, match=victim.name):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path, rollout=fake_rollout, progress=False)


def test_other_preset_in_same_folder_refused(tmp_path):
    G.generate("mujoco", ["peg_in_hole"], 1, 0, "smoke", tmp_path, rollout=fake_rollout, progress=False)
    with pytest.raises(ValueError, match="preset"):
        G.generate("mujoco", ["peg_in_hole"], 1, 0, "cpu", tmp_path, rollout=fake_rollout, progress=False)


def _exploding(task, seed, preset, engine="mujoco"):
    raise AssertionError("rollout must not be called")


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"engine": "isaac"}, "engine must be one of"),
    ({"tasks": "juggling"}, "task must be one of"),
    ({"tasks": ["peg_in_hole", "peg_in_hole"]}, "must not repeat"),
    ({"episodes": 0}, "episodes must be an integer ≥ 1"),
    ({"episodes": 2.5}, "episodes must be an integer ≥ 1"),
    ({"seed": -1}, "seed must be an integer ≥ 0"),
    ({"workers": 0}, "workers must be an integer ≥ 1"),
    ({"preset": "huge"}, "preset must be one of"),
])
def test_bad_arguments_fail_before_any_work(tmp_path, kwargs, match):
    args = {"engine": "mujoco", "tasks": "all", "episodes": 1, "seed": 0, "preset": "smoke",
            "out": tmp_path / "out", **kwargs}
    with pytest.raises(ValueError, match=match):
        G.generate(**args, rollout=_exploding, progress=False)
    assert not (tmp_path / "out").exists()


def test_unwritable_or_busy_output_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        G.generate("mujoco", "all", 1, 0, "smoke", blocker, rollout=_exploding, progress=False)
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(ValueError, match="not a writable folder"):
            G.generate("mujoco", "all", 1, 0, "smoke", ro / "sub", rollout=_exploding, progress=False)
        ro.chmod(0o700)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / G.LOCK_NAME).write_text(str(os.getppid()))  # a live process holds it
    with pytest.raises(ValueError, match="another generator"):
        G.generate("mujoco", "all", 1, 0, "smoke", busy, rollout=_exploding, progress=False)


def test_expert_that_never_succeeds_is_reported(tmp_path):
    with pytest.raises(RuntimeError, match="fake: always"):
        G.generate("mujoco", ["gear_assembly"], 2, 0, "smoke", tmp_path, rollout=_always_fails,
                   progress=False, max_attempts=5)
    assert len(G.read_attempts(tmp_path / G.ATTEMPTS_CSV)) == 5


def _always_fails(task, seed, preset, engine="mujoco"):
    return None, {"success": False, "failure_reason": "fake: always", "steps": 1}


def test_attempt_seed_is_stable_and_distinct():
    assert G.attempt_seed(0, "peg_in_hole", 0) == G.attempt_seed(0, "peg_in_hole", 0)
    seeds = {G.attempt_seed(s, t, i) for s in range(3) for t in TASKS for i in range(50)}
    assert len(seeds) == 300 and all(0 <= s < 2**31 for s in seeds)


def test_cli_reports_bad_task_before_work(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "dtlib", "generate", "--task", "juggling", "--episodes", "1",
                           "--preset", "smoke", "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True)
    assert proc.returncode != 0 and b"task must be one of" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_ensure_dataset_builds_once(tmp_path, monkeypatch):
    monkeypatch.setenv("DTLIB_DATA", str(tmp_path))
    calls = []

    def counting(task, seed, preset, engine="mujoco"):
        calls.append(seed)
        return fake_rollout(task, seed, preset, engine)

    folder = G.ensure_dataset("smoke", rollout=counting, progress=False)
    assert folder == tmp_path / "smoke" / "mujoco"
    assert all(G.count_episodes(tmp_path / "smoke", "mujoco", t) == 2 for t in G.task_names())
    n = len(calls)
    assert G.ensure_dataset("smoke", rollout=counting, progress=False) == folder and len(calls) == n


@pytest.mark.parametrize(("engine", "field"), [("mujoco", "episodes_per_task"),
                                               ("pybullet", "pybullet_episodes_per_task")])
def test_ensure_dataset_asks_for_the_presets_count_per_engine(tmp_path, monkeypatch, engine, field):
    """MuJoCo gets `episodes_per_task`, the PyBullet ("real") twin `pybullet_episodes_per_task` (cpu: 100 / 25)."""
    monkeypatch.setenv("DTLIB_DATA", str(tmp_path))
    calls = []
    monkeypatch.setattr(G, "generate", lambda *args, **kwargs: calls.append(args))  # no dataset is generated
    cpu = G.get_preset("cpu")
    assert (cpu.sim.episodes_per_task, cpu.sim.pybullet_episodes_per_task) == (100, 25)
    assert G.ensure_dataset("cpu", engine, progress=False) == tmp_path / "cpu" / engine
    assert len(calls) == 1
    got_engine, tasks, n, seed, preset, out = calls[0]
    assert (got_engine, tasks, n, seed) == (engine, "all", getattr(cpu.sim, field), G.DATASET_SEED)
    assert preset.name == "cpu" and out == tmp_path / "cpu"


def test_ensure_dataset_skips_generation_when_the_pybullet_count_is_there(tmp_path, monkeypatch):
    monkeypatch.setenv("DTLIB_DATA", str(tmp_path))
    cpu = G.get_preset("cpu")
    counts = {"pybullet": cpu.sim.pybullet_episodes_per_task, "mujoco": cpu.sim.pybullet_episodes_per_task}
    monkeypatch.setattr(G, "count_episodes", lambda folder, engine, task: counts[engine])
    calls = []
    monkeypatch.setattr(G, "generate", lambda *args, **kwargs: calls.append(args))
    G.ensure_dataset("cpu", "pybullet", progress=False)
    assert calls == []  # 25 PyBullet episodes per task are the whole "real" dataset
    G.ensure_dataset("cpu", "mujoco", progress=False)
    assert len(calls) == 1  # 25 MuJoCo episodes are not the 100 the preset asks for
    with pytest.raises(ValueError, match="engine must be one of"):
        G.ensure_dataset("cpu", "bullet", progress=False)


def test_real_simulator_smoke_end_to_end(tmp_path):
    """One smoke-preset episode per task with the real MuJoCo expert, read back through the Dataset."""
    from dtlib.data.dataset import EpisodeDataset

    smoke = G.get_preset("smoke")
    counts = G.generate("mujoco", "all", 1, 0, smoke, tmp_path / "a", progress=False)
    assert all(c["episodes"] == 1 for c in counts.values()) and list(counts) == list(G.task_names())
    files = list_episodes(tmp_path / "a")
    assert len(files) == len(G.task_names())
    for path in files:
        ep = read_episode(path)
        assert ep.attrs["engine"] == "mujoco" and ep.attrs["preset"] == "smoke" and ep.attrs["success"]
        assert (ep.dims["H"], ep.dims["W"]) == smoke.sim.image_hw
        assert (ep.dims["h"], ep.dims["w"]) == smoke.sim.tactile_hw
        assert 1 <= ep.steps <= smoke.sim.max_steps
    rows = G.read_attempts(tmp_path / "a" / G.ATTEMPTS_CSV)
    assert sorted(r.file for r in rows if r.success) == sorted(str(p.relative_to(tmp_path / "a")) for p in files)
    ds = EpisodeDataset(tmp_path / "a", smoke, split="all")
    s = ds[len(ds) - 1]
    assert s["obs/tpv_rgb"].shape == (*smoke.sim.image_hw, 3)
    assert s["action"].shape == (smoke.model.chunk, 7) and s["action_is_pad"][1:].all()
    # the same seed gives the same bytes (the shortest task, rerun in a fresh folder)
    task = min(rows, key=lambda r: r.steps).task
    G.generate("mujoco", [task], 1, 0, smoke, tmp_path / "b", progress=False)
    assert _tree(tmp_path / "b") == {k: v for k, v in _tree(tmp_path / "a").items() if f"/{task}/" in k}


def _raising(task, seed, preset, engine="mujoco"):
    if task == "usb_insert":
        raise ZeroDivisionError("expert bug")
    return fake_rollout(task, seed, preset, engine)


@pytest.mark.parametrize("workers", [1, 2])
def test_rollout_exception_names_the_attempt(tmp_path, workers):
    match = r"attempt 0 of task 'usb_insert' \(expert seed \d+\) raised ZeroDivisionError"
    with pytest.raises(RuntimeError, match=match):
        G.generate("mujoco", ["usb_insert"], 1, 0, "smoke", tmp_path, workers=workers, rollout=_raising,
                   progress=False)
    assert not (tmp_path / G.LOCK_NAME).exists() and G.read_attempts(tmp_path / G.ATTEMPTS_CSV) == []


def _dart_rollout(task, seed, preset, engine="mujoco"):
    """The fake expert, recording DART's σ as the real rollout does (`dart_sigma_mm` attribute)."""
    arrays, meta = fake_rollout(task, seed, preset, engine)
    return arrays, {**meta, "dart_sigma_mm": float(preset.sim.dart_sigma_mm)}


def test_dart_episodes_and_exact_ones_never_share_a_folder(tmp_path):
    dart = G.with_dart("smoke", 5)
    assert dart.sim.dart_sigma_mm == 5.0 and dart.name == "smoke"
    G.generate("mujoco", ["peg_in_hole"], 2, 0, dart, tmp_path, rollout=_dart_rollout, progress=False)
    assert {read_episode(p, keys=["action"]).attrs["dart_sigma_mm"] for p in list_episodes(tmp_path)} == {5.0}
    G.generate("mujoco", ["peg_in_hole"], 2, 0, dart, tmp_path, rollout=_exploding, progress=False)  # resumes
    with pytest.raises(ValueError, match="DART's σ differs"):
        G.generate("mujoco", ["peg_in_hole"], 3, 0, "smoke", tmp_path, rollout=_dart_rollout, progress=False)


def test_a_bad_dart_sigma_is_refused_before_work(tmp_path):
    for bad in (-1.0, float("nan"), float("inf"), "5"):
        with pytest.raises(ValueError, match="dart_sigma_mm must be a finite number >= 0"):
            G.with_dart("smoke", bad)
    proc = subprocess.run([sys.executable, "-m", "dtlib", "generate", "--episodes", "1", "--preset", "smoke",
                           "--dart-sigma-mm", "-1", "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True)
    assert proc.returncode == 2 and b"dart_sigma_mm must be a finite number >= 0" in proc.stderr
    assert not (tmp_path / "o").exists()


def _expert_rollout(task, seed, preset, engine="mujoco"):
    """The fake expert, recording the expert's estimate and search as the real rollout does."""
    arrays, meta = fake_rollout(task, seed, preset, engine)
    return arrays, {**meta, **sim_record(preset.sim)}


def test_the_gel_model_is_recorded_and_another_is_refused_on_resume(tmp_path):
    from dtlib.core.config import GEL_FIELDS, gel_model, recorded_sim, with_gel
    from dtlib.data.episode import open_episode

    shear = with_gel("smoke", "shear")
    G.generate("mujoco", ["peg_in_hole"], 2, 0, shear, tmp_path, rollout=_expert_rollout, progress=False)
    G.generate("mujoco", ["peg_in_hole"], 2, 0, shear, tmp_path, rollout=_exploding, progress=False)  # resumes
    for f in list_episodes(tmp_path / "mujoco" / "peg_in_hole"):
        with open_episode(f) as ep:
            assert gel_model(recorded_sim(ep.attrs, GEL_FIELDS)) == "shear"
    with pytest.raises(ValueError, match=r"was made with \{'gel_elastic_shear': True\}, expected "
                                         r"\{'gel_elastic_shear': False\}.*use another --out"):
        G.generate("mujoco", ["peg_in_hole"], 3, 0, "smoke", tmp_path, rollout=_expert_rollout, progress=False)
    proc = subprocess.run([sys.executable, "-m", "dtlib", "generate", "--episodes", "1", "--preset", "smoke",
                           "--gel", "soft", "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True)
    assert proc.returncode == 2 and b"--gel: invalid choice: 'soft'" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_a_touch_experts_episodes_and_the_exact_experts_never_share_a_folder(tmp_path):
    touch = G.with_expert("smoke", 5, 2, "touch")
    assert (touch.sim.expert_far_sigma_mm, touch.sim.expert_near_sigma_mm) == (5.0, 2.0)
    assert touch.sim.expert_search and touch.sim.expert_touch
    spiral = G.with_expert("smoke", 5, 2, "spiral")
    assert spiral.sim.expert_search and not spiral.sim.expert_touch
    G.generate("mujoco", ["peg_in_hole"], 2, 0, touch, tmp_path, rollout=_expert_rollout, progress=False)
    G.generate("mujoco", ["peg_in_hole"], 2, 0, touch, tmp_path, rollout=_exploding, progress=False)  # resumes
    for other in ("smoke", spiral):
        with pytest.raises(ValueError, match="was made with .* use another --out"):
            G.generate("mujoco", ["peg_in_hole"], 3, 0, other, tmp_path, rollout=_expert_rollout, progress=False)
    with pytest.raises(ValueError, match="expert search must be one of"):
        G.with_expert("smoke", 5, 2, "grid")
    with pytest.raises(ValueError, match="expert_near_sigma_mm must be a finite number >= 0"):
        G.with_expert("smoke", 5, -2, "touch")
    proc = subprocess.run([sys.executable, "-m", "dtlib", "generate", "--episodes", "1", "--preset", "smoke",
                           "--expert-sigma-mm", "5", "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True)
    assert proc.returncode == 2 and b"--expert-sigma-mm must be FAR,NEAR" in proc.stderr
    assert not (tmp_path / "o").exists()

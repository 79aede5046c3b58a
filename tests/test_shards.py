"""Sharded generation and merge-shards (dtlib.data.generate): n shards merged equal one machine's run.

A fake expert (a pure function of the seed that fails about one attempt in three) makes the gaps that
uneven failures leave between shards; one test runs the real MuJoCo expert on the smoke preset.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import fake_episode

from dtlib.core.paths import ROOT
from dtlib.data import generate as G
from dtlib.data.episode import list_episodes


def flaky_rollout(task, seed, preset, engine="mujoco"):
    """Deterministic stand-in for dtlib.sim.rollout.run_expert_episode: fails when seed % 3 == 0."""
    steps = 3 + seed % 4
    if seed % 3 == 0:
        return None, {"success": False, "failure_reason": "fake: seed divisible by 3", "steps": steps}
    arrays, attrs = fake_episode(T=steps, seed=seed, task=task, engine=engine, preset=preset.name)
    return arrays, {**attrs, "failure_reason": "", "steps": steps, "wall_s": time.perf_counter()}


def _ok(task: str, seed: int, attempt: int) -> bool:
    return G.attempt_seed(seed, task, attempt) % 3 != 0


def _files(out: Path) -> dict[str, str]:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in list_episodes(out)}


def _rows(out: Path) -> set[tuple]:
    """attempts.csv without the timing column (the only thing that differs between two runs)."""
    return {(r.engine, r.task, r.preset, r.base_seed, r.attempt, r.seed, r.success, r.failure_reason, r.steps, r.file)
            for r in G.read_attempts(out / G.ATTEMPTS_CSV)}


FILL = re.compile(r"--task (\S+) --episodes (\d+) --seed (\d+) --preset (\S+) --shard (\d+)/(\d+) "
                  r"--shard-margin 0 --through-attempt (\d+) --out (\S+)")


def _merge_filling_gaps(shards: list[Path], out: Path, rollout, rounds: int = 5) -> tuple[dict, int]:
    """merge_shards; on a refusal, run the `generate` commands it prints (resumed shards), then merge again."""
    for r in range(rounds):
        try:
            return G.merge_shards(shards, out, progress=False), r
        except ValueError as err:
            commands = FILL.findall(str(err))
            assert commands, f"a refusal must say how to fill the gap: {err}"
            for task, n_ep, seed, preset, j, n, through, folder in commands:
                G.generate("mujoco", [task], int(n_ep), int(seed), preset, folder, rollout=rollout, progress=False,
                           shard=(int(j), int(n)), shard_margin=0, through_attempt=int(through))
    raise AssertionError(f"still refused after {rounds} fill-in rounds")


TASKS = ["peg_in_hole", "gear_assembly"]


@pytest.mark.parametrize(("n", "margin", "episodes", "seed"), [
    (2, 0, 5, 0), (2, 1, 5, 3), (3, 0, 7, 1), (3, 1, 4, 2), (4, 2, 3, 5), (2, 0, 1, 4),
])
def test_merged_shards_equal_the_single_machine_run(tmp_path, n, margin, episodes, seed):
    single = tmp_path / "single"
    G.generate("mujoco", TASKS, episodes, seed, "smoke", single, rollout=flaky_rollout, progress=False)
    shards = [tmp_path / f"shard{i}" for i in range(n)]
    for i, folder in enumerate(shards):
        counts = G.generate("mujoco", TASKS, episodes, seed, "smoke", folder, rollout=flaky_rollout,
                            progress=False, shard=(i, n), shard_margin=margin)
        assert all(c["episodes"] == G.shard_quota(episodes, n, margin) for c in counts.values())
        assert all(int(p.stem[-5:]) % n == i for p in list_episodes(folder))  # only its attempt class
    merged = tmp_path / "merged"
    result, _ = _merge_filling_gaps(shards, merged, flaky_rollout)
    assert _files(merged) == _files(single) and len(_files(single)) == episodes * len(TASKS)
    assert _rows(merged) == _rows(single)
    assert len(G.read_attempts(merged / G.ATTEMPTS_CSV)) == len(_rows(single))
    assert set(result) == {f"mujoco/{t}/s{seed}" for t in TASKS}
    assert all(c["episodes"] == episodes for c in result.values())
    # merging again changes nothing; the merged folder resumes as a single-machine folder
    again = G.merge_shards(shards, merged, progress=False)
    assert all(c["copied"] == 0 for c in again.values()) and _rows(merged) == _rows(single)
    assert len(G.read_attempts(merged / G.ATTEMPTS_CSV)) == len(_rows(single))
    G.generate("mujoco", TASKS, episodes + 2, seed, "smoke", merged, rollout=flaky_rollout, progress=False)
    G.generate("mujoco", TASKS, episodes + 2, seed, "smoke", single, rollout=flaky_rollout, progress=False)
    assert _files(merged) == _files(single)


def test_merge_refuses_naming_the_attempts_no_shard_ran(tmp_path):
    task, seed, n, episodes = "usb_insert", 11, 2, 3
    shard0 = tmp_path / "shard0"
    G.generate("mujoco", [task], episodes, seed, "smoke", shard0, rollout=flaky_rollout, progress=False,
               shard=(0, n), shard_margin=2)  # 4 successes of its own: more than the dataset needs
    even_successes = [a for a in range(0, 200, 2) if _ok(task, seed, a)]
    third = even_successes[episodes - 1]  # the 3rd success among what shard 0 knows
    expected = [a for a in range(1, third, 2)]  # every odd attempt before it was run by no shard
    with pytest.raises(ValueError) as info:
        G.merge_shards([shard0], tmp_path / "merged", progress=False)
    msg = str(info.value)
    assert f"attempts [{', '.join(map(str, expected))}] come before its 3rd success" in msg
    assert f"--shard 1/2 --shard-margin 0 --through-attempt {expected[-1]} --out DIR_1" in msg
    assert "shards [1] of 2 were not given" in msg
    assert not (tmp_path / "merged").exists()  # nothing written


def test_merge_refuses_shards_that_hold_too_few_successes(tmp_path):
    task, seed = "usb_insert", 2
    shards = [tmp_path / "s0", tmp_path / "s1"]
    for i, folder in enumerate(shards):  # margin 0: 3 + 3 successes, exactly the 6 the dataset needs
        G.generate("mujoco", [task], 6, seed, "smoke", folder, rollout=flaky_rollout, progress=False, shard=(i, 2),
                   shard_margin=0)
    victim = max(list_episodes(shards[1]))  # as if shard 1 had been killed before its last success
    victim.unlink()
    csv = shards[1] / G.ATTEMPTS_CSV
    csv.write_text("".join(ln for ln in csv.read_text().splitlines(keepends=True) if victim.name not in ln))
    with pytest.raises(ValueError, match="The shards hold only 5 of the 6 successes"):
        G.merge_shards(shards, tmp_path / "m", progress=False)
    _, rounds = _merge_filling_gaps(shards, tmp_path / "m", flaky_rollout)
    assert rounds >= 1
    single = tmp_path / "single"
    G.generate("mujoco", [task], 6, seed, "smoke", single, rollout=flaky_rollout, progress=False)
    assert _files(tmp_path / "m") == _files(single) and _rows(tmp_path / "m") == _rows(single)


@pytest.mark.parametrize(("text", "want"), [("0/1", (0, 1)), ("3/4", (3, 4)), (" 1/2", (1, 2))])
def test_parse_shard(text, want):
    assert G.parse_shard(text) == want


@pytest.mark.parametrize("text", ["2/2", "1", "a/2", "1/0", "-1/2", "1/2/3", ""])
def test_parse_shard_refuses(text):
    with pytest.raises(ValueError, match="--shard must be i/n|shard must be"):
        G.parse_shard(text)


def test_shard_folders_are_not_mixed(tmp_path):
    kw = {"rollout": flaky_rollout, "progress": False}
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "s0", shard=(0, 2), **kw)
    info = G.read_shard_json(tmp_path / "s0")
    assert (info["shard"], info["of"]) == (0, 2)
    assert info["runs"] == [{"engine": "mujoco", "task": "peg_in_hole", "seed": 0, "preset": "smoke", "episodes": 2}]
    with pytest.raises(ValueError, match="holds shard 0/2, not 1/2"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "s0", shard=(1, 2), **kw)
    with pytest.raises(ValueError, match="pass --shard 0/2 to resume it"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "s0", **kw)
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "single", **kw)
    with pytest.raises(ValueError, match="holds a run without --shard"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "single", shard=(0, 2), **kw)
    with pytest.raises(ValueError, match="through_attempt .* needs shard"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "x", through_attempt=5, **kw)
    with pytest.raises(ValueError, match="shard must be"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "x", shard=(2, 2), **kw)
    with pytest.raises(ValueError, match="shard_margin must be"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "x", shard=(0, 2), shard_margin=-1, **kw)
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="preset"):
        G.generate("mujoco", ["peg_in_hole"], 2, 0, "cpu", tmp_path / "s0", shard=(0, 2), **kw)
    # merge refuses what is not a set of shards of one split
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "t0", shard=(0, 3), **kw)
    G.generate("mujoco", ["peg_in_hole"], 2, 0, "smoke", tmp_path / "u0", shard=(0, 2), **kw)
    G.generate("mujoco", ["peg_in_hole"], 3, 0, "smoke", tmp_path / "s1", shard=(1, 2), **kw)
    for dirs, match in [([tmp_path / "single"], "is not a shard folder"),
                        ([tmp_path / "s0", tmp_path / "t0"], "split the attempts differently"),
                        ([tmp_path / "s0", tmp_path / "u0"], "shard 0/2 is given twice"),
                        ([tmp_path / "s0", tmp_path / "s1"], r"different --episodes \{0: 2, 1: 3\}"),
                        ([tmp_path / "nowhere"], "does not exist")]:
        with pytest.raises(ValueError, match=match):
            G.merge_shards(dirs, tmp_path / "m", progress=False)
    with pytest.raises(ValueError, match="must not be one of the shard folders"):
        G.merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "s0", episodes=2, progress=False)
    assert not (tmp_path / "m").exists()
    G.merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m", episodes=2, progress=False)
    assert len(list_episodes(tmp_path / "m")) == 2


def test_merge_refuses_an_out_folder_of_another_run(tmp_path):
    kw = {"rollout": flaky_rollout, "progress": False}
    shards = [tmp_path / "s0", tmp_path / "s1"]
    for i, folder in enumerate(shards):
        G.generate("mujoco", ["usb_insert"], 3, 0, "smoke", folder, shard=(i, 2), **kw)
    out = tmp_path / "out"
    G.merge_shards(shards, out, progress=False)
    victim = list_episodes(out)[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes
    victim.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{victim.name} differs from"):
        G.merge_shards(shards, out, progress=False)


def test_cli_merge_refusal_and_bad_shard(tmp_path):
    G.generate("mujoco", ["usb_insert"], 2, 0, "smoke", tmp_path / "s0", rollout=flaky_rollout, progress=False,
               shard=(0, 2))
    proc = subprocess.run([sys.executable, "-m", "dtlib", "merge-shards", "--out", str(tmp_path / "m"),
                           str(tmp_path / "s0")], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and "were run by no shard" in proc.stderr and "--shard 1/2" in proc.stderr
    assert not (tmp_path / "m").exists()
    proc = subprocess.run([sys.executable, "-m", "dtlib", "generate", "--task", "usb_insert", "--episodes", "1",
                           "--preset", "smoke", "--shard", "2/2", "--out", str(tmp_path / "o")],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and "shard must be" in proc.stderr and not (tmp_path / "o").exists()


def test_real_simulator_two_shards_merge_to_the_single_machine_bytes(tmp_path):
    """Smoke preset, the real MuJoCo expert: 2 shards of 2 episodes of one task, merged, byte for byte."""
    task, episodes, smoke = "usb_insert", 2, G.get_preset("smoke")
    G.generate("mujoco", [task], episodes, 0, smoke, tmp_path / "single", progress=False)
    shards = [tmp_path / "shard0", tmp_path / "shard1"]
    for i, folder in enumerate(shards):
        G.generate("mujoco", [task], episodes, 0, smoke, folder, progress=False, shard=(i, 2))
    with pytest.raises(ValueError, match=r"attempts \[1\] come before its 2nd success and were run by no shard"):
        G.merge_shards(shards[:1], tmp_path / "refused", progress=False)  # shard 1 missing
    assert not (tmp_path / "refused").exists()
    result = G.merge_shards(shards, tmp_path / "merged", progress=False)
    assert result == {f"mujoco/{task}/s0": {"episodes": 2, "attempts": 2, "copied": 2}}
    merged, single = _files(tmp_path / "merged"), _files(tmp_path / "single")
    assert merged == single and len(single) == episodes
    for rel in single:
        assert (tmp_path / "merged" / rel).read_bytes() == (tmp_path / "single" / rel).read_bytes()
    assert _rows(tmp_path / "merged") == _rows(tmp_path / "single")

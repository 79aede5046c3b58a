"""dtlib.eval.evaluate on the smoke preset: the expert and a few-step trained `act` in both twins, the results CSV,
resuming a killed evaluation (between trials and while the CSV is being replaced), parallel workers, the summary
against hand counts, the refusals, and evaluation seeds disjoint from every seed data generation can use."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import tiny_act_run

from dtlib.cli import main
from dtlib.core.config import PRESET_NAMES, get_preset
from dtlib.core.paths import ROOT, data_dir
from dtlib.data import generate as G
from dtlib.eval import evaluate as E
from dtlib.eval.closed_loop import FAILURES
from dtlib.eval.stats import wilson
from dtlib.policies import load_policy
from dtlib.sim.rollout import run_expert_episode
from dtlib.sim.tasks import TASKS

SMOKE = get_preset("smoke")
SHORT = replace(SMOKE, sim=replace(SMOKE.sim, max_steps=20))  # a learned policy's trials in seconds, not minutes
TWO = ["peg_in_hole", "usb_insert"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def act_run(tmp_path_factory):
    """A two-step `act` run on the smoke dataset (no world model: act never reads touch)."""
    return tiny_act_run(tmp_path_factory.mktemp("eval"))[1]


@pytest.fixture(scope="module")
def nan_checkpoint(act_run, tmp_path_factory):
    """The act checkpoint with every trainable weight NaN: each action it returns is non-finite."""
    policy = load_policy(act_run / "stage1" / "best")
    with torch.no_grad():
        for p in policy.model.parameters():
            if p.requires_grad:
                p.fill_(float("nan"))
    return policy.save(tmp_path_factory.mktemp("nan") / "policy")


def csv_without_wall(path: Path) -> list[list[str]]:
    lines = [line.split(",") for line in path.read_text().splitlines()]
    col = lines[0].index("wall_s")
    return [line[:col] + line[col + 1:] for line in lines]


# ----- both twins -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("engine", ["mujoco", "pybullet"])
def test_expert_and_a_trained_variant_in_each_twin(tmp_path, act_run, engine):
    out = tmp_path / "results.csv"
    expert = E.evaluate("expert", engine, TWO, trials=2, seed=0, out=out, preset="smoke", progress=False)
    assert list(expert.columns) == list(E.COLUMNS) and len(expert) == 4
    for row in expert.itertuples():
        assert row.seed == E.eval_seed(0, row.task, row.trial)
        _, meta = run_expert_episode(row.task, row.seed, SMOKE, engine=engine, render=False)
        assert (row.success, row.steps) == (meta["success"], meta["steps"])  # the harness is the generator's rule
        assert (row.policy, row.inference, row.checkpoint, row.preset) == ("expert", "scripted", "", "smoke")
    learned = E.evaluate(act_run, engine, "peg_in_hole", trials=2, seed=0, out=out, preset=SHORT, progress=False)
    assert len(learned) == 2 and set(learned["policy"]) == {"act"} and set(learned["inference"]) == {"ensemble"}
    assert set(learned["checkpoint"]) == {str((act_run / "stage1" / "best").resolve())}  # a run folder's best
    assert list(learned["seed"]) == E.eval_seeds(0, "peg_in_hole", 2)  # the same seeds as the expert's
    assert all(f in FAILURES for f in learned.loc[~learned["success"], "failure"])
    assert all(f == "" for f in learned.loc[learned["success"], "failure"])
    everything = E.read_results(out)
    assert len(everything) == 6  # one CSV, both policies
    table = E.summarise(everything)
    row = table[(table.policy == "expert") & (table.task == "all")].iloc[0]
    k = int(expert["success"].sum())
    assert (row.successes, row.trials, row.rate) == (k, 4, k / 4)
    assert (row.ci_low, row.ci_high) == pytest.approx(wilson(k, 4))


def test_chunk_inference_override_is_a_separate_configuration(tmp_path, act_run):
    out = tmp_path / "results.csv"
    E.evaluate(act_run, "mujoco", "usb_insert", trials=1, out=out, preset=SHORT, progress=False)
    rows = E.evaluate(act_run, "mujoco", "usb_insert", trials=1, out=out, preset=SHORT, inference="chunk",
                      n_action_steps=2, progress=False)
    assert list(rows["inference"]) == ["chunk:2"]
    whole = E.evaluate(act_run, "mujoco", "usb_insert", trials=1, out=out, preset=SHORT, inference="chunk",
                       progress=False)
    assert list(whole["inference"]) == ["chunk"]
    assert sorted(r["inference"] for r in E.read_results(out)) == ["chunk", "chunk:2", "ensemble"]


def test_non_finite_actions_are_recorded_failures_and_the_evaluation_goes_on(tmp_path, nan_checkpoint):
    rows = E.evaluate(nan_checkpoint, "mujoco", TWO, trials=1, out=tmp_path / "r.csv", preset=SHORT,
                      progress=False)
    assert len(rows) == 2 and not rows["success"].any()
    assert set(rows["failure"]) == {"non_finite_action"} and set(rows["steps"]) == {0}
    assert E.summarise(rows).set_index("task").loc["all", "non_finite_action"] == 2


# ----- several episodes side by side ------------------------------------------------------------------------
def test_side_by_side_expert_trials_are_the_sequential_ones(tmp_path):
    """The expert (no model, per-slot state via Policy.fork) gives the same rows with envs=3 as one by one,
    including a slot that starts a second job."""
    one = E.evaluate("expert", "mujoco", TWO, trials=2, seed=3, out=tmp_path / "one.csv", preset="smoke",
                     progress=False)
    three = E.evaluate("expert", "mujoco", TWO, trials=2, seed=3, out=tmp_path / "three.csv", preset="smoke",
                       progress=False, envs=3)
    assert csv_without_wall(tmp_path / "one.csv") == csv_without_wall(tmp_path / "three.csv")
    assert len(one) == len(three) == 4


def test_batched_queries_are_the_single_ones_and_the_rows_complete(tmp_path, act_run):
    """A learned policy's forks share its model: one batched pass gives each fork's chunk (float rounding), and an
    evaluation with envs=2 (here also through 2 workers) writes every trial once."""
    from dtlib.eval.closed_loop import batched_actions
    from dtlib.sim.observer import Observer
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import sample_episode

    policy = load_policy(act_run / "stage1" / "best", inference="chunk")
    forks = [policy] + [policy.fork() for _ in range(2)]
    assert all(f.model is policy.model and f.queue is not policy.queue for f in forks[1:])
    observations = []
    for i, task in enumerate(TWO + TWO[:1]):
        backend = get_backend("mujoco", SHORT, slot=i)
        backend.render_enabled = True  # slot 0 is shared: an expert evaluation before this one turned it off
        spec = sample_episode(task, 11 + i)
        backend.reset(spec)
        observer = Observer(backend, SHORT)
        observer.reset(spec, 11 + i)
        observations.append(observer.observe()[0])
    for f in forks:
        f.reset()
    got = batched_actions(forks, observations)
    for action, obs in zip(got, observations, strict=True):
        np.testing.assert_allclose(action, policy.predict_chunk(obs)[0], rtol=1e-4, atol=1e-6)
    assert all(len(f.queue) == policy.n_action_steps - 1 for f in forks)  # each fork queued its own chunk
    rows = E.evaluate(act_run, "mujoco", TWO, trials=3, seed=0, out=tmp_path / "r.csv", preset=SHORT,
                      progress=False, envs=2, workers=2)
    assert len(rows) == 6 and len(E.read_results(tmp_path / "r.csv")) == 6
    assert sorted(rows["seed"]) == sorted(s for t in TWO for s in E.eval_seeds(0, t, 3))
    with pytest.raises(ValueError, match="envs must be an integer"):
        E.evaluate(act_run, "mujoco", TWO, trials=1, out=tmp_path / "x.csv", preset=SHORT, envs=0)


# ----- resume -----------------------------------------------------------------------------------------------
KILL_SCRIPT = """
import os, sys
sys.path.insert(0, {tests!r})
import conftest  # noqa: F401  (EGL environment, triton before Mesa)
from dtlib.eval import evaluate as E
mode, k = {mode!r}, {k}
hook = None
if mode == "after":
    def hook(row, done):
        if done == k:
            os._exit(9)  # like SIGKILL right after the k-th row was written: no cleanup
else:
    replace, n = os.replace, [0]
    def dying(src, dst):
        if str(dst).endswith("results.csv"):
            n[0] += 1
            if n[0] == k:
                os._exit(9)  # killed while writing row k: its temporary file is complete but never renamed
        return replace(src, dst)
    os.replace = dying
E.evaluate("expert", "mujoco", {tasks!r}, trials=2, seed=4, out={out!r}, preset="smoke", progress=False,
           on_trial=hook)
"""


@pytest.mark.parametrize("mode, k, workers", [("after", 1, 1), ("writing", 3, 2)])
def test_killed_evaluation_resumes_to_the_uninterrupted_csv(tmp_path, mode, k, workers):
    out = tmp_path / "killed" / "results.csv"
    script = KILL_SCRIPT.format(tests=str(Path(__file__).parent), mode=mode, k=k, tasks=TWO, out=str(out))
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()[-2000:]
    kept = k if mode == "after" else k - 1
    assert len(E.read_results(out)) == kept
    assert len(list(out.parent.glob(".results.csv.tmp*"))) == (mode == "writing")
    ran = []
    E.evaluate("expert", "mujoco", TWO, trials=2, seed=4, out=out, preset="smoke", progress=False, workers=workers,
               on_trial=lambda row, done: ran.append((row["task"], row["seed"])))
    assert len(ran) == 4 - kept  # nothing redone
    assert not list(out.parent.glob(".results.csv.*"))  # temporary file and lock gone
    fresh = tmp_path / "fresh.csv"
    E.evaluate("expert", "mujoco", TWO, trials=2, seed=4, out=fresh, preset="smoke", progress=False)
    assert csv_without_wall(out) == csv_without_wall(fresh)  # same rows, same order, whatever the workers
    assert len(E.read_results(out)) == 4
    again = []
    E.evaluate("expert", "mujoco", TWO, trials=2, seed=4, out=out, preset="smoke", progress=False,
               on_trial=lambda row, done: again.append(row))
    assert again == [] and csv_without_wall(out) == csv_without_wall(fresh)


def test_an_exception_mid_run_keeps_the_finished_trials_and_releases_the_lock(tmp_path):
    out = tmp_path / "r.csv"

    def hook(row, done):
        if done == 1:
            raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        E.evaluate("expert", "pybullet", "usb_insert", trials=2, out=out, preset="smoke", progress=False, on_trial=hook)
    assert len(E.read_results(out)) == 1 and not list(tmp_path.glob(".r.csv.*"))
    rows = E.evaluate("expert", "pybullet", "usb_insert", trials=2, out=out, preset="smoke", progress=False)
    assert list(rows["trial"]) == [0, 1]


# ----- bad input ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    ({"engine": "isaac"}, r"engine must be one of \('mujoco', 'pybullet'\)"),
    ({"tasks": "stacking"}, r"task must be one of \('peg_in_hole', 'usb_insert', 'gear_assembly', "
                            r"'tool_stabilization'\) or 'all'"),
    ({"tasks": ["usb_insert", "usb_insert"]}, "tasks must not repeat"),
    ({"trials": 0}, "trials must be an integer >= 1"),
    ({"workers": 0}, "workers must be an integer >= 1"),
    ({"threads": 0}, "threads must be an integer >= 1"),
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"preset": "laptop"}, "preset must be one of"),
    ({"inference": "beam"}, r"inference must be one of \('chunk', 'ensemble'\)"),
    ({"inference": "chunk"}, "inference apply to learned policies only"),
    ({"n_action_steps": 3}, "n_action_steps apply to learned policies only"),
    ({"variant": "full"}, "policy 'expert' is not variant 'full'"),
    ({"policy": "full"}, "policy 'full' is a registry name; only 'expert' can be evaluated without training"),
    ({"policy": "/nonexistent/run"}, "policy must be 'expert', a policy checkpoint folder"),
])
def test_bad_arguments_fail_before_any_work(tmp_path, kwargs, match):
    args = {"policy": "expert", "engine": "mujoco", "tasks": "all", "trials": 1, "out": tmp_path / "r.csv",
            "preset": "smoke", "progress": False, **kwargs}
    with pytest.raises(ValueError, match=match):
        E.evaluate(**args)
    assert not (tmp_path / "r.csv").exists()


def test_a_checkpoint_of_another_variant_or_preset_is_refused(tmp_path, act_run):
    with pytest.raises(ValueError, match="holds policy 'act', not 'full'"):
        E.evaluate(act_run, "mujoco", trials=1, out=tmp_path / "r.csv", preset="smoke", variant="full")
    with pytest.raises(ValueError, match="holds a policy for preset 'smoke', not 'cpu'"):
        E.evaluate(act_run, "mujoco", trials=1, out=tmp_path / "r.csv", preset="cpu")
    with pytest.raises(ValueError, match=r"n_action_steps must be 0 or 1 with inference='ensemble'"):
        E.evaluate(act_run, "mujoco", trials=1, out=tmp_path / "r.csv", preset="smoke", n_action_steps=3)
    assert not (tmp_path / "r.csv").exists()


def test_the_csv_refuses_another_checkpoint_a_foreign_file_and_a_second_writer(tmp_path, act_run, nan_checkpoint):
    out = tmp_path / "r.csv"
    E.evaluate(act_run, "mujoco", "peg_in_hole", trials=1, out=out, preset=SHORT, progress=False)
    with pytest.raises(ValueError, match="already holds 'act' \\(ensemble\\) trials of checkpoint"):
        E.evaluate(nan_checkpoint, "mujoco", "peg_in_hole", trials=1, out=out, preset=SHORT, progress=False)
    foreign = tmp_path / "foreign.csv"
    foreign.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="is not a results CSV"):
        E.evaluate("expert", "mujoco", "peg_in_hole", trials=1, out=foreign, preset="smoke", progress=False)
    with E.results_lock(out), pytest.raises(ValueError, match="is being written by another evaluation"):
        E.evaluate("expert", "mujoco", "peg_in_hole", trials=1, out=out, preset="smoke", progress=False)


def test_cli_evaluates_prints_the_summary_and_reports_bad_input(tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert main(["evaluate", "--policy", "expert", "--engine", "pybullet", "--task", "usb_insert", "--trials", "1",
                 "--preset", "smoke", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "usb_insert" in text and "1 trials in" in text and len(E.read_results(out)) == 1
    assert main(["evaluate", "--policy", "expert", "--engine", "mujoco", "--task", "juggling", "--preset", "smoke",
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert "task must be one of" in capsys.readouterr().err


# ----- the summary ------------------------------------------------------------------------------------------
def _row(task, seed, success, failure="", policy="act", inference="ensemble", engine="mujoco"):
    return {"engine": engine, "task": task, "policy": policy, "checkpoint": "/ck", "inference": inference,
            "preset": "smoke", "base_seed": 0, "trial": seed, "seed": seed, "success": success, "steps": 10,
            "failure": "" if success else failure, "wall_s": 0.1}


def test_summary_counts_by_hand():
    rows = ([_row("peg_in_hole", s, s < 3, "timeout") for s in range(5)]
            + [_row("usb_insert", s, s == 0, "jammed" if s % 2 else "dropped") for s in range(4)]
            + [_row("usb_insert", s, True, inference="chunk") for s in range(2)])
    table = E.summarise(pd.DataFrame(rows))
    ens = table[table.inference == "ensemble"].set_index("task")
    assert list(ens.index) == ["peg_in_hole", "usb_insert", "all"]
    assert (ens.loc["peg_in_hole", "successes"], ens.loc["peg_in_hole", "trials"]) == (3, 5)
    assert ens.loc["peg_in_hole", "timeout"] == 2 and ens.loc["peg_in_hole", "jammed"] == 0
    assert (ens.loc["usb_insert", "jammed"], ens.loc["usb_insert", "dropped"]) == (2, 1)
    assert (ens.loc["all", "successes"], ens.loc["all", "trials"], ens.loc["all", "rate"]) == (4, 9, 4 / 9)
    assert (ens.loc["all", "ci_low"], ens.loc["all", "ci_high"]) == pytest.approx(wilson(4, 9))
    assert ens.loc["all", "binomial_std"] == pytest.approx(np.sqrt(4 / 9 * 5 / 9 / 9))
    assert ens.loc["all", list(FAILURES)].sum() == 5
    chunk = table[table.inference == "chunk"].set_index("task")
    assert chunk.loc["all", "rate"] == 1.0 and len(chunk) == 2
    with pytest.raises(ValueError, match="count 1 trials twice"):
        E.summarise(pd.DataFrame(rows + [rows[0]]))
    with pytest.raises(ValueError, match="not in"):
        E.summarise(pd.DataFrame([_row("peg_in_hole", 0, False, "exploded")]))
    assert E.summarise(pd.DataFrame(columns=list(E.COLUMNS))).empty


# ----- seeds ------------------------------------------------------------------------------------------------
def test_evaluation_seeds_are_stable_distinct_and_32_bit():
    assert E.eval_seed(0, "peg_in_hole", 0) == 3694001870  # the seeds of a table must never change
    seeds = [s for t in TASKS for s in E.eval_seeds(0, t, 200)]
    assert len(set(seeds)) == len(seeds)
    assert all(E.EVAL_SEED_BIT <= s < 2 ** 32 for s in seeds)
    assert E.eval_seeds(1, "peg_in_hole", 5) != E.eval_seeds(0, "peg_in_hole", 5)


def test_evaluation_seeds_are_disjoint_from_every_generator_seed(tmp_path):
    # an attempts.csv of another base seed, written by the generator itself (an expert that always fails)
    with pytest.raises(RuntimeError, match="did not reach"):
        G.generate("mujoco", "all", 1, 5, "smoke", tmp_path, rollout=_fails, progress=False)
    logged = G.read_attempts(tmp_path / G.ATTEMPTS_CSV)
    assert len(logged) == 20 * len(TASKS)
    for name in PRESET_NAMES:
        preset = get_preset(name)
        real = data_dir(name) / G.ATTEMPTS_CSV
        used = E.generator_seeds(preset, tmp_path / G.ATTEMPTS_CSV)
        if real.is_file():
            used |= E.generator_seeds(preset, real)
        n = max(20, 5 * max(preset.sim.episodes_per_task, preset.sim.pybullet_episodes_per_task))
        assert len(used) >= n * len(TASKS) - 5 and {a.seed for a in logged} <= used
        assert max(used) < E.EVAL_SEED_BIT  # the generator's seeds are 31-bit
        trials = max(preset.eval.trials, 100)
        for seed in (0, 1, 5):
            for task in TASKS:
                assert not set(E.eval_seeds(seed, task, trials)) & used, (name, seed, task)


def _fails(task, seed, preset, engine="mujoco"):
    return None, {"success": False, "failure_reason": "always fails", "steps": 1}


def test_failure_cause_tells_a_release_from_a_drop():
    from dtlib.eval.closed_loop import DROP_M, NEAR_M, failure_cause

    far, near, lost = 3 * NEAR_M, 0.5 * NEAR_M, 2 * DROP_M
    args = dict(task="peg_in_hole", oks=[False], tilt_end=0.0, tilt_bound=0.01, support_end=0.0)
    assert failure_cause(**args, in_hand_drift=lost, distance_end=far, opened=False) == "dropped"
    assert failure_cause(**args, in_hand_drift=lost, distance_end=far, opened=True) == "released"
    assert failure_cause(**args, in_hand_drift=lost, distance_end=near, opened=True) == "misaligned"
    assert failure_cause(**args, in_hand_drift=0.0, distance_end=far, opened=True) == "timeout"

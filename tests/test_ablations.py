"""Ablation grids (dtlib.eval.ablations): nested data subsets, cell validation, a two-cell smoke grid that
resumes after a kill."""

import json
import math
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import get_preset
from dtlib.data.generate import ensure_dataset
from dtlib.eval import ablations as A
from dtlib.eval import evaluate as E

SMOKE = get_preset("smoke")
pytestmark = pytest.mark.usefixtures("one_thread")


def fake_files(n_per=(10, 7), engines=("mujoco", "pybullet"), tasks=("peg_in_hole", "usb_insert")):
    return [Path(f"/d/{e}/{t}/{t}_s0_{i:05d}.h5") for e, n in zip(engines, n_per, strict=True) for t in tasks
            for i in range(n)]


@settings(max_examples=25, deadline=None)
@given(a=st.floats(0.05, 1.0), b=st.floats(0.05, 1.0))
def test_data_subsets_are_nested_and_sized_per_task(a, b):
    files = fake_files()
    lo, hi = sorted((a, b))
    small, big = A.data_subset(files, lo), A.data_subset(files, hi)
    assert set(small) <= set(big)
    for engine, n in (("mujoco", 10), ("pybullet", 7)):
        for task in ("peg_in_hole", "usb_insert"):
            got = [f for f in big if f.parent.parent.name == engine and f.parent.name == task]
            assert len(got) == max(1, min(n, math.ceil(hi * n - 1e-9)))
    assert A.data_subset(files, 1.0) == files
    assert A.data_subset(list(reversed(files)), lo) == list(reversed(small))  # input order kept, same choice


def test_a_fixed_count_per_task_splits_between_the_engines():
    files = fake_files((8, 2))
    got = A.data_subset(files, per_task=5)
    per = pd.Series([(f.parent.parent.name, f.parent.name) for f in got]).value_counts()
    assert per[("mujoco", "peg_in_hole")] == 4 and per[("pybullet", "peg_in_hole")] == 1


def test_bad_cells_are_named():
    with pytest.raises(ValueError, match="variant must be one of"):
        A.Cell("x", "dreamer")
    with pytest.raises(ValueError, match=r"model has no fields \['hsa_rules'\]"):
        A.Cell("x", model={"hsa_rules": "overlap"})
    with pytest.raises(ValueError, match="data_fraction must lie in"):
        A.Cell("x", data_fraction=0.0)
    with pytest.raises(ValueError, match="grid must be one of"):
        A.run_grid("sizes", SMOKE, "data", "out")
    with pytest.raises(ValueError, match="cell names must be unique"):
        A.run_grid([A.Cell("a"), A.Cell("a")], SMOKE, "data", "out")
    assert A.GRIDS["design"][1].preset(SMOKE).train.lambda_hsa == 0.1
    assert A.GRIDS["design"][1].preset(SMOKE).model == SMOKE.model
    with pytest.raises(ValueError, match="dream_target must be one of"):
        A.Cell("x", model={"dream_target": "depth"})
    assert [c.preset(SMOKE).model.dream_target for c in A.GRIDS["world_model_target"]] == ["tactile", "rgb", "both"]
    assert {c.variant for c in A.GRIDS["world_model_target"]} == {"full"}


def test_a_smoke_grid_runs_and_resumes_after_a_kill(tmp_path, monkeypatch):
    data = ensure_dataset(SMOKE, progress=False)
    from dtlib.train.world_model import pretrain_from_dataset

    pretrain_from_dataset(SMOKE, data, tmp_path / "wm", progress=False)
    cells = [A.Cell("act@50%", "act", data_fraction=0.5), A.Cell("act_tactile", "act_tactile", train={"lr": 1e-3})]
    kw = {"tasks": "peg_in_hole", "trials": 2, "envs": 1, "world_model": tmp_path / "wm", "threads": 1}
    real = E.evaluate
    calls = {"n": 0}

    def killed(*args, **kwargs):  # the second cell's evaluation dies after its first trial
        calls["n"] += 1
        if calls["n"] == 2:
            kwargs["on_trial"] = lambda row, n: (_ for _ in ()).throw(KeyboardInterrupt())
        return real(*args, **kwargs)

    monkeypatch.setattr(E, "evaluate", killed)
    with pytest.raises(KeyboardInterrupt):
        A.run_grid(cells, SMOKE, data, tmp_path / "grid", **kw)
    monkeypatch.setattr(E, "evaluate", real)
    log = (tmp_path / "grid" / "act_tactile" / "run" / "stage1" / "log.csv").read_text()
    assert len(E.read_results(tmp_path / "grid" / "act_tactile" / "results.csv")) == 1
    table = A.run_grid(cells, SMOKE, data, tmp_path / "grid", **kw)
    assert (tmp_path / "grid" / "act_tactile" / "run" / "stage1" / "log.csv").read_text() == log  # not retrained
    rows = E.read_results(tmp_path / "grid" / "act_tactile" / "results.csv")
    assert len(rows) == 2 and len({r["seed"] for r in rows}) == 2  # finished, nothing counted twice
    avg = table[table.task == "average"].set_index("cell")
    assert list(avg.trials) == [2, 2] and set(avg.variant) == {"act", "act_tactile"}
    assert (avg.lo <= avg.rate).all() and (avg.rate <= avg.hi).all() and (avg.train_s > 0).all()
    n_all = len(A.data_subset(list((Path(data)).rglob("*.h5"))))
    assert avg.loc["act@50%", "episodes"] < n_all
    assert (tmp_path / "grid" / "act@50%" / "data.txt").is_file()
    # the correction study's table: gains recorded once, per-task counts and failure causes from the results
    from dtlib.eval.correction import correction_gain
    from dtlib.eval.offline import final_checkpoint
    from dtlib.policies import load_policy

    before = json.loads((tmp_path / "grid" / "act_tactile" / "cell.json").read_text())
    record = A.run_cell(cells[1], SMOKE, data, tmp_path / "grid", gain=True, **kw)
    for key in ("train_s", "train_call_s", "eval_s", "eval_call_s"):  # a rerun that did no work keeps the seconds
        assert record[key] == before[key] > 0
    assert (tmp_path / "grid" / "act_tactile" / "run" / "stage1" / "log.csv").read_text() == log  # still not retrained
    policy = load_policy(final_checkpoint(tmp_path / "grid" / "act_tactile" / "run"), preset="smoke",
                         inference="chunk")
    direct = correction_gain(policy, data, SMOKE).set_index("task").loc["all", "gain"]
    assert record["correction_gain"] == pytest.approx(direct, abs=1e-3)
    study = A.study_table(tmp_path / "grid", ["act@50%", "act_tactile"], SMOKE).set_index("cell")
    assert study.loc["act_tactile", "correction_gain"] == record["correction_gain"]
    assert pd.isna(study.loc["act@50%", "correction_gain"])  # never asked for
    assert list(study.successes) == list(avg.successes) and list(study.trials) == [2, 2]
    assert study.loc["act_tactile", "peg_in_hole"] == avg.loc["act_tactile", "successes"]
    assert study.loc["act_tactile", "changes"] == '{"train.lr": 0.001}'
    assert (study.dart_sigma_mm == SMOKE.sim.dart_sigma_mm).all() and (study.chunk == SMOKE.model.chunk).all()
    assert (study.expert == "exact").all()  # the smoke dataset's expert reads the true poses
    for _, row in study.iterrows():
        causes = [int(part.rsplit(" ", 1)[1]) for part in row.failures.split("; ") if part]
        assert sum(causes) == row.trials - row.successes
    with pytest.raises(ValueError, match="nope"):
        A.study_table(tmp_path / "grid", ["nope"], SMOKE)
    with pytest.raises(ValueError, match="results_pybullet.csv"):  # no PyBullet evaluation was written
        A.study_table(tmp_path / "grid", ["act_tactile"], SMOKE, results="results_pybullet.csv")


def test_a_cell_with_its_own_world_model_pretrains_it_once_and_trains_on_it(tmp_path):
    import torch

    from dtlib.eval.offline import final_checkpoint
    from dtlib.figures.ablations import plot_size_curve
    from dtlib.policies import load_policy

    with pytest.raises(ValueError, match="own_world_model needs a variant with touch"):
        A.Cell("x", "act", own_world_model=True)
    data = ensure_dataset(SMOKE, progress=False)
    small = {"tactile_dim": 16, "tactile_depth": 1, "tactile_heads": 2}
    cells = [A.Cell("vit_small", "act_tactile", model=small, own_world_model=True)]
    kw = {"tasks": "peg_in_hole", "trials": 1, "envs": 1, "threads": 1}
    table = A.run_grid(cells, SMOKE, data, tmp_path / "g", **kw)
    folder = tmp_path / "g" / "vit_small"
    encoder = folder / "world_model_tactile" / "encoder.pt"
    assert encoder.is_file()
    record = json.loads((folder / "cell.json").read_text())
    assert record["world_model_params"] == A.world_model_params(cells[0].preset(SMOKE))
    assert 0 < record["world_model_params"] < A.world_model_params(SMOKE) and record["pretrain_call_s"] > 0
    policy = load_policy(final_checkpoint(folder / "run"), preset="smoke", inference="chunk")
    vit = policy.model.policy.tactile.vit.state_dict()
    want = torch.load(encoder, map_location="cpu")
    assert vit.keys() == want.keys() and all(torch.equal(vit[k], want[k]) for k in want)  # W_φ is the cell's own
    stamp = encoder.stat().st_mtime_ns
    again = A.run_grid(cells, SMOKE, data, tmp_path / "g", **kw)
    assert encoder.stat().st_mtime_ns == stamp  # not pretrained twice
    assert json.loads((folder / "cell.json").read_text())["pretrain_call_s"] == record["pretrain_call_s"]
    pd.testing.assert_frame_equal(table, again)
    assert (table.world_model_params == record["world_model_params"]).all()
    plot_size_curve(table)
    with pytest.raises(ValueError, match="world_model_params"):
        plot_size_curve(table.assign(world_model_params=None))
    assert [A.world_model_params(c.preset(get_preset("cpu"))) for c in A.GRIDS["world_model_size"]] == sorted(
        A.world_model_params(c.preset(get_preset("cpu"))) for c in A.GRIDS["world_model_size"])


def _results(folder: Path, outcomes: dict[tuple[str, str, int], bool]) -> None:
    """A results CSV of `python -m dtlib evaluate` holding these (engine, task, seed) → success trials."""
    folder.mkdir(parents=True)
    rows = [{"engine": e, "task": t, "policy": "full", "checkpoint": "c", "inference": "chunk", "preset": "smoke",
             "base_seed": 0, "trial": i, "seed": s, "success": int(ok), "steps": 3,
             "failure": "" if ok else "dropped", "wall_s": 0.1}
            for i, ((e, t, s), ok) in enumerate(outcomes.items())]
    pd.DataFrame(rows, columns=list(E.COLUMNS)).to_csv(folder / "results.csv", index=False)


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=40))
def test_paired_tests_from_committed_trials_match_the_results_and_scipy(tmp_path_factory, pairs):
    from scipy.stats import binomtest

    root = tmp_path_factory.mktemp("paired")
    keys = [("mujoco" if i % 3 else "pybullet", "peg_in_hole" if i % 2 else "usb_insert", i) for i in range(len(pairs))]
    _results(root / "a", {k: a for k, (a, _) in zip(keys, pairs, strict=True)})
    _results(root / "ref", {k: b for k, (_, b) in zip(keys, pairs, strict=True)})
    trials = A.trials_table(root, ["ref", "a", "missing"])
    assert list(trials.columns) == list(A.TRIAL_COLUMNS) and len(trials) == 2 * len(pairs)
    assert (trials[trials.success == 0].failure == "dropped").all()
    committed = tmp_path_factory.mktemp("csv") / "trials.csv"  # what a study commits, read back
    trials.to_csv(committed, index=False)
    table = A.paired_from_trials(pd.read_csv(committed, keep_default_na=False), "ref", ["a", "missing"])
    assert table.equals(A.paired_to(root, "ref", ["a", "missing"]))
    a_only = sum(a and not b for a, b in pairs)
    b_only = sum(b and not a for a, b in pairs)
    row = table.iloc[0]
    assert (row.cell, row.paired_seeds, row.cell_only, row.reference_only) == ("a", len(pairs), a_only, b_only)
    want = binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
    assert row.p == pytest.approx(min(1.0, want))
    assert len(table) == 1  # a cell without results is left out
    with pytest.raises(ValueError, match="missing \\['seed'"):
        A.paired_from_trials(trials.drop(columns=["seed"]), "ref", ["a"])
    (root / "a" / "results.csv").rename(root / "a" / "results_pybullet.csv")  # a second engine's file
    both = A.trials_table(root, ["a"], results=("results.csv", "results_pybullet.csv"))
    assert both.drop(columns="cell").equals(trials[trials.cell == "a"].drop(columns="cell").reset_index(drop=True))


def test_a_bar_grid_writes_its_figure_and_its_paired_table(tmp_path):
    from dataclasses import asdict

    from dtlib.figures.ablations import write_bars_and_paired

    for name, wins in (("full", (True, False, False)), ("other", (True, True, True))):
        _results(tmp_path / name, {("mujoco", "peg_in_hole", s): ok for s, ok in enumerate(wins)})
        (tmp_path / name / A.CELL_JSON).write_text(json.dumps({"cell": asdict(A.Cell(name))}))
    table = A.grid_table(tmp_path, ["full", "other"])
    paired = write_bars_and_paired(table, tmp_path, "full", "t", tmp_path, "08_x")
    assert (tmp_path / "08_x.png").stat().st_size > 0
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "08_x_paired.csv"), paired)
    assert paired.equals(A.paired_to(tmp_path, "full", ["full", "other"]))
    assert (paired.cell_only.iloc[0], paired.reference_only.iloc[0]) == (2, 0)


def test_the_experts_label_names_its_search_and_estimate():
    assert A.expert_label({}) == "exact"
    assert A.expert_label({"expert_far_sigma_mm": 5.0, "expert_near_sigma_mm": 1.0}) == "servo, 5 / 1 mm"
    spiral = {"expert_search": True, "expert_far_sigma_mm": 5.0, "expert_near_sigma_mm": 2.0}
    assert A.expert_label(spiral) == "spiral, 5 / 2 mm"
    assert A.expert_label({**spiral, "expert_touch": True}) == "touch, 5 / 2 mm"
    assert A.expert_label({**spiral, "expert_touch": True, "gel_elastic_shear": True, "gel_elastic_normal": True}) \
        == "touch, 5 / 2 mm; gel shear+normal"


def test_a_grid_table_on_the_first_trials_counts_only_those(tmp_path):
    from dataclasses import asdict

    from dtlib.eval.stats import wilson

    wins = (True, False, True, True, False, False)  # trials 0 … 5 of one task
    root = tmp_path
    _results(root / "c", {("mujoco", "usb_insert", s): ok for s, ok in enumerate(wins)})
    (root / "c" / A.CELL_JSON).write_text(json.dumps({"cell": asdict(A.Cell("c"))}))
    for below in (1, 4, 6, None):
        table = A.grid_table(root, ["c"], trials_per_task=below).set_index("task")
        kept = wins[:below]
        assert (table.loc["average", "trials"], table.loc["average", "successes"]) == (len(kept), sum(kept))
        assert (table.loc["usb_insert", "lo"], table.loc["usb_insert", "hi"]) == pytest.approx(wilson(sum(kept),
                                                                                                   len(kept)))
        trials = A.trials_table(root, ["c"], trials_per_task=below)  # the same first trials, for paired tests
        assert list(trials.success.astype(bool)) == list(kept)

"""dtlib.eval.steps: closed-loop success of every training snapshot of a run, resumable, with the logged
validation loss beside it."""

from dataclasses import replace

import pandas as pd
import pytest
from conftest import tiny_act_run

from dtlib.core.config import get_preset
from dtlib.data.generate import ensure_dataset
from dtlib.eval import evaluate as E
from dtlib.eval.stats import wilson
from dtlib.eval.steps import ensure_snapshot_run, snapshot_folders, success_vs_steps
from dtlib.figures.ablations import plot_success_vs_steps
from dtlib.train.policy import TrainerOptions

SMOKE = get_preset("smoke")
SHORT = replace(SMOKE, sim=replace(SMOKE.sim, max_steps=12))  # a learned policy's trials in seconds

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def snap_run(tmp_path_factory):
    """A two-step `act` run with a snapshot after each step and a validation at step 2."""
    return tiny_act_run(tmp_path_factory.mktemp("steps"), snapshot_every=1)[1]


def test_every_snapshot_is_evaluated_on_the_same_seeds_and_a_rerun_resumes(snap_run, tmp_path):
    assert [s for s, _ in snapshot_folders(snap_run)] == [1, 2]
    out = tmp_path / "steps"
    table = success_vs_steps(snap_run, "mujoco", "peg_in_hole,usb_insert", trials=2, out=out, preset=SHORT, envs=2)
    assert list(table.step.unique()) == [1, 2]
    assert sorted(p.name for p in out.iterdir()) == ["step_000001.csv", "step_000002.csv"]
    seeds = {}
    for step in (1, 2):
        rows = pd.DataFrame(E.read_results(out / f"step_{step:06d}.csv"))
        assert len(rows) == 4
        seeds[step] = sorted(zip(rows.task, rows.seed, strict=True))
        avg = table[(table.step == step) & (table.task == "average")].iloc[0]
        k = int(rows.success.sum())
        assert (avg.successes, avg.trials) == (k, 4)
        assert (avg.lo, avg.hi) == pytest.approx(wilson(k, 4))
        assert set(table[table.step == step].task) == {"peg_in_hole", "usb_insert", "average"}
    assert seeds[1] == seeds[2]  # paired: every snapshot on the same evaluation seeds
    log = pd.read_csv(snap_run / "stage1" / "log.csv")
    val2 = float(log[(log.split == "val") & (log.step == 2)].loss.iloc[0])
    assert table[table.step == 2].val_loss.iloc[0] == pytest.approx(val2)
    assert table[table.step == 1].val_loss.isna().all()  # no validation was logged at step 1
    before = {p.name: p.read_text() for p in out.iterdir()}
    again = success_vs_steps(snap_run, "mujoco", "peg_in_hole,usb_insert", trials=2, out=out, preset=SHORT, envs=2)
    assert {p.name: p.read_text() for p in out.iterdir()} == before  # nothing rerun, nothing appended
    pd.testing.assert_frame_equal(again, table)
    fig = plot_success_vs_steps({"act": table})
    (line,) = fig.axes[0].get_lines()
    avg = table[table.task == "average"]
    assert list(line.get_xdata()) == [1, 2] and list(line.get_ydata()) == list(avg.rate * 100)
    with pytest.raises(ValueError, match="tables must map"):
        plot_success_vs_steps({})


def test_a_finished_snapshot_run_is_kept_and_bad_counts_are_named(snap_run):
    before = {p: p.stat().st_mtime_ns for p in snap_run.rglob("*") if p.is_file()}
    ensure_snapshot_run("act", SMOKE, ensure_dataset(SMOKE, progress=False), snap_run, steps=2, snapshots=2,
                        options=TrainerOptions(val_every=2, val_batches=1), world_model=snap_run / "no_world_model",
                        cache_root=snap_run.parent / "cache", progress=False, threads=1)
    assert {p: p.stat().st_mtime_ns for p in snap_run.rglob("*") if p.is_file()} == before  # done: nothing redone
    with pytest.raises(ValueError, match="snapshots in"):
        ensure_snapshot_run("act", SMOKE, "x", snap_run, steps=2, snapshots=3)


def test_a_run_without_snapshots_is_named(tmp_path):
    with pytest.raises(ValueError, match="no snapshots in .*snapshot_every"):
        snapshot_folders(tmp_path / "nothing")
    with pytest.raises(ValueError, match="stage must be 1 or 2"):
        snapshot_folders(tmp_path, stage=3)

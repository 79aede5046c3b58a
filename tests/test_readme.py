"""The README's generated results tables (dtlib.eval.readme) agree with the committed figures/*.csv."""

from pathlib import Path

import pandas as pd
import pytest

from dtlib.core.paths import figures_dir
from dtlib.eval import readme as R

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_matches_the_csvs():
    text = (ROOT / "README.md").read_text()
    names = [m["name"] for m in R.MARK.finditer(text)]
    assert {"table_mujoco", "table_pybullet", "action_errors"} <= set(names)
    assert R.stale(text, figures_dir("cpu")) == [], "run `python -m dtlib readme` after rerunning the notebooks"


def test_a_changed_csv_makes_its_block_stale_and_render_fixes_it(tmp_path):
    pd.DataFrame({"policy": ["expert", "act (chunk)"], "average": ["100 % [91–100] 40", "0 % [0–9] 40"]}).to_csv(
        tmp_path / "07_table_mujoco.csv", index=False)
    text = "intro\n<!-- csv:table_mujoco -->\n| old |\n<!-- /csv:table_mujoco -->\n<!-- csv:paired -->\nx\n" \
           "<!-- /csv:paired -->\nend\n"
    assert R.stale(text, tmp_path) == ["table_mujoco"]  # paired: no CSV here, left alone
    new, missing = R.render(text, tmp_path)
    assert missing == ["paired"] and R.stale(new, tmp_path) == []
    assert "| row | average |\n|---|---|\n| expert | 100 % [91–100] 40 |" in new
    assert new.startswith("intro\n") and new.endswith("<!-- /csv:paired -->\nend\n")
    with pytest.raises(ValueError, match="README block must be one of"):
        R.block("nope", tmp_path)


def test_probe_and_forecast_blocks_bold_only_what_their_rule_says(tmp_path):
    pd.DataFrame({"target": ["slip_direction", "in_hand_offset", "slip_direction"],
                  "probe": ["ridge", "ridge", "attentive"],
                  "pretrained": [0.8, 0.6, 0.9], "random": [0.7, 0.61, 0.1], "gain_lo": [0.01, -0.02, 0.5],
                  "gain_hi": [0.2, 0.01, 0.9]}).to_csv(tmp_path / "05_probe_gains.csv", index=False)
    lines = R.block("probes", tmp_path).splitlines()
    assert lines[2] == "| tactile: slip direction | **0.800** | 0.700 | +0.010 … +0.200 |  |"  # interval clears 0
    assert lines[3] == "| tactile: in-hand offset (both gels touching) | 0.600 | 0.610 | -0.020 … +0.010 |  |"
    assert len(lines) == 4  # the attentive probe's row is not the ridge table's
    rows = [(1, 2, "pretraining", "tactile", 10.0, 12.0), (1, 2, "frozen", "tactile", 11.0, 12.0),
            (1, 2, "pretraining", "rgb", 3.0, 2.0), (1, 2, "frozen", "rgb", 2.5, 2.0)]
    pd.DataFrame(rows, columns=["horizon", "horizon_steps", "predictor", "modality", "pred_error", "copy_error"]
                 ).to_csv(tmp_path / "05_forecast.csv", index=False)
    line = R.block("forecast", tmp_path).splitlines()[2]
    assert line == "| 1 (2) | **10.0** / 11.0 / 12.0 | 3.00 / 2.50 / 2.00 |"  # RGB: neither beats copying


def test_bench_figures_are_recorded_per_bench_and_rendered(tmp_path):
    from dtlib.core import throughput as T

    T.record("generate", {"mujoco_steps_per_s_per_core": 83.2, "pybullet_steps_per_s_per_core": 38.0}, tmp_path)
    T.record("train", {"stage1_samples_per_s": 170.0}, tmp_path)
    T.record("generate", {"mujoco_steps_per_s_per_core": 90.0}, tmp_path)  # a rerun replaces that bench's rows
    df = T.read(tmp_path / T.FILE)
    assert sorted(zip(df["bench"], df["metric"], df["value"], strict=True)) == [
        ("generate", "mujoco_steps_per_s_per_core", 90.0), ("train", "stage1_samples_per_s", 170.0)]
    lines = R.block("throughput", tmp_path).splitlines()
    assert lines[2].startswith("| MuJoCo generation, synchronized steps/s per core, all in | 90 | ≥ 200 | "
                               "`bench/generate.py` |")
    assert len(lines) == 4  # the figures that were measured, in the table's order
    with pytest.raises(ValueError, match="numbers"):
        T.record("train", {"x": "fast"}, tmp_path)
    (tmp_path / T.FILE).write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="expected columns"):
        T.read(tmp_path / T.FILE)


def test_the_reproduce_block_shows_each_stages_latest_run_and_their_sum(tmp_path):
    rows = [("06_x.py", "cpu", "k1", "ran", "2026-12-16T22:39:00", 172.3),
            ("02_y.py", "cpu", "k2", "ran", "2026-12-20T10:00:00", 600.0),
            ("06_x.py", "cpu", "k3", "ran", "2026-12-21T17:00:00", 1500.0),  # a later run replaces the earlier
            ("02_y.py", "cpu", "k2", "skipped", "2026-12-21T18:00:00", 0.0),  # a skip is no measurement
            ("05_z.py", "cpu", "k4", "failed", "2026-12-21T18:00:00", 9.0)]
    pd.DataFrame(rows, columns=["notebook", "preset", "key", "status", "started", "wall_s"]
                 ).to_csv(tmp_path / "reproduce.csv", index=False)
    assert R.block("reproduce", tmp_path).splitlines()[2:] == [
        "| 02_y | 10.0 min (600 s) | 2026-12-20 |", "| 06_x | 25.0 min (1500 s) | 2026-12-21 |",
        "| **sum** | **35.0 min** |  |"]


def test_the_training_block_shows_each_runs_time_and_best_validation(tmp_path):
    cols = ["run", "stage", "step", "split", "lr", "loss", "l1", "kl", "hsa", "world", "grad_norm", "wall_s"]
    rows = [("act", 1, 1, "train", 0, 9.0, 3.0, 0, None, None, 1, 0.5), ("act", 1, 2, "val", 0, 2.0, 1.5, 0, None, None,
            None, 60.0), ("act", 1, 4, "val", 0, 2.5, 1.2, 0, None, None, None, 120.0),  # best = lowest loss
            ("full", 2, 3, "val", 0, 1.0, 0.9, 0, 0.1, 0.2, None, 180.0)]
    pd.DataFrame(rows, columns=cols).to_csv(tmp_path / "06_loss_curves.csv", index=False)
    assert R.block("training", tmp_path).splitlines()[2:] == [
        "| `act` | 1 | 4 | 120 s | 1.500 |", "| `full` | 2 | 3 | 180 s | 0.900 |",
        "| **the five** |  |  | **5.0 min** |  |"]


def test_the_design_block_shows_each_cells_tasks_pool_and_paired_test(tmp_path):
    from dtlib.eval.stats import wilson

    rows = []
    for cell, choice, per in (("ref", "full (reference)", (2, 1)), ("c", "N=1", (0, 3))):
        for task, k in zip(("peg_in_hole", "gear_assembly", "average"), (*per, sum(per)), strict=True):
            n = 60 if task == "average" else 30
            lo, hi = wilson(k, n)
            rows.append({"cell": cell, "choice": choice, "task": task, "successes": k, "trials": n, "lo": lo,
                         "hi": hi, "train_s": 600.4})
    pd.DataFrame(rows).to_csv(tmp_path / "08_design_dart.csv", index=False)
    pd.DataFrame([{"cell": "c", "reference": "ref", "paired_seeds": 60, "cell_only": 2, "reference_only": 2, "p": 1.0,
                   "verdict": "no measurable difference"}]).to_csv(tmp_path / "08_design_dart_paired.csv", index=False)
    table = R.block("design_dart", tmp_path)
    lo, hi = wilson(3, 60)
    assert f"| full (reference) | 2 / 30 | 1 / 30 | 3 / 60 ({100 * lo:.1f}–{100 * hi:.1f} %) |  | 600 |" in table
    assert "| N=1 | 0 / 30 | 3 / 30 | 3 / 60 " in table and "| 2–2, p = 1, no measurable difference | 600 |" in table


def test_the_stage2_control_block_shows_each_rows_count_interval_and_tasks(tmp_path):
    pd.DataFrame({"engine": ["mujoco"], "train_seed": [1], "row": ["dream_only (chunk, draft)"], "successes": [7],
                  "trials": [200], "wilson_lo": [0.017], "wilson_hi": [0.0706], "peg_in_hole": [1], "usb_insert": [0],
                  "gear_assembly": [6], "tool_stabilization": [0]}).to_csv(tmp_path / "07_stage2_control.csv",
                                                                            index=False)
    text = R.block("stage2_control", tmp_path)
    assert "| engine | training seed | row | successes [Wilson 95 %] | per task (peg / usb / gear / tool) |" in text
    assert "| mujoco | 1 | dream_only (chunk, draft) | 7 / 200 [1.7–7.1 %] | 1 / 0 / 6 / 0 |" in text


def test_the_retrained_block_shows_both_counts_the_discordant_pairs_and_the_machine(tmp_path):
    row = {"cell": "act_x", "reference": "committed", "paired_seeds": 200, "cell_only": 3, "reference_only": 10,
           "p": 0.0923, "verdict": "no measurable difference", "train_seed": 0, "committed_successes": 11,
           "here_successes": 4}
    pd.DataFrame([{**row, "here_cpu": "AMD EPYC", "here_precision": "fp32"}]).to_csv(
        tmp_path / "07_fit_aux_retrained.csv", index=False)
    pd.DataFrame([row]).to_csv(tmp_path / "07_stage2_control_rebuild.csv", index=False)  # no machine columns
    head = "| cell | training seed | retrained on | committed → retrained | committed only / retrained only |"
    assert head in R.block("fit_aux_retrained", tmp_path)
    assert "| act_x | 0 | AMD EPYC / fp32 | 11 → 4 / 200 | 10 / 3 | 0.092 |" in R.block("fit_aux_retrained", tmp_path)
    assert "| act_x | 0 | — | 11 → 4 / 200 | 10 / 3 | 0.092 |" in R.block("stage2_control_rebuild", tmp_path)

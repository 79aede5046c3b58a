"""Every numbered notebook: its pair is in sync, committed without outputs, and it runs on smoke and writes
the figures and CSVs it must, fresh and non-empty.

The notebooks run in order (01 → 09) in one kernel each, all with the same temporary data root
(`DTLIB_DATA`, one folder for the whole session): later notebooks reuse the datasets and world models earlier
ones built, and nothing already in `data/` can make them pass.
"""

import csv
import re
import time
from pathlib import Path

import numpy as np
import pytest

from dtlib.core.paths import BUILD, figures_dir
from dtlib.notebooks import list_notebooks, pair_problems, run_notebook

NOTEBOOKS = list_notebooks()

# What each notebook writes to build/figures-smoke/ on the smoke preset (read from its `FIG / ...` lines).
OUTPUTS = {
    "01": ["01_arm_configurations.png", "01_camera_frusta.png", "01_sensor_boxes_and_tokens.png",
           "01_patch_size_14_vs_16.png"],
    "02": ["02_task_suite.png", "02_keyframes.png", "02_three_scales.png", "02_touch_probe.csv",
           "02_touch_probe.png"],
    "03": ["03_calibration.png", "03_pipeline.png", "03_gallery.png", "03_slip.png", "03_noise.png", "03_shadows.png",
           "03_pybullet_twins_peg_in_hole.png", "03_pybullet_twins_tool_stabilization.png", "03_pybullet_gap.csv",
           "03_pybullet_probe_transfer.csv", "03_pybullet_gap.png", "03_pybullet_composition.png"],
    "04": ["04_three_views.png", "04_token_rules.png", "04_hsa_loss.png", "04_similarity_heatmaps.png"],
    "05": ["05_training.png", "05_mask_temporal.png", "05_mask_spatial.png", "05_probes.csv", "05_probe_gains.csv",
           "05_probes_pixels.csv", "05_drift.csv", "05_probes_finetune.csv", "05_forecast.csv", "05_forecast.png",
           "05_heatmaps.png", "05_predictions.png"],
    "06": ["06_loss_curves.csv", "06_loss_curves.png", "06_hsa_hit_rate.csv", "06_hsa_maps.png", "06_dream_trace.png",
           "06_dream_retrieval.png", "06_action_errors.csv", "06_action_errors.png", "06_dream_errors.csv"],
    "07": ["07_summary.csv", "07_table_mujoco.csv", "07_table_pybullet.csv", "07_paired.csv", "07_success_mujoco.png",
           "07_success_pybullet.png", "07_failures_mujoco.png", "07_failures_pybullet.png", "07_chunk_vs_ensemble.csv",
           "07_success_vs_steps.csv", "07_success_vs_steps.png", "07_videos.csv"],
    "08": ["08_design.csv", "08_data.csv", "08_design_paired.csv", "08_design.png", "08_data.png", "08_times.csv",
           "08_world_model_size.csv", "08_world_model_size.png", "08_world_model_target.csv",
           "08_world_model_target.png", "08_world_model_target_paired.csv"],
    "09": ["09_scene.png", "09_action_paths.png"],
}
# Written on the other presets only: the side-by-side with the taxim reference is skipped on smoke.
NOT_ON_SMOKE = {"03": ["03_reference.png", "03_reference_agreement.csv"]}
# Screenshots need a Chromium; without one notebook 09 says so and takes none.
NEEDS_CHROMIUM = {"09_scene.png", "09_action_paths.png"}
# What a notebook leaves in the session's data root (`DTLIB_DATA`/smoke/) when it has run: proof that its kernel
# read and wrote there (a notebook run alone builds what it needs, so each holds after its own run too).
DATA_WRITTEN = {"02": ["mujoco/*/*.h5"], "03": ["pybullet/*/*.h5", "hybrid.txt"],
                "05": ["world_model_tactile/encoder.pt", "world_model_rgb/encoder.pt"],
                "06": ["policies/*/stage*/best/policy.json"],
                "07": ["eval/results.csv", "policies_steps/act/stage1/snapshots/step_*/policy.json"],
                "08": ["ablations/*/*/cell.json"]}
MTIME_SLACK_S = 0.5  # file timestamps come from a coarser clock than time.time()


@pytest.fixture(scope="session")
def smoke_data_root(tmp_path_factory) -> Path:
    """One empty data root for every notebook of the session (the kernels' `DTLIB_DATA`)."""
    return tmp_path_factory.mktemp("dtlib_data")


def expected_outputs(number: str) -> list[str]:
    names = OUTPUTS.get(number, [])
    if NEEDS_CHROMIUM & set(names):
        from dtlib.viewer.browser import find_chromium

        if find_chromium() is None:
            names = [n for n in names if n not in NEEDS_CHROMIUM]
    return names


def check_png(path: Path) -> None:
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 10 and img.shape[1] > 10, f"{path.name}: image of shape {img.shape}"
    rgb = np.asarray(img[..., :3], dtype=np.float64)
    assert np.ptp(rgb) > 0.05, f"{path.name} is blank (one colour)"
    assert (np.abs(rgb - rgb[0, 0]).max(-1) > 0.05).mean() > 0.001, f"{path.name} is almost blank"


def check_csv(path: Path) -> None:
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    assert rows and any(c.strip() for c in rows[0]), f"{path.name} has no header"
    assert len(rows) >= 2 and any(c.strip() for c in rows[1]), f"{path.name} has a header but no row"
    assert all(len(r) == len(rows[0]) for r in rows), f"{path.name}: rows of different lengths"


def test_there_are_notebooks():
    assert NOTEBOOKS, "no numbered notebooks found"


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_pair_in_sync(py):
    assert pair_problems(py) == []


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_output_list_matches_the_source(py):
    """Every literal `FIG / "NN_….png|csv"` of the source is listed above (f-string names are listed by hand)."""
    number = py.name[:2]
    written = set(re.findall(r'FIG / "([^"{}]+\.(?:png|csv))"', py.read_text()))
    listed = set(OUTPUTS.get(number, [])) | set(NOT_ON_SMOKE.get(number, []))
    assert written <= listed, f"{py.name} writes {sorted(written - listed)}, not listed in OUTPUTS"
    assert all(name.startswith(number + "_") for name in listed)


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_runs_on_smoke(py, smoke_data_root):
    start = time.time()
    out = run_notebook(py, "smoke", BUILD / "executed-smoke", env={"DTLIB_DATA": str(smoke_data_root)})
    assert out.is_file() and out.stat().st_mtime >= start - MTIME_SLACK_S
    fig = figures_dir("smoke")
    names = expected_outputs(py.name[:2])
    missing = [n for n in names if not (fig / n).is_file()]
    assert not missing, f"{py.name} did not write {missing} to {fig}"
    stale = [n for n in names if (fig / n).stat().st_mtime < start - MTIME_SLACK_S]
    assert not stale, f"{py.name}: {stale} in {fig} are older than this run"
    for name in names:
        path = fig / name
        assert path.stat().st_size > 0, f"{name} is empty"
        (check_png if path.suffix == ".png" else check_csv)(path)
    for pattern in DATA_WRITTEN.get(py.name[:2], []):
        assert any((smoke_data_root / "smoke").glob(pattern)), f"{py.name} wrote no {pattern} under {smoke_data_root}"

"""Cross-engine gap measures against constructed references: onset, identical episodes, pairing by seed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import fake_episode

from dtlib.core.se3 import mat_to_quat
from dtlib.data.episode import write_episode
from dtlib.data.generate import episode_name
from dtlib.eval import cross_engine as ce
from dtlib.sim.observer import tactile_rgb
from dtlib.sim.tasks import fixture_transform, sample_episode


def _descending(task: str, seed: int, T: int = 30, meet: int = 17):
    """Object poses of a held object descending 1 mm per step onto its fixture, meeting it at step `meet`."""
    spec = sample_episode(task, seed)
    F = fixture_transform(spec)
    poses = np.zeros((T, 2, 7), dtype=np.float32)
    for t in range(T):
        z = (meet - t) * 0.001  # height of the insertion end above the fit's top (stabilization: vertex above pen)
        H = F.copy()
        if task == "tool_stabilization":
            h = spec.variant.held.shapes[0].size[0]
            top = F @ np.array([0, 0, 2 * spec.variant.fixture.shapes[0].size[1], 1.0])
            H = np.eye(4)
            H[:3, 3] = top[:3] + np.array([0, 0, h + z])
        else:
            H[:3, 3] = F[:3, 3] + F[:3, 2] * z
        poses[t, 0] = np.r_[H[:3, 3], mat_to_quat(H[:3, :3])]
        poses[t, 1] = np.r_[F[:3, 3], mat_to_quat(F[:3, :3])]
    return poses


@pytest.mark.parametrize("task", ["peg_in_hole", "gear_assembly", "tool_stabilization"])
def test_contact_onset_is_the_step_the_object_meets_the_fixture(task):
    arrays = {"privileged/object_pose": _descending(task, 3)}
    assert ce.contact_onset(arrays, {"task": task, "seed": 3}) == 17
    arrays = {"privileged/object_pose": _descending(task, 3, T=10)}  # never reaches it
    assert ce.contact_onset(arrays, {"task": task, "seed": 3}) is None


def _clean(T=9, seed=0, engine="mujoco"):
    arrays, attrs = fake_episode(T=T, seed=seed, h=16, w=20, engine=engine)
    arrays["obs/tactile_rgb"] = tactile_rgb(arrays["obs/tactile_depth"], arrays["obs/tactile_shear"])
    arrays["privileged/object_pose"] = _descending("peg_in_hole", attrs["seed"], T=T, meet=4)
    return arrays, attrs


def test_identical_episodes_have_no_gap():
    arrays, attrs = _clean()
    row = ce.pair_gap(arrays, attrs, arrays, attrs)
    for key in ("ee_rmse_mm", "ee_max_mm", "ee_rmse_precontact_mm", "depth_mad_mm", "tactile_rgb_mad",
                "tactile_rgb_mad_clean", "tactile_rgb_mad_noise_only"):
        assert row[key] == 0.0, key
    assert row["onset_mujoco"] == row["onset_pybullet"] == 4 and row["onset_diff_steps"] == 0


def test_gap_measures_known_offsets():
    a, attrs = _clean()
    b = {k: v.copy() for k, v in a.items()}
    b["obs/ee_pose"][:, 0] += 0.003  # 3 mm along x at every step
    b["obs/tactile_depth"] = b["obs/tactile_depth"] + 0.25
    b = dict(b, **{"obs/ee_pose": np.concatenate([b["obs/ee_pose"], b["obs/ee_pose"][-2:]])})  # longer episode
    row = ce.pair_gap(a, attrs, b, attrs)
    assert row["ee_rmse_mm"] == pytest.approx(3.0, rel=1e-4) and row["ee_max_mm"] == pytest.approx(3.0, rel=1e-4)
    assert row["steps_pybullet"] == row["steps_mujoco"] + 2
    assert row["depth_mad_mm"] == pytest.approx(0.25, rel=1e-4)
    with pytest.raises(ValueError, match="share task and seed"):
        ce.pair_gap(a, attrs, b, dict(attrs, seed=attrs["seed"] + 1))


def test_paired_files_match_seeds_present_in_both(tmp_path):
    for engine, seeds in (("mujoco", (5, 7, 9)), ("pybullet", (7, 9, 11))):
        folder = tmp_path / engine / "peg_in_hole"
        folder.mkdir(parents=True)
        for i, s in enumerate(seeds):
            arrays, attrs = fake_episode(T=2, seed=s, engine=engine)
            write_episode(folder / episode_name("peg_in_hole", 0, i), arrays, attrs)
    pairs = ce.paired_files(tmp_path, tmp_path, "peg_in_hole")
    assert [(a.parent.parent.name, b.parent.parent.name) for a, b in pairs] == [("mujoco", "pybullet")] * 2
    from dtlib.data.hybrid import read_attrs

    assert [read_attrs(a)["seed"] for a, _ in pairs] == [7, 9] == [read_attrs(b)["seed"] for _, b in pairs]
    assert len(ce.paired_files(tmp_path, tmp_path, "peg_in_hole", max_pairs=1)) == 1
    with pytest.raises(ValueError, match="no seed of task 'usb_insert'"):
        ce.gap_table(tmp_path, tmp_path, ["usb_insert"])


def test_summary_averages_and_skips_missing_onsets():
    rows = [{"task": "a", "seed": 1, "variant": "", "x": 1.0, "onset_diff_steps": None},
            {"task": "a", "seed": 2, "variant": "", "x": 3.0, "onset_diff_steps": 2},
            {"task": "b", "seed": 3, "variant": "", "x": 5.0, "onset_diff_steps": None}]
    s = ce.summarize(rows)
    assert s[0] == {"task": "a", "pairs": 2, "x": 2.0, "onset_diff_steps": 2.0}
    assert s[1]["x"] == 5.0 and math.isnan(s[1]["onset_diff_steps"])

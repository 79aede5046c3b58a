"""dtlib.eval.contact_probe: the frames where the face blocks the object, the fit's offset in the flange frame
(checked against scipy's Rotation), the direction score, and a probe that must find a planted linear signal."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dtlib.eval.contact_probe import blocked_steps, contact_frames, contact_probe, direction_hit, fit_in_flange
from dtlib.eval.touch_probe import ProbeData


def _pose7(R: Rotation, p) -> np.ndarray:
    x, y, z, w = R.as_quat()
    return np.array([*p, w, x, y, z])


def _episode(rel_xyz: np.ndarray, flange_yaw: float = 0.0, force: float = 3.0) -> dict[str, np.ndarray]:
    """A fixture at (0.4, 0.1, 0.05) turned 0.5 rad; the held object at `rel_xyz` in its frame."""
    Rf = Rotation.from_euler("z", 0.5)
    centre = np.array([0.4, 0.1, 0.05])
    fix = _pose7(Rf, centre)
    held = [_pose7(Rf, centre + Rf.apply(r)) for r in rel_xyz]
    T = len(rel_xyz)
    return {"privileged/object_pose": np.stack([np.stack([h, fix]) for h in held]).astype(np.float32),
            "privileged/contact_force": np.full((T, 2), force, np.float32),
            "obs/ee_pose": np.tile(_pose7(Rotation.from_euler("xz", [np.pi, flange_yaw]), [0.4, 0.1, 0.2]),
                                   (T, 1)).astype(np.float32)}


def test_blocked_steps_are_the_ones_resting_on_the_face_beside_the_fit():
    rel = np.array([[0.003, 0, 0.02],     # above the face
                    [0.003, 0, 0.001],    # resting beside the fit: blocked
                    [0.0015, 0.0, -0.001],  # at the face, 1.5 mm off: blocked
                    [0.0002, 0.0, 0.0],   # on the axis (inside the clearance): entering, not blocked
                    [0.0, 0.0, -0.01]])   # inside the fit
    ep = _episode(rel)
    assert blocked_steps(ep, clearance=0.0008).tolist() == [1, 2]
    ep["privileged/contact_force"][2] = (3.0, 0.1)  # one gel lost the object: not held
    assert blocked_steps(ep, clearance=0.0008).tolist() == [1]


@pytest.mark.parametrize("yaw", [0.0, 0.9, -2.5])
def test_the_fit_offset_is_given_in_the_flange_frame(yaw):
    rel = np.array([[0.002, -0.001, 0.001], [-0.0015, 0.0005, 0.0]])
    ep = _episode(rel, flange_yaw=yaw)
    got = fit_in_flange(ep, np.arange(2))
    # the fit minus the object, in the base frame, then in the flange's
    base = -Rotation.from_euler("z", 0.5).apply(rel)
    flange = Rotation.from_euler("xz", [np.pi, yaw])
    want = flange.inv().apply(base)[:, :2]
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_direction_hit_counts_directions_within_45_degrees():
    true = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [-1.0, 0.0]])
    pred = np.array([[5.0, 4.0], [0.1, -1.0], [1.0, 0.2], [-1.0, -0.9]])  # 39°, 174°, 34°, 42°
    assert direction_hit(pred, true) == pytest.approx(0.75)


def test_the_probe_finds_a_planted_signal_and_not_a_missing_one():
    rng = np.random.default_rng(0)
    n_ep, per = 30, 12
    y = rng.normal(0, 1.5, (n_ep * per, 2))
    signal = np.c_[y @ rng.normal(size=(2, 6)), rng.normal(size=(len(y), 4))] + 0.05 * rng.normal(size=(len(y), 10))
    noise = rng.normal(size=(len(y), 10))
    data = ProbeData({"tactile": signal, "wrist_rgb": noise}, y, np.repeat(np.arange(n_ep), per), "peg_in_hole",
                     np.full(len(y), "round"))
    rows = {r["source"]: r for r in contact_probe(data, sources=("tactile", "wrist_rgb"))}
    assert rows["tactile"]["rmse_mm"] < 0.2 * rows["tactile"]["rmse_mean_baseline_mm"]
    assert rows["tactile"]["direction_hit"] > 0.9
    assert rows["wrist_rgb"]["rmse_mm"] > 0.9 * rows["wrist_rgb"]["rmse_mean_baseline_mm"]
    with pytest.raises(ValueError, match="source"):
        contact_probe(data, sources=("sonar",))


def test_episodes_that_never_rest_on_the_face_are_refused_by_name():
    ep = _episode(np.array([[0.0, 0.0, 0.02], [0.0, 0.0, -0.01]]))
    with pytest.raises(ValueError, match="expert-search touch"):
        contact_frames([(ep, {"task": "peg_in_hole"})], clearance=0.0008)
    with pytest.raises(ValueError, match="stride"):
        contact_frames([], clearance=0.0008, stride=0)


def test_shear_moments_sum_the_flow_and_its_twist():
    from dtlib.eval.contact_probe import shear_moments

    h, w, field = 6, 8, (6.0, 8.0)  # 1 mm pixels
    y, x = np.mgrid[0:h, 0:w] + 0.5
    x, y = x - w / 2, y - h / 2
    u = np.zeros((1, 2, h, w, 2))
    u[0, 0] = (0.1, -0.2)  # gel 0: a uniform translation
    u[0, 1, ..., 0], u[0, 1, ..., 1] = -0.01 * y, 0.01 * x  # gel 1: a rigid twist of 0.01 rad
    got = shear_moments(u, field).reshape(2, 3)
    np.testing.assert_allclose(got[0], [0.1 * h * w, -0.2 * h * w, 0.0], atol=1e-9)
    np.testing.assert_allclose(got[1], [0.0, 0.0, 0.01 * (x**2 + y**2).sum()], atol=1e-9)


def test_the_cli_names_a_folder_without_episodes_and_bad_tasks(tmp_path, capsys):
    from dtlib.cli import main

    out = tmp_path / "probe.csv"
    assert main(["contact-probe", "--data", str(tmp_path), "--task", "peg_in_hole", "--out", str(out)]) == 2
    assert "peg_in_hole does not exist" in capsys.readouterr().err and not out.exists()
    (tmp_path / "peg_in_hole").mkdir()
    assert main(["contact-probe", "--data", str(tmp_path), "--task", "peg_in_hole", "--out", str(out)]) == 2
    assert "needs at least 2 episodes" in capsys.readouterr().err and not out.exists()
    assert main(["contact-probe", "--data", str(tmp_path), "--task", "tool_stabilization", "--out", str(out)]) == 2
    assert "task must be one of" in capsys.readouterr().err

"""dtlib.eval.trace.approach_offsets: the lateral distance from the fit's axis at a height above the fixture,
checked against poses built with scipy's Rotation (an independent construction of the frames)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dtlib.eval.trace import approach_offsets


def _pose7(R: Rotation, p) -> np.ndarray:
    x, y, z, w = R.as_quat()
    return np.array([*p, w, x, y, z])


def _episode(yaw: float, centre, offsets_xy: np.ndarray, heights: np.ndarray) -> dict[str, np.ndarray]:
    """A held object at `offsets_xy` / `heights` in the frame of a fixture at `centre` turned by `yaw`."""
    R = Rotation.from_euler("z", yaw)
    fixture = _pose7(R, centre)
    held = [_pose7(R, np.asarray(centre) + R.apply([x, y, z])) for (x, y), z in zip(offsets_xy, heights, strict=True)]
    return {"privileged/object_pose": np.stack([np.stack([h, fixture]) for h in held])}


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-3.0, 3.0), cx=st.floats(-0.5, 0.5), cy=st.floats(-0.5, 0.5), k=st.integers(1, 18))
def test_offsets_are_read_in_the_fixture_frame(yaw, cx, cy, k):
    heights = np.linspace(0.06, -0.01, 20)
    offsets = np.stack([np.linspace(0.02, 0.001, 20), np.full(20, 0.003)], axis=1)
    offsets[k:, 0] = 0.004  # settles 4 mm off in x from step k on
    out = approach_offsets(_episode(yaw, (cx, cy, 0.1), offsets, heights), height=0.025)
    first = int(np.flatnonzero(heights <= 0.025)[0])
    lateral = np.hypot(offsets[:, 0], offsets[:, 1])
    assert out["at_height"] == pytest.approx(lateral[first], abs=1e-9)
    assert out["closest"] == pytest.approx(lateral[first:].min(), abs=1e-9)


def test_an_object_that_never_comes_low_gives_nan_and_bad_input_is_named():
    ep = _episode(0.3, (0.4, 0.0, 0.1), np.zeros((5, 2)), np.full(5, 0.05))
    assert np.isnan(approach_offsets(ep)["at_height"])
    with pytest.raises(ValueError, match="height"):
        approach_offsets(ep, height=0.0)
    with pytest.raises(ValueError, match="object_pose"):
        approach_offsets({"privileged/object_pose": np.zeros((5, 7))})


def test_the_cli_names_bad_tasks_and_missing_checkpoints(tmp_path, capsys):
    from dtlib.cli import main

    assert main(["approach", "--policy", str(tmp_path), "--task", "tool_stabilization", "--out", "x.csv"]) == 2
    assert "--task must name tasks of" in capsys.readouterr().err
    assert main(["approach", "--policy", str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "policy checkpoint folder" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()


def test_resting_on_the_face_and_turning_in_the_grasp_are_counted():
    # 2 steps above, 7 resting 1 mm above the face, 1 at the face's level, 2 inside the fit
    heights = np.array([0.05, 0.03, 0.01, *[0.001] * 7, 0.0, -0.01, -0.02])
    ep = _episode(0.7, (0.3, 0.1, 0.1), np.full((13, 2), 0.0015), heights)
    tilt = np.array([0.0, 0.05, 0.01, 0.02, 0.1, 0.31, 0.2, 0.2, 0.2, 0.2, 0.2, -0.1, 0.0])
    ep["privileged/in_hand_offset"] = np.stack([np.zeros(13), np.zeros(13), tilt], axis=1)
    out = approach_offsets(ep)
    assert out["face_steps"] == 8  # the seven resting steps and the one at the face's level
    assert out["pivot"] == pytest.approx(0.30)  # from 0.01 at the first low step (0.01 m up) to 0.31
    del ep["privileged/in_hand_offset"]
    assert np.isnan(approach_offsets(ep)["pivot"])

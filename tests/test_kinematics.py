"""dtlib.core.kinematics against MuJoCo's own kinematics and across numpy / torch."""

import math

import mujoco
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dtlib.core import kinematics as kin
from dtlib.eval.verify import fk_vs_mujoco, mujoco_dh_chain_xml

joints = arrays(np.float64, (6,), elements=st.floats(-math.pi, math.pi, allow_nan=False))


def test_fk_matches_mujoco_at_random_joints():
    errors = fk_vs_mujoco(n=200, seed=0)
    assert errors["fk_max_position_error_m"] < 1e-9 and errors["fk_max_rotation_error"] < 1e-9


def test_fk_check_detects_a_wrong_table():

    wrong = kin.NOVA2_DH.copy()
    wrong[2, 2] = -0.2  # a 25 mm error in a_3: the MuJoCo chain built from it must disagree
    model = mujoco.MjModel.from_xml_string(mujoco_dh_chain_xml(wrong))
    data = mujoco.MjData(model)
    data.qpos[:] = kin.NOVA2_DH[:, 0]
    mujoco.mj_kinematics(model, data)
    assert np.abs(data.xpos[model.body("f5").id] - kin.forward_kinematics(np.zeros(6))[:3, 3]).max() > 0.02


def test_zero_configuration_matches_hand_computation():
    # q = 0: θ = (0, −π/2, 0, −π/2, 0, 0); the flange height is the sum of the vertical links.
    T = kin.forward_kinematics(np.zeros(6))
    assert np.isclose(T[2, 3], 0.2234 + 0.280 + 0.225 + 0.120)


@settings(max_examples=60, deadline=None)
@given(joints)
def test_rotations_stay_orthonormal(q):
    R = kin.forward_kinematics(q)[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-10)
    assert np.isclose(np.linalg.det(R), 1.0)


@settings(max_examples=40, deadline=None)
@given(joints, st.floats(0.0, kin.GRIPPER_MAX_OPENING))
def test_numpy_and_torch_agree(q, opening):
    for side in kin.SENSOR_SIDES:
        ref = kin.sensor_pose(q, side, opening)
        got = kin.sensor_pose(torch.tensor(q), side, opening).numpy()
        assert np.allclose(ref, got, atol=1e-12)


def test_batched_over_leading_dims_and_differentiable():
    q = torch.randn(3, 4, 6, dtype=torch.float64, requires_grad=True)
    T = kin.forward_kinematics(q)
    assert T.shape == (3, 4, 4, 4)
    assert np.allclose(T.detach().numpy()[1, 2], kin.forward_kinematics(q.detach().numpy()[1, 2]))
    T[..., :3, 3].sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_sensor_mounts_face_each_other():
    q = kin.NOVA2_HOME
    left, right = kin.sensor_pose(q, "left", 0.03), kin.sensor_pose(q, "right", 0.03)
    gap = left[:3, 3] - right[:3, 3]
    assert np.isclose(np.linalg.norm(gap), 0.03)
    # Each gel's normal (+z) points at the other finger.
    assert np.allclose(left[:3, 2], -gap / 0.03) and np.allclose(right[:3, 2], gap / 0.03)
    for T in (kin.T_EE_SENSOR_LEFT, kin.T_EE_SENSOR_RIGHT):
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


@pytest.mark.parametrize(
    "q, match",
    [
        (np.zeros(5), r"shape \(\.\.\., 6\)"),
        (np.zeros((6, 1)), r"shape \(\.\.\., 6\)"),
        (np.array([0, 0, np.nan, 0, 0, 0.0]), "finite"),
        (np.float64(0.0), "shape"),
    ],
)
def test_bad_joints_are_rejected(q, match):
    with pytest.raises(ValueError, match=match):
        kin.forward_kinematics(q)


def test_bad_mount_arguments():
    with pytest.raises(ValueError, match="side"):
        kin.sensor_mount("middle")
    with pytest.raises(ValueError, match="opening"):
        kin.sensor_mount("left", -0.01)
    with pytest.raises(ValueError, match="dh"):
        kin.forward_kinematics(np.zeros(6), dh=np.zeros((5, 4)))

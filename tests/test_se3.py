"""dtlib.core.se3 against independent references (MuJoCo's and PyBullet's own conversions), its round trips
and sign conventions (hypothesis), and bad input."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pybullet as pb
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from dtlib.core import se3

unit_quats = (st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)
              .filter(lambda q: np.linalg.norm(q) > 0.1).map(lambda q: np.array(q) / np.linalg.norm(q)))
angles = st.floats(-2 * math.pi, 2 * math.pi)
positions = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3).map(np.array)
axes = (st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)
        .filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.array(v) / np.linalg.norm(v)))
rotvecs = st.tuples(axes, st.floats(1e-6, math.pi - 1e-3)).map(lambda t: t[0] * t[1])  # angle in (0, π)
poses = st.tuples(unit_quats, positions)
# rotations a half turn about an axis (trace −1: Shepperd's other branches) and the twins' tool-down flange
HALF_TURNS = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
              se3.rot_z(0.7) @ np.diag([1.0, -1.0, -1.0]),
              se3.exp_rot(np.array([1.0, 1.0, 0.0]) / math.sqrt(2) * math.pi)]


def mj_quat2mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=float))
    return m.reshape(3, 3)


def mj_mat2quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def mj_axis_angle(axis, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=float), float(angle))
    return q


def mj_quat2vel(q) -> np.ndarray:
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, np.asarray(q, dtype=float), 1.0)
    return v


def mj_mul(a, b) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return q


def mj_conj(a) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_negQuat(q, np.asarray(a, dtype=float))
    return q


def mj_exp(v) -> np.ndarray:
    """Rotation matrix of rotation vector `v` by MuJoCo (axis-angle quaternion → matrix)."""
    angle = float(np.linalg.norm(v))
    return np.eye(3) if angle == 0 else mj_quat2mat(mj_axis_angle(np.asarray(v) / angle, angle))


def same_quat(a, b, atol=1e-9) -> bool:
    return min(np.abs(a - b).max(), np.abs(a + b).max()) < atol


def pose_T(q, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = mj_quat2mat(q), p
    return T


# ------------------------------------------------------------------------------------------------
# elementary rotations, transforms


@settings(max_examples=60, deadline=None)
@given(angles)
def test_elementary_rotations_match_mujoco_axis_angle(a):
    for axis, rot in zip(np.eye(3), (se3.rot_x, se3.rot_y, se3.rot_z), strict=True):
        np.testing.assert_allclose(rot(a), mj_quat2mat(mj_axis_angle(axis, a)), atol=1e-12)
    np.testing.assert_allclose(mj_quat2mat(se3.quat_z(a)), se3.rot_z(a), atol=1e-12)
    assert se3.rot_z(np.float32(a)).dtype == np.float64


@settings(max_examples=60, deadline=None)
@given(poses)
def test_transform_and_inverse(pose):
    q, p = pose
    T = se3.transform(mj_quat2mat(q), p)
    np.testing.assert_array_equal(T[:3, :3], mj_quat2mat(q))
    np.testing.assert_array_equal(T[:3, 3], p)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(se3.inv(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ se3.inv(T), np.eye(4), atol=1e-12)
    # MuJoCo's pose inverse
    pos, quat = np.zeros(3), np.zeros(4)
    mujoco.mju_negPose(pos, quat, p, q)
    np.testing.assert_allclose(se3.inv(T), pose_T(quat, pos), atol=1e-12)
    np.testing.assert_array_equal(se3.transform(None, p)[:3, :3], np.eye(3))
    np.testing.assert_array_equal(se3.transform(), np.eye(4))


# ------------------------------------------------------------------------------------------------
# quaternions


@settings(max_examples=100, deadline=None)
@given(unit_quats)
def test_quat_to_mat_matches_mujoco(q):
    np.testing.assert_allclose(se3.quat_to_mat(q), mj_quat2mat(q), atol=1e-12)
    np.testing.assert_allclose(se3.quat_to_mat(-q), se3.quat_to_mat(q), atol=1e-15)


@settings(max_examples=100, deadline=None)
@given(unit_quats)
def test_mat_to_quat_matches_mujoco_with_w_non_negative(q):
    R = mj_quat2mat(q)
    ours = se3.mat_to_quat(R)
    assert same_quat(ours, mj_mat2quat(R)) and same_quat(ours, q)
    assert ours[0] >= 0 and np.linalg.norm(ours) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(se3.quat_to_mat(ours), R, atol=1e-12)


@pytest.mark.parametrize("R", HALF_TURNS)
def test_mat_to_quat_on_half_turns(R):
    ours = se3.mat_to_quat(R)
    assert same_quat(ours, mj_mat2quat(R)) and ours[0] >= 0
    np.testing.assert_allclose(se3.quat_to_mat(ours), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(unit_quats)
def test_pybullet_order_matches_pybullet(q):
    xyzw = se3.wxyz_to_xyzw(q)
    np.testing.assert_array_equal(xyzw, [q[1], q[2], q[3], q[0]])
    np.testing.assert_array_equal(se3.xyzw_to_wxyz(xyzw), q)
    np.testing.assert_allclose(se3.quat_xyzw_to_mat(xyzw), np.reshape(pb.getMatrixFromQuaternion(xyzw), (3, 3)),
                               atol=1e-12)
    R = mj_quat2mat(q)
    ours = se3.mat_to_quat_xyzw(R)
    assert ours[3] >= 0 and same_quat(ours, xyzw)
    np.testing.assert_array_equal(ours, se3.wxyz_to_xyzw(se3.mat_to_quat(R)))


@settings(max_examples=60, deadline=None)
@given(unit_quats)
@example(np.array([math.sqrt(0.5), 8.42936971e-08, math.sqrt(0.5), 0.0]))  # 1e-7 rad from the lock: a CI failure
def test_rpy_matches_mujoco_and_pybullet_euler(q):
    R = mj_quat2mat(q)
    rpy = se3.mat_to_rpy(R)
    ref = np.zeros(4)
    mujoco.mju_euler2Quat(ref, rpy, "XYZ")  # upper case: fixed axes, as URDF's rpy
    np.testing.assert_allclose(mj_quat2mat(ref), R, atol=1e-9)
    assert same_quat(se3.xyzw_to_wxyz(pb.getQuaternionFromEuler(rpy.tolist())), ref, atol=1e-9)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_at_gimbal_lock_reproduces_the_rotation(pitch):
    R = se3.rot_z(0.4) @ se3.rot_y(pitch) @ se3.rot_x(-0.3)
    rpy = se3.mat_to_rpy(R)
    assert rpy[0] == 0.0 and rpy[1] == pitch
    ref = np.zeros(4)
    mujoco.mju_euler2Quat(ref, rpy, "XYZ")
    np.testing.assert_allclose(mj_quat2mat(ref), R, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(-11.5, -5.5), st.sampled_from([1.0, -1.0]), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_rpy_next_to_gimbal_lock_reproduces_the_rotation(log_eps, side, roll, yaw):
    # 1e-12 to 3e-6 rad from the lock: asin's branch would lose the roll there (up to ~1e-6 in R)
    R = se3.rot_z(yaw) @ se3.rot_y(side * (math.pi / 2 - 10.0 ** log_eps)) @ se3.rot_x(roll)
    ref = np.zeros(4)
    mujoco.mju_euler2Quat(ref, se3.mat_to_rpy(R), "XYZ")
    np.testing.assert_allclose(mj_quat2mat(ref), R, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# rotation vectors, pose error, interpolation


@settings(max_examples=100, deadline=None)
@given(rotvecs)
def test_exp_rot_and_rotvec_match_mujoco(v):
    np.testing.assert_allclose(se3.exp_rot(v), mj_exp(v), atol=1e-12)
    R = mj_exp(v)
    np.testing.assert_allclose(se3.rotvec(R), v, atol=1e-8)
    np.testing.assert_allclose(se3.rotvec(R), mj_quat2vel(mj_mat2quat(R)), atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(axes, st.floats(0.0, 1e-6), st.floats(0.0, 1.0))
def test_rotvec_near_zero_and_near_a_half_turn(axis, small, frac):
    np.testing.assert_allclose(se3.rotvec(mj_exp(axis * small)), axis * small, atol=1e-12)
    # the accuracy the docstring states, by distance d from a half turn
    for lo, hi, atol in ((0.0, 9e-7, 3e-6), (9e-7, 1e-3, 2e-3), (1e-3, 1e-2, 1e-8)):
        d = lo + frac * (hi - lo)
        R = mj_exp(axis * (math.pi - d))
        w = se3.rotvec(R)
        assert np.linalg.norm(w) == pytest.approx(math.pi - d, abs=atol)
        np.testing.assert_allclose(se3.exp_rot(w), R, atol=atol)  # at π: ±axis are the same half turn


def test_exp_rot_of_zero_is_the_identity():
    np.testing.assert_array_equal(se3.exp_rot(np.zeros(3)), np.eye(3))
    np.testing.assert_array_equal(se3.rotvec(np.eye(3)), np.zeros(3))


@settings(max_examples=60, deadline=None)
@given(unit_quats, rotvecs)
def test_angle_between_matches_mujoco(q, v):
    R1 = mj_quat2mat(q)
    R2 = R1 @ mj_exp(v)
    assert se3.angle_between(R1, R2) == pytest.approx(np.linalg.norm(mj_quat2vel(mj_mat2quat(R1.T @ R2))), abs=1e-7)
    assert se3.angle_between(R1, R1) == pytest.approx(0.0, abs=1e-7)


@settings(max_examples=60, deadline=None)
@given(poses, poses)
def test_pose_error_matches_mujoco(a, b):
    Ta, Tb = pose_T(*a), pose_T(*b)
    err = se3.pose_error(Ta, Tb)
    np.testing.assert_allclose(err[:3], a[1] - b[1], atol=1e-12)
    q_err = mj_mul(a[0], mj_conj(b[0]))  # R* Rᵀ: the error rotation in the base frame
    near_half_turn = abs(q_err[0]) <= 1e-3  # within ~2e-3 rad of π, where ±axis are both right
    if not near_half_turn:
        np.testing.assert_allclose(err[3:], mj_quat2vel(q_err), atol=1e-8)
    # `rotvec`'s documented accuracy: ~1e-9 rad up to 1e-3 short of π, up to ~6e-4 rad within 1e-5 of it
    # (hypothesis found a 1.2e-5 residual there in CI); the expert's rotations never come near a half turn
    np.testing.assert_allclose(se3.exp_rot(err[3:]) @ Tb[:3, :3], Ta[:3, :3], atol=1e-3 if near_half_turn else 1e-6)


@settings(max_examples=60, deadline=None)
@given(poses, poses, st.floats(0.0, 1.0))
@example((np.array([0.0, 1.0, 0.0, 0.0]), np.zeros(3)),
         (np.array([0.0, 2.3390401e-06, 0.0, 1.0]) / np.linalg.norm([0.0, 2.3390401e-06, 0.0, 1.0]), np.zeros(3)), 0.5)
def test_interpolate_pose_is_mujocos_slerp(a, b, s):
    Ta, Tb = pose_T(*a), pose_T(*b)
    T = se3.interpolate_pose(Ta, Tb, s)
    np.testing.assert_allclose(T[:3, 3], a[1] + s * (b[1] - a[1]), atol=1e-12)
    rel = mj_mul(mj_conj(a[0]), b[0])
    if abs(rel[0]) > 1e-3:  # a half turn apart the shortest arc is not unique
        q = a[0].copy()
        mujoco.mju_quatIntegrate(q, mj_quat2vel(rel), s)  # q_A ⊗ exp(s · log(q_A⁻¹ q_B))
        np.testing.assert_allclose(T[:3, :3], mj_quat2mat(q), atol=1e-8)
    np.testing.assert_allclose(se3.interpolate_pose(Ta, Tb, 0.0), Ta, atol=1e-12)
    # near a half turn `rotvec` loses precision (documented in dtlib.core.se3: up to ~6e-4 rad within 1e-5 rad of π;
    # hypothesis found 1.2e-5 here at a relative rotation 2.3e-6 rad short of a half turn)
    end_tol = 1e-6 if abs(rel[0]) > 1e-3 else 1e-3
    np.testing.assert_allclose(se3.interpolate_pose(Ta, Tb, 1.0), Tb, atol=end_tol)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# ------------------------------------------------------------------------------------------------
# 7-vector poses


@settings(max_examples=60, deadline=None)
@given(poses)
def test_pose7_round_trips(pose):
    q, p = pose
    T = pose_T(q, p)
    v = se3.pose7(T)
    assert v.dtype == np.float32 and v[3] >= 0
    v64 = se3.pose7(T, dtype=float)
    assert v64.dtype == np.float64
    np.testing.assert_array_equal(v, v64.astype(np.float32))
    np.testing.assert_allclose(se3.pose7_to_matrix(v64), T, atol=1e-12)
    np.testing.assert_allclose(se3.pose7_to_matrix(v), T, atol=1e-6)
    # the quaternion is normalised, and q and −q give the same pose
    np.testing.assert_allclose(se3.pose7_to_matrix(np.r_[p, 3 * q]), T, atol=1e-12)
    np.testing.assert_allclose(se3.pose7_to_matrix(np.r_[p, -q]), T, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# bad input

NAN33 = np.full((3, 3), np.nan)
BAD = [
    (se3.rot_x, (float("nan"),), "a"), (se3.rot_y, ("left",), "a"), (se3.rot_z, (float("inf"),), "a"),
    (se3.quat_z, (None,), "a"),
    (se3.transform, (np.eye(2),), "R"), (se3.transform, (NAN33,), "R"), (se3.transform, (None, (1.0, 2.0)), "p"),
    (se3.transform, (None, (0.0, np.inf, 0.0)), "p"),
    (se3.inv, (np.eye(3),), "T"), (se3.inv, (np.full((4, 4), np.nan),), "T"),
    (se3.mat_to_quat, (np.eye(4),), "R"), (se3.mat_to_quat, (NAN33,), "R"), (se3.mat_to_quat, (np.ones(9),), "R"),
    (se3.quat_to_mat, ((1.0, 0.0, 0.0),), "q"), (se3.quat_to_mat, ((0.0, 0.0, 0.0, 0.0),), "q"),
    (se3.quat_to_mat, ((np.nan, 0.0, 0.0, 1.0),), "q"),
    (se3.wxyz_to_xyzw, ((1.0, 0.0),), "q"), (se3.xyzw_to_wxyz, ("wxyz",), "q"),
    (se3.mat_to_quat_xyzw, (np.eye(2),), "R"), (se3.quat_xyzw_to_mat, ((0.0, 0.0, 0.0, 2.0),), "q"),
    (se3.mat_to_rpy, (NAN33,), "R"), (se3.rotvec, (np.ones(3),), "R"), (se3.rotvec, (NAN33,), "R"),
    (se3.exp_rot, ((1.0, 2.0),), "v"), (se3.exp_rot, ((np.inf, 0.0, 0.0),), "v"),
    (se3.angle_between, (np.eye(3), np.eye(4)), "R2"), (se3.angle_between, (NAN33, np.eye(3)), "R1"),
    (se3.pose_error, (np.eye(4), np.eye(3)), "T"), (se3.pose_error, (np.eye(3), np.eye(4)), "T_target"),
    (se3.interpolate_pose, (np.eye(3), np.eye(4), 0.5), "A"), (se3.interpolate_pose, (np.eye(4), NAN33, 0.5), "B"),
    (se3.interpolate_pose, (np.eye(4), np.eye(4), float("nan")), "s"),
    (se3.pose7, (np.eye(3),), "T"), (se3.pose7, (np.full((4, 4), np.nan),), "T"),
    (se3.pose7_to_matrix, (np.zeros(6),), "pose"), (se3.pose7_to_matrix, (np.zeros(7),), "pose"),
    (se3.pose7_to_matrix, (np.r_[np.nan, np.zeros(5), 1.0],), "pose"),
]


@pytest.mark.parametrize("fn,args,name", BAD, ids=[f"{f.__name__}-{i}" for i, (f, _, _) in enumerate(BAD)])
def test_bad_input_raises_value_error_naming_the_argument(fn, args, name):
    with pytest.raises(ValueError, match=rf"^{name} must"):
        fn(*args)

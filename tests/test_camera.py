"""dtlib.core.camera against OpenCV's projectPoints, and the sensor box / patch mask rules."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dtlib.core import camera as cam
from dtlib.core import kinematics as kin
from dtlib.eval.verify import projection_vs_opencv


def _cv2_project(camera: cam.Camera, X: np.ndarray) -> np.ndarray:
    T = camera.T_cam_base
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    dist = np.zeros(5) if camera.dist is None else camera.dist
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, T[:3, 3], camera.K, dist)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize(
    "dist",
    [None, np.array([-0.05, 0.01, 0.001, -0.0005]), np.array([-0.1, 0.02, 0.001, 0.002, -0.003]),
     np.array([0.1, -0.02, 0.001, 0.0005, 0.001, 0.05, -0.01, 0.002])],
)
def test_projection_matches_opencv(dist):
    assert projection_vs_opencv(n=500, seed=1, dist=dist) < 1e-6
    camera = cam.Camera(cam.PAPER_K, cam.TPV_T_BASE_CAM, 1280, 720, dist=dist)
    X = np.array([[0.5, -0.4, 0.1], [0.2, -0.9, 0.3]])
    assert np.abs(camera.project(X)[0] - _cv2_project(camera, X)).max() < 1e-6


def test_projection_batched_and_behind_camera_is_nan():
    camera = cam.tpv_camera(128, 72)
    X = np.zeros((2, 3, 3))
    X[..., :] = [0.4, -0.3, 0.0]
    X[1, 2] = [0.7, -0.49, 2.0]  # above the camera, which looks down: behind it
    uv, depth = camera.project(X)
    assert uv.shape == (2, 3, 2) and depth.shape == (2, 3)
    assert np.isnan(uv[1, 2]).all() and depth[1, 2] < 0 and np.isfinite(uv[0]).all()


def test_paper_extrinsic_is_rejected_with_reason():
    with pytest.raises(ValueError, match="determinant -1.000: a reflection"):
        cam.Camera(cam.PAPER_K, cam.PAPER_T_C_B, 1280, 720)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K=np.eye(2)), r"K must be a finite \(3, 3\)"),
        (dict(K=np.array([[600.0, 0, 320], [5, 600, 240], [0, 0, 1]])), "upper-triangular"),
        (dict(K=np.array([[-600.0, 0, 320], [0, 600, 240], [0, 0, 1]])), "focal lengths must be positive"),
        (dict(K=np.full((3, 3), np.nan)), "finite"),
        (dict(T_base_cam=np.eye(3)), r"T_base_cam must be a \(4, 4\)"),
        (dict(T_base_cam=np.diag([2.0, 1, 1, 1])), "orthonormal"),
        (dict(T_base_cam=np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]])), "last row"),
        (dict(width=0), "width must be a positive integer"),
        (dict(height=72.5), "height must be a positive integer"),
        (dict(dist=np.zeros(3)), "dist must hold"),
    ],
)
def test_bad_camera_arguments(kwargs, match):
    args = dict(K=cam.PAPER_K, T_base_cam=cam.TPV_T_BASE_CAM, width=1280, height=720) | kwargs
    with pytest.raises(ValueError, match=match):
        cam.Camera(**args)


def test_scaled_keeps_the_same_rays():
    full = cam.Camera(cam.PAPER_K, cam.TPV_T_BASE_CAM, 1280, 720)
    small = full.scaled(128, 72)
    X = np.array([[0.4, -0.3, 0.0], [0.9, -0.1, 0.2]])
    uv_full, _ = full.project(X)
    uv_small, _ = small.project(X)
    # Pixel edges scale: (u + 0.5) * s - 0.5.
    assert np.allclose((uv_full + 0.5) * 0.1 - 0.5, uv_small)
    anis = full.scaled(640, 480)  # the paper's table resolution: anisotropic
    assert np.isclose(anis.K[0, 0], 647 * 0.5) and np.isclose(anis.K[1, 1], 644 * 480 / 720)
    with pytest.raises(ValueError, match="width"):
        full.scaled(0, 10)


poses = st.tuples(
    # inside the TPV view at every height drawn (at z = 0.45 m the view ends near y = −0.10 m)
    st.floats(0.25, 0.6), st.floats(-0.55, -0.15), st.floats(0.05, 0.45), st.floats(-math.pi, math.pi),
    st.floats(0.0, 0.08),
)


def _sensor_T(x, y, z, yaw):
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1, -1])
    T[:3, 3] = [x, y, z]
    return T


@settings(max_examples=80, deadline=None)
@given(poses, st.sampled_from([(72, 128), (36, 64), (480, 640)]), st.sampled_from(["center", "overlap"]))
def test_boxes_lie_in_image_and_masks_are_not_empty(pose, hw, rule):
    H, W = hw
    camera = cam.tpv_camera(W, H)
    box = cam.sensor_box(camera, _sensor_T(*pose[:4]), margin=pose[4] * 100)
    assert box is not None
    assert -0.5 <= box.u0 < box.u1 <= W - 0.5 and -0.5 <= box.v0 < box.v1 <= H - 0.5
    assert 0.0 <= box.visibility <= 1.0
    mask = cam.box_to_patch_mask(box, (max(H // 16, 1), max(W // 16, 1)), (H, W), rule)
    assert mask.any()


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (6,), elements=st.floats(-0.3, 0.3)))
def test_wrist_camera_sees_both_fingertips(dq):
    q = kin.NOVA2_HOME + dq
    wrist = cam.wrist_camera(kin.forward_kinematics(q), 128, 72)
    for side in kin.SENSOR_SIDES:
        box = cam.sensor_box(wrist, kin.sensor_pose(q, side, 0.03), margin=2.0)
        assert box is not None and box.visibility == 1.0


def test_out_of_view_and_behind_give_none():
    camera = cam.tpv_camera(128, 72)
    assert cam.sensor_box(camera, _sensor_T(5.0, 5.0, 0.1, 0.0)) is None  # far outside the image
    assert cam.sensor_box(camera, _sensor_T(0.7, -0.49, 1.5, 0.0)) is None  # above the camera
    assert not cam.box_to_patch_mask(None, (4, 8), (72, 128)).any()


def test_center_and_overlap_rules():
    box = cam.Box(u0=15.5, v0=-0.5, u1=47.5, v1=15.5, visibility=1.0)  # pixels 16..47 × 0..15
    center = cam.box_to_patch_mask(box, (4, 8), (64, 128), "center")
    overlap = cam.box_to_patch_mask(box, (4, 8), (64, 128), "overlap")
    assert center[0].tolist() == [False, True, True, False, False, False, False, False]
    assert not center[1:].any()
    assert overlap[0, 1:3].all() and overlap[1, 1:3].all() and overlap[0, 3]  # edges touch neighbours
    assert center.sum() <= overlap.sum()
    tiny = cam.Box(u0=20.0, v0=20.0, u1=21.0, v1=21.0, visibility=1.0)  # smaller than a patch
    fallback = cam.box_to_patch_mask(tiny, (4, 8), (64, 128), "center")
    assert fallback.sum() == 1 and fallback[1, 1]


def test_bad_mask_and_box_arguments():
    box = cam.Box(0, 0, 10, 10, 1.0)
    with pytest.raises(ValueError, match="rule"):
        cam.box_to_patch_mask(box, (4, 8), (64, 128), "inside")
    with pytest.raises(ValueError, match="grid_hw"):
        cam.box_to_patch_mask(box, (0, 8), (64, 128))
    with pytest.raises(ValueError, match="image_hw"):
        cam.box_to_patch_mask(box, (4, 8), (64,))
    with pytest.raises(ValueError, match="sensor_points"):
        cam.sensor_box(cam.tpv_camera(128, 72), np.eye(4), sensor_points=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="T_base_sensor"):
        cam.sensor_box(cam.tpv_camera(128, 72), np.diag([1.0, 1, -1, 1]))

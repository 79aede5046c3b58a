"""The PyBullet twin against independent references: DH kinematics, camera projection, gel geometry, grasp,
one smoke episode per task in the episode schema, and `generate --engine pybullet`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core import kinematics as kin
from dtlib.core.camera import tpv_camera, wrist_camera
from dtlib.core.config import get_preset
from dtlib.core.se3 import inv, mat_to_rpy, quat_to_mat, rotvec, transform
from dtlib.data.episode import read_episode, validate_episode
from dtlib.sim.pybullet_twin import PybulletBackend, linear_depth, projection_matrix
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import TASKS, sample_episode


@pytest.fixture(scope="module")
def backend():
    b = get_backend("pybullet", get_preset("smoke"))
    b.reset(sample_episode("peg_in_hole", 0))
    return b


@settings(max_examples=40, deadline=None)
@given(q=st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6),
       opening=st.floats(0.0, kin.GRIPPER_MAX_OPENING))
def test_pybullet_link_poses_match_dh_kinematics(backend, q, opening):
    q = np.array(q)
    backend.set_joints(q, opening)
    np.testing.assert_allclose(backend.flange_pose(), kin.forward_kinematics(q), atol=2e-6)
    np.testing.assert_allclose(backend.joint_pos(), q, atol=1e-9)
    assert backend.gripper_opening() == pytest.approx(opening, abs=1e-9)
    for k, side in enumerate(kin.SENSOR_SIDES):
        np.testing.assert_allclose(backend.sensor_poses()[k], kin.sensor_pose(q, side, opening), atol=2e-6)
    frames = kin.link_poses(q)
    for i in range(1, 6):  # link{i} sits at DH frame i composed with its own hinge rotation Rz(q_i)
        expected = frames[i - 1] @ transform(np.array([[math.cos(q[i]), -math.sin(q[i]), 0],
                                                       [math.sin(q[i]), math.cos(q[i]), 0], [0, 0, 1]]))
        np.testing.assert_allclose(backend.link_pose(backend.joints[f"q{i}"]), expected, atol=2e-6)


def test_jacobian_matches_finite_differences_of_the_flange_pose(backend):
    q = np.random.default_rng(1).uniform(-2, 2, 6)
    T, J = backend.jacobian(q)
    eps = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        T2 = kin.forward_kinematics(q + dq)
        np.testing.assert_allclose((T2[:3, 3] - T[:3, 3]) / eps, J[:3, i], atol=1e-5)
        np.testing.assert_allclose(rotvec(T2[:3, :3] @ T[:3, :3].T) / eps, J[3:, i], atol=1e-5)


def test_rpy_of_urdf_origins_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(20):
        qv = rng.normal(size=4)
        R = quat_to_mat(qv / np.linalg.norm(qv))
        r, p, y = mat_to_rpy(R)
        Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        np.testing.assert_allclose(Rz @ Ry @ Rx, R, atol=1e-9)


def _red_centroid(img):
    img = img.astype(int)
    red = (img[..., 0] > 90) & (img[..., 1] < 60) & (img[..., 2] < 60)
    ii, jj = np.nonzero(red)
    assert len(ii) > 3, f"marker not visible ({len(ii)} px)"
    return np.array([jj.mean(), ii.mean()]), red


def test_rendered_cameras_match_camera_projection(backend):
    p, c = backend._p, backend._sim
    backend.set_joints(kin.NOVA2_HOME, 0.0)  # fingers closed, as in the MuJoCo twin's test
    H, W = 360, 640
    radius = 0.008
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=radius, rgbaColor=[1, 0, 0, 1], physicsClientId=c)
    ball = p.createMultiBody(0, -1, vis, basePosition=[0.5, -0.4, 0.02], physicsClientId=c)
    for body in [*backend.bodies.values(), backend.occluder]:  # a shaded orange peg would pass for red
        p.resetBasePositionAndOrientation(body, [0, 0, -5], [0, 0, 0, 1], physicsClientId=c)
    T_ee = kin.forward_kinematics(kin.NOVA2_HOME)
    cases = [(tpv_camera(W, H), np.array(P)) for P in [(0.5, -0.4, 0.02), (0.9, -0.2, 0.05), (0.3, -0.7, 0.0)]]
    wrist = wrist_camera(T_ee, W, H)
    cases += [(wrist, T_ee[:3, :3] @ np.array(P) + T_ee[:3, 3]) for P in [(-0.07, 0.08, 0.22), (-0.03, -0.06, 0.27)]]
    try:
        for camera, P in cases:
            p.resetBasePositionAndOrientation(ball, P.tolist(), [0, 0, 0, 1], physicsClientId=c)
            rgb, depth = backend.render_camera(camera)
            uv, mask = _red_centroid(rgb)
            expected, z = camera.project(P)
            assert np.abs(uv - expected).max() < 0.6, (uv, expected)
            centre = depth[int(round(expected[1])), int(round(expected[0]))]
            assert centre == pytest.approx(z - radius, abs=2e-3)  # the sphere's front, metric z-depth
    finally:
        p.removeBody(ball, physicsClientId=c)


def test_projection_matrix_and_depth_linearization_are_consistent():
    K = np.array([[300.0, 0, 100.0], [0, 280.0, 60.0], [0, 0, 1]])
    P = np.array(projection_matrix(K, 200, 120, 0.1, 3.0)).reshape(4, 4).T  # column-major
    X_gl = np.array([0.05, -0.02, -1.3, 1.0])  # OpenGL camera frame: −z forward, +y up
    clip = P @ X_gl
    ndc = clip[:3] / clip[3]
    u, v = (ndc[0] + 1) / 2 * 200, (1 - ndc[1]) / 2 * 120 - 1  # TinyRenderer's pixel sampling
    assert u == pytest.approx(300 * 0.05 / 1.3 + 100)
    assert v == pytest.approx(280 * 0.02 / 1.3 + 60)
    assert linear_depth(np.array((ndc[2] + 1) / 2), 0.1, 3.0) == pytest.approx(1.3)


def test_indentation_map_puts_a_pressed_box_where_the_sensor_frame_says(backend):
    """A box pressed 0.8 mm into the left gel, off-centre along +x: depth 0.8 mm on the +x side only."""
    p = backend._p
    backend.reset(sample_episode("peg_in_hole", 1))  # square peg: a flat face on each gel
    q = kin.NOVA2_HOME
    opening = 0.03
    backend.set_joints(q, opening)
    T_s = kin.sensor_pose(q, "left", opening)
    name = backend.spec.variant.held.name
    half = backend.spec.variant.held.shapes[0].size  # box half extents (x, y, z) in the peg frame
    # peg frame: its z along the sensor +x, its x along the sensor normal; face at z_s = 0.8 mm into the gel
    R = T_s[:3, :3] @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T
    centre_s = np.array([0.004 + half[2], 0.0, half[0] - 0.0008])
    T_obj = transform(R, (T_s @ np.r_[centre_s, 1])[:3]) @ transform(None, (0, 0, -half[2]))
    backend._place(name, T_obj)
    p.resetBasePositionAndOrientation(backend.bodies[backend.spec.variant.fixture.name], [0, 0, -5], [0, 0, 0, 1],
                                      physicsClientId=backend._sim)
    maps = backend.render_indentation()
    h, w = backend.tactile_hw
    s = kin.GEL_FIELD[0] / h
    xs = (np.arange(w) + 0.5 - w / 2) * s
    ys = (np.arange(h) + 0.5 - h / 2) * s
    inside = (xs[None, :] > 0.004 + 2 * s) & (np.abs(ys[:, None]) < half[1] - 2 * s)
    outside = (xs[None, :] < 0.004 - 2 * s) | (np.abs(ys[:, None]) > half[1] + 2 * s)
    np.testing.assert_allclose(maps[0][inside], 0.8, atol=0.03)
    assert np.all(maps[0][outside] == 0)
    assert np.all(maps[1] == 0)  # the right gel is 30 mm away


def test_grasp_holds_through_pushes_and_an_insertion():
    preset = get_preset("smoke")
    b = get_backend("pybullet", preset)
    arrays, meta = run_expert_episode("peg_in_hole", 1, preset, engine="pybullet", render=False)
    assert meta["success"], meta["failure_reason"]
    spec = sample_episode("peg_in_hole", 1)
    b.reset(spec)
    T0 = inv(b.flange_pose()) @ b.object_pose(spec.variant.held.name)
    q = b.joint_pos()
    for t in range(40):  # the episode's push acts in this window
        b.step(q, 0.0, t)
    T1 = inv(b.flange_pose()) @ b.object_pose(spec.variant.held.name)
    assert any(push.start < 40 for push in spec.pushes)
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) < 0.002  # < 2 mm of in-hand motion under a push
    assert b.pad_forces().min() > 5.0  # both pads still squeeze the peg


@pytest.fixture(scope="module")
def episodes():
    """One smoke-preset PyBullet episode per task (seed 1), shared by the tests below."""
    return {task: run_expert_episode(task, 1, "smoke", engine="pybullet") for task in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_one_smoke_episode_per_task_succeeds_in_the_schema(episodes, task):
    arrays, meta = episodes[task]
    assert meta["success"], meta["failure_reason"]
    assert meta["engine"] == "pybullet" and meta["tactile_optics"] == "dtlib.tactile"
    attrs = {k: v for k, v in meta.items() if k not in ("failure_reason", "steps", "wall_s", "tactile_optics")}
    validate_episode(arrays, attrs)
    assert arrays["obs/tactile_depth"].max() > 0.3  # the held object presses into the gels
    assert np.abs(arrays["obs/tactile_shear"]).max() > 0.0


def test_real_sensor_noise_is_on_and_seeded(episodes):
    from dtlib.sim.observer import tactile_rgb

    a, meta = episodes["usb_insert"]
    depth, shear = a["obs/tactile_depth"][:3], a["obs/tactile_shear"][:3]
    clean = tactile_rgb(depth, shear)
    noisy = tactile_rgb(depth, shear, get_backend("pybullet", get_preset("smoke")).tactile_noise, 1)
    again = tactile_rgb(depth, shear, get_backend("pybullet", get_preset("smoke")).tactile_noise, 1)
    assert np.array_equal(noisy, again)
    assert np.abs(noisy.astype(int) - clean.astype(int)).mean() > 1.0
    np.testing.assert_array_equal(a["obs/tactile_rgb"][:3], noisy)


def test_same_seed_same_bytes(episodes):
    a, _ = episodes["usb_insert"]
    b, _ = run_expert_episode("usb_insert", 1, "smoke", engine="pybullet")  # after other tasks ran in between
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="image_hw"):
        PybulletBackend(image_hw=(0, 4))
    b = get_backend("pybullet", get_preset("smoke"))
    b.reset(sample_episode("usb_insert", 0))
    with pytest.raises(ValueError, match="q_target"):
        b.step(np.zeros(5), 0.0, 0)
    with pytest.raises(ValueError, match="object"):
        b.object_pose("nope")


def test_generate_cli_writes_pybullet_episodes(tmp_path):
    from dtlib.__main__ import main

    rc = main(["generate", "--engine", "pybullet", "--task", "usb_insert", "--episodes", "1", "--seed", "0",
               "--preset", "smoke", "--out", str(tmp_path), "--workers", "1"])
    assert rc == 0
    files = sorted((tmp_path / "pybullet" / "usb_insert").glob("*.h5"))
    assert len(files) == 1
    ep = read_episode(files[0])
    assert ep.attrs["engine"] == "pybullet" and ep.attrs["task"] == "usb_insert"

"""The MuJoCo twin against independent references: DH kinematics, camera projection, gel geometry."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core import kinematics as kin
from dtlib.core.camera import tpv_camera, wrist_camera
from dtlib.core.config import get_preset
from dtlib.core.se3 import inv
from dtlib.sim import mjcf
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import sample_episode


@pytest.fixture(scope="module")
def bare():
    model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf())
    return model, mujoco.MjData(model)


def _site(model, data, name):
    sid = model.site(name).id
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid]
    return T


@settings(max_examples=60, deadline=None)
@given(q=st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6),
       opening=st.floats(0.0, kin.GRIPPER_MAX_OPENING))
def test_mujoco_poses_match_dh_kinematics(bare, q, opening):
    model, data = bare
    q = np.array(q)
    data.qpos[:6] = q
    for side in kin.SENSOR_SIDES:
        data.qpos[model.joint(f"finger_{side}").qposadr[0]] = opening / 2
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(_site(model, data, "flange"), kin.forward_kinematics(q), atol=1e-9)
    for side in kin.SENSOR_SIDES:
        np.testing.assert_allclose(_site(model, data, f"gel_{side}"), kin.sensor_pose(q, side, opening), atol=1e-9)


def test_link_frames_follow_the_dh_chain(bare):
    model, data = bare
    rng = np.random.default_rng(3)
    q = rng.uniform(-3, 3, 6)
    data.qpos[:6] = q
    mujoco.mj_kinematics(model, data)
    ours = kin.link_poses(q)
    for i in range(1, 6):  # body link{i} sits at DH frame i with the hinge's own rotation Rz(q_i)
        bid = model.body(f"link{i}").id
        expected = ours[i - 1] @ np.array([[math.cos(q[i]), -math.sin(q[i]), 0, 0],
                                           [math.sin(q[i]), math.cos(q[i]), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        np.testing.assert_allclose(data.xpos[bid], expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(data.xmat[bid].reshape(3, 3), expected[:3, :3], atol=1e-9)


def _ball_scene(hw):
    xml = mjcf.build_mjcf(image_hw=hw).replace(
        "</worldbody>",
        '<body name="ball" mocap="true" pos="0.5 -0.4 0.02"><geom type="sphere" size="0.008" material="flat" '
        'contype="0" conaffinity="0"/></body></worldbody>').replace(
        "<worldbody>", '<asset><material name="flat" rgba="1 0 0 1" emission="1" specular="0"/></asset><worldbody>')
    model = mujoco.MjModel.from_xml_string(xml)
    return model, mujoco.MjData(model)


def _red_centroid(img):
    img = img.astype(int)
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    ii, jj = np.nonzero(red)
    assert len(ii) > 3, f"marker not visible ({len(ii)} px)"
    return np.array([jj.mean(), ii.mean()])


def test_rendered_cameras_match_camera_projection():
    H, W = 360, 640
    model, data = _ball_scene((H, W))
    data.qpos[:6] = kin.NOVA2_HOME
    renderer = mujoco.Renderer(model, H, W)
    T_ee = kin.forward_kinematics(kin.NOVA2_HOME)
    cases = [("tpv", tpv_camera(W, H), np.array(P)) for P in [(0.5, -0.4, 0.02), (0.9, -0.2, 0.05), (0.3, -0.7, 0.0)]]
    wrist = wrist_camera(T_ee, W, H)
    flange_points = [(-0.07, 0.08, 0.22), (-0.03, -0.06, 0.27)]  # clear of the fingers, above the table
    cases += [("wrist", wrist, T_ee[:3, :3] @ np.array(p) + T_ee[:3, 3]) for p in flange_points]
    for cam, camera, P in cases:
        data.mocap_pos[model.body("ball").mocapid[0]] = P
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, cam)
        img = renderer.render()
        uv = _red_centroid(img)
        expected, _ = camera.project(P)
        assert np.abs(uv - expected).max() < 0.6, (cam, uv, expected)
    renderer.close()


def test_home_pose_and_fixtures_lie_in_the_tpv_image():
    cam = tpv_camera(128, 72)
    for seed in range(20):
        for task in ("peg_in_hole", "tool_stabilization"):
            spec = sample_episode(task, seed)
            uv, depth = cam.project(np.array(spec.fixture_pos))
            assert depth > 0 and cam.in_image(uv)
    uv, _ = cam.project(kin.forward_kinematics(kin.NOVA2_HOME)[:3, 3])
    assert cam.in_image(uv)


@pytest.fixture(scope="module")
def backend():
    preset = get_preset("smoke")
    return get_backend("mujoco", preset)


def test_indentation_map_puts_a_pressed_peg_at_its_sensor_line(backend):
    spec = sample_episode("peg_in_hole", 0)
    assert spec.variant.name == "round"
    backend.reset(spec)
    e = backend.model_for(spec.variant)
    m, d = e["model"], e["data"]
    for adr in e["finger_qpos"]:  # open wide, then lay the peg's side `sink` deep into the left gel
        d.qpos[adr] = 0.03
    mujoco.mj_forward(m, d)
    T_s = backend.sensor_poses()[0]
    y0, sink = -0.003, 0.0005
    r = spec.variant.grip_width / 2
    R = T_s[:3, :3] @ np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]])  # peg x, y, z = sensor y, z, x
    centre = T_s[:3, :3] @ np.array([0.0, y0, r - sink]) + T_s[:3, 3]
    T_peg = np.eye(4)
    T_peg[:3, :3] = R
    T_peg[:3, 3] = centre - R[:, 2] * spec.variant.held.shapes[0].size[1]  # origin at the peg tip
    backend._place(spec.variant.held.name, T_peg)
    mujoco.mj_forward(m, d)
    depth = backend.render_indentation()
    h, w = depth.shape[1:]
    s = kin.GEL_FIELD[0] / h
    y = (np.arange(h) + 0.5 - h / 2) * s
    # independent reference: a cylinder of radius r sunk `sink` into a plane
    expected = np.clip(sink - (r - np.sqrt(np.clip(r * r - (y - y0) ** 2, 0, None))), 0, None) * 1000
    np.testing.assert_allclose(depth[0].mean(axis=1), expected, atol=0.02)
    assert depth[1].max() == 0.0  # nothing touches the right gel


def test_grasp_holds_through_an_insertion():
    """docs/ARCHITECTURE.md §9: elliptic cones + impratio + noslip keep the in-hand pose through the whole insertion."""
    from dtlib.sim.expert import Expert, solve_ik

    be = get_backend("mujoco", get_preset("smoke"))
    be.render_enabled = False
    spec = sample_episode("peg_in_hole", 1)
    be.reset(spec)
    expert = Expert(be, spec)
    start = inv(be.flange_pose()) @ be.object_pose("peg")
    drift, inserted = 0.0, False
    for t, (T_cmd, opening) in enumerate(expert.plan()):
        if expert.phase in ("release", "retreat"):
            break
        q, ok, _ = solve_ik(be, T_cmd, be.joint_pos())
        assert ok
        be.step(q, opening, t)
        now = inv(be.flange_pose()) @ be.object_pose("peg")
        push = any(p.start <= t < p.start + p.steps + 3 for p in spec.pushes)
        if not push and expert.phase == "insert":
            drift = max(drift, float(np.linalg.norm(now[:3, 3] - start[:3, 3])))
        if expert.phase != "insert":
            start = now
        inserted = inserted or expert.phase == "insert"
    be.render_enabled = True
    assert inserted
    assert drift < 0.0005  # < 0.5 mm of in-hand motion while the peg goes into the 0.4 mm-per-side hole


def test_remove_spikes_keeps_smooth_imprints():
    from dtlib.sim.mujoco_twin import remove_spikes

    y, x = np.mgrid[0:60, 0:80]
    smooth = np.clip(1.0 - ((x - 40) ** 2 + (y - 30) ** 2) / 200.0, 0, None).astype(np.float32)
    np.testing.assert_array_equal(remove_spikes(smooth), smooth)
    spiky = smooth.copy()
    spiky[30, 70] = 4.0  # outside the imprint
    spiky[30, 40] = 4.0  # inside it
    out = remove_spikes(np.stack([spiky, smooth]))
    assert out[0, 30, 70] == 0.0 and out[0, 30, 40] == pytest.approx(1.0 - 1.0 / 200)  # deepest neighbour
    np.testing.assert_array_equal(out[1], smooth)


def _remove_spikes_reference(maps: np.ndarray, threshold: float) -> np.ndarray:
    """The 8-neighbour maximum from shifted copies of the edge-padded maps (the first implementation)."""
    p = np.pad(maps, [(0, 0)] * (maps.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    h, w = maps.shape[-2:]
    neigh = np.max(np.stack([p[..., 1 + di:1 + di + h, 1 + dj:1 + dj + w]
                             for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]), axis=0)
    return np.where(maps > neigh + threshold, neigh, maps).astype(maps.dtype, copy=False)


def test_remove_spikes_equals_the_shifted_copies_reference():
    """The dilation gives the same bits as the maximum over shifted copies, spikes on the border included."""
    from dtlib.sim.mujoco_twin import SPIKE_MM, remove_spikes

    rng = np.random.default_rng(0)
    for shape in ((2, 13, 17), (2, 60, 80), (3, 2, 9, 11), (8, 8)):
        for _ in range(20):
            sparse = (rng.random(shape) < 0.2) * rng.choice([0.1, 0.25, 0.5, 1.0, 2.0], shape)
            for maps in (sparse.astype(np.float32), (rng.random(shape) * 2).astype(np.float32)):
                want = _remove_spikes_reference(maps, SPIKE_MM)
                got = remove_spikes(maps)
                assert got.dtype == want.dtype and np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_shear_field_equals_the_full_grid_evaluation():
    """The shear field evaluated over the contact's bounding box only equals its evaluation over the whole grid
    (zero outside the contact), bit for bit."""
    preset = get_preset("smoke")
    be = get_backend("mujoco", preset)
    be.reset(sample_episode("peg_in_hole", 0))
    h, w = preset.sim.tactile_hw
    rng = np.random.default_rng(1)
    ind = np.zeros((2, h, w), np.float32)
    ind[0, 10:30, 20:50] = rng.random((20, 30)) * (rng.random((20, 30)) < 0.7)
    ind[1, 0:5, 70:80] = 0.5  # a contact on the border
    be.shear_field(ind)  # the first contact: each finger's reference pose
    c, s_ = math.cos(0.05), math.sin(0.05)
    slip = np.array([[c, -s_, 0, 0.0004], [s_, c, 0, -0.0007], [0, 0, 1, 0.0001], [0, 0, 0, 1]])
    be._shear_ref = [ref @ slip for ref in be._shear_ref]  # as if the object had slipped and turned since
    for maps in (ind, ind * np.array([1.0, 0.0], np.float32)[:, None, None]):  # then finger 1 lets go
        refs = list(be._shear_ref)
        got = be.shear_field(maps)
        held, sensors = be.object_pose(be.spec.variant.held.name), be.sensor_poses()
        gx, gy = be._grid[..., 0], be._grid[..., 1]
        for k in range(2):
            contact = maps[k] > 0
            if not contact.any():
                assert not got[k].any() and be._shear_ref[k] is None
                continue
            M = refs[k] @ np.linalg.inv(np.linalg.inv(sensors[k]) @ held)
            A, b = (np.eye(2) - M[:2, :2]) * 1000.0, -M[:2, 3] * 1000.0
            for ch in range(2):
                want = np.where(contact, np.round(A[ch, 0] * gx + A[ch, 1] * gy + b[ch], 3), 0.0).astype(np.float32)
                assert np.array_equal(got[k, ..., ch].view(np.uint32), want.view(np.uint32))
            assert np.abs(got[k]).max() > 0.1  # a real field (mm), not just the zeros of the reference pose

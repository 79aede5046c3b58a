"""dtlib.viewer: geometry of the MuJoCo → viser converter, action-chunk paths, the served layers,
bad input, and the scene as headless Chromium draws it."""

import math
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dtlib.core import kinematics as kin
from dtlib.core.camera import wrist_camera
from dtlib.core.config import get_preset
from dtlib.core.se3 import pose7_to_matrix
from dtlib.viewer import (
    TDAChunks,
    coloured_fraction,
    demo_episode,
    draw_boxes,
    drawn_fraction,
    find_chromium,
    integrate_chunk,
    load_episode,
    screenshot,
    start_viewer,
    synthetic_tda,
)
from dtlib.viewer.app import TOOL_TIP, tool_points
from dtlib.viewer.mjscene import MujocoLayer, geom_mesh, primitive_mesh
from dtlib.viewer.standin import synthetic_episode

SMOKE = get_preset("smoke")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(SMOKE, steps=16, seed=0)


def _volume(verts, faces):
    """Signed volume of a closed triangle mesh (divergence theorem): > 0 iff faces point outward."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


@pytest.mark.parametrize("gtype,size,volume", [
    (6, (0.1, 0.2, 0.3), 8 * 0.1 * 0.2 * 0.3),
    (2, (0.2, 0, 0), 4 / 3 * math.pi * 0.2**3),
    (4, (0.1, 0.2, 0.3), 4 / 3 * math.pi * 0.1 * 0.2 * 0.3),
    (3, (0.05, 0.1, 0), 4 / 3 * math.pi * 0.05**3 + math.pi * 0.05**2 * 0.2),
    (5, (0.05, 0.1, 0), math.pi * 0.05**2 * 0.2),
])
def test_primitive_meshes_are_closed_outward_and_of_the_right_volume(gtype, size, volume):
    verts, faces = primitive_mesh(gtype, np.array(size, dtype=float), n=24)
    assert _volume(verts, faces) == pytest.approx(volume, rel=0.03)
    # merge coincident vertices (UV-sphere poles and seams), drop the degenerate triangles; then every
    # edge is shared by exactly two triangles in opposite directions: the surface is closed
    _, ids = np.unique(np.round(verts, 9), axis=0, return_inverse=True)
    faces = ids.ravel()[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fwd = {tuple(e) for e in edges}
    assert len(fwd) == len(edges) and all((b, a) in fwd for a, b in fwd)


def test_primitive_mesh_rejects_bad_input():
    with pytest.raises(ValueError, match="size"):
        primitive_mesh(6, np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="geom_type"):
        primitive_mesh(7, np.ones(3))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_integrated_chunk_retraces_the_poses_it_was_made_from(seed):
    rng = np.random.default_rng(seed)
    H = int(rng.integers(1, 12))
    rots = Rotation.random(H + 1, random_state=seed)
    pos = rng.normal(0, 0.3, (H + 1, 3))
    actions = np.zeros((H, 7))
    actions[:, :3] = pos[1:] - pos[:-1]
    actions[:, 3:6] = (rots[1:] * rots[:-1].inv()).as_rotvec()  # base-frame increments
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = rots[0].as_matrix(), pos[0]
    path = integrate_chunk(T0, actions)
    assert path.shape == (H + 1, 4, 4)
    assert np.allclose(path[:, :3, 3], pos, atol=1e-9)
    assert np.allclose(path[:, :3, :3], rots.as_matrix(), atol=1e-9)


def test_integrate_chunk_rejects_bad_shapes():
    with pytest.raises(ValueError, match="actions"):
        integrate_chunk(np.eye(4), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="T_base_ee"):
        integrate_chunk(np.eye(3), np.zeros((3, 7)))
    with pytest.raises(ValueError, match="draft"):
        TDAChunks(np.zeros((4, 3)), np.zeros((4, 3, 7)))


def test_synthetic_tda_keeps_final_as_recorded_and_bounds_the_draft():
    actions = np.random.default_rng(0).normal(0, 0.01, (30, 7))
    tda = synthetic_tda(actions, 6, seed=3, spread=0.02)
    assert tda.steps == 30 and tda.final.shape == (30, 6, 7)
    assert np.array_equal(tda.final[4], actions[4:10]) and np.array_equal(tda.final[27, 3:], np.zeros((3, 7)))
    gap = np.linalg.norm((tda.draft - tda.final)[..., :3].sum(1), axis=1)
    assert gap.max() <= 0.02 + 1e-12 and gap.max() > 0.01
    assert np.array_equal(tda.draft[..., 3:], tda.final[..., 3:])


def test_draw_boxes_outlines_visible_boxes_only():
    img = np.zeros((10, 20, 3), np.uint8)
    boxes = np.array([[1.5, 2.5, 7.5, 6.5, 1.0], [10.5, 1.5, 15.5, 8.5, 0.0]], np.float32)
    out = draw_boxes(img, boxes, scale=2, width=1)
    assert out.shape == (20, 40, 3)
    lit = out.any(-1)
    rows, cols = np.nonzero(lit)
    # left box spans pixel edges u ∈ [1.5, 7.5] → enlarged columns 4..15, rows 6..13
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (4, 15, 6, 13)
    assert not lit[6:14, 5:15].all() and not lit[:, 20:].any()  # an outline; the invisible box is not drawn
    assert tuple(out[6, 4]) == (255, 140, 0)


MJCF_ALL_GEOMS = """<mujoco><asset><mesh name="tet" vertex="0 0 0 0.1 0 0 0 0.1 0 0 0 0.1"/></asset>
<worldbody><geom name="floor" type="plane" size="1 1 0.1"/>
<body name="b" pos="0.1 0.2 0.3" euler="0.3 0.2 0.1"><joint type="free"/>
<geom name="box" type="box" size="0.1 0.2 0.05" pos="0.05 0 0" rgba="1 0 0 1"/>
<geom name="sphere" type="sphere" size="0.05" pos="0 0.1 0"/>
<geom name="capsule" type="capsule" fromto="0 0 0 0.1 0.1 0.1" size="0.02"/>
<geom name="cylinder" type="cylinder" size="0.03 0.04" euler="1 0 0"/>
<geom name="ellipsoid" type="ellipsoid" size="0.03 0.04 0.05"/>
<geom name="mesh" type="mesh" mesh="tet" pos="0 0 0.2"/>
<geom name="hidden" type="box" size="0.1 0.1 0.1" group="3"/></body></worldbody></mujoco>"""


def test_mujoco_layer_draws_every_visual_geom_where_mujoco_puts_it():
    import mujoco
    import viser

    model = mujoco.MjModel.from_xml_string(MJCF_ALL_GEOMS)
    data = mujoco.MjData(model)
    data.qpos[:3] += (0.2, -0.1, 0.05)
    mujoco.mj_kinematics(model, data)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        layer = MujocoLayer(server, model, root="/t")
        layer.update(data)
        drawn = {model.geom(g.geom_id).name: g for g in layer.geoms}
        assert set(drawn) == {"floor", "box", "sphere", "capsule", "cylinder", "ellipsoid", "mesh"}
        for name, g in drawn.items():
            h = g.handle
            assert np.allclose(h.position, data.geom_xpos[g.geom_id], atol=1e-9), name
            R = Rotation.from_quat(h.wxyz, scalar_first=True).as_matrix()
            assert np.allclose(R, data.geom_xmat[g.geom_id].reshape(3, 3), atol=1e-6), name
            # the drawn vertices, posed, are where MuJoCo has the geom's surface
            verts, _ = geom_mesh(model, g.geom_id)
            assert np.allclose(h.vertices, verts, atol=1e-6), name
        assert tuple(drawn["box"].handle.color) == (255, 0, 0)
    finally:
        server.stop()


def test_viewer_layers_follow_the_episode(episode):
    arrays, attrs = episode
    T, H = arrays["action"].shape[0], 5
    rng = np.random.default_rng(1)
    draft = rng.normal(0, 0.002, (T, H, 7))
    final = draft + np.array([0, 0.003, 0, 0, 0, 0, 0])
    handle = start_viewer(episode, port=free_port(), tda=TDAChunks(draft, final), chunk=H, verbose=False)
    try:
        assert handle.url.startswith("http://127.0.0.1:")
        assert handle.server.get_host() == "127.0.0.1"
        t = 6
        handle.set_step(t)
        assert handle.step == t
        T_ee = pose7_to_matrix(arrays["obs/ee_pose"][t])
        n = handle.nodes
        # the synthetic actions are the recorded Δ-poses: integrating the chunk retraces the flange path
        # (paths are drawn at the fingertips, TOOL_TIP along the flange z)
        tips = np.stack([pose7_to_matrix(e) for e in arrays["obs/ee_pose"]])
        tips = tips[:, :3, 3] + TOOL_TIP * tips[:, :3, 2]
        action_pts = n["path_action"].points
        assert np.allclose(action_pts[-1, 1], tips[t + H], atol=1e-5)
        assert np.allclose(n["path_recorded"].points[:, 0], tips[t : t + H], atol=1e-6)
        for name, chunks in (("draft", draft), ("final", final)):
            ref = tool_points(integrate_chunk(T_ee, chunks[t]))
            assert np.allclose(n[f"path_{name}"].points[:, 0], ref[:-1], atol=1e-6)
            assert np.allclose(n[f"path_{name}"].points[-1, 1], ref[-1], atol=1e-6)
        assert np.allclose(n["path_final"].points[-1, 1] - n["path_draft"].points[-1, 1], [0, 0.003 * H, 0], atol=1e-6)
        assert "TDA: final − draft end point 15.0 mm" in handle.gui["readout"].content
        wrist = wrist_camera(T_ee, 64, 36).T_base_cam
        assert np.allclose(n["wrist"].position, wrist[:3, 3], atol=1e-6)
        S = arrays["obs/sensor_pose"][t, 1].astype(float)
        assert np.allclose(n["sensor_right"].position, S[:3, 3], atol=1e-6)
        assert np.allclose(Rotation.from_quat(n["tactile_right"].wxyz, scalar_first=True).as_matrix(), S[:3, :3],
                           atol=1e-5)
        assert np.array_equal(n["tactile_left"].image, arrays["obs/tactile_rgb"][t, 0])
        sm = handle.gui["info"].content
        assert "**Task:** peg_in_hole" in sm and "**Success:** yes" in sm
        handle.layers["TDA draft / final"].value = False
        handle.layers["sensor boxes"].value = False
        assert not n["path_draft"].visible and not n["path_final"].visible and n["path_action"].visible
        big = draw_boxes(arrays["obs/wrist_rgb"][t], np.zeros((2, 5)), n["wrist"].image.shape[1] // 64)
        assert np.array_equal(n["wrist"].image, big)  # boxes off: the plain (enlarged) frame
        with pytest.raises(ValueError, match="t must be"):
            handle.set_step(T)
    finally:
        handle.stop()
    handle.stop()  # idempotent


def test_play_advances_the_timeline_and_pause_holds_it(episode):
    import time

    handle = start_viewer(episode, port=free_port(), verbose=False)
    try:
        handle.gui["play"].value = True  # a click
        deadline = time.monotonic() + 5
        while handle.step < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert handle.step >= 3 and handle.gui["play"].label == "Pause"
        handle.gui["play"].value = True
        time.sleep(0.1)
        held = handle.step
        time.sleep(0.3)  # 9 control periods at 30 Hz
        assert handle.step == held and handle.gui["play"].label == "Play"
    finally:
        handle.stop()


def test_gel_geoms_sit_at_the_recorded_sensor_poses(episode):
    arrays, attrs = episode
    from dtlib.viewer.standin import scene_model_for

    scene, _ = scene_model_for(arrays, attrs)
    t = 9
    scene.set_state(arrays["obs/joint_pos"][t], float(arrays["obs/gripper"][t]), arrays["privileged/object_pose"][t])
    for i, side in enumerate(kin.SENSOR_SIDES):
        g = scene.model.geom(f"gel_{side}").id
        normal = arrays["obs/sensor_pose"][t, i, :3, 2].astype(float)
        surface = arrays["obs/sensor_pose"][t, i, :3, 3].astype(float)
        # the gel box's centre lies half a gel thickness behind the surface, along −normal
        assert np.allclose(scene.data.geom_xpos[g], surface - normal * kin.GEL_THICKNESS / 2, atol=1e-5)


def test_bad_episode_files_are_named(tmp_path):
    missing = tmp_path / "nope.h5"
    with pytest.raises(ValueError, match="nope.h5"):
        load_episode(missing)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(ValueError, match="junk.h5"):
        load_episode(junk)
    with pytest.raises(ValueError, match=r"ep\.npz"):
        load_episode(tmp_path / "ep.npz")
    # the `view` command alone (dtlib.__main__ would import every command module, torch included;
    # importing triton after a MuJoCo EGL context exists segfaults on this machine)
    import argparse

    from dtlib.viewer import add_cli

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["view", "--episode", str(junk), "--port", str(free_port())])
    with pytest.raises(SystemExit, match="junk.h5"):
        args.func(args)
    with pytest.raises(SystemExit, match="exactly one"):
        args = parser.parse_args(["view", "--episode", str(junk), "--synthetic"])
        args.func(args)


def test_bad_arrays_are_rejected(episode):
    arrays, attrs = episode
    broken = dict(arrays)
    broken["action"] = arrays["action"][:-1]
    with pytest.raises(ValueError, match="action"):
        load_episode((broken, attrs))


def test_browser_shows_the_scene_and_the_task(tmp_path):
    if find_chromium() is None:
        pytest.skip("no Chromium on this machine (Debian package `chromium`; .ci installs it)")
    episode, _ = demo_episode(SMOKE, "peg_in_hole", seed=0)  # the expert's smoke rollout
    handle = start_viewer(episode, port=free_port(), verbose=False)
    try:
        shot = screenshot(handle.url, tmp_path / "scene.png", wait_s=1.0, size=(800, 500),
                          wait_text="peg_in_hole", timeout_s=40, min_drawn=0.10)
    finally:
        handle.stop()
    assert shot.path.is_file()
    assert "peg_in_hole" in shot.page_text and "Success: yes" in shot.page_text
    x, y, w, h = shot.canvas_box
    left = shot.image[y : y + h, x : x + int(0.55 * w)]  # the GUI panel sits on the right
    not_white = drawn_fraction(shot.image, shot.canvas_box)
    assert not_white > 0.10, f"canvas looks blank: {not_white:.1%} non-background pixels"
    assert coloured_fraction(left, 40) > 0.002  # the robot, the objects, the coloured layers

"""A stand-in scene and a synthetic episode, for the viewer without a simulator rollout.

`standin_scene(n_objects)` builds a small MuJoCo model from `dtlib.core.kinematics` alone: the Nova 2
DH chain (hinge about the parent z, offset (a, 0, d), twist Rx(α), as in
`dtlib.eval.verify.mujoco_dh_chain_xml`) with capsule links, our parallel-jaw gripper with the two gel
pads at the sensor mounts, a table whose top is the base plane z = 0, `n_objects` free boxes,
and the TPV and wrist cameras of `dtlib.core.camera` (MuJoCo looks along −z with +y up; OpenCV along
+z with +y down: ``R_mj = R_cv · diag(1, −1, −1)``; MuJoCo takes a vertical fov and no principal
point offset, a sub-pixel shift at the preset sizes). It is *not* the simulator's model; the
viewer draws it only for an episode the twin has no model of (variant ``"standin"`` or unknown).

`synthetic_episode(preset, steps, seed)` is an episode dict that passes `dtlib.data.episode`'s
validation and is geometrically consistent (flange and sensor poses from the forward kinematics,
boxes from `dtlib.core.camera.sensor_box`, RGB rendered from the twin's model of the task's first
variant with the held object posed in the gripper and the fixture where the seed puts it, actions =
the Δ-poses between consecutive flange poses) but with
no physics: the arm follows a smooth joint-space motion and the tactile images are a drawn blob.
It is marked with the extra attribute ``synthetic = True``.
"""

from __future__ import annotations

import math

import numpy as np

from dtlib.core import camera as cam
from dtlib.core import kinematics as kin
from dtlib.core.se3 import mat_to_quat, pose7, rotvec
from dtlib.viewer.scenes import SceneModel, sim_scene

TABLE_HALF = (0.6, 0.6, 0.02)  # m, half-extents of the stand-in table (top at z = 0)
TABLE_CENTRE = (0.45, -0.35)  # m, table centre in the base x, y plane
OBJECT_HALF = 0.015  # m, half-edge of each stand-in object cube
FINGER_THICKNESS = 0.010  # m, finger plate behind each gel pad


def _f(x: float) -> str:
    return f"{x:.6g}"


def _cam_xml(name: str, T_cv: np.ndarray, fovy: float) -> str:
    R = np.asarray(T_cv, dtype=float)[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    q = mat_to_quat(R)
    p = T_cv[:3, 3]
    return (f'<camera name="{name}" pos="{" ".join(map(_f, p))}" quat="{" ".join(map(_f, q))}" '
            f'fovy="{_f(fovy)}"/>')


def standin_xml(n_objects: int = 1, image_hw: tuple[int, int] = (72, 128)) -> str:
    """MJCF of the stand-in scene (see the module docstring)."""
    if not isinstance(n_objects, int) or n_objects < 0:
        raise ValueError(f"n_objects must be an integer ≥ 0, got {n_objects!r}")
    H, W = image_hw
    fovy = cam.tpv_camera(W, H).fov_y
    gel_h, gel_w = kin.GEL_FIELD
    z0, z1 = kin.GRIPPER_PALM_LENGTH, kin.GRIPPER_PALM_LENGTH + kin.GRIPPER_FINGER_LENGTH
    fingers = ""
    for side, sign in (("left", 1), ("right", -1)):
        y_gel = sign * kin.GEL_THICKNESS / 2
        y_plate = sign * (kin.GEL_THICKNESS + FINGER_THICKNESS / 2)
        fingers += (
            f'<body name="finger_{side}"><joint name="finger_{side}" type="slide" axis="0 {sign} 0" '
            f'range="0 {_f(kin.GRIPPER_MAX_OPENING / 2)}"/>'
            f'<geom name="finger_{side}" type="box" size="0.012 {_f(FINGER_THICKNESS / 2)} {_f((z1 - z0) / 2)}" '
            f'pos="0 {_f(y_plate)} {_f((z0 + z1) / 2)}" rgba="0.25 0.25 0.28 1"/>'
            f'<geom name="gel_{side}" type="box" size="{_f(gel_w / 2)} {_f(kin.GEL_THICKNESS / 2)} {_f(gel_h / 2)}" '
            f'pos="0 {_f(y_gel)} {_f(kin.SENSOR_Z)}" rgba="0.75 0.8 0.95 1"/></body>'
        )
    wrist_T = cam.WRIST_T_EE_CAM
    gripper = (f'<geom name="palm" type="box" size="0.03 0.05 {_f(z0 / 2)}" pos="0 0 {_f(z0 / 2)}" '
               f'rgba="0.3 0.3 0.33 1"/>{fingers}{_cam_xml("wrist", wrist_T, fovy)}')
    body = gripper
    link_rgba = "0.85 0.86 0.88 1"
    for i in reversed(range(6)):
        _, d, a, alpha = kin.NOVA2_DH[i]
        quat = f"{math.cos(alpha / 2)} {math.sin(alpha / 2)} 0 0"
        link = (f'<geom name="link{i}" type="capsule" size="0.035" fromto="0 0 0 {_f(a)} 0 {_f(d)}" '
                f'rgba="{link_rgba}"/>') if abs(a) + abs(d) > 1e-9 else ""
        body = (f'<body name="j{i}"><joint name="q{i}" type="hinge" axis="0 0 1"/>'
                f'<geom name="joint{i}" type="cylinder" size="0.045 0.05" rgba="0.2 0.45 0.8 1"/>{link}'
                f'<body name="f{i}" pos="{_f(a)} 0 {_f(d)}" quat="{quat}">{body}</body></body>')
    objects = "".join(
        f'<body name="object{k}" pos="0.5 {-0.3 + 0.05 * k} {OBJECT_HALF}"><freejoint name="object{k}"/>'
        f'<geom name="object{k}" type="box" size="{OBJECT_HALF} {OBJECT_HALF} {OBJECT_HALF}" '
        f'rgba="0.9 0.35 0.15 1"/></body>' for k in range(n_objects))
    tx, ty = TABLE_CENTRE
    return (
        f'<mujoco model="viewer_standin"><visual><global offwidth="{W}" offheight="{H}"/>'
        f'<quality shadowsize="0"/><headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35"/></visual>'
        f'<worldbody>'
        f'<light pos="0.4 -0.3 2" dir="0 0 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>'
        f'<geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.82 0.82 0.8 1"/>'
        f'<geom name="table" type="box" size="{" ".join(map(_f, TABLE_HALF))}" '
        f'pos="{_f(tx)} {_f(ty)} {_f(-TABLE_HALF[2])}" rgba="0.62 0.46 0.3 1"/>'
        f'<geom name="robot_base" type="cylinder" size="0.07 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.22 1"/>'
        f'{_cam_xml("tpv", cam.TPV_T_BASE_CAM, fovy)}{body}{objects}</worldbody></mujoco>'
    )


def standin_scene(n_objects: int = 1, image_hw: tuple[int, int] = (72, 128)) -> SceneModel:
    """The stand-in model with its state setter (arm joints, finger travel, free objects)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(standin_xml(n_objects, image_hw))
    data = mujoco.MjData(model)
    arm = [model.joint(f"q{i}").qposadr[0] for i in range(6)]
    fingers = [model.joint(f"finger_{s}").qposadr[0] for s in kin.SENSOR_SIDES]
    objs = [model.joint(f"object{k}").qposadr[0] for k in range(n_objects)]

    def set_state(q: np.ndarray, opening: float, object_pose: np.ndarray) -> None:
        data.qpos[arm] = np.asarray(q, dtype=float) + kin.NOVA2_DH[:, 0]
        data.qpos[fingers] = float(opening) / 2
        for k, adr in enumerate(objs[: len(object_pose)]):
            data.qpos[adr : adr + 7] = object_pose[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)  # camera poses (mj_kinematics leaves them out)

    return SceneModel(model, data, set_state, "stand-in model (dtlib.viewer.standin), not the simulator's")


def _synthetic_scene(task: str, seed: int, image_hw, tactile_hw, T_ee: np.ndarray):
    """The twin's model of `task` (first variant) with its objects posed."""
    from dtlib.sim import tasks

    steps = len(T_ee)
    variant = tasks.variants(task)[0]
    spec = tasks.sample_episode(task, int(seed))
    scene = sim_scene(task, variant.name, int(seed), image_hw, tactile_hw)
    held = np.array([T @ tasks.grasp_transform(variant, (0.0, 0.0, 0.0)) for T in T_ee])
    fixture = tasks.fixture_transform(spec)
    obj = np.zeros((steps, 2, 7), dtype=np.float32)
    obj[:, 0] = [pose7(T, dtype=float) for T in held]
    obj[:, 1] = pose7(fixture, dtype=float)
    return scene, obj, variant.name


def synthetic_episode(preset, steps: int = 24, seed: int = 0, task: str = "peg_in_hole") -> tuple[dict, dict]:
    """A schema-valid, geometrically consistent synthetic episode ``(arrays, attrs)`` (module doc)."""
    import mujoco

    if not isinstance(steps, int) or steps < 2:
        raise ValueError(f"steps must be an integer ≥ 2, got {steps!r}")
    rng = np.random.default_rng(seed)
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    s = np.linspace(0.0, 1.0, steps)
    phase = 0.5 - 0.5 * np.cos(math.pi * s)  # smooth 0 → 1
    dq = np.array([0.25, 0.15, 0.1, -0.1, 0.2, 0.3]) * rng.uniform(0.6, 1.0, 6)
    q = (kin.NOVA2_HOME[None] + phase[:, None] * dq[None]).astype(np.float32)
    opening = (0.05 - 0.03 * phase).astype(np.float32)
    T_ee = kin.forward_kinematics(q.astype(float))
    ee_pose = np.stack([pose7(T) for T in T_ee])
    sensor = np.stack([kin.sensor_pose(q.astype(float), side, opening.astype(float)) for side in kin.SENSOR_SIDES], 1)
    action = np.zeros((steps, 7), dtype=np.float32)
    for t in range(steps):
        t1 = min(t + 1, steps - 1)
        action[t, :3] = T_ee[t1, :3, 3] - T_ee[t, :3, 3]
        action[t, 3:6] = rotvec(T_ee[t1, :3, :3] @ T_ee[t, :3, :3].T)
        action[t, 6] = opening[t1]
    scene, obj, variant = _synthetic_scene(task, seed, (H, W), (h, w), T_ee)
    renderer = mujoco.Renderer(scene.model, H, W)
    tpv_rgb = np.zeros((steps, H, W, 3), np.uint8)
    wrist_rgb = np.zeros_like(tpv_rgb)
    box_tpv = np.zeros((steps, 2, 5), np.float32)
    box_wrist = np.zeros_like(box_tpv)
    tpv = cam.tpv_camera(W, H)
    try:
        for t in range(steps):
            scene.set_state(q[t], float(opening[t]), obj[t])
            for name, out in (("tpv", tpv_rgb), ("wrist", wrist_rgb)):
                renderer.update_scene(scene.data, camera=name)
                out[t] = renderer.render()
            wrist = cam.wrist_camera(T_ee[t], W, H)
            for i in range(2):
                for camera, boxes in ((tpv, box_tpv), (wrist, box_wrist)):
                    box = cam.sensor_box(camera, sensor[t, i], margin=2.0)
                    if box is not None:
                        boxes[t, i] = box.as_array()
    finally:
        renderer.close()
    yy, xx = np.mgrid[0:h, 0:w]
    depth = np.zeros((steps, 2, h, w), np.float32)
    for i in range(2):
        cy, cx = h * (0.4 + 0.2 * i), w * (0.35 + 0.3 * phase)
        depth[:, i] = (phase[:, None, None] * 0.8
                       * np.exp(-((yy - cy) ** 2 + (xx[None] - cx[:, None, None]) ** 2) / (2 * (0.12 * h) ** 2)))
    shade = (np.clip(depth / 0.8, 0, 1) * 255).astype(np.uint8)
    tactile_rgb = np.stack([70 + shade // 2, 60 + shade // 3, 160 + shade // 3], -1).astype(np.uint8)
    arrays = {
        "obs/tpv_rgb": tpv_rgb, "obs/wrist_rgb": wrist_rgb, "obs/tactile_rgb": tactile_rgb,
        "obs/tactile_depth": depth, "obs/tactile_shear": np.zeros((steps, 2, h, w, 2), np.float32),
        "obs/joint_pos": q, "obs/ee_pose": ee_pose, "obs/gripper": opening,
        "obs/sensor_pose": sensor.astype(np.float32), "obs/box_wrist": box_wrist, "obs/box_tpv": box_tpv,
        "action": action, "privileged/object_pose": obj,
        "privileged/in_hand_offset": np.zeros((steps, 3), np.float32),
        "privileged/contact_force": depth.sum((2, 3)).astype(np.float32) * 1e-3,
        "privileged/command_offset": np.zeros((steps, 2), np.float32),
    }
    attrs = {"task": task, "engine": "mujoco", "seed": int(seed), "success": True,
             "instruction": "Insert the peg into the hole (synthetic viewer demo).", "preset": preset.name,
             "variant": variant, "control_hz": float(preset.sim.control_hz),
             "physics_dt": float(preset.sim.physics_dt), "synthetic": True}
    return arrays, attrs


def scene_model_for(arrays: dict, attrs: dict) -> tuple[SceneModel, str | None]:
    """The twin's model for this episode, else the stand-in; second item: why the stand-in (or None)."""
    H, W = arrays["obs/tpv_rgb"].shape[1:3]
    h, w = arrays["obs/tactile_rgb"].shape[2:4]
    reason = None
    if attrs.get("variant") == "standin":
        reason = "a synthetic stand-in episode"
    else:
        try:
            return sim_scene(str(attrs.get("task")), str(attrs.get("variant")), attrs.get("seed"),
                             (int(H), int(W)), (int(h), int(w))), None
        except (ValueError, KeyError) as err:
            reason = f"the twin has no model for this episode ({err})"
    n_objects = int(arrays["privileged/object_pose"].shape[1])
    return standin_scene(n_objects, (int(H), int(W))), reason

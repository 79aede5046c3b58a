"""MJCF generation for the MuJoCo digital twin (§4.1, App. A; docs/ARCHITECTURE.md §4, §9).

Everything here is derived from `dtlib.core.kinematics` and `dtlib.core.camera` — no hand-copied numbers:

- The arm is a chain of six bodies built from `NOVA2_DH`. Body ``link{i}`` carries a hinge about its
  own z axis at its origin (joint ``q{i}``, MuJoCo ``qpos = q`` exactly); its child sits at the fixed
  standard-DH transform ``Rz(θ_off,i) · Tz(d_i) · Tx(a_i) · Rx(α_i)``. The flange body ``flange`` is
  the sixth such transform, so MuJoCo's flange pose equals `forward_kinematics(q)`.
- The gripper hangs off the flange: a palm box and two fingers on slide joints along the flange y
  axis (joint value = half the opening), each carrying a gel pad whose site ``gel_<side>`` is exactly
  `sensor_pose(q, side, opening)`. The pad's *collision* box is recessed `GEL_RECESS` behind the gel
  surface — the rigid stand-in for the compliant gel: an object held by the pads sinks
  `GEL_RECESS` into the undeformed gel, which is what the indentation map measures.
- One orthographic depth camera per pad (``tac_<side>``) sits `TACTILE_CAM_BACK` behind the gel
  surface looking out along the sensor normal; rendering it with only the scene/object geom groups
  visible gives the object's depth into the gel (a rangefinder would skip the pad's own body's geoms,
  docs/ARCHITECTURE.md §9; a depth render with groups avoids the issue altogether).
- ``tpv`` and ``wrist`` cameras use the paper's K scaled to the preset resolution through MuJoCo's
  ``focalpixel``/``principal``/``sensorsize``/``resolution`` attributes (tested against
  `Camera.project`). Rendering is made cheap (docs/ARCHITECTURE.md §8): no multisampling, no shadow map, no
  reflections, and coarse tessellation where it is invisible (``numstacks="2" numquads="1"``; the
  table plane drawn as one grid cell); curved sides keep ``numslices="40"`` so a 6 mm peg's facets
  stay within 0.02 mm of the true surface in the indentation maps. On llvmpipe this takes a TPV render
  from ≈ 5 ms to ≈ 0.35 ms.
- Grasp creep (docs/ARCHITECTURE.md §9): ``cone="elliptic"``, ``impratio`` and ``noslip_iterations`` from the
  options (`MjcfOptions`).

Geom groups: 0 static scene, 1 robot, 2 task objects, 5 visual-only TPV occluder. Task objects come
from engine-agnostic `dtlib.sim.tasks.ObjectSpec`s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.camera import PAPER_K, PAPER_K_SIZE, TPV_T_BASE_CAM, WRIST_T_EE_CAM
from dtlib.core.se3 import mat_to_quat

GEL_RECESS = 0.001  # m: the pad's collision surface lies this far behind the undeformed gel surface
TACTILE_CAM_BACK = 0.010  # m: the tactile depth camera sits this far behind the gel surface
PAD_HALF = (0.011, 0.014)  # m: half extent of the gel pad along flange x and z (covers GEL_FIELD)
FINGER_THICKNESS = 0.008  # m: finger plate behind the gel, along flange y
GROUP_SCENE, GROUP_ROBOT, GROUP_OBJECT, GROUP_OCCLUDER = 0, 1, 2, 5


@dataclass(frozen=True)
class MjcfOptions:
    """Physics options of the generated model."""

    timestep: float = 1 / 240  # s, MuJoCo timestep (finer than the paper's 1/60 ÷ 2 for tight contact)
    impratio: float = 10.0  # frictional-to-normal impedance ratio (elliptic cones, anti-creep)
    noslip_iterations: int = 4  # noslip solver passes (docs/ARCHITECTURE.md §9: removes most grasp creep)
    iterations: int = 30  # main solver iterations
    arm_kp: float = 4000.0  # N m / rad, joint position gain of the arm actuators
    arm_damping: float = 50.0  # N m s / rad, joint damping of the arm
    arm_armature: float = 0.1  # kg m², rotor inertia added to each arm joint (stabilises the PD)
    finger_kp: float = 3000.0  # N / m, position gain of each finger actuator
    finger_force: float = 10.0  # N, force limit of each finger (grip force)
    pad_friction: float = 1.2  # sliding friction of the gel pads


def _fmt(v: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]])


def _pose_attr(T: np.ndarray) -> str:
    return f'pos="{_fmt(T[:3, 3])}" quat="{_fmt(mat_to_quat(T[:3, :3]))}"'


def _cv_to_mj(R_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera axes (+z forward, +y down) → MuJoCo camera axes (−z forward, +y up)."""
    return R_cv @ np.diag([1.0, -1.0, -1.0])


def _camera_xml(name: str, T_parent_cam_cv: np.ndarray, hw: tuple[int, int]) -> str:
    """A perspective camera with the paper's K scaled to ``hw = (H, W)``."""
    H, W = hw
    sx, sy = W / PAPER_K_SIZE[0], H / PAPER_K_SIZE[1]
    fx, fy = PAPER_K[0, 0] * sx, PAPER_K[1, 1] * sy
    cx, cy = (PAPER_K[0, 2] + 0.5) * sx - 0.5, (PAPER_K[1, 2] + 0.5) * sy - 0.5
    T = T_parent_cam_cv.copy()
    T[:3, :3] = _cv_to_mj(T[:3, :3])
    # MuJoCo's principalpixel is the offset of the image centre from the principal point (measured
    # against Camera.project in tests/test_sim_mujoco.py); sensorsize in pixels.
    px, py = -(cx - (W - 1) / 2), -(cy - (H - 1) / 2)
    return (
        f'<camera name="{name}" {_pose_attr(T)} resolution="{W} {H}" sensorsize="{W} {H}" '
        f'focalpixel="{fx:.9g} {fy:.9g}" principalpixel="{px:.9g} {py:.9g}"/>'
    )


def _arm_xml(opts: MjcfOptions, gripper: str) -> str:
    """Nested bodies link0..link5 + flange: link{i+1} sits at DH row i's fixed transform in link{i}."""
    dh = kin.NOVA2_DH
    radii = (0.05, 0.045, 0.04, 0.035, 0.035, 0.032)
    fixed = [_dh(*row) for row in dh]
    inner = f'<body name="flange" {_pose_attr(fixed[5])} gravcomp="1">{gripper}</body>'
    for i in reversed(range(6)):
        child_pos = fixed[i][:3, 3]
        geom = ""
        if float(np.linalg.norm(child_pos)) > 1e-6:
            geom = (f'<geom type="cylinder" fromto="0 0 0 {_fmt(child_pos)}" size="{radii[i]}" '
                    f'group="{GROUP_ROBOT}" contype="0" conaffinity="0" rgba="0.85 0.86 0.88 1" mass="0.6"/>')
        pose = "" if i == 0 else _pose_attr(fixed[i - 1])
        inner = (
            f'<body name="link{i}" {pose} gravcomp="1"><joint name="q{i}" type="hinge" axis="0 0 1" '
            f'damping="{opts.arm_damping}" armature="{opts.arm_armature}" range="-6.2832 6.2832"/>'
            f'<geom type="cylinder" size="{radii[i] * 1.05} {radii[i]}" group="{GROUP_ROBOT}" contype="0" '
            f'conaffinity="0" rgba="0.25 0.27 0.3 1" mass="0.4"/>{geom}{inner}</body>'
        )
    return inner


def _gripper_xml(opts: MjcfOptions, wrist_hw: tuple[int, int], tac_hw: tuple[int, int]) -> str:
    palm_z = kin.GRIPPER_PALM_LENGTH
    tip_z = kin.GRIPPER_PALM_LENGTH + kin.GRIPPER_FINGER_LENGTH
    fingers = ""
    for side, sign in (("left", 1.0), ("right", -1.0)):
        T_es = kin.sensor_mount(side, 0.0)
        th, pad_x, pad_z = kin.GEL_THICKNESS, PAD_HALF[0], PAD_HALF[1]
        gel_y = sign * th / 2  # gel layer centre (surface at y = 0 in the finger frame at zero opening)
        col_y = sign * (GEL_RECESS + (th - GEL_RECESS) / 2)
        fin_y = sign * (th + FINGER_THICKNESS / 2)
        fin_half_z = (tip_z - palm_z) / 2
        T_cam = T_es.copy()
        T_cam[:3, 3] = T_es[:3, 3] - T_es[:3, 2] * TACTILE_CAM_BACK
        T_cam[:3, :3] = _cv_to_mj(T_es[:3, :3])  # looks along the sensor +z (out of the gel)
        h, w = tac_hw
        fingers += (
            f'<body name="finger_{side}" gravcomp="1">'
            f'<joint name="finger_{side}" type="slide" axis="0 {sign:g} 0" range="0 {kin.GRIPPER_MAX_OPENING / 2}" '
            f'damping="20" armature="0.01"/>'
            f'<geom name="finger_{side}" type="box" size="0.012 {FINGER_THICKNESS / 2} {fin_half_z}" '
            f'pos="0 {fin_y:.9g} {palm_z + fin_half_z:.9g}" group="{GROUP_ROBOT}" rgba="0.2 0.2 0.22 1" mass="0.05" '
            f'friction="{opts.pad_friction} 0.005 0.0001"/>'
            f'<geom name="gel_{side}" type="box" size="{pad_x} {th / 2} {pad_z}" '
            f'pos="0 {gel_y:.9g} {kin.SENSOR_Z:.9g}" '
            f'group="{GROUP_ROBOT}" contype="0" conaffinity="0" rgba="0.75 0.78 0.8 1" mass="0.001"/>'
            f'<geom name="pad_{side}" type="box" size="{pad_x} {(th - GEL_RECESS) / 2} {pad_z}" '
            f'pos="0 {col_y:.9g} {kin.SENSOR_Z:.9g}" group="3" rgba="1 0 0 0.3" mass="0.005" '
            f'friction="{opts.pad_friction} 0.005 0.0001" priority="1" condim="6"/>'
            f'<site name="gel_{side}" {_pose_attr(T_es)} size="0.002"/>'
            f'<camera name="tac_{side}" {_pose_attr(T_cam)} projection="orthographic" fovy="{kin.GEL_FIELD[0]:.9g}" '
            f'resolution="{w} {h}"/>'
            f"</body>"
        )
    wrist = _camera_xml("wrist", WRIST_T_EE_CAM, wrist_hw)
    return (
        f'<site name="flange" size="0.004"/>{wrist}'
        f'<geom name="palm" type="box" size="0.03 0.05 {palm_z / 2}" pos="0 0 {palm_z / 2}" group="{GROUP_ROBOT}" '
        f'rgba="0.3 0.3 0.33 1" mass="0.3"/>{fingers}'
    )


def shape_xml(shape, name: str, friction: float, group: int = GROUP_OBJECT) -> str:
    """One `dtlib.sim.tasks.Shape` as a MuJoCo geom."""
    size = _fmt(shape.size)
    collide = "" if shape.collide else ' contype="0" conaffinity="0"'
    return (f'<geom name="{name}" type="{shape.kind}" size="{size}" pos="{_fmt(shape.pos)}" '
            f'quat="{_fmt(shape.quat)}" rgba="{_fmt(shape.rgba)}" group="{group}" '
            f'friction="{friction:.6g} 0.005 0.0001"{collide}/>')


def object_xml(obj) -> str:
    """A `dtlib.sim.tasks.ObjectSpec` as a body (free joint when `obj.free`), geoms named ``<obj>/<i>``."""
    geoms = "".join(shape_xml(s, f"{obj.name}/{i}", obj.friction) for i, s in enumerate(obj.shapes))
    if obj.free:
        return (f'<body name="{obj.name}" pos="0 0 -1"><freejoint name="{obj.name}"/>'
                f'<inertial pos="{_fmt(obj.com)}" mass="{obj.mass:.6g}" diaginertia="{_fmt(obj.inertia)}"/>'
                f"{geoms}</body>")
    return f'<body name="{obj.name}" mocap="true" pos="0 0 -1">{geoms}</body>'


def build_mjcf(
    objects: Sequence = (),
    image_hw: tuple[int, int] = (72, 128),
    tactile_hw: tuple[int, int] = (120, 160),
    options: MjcfOptions | None = None,
    occluder: bool = True,
) -> str:
    """The whole scene as an MJCF string: table, Nova 2 arm, gripper with gels, cameras, objects."""
    opts = options or MjcfOptions()
    for name, hw in (("image_hw", image_hw), ("tactile_hw", tactile_hw)):
        if len(hw) != 2 or not all(isinstance(x, int) and x > 0 for x in hw):
            raise ValueError(f"{name} must be (H, W) positive integers, got {hw!r}")
    gripper = _gripper_xml(opts, image_hw, tactile_hw)
    arm = _arm_xml(opts, gripper)
    tpv = _camera_xml("tpv", TPV_T_BASE_CAM, image_hw)
    objs = "".join(object_xml(o) for o in objects)
    occ = ""
    if occluder:  # a cable tray above the workspace hiding part of the fixture in the TPV only
        occ = (f'<body name="occluder" mocap="true" pos="0 0 -1"><geom name="occluder" type="box" '
               f'size="0.01 0.05 0.004" group="{GROUP_OCCLUDER}" contype="0" conaffinity="0" '
               f'rgba="0.15 0.15 0.15 1"/></body>')
    actuators = "".join(
        f'<position name="q{i}" joint="q{i}" kp="{opts.arm_kp}" ctrlrange="-6.2832 6.2832"/>' for i in range(6)
    ) + "".join(
        f'<position name="finger_{s}" joint="finger_{s}" kp="{opts.finger_kp}" '
        f'ctrlrange="0 {kin.GRIPPER_MAX_OPENING / 2}" '
        f'forcerange="-{opts.finger_force} {opts.finger_force}"/>' for s in kin.SENSOR_SIDES
    )
    return f"""<mujoco model="dtlib_nova2_twin">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{opts.timestep:.9g}" cone="elliptic" impratio="{opts.impratio}" iterations="{opts.iterations}"
          noslip_iterations="{opts.noslip_iterations}" integrator="implicitfast"/>
  <size memory="8M"/>
  <statistic extent="1.5" center="0.4 -0.3 0.2"/>
  <visual>
    <quality offsamples="0" shadowsize="0" numslices="40" numstacks="2" numquads="1"/>
    <global offwidth="{2 * max(image_hw[1], tactile_hw[1], 320)}" offheight="{max(image_hw[0], tactile_hw[0], 240)}"/>
    <map znear="0.001" zfar="4"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
    <rgba haze="0.8 0.85 0.9 1"/>
  </visual>
  <default><geom solref="0.004 1" solimp="0.95 0.99 0.0005" condim="4"/></default>
  <worldbody>
    <geom name="table" type="plane" size="3 3 1.5" pos="0 0 0" rgba="0.62 0.55 0.45 1" group="{GROUP_SCENE}"
          friction="1 0.005 0.0001"/>
    {tpv}
    {arm}
    {objs}
    {occ}
  </worldbody>
  <contact><exclude body1="finger_left" body2="finger_right"/></contact>
  <actuator>{actuators}</actuator>
</mujoco>"""

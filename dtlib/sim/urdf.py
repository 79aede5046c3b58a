"""URDF generation for the PyBullet twin (the "real robot" of docs/ARCHITECTURE.md §4; §4.1, App. A).

Like `dtlib.sim.mjcf` for MuJoCo, everything is derived from `dtlib.core.kinematics` and the engine-agnostic
`dtlib.sim.tasks` objects — no hand-copied numbers:

- The arm is a chain of links ``link0 … link5`` built from `NOVA2_DH`. Revolute joint ``q{i}`` turns
  link ``link{i}`` about its own z axis at its origin; the joint's origin in the parent link is the
  fixed standard-DH transform ``Rz(θ_off) · Tz(d) · Tx(a) · Rx(α)`` of the previous row, so the link
  frame of ``link{i}`` is DH frame ``i`` composed with ``Rz(q_i)`` and the fixed link ``flange`` equals
  `forward_kinematics(q)` (tested in tests/test_sim_pybullet.py).
- The gripper: a palm box and two fingers on prismatic joints along the flange y axis (joint value =
  half the opening, as in the MuJoCo twin). Each finger carries a visual gel box, a collision pad
  recessed `GEL_RECESS` behind the gel surface (the rigid stand-in for the compliant gel) and a
  fixed, massless-looking link ``gel_<side>`` whose frame is `sensor_pose(q, side, opening)`.
- Task objects (`object_urdf`): one link whose collision and visual elements are the object's
  primitives; the inertial frame sits at the object's centre of mass (PyBullet reports base poses
  of the inertial frame; `dtlib.sim.pybullet_twin` converts back to the object frame).

PyBullet's URDF cylinders are along z with full ``length`` — the tasks' `Shape` holds MuJoCo's half
length, converted here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.se3 import mat_to_rpy, quat_to_mat, transform
from dtlib.sim.mjcf import FINGER_THICKNESS, GEL_RECESS, PAD_HALF, _dh

ARM_RADII = (0.05, 0.045, 0.04, 0.035, 0.035, 0.032)  # m, visual radius of each arm link (as the MJCF)
ARM_LINKS = tuple(f"link{i}" for i in range(6))
LINK_NAMES = ARM_LINKS + ("flange", "palm", "finger_left", "pad_left", "gel_left", "finger_right", "pad_right",
                          "gel_right")


def _f(v: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _origin(T: np.ndarray) -> str:
    return f'<origin xyz="{_f(T[:3, 3])}" rpy="{_f(mat_to_rpy(T[:3, :3]))}"/>'


def _inertial(mass: float, com=(0.0, 0.0, 0.0), inertia=(1e-4, 1e-4, 1e-4)) -> str:
    ixx, iyy, izz = inertia
    return (f'<inertial><origin xyz="{_f(com)}"/><mass value="{mass:.9g}"/>'
            f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/></inertial>')


def _geometry(kind: str, size: Sequence[float]) -> str:
    if kind == "box":
        return f'<geometry><box size="{_f(2 * np.asarray(size))}"/></geometry>'
    if kind == "cylinder":
        return f'<geometry><cylinder radius="{size[0]:.9g}" length="{2 * size[1]:.9g}"/></geometry>'
    raise ValueError(f"shape kind must be 'box' or 'cylinder', got {kind!r}")


def _visual(kind: str, size, T: np.ndarray, rgba) -> str:
    return (f'<visual>{_origin(T)}{_geometry(kind, size)}'
            f'<material name="c{_f(rgba).replace(" ", "_")}"><color rgba="{_f(rgba)}"/></material></visual>')


def _collision(kind: str, size, T: np.ndarray) -> str:
    return f"<collision>{_origin(T)}{_geometry(kind, size)}</collision>"


def _link(name: str, body: str = "", mass: float = 0.01, com=(0.0, 0.0, 0.0), inertia=(1e-5, 1e-5, 1e-5)) -> str:
    return f'<link name="{name}">{_inertial(mass, com, inertia)}{body}</link>'


def _joint(name: str, kind: str, parent: str, child: str, T: np.ndarray, axis=(0, 0, 1), lower: float = 0.0,
           upper: float = 0.0, effort: float = 1000.0) -> str:
    limit = f'<limit lower="{lower:.9g}" upper="{upper:.9g}" effort="{effort}" velocity="10"/>'
    limit = "" if kind == "fixed" else limit
    ax = f'<axis xyz="{_f(axis)}"/>' if kind != "fixed" else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f"{_origin(T)}{ax}{limit}</joint>")


def _capsule_visual(child_pos: np.ndarray, radius: float) -> str:
    """A cylinder from the link origin to the child joint (PyBullet's TinyRenderer draws cylinders cheaply)."""
    length = float(np.linalg.norm(child_pos))
    if length < 1e-6:
        return ""
    z = child_pos / length
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], 1)
    return _visual("cylinder", (radius, length / 2), transform(R, child_pos / 2), (0.85, 0.86, 0.88, 1.0))


def robot_urdf() -> str:
    """The Nova 2 arm with the parallel-jaw gripper and gel pads as a URDF string (see module docstring)."""
    fixed = [_dh(*row) for row in kin.NOVA2_DH]
    parts = ['<?xml version="1.0"?>', '<robot name="dtlib_nova2_twin">', _link("base", mass=0.0)]
    parent = "base"
    for i in range(6):
        r = ARM_RADII[i]
        body = _visual("cylinder", (r * 1.05, r), np.eye(4), (0.25, 0.27, 0.3, 1.0))
        body += _capsule_visual(fixed[i][:3, 3], r)
        parts.append(_link(f"link{i}", body, mass=0.5, inertia=(2e-3, 2e-3, 2e-3)))
        T = np.eye(4) if i == 0 else fixed[i - 1]
        parts.append(_joint(f"q{i}", "revolute", parent, f"link{i}", T, lower=-2 * math.pi, upper=2 * math.pi,
                            effort=2000.0))
        parent = f"link{i}"
    parts.append(_link("flange", mass=0.01))
    parts.append(_joint("flange", "fixed", "link5", "flange", fixed[5]))
    palm_z = kin.GRIPPER_PALM_LENGTH
    tip_z = kin.GRIPPER_PALM_LENGTH + kin.GRIPPER_FINGER_LENGTH
    palm = _visual("box", (0.03, 0.05, palm_z / 2), transform(None, (0, 0, palm_z / 2)), (0.3, 0.3, 0.33, 1.0))
    palm += _collision("box", (0.03, 0.05, palm_z / 2), transform(None, (0, 0, palm_z / 2)))
    parts.append(_link("palm", palm, mass=0.3, com=(0, 0, palm_z / 2), inertia=(3e-4, 3e-4, 3e-4)))
    parts.append(_joint("palm", "fixed", "flange", "palm", np.eye(4)))
    th, pad_x, pad_z = kin.GEL_THICKNESS, PAD_HALF[0], PAD_HALF[1]
    fin_half_z = (tip_z - palm_z) / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        fin_pos = (0.0, sign * (th + FINGER_THICKNESS / 2), palm_z + fin_half_z)
        T_fin = transform(None, fin_pos)
        finger = _visual("box", (0.012, FINGER_THICKNESS / 2, fin_half_z), T_fin, (0.2, 0.2, 0.22, 1.0))
        finger += _collision("box", (0.012, FINGER_THICKNESS / 2, fin_half_z), T_fin)
        finger += _visual("box", (pad_x, th / 2, pad_z), transform(None, (0, sign * th / 2, kin.SENSOR_Z)),
                          (0.75, 0.78, 0.8, 1.0))
        parts.append(_link(f"finger_{side}", finger, mass=0.05, com=fin_pos, inertia=(2e-5, 2e-5, 2e-5)))
        parts.append(_joint(f"finger_{side}", "prismatic", "palm", f"finger_{side}", np.eye(4), axis=(0, sign, 0),
                            lower=0.0, upper=kin.GRIPPER_MAX_OPENING / 2, effort=10.0))
        col_pos = (0.0, sign * (GEL_RECESS + (th - GEL_RECESS) / 2), kin.SENSOR_Z)
        pad = _collision("box", (pad_x, (th - GEL_RECESS) / 2, pad_z), transform(None, col_pos))
        parts.append(_link(f"pad_{side}", pad, mass=0.005, com=col_pos, inertia=(1e-6, 1e-6, 1e-6)))
        parts.append(_joint(f"pad_{side}", "fixed", f"finger_{side}", f"pad_{side}", np.eye(4)))
        parts.append(_link(f"gel_{side}", mass=0.001, inertia=(1e-8, 1e-8, 1e-8)))
        parts.append(_joint(f"gel_{side}", "fixed", f"finger_{side}", f"gel_{side}", kin.sensor_mount(side, 0.0)))
    parts.append("</robot>")
    return "\n".join(parts)


def object_urdf(obj) -> str:
    """A `dtlib.sim.tasks.ObjectSpec` as a one-link URDF (its primitives as visuals and collisions)."""
    body = ""
    for s in obj.shapes:
        T = transform(quat_to_mat(s.quat), s.pos)
        body += _visual(s.kind, s.size, T, s.rgba)
        if s.collide:
            body += _collision(s.kind, s.size, T)
    mass = obj.mass if obj.free else 0.0
    return (f'<?xml version="1.0"?>\n<robot name="{obj.name}">'
            f"{_link(obj.name, body, mass=mass, com=obj.com, inertia=obj.inertia)}</robot>")


def box_urdf(name: str, half: Sequence[float], rgba, collide: bool = True, pos=(0.0, 0.0, 0.0)) -> str:
    """A static box (the table, the TPV occluder)."""
    T = transform(None, pos)
    body = _visual("box", half, T, rgba) + (_collision("box", half, T) if collide else "")
    return f'<?xml version="1.0"?>\n<robot name="{name}">{_link(name, body, mass=0.0)}</robot>'

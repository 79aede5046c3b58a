"""Dobot Nova 2 forward kinematics (standard DH) and the fingertip tactile-sensor mounts (App. C.1).

The paper's DH table (App. C, "DH parameters of the Dobot Nova 2"), metres and radians, standard
(distal) convention, link transform ``A_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)``:

    i   θ_i          d_i      a_i      α_i
    1   q0           0.2234   0        +π/2
    2   q1 − π/2     0       −0.280    0
    3   q2           0       −0.225    0
    4   q3 − π/2     0.1175   0        +π/2
    5   q4           0.120    0        −π/2
    6   q5           0.088    0        0

``forward_kinematics(q) = A_1 ⋯ A_6`` is the flange (end-effector) pose in the robot base frame.
Every function is batched over leading dimensions and accepts numpy arrays or torch tensors (the
torch path is differentiable); the joint axis must be last and of size 6 — nothing is broadcast
silently.

The gripper is ours (the paper gives none): a parallel-jaw gripper on the flange whose fingers
travel along the flange's y axis. Each fingertip carries a GelSight-Mini-like gel pad. A sensor
frame has its origin at the centre of the gel surface, +z along the surface normal pointing out of
the gel towards the grasped object, +x along the finger towards its tip (the flange's +z), so that
``T_base_sensor = T_base_ee · T_ee_sensor(side, opening)``. The mounts at zero opening are the
constants `T_EE_SENSOR_LEFT` / `T_EE_SENSOR_RIGHT`; `sensor_mount` adds the finger travel.
The MuJoCo and PyBullet twins build their gripper from the constants of this module.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# (θ offset, d, a, α) per joint; θ_i = q_i + offset_i.
NOVA2_DH = np.array(
    [
        [0.0, 0.2234, 0.0, math.pi / 2],
        [-math.pi / 2, 0.0, -0.280, 0.0],
        [0.0, 0.0, -0.225, 0.0],
        [-math.pi / 2, 0.1175, 0.0, math.pi / 2],
        [0.0, 0.120, 0.0, -math.pi / 2],
        [0.0, 0.088, 0.0, 0.0],
    ]
)
NOVA2_JOINT_LIMITS = np.array([[-2 * math.pi, 2 * math.pi]] * 6)  # rad; Nova 2 joints turn ±360°
# rad, elbow up: flange at (0.42, -0.30, 0.30) m, tool pointing down, flange x along base x
NOVA2_HOME = np.array([-0.3906, -0.6345, -1.2103, 0.2741, 1.5708, -1.9614])

# Gripper geometry (ours), metres, in the flange frame.
GRIPPER_PALM_LENGTH = 0.060  # flange to finger base along the flange z
GRIPPER_FINGER_LENGTH = 0.080  # finger base to fingertip along z
GRIPPER_MAX_OPENING = 0.080  # largest gap between the two gel surfaces
GEL_THICKNESS = 0.004  # compliant gel layer on each pad
GEL_FIELD = (0.018, 0.024)  # (height along sensor y, width along sensor x) of the imaged gel field
SENSOR_Z = GRIPPER_PALM_LENGTH + GRIPPER_FINGER_LENGTH - 0.016  # gel centre along flange z

T_EE_SENSOR_LEFT = np.array(  # left finger (+y side); gel normal faces −y_ee
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, SENSOR_Z], [0.0, 0.0, 0.0, 1.0]]
)
T_EE_SENSOR_RIGHT = np.array(  # right finger (−y side); gel normal faces +y_ee
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, SENSOR_Z], [0.0, 0.0, 0.0, 1.0]]
)
SENSOR_SIDES = ("left", "right")


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _check_joints(q: Any, name: str = "q") -> None:
    shape = tuple(q.shape) if hasattr(q, "shape") else None
    if shape is None or len(shape) == 0 or shape[-1] != 6:
        raise ValueError(f"{name} must be an array of shape (..., 6) joint angles in rad, got shape {shape}")
    finite = bool(q.isfinite().all()) if _is_torch(q) else bool(np.isfinite(q).all())
    if not finite:
        raise ValueError(f"{name} must be finite, got non-finite joint angles")


def _check_dh(dh: Any) -> np.ndarray:
    dh = np.asarray(dh, dtype=float)
    if dh.shape != (6, 4) or not np.isfinite(dh).all():
        raise ValueError(f"dh must be a finite (6, 4) table of (θ offset, d, a, α), got shape {dh.shape}")
    return dh


def dh_transforms(q: Any, dh: Any = NOVA2_DH) -> Any:
    """Standard-DH link transforms ``A_i`` for joint angles ``q (..., 6)``; returns ``(..., 6, 4, 4)``."""
    _check_joints(q)
    dh = _check_dh(dh)
    if _is_torch(q):
        import torch

        table = torch.as_tensor(dh, dtype=q.dtype, device=q.device)
        sin, cos, stack = torch.sin, torch.cos, torch.stack
        zeros, ones = torch.zeros_like(q), torch.ones_like(q)
    else:
        q = np.asarray(q, dtype=float)
        table = dh
        sin, cos, stack = np.sin, np.cos, np.stack
        zeros, ones = np.zeros_like(q), np.ones_like(q)
    theta = q + table[:, 0]
    d, a, alpha = table[:, 1] + zeros, table[:, 2] + zeros, table[:, 3] + zeros
    ct, st, ca, sa = cos(theta), sin(theta), cos(alpha), sin(alpha)
    rows = [
        stack([ct, -st * ca, st * sa, a * ct], -1),
        stack([st, ct * ca, -ct * sa, a * st], -1),
        stack([zeros, sa, ca, d], -1),
        stack([zeros, zeros, zeros, ones], -1),
    ]
    return stack(rows, -2)


def link_poses(q: Any, dh: Any = NOVA2_DH) -> Any:
    """Poses of DH frames 1..6 in the base frame, ``(..., 6, 4, 4)`` (frame 6 is the flange)."""
    links = dh_transforms(q, dh)
    poses = [links[..., 0, :, :]]
    for i in range(1, 6):
        poses.append(poses[-1] @ links[..., i, :, :])
    if _is_torch(links):
        import torch

        return torch.stack(poses, -3)
    return np.stack(poses, -3)


def forward_kinematics(q: Any, dh: Any = NOVA2_DH) -> Any:
    """Flange pose ``T_base_ee (..., 4, 4)`` for joint angles ``q (..., 6)``."""
    return link_poses(q, dh)[..., 5, :, :]


def sensor_mount(side: str, opening: Any = 0.0) -> np.ndarray:
    """``T_ee_sensor`` of the `side` ("left"/"right") gel pad when the gel surfaces are `opening` m apart.

    `opening` may be an array; the result is ``(..., 4, 4)``.
    """
    if side not in SENSOR_SIDES:
        raise ValueError(f"side must be one of {SENSOR_SIDES}, got {side!r}")
    opening = np.asarray(opening, dtype=float)
    if not np.isfinite(opening).all() or (opening < 0).any() or (opening > GRIPPER_MAX_OPENING + 1e-9).any():
        raise ValueError(f"opening must be finite and in [0, {GRIPPER_MAX_OPENING}] m, got {opening}")
    base = T_EE_SENSOR_LEFT if side == "left" else T_EE_SENSOR_RIGHT
    out = np.broadcast_to(base, opening.shape + (4, 4)).copy()
    out[..., 1, 3] = opening / 2 if side == "left" else -opening / 2
    return out


def sensor_pose(q: Any, side: str, opening: Any = 0.0, dh: Any = NOVA2_DH) -> Any:
    """``T_base_sensor = T_base_ee · T_ee_sensor`` for the `side` fingertip, ``(..., 4, 4)``."""
    T_base_ee = forward_kinematics(q, dh)
    mount = sensor_mount(side, opening)
    if _is_torch(T_base_ee):
        import torch

        mount = torch.as_tensor(mount, dtype=T_base_ee.dtype, device=T_base_ee.device)
    return T_base_ee @ mount


def sensor_surface_points(n: int = 5) -> np.ndarray:
    """An ``n × n`` grid of points over the imaged gel field, in the sensor frame, ``(n*n, 3)`` metres."""
    if not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an integer ≥ 2, got {n!r}")
    h, w = GEL_FIELD
    xs, ys = np.meshgrid(np.linspace(-w / 2, w / 2, n), np.linspace(-h / 2, h / 2, n))
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], -1)

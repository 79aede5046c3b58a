"""Agreement of our kinematics and projection with independent references (App. C.1–C.2).

- Forward kinematics against MuJoCo: a separate MuJoCo chain built directly from the DH table
  (hinge about the parent z, then the offset (a, 0, d) and the twist Rx(α)), evaluated by
  `mj_kinematics`, compared frame by frame with `dtlib.core.kinematics.link_poses`.
- Projection against OpenCV's `cv2.projectPoints`, with and without distortion.
"""

from __future__ import annotations

import math

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.camera import PAPER_K, TPV_T_BASE_CAM, Camera


def mujoco_dh_chain_xml(dh: np.ndarray = kin.NOVA2_DH) -> str:
    """MJCF of a bare standard-DH chain; body `f{i}` carries DH frame i+1."""
    body = ""
    for i in reversed(range(len(dh))):
        _, d, a, alpha = dh[i]
        quat = f"{math.cos(alpha / 2)} {math.sin(alpha / 2)} 0 0"
        body = (
            f'<body name="j{i}"><joint name="q{i}" type="hinge" axis="0 0 1"/>'
            f'<geom type="sphere" size="0.01"/>'
            f'<body name="f{i}" pos="{a} 0 {d}" quat="{quat}"><geom type="sphere" size="0.01"/>{body}</body></body>'
        )
    return f"<mujoco><worldbody>{body}</worldbody></mujoco>"


def fk_vs_mujoco(n: int = 1000, seed: int = 0) -> dict[str, float]:
    """Worst position (m) and rotation-entry error of every DH frame over `n` random joint vectors."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(mujoco_dh_chain_xml())
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    ids = [model.body(f"f{i}").id for i in range(6)]
    worst_pos = worst_rot = 0.0
    for _ in range(n):
        q = rng.uniform(-math.pi, math.pi, 6)
        data.qpos[:] = q + kin.NOVA2_DH[:, 0]
        mujoco.mj_kinematics(model, data)
        ours = kin.link_poses(q)
        worst_pos = max(worst_pos, float(np.abs(data.xpos[ids] - ours[:, :3, 3]).max()))
        worst_rot = max(worst_rot, float(np.abs(data.xmat[ids].reshape(6, 3, 3) - ours[:, :3, :3]).max()))
    return {"fk_max_position_error_m": worst_pos, "fk_max_rotation_error": worst_rot}


def projection_vs_opencv(n: int = 1000, seed: int = 0, dist: np.ndarray | None = None) -> float:
    """Worst pixel difference between `Camera.project` and `cv2.projectPoints` over `n` points."""
    import cv2

    camera = Camera(PAPER_K, TPV_T_BASE_CAM, 1280, 720, dist=dist)
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(0.1, 1.2, n), rng.uniform(-1.0, 0.1, n), rng.uniform(0.0, 0.6, n)]
    uv, _ = camera.project(X)
    T = camera.T_cam_base
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, T[:3, 3], camera.K,
                               np.zeros(5) if dist is None else dist)
    return float(np.abs(uv - ref.reshape(-1, 2)).max())

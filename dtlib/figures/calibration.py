"""Matplotlib drawing helpers for the calibration figures (notebook 01; App. C.1–C.3).

Draws the DH skeleton with its frames, camera frusta, and what a camera sees of the fingertip
sensors: the projected gel outline, the sensor box and the tokens `box_to_patch_mask` selects.
"""

from __future__ import annotations

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.camera import Box, Camera, box_to_patch_mask, sensor_box

AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")
SIDE_COLOURS = {"left": "tab:orange", "right": "tab:purple"}


def draw_frame(ax, T: np.ndarray, scale: float = 0.05, label: str | None = None, lw: float = 1.5) -> None:
    """Draw the x/y/z axes (red/green/blue) of the pose `T` on a 3-D axis."""
    o = T[:3, 3]
    for k in range(3):
        e = o + scale * T[:3, k]
        ax.plot(*zip(o, e, strict=True), color=AXIS_COLOURS[k], lw=lw)
    if label:
        ax.text(*o, label, fontsize=7)


def arm_points(q: np.ndarray) -> np.ndarray:
    """Base origin followed by the six DH frame origins, ``(7, 3)``."""
    poses = kin.link_poses(np.asarray(q, dtype=float))
    return np.vstack([np.zeros(3), poses[:, :3, 3]])


def draw_arm(ax, q: np.ndarray, opening: float = 0.04, colour: str = "0.3", frames: bool = True) -> None:
    """Draw the arm skeleton, its DH frames and the two gel pads at joint angles `q`."""
    pts = arm_points(q)
    ax.plot(*pts.T, "-o", color=colour, lw=2.5, ms=3)
    if frames:
        draw_frame(ax, np.eye(4), 0.08, "base")
        for i, T in enumerate(kin.link_poses(np.asarray(q, dtype=float))):
            draw_frame(ax, T, 0.04, str(i + 1) if i < 5 else "ee")
    flange = kin.forward_kinematics(np.asarray(q, dtype=float))
    for side in kin.SENSOR_SIDES:
        T = kin.sensor_pose(q, side, opening)
        ax.plot(*zip(flange[:3, 3], T[:3, 3], strict=True), color=SIDE_COLOURS[side], lw=2)
        corners = _gel_outline() @ T[:3, :3].T + T[:3, 3]
        ax.plot(*corners.T, color=SIDE_COLOURS[side], lw=1.5)


def _gel_outline() -> np.ndarray:
    h, w = kin.GEL_FIELD
    c = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]])
    return np.vstack([c, c[:1]])


def frustum_corners(camera: Camera, depth: float) -> np.ndarray:
    """The four image corners back-projected to `depth` metres, in the base frame, ``(4, 3)``."""
    K_inv = np.linalg.inv(camera.K)
    px = np.array([[-0.5, -0.5, 1], [camera.width - 0.5, -0.5, 1],
                   [camera.width - 0.5, camera.height - 0.5, 1], [-0.5, camera.height - 0.5, 1]])
    rays = px @ K_inv.T * depth
    T = camera.T_base_cam
    return rays @ T[:3, :3].T + T[:3, 3]


def draw_frustum(ax, camera: Camera, depth: float, colour: str, label: str) -> None:
    """Draw a camera's frame and its viewing frustum truncated at `depth` metres."""
    o = camera.T_base_cam[:3, 3]
    c = frustum_corners(camera, depth)
    for p in c:
        ax.plot(*zip(o, p, strict=True), color=colour, lw=0.8)
    ax.plot(*np.vstack([c, c[:1]]).T, color=colour, lw=1.2)
    draw_frame(ax, camera.T_base_cam, 0.06, label)


def set_equal_3d(ax, points: np.ndarray, pad: float = 0.05) -> None:
    """Equal aspect on a 3-D axis around `points` ``(N, 3)``."""
    lo, hi = points.min(0) - pad, points.max(0) + pad
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def draw_sensor_view(
    ax,
    camera: Camera,
    q: np.ndarray,
    opening: float,
    grid_hw: tuple[int, int],
    rule: str = "center",
    margin: float = 2.0,
    image: np.ndarray | None = None,
) -> dict[str, Box | None]:
    """Draw what `camera` sees of both gel pads: outline, box, patch grid and selected tokens.

    `image` (H, W, 3) is drawn underneath when given (a render); otherwise the arm's projected
    skeleton is drawn on a blank canvas. Returns the box of each side.
    """
    H, W = camera.height, camera.width
    if image is not None:
        ax.imshow(image, extent=(-0.5, W - 0.5, H - 0.5, -0.5))
    else:
        ax.imshow(np.full((H, W, 3), 0.95), extent=(-0.5, W - 0.5, H - 0.5, -0.5))
        uv, depth = camera.project(arm_points(q))
        ax.plot(uv[depth > 0, 0], uv[depth > 0, 1], "-o", color="0.3", lw=2, ms=2)
    gh, gw = grid_hw
    for j in range(1, gw):
        ax.axvline(j * W / gw - 0.5, color="0.6", lw=0.4)
    for i in range(1, gh):
        ax.axhline(i * H / gh - 0.5, color="0.6", lw=0.4)
    boxes: dict[str, Box | None] = {}
    for side in kin.SENSOR_SIDES:
        T = kin.sensor_pose(q, side, opening)
        box = sensor_box(camera, T, margin=margin)
        boxes[side] = box
        outline, depth = camera.project(_gel_outline() @ T[:3, :3].T + T[:3, 3])
        ax.plot(outline[:, 0], outline[:, 1], color=SIDE_COLOURS[side], lw=1.2)
        if box is None:
            continue
        ax.add_patch(_rect(box, SIDE_COLOURS[side]))
        mask = box_to_patch_mask(box, grid_hw, (H, W), rule)
        for i, j in zip(*np.nonzero(mask), strict=True):
            ax.add_patch(_cell(i, j, H / gh, W / gw, SIDE_COLOURS[side]))
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    return boxes


def _rect(box: Box, colour: str):
    from matplotlib.patches import Rectangle

    return Rectangle((box.u0, box.v0), box.u1 - box.u0, box.v1 - box.v0, fill=False, ec=colour, lw=1.5)


def _cell(i: int, j: int, ph: float, pw: float, colour: str):
    from matplotlib.patches import Rectangle

    return Rectangle((j * pw - 0.5, i * ph - 0.5), pw, ph, color=colour, alpha=0.25, lw=0)

"""Indentation maps of the task objects pressed into a gel (height-map generators for tactile optics).

The paper's four tasks use nine objects (§4.1, Fig. data-composition): three peg cross-sections, a USB-A
plug, two gears and a cube (grasped on a face, an edge or a vertex when it props the cylinder in tool
stabilization). Each primitive below gives the height (mm) of an object's surface above its lowest point,
over in-plane coordinates (x, y) in mm of the object's frame; `indentation_map` places it on the sensor's
pixel grid (the field of a GelSight Mini, 14.16 × 18.88 mm, unless told otherwise), rotates and shifts it,
and presses it `depth_mm` into the gel:

    indentation(p) = max(0, depth − height(R(−angle)(p − center)))    (mm, ≥ 0 into the gel)

Notebooks, tests and the simulators' unit checks share these so that every figure presses the same shapes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

GELSIGHT_MINI_FIELD_MM = (480 * 0.0295, 640 * 0.0295)  # (height, width) of the Mini calibration's field


def _fillet(d: np.ndarray, r: float) -> np.ndarray:
    """Height of a quarter-round edge of radius r at distance d beyond the flat part (inf past it)."""
    if r <= 0:
        return np.where(d > 0, np.inf, 0.0)
    d = np.maximum(d, 0.0)
    return np.where(d < r, r - np.sqrt(np.maximum(r * r - d * d, 0.0)), np.inf)


def sphere(x: np.ndarray, y: np.ndarray, radius: float = 4.0) -> np.ndarray:
    """A sphere (or a round fingertip-like probe) of `radius`."""
    r2 = x * x + y * y
    return np.where(r2 < radius**2, radius - np.sqrt(np.maximum(radius**2 - r2, 0.0)), np.inf)


def cylinder(x: np.ndarray, y: np.ndarray, radius: float = 5.0, length: float = np.inf) -> np.ndarray:
    """A cylinder lying on its side, axis along y (a round peg held across its diameter)."""
    h = radius - np.sqrt(np.maximum(radius**2 - x * x, 0.0))
    return np.where((np.abs(x) < radius) & (np.abs(y) < length / 2), h, np.inf)


def box(x: np.ndarray, y: np.ndarray, size: tuple[float, float] = (8.0, 8.0), fillet: float = 0.4) -> np.ndarray:
    """A flat rectangular face `size` = (x, y) mm with rounded edges (a square peg's side, a cube's face)."""
    dx = np.maximum(np.abs(x) - (size[0] / 2 - fillet), 0.0)
    dy = np.maximum(np.abs(y) - (size[1] / 2 - fillet), 0.0)
    return _fillet(np.hypot(dx, dy), fillet)


def hex_prism(x: np.ndarray, y: np.ndarray, across_flats: float = 8.0, fillet: float = 0.4) -> np.ndarray:
    """The end face of a hexagonal prism (flats normal to 0°, 60°, 120°), rounded rim."""
    norm = np.max([np.abs(x * np.cos(t) + y * np.sin(t)) for t in (0.0, np.pi / 3, 2 * np.pi / 3)], axis=0)
    return _fillet(norm - (across_flats / 2 - fillet), fillet)


def hex_side(x: np.ndarray, y: np.ndarray, across_flats: float = 8.0, fillet: float = 0.4,
             length: float = np.inf) -> np.ndarray:
    """A hexagonal prism lying on its side, axis along y, held across corners: a 120° ridge with 30° faces."""
    r = fillet
    slope = np.tan(np.pi / 6)
    h = slope * (np.sqrt(x * x + (r / slope) ** 2) - r / slope)  # ridge with a rounded crest
    side = across_flats / np.sqrt(3)  # each face spans one side length from the crest
    inside = (np.abs(x) < side * np.cos(np.pi / 6)) & (np.abs(y) < length / 2)
    return np.where(inside, h, np.inf)


def usb_plug(x: np.ndarray, y: np.ndarray, width: float = 12.0, length: float = 12.0,
             window: tuple[float, float] = (2.0, 1.2), window_depth: float = 0.4, fillet: float = 0.3) -> np.ndarray:
    """The broad face of a USB-A plug's metal shell (12 mm wide) with its two latch windows, axis along y."""
    h = box(x, y, (width, length), fillet)
    for cx in (-width / 4, width / 4):
        inside = (np.abs(x - cx) < window[0] / 2) & (np.abs(y + length / 4) < window[1] / 2)
        h = np.where(inside, np.maximum(h, window_depth), h)
    return h


def gear_teeth(x: np.ndarray, y: np.ndarray, module: float = 0.5, teeth: int = 20, thickness: float = 4.0,
               land: float = 0.25, flank: float = 0.2) -> np.ndarray:
    """A spur gear held across its diameter: the tooth tips of its rim (axis along y) press into the gel.

    The radial profile is trapezoidal in angle: a tip `land` and two `flank` fractions of the angular pitch,
    addendum m, dedendum 1.25 m. The gear is placed with one tooth tip at the gel.
    """
    ra = module * (teeth + 2) / 2
    rf = ra - 2.25 * module
    alpha = np.linspace(-np.pi / 2, np.pi / 2, 20001)
    phase = np.mod(alpha / (2 * np.pi / teeth) + 0.5, 1.0) - 0.5  # −½ … ½ of a pitch, 0 at a tooth centre
    a = np.abs(phase)
    t = np.clip((a - land / 2) / flank, 0.0, 1.0)  # 0 on the tip land, 1 in the gap
    r = ra - (ra - rf) * t
    u, hh = r * np.sin(alpha), ra - r * np.cos(alpha)
    grid = np.linspace(-ra, ra, 4001)
    low = np.full(grid.shape, np.inf)
    np.minimum.at(low, np.clip(np.round((u + ra) / (2 * ra) * 4000).astype(int), 0, 4000), hh)
    ok = np.isfinite(low)
    low = np.interp(grid, grid[ok], low[ok])
    h = np.interp(x, grid, low, left=np.inf, right=np.inf)
    return np.where(np.abs(y) < thickness / 2, h, np.inf)


def cube_edge(x: np.ndarray, y: np.ndarray, fillet: float = 0.5) -> np.ndarray:
    """A cube's edge (90° dihedral, faces at 45° to the gel) along y, rounded with radius ~`fillet`."""
    return np.sqrt(x * x + fillet**2) - fillet


def cube_vertex(x: np.ndarray, y: np.ndarray, fillet: float = 0.5) -> np.ndarray:
    """A cube's corner pointing into the gel (body diagonal along the normal): a rounded trigonal pyramid."""
    d = np.ones(3) / np.sqrt(3)
    e1 = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    e2 = np.cross(d, e1)
    p = x[..., None] * e1 + y[..., None] * e2  # in the cube's frame, in the plane ⟂ the diagonal
    r = max(fillet, 1e-6)
    softmin = -r * np.log(np.exp(-p / r).sum(-1))
    return -np.sqrt(3) * (softmin + r * np.log(3))


PRIMITIVES: dict[str, Callable[..., np.ndarray]] = {
    "sphere": sphere, "cylinder": cylinder, "box": box, "hex_prism": hex_prism, "hex_side": hex_side,
    "usb_plug": usb_plug, "gear_teeth": gear_teeth, "cube_edge": cube_edge, "cube_vertex": cube_vertex,
}


@dataclass(frozen=True)
class TaskObject:
    """One of the nine task objects as the gel sees it when grasped."""

    task: str  # the task it belongs to
    primitive: str  # key of PRIMITIVES
    params: dict = field(default_factory=dict)  # keyword arguments of the primitive (mm)
    depth_mm: float = 0.8  # a typical grasp indentation


TASK_OBJECTS: dict[str, TaskObject] = {
    "round_peg": TaskObject("peg_in_hole", "cylinder", {"radius": 5.0}),
    "square_peg": TaskObject("peg_in_hole", "box", {"size": (10.0, 40.0), "fillet": 0.5}, 0.5),
    "hex_peg": TaskObject("peg_in_hole", "hex_side", {"across_flats": 10.0}),
    "usb_plug": TaskObject("usb_insert", "usb_plug", {}, 0.5),
    "gear_small": TaskObject("gear_assembly", "gear_teeth", {"module": 0.5, "teeth": 20, "thickness": 4.0}),
    "gear_large": TaskObject("gear_assembly", "gear_teeth", {"module": 0.8, "teeth": 30, "thickness": 6.0}),
    "cube_face": TaskObject("tool_stabilization", "box", {"size": (15.0, 15.0), "fillet": 0.8}, 0.5),
    "cube_edge": TaskObject("tool_stabilization", "cube_edge", {"fillet": 0.5}),
    "cube_vertex": TaskObject("tool_stabilization", "cube_vertex", {"fillet": 0.5}),
}


def indentation_map(shape: str, hw: tuple[int, int], depth_mm: float | None = None,
                    center_mm: tuple[float, float] = (0.0, 0.0), angle_rad: float = 0.0,
                    field_mm: tuple[float, float] = GELSIGHT_MINI_FIELD_MM, **params) -> np.ndarray:
    """float32 (h, w) indentation (mm, ≥ 0) of a primitive or task object pressed `depth_mm` into the gel.

    `center_mm` = (x, y) of the object's lowest point from the field's centre (x right, y down);
    `angle_rad` turns it in the sensor plane; `params` override the primitive's or the object's own.
    """
    if shape in TASK_OBJECTS:
        obj = TASK_OBJECTS[shape]
        prim, kw = PRIMITIVES[obj.primitive], {**obj.params, **params}
        depth = obj.depth_mm if depth_mm is None else depth_mm
    elif shape in PRIMITIVES:
        prim, kw, depth = PRIMITIVES[shape], params, (0.8 if depth_mm is None else depth_mm)
    else:
        raise ValueError(f"shape: expected one of {sorted(PRIMITIVES) + sorted(TASK_OBJECTS)}, got {shape!r}")
    if not (isinstance(hw, tuple | list) and len(hw) == 2 and min(hw) >= 1):
        raise ValueError(f"hw: expected (h, w) positive integers, got {hw!r}")
    if not (np.isfinite(depth) and depth >= 0):
        raise ValueError(f"depth_mm: expected a finite value ≥ 0, got {depth!r}")
    h, w = int(hw[0]), int(hw[1])
    ys = ((np.arange(h) + 0.5) / h - 0.5) * field_mm[0] - center_mm[1]
    xs = ((np.arange(w) + 0.5) / w - 0.5) * field_mm[1] - center_mm[0]
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    u, v = c * xx + s * yy, -s * xx + c * yy
    height = prim(u, v, **kw)
    return np.maximum(depth - height, 0.0).astype(np.float32)

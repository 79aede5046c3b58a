"""Pinhole cameras, projected sensor boxes and token masks (App. C.2–C.3).

A 3-D point in the robot base frame projects as ``u ~ K · ᶜT_b · X_b`` (App. C.2), with
``ᶜT_b = (T_base_cam)⁻¹``; OpenCV's camera convention (+z forward, +x right, +y down) and pixel
convention (the centre of pixel ``i`` is at coordinate ``i``, the image spans ``[-0.5, W-0.5]``).
OpenCV's distortion model is applied when `dist` is given (4, 5 or 8 coefficients).

Calibration facts from the paper, and how this module resolves its contradictions:

- `PAPER_K` ``[[647,0,653],[0,644,364],[0,0,1]]`` belongs to a 1280×720 camera (RealSense D405),
  while the hyperparameter table feeds 640×480 RGB: `Camera.scaled` rescales K to any rendered
  resolution (anisotropically when the aspect ratio changes).
- `PAPER_T_C_B` as printed has rotation ``diag(1, −1, 1)``, determinant −1: a reflection, not a
  rigid transform, so `Camera` rejects it. The project's third-person (TPV) camera keeps the
  printed position and uses the nearest proper rotation that looks down at the table,
  ``diag(1, −1, −1)`` (`TPV_T_BASE_CAM`).

Sensor boxes (App. C.2): project sample points of the gel surface, take min/max, add a margin,
clip to the image; `None` when no point lies in front of the camera or the box misses the image
(`sensor_box`; `sensor_boxes` does several sensors in several cameras with the same arithmetic).
The visibility weight α(t) ∈ [0, 1] is the fraction of sample points that land inside the image in
front of the camera. Token selection (App. C.3) has two rules, both kept: "center" (patch centres
inside the box) and "overlap" (the floor-index interval of patches the box touches). A box smaller
than a patch selects nothing by "center"; it then falls back to "overlap", so a visible sensor
never selects zero tokens.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dtlib.core.kinematics import sensor_surface_points

PAPER_K = np.array([[647.0, 0.0, 653.0], [0.0, 644.0, 364.0], [0.0, 0.0, 1.0]])
PAPER_K_SIZE = (1280, 720)  # (width, height) the paper's K belongs to
PAPER_T_C_B = np.array(  # as printed in App. C; improper (det −1), kept to show the rejection
    [[1.0, 0.0, 0.0, 0.70], [0.0, -1.0, 0.0, -0.49], [0.0, 0.0, 1.0, 1.14], [0.0, 0.0, 0.0, 1.0]]
)
TPV_T_BASE_CAM = np.array(  # the nearest proper camera looking down: rotation diag(1, −1, −1)
    [[1.0, 0.0, 0.0, 0.70], [0.0, -1.0, 0.0, -0.49], [0.0, 0.0, -1.0, 1.14], [0.0, 0.0, 0.0, 1.0]]
)
WRIST_TILT = math.radians(30.0)  # wrist camera pitched towards the fingertips
WRIST_T_EE_CAM = np.array(  # wrist camera on the flange, behind the palm, looking along the fingers
    [
        [0.0, -math.cos(WRIST_TILT), -math.sin(WRIST_TILT), 0.065],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, -math.sin(WRIST_TILT), math.cos(WRIST_TILT), 0.030],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
DIST_SIZES = (4, 5, 8)


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)
_GEL_POINTS = sensor_surface_points()  # the default sensor sample points (5 × 5 over the gel field)


def _close(a: np.ndarray, b: np.ndarray, atol: float, rtol: float = 1e-5) -> bool:
    """`np.allclose` for finite arrays without its overhead (this runs several times per control step)."""
    return bool((np.abs(a - b) <= atol + rtol * np.abs(b)).all())


def check_rigid(T: np.ndarray, name: str, tol: float = 1e-6) -> np.ndarray:
    """Return `T` as a float (4, 4) array if it is a proper rigid transform, else raise ValueError."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} must be finite")
    if not _close(T[3], _LAST_ROW, tol):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not _close(R.T @ R, _EYE3, 1e-5):
        raise ValueError(f"{name} rotation must be orthonormal (RᵀR = I)")
    det = float(np.linalg.det(R))
    if det < 0:
        raise ValueError(
            f"{name} rotation has determinant {det:+.3f}: a reflection, not a rigid transform "
            "(the paper's printed T_c^b is such a matrix; use a proper rotation, e.g. diag(1, -1, -1))"
        )
    return T


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera: intrinsics `K`, pose `T_base_cam`, image size, optional distortion."""

    K: np.ndarray  # (3, 3) upper-triangular intrinsics, pixels
    T_base_cam: np.ndarray  # (4, 4) camera pose in the robot base frame (OpenCV camera axes)
    width: int  # image width, pixels
    height: int  # image height, pixels
    dist: np.ndarray | None = field(default=None)  # OpenCV distortion (k1 k2 p1 p2 [k3 [k4 k5 k6]])

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        if abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 0 or abs(K[2, 2] - 1) > 1e-9:
            raise ValueError("K must be upper-triangular with K[2, 2] = 1: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer number of pixels, got {value!r}")
        dist = None
        if self.dist is not None:
            dist = np.asarray(self.dist, dtype=float).ravel()
            if dist.size not in DIST_SIZES or not np.isfinite(dist).all():
                raise ValueError(f"dist must hold {DIST_SIZES} finite OpenCV coefficients, got {dist.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_base_cam", check_rigid(self.T_base_cam, "T_base_cam"))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "dist", dist)

    @property
    def T_cam_base(self) -> np.ndarray:
        """ᶜT_b, the base-to-camera transform used in ``u ~ K ᶜT_b X_b``."""
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R.T, -R.T @ t
        return out

    def to_camera(self, X_base: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in the base frame expressed in the camera frame."""
        X = np.asarray(X_base, dtype=float)
        if X.ndim == 0 or X.shape[-1] != 3:
            raise ValueError(f"X_base must have shape (..., 3), got {X.shape}")
        if not np.isfinite(X).all():
            raise ValueError("X_base must be finite")
        T = self.T_cam_base
        return X @ T[:3, :3].T + T[:3, 3]

    def project(self, X_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project base-frame points ``(..., 3)``: pixel coordinates ``(..., 2)`` and depth ``(...)`` (m).

        Points at depth ≤ 0 (behind the camera) get NaN pixel coordinates.
        """
        return self._image(self.to_camera(X_base))

    def _image(self, Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`project` of points already in the camera frame."""
        depth = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = Xc[..., 0] / depth, Xc[..., 1] / depth
        if self.dist is not None:
            x, y = _distort(x, y, self.dist)
        K = self.K
        uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], -1)
        uv[depth <= 0] = np.nan
        return uv, depth

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Whether pixel coordinates ``(..., 2)`` fall inside the image (NaN counts as outside)."""
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera rendered at ``width × height`` (K rescaled about pixel edges)."""
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer number of pixels, got {value!r}")
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        return Camera(K, self.T_base_cam, int(width), int(height), self.dist)

    def with_pose(self, T_base_cam: np.ndarray) -> Camera:
        """The same intrinsics at another pose (a wrist camera moves with the flange)."""
        return Camera(self.K, T_base_cam, self.width, self.height, self.dist)

    @property
    def fov_y(self) -> float:
        """Vertical field of view in degrees (for renderers that take one)."""
        return math.degrees(2 * math.atan2(self.height / 2, self.K[1, 1]))


def _distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.zeros(8)
    k[: dist.size] = dist
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def tpv_camera(width: int = 1280, height: int = 720) -> Camera:
    """The third-person camera: the paper's K and position with the corrected rotation."""
    return Camera(PAPER_K, TPV_T_BASE_CAM, *PAPER_K_SIZE).scaled(width, height)


def wrist_camera(T_base_ee: np.ndarray, width: int = 1280, height: int = 720) -> Camera:
    """The wrist camera (the paper's D405 K) at the flange pose `T_base_ee`."""
    T_base_ee = check_rigid(T_base_ee, "T_base_ee")
    return Camera(PAPER_K, T_base_ee @ WRIST_T_EE_CAM, *PAPER_K_SIZE).scaled(width, height)


@dataclass(frozen=True)
class Box:
    """An axis-aligned pixel box, clipped to the image, with the visibility weight α ∈ [0, 1]."""

    u0: float  # left edge, pixels
    v0: float  # top edge, pixels
    u1: float  # right edge, pixels
    v1: float  # bottom edge, pixels
    visibility: float  # fraction of sensor sample points inside the image, in front of the camera

    def as_array(self) -> np.ndarray:
        """``[u0, v0, u1, v1, visibility]`` as float32 (the episode files' box layout)."""
        return np.array([self.u0, self.v0, self.u1, self.v1, self.visibility], dtype=np.float32)


def sensor_box(
    camera: Camera,
    T_base_sensor: np.ndarray,
    sensor_points: np.ndarray | None = None,
    margin: float = 8.0,
) -> Box | None:
    """Project a sensor's surface points and return its clipped box, or None when it is out of view.

    `sensor_points` are ``(P, 3)`` points in the sensor frame (default: a 5×5 grid over the gel field);
    `margin` pixels are added on every side before clipping (App. C.2 suggests 5–15 px at 640×480).
    """
    return sensor_boxes([camera], [T_base_sensor], sensor_points, margin)[0][0]


def sensor_boxes(
    cameras: Sequence[Camera],
    T_base_sensors: Sequence[np.ndarray],
    sensor_points: np.ndarray | None = None,
    margin: float = 8.0,
) -> list[list[Box | None]]:
    """`sensor_box` of every sensor in every camera, ``[camera][sensor]``: the same arithmetic, with each pose
    and the points validated once and each camera's base-to-camera transform computed once (the observer
    asks for 2 sensors × 2 cameras at every control step)."""
    Ts = [check_rigid(T, "T_base_sensor") for T in T_base_sensors]
    pts = _GEL_POINTS if sensor_points is None else np.asarray(sensor_points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
        raise ValueError(f"sensor_points must be a finite (P, 3) array, got shape {pts.shape}")
    if not np.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number of pixels ≥ 0, got {margin}")
    X_base = [pts @ T[:3, :3].T + T[:3, 3] for T in Ts]
    for X in X_base:
        if not np.isfinite(X).all():
            raise ValueError("X_base must be finite")
    out = []
    for camera in cameras:
        T_cb = camera.T_cam_base
        out.append([_box(camera, *camera._image(X @ T_cb[:3, :3].T + T_cb[:3, 3]), margin) for X in X_base])
    return out


def _box(camera: Camera, uv: np.ndarray, depth: np.ndarray, margin: float) -> Box | None:
    """`sensor_box` from the projected points."""
    front = depth > 0
    if not front.any():
        return None
    visibility = float(camera.in_image(uv).mean())
    u, v = uv[front, 0], uv[front, 1]
    lo_u, hi_u = -0.5, camera.width - 0.5
    lo_v, hi_v = -0.5, camera.height - 0.5
    u0, u1 = max(u.min() - margin, lo_u), min(u.max() + margin, hi_u)
    v0, v1 = max(v.min() - margin, lo_v), min(v.max() + margin, hi_v)
    if u0 >= u1 or v0 >= v1:
        return None
    return Box(float(u0), float(v0), float(u1), float(v1), visibility)


def box_to_patch_mask(
    box: Box | None,
    grid_hw: tuple[int, int],
    image_hw: tuple[int, int],
    rule: str = "center",
) -> np.ndarray:
    """Boolean ``grid_hw`` mask of the tokens a box selects (App. C.3).

    `rule="center"`: patches whose centre lies inside the box; `rule="overlap"`: the floor-index
    interval of patches the box touches. An empty "center" selection falls back to "overlap";
    `box=None` selects nothing (the caller weights such frames by 0, never dividing by zero).
    """
    gh, gw = _pair(grid_hw, "grid_hw")
    H, W = _pair(image_hw, "image_hw")
    if rule not in ("center", "overlap"):
        raise ValueError(f"rule must be 'center' or 'overlap', got {rule!r}")
    mask = np.zeros((gh, gw), dtype=bool)
    if box is None:
        return mask
    # Continuous coordinates with the image spanning [0, W] × [0, H].
    u0, u1, v0, v1 = box.u0 + 0.5, box.u1 + 0.5, box.v0 + 0.5, box.v1 + 0.5
    pw, ph = W / gw, H / gh
    if rule == "center":
        cu = (np.arange(gw) + 0.5) * pw
        cv = (np.arange(gh) + 0.5) * ph
        mask = ((cv >= v0) & (cv <= v1))[:, None] & ((cu >= u0) & (cu <= u1))[None, :]
        if mask.any():
            return mask
    j0, j1 = int(np.clip(np.floor(u0 / pw), 0, gw - 1)), int(np.clip(np.floor(u1 / pw), 0, gw - 1))
    i0, i1 = int(np.clip(np.floor(v0 / ph), 0, gh - 1)), int(np.clip(np.floor(v1 / ph), 0, gh - 1))
    mask[:] = False
    mask[i0 : i1 + 1, j0 : j1 + 1] = True
    return mask


def _pair(value: tuple[int, int], name: str) -> tuple[int, int]:
    if (
        not isinstance(value, (tuple, list))
        or len(value) != 2
        or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0 for x in value)
    ):
        raise ValueError(f"{name} must be (height, width) positive integers, got {value!r}")
    return int(value[0]), int(value[1])

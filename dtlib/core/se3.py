"""Rigid transforms: 4 × 4 homogeneous matrices, quaternions and 7-vector poses (App. C.1, App. A.2).

One home for the SE(3) helpers every stage uses (the task geometry, the twins, the expert, the
observer, the cross-engine metrics, the viewer). Conventions:

- A pose is a 4 × 4 homogeneous matrix ``T = [[R, p], [0, 1]]`` (`transform`), ``T_a_b`` maps frame-b
  coordinates to frame a; `inv` is the rigid inverse ``[[Rᵀ, −Rᵀp], [0, 1]]``.
- Quaternions are unit and in MuJoCo's order (w, x, y, z) unless the name says ``xyzw`` (PyBullet's
  order); `mat_to_quat` returns the one with w ≥ 0 (q and −q are the same rotation).
- A rotation vector is axis · angle (rad), angle in [0, π] (`rotvec`, `exp_rot`).
- A 7-vector pose is position (m) then quaternion (w, x, y, z) (`pose7`, `pose7_to_matrix`): the
  episode fields ``obs/ee_pose`` and ``privileged/object_pose`` (docs/CONTRACTS.md).
- The action's rotation and `pose_error` are ``log(R* Rᵀ)``, expressed in the base frame (App. A.2).

Why the arithmetic is hand-written rather than `scipy.spatial.transform.Rotation`: every conversion here
feeds the simulation (MJCF / URDF scene text, object placement, the expert's IK targets and actions,
the stored poses), and the episode files must keep their bytes. scipy's conversions agree with these
to ~1e-16 but not to the last bit: on 2000 random inputs each, scipy's result differed in at least one
bit for 71 % (``from_matrix(R).as_quat``), 93 % (``from_quat(q).as_matrix``), 95 % (``as_rotvec``),
97 % (``as_euler("xyz")``) and 99.7 % (``from_rotvec(v).as_matrix``) of them, and even
``from_euler("z", a).as_matrix()`` for 82 % (it goes through a quaternion). So the float results below
are those of the code they replace, to the last bit, and tests/test_se3.py checks them against
independent references: MuJoCo's own conversions (`mujoco.mju_mat2Quat`, `mju_quat2Mat`,
`mju_quat2Vel`, `mju_quatIntegrate`, …) and PyBullet's (`getMatrixFromQuaternion`, `getQuaternionFromEuler`).

Every public function checks its input (shape, finite numbers) and raises ValueError naming the
argument; the private ``_…`` cores do not (the IK loop calls them thousands of times per episode).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

ArrayLike = np.ndarray | Sequence[float]


# ------------------------------------------------------------------------------------------------
# input checks


def _array(x: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """`x` as a float array of `shape` with finite entries, else ValueError naming `name`."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a {_form(shape)} array of finite numbers, got {x!r}") from err
    if a.shape != shape:
        raise ValueError(f"{name} must be a {_form(shape)} array of finite numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be a {_form(shape)} array of finite numbers, got {a.tolist()}")
    return a


def _form(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _scalar(x: object, name: str) -> float:
    """`x` as a finite float, else ValueError naming `name`."""
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a finite number, got {x!r}") from err
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {x!r}")
    return v


def _unit_quat(q: object, name: str) -> np.ndarray:
    """`q` as a (4,) array of norm 1 (within 1e-3: float32-stored poses pass), else ValueError."""
    a = _array(q, name, (4,))
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{name} must be a unit quaternion, got {a.tolist()} (norm {n:.6g})")
    return a


# ------------------------------------------------------------------------------------------------
# elementary rotations and homogeneous matrices


def rot_x(a: float) -> np.ndarray:
    """Rotation by `a` rad about x."""
    a = _scalar(a, "a")
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a: float) -> np.ndarray:
    """Rotation by `a` rad about y."""
    a = _scalar(a, "a")
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> np.ndarray:
    """Rotation by `a` rad about z."""
    a = _scalar(a, "a")
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def quat_z(a: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by `a` rad about z (as MJCF ``quat`` attributes take it)."""
    a = _scalar(a, "a")
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def transform(R: ArrayLike | None = None, p: ArrayLike = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Homogeneous 4 × 4 of a rotation `R` (3 × 3, None: identity) and a translation `p` (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = _array(R, "R", (3, 3))
    T[:3, 3] = _array(p, "p", (3,))
    return T


def _transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def inv(T: ArrayLike) -> np.ndarray:
    """Inverse of a rigid transform: ``[[Rᵀ, −Rᵀp], [0, 1]]`` (exact for rotations, unlike `np.linalg.inv`)."""
    T = _array(T, "T", (4, 4))
    R, p = T[:3, :3], T[:3, 3]
    return _transform(R.T, -R.T @ p)


# ------------------------------------------------------------------------------------------------
# quaternions


def mat_to_quat(R: ArrayLike) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (Shepperd's method).

    Kept hand-written rather than `Rotation.from_matrix(R).as_quat()`: the episode files store
    ``obs/ee_pose`` and the MJCF scenes are written from this arithmetic, and scipy's branch choice can
    differ in the last bit, which would change the stored bytes of every dataset.
    """
    R = _array(R, "R", (3, 3))
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q) * (1 if q[0] >= 0 else -1)


def quat_to_mat(q: ArrayLike) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z).

    `q` is used as given (not renormalised: a float32-stored pose within 1e-3 of unit norm is accepted,
    as the cross-engine metrics read them); `pose7_to_matrix` normalises first.
    """
    w, x, y, z = (float(c) for c in _unit_quat(q, "q"))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def wxyz_to_xyzw(q: ArrayLike) -> np.ndarray:
    """MuJoCo's quaternion order (w, x, y, z) → PyBullet's (x, y, z, w)."""
    w, x, y, z = _array(q, "q", (4,))
    return np.array([x, y, z, w])


def xyzw_to_wxyz(q: ArrayLike) -> np.ndarray:
    """PyBullet's quaternion order (x, y, z, w) → MuJoCo's (w, x, y, z)."""
    x, y, z, w = _array(q, "q", (4,))
    return np.array([w, x, y, z])


def mat_to_quat_xyzw(R: ArrayLike) -> np.ndarray:
    """`mat_to_quat` in PyBullet's order (x, y, z, w), w ≥ 0."""
    return wxyz_to_xyzw(mat_to_quat(R))


def quat_xyzw_to_mat(q: ArrayLike) -> np.ndarray:
    """`quat_to_mat` of a quaternion in PyBullet's order (x, y, z, w)."""
    return quat_to_mat(xyzw_to_wxyz(q))


def mat_to_rpy(R: ArrayLike) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z: ``R = Rz(y) Ry(p) Rx(r)``) of a rotation matrix."""
    R = _array(R, "R", (3, 3))
    sp = -R[2, 0]
    if abs(sp) < 1 - 1e-12:
        return np.array([math.atan2(R[2, 1], R[2, 2]), math.asin(sp), math.atan2(R[1, 0], R[0, 0])])
    c = math.hypot(R[2, 1], R[2, 2])  # cos(pitch)
    if c < 1e-12:  # gimbal lock: pitch ±90°, put everything into yaw (what is dropped is below 1e-12)
        return np.array([0.0, math.copysign(math.pi / 2, sp), math.atan2(-R[0, 1], R[1, 1])])
    # within ~1e-6 rad of the lock asin loses the pitch, and dropping the roll would cost up to 1e-6: take roll and
    # pitch from the last row, then yaw from what is left (R Rx(r)ᵀ Ry(p)ᵀ = Rz(y)), reproduced to rounding
    roll, pitch = math.atan2(R[2, 1], R[2, 2]), math.atan2(sp, c)
    Rz = R @ rot_x(roll).T @ rot_y(pitch).T
    return np.array([roll, pitch, math.atan2(Rz[1, 0], Rz[0, 0])])


# ------------------------------------------------------------------------------------------------
# rotation vectors, pose error, interpolation


def _rotvec(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:  # near π: axis from the symmetric part
        M = (R + np.eye(3)) / 2
        axis = M[int(np.argmax(np.diag(M)))]
        return axis / np.linalg.norm(axis) * angle
    return w * (angle / (2 * math.sin(angle)))


def rotvec(R: ArrayLike) -> np.ndarray:
    """Rotation vector (axis · angle, angle in [0, π]) of a rotation matrix: ``log(R)``.

    Accurate to ~1e-11 rad up to 0.01 rad short of a half turn, ~1e-9 up to 1e-3 short; closer to π the
    ``w · θ / (2 sin θ)`` form loses digits (sin θ of an acos angle), up to ~6e-4 rad within 1e-5 of π, and
    the symmetric-part branch used within 1e-6 of π is good to ~2e-6 (measured against MuJoCo). Kept as it
    is: the expert's actions and IK errors are computed with it and stored (module docstring); its
    rotations are small steps and segment differences, never near a half turn.
    """
    return _rotvec(_array(R, "R", (3, 3)))


def _exp_rot(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(v) / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def exp_rot(v: ArrayLike) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues): ``exp([v]×)``."""
    return _exp_rot(_array(v, "v", (3,)))


def angle_between(R1: ArrayLike, R2: ArrayLike) -> float:
    """Rotation angle (rad, in [0, π]) of ``R1ᵀ R2``: how far apart two orientations are."""
    R1, R2 = _array(R1, "R1", (3, 3)), _array(R2, "R2", (3, 3))
    return float(math.acos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1.0, 1.0)))


def pose_error(T_target: ArrayLike, T: ArrayLike) -> np.ndarray:
    """6-D error ``[p* − p, log(R* Rᵀ)]`` of `T` to `T_target` (base frame; the action's Δ-pose)."""
    T_target, T = _array(T_target, "T_target", (4, 4)), _array(T, "T", (4, 4))
    return np.r_[T_target[:3, 3] - T[:3, 3], _rotvec(T_target[:3, :3] @ T[:3, :3].T)]


def interpolate_pose(A: ArrayLike, B: ArrayLike, s: float) -> np.ndarray:
    """Pose at fraction `s` from A to B: position lerp, rotation slerp ``R_A exp(s log(R_Aᵀ R_B))``."""
    A, B, s = _array(A, "A", (4, 4)), _array(B, "B", (4, 4)), _scalar(s, "s")
    R = A[:3, :3] @ _exp_rot(s * _rotvec(A[:3, :3].T @ B[:3, :3]))
    return _transform(R, A[:3, 3] + s * (B[:3, 3] - A[:3, 3]))


# ------------------------------------------------------------------------------------------------
# 7-vector poses


def pose7(T: ArrayLike, dtype: npt.DTypeLike = np.float32) -> np.ndarray:
    """(7,) pose of a 4 × 4 transform: position (m) then quaternion (w, x, y, z); float32 unless `dtype`."""
    T = _array(T, "T", (4, 4))
    return np.r_[T[:3, 3], mat_to_quat(T[:3, :3])].astype(dtype)


def pose7_to_matrix(pose: ArrayLike) -> np.ndarray:
    """4 × 4 transform of a (7,) pose x y z qw qx qy qz (the quaternion is normalised first)."""
    pose = _array(pose, "pose", (7,))
    n = float(np.linalg.norm(pose[3:]))
    if n < 1e-9:
        raise ValueError(f"pose must hold a non-zero quaternion (entries 3..6), got {pose[3:].tolist()}")
    return _transform(quat_to_mat(pose[3:] / n), pose[:3])

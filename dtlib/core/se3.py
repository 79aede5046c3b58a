"""Rigid transforms: 4 × 4 homogeneous matrices, quaternions and 7-vector poses (App. C.1).

One home for the SE(3) helpers every stage uses (the twins, the expert, the observer, the viewer).
Conversions are built on `scipy.spatial.transform.Rotation` except where stored bytes depend on the
exact arithmetic (noted per function).
"""

from __future__ import annotations

import math

import numpy as np


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (Shepperd's method).

    Kept hand-written rather than `Rotation.from_matrix(R).as_quat()`: the episode files store
    ``obs/ee_pose`` and the MJCF scenes are written from this arithmetic, and scipy's branch choice can
    differ in the last bit, which would change the stored bytes of every dataset.
    """
    R = np.asarray(R, dtype=float)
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


def pose7(T: np.ndarray) -> np.ndarray:
    """float32 (7,) pose of a 4 × 4 transform: position (m) then quaternion (w, x, y, z)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T must be a 4 x 4 transform, got shape {T.shape}")
    return np.r_[T[:3, 3], mat_to_quat(T[:3, :3])].astype(np.float32)

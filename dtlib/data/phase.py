"""The fit phase of an episode: the approach and the insertion, where closed loop fails (ours; docs/TRAINING.md §28).

The expert's transport, release and lift are large moves timed by its clock; the corrections that decide success
happen in the last centimetres before the fit, where the actions are a tenth of the transport's. `fit_phase` marks
those steps from the privileged object poses (held object and fixture, base frame): the held object lies within
`near_mm` of where the episode leaves it relative to the fixture, and the gripper has not yet been commanded open.
A successful episode ends at the fit, so this is the approach and the insertion (for the pen, the press on its top).

It is read at training time only (`TrainConfig.fit_phase_weight` weighs those chunk entries in L_action) and by the
offline evaluation (`dtlib.eval.offline.action_errors(..., near_mm=...)`); a policy never sees it.
"""

from __future__ import annotations

import math

import numpy as np

FIT_PHASE_MM = 20.0  # the fit phase's radius around the final relative pose (mm)
RELEASE_M = 0.001  # the release: the commanded gripper opening exceeds the first step's by this (m)
FIT_FIELD = "privileged/object_pose"  # (T, 2, 7): held object, fixture (m, wxyz; base frame)


def check_near_mm(near_mm: object) -> float:
    """`near_mm` when it is a positive finite distance, else ValueError naming it."""
    if isinstance(near_mm, bool) or not (isinstance(near_mm, (int, float)) and math.isfinite(near_mm) and near_mm > 0):
        raise ValueError(f"near_mm must be a positive distance in mm, got {near_mm!r}")
    return float(near_mm)


def fit_phase(object_pose: np.ndarray, opening: np.ndarray, near_mm: float = FIT_PHASE_MM) -> np.ndarray:
    """(T,) bool from an episode's privileged poses (T, 2, 7) and commanded gripper openings (T,) (module doc)."""
    near_mm = check_near_mm(near_mm)
    poses, opening = np.asarray(object_pose, np.float64), np.asarray(opening, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (2, 7) or opening.shape != poses.shape[:1]:
        raise ValueError(f"object_pose must be (T, 2, 7) and opening (T,), got {poses.shape}, {opening.shape}")
    rel = poses[:, 0, :3] - poses[:, 1, :3]
    opened = np.nonzero(opening > opening[0] + RELEASE_M)[0]
    before = np.arange(len(rel)) < (opened[0] if len(opened) else len(rel))
    return (np.linalg.norm(rel - rel[-1], axis=1) * 1000.0 <= near_mm) & before

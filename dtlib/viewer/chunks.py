"""Action chunks as end-effector paths (§3: the policy emits a chunk of H Δ-pose actions).

An action is ``a = (Δp (3, m), ω (3, rad, rotation vector), g (target opening, m))`` in the robot
base frame (docs/CONTRACTS.md). Applied to a flange pose ``(R, p)`` it gives ``p' = p + Δp`` and
``R' = exp([ω]×) · R`` (`dtlib.core.se3.exp_rot`; the rotation is composed on the left: it is expressed
in the base frame). `integrate_chunk` chains the H actions from the current flange pose and returns
the H + 1 poses the path visits; the viewer draws their positions as a polyline.

Think–Dream–Act (§3.2) produces two chunks per step: the *draft* from the first pass and the
*final* one after the world model's dreamed tactile future is fed back. `TDAChunks` holds both for
every step of an episode (a trained policy fills it in a later issue; the tests use synthetic ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtlib.core.se3 import exp_rot


def integrate_chunk(T_base_ee: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The ``(H + 1, 4, 4)`` flange poses visited by applying `actions` ``(H, ≥6)`` from `T_base_ee`."""
    T0 = np.asarray(T_base_ee, dtype=float)
    if T0.shape != (4, 4) or not np.isfinite(T0).all():
        raise ValueError(f"T_base_ee must be a finite (4, 4) pose, got shape {T0.shape}")
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or actions.shape[1] < 6 or not np.isfinite(actions).all():
        raise ValueError(f"actions must be a finite (H, 6 or 7) array of Δ-poses, got shape {actions.shape}")
    poses = np.empty((len(actions) + 1, 4, 4))
    poses[0] = T0
    for k, a in enumerate(actions):
        poses[k + 1] = np.eye(4)
        poses[k + 1, :3, :3] = exp_rot(a[3:6]) @ poses[k, :3, :3]
        poses[k + 1, :3, 3] = poses[k, :3, 3] + a[:3]
    return poses


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive points ``(N, 3)`` as line segments ``(N − 1, 2, 3)`` (viser's line layout)."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if len(points) < 2:
        return np.repeat(points[:1, None], 2, 1) if len(points) else np.zeros((1, 2, 3))
    return np.stack([points[:-1], points[1:]], 1)


@dataclass(frozen=True)
class TDAChunks:
    """Think–Dream–Act's two action chunks for every step of an episode."""

    draft: np.ndarray  # (T, H, 7) chunk of the first (think) pass at each step
    final: np.ndarray  # (T, H, 7) chunk after the dreamed tactile future is fed back (act)

    def __post_init__(self) -> None:
        for name in ("draft", "final"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim != 3 or value.shape[2] < 6 or not np.isfinite(value).all():
                raise ValueError(f"{name} must be a finite (T, H, 7) array of action chunks, got shape {value.shape}")
            object.__setattr__(self, name, value)
        if self.draft.shape[0] != self.final.shape[0]:
            raise ValueError(f"draft and final must cover the same steps, got {self.draft.shape[0]} "
                             f"and {self.final.shape[0]}")

    @property
    def steps(self) -> int:
        return int(self.draft.shape[0])


def synthetic_tda(actions: np.ndarray, chunk: int, seed: int = 0, spread: float = 0.015) -> TDAChunks:
    """Two stand-in chunks per step, for showing the layer before a policy is trained.

    final = the recorded actions ``action[t : t + chunk]`` (zero-padded at the end); draft = final
    plus a smooth seeded horizontal drift whose end point lies up to `spread` m from final's (what
    a first pass that has not yet "felt the future" might propose). Neither is a policy's output.
    """
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or actions.shape[1] < 6:
        raise ValueError(f"actions must be a (T, 7) array, got shape {actions.shape}")
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer ≥ 1, got {chunk!r}")
    T, D = actions.shape
    padded = np.concatenate([actions, np.zeros((chunk, D))])
    final = np.stack([padded[t : t + chunk] for t in range(T)])
    angle = np.random.default_rng(seed).uniform(0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle), 0.0])
    ramp = np.sin(np.linspace(0, np.pi, chunk + 2)[1:-1])
    ramp = ramp / ramp.sum()  # per-step increments summing to 1: the end-point offset is `spread`
    wobble = 0.5 + 0.5 * np.sin(np.arange(T) / 7.0)  # how far off the draft is varies over the episode
    draft = final.copy()
    draft[..., :3] += spread * wobble[:, None, None] * ramp[None, :, None] * direction
    return TDAChunks(draft, final)

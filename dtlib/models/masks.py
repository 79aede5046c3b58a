"""Masks of the tactile world model's masked latent forecasting (§3.1.3, App. D.1, D.3).

A clip holds T frames of a (gh, gw) patch grid; token `t·gh·gw + p` is patch p of frame t. A horizon
N ∈ {1..N_max} is drawn per batch (App. D.3) and the last N frames are hidden from the student
("temporally masked"): it must forecast the teacher's latents of every patch of those future frames
from the T − N context frames. Optionally (V-JEPA's spatial block masks) a rectangular block of the grid
is also hidden in every context frame, a tube through time, and joins the targets. One mask is shared
by the whole batch so that every sample has the same number of context and target tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class ClipMask:
    """Which tokens of a (clip_len, gh, gw) clip the student sees; the rest are targets."""

    clip_len: int  # T: frames in the clip
    grid_hw: tuple[int, int]  # (gh, gw) patch grid of one frame
    horizon: int  # N: hidden future frames (the last N of the clip)
    spatial_hidden: tuple[bool, ...]  # per patch (row-major): hidden in the context frames too

    def __post_init__(self):
        if not 1 <= self.horizon < self.clip_len:
            raise ValueError(f"horizon must be in 1..clip_len-1={self.clip_len - 1}, got {self.horizon}")
        if len(self.spatial_hidden) != self.grid_hw[0] * self.grid_hw[1]:
            raise ValueError("spatial_hidden must hold one flag per patch of grid_hw")
        if all(self.spatial_hidden):
            raise ValueError("spatial_hidden must leave at least one patch visible")

    @property
    def num_patches(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]

    @property
    def context_frames(self) -> list[int]:
        """Frames the student sees: 0 .. T−N−1."""
        return list(range(self.clip_len - self.horizon))

    @property
    def keep_patches(self) -> torch.Tensor:
        """Bool (gh·gw,): patches of a context frame the student sees."""
        return ~torch.tensor(self.spatial_hidden, dtype=torch.bool)

    def visible(self) -> torch.Tensor:
        """Bool (T, gh·gw): True where the student sees the token."""
        vis = torch.zeros(self.clip_len, self.num_patches, dtype=torch.bool)
        vis[: self.clip_len - self.horizon] = self.keep_patches
        return vis

    def context_index(self) -> torch.Tensor:
        """Flat token indices the student sees, in frame-major order (LongTensor)."""
        return torch.nonzero(self.visible().reshape(-1)).reshape(-1)

    def target_index(self) -> torch.Tensor:
        """Flat token indices M the student must predict (LongTensor)."""
        return torch.nonzero(~self.visible().reshape(-1)).reshape(-1)

    def as_grid(self) -> np.ndarray:
        """Bool (T, gh, gw): True where visible (for drawing the masking scheme)."""
        return self.visible().reshape(self.clip_len, *self.grid_hw).numpy()


def block_mask(grid_hw: tuple[int, int], scale: float, generator: torch.Generator) -> np.ndarray:
    """A random rectangle covering ≈ `scale` of the grid (aspect ratio in [0.75, 1.5]) → bool (gh, gw)."""
    if not 0.0 < scale < 1.0:
        raise ValueError(f"scale must be in (0, 1), got {scale}")
    gh, gw = grid_hw
    u = torch.rand(3, generator=generator).tolist()
    aspect = float(np.exp(np.log(0.75) + u[0] * (np.log(1.5) - np.log(0.75))))
    area = scale * gh * gw
    bh = int(np.clip(round(np.sqrt(area * aspect)), 1, gh))
    bw = int(np.clip(round(area / bh), 1, gw))
    if bh * bw >= gh * gw:  # never hide the whole frame
        bw = max(1, gw - 1) if gw > 1 else bw
        bh = bh if gw > 1 else max(1, gh - 1)
    top = int(u[1] * (gh - bh + 1))
    left = int(u[2] * (gw - bw + 1))
    hidden = np.zeros((gh, gw), dtype=bool)
    hidden[top:top + bh, left:left + bw] = True
    return hidden


def sample_mask(clip_len: int, grid_hw: tuple[int, int], horizon_max: int, generator: torch.Generator,
                spatial: bool = False, spatial_scale: float = 0.25) -> ClipMask:
    """Draw N uniformly from {1..N_max} (App. D.3) and, optionally, a spatial block tube."""
    if not 1 <= horizon_max < clip_len:
        raise ValueError(f"horizon_max must be in 1..clip_len-1={clip_len - 1}, got {horizon_max}")
    horizon = int(torch.randint(1, horizon_max + 1, (1,), generator=generator).item())
    n = grid_hw[0] * grid_hw[1]
    if spatial and n > 1:
        hidden = tuple(bool(v) for v in block_mask(grid_hw, spatial_scale, generator).reshape(-1))
    else:
        hidden = (False,) * n
    return ClipMask(clip_len=clip_len, grid_hw=tuple(grid_hw), horizon=horizon, spatial_hidden=hidden)


def future_mask(clip_len: int, grid_hw: tuple[int, int], horizon: int) -> ClipMask:
    """The purely temporal mask with a given horizon (forecast evaluation)."""
    return ClipMask(clip_len=clip_len, grid_hw=tuple(grid_hw), horizon=horizon,
                    spatial_hidden=(False,) * (grid_hw[0] * grid_hw[1]))

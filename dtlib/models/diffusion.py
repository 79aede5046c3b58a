"""Diffusion Policy (Chi et al., RSS 2023): the paper's "DP" baseline row (§4.2, Table main_results).

A conditional 1-D temporal U-Net denoises the action chunk a_t … a_{t+H−1} (normalised, H = `ModelConfig.chunk`,
ACT's chunk, so both heads see the same targets) with ε-prediction. The noise schedules are `diffusers`'
(`DDPMScheduler` while training, `DDIMScheduler` at inference): nothing here re-implements a scheduler.

```
 frames t−1, t ──► frozen ResNet features (the token cache's) ──► standardise ──► spatial softmax (K keypoints per
 (TPV + wrist)      camera, expected image coordinates) ──► Linear + ReLU ─┐
 proprioception t−1, t (normalised) ───────────────────────────────────────┴► global condition c (flattened)
 noisy chunk x_k (B, H, 7) ──► U-Net: [ResBlock(FiLM(c, k)) ×2, ↓] per level, 2 mid blocks, [ResBlock ×2, ↑] ──► ε̂
```

Each residual block is two Conv1d → GroupNorm → Mish blocks; the condition (the diffusion step's sinusoidal
embedding through an MLP, concatenated with c) sets a per-channel scale and bias after the first (FiLM). Skip
connections join the down and up paths. Widths, kernel, groups, keypoints and step counts are
`BaselineConfig.dp_*`; the layout follows the original paper and LeRobot's implementation, read for reference and
not copied. Vision only, like the paper's DP row: no language, no touch (proprioception, as DP always has).

The observation of step t−1 comes in the batch under ``prev/`` (``prev/tokens/tpv_rgb`` … or ``prev/obs/…``,
``prev/obs/joint_pos``, ``prev/obs/gripper``); a batch without it conditions on step t twice, as LeRobot does
at an episode's first step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from dtlib.models import batch as B_
from dtlib.models.act import ObservationInputs
from dtlib.models.losses import chunk_mse

PREV = "prev/"  # batch prefix of the previous observation (n_obs_steps = 2)


def as_previous(batch: Mapping) -> dict:
    """The observation keys (``obs/…``, ``tokens/…``) of `batch` renamed ``prev/…``: step t−1 of another batch."""
    return {f"{PREV}{k}": v for k, v in batch.items() if k.startswith(("obs/", "tokens/"))}


def schedulers(bc, train_steps: int | None = None):
    """(DDPMScheduler for training, DDIMScheduler for inference) of `BaselineConfig` `bc`, both from `diffusers`."""
    from diffusers import DDIMScheduler, DDPMScheduler

    n = int(train_steps or bc.dp_train_steps)
    kw = dict(num_train_timesteps=n, beta_schedule=bc.dp_schedule, clip_sample=True, clip_sample_range=bc.dp_clip,
              prediction_type="epsilon")
    return DDPMScheduler(**kw), DDIMScheduler(**kw)


def initial_noise(noise: torch.Tensor | None, shape: tuple[int, ...],
                  generator: torch.Generator | None) -> torch.Tensor:
    """The sampler's starting point: `noise` when given (checked against `shape`), else a draw of `generator`."""
    if noise is None:
        return torch.randn(shape, generator=generator)
    noise = torch.as_tensor(noise).float()
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"noise must have shape {tuple(shape)} (B, chunk, action_dim), got {tuple(noise.shape)}")
    return noise


def step_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of diffusion steps `k` (B,) (Transformer positions, as DP's encoder)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32) / max(half - 1, 1))
    arg = k.float()[:, None] * freq[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map (Levine et al. 2016, DP's vision readout): a 1×1 convolution to K maps, a softmax
    over the grid per map, and each map's expected (x, y) in [−1, 1]: (B, G, C) → (B, 2K)."""

    def __init__(self, channels: int, grid_hw: tuple[int, int], keypoints: int):
        super().__init__()
        self.maps = nn.Linear(channels, keypoints)
        gh, gw = grid_hw
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, gh), torch.linspace(-1, 1, gw), indexing="ij")
        self.register_buffer("coords", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1), persistent=False)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        attn = self.maps(features).softmax(dim=1)  # (B, G, K): a distribution over the grid per keypoint
        return torch.einsum("bgk,gc->bkc", attn, self.coords).flatten(1)


class Conv1dBlock(nn.Sequential):
    """Conv1d → GroupNorm → Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two `Conv1dBlock`s with a per-channel scale and bias from the condition after the first, plus a residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[:, :, None].chunk(2, dim=1)
        return self.block2(self.block1(x) * scale + bias) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """The temporal U-Net ε_θ(x_k, k, c): (B, H, A) noisy chunk, (B,) steps, (B, cond) → (B, H, A) noise."""

    def __init__(self, action_dim: int, cond_dim: int, down_dims: tuple[int, ...], kernel: int, groups: int,
                 step_dim: int):
        super().__init__()
        if any(d % groups for d in down_dims):
            raise ValueError(f"dp_down_dims {down_dims} must be multiples of dp_groups={groups}")
        self.step_dim = step_dim
        self.step_mlp = nn.Sequential(nn.Linear(step_dim, 4 * step_dim), nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        c = step_dim + cond_dim
        dims = [action_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(down_dims) - 1
            self.down.append(nn.ModuleList([FiLMResBlock(a, b, c, kernel, groups),
                                            FiLMResBlock(b, b, c, kernel, groups),
                                            nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([FiLMResBlock(down_dims[-1], down_dims[-1], c, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(list(zip(down_dims[:-1], down_dims[1:], strict=True))):  # each back up one level
            self.up.append(nn.ModuleList([FiLMResBlock(2 * b, a, c, kernel, groups),
                                          FiLMResBlock(a, a, c, kernel, groups), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))
        self.levels = len(down_dims)

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h_len = x.shape[1]
        if h_len % 2 ** (self.levels - 1):
            raise ValueError(f"the chunk length {h_len} must be divisible by 2^{self.levels - 1} "
                             f"(the U-Net halves it {self.levels - 1} times)")
        c = torch.cat([self.step_mlp(step_embedding(k, self.step_dim)), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, c)
        for res1, res2, up in self.up:
            h = res2(res1(torch.cat([h, skips.pop()], dim=1), c), c)
            h = up(h)
        return self.final(h).transpose(1, 2)


class DiffusionNet(ObservationInputs):
    """Diffusion Policy's observation readout and U-Net over the shared `ObservationInputs` (module docstring)."""

    def __init__(self, cfg, bc, vit=None):
        if cfg.tactile:
            raise ValueError(f"{type(self).__name__} reads no touch: build it with ModelConfig.tactile=False")
        super().__init__(cfg, vit)
        if bc.dp_obs_steps not in (1, 2):
            raise ValueError(f"dp_obs_steps must be 1 or 2 (steps t−1 and t), got {bc.dp_obs_steps}")
        self.bc = bc
        k = bc.dp_keypoints
        self.keypoints = nn.ModuleDict({cam: SpatialSoftmax(self.rgb_channels, self.grid_hw, k) for cam in B_.CAMERAS})
        self.keypoint_out = nn.ModuleDict({cam: nn.Linear(2 * k, 2 * k) for cam in B_.CAMERAS})
        self.obs_dim = len(B_.CAMERAS) * 2 * k + cfg.proprio_dim
        self.unet = ConditionalUnet1D(cfg.action_dim, bc.dp_obs_steps * self.obs_dim, tuple(bc.dp_down_dims),
                                      bc.dp_kernel, bc.dp_groups, bc.dp_step_dim)
        # DP reads neither touch nor language: nothing of those is trained
        self.tactile.heads.requires_grad_(False)
        for cam in B_.CAMERAS:
            self.rgb[cam].proj.requires_grad_(False)  # DP reads the standardised features through its keypoints

    def step_features(self, batch: Mapping) -> torch.Tensor:
        """One observation step's features (B, obs_dim): keypoints of both cameras + proprioception."""
        rgb, _ = self.frozen_features(batch)
        parts = []
        for cam, f in zip(B_.CAMERAS, rgb, strict=True):
            enc = self.rgb[cam]
            kp = self.keypoints[cam]((f - enc.feat_mean) / enc.feat_std)
            parts.append(F.relu(self.keypoint_out[cam](kp)))
        return torch.cat([*parts, B_.proprio(batch)], dim=-1)

    def condition(self, batch: Mapping) -> torch.Tensor:
        """The global condition (B, dp_obs_steps · obs_dim): steps t−1 (``prev/``; else t again) and t."""
        B_.check_batch(batch, self.cfg, rgb_channels=self.rgb_channels, rgb_tokens=self.num_rgb_tokens,
                       tactile_tokens=self.tactile.vit.num_patches, lang_dim=self.lang_dim, tactile=False,
                       actions=False)
        now = self.step_features(batch)
        if self.bc.dp_obs_steps == 1:
            return now
        prev = {k[len(PREV):]: v for k, v in batch.items() if k.startswith(PREV)}
        if prev:
            return torch.cat([self.step_features(prev), now], dim=-1)
        return torch.cat([now, now], dim=-1)


class DiffusionModel(nn.Module):
    """The trainable model of the DP baseline: `policy` (a `DiffusionNet`) and the `diffusers` schedulers."""

    def __init__(self, cfg, bc, vit=None):
        super().__init__()
        self.cfg, self.bc = cfg, bc
        self.policy = DiffusionNet(cfg, bc, vit)
        self.train_scheduler, self.sample_scheduler = schedulers(bc)

    def loss(self, batch: Mapping, noise: torch.Tensor | None = None, steps: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """ε-prediction MSE over the valid (unpadded) actions of the chunk: the DDPM objective."""
        actions = torch.as_tensor(batch["action"]).float()
        pad = torch.as_tensor(batch["action_is_pad"]).bool()
        b = actions.shape[0]
        cond = self.policy.condition(batch)
        if noise is None:
            noise = torch.randn(actions.shape, generator=generator).to(actions)
        if steps is None:
            steps = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (b,), generator=generator)
        steps = steps.to(actions.device).long()
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        return chunk_mse(self.policy.unet(noisy, steps, cond), noise, pad)

    @torch.no_grad()
    def act(self, batch: Mapping, dream: bool = False, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Normalised action chunks (B, H, 7) by DDIM sampling with `steps` (default `dp_inference_steps`)."""
        cond = self.policy.condition(batch)
        b = cond.shape[0]
        sched = self.sample_scheduler
        sched.set_timesteps(int(steps or self.bc.dp_inference_steps))
        shape = (b, self.cfg.chunk, self.cfg.action_dim)
        x = initial_noise(noise, shape, generator).to(cond)
        for k in sched.timesteps:
            eps = self.policy.unet(x, k.expand(b).to(cond.device), cond)
            x = sched.step(eps, k, x).prev_sample
        return x

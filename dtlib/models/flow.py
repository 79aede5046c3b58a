"""A π0-style flow-matching action expert (Black et al. 2024): the paper's "π0" baseline row (§4.2).

π0 generates an action chunk with conditional flow matching: an action expert reads the noisy chunk and the flow
time τ and predicts the velocity that carries noise to actions, attending to the prefix a VLM made of the
observation. Here the prefix is our shared observation tokens (`ObservationInputs`: the frozen, cached RGB
features through their 1×1 projections, the proprioception and the frozen MiniLM instruction embedding) through a
transformer encoder of ACT's size; no PaliGemma VLM exists offline, so the row is "π0-style (flow head, no VLM)".
Vision + language, no touch, like the paper's π0 row.

```
 RGB tokens (TPV + wrist, 2-D sin-cos) + proprio + language ──► encoder (enc_layers) ──► prefix
 chunk x_τ (B, H, 7) ──► Linear ⊕ sin-cos(τ) ──► MLP ──► + positions ──► [self-attn, cross-attn(prefix), FF] ×L
                                                                    ──► LN ──► Linear ──► v̂ (B, H, 7)
```

Training (π0's convention): x_τ = τ·ε + (1 − τ)·a with ε ~ N(0, I), τ ~ Beta(1.5, 1) scaled to (0.001, 1)
(`BaselineConfig.flow_beta`), target u = ε − a, loss ‖v̂ − u‖² over the valid actions. Inference integrates
dx/dτ = v̂ from τ = 1 (noise) to 0 with `flow_steps` Euler steps (π0: 10). The layout follows openpi and
LeRobot's π0 / SmolVLA, read for reference and not copied.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from dtlib.models import batch as B_
from dtlib.models.act import ObservationInputs, _encoder_layer
from dtlib.models.diffusion import initial_noise, step_embedding
from dtlib.models.encoders import ProprioEncoder
from dtlib.models.losses import chunk_mse
from dtlib.models.vit import sincos_1d, sincos_2d

TAU_MIN = 0.001  # τ is drawn in (TAU_MIN, 1] (π0: Beta(1.5, 1)·0.999 + 0.001)


def flow_target(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_τ, u): the noisy chunk τ·ε + (1 − τ)·a and the velocity target ε − a, for τ of shape (B,)."""
    t = tau[:, None, None]
    return t * noise + (1.0 - t) * actions, noise - actions


class FlowNet(ObservationInputs):
    """The prefix encoder and the flow action expert over the shared `ObservationInputs` (module docstring)."""

    def __init__(self, cfg, bc, vit=None):
        if cfg.tactile:
            raise ValueError(f"{type(self).__name__} reads no touch: build it with ModelConfig.tactile=False")
        super().__init__(cfg, vit)
        if cfg.hidden_dim % 4:
            raise ValueError(f"hidden_dim must be a multiple of 4 (2-D sin-cos positions), got {cfg.hidden_dim}")
        self.bc = bc
        d = cfg.hidden_dim
        gh, gw = self.grid_hw
        self.lang_proj = nn.Linear(self.lang_dim, d)
        self.proprio = ProprioEncoder(cfg.proprio_dim, d)
        self.extra_pos = nn.Parameter(torch.randn(2, d) * 0.02)  # proprio, language
        rgb_pos = sincos_2d(d, (gh, 2 * gw)).reshape(gh, 2 * gw, d)
        self.register_buffer("rgb_pos", torch.cat([rgb_pos[:, :gw].reshape(-1, d), rgb_pos[:, gw:].reshape(-1, d)]),
                             persistent=False)
        self.encoder = nn.ModuleList(_encoder_layer(cfg) for _ in range(cfg.enc_layers))
        self.encoder_norm = nn.LayerNorm(d)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d))
        self.register_buffer("chunk_pos", sincos_1d(d, torch.arange(cfg.chunk)), persistent=False)
        self.expert = nn.ModuleList(
            nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, activation="gelu", batch_first=True,
                                       norm_first=True) for _ in range(bc.flow_layers))
        self.expert_norm = nn.LayerNorm(d)
        self.velocity = nn.Linear(d, cfg.action_dim)
        self.tactile.heads.requires_grad_(False)  # no touch

    def prefix(self, batch: Mapping) -> torch.Tensor:
        """The observation prefix (B, L, d): RGB, proprio and language tokens through the encoder."""
        B_.check_batch(batch, self.cfg, rgb_channels=self.rgb_channels, rgb_tokens=self.num_rgb_tokens,
                       tactile_tokens=self.tactile.vit.num_patches, lang_dim=self.lang_dim, tactile=False)
        rgb_feat, _ = self.frozen_features(batch)
        rgb = torch.cat([self.rgb[cam].tokens(f) for cam, f in zip(B_.CAMERAS, rgb_feat, strict=True)], 1)
        prop = B_.proprio(batch)
        head = torch.stack([self.proprio(prop), self.lang_proj(self.lang_embedding(batch).to(prop.device))], dim=1)
        x = torch.cat([head + self.extra_pos, rgb + self.rgb_pos], dim=1)
        for layer in self.encoder:
            x = layer(x)
        return self.encoder_norm(x)

    def velocity_of(self, prefix: torch.Tensor, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """v̂(x_τ, τ | prefix): (B, H, 7)."""
        d = prefix.shape[-1]
        t = step_embedding(tau * 1000.0, d)[:, None].expand(-1, x.shape[1], -1)  # τ ∈ (0, 1] on a 0–1000 scale
        h = self.time_mlp(torch.cat([self.action_in(x), t], dim=-1)) + self.chunk_pos
        for layer in self.expert:
            h = layer(h, prefix)
        return self.velocity(self.expert_norm(h))


class FlowModel(nn.Module):
    """The trainable model of the π0-style baseline: `policy` (a `FlowNet`)."""

    def __init__(self, cfg, bc, vit=None):
        super().__init__()
        self.cfg, self.bc = cfg, bc
        self.policy = FlowNet(cfg, bc, vit)

    def sample_tau(self, b: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """τ ~ Beta(a, b)·(1 − TAU_MIN) + TAU_MIN (B,), drawn with torch's Beta via two Gamma draws of `generator`."""
        a, c = (float(v) for v in self.bc.flow_beta)
        ga = torch._standard_gamma(torch.full((b,), a), generator=generator)
        gb = torch._standard_gamma(torch.full((b,), c), generator=generator)
        return ga / (ga + gb) * (1.0 - TAU_MIN) + TAU_MIN

    def loss(self, batch: Mapping, noise: torch.Tensor | None = None, tau: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Conditional flow-matching MSE ‖v̂ − (ε − a)‖² over the valid (unpadded) actions."""
        actions = torch.as_tensor(batch["action"]).float()
        pad = torch.as_tensor(batch["action_is_pad"]).bool()
        prefix = self.policy.prefix(batch)
        if noise is None:
            noise = torch.randn(actions.shape, generator=generator).to(actions)
        if tau is None:
            tau = self.sample_tau(actions.shape[0], generator)
        x, u = flow_target(actions, noise, tau.to(actions))
        return chunk_mse(self.policy.velocity_of(prefix, x, tau.to(actions)), u, pad)

    @torch.no_grad()
    def act(self, batch: Mapping, dream: bool = False, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Normalised action chunks (B, H, 7): Euler integration from τ = 1 to 0 in `steps` (default `flow_steps`)."""
        prefix = self.policy.prefix(batch)
        b = prefix.shape[0]
        n = int(steps or self.bc.flow_steps)
        x = initial_noise(noise, (b, self.cfg.chunk, self.cfg.action_dim), generator).to(prefix)
        dt = -1.0 / n
        for i in range(n):
            tau = torch.full((b,), 1.0 + i * dt, device=prefix.device)
            x = x + dt * self.policy.velocity_of(prefix, x, tau)
        return x

"""Attentive probes on frozen patch tokens, and episode-bootstrap intervals for probe gains (§3.1.3).

V-JEPA evaluates a frozen encoder with an *attentive* probe rather than a linear one on mean-pooled
tokens (Bardes et al. 2024, §4): one learned query cross-attends to all patch tokens (multi-head
attention, layer-normed keys), and a linear head maps the pooled vector to the target. It reads
*where* in the image something is without the probe having to be told, which a mean or a coarse grid
average cannot. Per-step targets that need both views (the in-hand offset from both fingers; RGB from
wrist + TPV) pool each view with the same pooler (plus a learned per-view position table) and
concatenate. Training: AdamW on standardised targets, MSE, fixed steps and seed — the same protocol for
every encoder compared, so the probe itself adds no advantage to either. Held-out R² is measured on
episodes the probe never saw.

`episode_bootstrap_gain` says whether one encoder's probe beats another's by more than the sampling of
held-out *episodes* explains: it resamples whole episodes with replacement (targets such as the
in-hand offset are nearly constant within one, so frames are not independent) and returns the
interval of R²(a) − R²(b) over the resamples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dtlib.eval.metrics import standardised_targets


@dataclass(frozen=True)
class AttentiveProbeConfig:
    """Training of one attentive probe."""

    steps: int = 600  # AdamW steps
    batch_size: int = 64  # samples per step
    lr: float = 1e-3  # learning rate (constant)
    weight_decay: float = 0.05  # AdamW weight decay
    heads: int = 4  # attention heads of the pooler
    seed: int = 0  # initialisation and batch order


class AttentivePooler(nn.Module):
    """(B, V, n, D) frozen tokens of V views → (B, out) through one query per view and a linear head."""

    def __init__(self, dim: int, num_patches: int, views: int, out: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"token width {dim} must be a multiple of heads={heads}")
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.pos = nn.Parameter(torch.zeros(1, num_patches, dim))
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.head = nn.Linear(views * dim, out)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, v, n, d = tokens.shape
        kv = self.norm(tokens.reshape(b * v, n, d) + self.pos)
        pooled, _ = self.attn(self.query.expand(b * v, -1, -1), kv, kv, need_weights=False)
        return self.head(pooled.reshape(b, v * d))


def attentive_probe(x_train: torch.Tensor, y_train: np.ndarray, x_test: torch.Tensor,
                    cfg: AttentiveProbeConfig | None = None) -> np.ndarray:
    """Fit on tokens `x_train` (M, V, n, D) → targets (M, k); return predictions (M_test, k) for `x_test`."""
    if x_train.ndim != 4 or x_test.ndim != 4 or x_train.shape[1:] != x_test.shape[1:]:
        raise ValueError(f"x_train and x_test must be (M, V, n, D) tokens of the same views, got "
                         f"{tuple(x_train.shape)} and {tuple(x_test.shape)}")
    cfg = cfg or AttentiveProbeConfig()
    target, mu, sd = standardised_targets(y_train, len(x_train))
    torch.manual_seed(cfg.seed)
    net = AttentivePooler(x_train.shape[-1], x_train.shape[2], x_train.shape[1], target.shape[1], cfg.heads)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    x_train = x_train.float()
    for _ in range(cfg.steps):
        pick = torch.randint(0, len(x_train), (min(cfg.batch_size, len(x_train)),), generator=gen)
        loss = (net(x_train[pick]) - target[pick]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(x_test[i:i + 256].float()) for i in range(0, len(x_test), 256)]) if len(x_test) else \
            torch.zeros(0, target.shape[1])
    return pred.double().numpy() * sd + mu



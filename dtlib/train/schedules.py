"""The optimiser and learning-rate schedule every trainer shares (App. B: AdamW; warm-up + cosine).

`adamw` decays matrices only (biases, norms and 1-D embeddings are left undecayed, as in nanoGPT and
V-JEPA); `warmup_cosine` warms up linearly and decays by a half cosine to 10 % of the peak rate. The
world-model pretraining (`dtlib.train.world_model`) uses both; policy training and the baselines are
meant to reuse them.
"""

from __future__ import annotations

import numpy as np
import torch


def warmup_cosine(step: int, lr: float, warmup: int, steps: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 10 % of `lr` at `steps`."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = (step - warmup) / max(steps - warmup, 1)
    return lr * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0))))



def adamw(params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only (biases, norms, embeddings of ndim < 2 undecayed).

    `fused=True`: torch's one-kernel AdamW, also on the CPU. Its default there is the per-tensor loop, which took
    17.6 ms a step over the cpu preset's 132 trainable tensors against 4.7 ms fused (`bench/train.py`)."""
    params = [p for p in params if p.requires_grad]
    return torch.optim.AdamW([{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
                              {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=lr, fused=True)

"""Fine-tuned probes: what the same network *can* learn of a probe target, from either start (§3.1.3).

A frozen probe (ridge or attentive, `dtlib.eval.world_model.probe_table`) measures what the representation
exposes as it is. It cannot tell a target the pixels do not carry from one the frozen tokens merely do
not expose linearly. `finetune_probe` separates the two: it copies the world model's teacher ViT, puts a
linear head on its pooled tokens (`dtlib.eval.metrics.pool_tokens`: patch mean + 2 × 2 grid, the ridge
probe's features) and trains both end to end on the training episodes (AdamW, MSE on standardised
targets, fixed steps, batches and seed). R² is measured on held-out episodes.

* Started from the **random** init (the step-0 snapshot) it is the supervised ceiling of this
  architecture on these episodes: how much of the target lies in the images at all.
* Started from the **pretrained** weights it asks whether pretraining made the target easier to learn
  (the fine-tuning protocol that MAE and V-JEPA report beside frozen evaluation).

The paper keeps W_φ frozen (§3.1.3); fine-tuning here is a diagnostic, not a change to Stage 2.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from dtlib.eval.metrics import standardised_targets
from dtlib.models.vit import to_input


@dataclass(frozen=True)
class FinetuneProbeConfig:
    """End-to-end training of one fine-tuned probe."""

    steps: int = 600  # AdamW steps
    batch_size: int = 64  # samples per step
    lr: float = 3e-4  # learning rate of encoder and head (constant)
    weight_decay: float = 0.05  # AdamW weight decay
    seed: int = 0  # head initialisation and batch order


def finetune_probe(model, x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray,
                   cfg: FinetuneProbeConfig | None = None) -> tuple[np.ndarray, list[float]]:
    """Fine-tune a copy of `model`'s teacher ViT + a linear head on uint8 frames `x_train` (M, V, h, w, 3)
    of V views → targets (M, k); return (predictions (M_test, k) for `x_test`, training losses).

    `model` (a `dtlib.models.world_model.WorldModel`) is left unchanged.
    """
    from dtlib.eval.metrics import pool_tokens

    x_train, x_test = np.asarray(x_train), np.asarray(x_test)
    if x_train.ndim != 5 or x_test.ndim != 5 or x_train.shape[1:] != x_test.shape[1:] or x_train.shape[-1] != 3 \
            or x_train.dtype != np.uint8 or x_test.dtype != np.uint8:
        raise ValueError(f"x_train and x_test must be uint8 frames (M, V, h, w, 3) of the same views, got "
                         f"{x_train.shape} {x_train.dtype} and {x_test.shape} {x_test.dtype}")
    cfg = cfg or FinetuneProbeConfig()
    target, mu, sd = standardised_targets(y_train, len(x_train))
    views, k = x_train.shape[1], target.shape[1]
    torch.manual_seed(cfg.seed)
    vit = copy.deepcopy(model.teacher).train()
    for p in vit.parameters():
        p.requires_grad_(True)
    head = torch.nn.Linear(views * vit.dim * 5, k)

    def forward(frames: np.ndarray) -> torch.Tensor:
        x = to_input(frames, model.image_hw)  # (M·V, 3, H, W)
        tokens = model.encode_clip(vit, x[:, None], [0])
        return head(pool_tokens(tokens, model.grid_hw).reshape(len(frames), -1))

    opt = torch.optim.AdamW([*vit.parameters(), *head.parameters()], lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    losses = []
    for _ in range(cfg.steps):
        pick = torch.randint(0, len(x_train), (min(cfg.batch_size, len(x_train)),), generator=gen).numpy()
        loss = (forward(x_train[pick]) - target[pick]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    vit.eval()
    with torch.no_grad():
        pred = torch.cat([forward(x_test[i:i + 128]) for i in range(0, len(x_test), 128)]) if len(x_test) else \
            torch.zeros(0, k)
    return pred.double().numpy() * sd + mu, losses

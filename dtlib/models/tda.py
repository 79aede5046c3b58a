"""Think–Dream–Act (§3.2, Alg. 1): the policy drafts, the forecaster dreams, the policy acts.

```
 THINK   a_draft = sg( π(H_align, H_null) )               H_null: zeros, or learned (`learned_null`)
 DREAM   H_dream = F_η( z_τ(t), a_draft[:N] )              z_τ(t) = W_φ(I_τ(t)), W_φ frozen
 ACT     a_final = π(H_align, H_dream)
 loss    L_W = ‖H_dream − sg(W_φ(I_τ(t+N)))‖²              (Stage 2; `dtlib.models.losses.world_model_loss`)
```

The backbones and the transformer encoder run ONCE per control step (H_align and z_τ are shared);
the second pass re-runs only the action expert with the dream token in place of H_null. The
draft is computed under `torch.no_grad` (the stop-gradient of Alg. 1), so neither L_W nor the
final action loss reaches the policy through the draft. W_φ is the frozen tactile ViT the tactile
encoder already runs (V-JEPA-style, `dtlib.models.vit.ViT`): z_τ is its mean patch token per sensor,
concatenated over the two sensors. F_η is a residual MLP, ``H_dream = z_τ + MLP([z_τ, a_draft[:N]])``,
whose last layer starts at zero (the dream starts as "nothing changes").

The dream target (`ModelConfig.dream_target`, §4.3's world-model-target ablation): "tactile" is the above;
"rgb" dreams the frozen RGB world model's latents instead (its mean patch token of the TPV and the wrist frame,
DreamVLA-like: notebook 05's `pretrain-world-model --modality rgb`); "both" concatenates the two, so that
z(t), H_dream and L_W's target are [z_τ, z_rgb]. The policy's observation tokens are the same for all three.

A model without touch (`ModelConfig.tactile = False`, the ACT baseline) has nothing to dream about and
nothing to align: Stage 2, `act(dream=True)` and `hsa_terms` refuse it, and `losses` leaves L_HSA at 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn

from dtlib.models import losses
from dtlib.models.act import ACTPolicy, Encoded
from dtlib.models.encoders import box_token_masks
from dtlib.models.vit import ViT


class Forecaster(nn.Module):
    """F_η: (z_τ(t), first N draft actions) → H_dream, a 2-layer residual MLP."""

    def __init__(self, z_dim: int, horizon: int, action_dim: int, hidden: int):
        super().__init__()
        self.horizon = horizon
        self.norm = nn.LayerNorm(z_dim)
        self.net = nn.Sequential(nn.Linear(z_dim + horizon * action_dim, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, z_dim))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: torch.Tensor, draft: torch.Tensor) -> torch.Tensor:
        a = draft[:, : self.horizon].flatten(1)
        return z + self.net(torch.cat([self.norm(z), a], dim=1))


@dataclass
class TDAOutput:
    """One training forward pass."""

    actions: torch.Tensor  # (B, chunk, 7) the trained prediction (final in Stage 2, null-dream in Stage 1)
    encoded: Encoded  # the shared encoder pass
    draft: torch.Tensor | None = None  # (B, chunk, 7) stop-gradient draft (Stage 2)
    dream: torch.Tensor | None = None  # (B, z_dim) H_dream (Stage 2)
    target: torch.Tensor | None = None  # (B, z_dim) sg(W(I(t+N))) of the dream target (Stage 2)


class ThinkDreamAct(nn.Module):
    """ACT policy + forecaster F_η. `forward(batch, stage)` for training, `act(batch)` at inference."""

    def __init__(self, cfg, vit: ViT | None = None, rgb_world: ViT | None = None):
        super().__init__()
        if not 1 <= cfg.dream_horizon <= cfg.chunk:
            raise ValueError(f"dream_horizon must be in 1..chunk={cfg.chunk}, got {cfg.dream_horizon}")
        self.cfg = cfg
        self.policy = ACTPolicy(cfg, vit, rgb_world)
        self.forecaster = Forecaster(self.policy.z_dim, cfg.dream_horizon, cfg.action_dim, cfg.forecaster_hidden)

    @property
    def world_model(self) -> ViT:
        """W_φ, the frozen tactile ViT (shared with the tactile encoder)."""
        return self.policy.tactile.vit

    def forward(self, batch: Mapping, stage: int = 2) -> TDAOutput:
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        if stage == 2:
            self._need_touch("Stage 2 (the dream)")
            self.policy.check(batch, future=True)
        enc = self.policy.encode(batch)
        b = enc.memory.shape[0]
        null = self.policy.null(b)
        if stage == 1:
            return TDAOutput(actions=self.policy.decode(enc.memory, null), encoded=enc)
        with torch.no_grad():  # THINK under stop-gradient
            draft = self.policy.decode(enc.memory, null)
        dream = self.forecaster(enc.z_tau, draft)  # DREAM
        final = self.policy.decode(enc.memory, dream)  # ACT
        return TDAOutput(actions=final, encoded=enc, draft=draft, dream=dream,
                         target=self.policy.future_latent(batch))

    def _need_touch(self, what: str) -> None:
        if not self.cfg.tactile:
            raise ValueError(f"{what} needs the tactile streams: this model was built with tactile=False")

    @torch.no_grad()
    def act(self, batch: Mapping, dream: bool = True) -> torch.Tensor:
        """Inference (latent 0): one encoder pass, then draft → dream → final (or the draft alone)."""
        if dream:
            self._need_touch("act(dream=True)")
        enc = self.policy.encode(batch, with_actions=False)
        null = self.policy.null(enc.memory.shape[0])
        draft = self.policy.decode(enc.memory, null)
        if not dream:
            return draft
        return self.policy.decode(enc.memory, self.forecaster(enc.z_tau, draft))

    def hsa_terms(self, batch: Mapping, enc: Encoded, image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        """L_HSA of the tapped tokens; `image_hw` is the size the episode boxes were measured in."""
        self._need_touch("HSA")
        self.policy.check(batch, boxes=True)
        grid = self.policy.grid_hw
        dev = enc.tap_tactile.device
        wm, _ = box_token_masks(batch["obs/box_wrist"], grid, image_hw, self.cfg.hsa_rule)
        tm, alpha = box_token_masks(batch["obs/box_tpv"], grid, image_hw, self.cfg.hsa_rule)
        wm, tm, alpha = wm.to(dev), tm.to(dev), alpha.to(dev)
        return losses.hsa_loss(enc.tap_tactile, enc.tap_wrist, enc.tap_tpv, wm, tm, alpha, self.cfg.temperature)

    def losses(self, batch: Mapping, train_cfg, stage: int, image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        """All loss terms and the stage's total (`total`) for one batch."""
        self.policy.check(batch, actions=True, boxes=True, future=stage == 2)
        out = self.forward(batch, stage)
        enc = out.encoded
        terms = {"action": losses.action_l1(out.actions, torch.as_tensor(batch["action"]).float(),
                                            torch.as_tensor(batch["action_is_pad"]),
                                            train_cfg.first_action_weight),
                 "kl": losses.kl_divergence(enc.mu, enc.logvar)}
        if self.cfg.tactile:
            terms.update(self.hsa_terms(batch, enc, image_hw))
        else:
            terms.update({k: torch.zeros(()) for k in ("hsa", "hsa_wrist", "hsa_tpv")})
        if stage == 1:
            terms["total"] = losses.stage1_loss(terms["action"], terms["kl"], terms["hsa"], train_cfg,
                                                self.cfg.kl_weight)
        else:
            valid = ~torch.as_tensor(batch["future/is_pad"]).bool() if "future/is_pad" in batch else None
            terms["world_model"] = losses.world_model_loss(out.dream, out.target, valid)
            terms["total"] = losses.stage2_loss(terms["action"], terms["kl"], terms["hsa"], terms["world_model"],
                                                train_cfg, self.cfg.kl_weight)
        return terms


def trainable_parameters(model: nn.Module) -> list[nn.Parameter]:
    """Parameters that an optimiser should update (frozen trunks and W_φ excluded)."""
    return [p for p in model.parameters() if p.requires_grad]

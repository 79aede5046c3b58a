"""Diffusion Policy behind the policy contract: the "DP" row of the results tables (§4.2; issue 16).

The model is `dtlib.models.diffusion` (the U-Net, the spatial-softmax readout, the `diffusers` schedulers); what it
shares with the study's own variants, and how it samples, is `dtlib.policies.baseline`.
"""

from __future__ import annotations

from typing import ClassVar

from dtlib.models.diffusion import DiffusionModel
from dtlib.policies.baseline import GenerativeHeadPolicy


class DiffusionPolicy(GenerativeHeadPolicy):
    """Diffusion Policy (Chi et al. 2023): U-Net ε-prediction, DDPM training, DDIM sampling (TPV + wrist, proprio)."""

    name: ClassVar[str] = "diffusion"

    def build_model(self, world_model):
        return DiffusionModel(self.model_cfg, self.baseline_cfg, world_model)

    @property
    def history_steps(self) -> int:
        return self.baseline_cfg.dp_obs_steps - 1

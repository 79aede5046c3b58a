"""The external baselines behind the policy contract: Diffusion Policy and the π0-style flow head (§4.2; issue 16).

Both are `TDAPolicy` subclasses so that everything but the action head is shared with the study's own
variants: the frozen, cached RGB encoders and their standardisation (`ObservationInputs`), the data, the
`Normalizer`, the trainer (`dtlib.train.policy`, one stage, the same steps × batch size: the same samples seen),
the checkpoint folder, chunk execution and temporal ensembling, and the closed-loop harness. What differs:

- `build_model`: `dtlib.models.diffusion.DiffusionModel` or `dtlib.models.flow.FlowModel` (one stage, no touch);
- `compute_loss`: the head's own objective (ε-MSE / flow-matching MSE), logged as ``loss`` alone;
- sampling: every query draws its initial noise from the policy's generator, reseeded from the episode seed at
  `reset`, so a closed-loop trial repeats exactly;
- Diffusion Policy is conditioned on two observation steps (t−1, t): the policy remembers the previous control
  step's observation (`observe`), and the trainer adds it to a batch under ``prev/`` (`history_steps`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from dtlib.models.batch import batch_size_of, concat_batches
from dtlib.models.diffusion import PREV, as_previous
from dtlib.policies.tda import TDAPolicy

NOISE_SALT = 0x5EED  # mixed into the episode seed for the sampling generator


class GenerativeHeadPolicy(TDAPolicy):
    """What both baselines share (module docstring)."""

    name: ClassVar[str] = ""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        if self.variant not in ("diffusion", "flow"):
            raise ValueError(f"{type(self).__name__} is a baseline policy, got variant {self.variant!r}")
        self.generator = torch.Generator().manual_seed(NOISE_SALT)
        self._prev: Mapping[str, Any] | None = None

    @property
    def history_steps(self) -> int:
        """Previous observations the model reads (``prev/`` keys): 0 here, 1 for Diffusion Policy."""
        return 0

    @property
    def dreams(self) -> bool:
        return False

    @property
    def uses_hsa(self) -> bool:
        return False

    def compute_loss(self, batch: Mapping[str, Any], *, module: torch.nn.Module | None = None,
                     scale: Mapping[str, float] | None = None) -> dict[str, torch.Tensor]:
        """The head's objective on a training batch (noise drawn from torch's global RNG, which the trainer seeds per
        step). `module` (a DDP wrapper) is not used: the loss runs on `self.model`; `scale` multiplies it."""
        loss = self.model.loss(batch) * float((scale or {}).get("l1", 1.0))
        return {"loss": loss}

    # ------------------------------------------------------------------ deployment
    def reset(self, context: Any | None = None) -> None:
        super().reset(context)
        seed = int(getattr(context, "seed", 0) or 0)
        self.generator = torch.Generator().manual_seed((seed ^ NOISE_SALT) & 0x7FFF_FFFF_FFFF_FFFF)
        self._prev = None

    def observe(self, obs: Mapping[str, Any]) -> None:
        """Remember this control step's observation for the next query (Diffusion Policy's t−1)."""
        super().observe(obs)
        if self.history_steps:
            self._prev = obs

    def observation_batch(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        batch = super().observation_batch(obs)
        if self.history_steps and self._prev is not None:
            prev = super().observation_batch(self._prev)
            batch.update(as_previous(prev))
        return batch

    def _with_history(self, rows: list[dict[str, Any]]) -> dict[str, Any]:
        """Rows of one batch; where some carry a t−1 (``prev/``) and others do not (an episode's first step), the
        latter get step t as their t−1, what a lone first step means too."""
        if self.history_steps and any(any(k.startswith(PREV) for k in r) for r in rows):
            for r in rows:
                if not any(k.startswith(PREV) for k in r):
                    r.update(as_previous(r))
        return concat_batches(rows)

    def observations_batch(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        return self._with_history([self.observation_batch(o) for o in observations])

    def _noise(self, forks: Sequence[GenerativeHeadPolicy]) -> torch.Tensor:
        """The initial noise of one query per fork, each drawn from that fork's generator."""
        shape = (1, self.model_cfg.chunk, self.model_cfg.action_dim)
        return torch.cat([torch.randn(shape, generator=f.generator) for f in forks])

    def _sample(self, batch: Mapping[str, Any], noise: torch.Tensor) -> np.ndarray:
        self.model.eval()
        with torch.no_grad():
            chunks = self.model.act(batch, noise=noise)
        return np.asarray(self.normalizer.action(chunks.double().cpu().numpy()), np.float64)

    def chunks_of_batch(self, batch: Mapping[str, Any]) -> np.ndarray:
        """Action chunks (B, H, 7) in dataset units; B draws of this policy's generator as the initial noise."""
        return self._sample(batch, self._noise([self] * batch_size_of(batch)))

    def predict_chunks_for(self, forks: Sequence[TDAPolicy], observations: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """One pass for several forks, each row with its own fork's previous observation and noise: row i equals what
        fork i would have computed alone."""
        rows = [f.observation_batch(o) for f, o in zip(forks, observations, strict=True)]
        return self._sample(self._with_history(rows), self._noise(forks))  # each fork's own noise draw

    def fork(self) -> GenerativeHeadPolicy:
        twin = super().fork()
        twin.generator = torch.Generator().manual_seed(NOISE_SALT)
        twin._prev = None
        return twin

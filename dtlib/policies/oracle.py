"""The oracle row of the results tables: ACT given the privileged in-hand offset (§4.2; issue 15, item 6).

What perfect touch could give: the in-hand offset (along, across, tilt; `dtlib.sim.tasks.in_hand_offset`) that
the tactile probe of notebook 02 estimates from the indentation maps, read here exactly from the twin. It enters
ACT's proprio token through a linear layer (`ModelConfig.oracle_in_hand`; `dtlib.models.act`); everything else
is `act`'s: no tactile streams, the same data, recipe and budget. The trainer reads the offset from the episode
files (``privileged/in_hand_offset``); at deployment the policy reads it from the episode's privileged
`EpisodeContext` (like the expert, and unlike every other learned row).

With ``ModelConfig.oracle_fit`` it is also the *perception oracle*, a diagnostic rather than a table row: the fit's
offset from the held object (`dtlib.models.batch.fit_offset`, from ``privileged/object_pose``) joins the proprio
token as well, so the policy knows everything the expert knows. What it scores says whether imitation itself
(model, loss, chunking, inference) or perception is what keeps the learned rows from the fits (docs/TRAINING.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch

from dtlib.core.se3 import pose7
from dtlib.models.batch import FIT_KEY, IN_HAND_KEY
from dtlib.policies.tda import TDAPolicy
from dtlib.sim.observer import EpisodeContext
from dtlib.sim.tasks import in_hand_offset, inv


class OraclePolicy(TDAPolicy):
    """ACT + the privileged in-hand offset (module docstring)."""

    name: ClassVar[str] = "oracle"

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._context: EpisodeContext | None = None

    def reset(self, context: Any | None = None) -> None:
        super().reset(context)
        self._context = context if isinstance(context, EpisodeContext) else None

    def in_hand_now(self) -> np.ndarray:
        """The held object's in-hand offset now (along m, across m, tilt rad), from the privileged context."""
        if self._context is None:
            raise ValueError("the oracle is privileged: reset(context) needs the episode's "
                             "dtlib.sim.observer.EpisodeContext")
        b, v = self._context.backend, self._context.spec.variant
        return in_hand_offset(v, inv(b.flange_pose()) @ b.object_pose(v.held.name))

    def object_poses_now(self) -> np.ndarray:
        """The held object's and the fixture's poses now (2, 7: m, wxyz; base frame), from the privileged context:
        what the perception oracle (`ModelConfig.oracle_fit`) reads instead of the cameras' estimate."""
        if self._context is None:
            raise ValueError("the oracle is privileged: reset(context) needs the episode's "
                             "dtlib.sim.observer.EpisodeContext")
        b, v = self._context.backend, self._context.spec.variant
        return np.stack([pose7(b.object_pose(v.held.name)), pose7(b.object_pose(v.fixture.name))])

    def observation_batch(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        batch = super().observation_batch(obs)
        offset = obs[IN_HAND_KEY] if IN_HAND_KEY in obs else self.in_hand_now()
        batch[IN_HAND_KEY] = torch.as_tensor(np.asarray(offset, np.float32)).reshape(1, 3)
        if self.model_cfg.oracle_fit:
            poses = obs[FIT_KEY] if FIT_KEY in obs else self.object_poses_now()
            batch[FIT_KEY] = torch.as_tensor(np.asarray(poses, np.float32)).reshape(1, 2, 7)
        return batch

    def fork(self) -> OraclePolicy:
        twin = super().fork()
        twin._context = None
        return twin

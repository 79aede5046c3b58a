"""Normalisation as a processor that travels with the policy's weights (App. B; LeRobot's processors).

The dataset normalises actions and proprioception by per-dimension mean and std of the training
episodes (`dtlib.data.dataset.NormStats`). At deployment the policy must apply the same statistics to the
observer's raw values and undo them on its output. `Normalizer` holds them and is saved **inside** the
policy's checkpoint folder (`processor.safetensors` with the tensors, `processor.json` with the keys and the
episode counts), so a policy is loaded in one call and can never be paired with stale statistics
(lerobot #1095 and #3645 are the failure modes this avoids: silently wrong or "mean is infinity").
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from dtlib.core.io import write_atomic, write_json_atomic
from dtlib.data.dataset import NORM_KEYS, PROPRIO_KEYS, NormStats

TENSORS = "processor.safetensors"
META = "processor.json"


class Normalizer:
    """Normalise observations and unnormalise actions with one `NormStats`."""

    def __init__(self, stats: NormStats):
        if not isinstance(stats, NormStats):
            raise ValueError(f"stats must be a NormStats, got {type(stats).__name__}")
        self.stats = stats

    def observation(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """A copy of `obs` with the proprioception normalised (images and other keys as they are)."""
        out = dict(obs)
        for key in PROPRIO_KEYS:
            if key in out:
                x = out[key]
                out[key] = self.stats.normalize(key, x if isinstance(x, torch.Tensor) else np.asarray(x, np.float32))
        return out

    def action(self, action: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Map the model's normalised action(s) (…, 7) back to metres, radians and the gripper opening."""
        return self.stats.unnormalize("action", action)

    def normalize_action(self, action: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Dataset units → the model's normalised actions (for tests and offline comparisons)."""
        return self.stats.normalize("action", action)

    def save(self, folder: str | Path) -> Path:
        """Write `processor.safetensors` and `processor.json` into `folder` (atomically, each)."""
        folder = Path(folder)
        tensors = {f"{kind}/{k}": np.ascontiguousarray(getattr(self.stats, kind)[k], np.float32)
                   for kind in ("mean", "std") for k in NORM_KEYS}
        write_atomic(folder / TENSORS, lambda tmp: save_file(tensors, str(tmp)))
        write_json_atomic(folder / META, {"kind": "normalizer", "keys": list(NORM_KEYS),
                                          "episodes": self.stats.episodes, "steps": self.stats.steps})
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> Normalizer:
        """Read a processor written by `save`; a missing or malformed file is named in the ValueError."""
        folder = Path(folder)
        for name in (TENSORS, META):
            if not (folder / name).is_file():
                raise ValueError(f"policy folder {folder} has no {name}: it was not written by Policy.save")
        try:
            meta = json.loads((folder / META).read_text())
            tensors = load_file(str(folder / TENSORS))
        except (OSError, ValueError) as err:
            raise ValueError(f"processor in {folder} cannot be read: {err}") from err
        data = {"episodes": meta.get("episodes"), "steps": meta.get("steps"),
                "mean": {k: tensors.get(f"mean/{k}") for k in NORM_KEYS},
                "std": {k: tensors.get(f"std/{k}") for k in NORM_KEYS}}
        return cls(NormStats.from_json(data, where=f"processor in {folder}"))

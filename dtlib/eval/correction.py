"""Correction gain: does a policy's first action undo the offset its label undoes? (issue 15, item 8; TRAINING §14)

The learned rows fail the same way in closed loop (docs/TRAINING.md §9): they arrive a few millimetres off the fit's
axis and then descend without correcting sideways. This probe asks the question offline, in seconds, on held-out
episodes: at the steps of the approach (the held object `low`–`high` above the fixture's face, insertion tasks only),
how much of the first action's lateral label does the policy's first action reproduce?

``gain = Σ â·a / Σ a·a`` over the lateral components (base x, y) of the chunk's first action — â the policy's, a
the label — with the median residual ``|â − a|`` and the median ``|a|`` in mm. On episodes collected with DART
(`dtlib.sim.dart`) the arm is off the expert's plan by δ at those steps and the label takes it back (a ≈ plan step −
δ), so the gain says how much of an offset one query corrects: near 1 the policy servos, near 0 it ignores where
the fit is. On exact demonstrations the labels are the plan's small steps and the gain is a weaker test.

The observations go through the deployment path (`TDAPolicy.observation_batch`); the privileged fields are passed
along so that the oracle rows read them as in training. Bad input raises a ValueError naming the argument.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from dtlib.core.config import Preset
from dtlib.data.dataset import to_action_targets
from dtlib.data.episode import open_episode
from dtlib.eval.offline import ALL, OBS_KEYS, _setup, observation_batch, predict_chunks
from dtlib.eval.trace import INSERTIONS, held_in_fixture
from dtlib.models.batch import CLOCK_KEY

PRIVILEGED = ("privileged/in_hand_offset", "privileged/object_pose")  # read by the oracle rows
GAIN_COLUMNS = ("model", "task", "gain", "residual_mm", "label_mm", "n_episodes", "n_samples")


def gain_stats(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    """Least-squares gain of `pred` on `label` (N, 2; m) and the medians of |pred − label| and |label| (mm)."""
    pred, label = np.asarray(pred, np.float64), np.asarray(label, np.float64)
    if pred.shape != label.shape or pred.ndim != 2 or pred.shape[1] != 2:
        raise ValueError(f"pred and label must both be (N, 2), got {pred.shape} and {label.shape}")
    if not len(label):
        return {"gain": float("nan"), "residual_mm": float("nan"), "label_mm": float("nan")}
    power = float((label * label).sum())
    return {"gain": float((pred * label).sum() / power) if power > 0 else float("nan"),
            "residual_mm": 1e3 * float(np.median(np.linalg.norm(pred - label, axis=1))),
            "label_mm": 1e3 * float(np.median(np.linalg.norm(label, axis=1)))}


def correction_gain(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                    low: float = 0.005, high: float = 0.040, batch_size: int = 32,
                    val_fraction: float | None = None) -> pd.DataFrame:
    """Per insertion task (and ``all``), `gain_stats` of `policy`'s first lateral action against the label's at the
    held-out approach steps of `files` (the trainer's split): columns `GAIN_COLUMNS` (module docstring)."""
    if not (0 <= low < high):
        raise ValueError(f"low and high must satisfy 0 <= low < high (m above the fixture's face), got {low}, {high}")
    _, split = _setup(policy, files, preset, 1, batch_size, val_fraction)
    preds: dict[str, list[np.ndarray]] = {}
    labels: dict[str, list[np.ndarray]] = {}
    episodes: dict[str, set[str]] = {}
    for info in split["val"]:
        if info.task not in INSERTIONS:
            continue
        with open_episode(info.path) as ep:
            data = {k: ep.read(k) for k in (*OBS_KEYS, "action", *PRIVILEGED)}
        z = held_in_fixture(data["privileged/object_pose"])[:, 2]
        steps = np.flatnonzero((z >= low) & (z <= high))
        if not len(steps):
            continue
        label = to_action_targets(data["action"], data["obs/ee_pose"], policy.model_cfg.action_targets)
        obs = [{**{k: data[k][t] for k in (*OBS_KEYS, *PRIVILEGED)}, "instruction": info.instruction,
                CLOCK_KEY: int(t)} for t in steps]
        for i in range(0, len(obs), batch_size):
            chunk = predict_chunks(policy, observation_batch(policy, obs[i:i + batch_size]))
            for key in (info.task, ALL):
                preds.setdefault(key, []).append(chunk[:, 0, :2])
                labels.setdefault(key, []).append(label[steps[i:i + batch_size], :2])
                episodes.setdefault(key, set()).add(str(info.path))
    keys = sorted(k for k in preds if k != ALL) + ([ALL] if ALL in preds else [])
    rows = [{"model": policy.name, "task": k, **gain_stats(np.concatenate(preds[k]), np.concatenate(labels[k])),
             "n_episodes": len(episodes[k]), "n_samples": int(sum(len(p) for p in preds[k]))} for k in keys]
    return pd.DataFrame(rows, columns=list(GAIN_COLUMNS))

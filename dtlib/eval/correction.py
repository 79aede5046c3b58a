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

`fit_readout` asks the same steps what the fit head of a policy trained with `ModelConfig.fit_aux_weight`
(docs/TRAINING.md §38) reads of the fit's lateral offset from the deployment observations: the median error in mm
beside the error of reading 0, and the R² of each axis (scikit-learn).

The observations go through the deployment path (`TDAPolicy.observation_batch`); the privileged fields are passed
along so that the oracle rows read them as in training. Bad input raises a ValueError naming the argument.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pandas as pd
import torch

from dtlib.core.config import Preset
from dtlib.data.dataset import to_action_targets
from dtlib.data.episode import open_episode
from dtlib.eval.offline import ALL, OBS_KEYS, _setup, observation_batch, predict_chunks
from dtlib.eval.trace import INSERTIONS, held_in_fixture
from dtlib.models.batch import CLOCK_KEY, FIT_SCALE

PRIVILEGED = ("privileged/in_hand_offset", "privileged/object_pose")  # read by the oracle rows
GAIN_COLUMNS = ("model", "task", "gain", "residual_mm", "label_mm", "n_episodes", "n_samples")
READOUT_COLUMNS = ("model", "task", "error_mm", "offset_mm", "r2_x", "r2_y", "n_episodes", "n_samples")
FINE_LIMIT = 0.95  # |tanh| below which `offset_from_features` inverts the fine channel (tanh(300 · 6.1 mm) = 0.95)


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


def _approach_batches(policy: Any, files, preset, low: float, high: float, batch_size: int,
                      val_fraction: float | None) -> Iterator[tuple[str, str, dict, np.ndarray, dict]]:
    """(task, path, the episode's arrays, steps, deployment batch) for every `batch_size` approach steps (the held
    object `low`–`high` m above the fixture's face) of the held-out insertion episodes of `files`."""
    if not (0 <= low < high):
        raise ValueError(f"low and high must satisfy 0 <= low < high (m above the fixture's face), got {low}, {high}")
    _, split = _setup(policy, files, preset, 1, batch_size, val_fraction)
    for info in split["val"]:
        if info.task not in INSERTIONS:
            continue
        with open_episode(info.path) as ep:
            data = {k: ep.read(k) for k in (*OBS_KEYS, "action", *PRIVILEGED)}
        z = held_in_fixture(data["privileged/object_pose"])[:, 2]
        steps = np.flatnonzero((z >= low) & (z <= high))
        for i in range(0, len(steps), batch_size):
            now = steps[i:i + batch_size]
            obs = [{**{k: data[k][t] for k in (*OBS_KEYS, *PRIVILEGED)}, "instruction": info.instruction,
                    CLOCK_KEY: int(t)} for t in now]
            yield info.task, str(info.path), data, now, observation_batch(policy, obs)


def _per_task(stats, items: Iterator[tuple[str, str, np.ndarray, np.ndarray]], name: str, columns) -> pd.DataFrame:
    """One row per task (sorted) and ``all`` of `stats` over the (task, path, prediction, label) `items`, the
    predictions and labels of each task concatenated."""
    preds: dict[str, list[np.ndarray]] = {}
    labels: dict[str, list[np.ndarray]] = {}
    episodes: dict[str, set[str]] = {}
    for task, path, pred, label in items:
        for key in (task, ALL):
            preds.setdefault(key, []).append(pred)
            labels.setdefault(key, []).append(label)
            episodes.setdefault(key, set()).add(path)
    keys = sorted(k for k in preds if k != ALL) + ([ALL] if ALL in preds else [])
    rows = [{"model": name, "task": k, **stats(np.concatenate(preds[k]), np.concatenate(labels[k])),
             "n_episodes": len(episodes[k]), "n_samples": int(sum(len(p) for p in preds[k]))} for k in keys]
    return pd.DataFrame(rows, columns=list(columns))


def correction_gain(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                    low: float = 0.005, high: float = 0.040, batch_size: int = 32,
                    val_fraction: float | None = None) -> pd.DataFrame:
    """Per insertion task (and ``all``), `gain_stats` of `policy`'s first lateral action against the label's at the
    held-out approach steps of `files` (the trainer's split): columns `GAIN_COLUMNS` (module docstring)."""
    items = ((task, path, predict_chunks(policy, batch)[:, 0, :2],
              to_action_targets(data["action"][steps], data["obs/ee_pose"][steps],
                                policy.model_cfg.action_targets)[:, :2])
             for task, path, data, steps, batch in _approach_batches(policy, files, preset, low, high, batch_size,
                                                                     val_fraction))
    return _per_task(gain_stats, items, policy.name, GAIN_COLUMNS)


def offset_from_features(features: np.ndarray) -> np.ndarray:
    """(N, 3) m: the fit offset that `fit_offset`'s (N, 6) features encode: the fine channel's inverse tanh where it
    is below `FINE_LIMIT` in magnitude (within about ±6 mm), the coarse channel elsewhere."""
    f = np.asarray(features, np.float64)
    if f.ndim != 2 or f.shape[1] != 6:
        raise ValueError(f"features must be (N, 6) (dtlib.models.batch.fit_offset), got {f.shape}")
    coarse, fine = f[:, :3] / FIT_SCALE[0], f[:, 3:]
    inside = np.abs(fine) < FINE_LIMIT
    return np.where(inside, np.arctanh(np.clip(fine, -FINE_LIMIT, FINE_LIMIT)) / FIT_SCALE[1], coarse)


def readout_stats(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    """Medians of the lateral |pred − label| and |label| (mm) and the R² of each lateral axis (scikit-learn) of
    predicted fit offsets `pred` against the true ones `label` (N, 2; m)."""
    from sklearn.metrics import r2_score

    pred, label = np.asarray(pred, np.float64), np.asarray(label, np.float64)
    if pred.shape != label.shape or pred.ndim != 2 or pred.shape[1] != 2:
        raise ValueError(f"pred and label must both be (N, 2), got {pred.shape} and {label.shape}")
    if len(label) < 2:
        return dict.fromkeys(READOUT_COLUMNS[2:6], float("nan"))
    return {"error_mm": 1e3 * float(np.median(np.linalg.norm(pred - label, axis=1))),
            "offset_mm": 1e3 * float(np.median(np.linalg.norm(label, axis=1))),
            "r2_x": float(r2_score(label[:, 0], pred[:, 0])), "r2_y": float(r2_score(label[:, 1], pred[:, 1]))}


@torch.no_grad()
def fit_readout(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                low: float = 0.005, high: float = 0.040, batch_size: int = 32,
                val_fraction: float | None = None) -> pd.DataFrame:
    """How well the fit head of a policy trained with `ModelConfig.fit_aux_weight` (docs/TRAINING.md §38) reads the
    fit's lateral offset (fixture − held object, base x, y) from the deployment observations at the held-out approach
    steps of `files`, per insertion task and ``all``: columns `READOUT_COLUMNS` (`readout_stats`; ``offset_mm`` is
    the error of reading 0). ValueError when the policy has no fit head."""
    model = policy.model.policy
    if getattr(model, "fit_head", None) is None:
        raise ValueError(f"policy {policy.name!r} has no fit head: train it with ModelConfig.fit_aux_weight > 0")
    model.eval()

    def items():
        for task, path, data, steps, batch in _approach_batches(policy, files, preset, low, high, batch_size,
                                                                val_fraction):
            features = model.fit_prediction(model.encode(batch, with_actions=False)).float().cpu().numpy()
            poses = data["privileged/object_pose"][steps]
            yield task, path, offset_from_features(features)[:, :2], poses[:, 1, :2] - poses[:, 0, :2]

    return _per_task(readout_stats, items(), policy.name, READOUT_COLUMNS)

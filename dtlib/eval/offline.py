"""Offline evaluation of the trained policies on held-out episodes (§3.2, Alg. 1, App. B "Inference"; notebook 06).

No simulator runs here: every number compares a policy's output at a stored observation with what the expert
did, or with what the frozen world model W_φ saw next.

```
 episodes (hybrid.txt) ─► split_indices (the trainer's val_fraction) ─► held-out episodes, every `stride`-th step t
     observation at t ──► TDAPolicy.observation_batch (the deployment path) ──► ThinkDreamAct in eval, no_grad:
                          act / act_tactile / hsa_only / Stage-1 checkpoints: one pass with H_null
                          dream_only / full after Stage 2: draft ─► H_dream = F_η(z_τ(t), a_draft[:N]) ─► final
     ──► chunk (H, 7) in the dataset's units ──► |chunk − expert a_t … a_{t+H−1}| (padded steps left out)
```

* `action_errors`: per task, the mean absolute error of the predicted chunk against the expert's, in the
  dataset's units converted for reading: position mm (dx dy dz), rotation deg (the rotation vector's
  components), gripper mm (target opening), each averaged over its components, the chunk's valid steps and
  the sampled observations. A row ``task="all"`` pools every task.
* ``near_mm``: both error tables can score only the fit phase — the actions at the steps where the held object is
  within `near_mm` of where the episode leaves it and the gripper has not been commanded open (`near_fit_steps`:
  the privileged object poses, held − fixture, against their last step). Over all steps the tables are dominated
  by the transport's large moves and by the release and lift, which the expert times by the clock (a time table
  replays them; a policy sees no clock), so the phase the closed loop fails in needs its own rows.
* ``blind_touch``: `action_errors` with every observation's tactile images replaced by the episode's first frame
  (the gels before contact): how much the policy's chunk rests on what touch shows. A policy that reads nothing
  from touch scores the same either way.
* `mean_trajectory_errors`: the reference a policy must beat. It ignores the observation: at step t of a held-out
  episode of T steps it predicts, per chunk position j, the mean over the task's TRAINING episodes (length T')
  of their action at ``⌊t / T · T' + ½⌋ + j`` (the same normalised time; episodes past their end are left out
  of the mean, and where every one is, the mean of their last actions is used). Scored exactly like a policy.
* `dream_errors`: for the dreaming variants after Stage 2, ‖H_dream − W_φ(I_τ(t+N))‖ — the dream against the
  frozen world model's latent of the real future tactile frame (mean patch token per sensor, both sensors, as
  L_W compares them) — beside the copy baseline ‖z_τ(t) − z_τ(t+N)‖ ("nothing changes"), per task, on the
  steps whose t+N lies inside the episode. L2 norms, mean squared errors per dimension (L_W's scale), and the
  fraction of steps where the dream is closer than the copy.
* `dream_trace`: the dream, actual-future and copy latents at every step of one episode (figure "dream vs
  actual tactile latents"); `tactile_bank` + `nearest_frames`: the real training frame whose latent is nearest
  to a given latent — a RETRIEVAL, never a rendered prediction (there is no decoder).
* `hsa_similarity`: `dtlib.train.hsa_alignment`'s tactile → image-token similarity maps and hit rates for a
  policy's encoder, with the proprioception normalised and the instructions embedded as the policy sees them.
* `loss_curves`: the rows of every run's ``stage*/log.csv`` (`dtlib.train.policy`) in one table.

Bad input raises a ValueError naming the argument.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from dtlib.core.config import Preset, get_preset
from dtlib.data.dataset import resolve_files, split_indices, to_action_targets
from dtlib.data.episode import open_episode
from dtlib.data.phase import FIT_FIELD, check_near_mm, fit_phase
from dtlib.models.batch import CLOCK_KEY, concat_batches

# error columns: (action dimensions, factor from the dataset's units m / rad / m)
UNITS: dict[str, tuple[slice, float]] = {"pos_mm": (slice(0, 3), 1000.0), "rot_deg": (slice(3, 6), 180.0 / math.pi),
                                         "grip_mm": (slice(6, 7), 1000.0)}
ERROR_COLUMNS = ("model", "task", *UNITS, "n_episodes", "n_samples", "phase")
PHASE_ALL = "all steps"  # the `phase` of a table over every sampled step (`near_mm` = None)
DREAM_COLUMNS = ("model", "task", "dream_l2", "copy_l2", "dream_mse", "copy_mse", "dream_better_fraction",
                 "n_episodes", "n_samples")
BASELINE = "mean trajectory"
CLOCKS = {"normalised": BASELINE, "absolute": "mean trajectory (absolute t)"}  # baseline clock → model name
ALL = "all"
OBS_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/joint_pos", "obs/ee_pose", "obs/gripper")
TACTILE_KEY = "obs/tactile_rgb"  # the observation `blind_touch` replaces


# ---------------------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class EpisodeInfo:
    """What the split and the scoring need of one episode file (read once)."""

    path: Path  # the episode file
    task: str  # its task
    seed: int  # its seed (the split ranks episodes by it)
    steps: int  # control steps T
    instruction: str  # the language instruction
    preset: str  # the preset it was generated for


def episode_list(files: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """The episode files of `files` (a folder, a manifest ``.txt``, one ``.h5`` or a list), sorted like the trainer's
    `dtlib.data.clips.episode_files`, so that the split is the trainer's; ValueError naming `files` otherwise."""
    if isinstance(files, (str, os.PathLike)) and not Path(files).exists():
        raise ValueError(f"files must be a folder of episodes, a manifest .txt, an .h5 file or a list of them; "
                         f"{files} does not exist")
    try:
        out = sorted(Path(f) for f in resolve_files(files))
    except (TypeError, ValueError) as err:
        raise ValueError(f"files must be a folder of episodes, a manifest .txt, an .h5 file or a list of them: {err}") \
            from err
    missing = [f for f in out if not f.is_file()]
    if missing:
        raise ValueError(f"files lists {len(missing)} missing episode file(s), first {missing[0]}")
    return out


def episode_infos(files: str | os.PathLike | Sequence[str | os.PathLike]) -> list[EpisodeInfo]:
    """`EpisodeInfo` of every file of `files` (`episode_list`)."""
    out = []
    for path in episode_list(files):
        with open_episode(path) as ep:
            a = ep.attrs
            out.append(EpisodeInfo(path, str(a["task"]), int(a["seed"]), int(ep.steps), str(a["instruction"]),
                                   str(a.get("preset"))))
    return out


def held_out_split(infos: Sequence[EpisodeInfo], val_fraction: float) -> dict[str, list[EpisodeInfo]]:
    """{"train": …, "val": …}: `dtlib.data.dataset.split_indices` over these episodes (per task, by seed hash)."""
    if not isinstance(val_fraction, (int, float)) or not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
    parts = split_indices([i.task for i in infos], [i.seed for i in infos], float(val_fraction))
    return {k: [infos[j] for j in v] for k, v in parts.items()}


def trainer_val_fraction(policy: Any, val_fraction: float | None = None) -> float:
    """`val_fraction` when given, else the one the policy's trainer used (``policy.json``'s recipe), else the
    trainer's default (`dtlib.train.policy.TrainerOptions`)."""
    from dtlib.train.policy import TrainerOptions

    if val_fraction is not None:
        return float(val_fraction)
    recipe = (getattr(policy, "provenance", None) or {}).get("recipe") or {}
    return float(recipe.get("trainer.val_fraction", TrainerOptions().val_fraction))


def _preset(preset: Preset | str) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if isinstance(preset, str):
        return get_preset(preset)
    raise ValueError(f"preset must be a Preset or one of the preset names, got {preset!r}")


def _check_int(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer ≥ {low}, got {value!r}")
    return int(value)


def _check_dreams(policy: Any) -> None:
    if not getattr(policy, "dreams", False):
        raise ValueError(f"policy must dream (dream_only or full after Stage 2), got "
                         f"{getattr(policy, 'name', type(policy).__name__)!r} stage {getattr(policy, 'stage', None)}")


def _check_policy(policy: Any, preset: Preset, infos: Sequence[EpisodeInfo]) -> None:
    """The policy must be a trained TDAPolicy of `preset`, evaluated on episodes of that preset (and, when the
    policy says which data it saw, on the same files: otherwise its held-out split is not held out)."""
    from dtlib.train.policy import data_digest

    for attr in ("model", "normalizer", "observation_batch", "dreams"):
        if not hasattr(policy, attr):
            raise ValueError(f"policy must be a trained TDAPolicy (dtlib.policies.tda), got {type(policy).__name__}")
    if policy.normalizer is None:
        raise ValueError(f"policy {policy.name!r} has no Normalizer: load a trained checkpoint (load_policy)")
    have = getattr(policy.config, "preset", None)
    if have != preset.name:
        raise ValueError(f"preset {preset.name!r} is not the policy's: {policy.name!r} was built for {have!r}")
    bad = [i for i in infos if i.preset != preset.name]
    if bad:
        raise ValueError(f"files holds episodes of preset {bad[0].preset!r} (first: {bad[0].path}), not "
                         f"{preset.name!r}")
    digest = (getattr(policy, "provenance", None) or {}).get("data_digest")
    if digest is not None and digest != data_digest([i.path for i in infos]):
        raise ValueError(f"files are not the episodes policy {policy.name!r} was trained on (data digest differs): "
                         "its held-out episodes are only held out within the files it was trained with")


# ---------------------------------------------------------------------------------------------- model passes
def observation_batch(policy: Any, observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stored observations (one dict per step, raw like the observer's) → one batch, each row exactly as
    `TDAPolicy.observation_batch` builds it for deployment (proprioception normalised)."""
    return concat_batches([policy.observation_batch(o) for o in observations])


@torch.no_grad()
def predict_chunks(policy: Any, batch: Mapping[str, Any]) -> np.ndarray:
    """The action chunks (B, H, 7) in dataset units: eval mode, no gradient, CVAE latent 0, Think–Dream–Act for the
    variants that dream (`policy.dreams`), one pass with H_null otherwise — `predict_chunk` for B observations."""
    policy.model.eval()
    chunk = policy.model.act(batch, dream=policy.dreams)
    return np.asarray(policy.normalizer.action(chunk.double().cpu().numpy()), np.float64)


@torch.no_grad()
def think_dream_act(policy: Any, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """One inference pass with its intermediates (Alg. 1): ``z`` = z_τ(t) (B, S·D), ``draft`` (normalised),
    ``dream`` = H_dream (B, S·D), ``final`` (normalised) — the pass `ThinkDreamAct.act` makes."""
    if not getattr(policy, "touch", False):
        raise ValueError(f"policy {getattr(policy, 'name', policy)!r} has no tactile streams: nothing to dream about")
    model = policy.model
    model.eval()
    enc = model.policy.encode(batch, with_actions=False)
    draft = model.policy.decode(enc.memory, model.policy.null(enc.memory.shape[0]))
    dream = model.forecaster(enc.z_tau, draft)
    final = model.policy.decode(enc.memory, dream)
    return {"z": enc.z_tau, "draft": draft, "dream": dream, "final": final}


@torch.no_grad()
def tactile_latents(policy: Any, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """W_φ latents z_τ (B, S·D) of tactile frames (B, S, h, w, 3) uint8: mean patch token per sensor, concatenated
    (what L_W compares and F_η reads)."""
    x = torch.as_tensor(np.ascontiguousarray(frames) if isinstance(frames, np.ndarray) else frames)
    device = next(policy.model.parameters()).device
    return policy.model.policy.future_latent({"future/tactile_rgb": x.to(device)}).float()


# ---------------------------------------------------------------------------------------------- held-out samples
def sampled_steps(steps: int, stride: int) -> np.ndarray:
    """The evaluated control steps 0, stride, 2·stride, … < `steps`."""
    return np.arange(0, int(steps), _check_int("stride", stride), dtype=np.int64)


def chunk_target(actions: np.ndarray, t: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(a_t … a_{t+H−1} (H, 7), valid (H,)): the expert's chunk at t, zero and invalid past the episode's end."""
    out = np.zeros((chunk, actions.shape[1]), np.float64)
    end = min(t + chunk, len(actions))
    out[: end - t] = actions[t:end]
    valid = np.zeros(chunk, bool)
    valid[: end - t] = True
    return out, valid


def _episode_samples(info: EpisodeInfo, steps: np.ndarray, action_targets: str = "delta",
                     blind_touch: bool = False) -> dict[str, Any]:
    """The observations at `steps` (with `blind_touch`, each with the episode's first tactile frame) and the
    episode's actions as the policy's targets (`to_action_targets`: the error of an absolute target is that of the
    Δ-pose it stands for, measured from the same pose)."""
    with open_episode(info.path) as ep:
        data = {k: ep.read(k) for k in (*OBS_KEYS, "action")}
    obs = [{**{k: data[k][t] for k in OBS_KEYS}, **({TACTILE_KEY: data[TACTILE_KEY][0]} if blind_touch else {}),
            "instruction": info.instruction, CLOCK_KEY: int(t)} for t in steps]
    action = to_action_targets(data["action"], data["obs/ee_pose"], action_targets)
    return {"obs": obs, "action": np.asarray(action, np.float64), "tactile": data[TACTILE_KEY]}


class _Errors:
    """Sums of absolute errors per task and unit group (the rows of an error table)."""

    def __init__(self) -> None:
        self.sums: dict[str, dict[str, float]] = {}
        self.counts: dict[str, dict[str, int]] = {}
        self.samples: dict[str, int] = {}
        self.episodes: dict[str, set] = {}

    def add(self, task: str, episode: Path, pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> None:
        err = np.abs(np.asarray(pred, np.float64) - target)[valid]
        for key in (task, ALL):
            s, c = self.sums.setdefault(key, dict.fromkeys(UNITS, 0.0)), self.counts.setdefault(key, dict.fromkeys(
                UNITS, 0))
            for col, (dims, factor) in UNITS.items():
                s[col] += float(err[:, dims].sum()) * factor
                c[col] += err[:, dims].size
            self.samples[key] = self.samples.get(key, 0) + 1
            self.episodes.setdefault(key, set()).add(str(episode))

    def table(self, model: str, phase: str = PHASE_ALL) -> pd.DataFrame:
        keys = sorted(k for k in self.sums if k != ALL) + ([ALL] if ALL in self.sums else [])
        rows = [{"model": model, "task": k, **{c: self.sums[k][c] / max(self.counts[k][c], 1) for c in UNITS},
                 "n_episodes": len(self.episodes[k]), "n_samples": self.samples[k], "phase": phase} for k in keys]
        return pd.DataFrame(rows, columns=list(ERROR_COLUMNS))


def _batches(policy: Any, vals: Sequence[EpisodeInfo], stride: int, batch_size: int, near_mm: float | None = None,
             blind_touch: bool = False):
    """(info, steps, episode data, batch of steps, phase mask) over the held-out episodes, `batch_size` observations
    at a time (with `near_mm`, only the sampled steps of the fit phase, `near_fit_steps`; else the mask is None)."""
    for info in vals:
        mask = _phase_mask(info, near_mm)
        steps = _keep(sampled_steps(info.steps, stride), mask)
        if not len(steps):
            continue
        data = _episode_samples(info, steps, policy.model_cfg.action_targets, blind_touch)
        for i in range(0, len(steps), batch_size):
            yield info, steps[i:i + batch_size], data, observation_batch(policy, data["obs"][i:i + batch_size]), mask


def _setup(policy: Any, files, preset, stride, batch_size, val_fraction):
    preset = _preset(preset)
    _check_int("stride", stride)
    _check_int("batch_size", batch_size)
    infos = episode_infos(files)
    _check_policy(policy, preset, infos)
    split = held_out_split(infos, trainer_val_fraction(policy, val_fraction))
    if not split["val"]:
        raise ValueError(f"files hold no held-out episode at val_fraction {trainer_val_fraction(policy, val_fraction)} "
                         "(a task needs at least 2 episodes)")
    return preset, split


def near_fit_steps(path: str | os.PathLike, near_mm: float) -> np.ndarray:
    """(T,) bool: the fit phase of an episode (`dtlib.data.phase.fit_phase`): the steps where the held object lies
    within `near_mm` of its place at the episode's last step, relative to the fixture, before the expert commands the
    gripper open (the approach and the insertion; the release and the lift after it are left out)."""
    check_near_mm(near_mm)
    with open_episode(path) as ep:
        return fit_phase(ep.read(FIT_FIELD), ep.read("action")[:, 6], near_mm)


def _phase(near_mm: float | None) -> str:
    return PHASE_ALL if near_mm is None else f"within {near_mm:g} mm of the fit, before the release"


def _phase_mask(info: EpisodeInfo, near_mm: float | None) -> np.ndarray | None:
    return None if near_mm is None else near_fit_steps(info.path, near_mm)


def _keep(steps: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    return steps if mask is None else steps[mask[steps]]


def _in_phase(valid: np.ndarray, t: int, mask: np.ndarray | None) -> np.ndarray:
    """`valid` (H,) of the chunk at t, less the entries t + j outside the phase (`mask`)."""
    if mask is None:
        return valid
    j = np.arange(len(valid))
    return valid & mask[np.minimum(t + j, len(mask) - 1)]  # entries past the episode's end are already invalid


def action_errors(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                  stride: int = 4, batch_size: int = 32, val_fraction: float | None = None,
                  near_mm: float | None = None, blind_touch: bool = False) -> pd.DataFrame:
    """Per task (and ``all``), the mean absolute error of `policy`'s action chunk against the expert's on the held-out
    episodes of `files` (the trainer's split: `val_fraction`, default the policy's recipe), every `stride`-th step
    (with `near_mm`, only those of them near the fit, `near_fit_steps`): columns `ERROR_COLUMNS` (position mm,
    rotation deg, gripper mm, the phase; module docstring). With `blind_touch`, every observation's touch is the
    episode's first tactile frame (the model column then says so)."""
    preset, split = _setup(policy, files, preset, stride, batch_size, val_fraction)
    chunk = policy.model_cfg.chunk
    errors = _Errors()
    for info, steps, data, batch, mask in _batches(policy, split["val"], stride, batch_size, near_mm, blind_touch):
        pred = predict_chunks(policy, batch)
        for t, p in zip(steps, pred, strict=True):
            target, valid = chunk_target(data["action"], int(t), chunk)
            errors.add(info.task, info.path, p, target, _in_phase(valid, int(t), mask))
    return errors.table(policy.name + (" (touch at frame 0)" if blind_touch else ""), _phase(near_mm))


def mean_trajectory_chunk(train_actions: Sequence[np.ndarray], u: float | None, chunk: int, *,
                          step: int | None = None) -> np.ndarray:
    """The mean-trajectory baseline's chunk (H, 7) from the training episodes' action arrays (T', 7) of one task
    (module docstring): at normalised time `u` = t / T ∈ [0, 1], or, with ``u=None``, at the absolute control step
    `step` (the causal clock)."""
    if not train_actions:
        raise ValueError("train_actions must hold at least one training episode's actions")
    if u is None:
        _check_int("step", step, low=0)
    elif step is not None:
        raise ValueError(f"give u (normalised time) or step (absolute), not both: u={u!r}, step={step!r}")
    elif not 0.0 <= u <= 1.0:
        raise ValueError(f"u must be a normalised time in [0, 1], got {u!r}")
    total = np.zeros((chunk, train_actions[0].shape[1]), np.float64)
    count = np.zeros(chunk, np.int64)
    last = np.zeros(train_actions[0].shape[1], np.float64)
    for a in train_actions:
        a = np.asarray(a, np.float64)
        start = min(int(math.floor(u * len(a) + 0.5)) if u is not None else int(step), len(a) - 1)  # ½ up
        target, valid = chunk_target(a, start, chunk)
        total[valid] += target[valid]
        count += valid
        last += a[-1]
    out = np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], last / len(train_actions))
    return out


def mean_trajectory_errors(files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                           chunk: int | None = None, stride: int = 4, val_fraction: float = 0.1,
                           clock: str = "normalised", near_mm: float | None = None) -> pd.DataFrame:
    """The predict-the-mean-trajectory baseline scored like `action_errors` on the same held-out steps (`chunk`:
    default the preset's; `val_fraction`: the trainer's split, `TrainerOptions.val_fraction` by default).

    `clock`: ``"normalised"`` aligns episodes at t / T, which reads the held-out episode's length T — when it ends,
    i.e. when its insertion finished: an oracle on timing no policy has (model ``"mean trajectory"``);
    ``"absolute"`` aligns them at step t, what a policy that ignored its inputs could do (model
    ``"mean trajectory (absolute t)"``). `near_mm`: only the steps near the fit, as in `action_errors`."""
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {tuple(CLOCKS)}, got {clock!r}")
    preset = _preset(preset)
    chunk = _check_int("chunk", chunk if chunk is not None else preset.model.chunk)
    _check_int("stride", stride)
    infos = episode_infos(files)
    bad = [i for i in infos if i.preset != preset.name]
    if bad:
        raise ValueError(f"files holds episodes of preset {bad[0].preset!r} (first: {bad[0].path}), not "
                         f"{preset.name!r}")
    split = held_out_split(infos, val_fraction)
    train: dict[str, list[np.ndarray]] = {}
    for info in split["train"]:
        with open_episode(info.path) as ep:
            train.setdefault(info.task, []).append(np.asarray(ep.read("action"), np.float64))
    errors = _Errors()
    for info in split["val"]:
        if info.task not in train:
            raise ValueError(f"files hold no training episode of task {info.task!r} for the baseline")
        with open_episode(info.path) as ep:
            actions = np.asarray(ep.read("action"), np.float64)
        mask = _phase_mask(info, near_mm)
        for t in _keep(sampled_steps(info.steps, stride), mask):
            target, valid = chunk_target(actions, int(t), chunk)
            valid = _in_phase(valid, int(t), mask)
            pred = (mean_trajectory_chunk(train[info.task], t / info.steps, chunk) if clock == "normalised" else
                    mean_trajectory_chunk(train[info.task], None, chunk, step=int(t)))
            errors.add(info.task, info.path, pred, target, valid)
    return errors.table(CLOCKS[clock], _phase(near_mm))


def dream_errors(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str, *,
                 stride: int = 4, batch_size: int = 32, val_fraction: float | None = None) -> pd.DataFrame:
    """Per task (and ``all``), the dream H_dream against the frozen W_φ latent of the real tactile frame N steps
    later, beside the copy baseline z_τ(t), on the held-out steps with t+N inside the episode: `DREAM_COLUMNS`."""
    _check_dreams(policy)
    preset, split = _setup(policy, files, preset, stride, batch_size, val_fraction)
    n = policy.model_cfg.dream_horizon
    acc: dict[str, dict[str, list]] = {}
    for info, steps, data, batch, _ in _batches(policy, split["val"], stride, batch_size):
        keep = steps + n <= info.steps - 1
        if not keep.any():
            continue
        out = think_dream_act(policy, batch)
        actual = tactile_latents(policy, data["tactile"][steps[keep] + n])
        k = torch.as_tensor(keep)
        dream, copy = out["dream"][k].float(), out["z"][k].float()
        for key in (info.task, ALL):
            a = acc.setdefault(key, {"dream": [], "copy": [], "episodes": set()})
            a["dream"].append((dream - actual).cpu().numpy())
            a["copy"].append((copy - actual).cpu().numpy())
            a["episodes"].add(str(info.path))
    keys = sorted(k for k in acc if k != ALL) + ([ALL] if ALL in acc else [])
    rows = []
    for key in keys:
        d, c = np.concatenate(acc[key]["dream"]).astype(np.float64), np.concatenate(acc[key]["copy"]).astype(np.float64)
        dl2, cl2 = np.linalg.norm(d, axis=1), np.linalg.norm(c, axis=1)
        rows.append({"model": policy.name, "task": key, "dream_l2": dl2.mean(), "copy_l2": cl2.mean(),
                     "dream_mse": (d ** 2).mean(), "copy_mse": (c ** 2).mean(),
                     "dream_better_fraction": float((dl2 < cl2).mean()), "n_episodes": len(acc[key]["episodes"]),
                     "n_samples": len(d)})
    return pd.DataFrame(rows, columns=list(DREAM_COLUMNS))


# ---------------------------------------------------------------------------------------------- one episode
@dataclass
class DreamTrace:
    """Latents of every step t of one episode (S·D = both sensors' mean W_φ patch tokens)."""

    episode: Path  # the episode file
    task: str  # its task
    horizon: int  # N: how far ahead the dream looks
    t: np.ndarray  # (T,) the steps
    dream: np.ndarray  # (T, S·D) H_dream = F_η(z_τ(t), a_draft[:N])
    actual: np.ndarray  # (T, S·D) z_τ(min(t+N, T−1)) of the real frame
    copy: np.ndarray  # (T, S·D) z_τ(t): the "nothing changes" baseline
    future_is_pad: np.ndarray  # (T,) True where t+N > T−1 (the last frame stands in for the future)
    frames: np.ndarray  # (T, S, h, w, 3) uint8 tactile frames of the episode (for the retrieval figure)

    @property
    def valid(self) -> np.ndarray:
        return ~self.future_is_pad

    def errors(self) -> dict[str, np.ndarray]:
        """Per step, ‖dream − actual‖ and ‖copy − actual‖ (L2)."""
        return {"dream": np.linalg.norm(self.dream - self.actual, axis=1),
                "copy": np.linalg.norm(self.copy - self.actual, axis=1)}


def dream_trace(policy: Any, episode: str | os.PathLike, *, batch_size: int = 32) -> DreamTrace:
    """`DreamTrace` of one episode file: at every step the dream of `policy` (a dreaming variant after Stage 2), the
    actual future latent and the copy latent."""
    _check_dreams(policy)
    _check_int("batch_size", batch_size)
    path = Path(episode)
    if not path.is_file() or path.suffix != ".h5":
        raise ValueError(f"episode must be an episode .h5 file, got {episode}")
    info = episode_infos([path])[0]
    steps = sampled_steps(info.steps, 1)
    data = _episode_samples(info, steps)
    n = policy.model_cfg.dream_horizon
    dream, copy = [], []
    for i in range(0, len(steps), batch_size):
        out = think_dream_act(policy, observation_batch(policy, data["obs"][i:i + batch_size]))
        dream.append(out["dream"].float().cpu().numpy())
        copy.append(out["z"].float().cpu().numpy())
    future = np.minimum(steps + n, info.steps - 1)
    actual = np.concatenate([tactile_latents(policy, data["tactile"][future[i:i + batch_size]]).cpu().numpy()
                             for i in range(0, len(steps), batch_size)])
    return DreamTrace(path, info.task, n, steps, np.concatenate(dream).astype(np.float64), actual.astype(np.float64),
                      np.concatenate(copy).astype(np.float64), steps + n > info.steps - 1, data["tactile"])


def tactile_bank(policy: Any, files: str | os.PathLike | Sequence[str | os.PathLike], *, max_frames: int = 2000,
                 val_fraction: float | None = None, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(frames (K, S, h, w, 3) uint8, latents (K, S·D)): evenly spaced real tactile frames of the TRAINING episodes
    of `files` (never the held-out ones) and their W_φ latents, the bank `nearest_frames` retrieves from."""
    _check_int("max_frames", max_frames)
    _check_int("batch_size", batch_size)
    infos = episode_infos(files)
    train = held_out_split(infos, trainer_val_fraction(policy, val_fraction))["train"] or infos
    every = max(1, math.ceil(sum(i.steps for i in train) / max_frames))
    frames = []
    for info in train:
        with open_episode(info.path) as ep:
            frames.append(ep.read("obs/tactile_rgb")[::every])
    bank = np.concatenate(frames)[:max_frames]
    latents = np.concatenate([tactile_latents(policy, bank[i:i + batch_size]).cpu().numpy()
                              for i in range(0, len(bank), batch_size)])
    return bank, latents.astype(np.float64)


def nearest_index(latents: np.ndarray, bank_latents: np.ndarray) -> np.ndarray:
    """Index into `bank_latents` (K, Z) of the nearest (L2) entry to each of `latents` (Q, Z)."""
    q = np.asarray(latents, np.float64)
    b = np.asarray(bank_latents, np.float64)
    if q.ndim != 2 or b.ndim != 2 or q.shape[1] != b.shape[1] or len(b) == 0:
        raise ValueError(f"latents and bank_latents must be (Q, Z) and (K ≥ 1, Z) with the same Z, got {q.shape} and "
                         f"{b.shape}")
    d = (q ** 2).sum(1)[:, None] - 2 * q @ b.T + (b ** 2).sum(1)[None]
    return d.argmin(1)


def nearest_frames(latents: np.ndarray, bank_latents: np.ndarray, bank_frames: np.ndarray) -> np.ndarray:
    """The real bank frame whose latent is nearest (L2) to each latent (Q, Z) → (Q, …): a RETRIEVAL from the bank,
    not a rendered prediction."""
    bank_frames = np.asarray(bank_frames)
    if len(bank_frames) != len(np.asarray(bank_latents)):
        raise ValueError(f"bank_frames must hold one frame per bank latent, got {len(bank_frames)} frames and "
                         f"{len(np.asarray(bank_latents))} latents")
    return bank_frames[nearest_index(latents, bank_latents)]


def retrieval_steps(trace: DreamTrace, k: int = 6, gap: int | None = None) -> np.ndarray:
    """`k` steps of the trace (sorted) where the real tactile latent changes most over N (valid steps only), at
    least `gap` steps apart (default 2 N) while enough such steps exist."""
    _check_int("k", k)
    gap = _check_int("gap", gap if gap is not None else 2 * trace.horizon, low=0)
    change = np.linalg.norm(trace.actual - trace.copy, axis=1)
    idx = np.flatnonzero(trace.valid)
    if not len(idx):
        raise ValueError(f"trace of {trace.episode} has no step with t+N inside the episode")
    order = idx[np.argsort(-change[idx], kind="stable")]
    picked: list[int] = []
    for s in order:
        if len(picked) < k and all(abs(int(s) - p) >= gap for p in picked):
            picked.append(int(s))
    picked += [int(s) for s in order if int(s) not in picked][: k - len(picked)]
    return np.sort(np.asarray(picked, np.int64))


# ---------------------------------------------------------------------------------------------- HSA
def held_out_frames(files: str | os.PathLike | Sequence[str | os.PathLike], n: int = 64, *, val_fraction: float = 0.1,
                    seed: int = 0):
    """(`dtlib.train.hsa_alignment.ProbeFrames`, instructions): `n` steps with a visible wrist box, spread over the
    held-out episodes of `files`, and the instruction of each."""
    from dtlib.train import hsa_alignment as hp

    _check_int("n", n)
    vals = held_out_split(episode_infos(files), val_fraction)["val"]
    if not vals:
        raise ValueError(f"files hold no held-out episode at val_fraction {val_fraction}")
    per = math.ceil(n / len(vals))
    parts = [(hp.dataset_frames([v.path], per, seed), v.instruction) for v in vals]
    keys = ("tpv", "wrist", "tactile", "box_wrist", "box_tpv", "joint_pos", "gripper")
    cat = {k: np.concatenate([getattr(p, k) for p, _ in parts])[:n] for k in keys}
    instructions = [s for p, s in parts for _ in range(len(p))][:n]
    engines = " + ".join(sorted({v.path.parent.parent.name for v in vals}))
    return hp.ProbeFrames(f"held-out episodes: {len(vals)} files ({engines})", **cat), instructions


def hsa_similarity(policy: Any, frames, instructions: Sequence[str], normalizer: Any = None) -> dict[str, Any]:
    """`dtlib.train.hsa_alignment.evaluate` on `policy`'s encoder (sim_wrist / sim_tpv (F, 2, G) and the L_HSA
    terms) with the proprioception normalised by `normalizer` (default the policy's) and the instructions embedded,
    plus ``hit_wrist`` / ``hit_tpv`` and ``chance_wrist`` / ``chance_tpv``."""
    from dtlib.train import hsa_alignment as hp

    normalizer = normalizer if normalizer is not None else getattr(policy, "normalizer", None)
    if normalizer is None:
        raise ValueError("normalizer must be given for a policy without one (e.g. one at initialisation)")
    if len(instructions) != len(frames):
        raise ValueError(f"instructions must hold one string per frame ({len(frames)}), got {len(instructions)}")
    net = policy.model.policy
    feat = hp.frozen_features(net, frames)
    norm = normalizer.observation({"obs/joint_pos": frames.joint_pos, "obs/gripper": frames.gripper})
    feat.batch["obs/joint_pos"] = torch.as_tensor(np.asarray(norm["obs/joint_pos"], np.float32))
    feat.batch["obs/gripper"] = torch.as_tensor(np.asarray(norm["obs/gripper"], np.float32))
    with torch.no_grad():
        feat.batch["lang_emb"] = net.lang_embedding({"instruction": list(instructions)}).float()
    out = dict(hp.evaluate(net, feat))
    for view, mask in (("wrist", feat.wrist_mask), ("tpv", feat.tpv_mask)):
        out[f"hit_{view}"] = hp.hit_rate(out[f"sim_{view}"], mask)
        out[f"chance_{view}"] = hp.chance_rate(mask)
    return out


def hsa_table(results: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """Rows (model, view, hit_rate, chance, l_hsa) of `hsa_similarity` results keyed by model name."""
    rows = [{"model": name, "view": view, "hit_rate": r[f"hit_{view}"], "chance": r[f"chance_{view}"],
             "l_hsa": float(r[f"hsa_{view}"])} for name, r in results.items() for view in ("wrist", "tpv")]
    return pd.DataFrame(rows, columns=["model", "view", "hit_rate", "chance", "l_hsa"])


# ---------------------------------------------------------------------------------------------- training logs
def final_checkpoint(run: str | os.PathLike) -> Path:
    """The `best/` policy folder of a run folder's last stage (``stage2`` when there is one, else ``stage1``)."""
    run = Path(run)
    for stage in ("stage2", "stage1"):
        if (run / stage / "best" / "policy.json").is_file():
            return run / stage / "best"
    raise ValueError(f"run {run} has no stage2/best or stage1/best policy folder (train it with python -m dtlib train)")


def loss_curves(run_folders: Mapping[str, str | os.PathLike] | Sequence[str | os.PathLike]) -> pd.DataFrame:
    """Every row of every run's ``stage*/log.csv`` (`dtlib.train.policy.LOG_COLUMNS`) with ``run`` (the mapping's key,
    or the folder's name) and ``stage``; empty loss terms become NaN."""
    from dtlib.train.policy import LOG, LOG_COLUMNS

    if isinstance(run_folders, (str, os.PathLike)):
        raise ValueError(f"run_folders must be a list of run folders or a dict name → folder, got {run_folders!r}")
    items = list(run_folders.items()) if isinstance(run_folders, Mapping) else [(Path(f).name, f) for f in run_folders]
    if not items:
        raise ValueError("run_folders must name at least one run folder")
    frames = []
    for name, folder in items:
        logs = sorted(Path(folder).glob(f"stage[0-9]/{LOG}"))
        if not logs:
            raise ValueError(f"run_folders: {folder} has no stage*/{LOG} (not a run folder of python -m dtlib train)")
        for path in logs:
            with open(path, newline="") as fh:
                rows = list(csv.DictReader(fh))
            df = pd.DataFrame(rows, columns=list(LOG_COLUMNS))
            for col in LOG_COLUMNS:
                if col != "split":
                    df[col] = pd.to_numeric(df[col].mask(df[col] == ""))
            frames.append(df.assign(run=name, stage=int(path.parent.name[len("stage"):])))
    out = pd.concat(frames, ignore_index=True)
    out["step"] = out["step"].astype(int)
    return out[["run", "stage", *LOG_COLUMNS]]


# ---------------------------------------------------------------------------------------------- figures
def plot_loss_curves(curves: pd.DataFrame, term: str = "loss"):
    """`term` against step, one panel per stage, a line per run (training steps, rolling mean) and markers for
    the validations."""
    import matplotlib.pyplot as plt

    if term not in curves:
        raise ValueError(f"term must be a column of curves ({list(curves.columns)}), got {term!r}")
    stages = sorted(curves.stage.unique())
    fig, axes = plt.subplots(1, len(stages), figsize=(5.5 * len(stages), 3.4), squeeze=False)
    colours = {r: f"C{i}" for i, r in enumerate(dict.fromkeys(curves.run))}
    for ax, stage in zip(axes[0], stages, strict=True):
        for run, df in curves[curves.stage == stage].groupby("run", sort=False):
            tr, va = df[df.split == "train"], df[df.split == "val"]
            w = max(1, len(tr) // 50)
            ax.plot(tr.step, tr[term].rolling(w, min_periods=1).mean(), lw=1, color=colours[run], label=f"{run} train")
            ax.plot(va.step, va[term], "o--", ms=3, lw=0.8, color=colours[run], label=f"{run} val")
        ax.set(title=f"Stage {stage}: {term}", xlabel="step", yscale="log")
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def plot_dream_trace(trace: DreamTrace):
    """Top: per step, the L2 distance of the dream and of the copy z_τ(t) to the real future latent z_τ(t+N).
    Bottom: the three latents projected on the first principal component of the real latents of the episode."""
    import matplotlib.pyplot as plt

    err = trace.errors()
    v = trace.valid
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    axes[0].plot(trace.t[v], err["dream"][v], label="‖H_dream − z_τ(t+N)‖ (dream)")
    axes[0].plot(trace.t[v], err["copy"][v], label="‖z_τ(t) − z_τ(t+N)‖ (copy)", ls="--")
    axes[0].set(ylabel="L2 distance", title=f"{trace.task}: {trace.episode.parent.parent.name}/{trace.episode.name}, "
                                             f"N = {trace.horizon} steps")
    axes[0].legend(fontsize=7)
    centre = trace.actual.mean(0)
    _, _, vt = np.linalg.svd(trace.actual - centre, full_matrices=False)
    pc = vt[0]
    for name, z, style in (("real z_τ(t+N)", trace.actual, "-"), ("dream H_dream", trace.dream, "-"),
                           ("copy z_τ(t)", trace.copy, "--")):
        axes[1].plot(trace.t, (z - centre) @ pc, style, label=name, lw=1)
    axes[1].set(xlabel="control step t", ylabel="PC 1 of the real latents")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_retrieval(trace: DreamTrace, bank_latents: np.ndarray, bank_frames: np.ndarray, steps: Sequence[int],
                   sensor: int = 0):
    """Columns: `steps` of the trace. Rows: the real tactile frame at t, the real frame at t+N (ground truth), and
    the RETRIEVED training frames nearest to the dream and to the copy latent (one sensor shown)."""
    import matplotlib.pyplot as plt

    steps = [int(s) for s in steps]
    if not steps:
        raise ValueError("steps must name at least one step of the trace")
    future = np.minimum(np.asarray(steps) + trace.horizon, len(trace.t) - 1)
    rows = [("real I_τ(t)", trace.frames[steps]), ("real I_τ(t+N) (ground truth)", trace.frames[future]),
            ("retrieval: nearest training frame to H_dream",
             nearest_frames(trace.dream[steps], bank_latents, bank_frames)),
            ("retrieval: nearest training frame to z_τ(t) (copy)",
             nearest_frames(trace.copy[steps], bank_latents, bank_frames))]
    h, w = trace.frames.shape[2:4]
    fig, axes = plt.subplots(len(rows), len(steps), figsize=(1.7 * len(steps) + 1.5, 1.7 * len(rows) * h / w + 0.6),
                             squeeze=False)
    for r, (label, imgs) in enumerate(rows):
        for c, s in enumerate(steps):
            ax = axes[r, c]
            ax.imshow(imgs[c][sensor])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {s}", fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=6, rotation=0, ha="right", va="center")
    fig.suptitle(f"{trace.task}, N = {trace.horizon}: retrieved frames are real training frames nearest to the latent "
                 f"(no decoder), sensor {sensor}", fontsize=8)
    fig.tight_layout()
    return fig


def plot_action_errors(table: pd.DataFrame, phase: str = PHASE_ALL):
    """Bars of the three error columns per task, one bar per model (the baseline included), for the rows of `phase`
    (tables written before the column existed hold all steps)."""
    import matplotlib.pyplot as plt

    if "phase" in table:
        if phase not in set(table.phase):
            raise ValueError(f"phase must be one of {sorted(set(table.phase))}, got {phase!r}")
        table = table[table.phase == phase]
    tasks = list(dict.fromkeys(table.task))
    models = list(dict.fromkeys(table.model))
    fig, axes = plt.subplots(1, len(UNITS), figsize=(4.5 * len(UNITS), 3.4))
    width = 0.8 / len(models)
    for ax, col in zip(axes, UNITS, strict=True):
        for m, model in enumerate(models):
            sub = table[table.model == model].set_index("task").reindex(tasks)
            ax.bar(np.arange(len(tasks)) + (m - (len(models) - 1) / 2) * width, sub[col], width, label=model,
                   color="0.6" if model == BASELINE else f"C{m}")
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=30, ha="right", fontsize=7)
        ax.set_title(f"mean |chunk − expert|, {col.replace('_', ' ')}\n{phase}", fontsize=9)
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    return fig

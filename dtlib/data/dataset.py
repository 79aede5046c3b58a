"""Training samples from episode files: a torch `Dataset` for the policy (paper §3, Alg. 1, App. B).

One sample is one control step ``t`` of one episode. The policy (ACT-style, §3.2) predicts the
action chunk ``a_t … a_{t+H−1}`` (H = ``preset.model.chunk``) from the observation at ``t``; Stage 2's
world-model loss L_W compares the dream with the tactile frame at ``t+N``
(N = ``preset.model.dream_horizon``, Alg. 1); HSA (§3.1.1) needs the sensor boxes. Keys keep the
HDF5 paths of the episode files (`dtlib.data.episode.SCHEMA`, data/README.md); after the default collate
a batch holds:

| key | shape (batch of B) | dtype | meaning |
|---|---|---|---|
| `obs/tpv_rgb`, `obs/wrist_rgb` | (B, H, W, 3) | uint8 | camera images at t, as stored |
| `obs/tactile_rgb` | (B, 2, h, w, 3) | uint8 | tactile images at t (left, right) |
| `obs/joint_pos` | (B, 6) | float32 | joint angles, normalized (see below) |
| `obs/ee_pose` | (B, 7) | float32 | flange pose, normalized |
| `obs/gripper` | (B,) | float32 | gripper opening, normalized |
| `obs/box_wrist`, `obs/box_tpv` | (B, 2, 5) | float32 | sensor boxes u0 v0 u1 v1 (px) + visibility, raw |
| `action` | (B, H_chunk, 7) | float32 | normalized actions a_t … a_{t+H−1}; 0 where padded |
| `action_is_pad` | (B, H_chunk) | bool | True past the episode's last step |
| `future/tactile_rgb` | (B, 2, h, w, 3) | uint8 | tactile images at min(t+N, T−1) |
| `future/is_pad` | (B,) | bool | True when t+N > T−1 (the last frame was repeated) |
| `instruction`, `task` | list of B str | | language instruction and task name |
| `task_id` | (B,) | int64 | index of the task in `dtlib.data.generate.task_names()` |
| `episode`, `t` | (B,) | int64 | index of the episode in `dataset.files`, step t |
| any `extra_keys` | (B, …) | as stored | further schema fields at t (e.g. `privileged/in_hand_offset`) |
| `action_in_fit` | (B, H) | bool | with `fit_phase_mm`: the chunk entries t + j in the fit phase (`dtlib.data.phase`) |

Normalization: per dimension, ``x ↦ (x − mean) / std`` for `action` and the proprioception
(`obs/joint_pos`, `obs/ee_pose`, `obs/gripper`), with mean and std over every step of the
training episodes (std below 1e-6 is replaced by 1). `NormStats` saves them as JSON;
`NormStats.unnormalize("action", a)` maps the policy's output back to metres / radians.

Action targets (`ModelConfig.action_targets`, `to_action_targets`): ``"delta"`` trains on the stored action, the
flange Δ-pose ``p* − p`` from the measured pose; ``"absolute"`` replaces its position by the commanded target
``p* = p + (p* − p)`` in the base frame (ACT's own choice: absolute joint targets), leaving the rotation Δ and the
gripper as they are. Statistics and normalisation then apply to the targets. A Δ-policy is told "descend" where
the expert already stood over the fit; an absolute one is told where the fit is, wherever the arm now stands, so
its chunk corrects an offset the demonstrations never showed (docs/TRAINING.md §12). The policy turns a target
back into the twin's Δ-pose with the pose measured at the step it executes it (`dtlib.policies.tda`).

DART labels for chunks (`chunk_offsets`): an episode collected with DART (`dtlib.sim.dart`) executed the
expert's command shifted by δ_t (``privileged/command_offset``) and recorded the clean one, so its action at t+1
also undoes δ_t. That is right for the chunk's first action, which sees the shifted arm, but a chunk executes its
later actions open loop on an unperturbed arm: summed over H steps, the raw labels would undo each δ up to H times
(session 3's DART policies overshot the fit by up to 21 mm). Chunk element k ≥ 1 of the sample at t is therefore
``a_{t+k} + δ_{t+k−1}`` in the position's x and y: the expert's step from its own plan, which is what the arm
executes after a_t brought it back. Δ-targets only; an absolute target is the plan already. For data without
DART (δ = 0) nothing changes.

Split: per task, episodes are ranked by SHA-256 of their seed and the first
``round(val_fraction · n)`` (at least 1 when n ≥ 2) form the validation split, so the split of an
episode does not depend on which other files are present or on their order.

Loading: the small per-step arrays of every episode are read and validated once (a bad file is
reported by name); images are read one frame at a time from HDF5 files opened lazily, once per
worker process. With ``images=False`` no frame is read and no file is opened after the constructor: a trainer
that takes the frozen encoders' outputs from `dtlib.models.token_cache` needs only (episode, t), and reading the
frames it would drop was half of a cpu-preset training step.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from dtlib.core.config import Preset, get_preset
from dtlib.core.io import write_text_atomic
from dtlib.data.episode import SCHEMA, list_episodes, open_episode
from dtlib.data.phase import FIT_FIELD, check_near_mm, fit_phase

IMAGE_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb")
PROPRIO_KEYS = ("obs/joint_pos", "obs/ee_pose", "obs/gripper")
NORM_KEYS = ("action", *PROPRIO_KEYS)
BOX_KEYS = ("obs/box_wrist", "obs/box_tpv")
SMALL_KEYS = (*NORM_KEYS, *BOX_KEYS)
FIT_PHASE_KEY = "action_in_fit"  # (H,) bool: the chunk entries in the fit phase (with `fit_phase_mm`)
OFFSET_KEY = "privileged/command_offset"  # DART's executed offset (`chunk_offsets`)
SPLITS = ("train", "val", "all")
ACTION_TARGETS = ("delta", "absolute")  # `ModelConfig.action_targets` (module docstring)
STD_FLOOR = 1e-6
MAX_OPEN_FILES = 64  # HDF5 handles kept open per worker process (least recently used closed first)


@dataclass(frozen=True)
class NormStats:
    """Per-dimension mean and std of `NORM_KEYS` over a set of training episodes."""

    mean: dict[str, np.ndarray]  # key → (dims,) float32 mean
    std: dict[str, np.ndarray]  # key → (dims,) float32 std (floored: < 1e-6 becomes 1)
    episodes: int  # how many episodes they were computed over
    steps: int  # how many steps

    def normalize(self, key: str, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """(x − mean) / std over the last dimension (a scalar field has no dimension axis)."""
        mean, std = self._pair(key, x)
        return (x - mean) / std

    def unnormalize(self, key: str, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Inverse of `normalize`."""
        mean, std = self._pair(key, x)
        return x * std + mean

    def _pair(self, key: str, x: Any) -> tuple[Any, Any]:
        if key not in self.mean:
            raise ValueError(f"key must be one of {list(self.mean)}, got {key!r}")
        mean, std = self.mean[key], self.std[key]
        if SCHEMA[key].shape == ("T",):
            mean, std = mean.reshape(()), std.reshape(())
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(mean, dtype=x.dtype), torch.as_tensor(std, dtype=x.dtype)
        return mean, std

    def to_json(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "steps": self.steps,
                "mean": {k: v.tolist() for k, v in self.mean.items()},
                "std": {k: v.tolist() for k, v in self.std.items()}}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the stats as JSON (atomically) and return the path."""
        return write_text_atomic(path, json.dumps(self.to_json(), indent=1))

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str = "stats") -> NormStats:
        try:
            mean = {k: np.asarray(data["mean"][k], np.float32) for k in NORM_KEYS}
            std = {k: np.asarray(data["std"][k], np.float32) for k in NORM_KEYS}
            episodes, steps = int(data["episodes"]), int(data["steps"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where} must hold mean/std of {NORM_KEYS}, episodes and steps: {err!r}") from err
        for k in NORM_KEYS:
            dims = SCHEMA[k].shape[1] if len(SCHEMA[k].shape) > 1 else 1
            if mean[k].shape != (dims,) or std[k].shape != (dims,) or not (std[k] > 0).all() \
                    or not np.isfinite(mean[k]).all():
                raise ValueError(f"{where}: {k} needs finite mean and positive std of {dims} dimensions")
        return cls(mean, std, episodes, steps)

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"normalization stats file {path} cannot be read: {err}") from err
        return cls.from_json(data, where=f"normalization stats file {path}")


def compute_stats(small: Sequence[dict[str, np.ndarray]]) -> NormStats:
    """Mean/std per dimension of `NORM_KEYS` over all steps of the given episodes' arrays."""
    if not small:
        raise ValueError("compute_stats needs at least one episode")
    mean, std = {}, {}
    for key in NORM_KEYS:
        x = np.concatenate([np.asarray(s[key], np.float64).reshape(len(s[key]), -1) for s in small])
        mu, sd = x.mean(axis=0), x.std(axis=0)
        mean[key] = mu.astype(np.float32)
        std[key] = np.where(sd < STD_FLOOR, 1.0, sd).astype(np.float32)
    return NormStats(mean, std, len(small), sum(len(s["action"]) for s in small))


def check_action_targets(mode: str) -> str:
    """`mode`, or a ValueError naming `ModelConfig.action_targets` and the valid values."""
    if mode not in ACTION_TARGETS:
        raise ValueError(f"action_targets must be one of {ACTION_TARGETS}, got {mode!r}")
    return mode


def to_action_targets(action: np.ndarray, ee_pose: np.ndarray, mode: str) -> np.ndarray:
    """The training label of stored actions (T, 7) whose steps measured the flange poses `ee_pose` (T, 7):
    unchanged for ``"delta"``; for ``"absolute"`` the position becomes the commanded target ``p + Δp``."""
    check_action_targets(mode)
    out = np.array(action, dtype=np.float32, copy=True)
    if mode == "absolute":
        ee = np.asarray(ee_pose)
        if ee.shape[:-1] != out.shape[:-1] or ee.shape[-1] != 7:
            raise ValueError(f"ee_pose must be (…, 7) matching action {out.shape}, got {ee.shape}")
        out[..., :3] = (np.asarray(action, np.float64)[..., :3] + ee[..., :3]).astype(np.float32)
    return out


def to_command(target: np.ndarray, ee_pose: np.ndarray, mode: str) -> np.ndarray:
    """Inverse of `to_action_targets` at one step: the Δ-action (7,) the twin executes for a predicted `target`
    when the flange is measured at `ee_pose` (7,)."""
    check_action_targets(mode)
    out = np.array(target, dtype=np.float64, copy=True)
    if mode == "absolute":
        out[..., :3] -= np.asarray(ee_pose, np.float64)[..., :3]
    return out


def chunk_as_deltas(chunk: np.ndarray, ee_pose: np.ndarray, mode: str) -> np.ndarray:
    """A predicted chunk (H, 7) of targets as the chain of Δ-poses that visits them from the flange pose `ee_pose`
    (7,) (what `dtlib.viewer.chunks.integrate_chunk` draws): the chunk itself for ``"delta"``; for ``"absolute"``
    the first position step from `ee_pose` and each next one from the previous target."""
    check_action_targets(mode)
    out = np.array(chunk, dtype=np.float64, copy=True)
    if mode == "absolute":
        pos = np.asarray(chunk, np.float64)[:, :3]
        out[:, :3] = np.diff(np.concatenate([np.asarray(ee_pose, np.float64)[None, :3], pos]), axis=0)
    return out


def chunk_offsets(command_offset: np.ndarray, mode: str) -> np.ndarray:
    """What chunk element k ≥ 1 adds to the stored action's position x, y (T, 2; m): DART's executed offset of the
    step before (module docstring) for ``"delta"`` targets, 0 for ``"absolute"`` ones (the plan itself)."""
    check_action_targets(mode)
    offset = np.asarray(command_offset, np.float32)
    if offset.ndim != 2 or offset.shape[1] != 2 or not np.isfinite(offset).all():
        raise ValueError(f"command_offset must be finite with shape (T, 2), got {offset.shape}")
    return offset.copy() if mode == "delta" else np.zeros_like(offset)


def _seed_rank(seed: int) -> bytes:
    return hashlib.sha256(str(int(seed)).encode()).digest()


def split_indices(tasks: Sequence[str], seeds: Sequence[int], val_fraction: float) -> dict[str, list[int]]:
    """Episode indices of the train and val splits (per task, by hash of the seed; see module doc)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    train, val = [], []
    for task in sorted(set(tasks)):
        idx = sorted((i for i, t in enumerate(tasks) if t == task), key=lambda i: (_seed_rank(seeds[i]), i))
        n = len(idx)
        k = round(val_fraction * n)
        if val_fraction > 0 and n >= 2:
            k = min(max(k, 1), n - 1)
        val += idx[:k]
        train += idx[k:]
    return {"train": sorted(train), "val": sorted(val)}


def resolve_files(source: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Episode files from a folder (recursive), a manifest ``.txt`` (one path a line) or a list."""
    if isinstance(source, (str, os.PathLike)):
        source = Path(source)
        if source.is_dir():
            files = list_episodes(source)
        elif source.is_file() and source.suffix == ".txt":
            lines = [ln.strip() for ln in source.read_text().splitlines()]
            files = [Path(ln) if Path(ln).is_absolute() else source.parent / ln
                     for ln in lines if ln and not ln.startswith("#")]
        elif source.is_file() and source.suffix == ".h5":
            files = [source]
        else:
            raise ValueError(f"source must be a folder of episodes, a manifest .txt or an .h5 file; got {source}")
    else:
        files = [Path(p) for p in source]
    if not files:
        raise ValueError(f"source {source} holds no episode files (*.h5)")
    return files


class EpisodeDataset(Dataset):
    """(observation at t, action chunk, future tactile frame, boxes, instruction) samples; see module doc."""

    def __init__(self, source: str | os.PathLike | Sequence[str | os.PathLike], preset: Preset | str = "cpu",
                 split: str = "train", val_fraction: float = 0.1, stats: NormStats | str | os.PathLike | None = None,
                 normalize: bool = True, extra_keys: Sequence[str] = (), chunk: int | None = None,
                 dream_horizon: int | None = None, images: bool = True, action_targets: str | None = None,
                 fit_phase_mm: float | None = None) -> None:
        from dtlib.data.generate import task_names

        if isinstance(preset, str):
            preset = get_preset(preset)
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.chunk = int(chunk if chunk is not None else preset.model.chunk)
        self.dream_horizon = int(dream_horizon if dream_horizon is not None else preset.model.dream_horizon)
        self.action_targets = check_action_targets(action_targets if action_targets is not None
                                                   else preset.model.action_targets)
        if self.chunk < 1 or self.dream_horizon < 0:
            raise ValueError(f"chunk must be ≥ 1 and dream_horizon ≥ 0, got {self.chunk}, {self.dream_horizon}")
        bad = [k for k in extra_keys if k not in SCHEMA or k in IMAGE_KEYS or k in SMALL_KEYS]
        if bad:
            allowed = sorted(set(SCHEMA) - set(IMAGE_KEYS) - set(SMALL_KEYS))
            raise ValueError(f"extra_keys must be other schema fields ({allowed}), got {bad}")
        self.extra_keys = tuple(extra_keys)
        if not isinstance(images, bool):
            raise ValueError(f"images must be True or False (read the frames, or leave them to a token cache), "
                             f"got {images!r}")
        self.images = images
        self.fit_phase_mm = None if fit_phase_mm is None else check_near_mm(fit_phase_mm)
        self.task_names = task_names()
        all_files = resolve_files(source)
        small, extra, attrs, shifts, phases, dims = [], [], [], [], [], None
        for path in all_files:
            with open_episode(path) as ep:  # validates attributes and layout; names the file
                if dims is None:
                    dims = {k: ep.dims[k] for k in ("H", "W", "h", "w")}
                elif any(ep.dims[k] != v for k, v in dims.items()):
                    raise ValueError(f"episode file {path} has image sizes {ep.dims}, the first file has {dims}")
                if ep.attrs["task"] not in self.task_names:
                    raise ValueError(f"episode file {path} has unknown task {ep.attrs['task']!r}")
                arrays = {k: ep.read(k) for k in SMALL_KEYS}
                arrays["action"] = to_action_targets(arrays["action"], arrays["obs/ee_pose"], self.action_targets)
                small.append(arrays)
                shifts.append(chunk_offsets(ep.read(OFFSET_KEY), self.action_targets))
                extra.append({k: np.asarray(ep.read(k)) for k in self.extra_keys})  # small fields: read once
                if self.fit_phase_mm is not None:  # the chunk entries L_action weighs (`TrainConfig.fit_phase_weight`)
                    phases.append(fit_phase(ep.read(FIT_FIELD), arrays["action"][:, 6], self.fit_phase_mm))  # opening
                attrs.append(dict(ep.attrs))
        parts = split_indices([a["task"] for a in attrs], [a["seed"] for a in attrs], val_fraction)
        if stats is None:
            train = parts["train"] or list(range(len(all_files)))
            stats = compute_stats([small[i] for i in train])
        elif not isinstance(stats, NormStats):
            stats = NormStats.load(stats)
        self.stats: NormStats = stats
        keep = list(range(len(all_files))) if split == "all" else parts[split]
        self.files = [all_files[i] for i in keep]
        self.attrs = [attrs[i] for i in keep]
        self.normalize = normalize
        self._small = [self._prepare(small[i]) for i in keep]
        scale = np.asarray(self.stats.std["action"][:2], np.float32) if normalize else np.ones(2, np.float32)
        self._shift = [shifts[i] / scale for i in keep]  # `chunk_offsets` in the labels' units
        self._extra = [extra[i] for i in keep]
        self._phase = [phases[i] for i in keep] if phases else None
        self._index = np.array([(e, t) for e, s in enumerate(self._small) for t in range(len(s["action"]))],
                               dtype=np.int64).reshape(-1, 2)
        self._handles: dict[int, Any] = {}
        self._pid = os.getpid()

    def _prepare(self, small: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(small)
        if self.normalize:
            for key in NORM_KEYS:
                out[key] = np.asarray(self.stats.normalize(key, small[key]), np.float32)
        return out

    def __len__(self) -> int:
        return len(self._index)

    def previous(self, indices: np.ndarray, k: int = 1) -> np.ndarray:
        """The sample indices of step max(t − k, 0) of the same episode for samples `indices` (an observation
        history: Diffusion Policy's t−1; an episode's first step is its own past, as at deployment)."""
        idx = np.asarray(indices, np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise ValueError(f"indices must lie in [0, {len(self)}), got {idx.min()}..{idx.max()}")
        return idx - np.minimum(self._index[idx, 1], int(k))

    @property
    def num_episodes(self) -> int:
        return len(self.files)

    def _file(self, e: int):
        if os.getpid() != self._pid:  # forked worker: never share HDF5 handles across processes
            self._handles, self._pid = {}, os.getpid()
        if e in self._handles:
            self._handles[e] = self._handles.pop(e)  # most recently used last
        else:
            if len(self._handles) >= MAX_OPEN_FILES:
                self._handles.pop(next(iter(self._handles))).close()
            self._handles[e] = open_episode(self.files[e])
        return self._handles[e]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = {}
        return state

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles = {}

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample index {i} out of range for {len(self)} samples")
        e, t = (int(v) for v in self._index[i])
        small = self._small[e]
        T = len(small["action"])
        ep = self._file(e) if self.images else None
        sample: dict[str, Any] = ({key: torch.from_numpy(ep.read(key, t, check=False)) for key in IMAGE_KEYS}
                                  if self.images else {})
        for key in (*PROPRIO_KEYS, *BOX_KEYS):
            sample[key] = torch.from_numpy(np.array(small[key][t]))
        end = min(t + self.chunk, T)
        action = np.zeros((self.chunk, small["action"].shape[1]), np.float32)
        action[: end - t] = small["action"][t:end]
        action[1: end - t, :2] += self._shift[e][t: end - 1]  # DART: later chunk elements from the plan (module doc)
        pad = np.ones(self.chunk, bool)
        pad[: end - t] = False
        sample["action"] = torch.from_numpy(action)
        sample["action_is_pad"] = torch.from_numpy(pad)
        if self._phase is not None:  # which chunk entries t + j lie in the fit phase (`dtlib.data.phase`)
            inside = np.zeros(self.chunk, bool)
            inside[: end - t] = self._phase[e][t:end]
            sample[FIT_PHASE_KEY] = torch.from_numpy(inside)
        tf = t + self.dream_horizon
        if self.images:
            sample["future/tactile_rgb"] = torch.from_numpy(ep.read("obs/tactile_rgb", min(tf, T - 1), check=False))
        sample["future/is_pad"] = torch.tensor(tf > T - 1)
        for key in self.extra_keys:
            sample[key] = torch.from_numpy(np.array(self._extra[e][key][t]))
        a = self.attrs[e]
        sample["instruction"] = a["instruction"]
        sample["task"] = a["task"]
        sample["task_id"] = torch.tensor(self.task_names.index(a["task"]), dtype=torch.int64)
        sample["episode"] = torch.tensor(e, dtype=torch.int64)
        sample["t"] = torch.tensor(t, dtype=torch.int64)
        return sample

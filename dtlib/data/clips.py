"""Unlabeled frame streams and clip sampling for world-model pretraining (App. D.3).

An episode file gives two streams per modality: the two fingers' tactile images (`obs/tactile_rgb`
[:, 0] and [:, 1]) or the wrist and third-person RGB cameras (`obs/wrist_rgb`, `obs/tpv_rgb`). Each
stream is resized once to the encoder's input size and subsampled with the clip stride s, so a clip
of length T with stride s (App. D.3) is T consecutive frames of a stored stream. `ClipSampler` draws
clips with its own `torch.Generator`, whose state goes into the checkpoints so that a resumed run
draws the same clips as an uninterrupted one.

Per frame the streams also carry privileged labels for the linear probes of notebook 05 (never seen
by pretraining): for tactile streams the contact position (indentation-weighted centroid, in [0, 1]
image coordinates), the indentation depth (max, mm), the slip direction (unit vector of the mean
shear over the contact patch) and the in-hand offset (along m, across m, tilt rad; only at steps where
both gels touch the object: otherwise touch cannot see it and the label is NaN); for RGB streams the
target object's position (`privileged/object_pose[:, 0, :3]`) and the gripper pose (flange position +
opening).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

MODALITIES = ("tactile", "rgb")
CONTACT_MM = 0.02  # indentation above which a sensor pixel counts as in contact (mm)
SLIP_MM = 1e-3  # mean shear magnitude below which the slip direction is undefined (mm)

TACTILE_TARGETS = ("contact_position", "indentation_depth", "slip_direction", "in_hand_offset")
RGB_TARGETS = ("object_position", "gripper_pose")


@dataclass
class Streams:
    """Frame streams of one modality: frames[i] (T_i, H, W, 3) uint8; labels[name][i] (T_i, k) float."""

    modality: str  # "tactile" or "rgb"
    frames: list[np.ndarray] = field(default_factory=list)  # one (T_i, H, W, 3) uint8 array per stream
    episode: list[int] = field(default_factory=list)  # episode index of each stream
    view: list[int] = field(default_factory=list)  # 0/1: left/right finger, or wrist/TPV camera
    labels: dict[str, list[np.ndarray]] = field(default_factory=dict)  # NaN where undefined

    def select(self, episodes) -> Streams:
        """The streams of the given episode indices."""
        keep = [i for i, e in enumerate(self.episode) if e in set(episodes)]
        return Streams(self.modality, [self.frames[i] for i in keep], [self.episode[i] for i in keep],
                       [self.view[i] for i in keep],
                       {k: [v[i] for i in keep] for k, v in self.labels.items()})

    @property
    def num_frames(self) -> int:
        return int(sum(len(f) for f in self.frames))


def resize_frames(frames: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """uint8 frames (T, h, w, 3) → (T, H, W, 3) by area averaging (unchanged when already that size)."""
    h, w = image_hw
    if frames.shape[1:3] == (h, w):
        return np.ascontiguousarray(frames)
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])


def tactile_labels(depth: np.ndarray, shear: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame contact labels of one finger: depth (T, h, w) mm, shear (T, h, w, 2) mm."""
    t, h, w = depth.shape
    contact = depth > CONTACT_MM
    weight = np.where(contact, depth, 0.0)
    total = weight.sum(axis=(1, 2))
    vv, uu = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    with np.errstate(invalid="ignore", divide="ignore"):
        pos = np.stack([(weight * uu).sum((1, 2)) / total, (weight * vv).sum((1, 2)) / total], axis=1)
        mean_shear = (shear * contact[..., None]).sum((1, 2)) / contact.sum((1, 2))[:, None]
    in_contact = total > 0
    pos[~in_contact] = np.nan
    norm = np.linalg.norm(mean_shear, axis=1)
    slip = mean_shear / np.where(norm > SLIP_MM, norm, np.nan)[:, None]
    slip[~in_contact] = np.nan
    return {"contact_position": pos.astype(np.float32),
            "indentation_depth": depth.reshape(t, -1).max(1, keepdims=True).astype(np.float32),
            "slip_direction": slip.astype(np.float32)}


def streams_from_arrays(episodes: list[dict], modality: str, image_hw: tuple[int, int],
                        stride: int) -> Streams:
    """Streams of `modality` from episode dicts keyed by HDF5 path (as `dtlib.data.episode.read_episode`)."""
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
    if stride < 1:
        raise ValueError(f"stride must be ≥ 1, got {stride}")
    out = Streams(modality)
    for e, arrays in enumerate(episodes):
        sl = slice(None, None, stride)
        if modality == "tactile":
            sides = [tactile_labels(np.asarray(arrays["obs/tactile_depth"][sl, side]),
                                    np.asarray(arrays["obs/tactile_shear"][sl, side])) for side in (0, 1)]
            # the in-hand offset is what touch can reveal only while the object touches both gels
            held = np.isfinite(sides[0]["contact_position"]).all(1) & np.isfinite(sides[1]["contact_position"]).all(1)
            in_hand = np.asarray(arrays["privileged/in_hand_offset"][sl], np.float32).copy()
            in_hand[~held] = np.nan
            for side, labels in zip((0, 1), sides, strict=True):
                out.frames.append(resize_frames(np.asarray(arrays["obs/tactile_rgb"][sl, side]), image_hw))
                labels["in_hand_offset"] = in_hand
                for k, v in labels.items():
                    out.labels.setdefault(k, []).append(v)
                out.episode.append(e)
                out.view.append(side)
        else:
            obj = np.asarray(arrays["privileged/object_pose"][sl, 0, :3], np.float32)
            grip = np.concatenate([np.asarray(arrays["obs/ee_pose"][sl, :3], np.float32),
                                   np.asarray(arrays["obs/gripper"][sl], np.float32)[:, None]], axis=1)
            for v, key in enumerate(("obs/wrist_rgb", "obs/tpv_rgb")):
                out.frames.append(resize_frames(np.asarray(arrays[key][sl]), image_hw))
                out.labels.setdefault("object_position", []).append(obj)
                out.labels.setdefault("gripper_pose", []).append(grip)
                out.episode.append(e)
                out.view.append(v)
    return out


TACTILE_KEYS = ("obs/tactile_rgb", "obs/tactile_depth", "obs/tactile_shear", "privileged/in_hand_offset")
RGB_KEYS = ("obs/wrist_rgb", "obs/tpv_rgb", "privileged/object_pose", "obs/ee_pose", "obs/gripper")


def episode_files(data: Path) -> list[Path]:
    """Episode files of `data`, sorted: a folder (recursive), a manifest ``.txt`` such as the hybrid
    dataset's ``hybrid.txt`` (`dtlib.data.hybrid`; lines relative to it), or one ``.h5`` file
    (`dtlib.data.dataset.resolve_files`). ValueError when there are none or a listed file is missing."""
    from dtlib.data.dataset import resolve_files

    data = Path(data)
    if not data.exists():
        raise ValueError(f"data must be a folder of episode files or a manifest .txt, got {data} (does not exist)")
    files = sorted(resolve_files(data))
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"data {data} lists {len(missing)} missing episode file(s), first {missing[0]}")
    return files


def pick_episodes(files: list[Path], count: int) -> list[Path]:
    """`count` files spread evenly over the sorted list (so over tasks too); 0 = all."""
    if count <= 0 or count >= len(files):
        return list(files)
    idx = np.unique(np.linspace(0, len(files) - 1, count).round().astype(int))
    return [files[i] for i in idx]


def load_streams(files: list[Path], modality: str, image_hw: tuple[int, int], stride: int) -> Streams:
    """Read only the keys `modality` needs, every `stride`-th step (`dtlib.data.episode.open_episode`)."""
    from dtlib.data.episode import open_episode

    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
    keys = TACTILE_KEYS if modality == "tactile" else RGB_KEYS
    episodes = []
    for f in files:
        with open_episode(f) as ep:
            episodes.append({k: ep.read(k, slice(None, None, stride)) for k in keys})
    return streams_from_arrays(episodes, modality, image_hw, 1)


def split_episodes(n: int, holdout_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Shuffle episode indices 0..n-1 with `seed`; return (train, held-out), held-out ≥ 1 when n ≥ 2."""
    perm = np.random.default_rng(seed).permutation(n).tolist()
    k = int(round(n * holdout_fraction))
    k = min(max(k, 1 if n >= 2 else 0), n - 1) if n >= 1 else 0
    return sorted(perm[k:]), sorted(perm[:k])


class ClipSampler:
    """Random clips of `clip_len` consecutive stored frames (stride already applied at load)."""

    def __init__(self, frames: list[np.ndarray], clip_len: int, seed: int):
        self.frames = frames
        self.clip_len = clip_len
        starts = [(i, s) for i, f in enumerate(frames) for s in range(len(f) - clip_len + 1)]
        if not starts:
            raise ValueError(f"no stream is long enough for clips of clip_len={clip_len} frames")
        self.starts = np.asarray(starts, dtype=np.int64)
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.starts)

    def clip(self, index: int) -> np.ndarray:
        i, s = self.starts[index]
        return self.frames[i][s:s + self.clip_len]

    def sample(self, batch: int) -> torch.Tensor:
        """uint8 (B, T, H, W, 3)."""
        idx = torch.randint(0, len(self.starts), (batch,), generator=self.generator).tolist()
        return torch.from_numpy(np.stack([self.clip(j) for j in idx]))

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def clips_to_float(clips: torch.Tensor) -> torch.Tensor:
    """uint8 (B, T, H, W, 3) → float (B, T, 3, H, W) in [0, 1]."""
    return clips.permute(0, 1, 4, 2, 3).float().div_(255.0)


def synthetic_episode(steps: int, tactile_hw: tuple[int, int], image_hw: tuple[int, int],
                      seed: int) -> dict[str, np.ndarray]:
    """A tiny stand-in episode (tests, bench): a Gaussian contact blob pressing and sliding on each gel.

    The blob's centre moves with constant velocity and its depth rises then falls, so future frames are
    predictable from past ones; the RGB views show a square at the object position. Keys and dtypes
    follow docs/CONTRACTS.md for the fields the world model reads.
    """
    rng = np.random.default_rng(seed)
    h, w = tactile_hw
    t = np.arange(steps)
    depth = np.zeros((steps, 2, h, w), np.float32)
    shear = np.zeros((steps, 2, h, w, 2), np.float32)
    vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    for side in (0, 1):
        c0 = rng.uniform([0.25 * w, 0.25 * h], [0.75 * w, 0.75 * h])
        vel = rng.uniform(-0.4, 0.4, 2) * min(h, w) / max(steps, 1)
        peak = rng.uniform(0.3, 1.0)
        sigma = rng.uniform(0.08, 0.15) * min(h, w)
        onset = rng.integers(0, max(1, steps // 3))
        for k in range(steps):
            amp = peak * np.sin(np.pi * np.clip((k - onset) / max(steps - onset, 1), 0, 1))
            cx, cy = c0 + vel * k
            blob = amp * np.exp(-((uu - cx) ** 2 + (vv - cy) ** 2) / (2 * sigma**2))
            depth[k, side] = blob
            shear[k, side] = (blob[..., None] > CONTACT_MM) * vel[None, None, :] * 0.05
    tactile = np.clip(np.stack([depth * 200, 80 + depth * 120, 160 - depth * 100], -1), 0, 255)
    tactile = (tactile + rng.normal(0, 2, tactile.shape)).clip(0, 255).astype(np.uint8)
    H, W = image_hw
    obj = np.stack([0.4 + 0.001 * t, -0.1 + 0.0005 * t * rng.uniform(-1, 1), 0.02 + 0 * t], 1)
    rgb = np.full((steps, H, W, 3), 90, np.uint8)
    for k in range(steps):
        u = int(np.clip((obj[k, 0] - 0.2) / 0.6 * W, 0, W - 4))
        v = int(np.clip((obj[k, 1] + 0.4) / 0.8 * H, 0, H - 4))
        rgb[k, v:v + 4, u:u + 4] = (220, 60, 40)
    return {
        "obs/tactile_rgb": tactile,
        "obs/tactile_depth": depth,
        "obs/tactile_shear": shear,
        "obs/wrist_rgb": rgb,
        "obs/tpv_rgb": rgb[:, ::-1].copy(),
        "obs/ee_pose": np.concatenate([obj + 0.1, np.tile([1, 0, 0, 0], (steps, 1))], 1).astype(np.float32),
        "obs/gripper": (0.04 - 0.02 * (t > steps // 2)).astype(np.float32),
        "privileged/object_pose": np.concatenate([obj, np.tile([1, 0, 0, 0], (steps, 1))], 1)[:, None]
        .astype(np.float32),
        "privileged/in_hand_offset": np.stack([0.01 * np.sin(t / 10), 0.002 * t / steps, 0 * t], 1)
        .astype(np.float32),
    }

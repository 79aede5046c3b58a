"""In-domain weights for the frozen RGB trunk (App. B "Visual Encoders"; docs/TRAINING.md §9).

App. B freezes ImageNet-pretrained ResNet-18 trunks. Nothing may download weights here, and a frozen *randomly
initialised* trunk places the fixture only to 6–9 mm (TPV) from its features (docs/TRAINING.md §6), an order of
magnitude above the fits' clearance. This module gives the trunk weights learnt from the training episodes
instead: the same ResNet-18 stages the policy keeps (`ModelConfig.rgb_layers`), at the policy's input size
(`ModelConfig.rgb_image_hw`, the policy's own resize and ImageNet normalisation via `RGBEncoder.features`),
trained to regress from one camera frame where the fit is relative to the held object, ``p_fixture − p_held``
(base x, y, z, mm; `relative_offset`), with one small head per camera on the flattened feature grid (so the
features keep *where* things are, which the policy's per-token projection reads). The trunk is then saved under
torchvision's key names and loaded, frozen, through `ModelConfig.rgb_weights`; the token cache is keyed by the
frozen weights, so it is rebuilt for them.

What this is and is not. The regression target is a simulator label (object poses), used at training time only;
the policy still sees nothing but the frames at deployment. By default only the MuJoCo ("sim") training episodes
are used: the PyBullet twin plays the real robot, where such labels would not exist, and its held-out error
(`pretrain_rgb`'s summary) measures how far the features transfer. The validation episodes of the policy trainer
(`EpisodeDataset(split="val")`) are never trained on, and they are what the summary scores.

    python -m dtlib pretrain-rgb --preset cpu --data data/cpu/hybrid.txt --out data/cpu/rgb_trunk
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dtlib.core.config import PRESET_NAMES, ModelConfig, Preset, get_preset
from dtlib.core.io import write_json_atomic
from dtlib.data.episode import open_episode
from dtlib.models.encoders import RGBEncoder, torch_threads
from dtlib.train.schedules import warmup_cosine

LATER_FIELDS = {"fine_mm": 0.0}  # RGBPretrainConfig fields added later: in a run's key only when not the default

CAMERAS = ("tpv", "wrist")
WEIGHTS_FILE = "resnet18.pt"
SUMMARY_FILE = "summary.json"
# RGBEncoder.trunk is Sequential(conv1, bn1, relu, maxpool, layer1, …): its indices under torchvision's names
TORCHVISION_NAMES = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}


@dataclass(frozen=True)
class RGBPretrainConfig:
    """Training of the in-domain RGB trunk."""

    steps: int = 1500  # optimiser steps
    batch_size: int = 64  # frames per step (each with both cameras)
    lr: float = 1e-3  # AdamW peak learning rate (cosine to 10 %, `warmup_cosine` without warm-up)
    weight_decay: float = 1e-4  # AdamW weight decay
    stride: int = 3  # keep every stride-th control step of an episode
    engines: tuple[str, ...] = ("mujoco",)  # engines whose training episodes supply labels (module docstring)
    seed: int = 0  # initialisation (the policy's RGB seed) and batch order
    fine_mm: float = 0.0  # also regress tanh(offset / fine_mm) per axis, so the fit's last millimetres weigh as much
    # as the transport's decimetres (the fine scale of `dtlib.models.batch.fit_offset`: 1/300 m ≈ 3.3 mm); 0 = off


def relative_offset(object_pose: np.ndarray) -> np.ndarray:
    """``privileged/object_pose`` (T, 2, 7: held, fixture) → the fixture's position relative to the held object,
    base frame, mm (T, 3)."""
    pose = np.asarray(object_pose, np.float64)
    if pose.ndim != 3 or pose.shape[1:] != (2, 7):
        raise ValueError(f"object_pose must have shape (T, 2, 7) (held, fixture), got {pose.shape}")
    return ((pose[:, 1, :3] - pose[:, 0, :3]) * 1000.0).astype(np.float32)


def engine_of(path: Path) -> str:
    """The engine of an episode file from its folder (``…/<engine>/<task>/episode_*.h5``)."""
    return Path(path).parent.parent.name


@dataclass
class Frames:
    """Both cameras' frames of some episodes with their targets."""

    images: dict[str, np.ndarray]  # camera → (N, H, W, 3) uint8, as stored
    target_mm: np.ndarray  # (N, 3) float32
    episode: np.ndarray  # (N,) int64: index into `files`
    files: list[Path]


def load_frames(files: Sequence[Path], stride: int) -> Frames:
    """Every `stride`-th control step of each episode: both cameras' frames and `relative_offset`."""
    if stride < 1:
        raise ValueError(f"stride must be ≥ 1, got {stride}")
    if not files:
        raise ValueError("load_frames needs at least one episode file")
    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    targets, episodes = [], []
    for e, path in enumerate(files):
        with open_episode(path) as ep:
            offset = relative_offset(ep.read("privileged/object_pose"))
            steps = np.arange(0, len(offset), stride)
            for cam in CAMERAS:
                images[cam].append(ep.read(f"obs/{cam}_rgb", steps))
            targets.append(offset[steps])
            episodes.append(np.full(len(steps), e, np.int64))
    return Frames({c: np.concatenate(v) for c, v in images.items()}, np.concatenate(targets),
                  np.concatenate(episodes), list(files))


class TrunkRegressor(nn.Module):
    """The policy's RGB trunk (trainable) with one head per camera: flattened feature grid → 3 offsets."""

    def __init__(self, model_cfg: ModelConfig, seed: int, outputs: int = 3):
        super().__init__()
        self.encoder = RGBEncoder(8, model_cfg.rgb_image_hw, model_cfg.rgb_layers, frozen=False, seed=seed)
        width = self.encoder.num_tokens * self.encoder.channels
        self.heads = nn.ModuleDict({c: nn.Sequential(nn.Linear(width, 256), nn.ReLU(), nn.Linear(256, outputs))
                                    for c in CAMERAS})

    def forward(self, images: torch.Tensor | np.ndarray, camera: str) -> torch.Tensor:
        f = self.encoder.features(images, name=f"{camera} images")
        return self.heads[camera](f.flatten(1))


def trunk_state_dict(encoder: RGBEncoder) -> dict[str, torch.Tensor]:
    """The trunk's weights under torchvision's ResNet-18 key names (what `RGBEncoder(weights=...)` loads)."""
    out = {}
    for key, value in encoder.trunk.state_dict().items():
        index, rest = key.split(".", 1)
        out[f"{TORCHVISION_NAMES[index]}.{rest}"] = value.detach().clone()
    return out


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt((err ** 2).sum(1).mean())) if len(err) else float("nan")


def _score(net: TrunkRegressor, frames: Frames, mu: torch.Tensor, sd: torch.Tensor) -> dict[str, dict[str, float]]:
    """Held-out RMS error (mm, over x, y, z and over x, y) per camera and task, and of predicting the mean."""
    tasks = np.array([Path(frames.files[e]).parent.name for e in frames.episode])
    out: dict[str, dict[str, float]] = {}
    net.eval()
    with torch.no_grad():
        for cam in CAMERAS:
            pred = torch.cat([net(frames.images[cam][i:i + 256], cam)[:, :3]
                              for i in range(0, len(frames.target_mm), 256)])
            err = (pred * sd + mu).numpy() - frames.target_mm
            base = mu.numpy() - frames.target_mm
            for task in sorted(set(tasks)):
                m = tasks == task
                out.setdefault(task, {})[f"{cam}_rms_mm"] = _rms(err[m])
                out[task][f"{cam}_xy_rms_mm"] = _rms(err[m][:, :2])
                out[task]["mean_rms_mm"] = _rms(base[m])
    return out


def pretrain_rgb(preset: Preset | str, data: str | Path, out: str | Path, cfg: RGBPretrainConfig | None = None, *,
                 progress: bool = True, threads: int | None = None) -> Path:
    """Train the trunk (module docstring) on the training episodes of `data`; write ``out/resnet18.pt`` and
    ``out/summary.json`` (config, wall time, held-out errors). Returns the weights file. Idempotent: a finished
    run with the same config and data is returned as is."""
    from tqdm.auto import tqdm

    from dtlib.data.clips import episode_files
    from dtlib.train.policy import data_digest, trainer_split, without_defaults

    preset = get_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or RGBPretrainConfig()
    if cfg.fine_mm < 0 or not np.isfinite(cfg.fine_mm):
        raise ValueError(f"fine_mm must be ≥ 0 (0: the offset alone), got {cfg.fine_mm!r}")
    out = Path(out)
    files = episode_files(Path(data))
    split = trainer_split(files, preset)
    train_files = [f for f in split["train"] if engine_of(f) in cfg.engines]
    if not train_files:
        raise ValueError(f"no training episode of {data} comes from the engines {cfg.engines}")
    key = {"config": without_defaults(asdict(cfg), LATER_FIELDS), "data": data_digest(files),
           "rgb_image_hw": list(preset.model.rgb_image_hw), "rgb_layers": preset.model.rgb_layers}
    key = json.loads(json.dumps(key))  # as it reads back from summary.json (tuples → lists)
    weights = out / WEIGHTS_FILE
    summary_path = out / SUMMARY_FILE
    if weights.is_file() and summary_path.is_file() and json.loads(summary_path.read_text()).get("key") == key:
        return weights

    t0 = time.perf_counter()
    train = load_frames(train_files, cfg.stride)
    y = torch.from_numpy(train.target_mm)
    mu, sd = y.mean(0), y.std(0) + 1e-6
    y = (y - mu) / sd
    if cfg.fine_mm > 0:  # the fine scale: about linear within ±fine_mm, saturated beyond
        y = torch.cat([y, torch.tanh(torch.from_numpy(train.target_mm) / cfg.fine_mm)], dim=1)
    gen = torch.Generator().manual_seed(cfg.seed)
    with torch_threads(threads):
        net = TrunkRegressor(preset.model, seed=cfg.seed, outputs=y.shape[1])
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, 1.0, 0, cfg.steps))
        net.train()
        bar = tqdm(range(cfg.steps), desc="pretrain-rgb", disable=not progress)
        for step in bar:
            idx = torch.randint(0, len(y), (cfg.batch_size,), generator=gen).numpy()
            loss = sum(F.mse_loss(net(train.images[c][idx], c), y[idx]) for c in CAMERAS) / len(CAMERAS)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"pretrain-rgb: non-finite loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step % 25 == 0:
                bar.set_postfix(loss=f"{loss.item():.3f}")
        bar.close()
        train_s = time.perf_counter() - t0
        scores = {}
        for engine in ("mujoco", "pybullet"):
            held = [f for f in split["val"] if engine_of(f) == engine]
            if held:
                scores[engine] = _score(net, load_frames(held, cfg.stride), mu, sd)
    out.mkdir(parents=True, exist_ok=True)
    tmp = weights.with_suffix(".tmp")
    torch.save(trunk_state_dict(net.encoder), tmp)
    tmp.replace(weights)
    write_json_atomic(summary_path, {"key": key, "train_s": round(train_s, 1), "frames": int(len(y)),
                                     "episodes": len(train_files), "held_out": scores})
    return weights


def _cmd(args: argparse.Namespace) -> int:
    given = (("steps", args.steps), ("stride", args.stride), ("fine_mm", args.fine_mm))
    cfg = RGBPretrainConfig(**{k: v for k, v in given if v is not None})
    path = pretrain_rgb(args.preset, args.data, args.out, cfg, threads=args.threads)
    print(json.dumps(json.loads((path.parent / SUMMARY_FILE).read_text()), indent=1))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain-rgb", help="in-domain weights for the frozen RGB trunk (regress the fit's offset)")
    p.add_argument("--preset", choices=PRESET_NAMES, default="cpu")
    p.add_argument("--data", required=True, help="episode folder or manifest .txt (its training split is used)")
    p.add_argument("--out", required=True, help="folder for resnet18.pt and summary.json")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (default: RGBPretrainConfig.steps)")
    p.add_argument("--stride", type=int, default=None, help="keep every stride-th control step")
    p.add_argument("--fine-mm", type=float, default=None,
                   help="also regress tanh(offset / FINE_MM): the fit's last millimetres (default: off)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.set_defaults(func=_cmd)

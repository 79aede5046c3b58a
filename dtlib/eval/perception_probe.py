"""Can a policy see enough? How well the cameras localise the fit at approach (§4.1; ARCHITECTURE §10).

The privileged expert reads true poses; a learned policy sees small RGB frames and touch. Before blaming
a policy for missing the last millimetres, measure whether its camera inputs can localise the fixture to
within what the insertion tolerates. For every control step of an insertion episode where the held
object's tip (its origin) is `APPROACH_MM` above the fixture's top (its origin), the target is the fit's
lateral position relative to the tip in the base frame, ``p_fixture − p_tip`` (x, y, mm) — what the policy
must correct before it descends. A small CNN (`ProbeCNN`) regresses it from one camera's stored frame,
trained on some episodes and scored on held-out ones (split by episode), against a predict-the-mean
baseline and the task's clearance.

This is a probe of the inputs, not of a policy: the CNN is trained on the target directly, so its error is
roughly what a policy trained to imitate a fit-seeking expert could reach from that camera at best.
Tool stabilisation has no fit to localise (its tolerance is a tilt under pushes), so it is left out.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch import nn

from dtlib.core.io import write_table_atomic
from dtlib.data.episode import list_episodes, open_episode
from dtlib.sim.tasks import variants

APPROACH_MM = (15.0, 50.0)  # tip height above the fixture's top (mm) of the frames probed
CAMERAS = ("wrist", "tpv")
INSERTION_TASKS = ("peg_in_hole", "usb_insert", "gear_assembly")


@dataclass(frozen=True)
class ProbeConfig:
    """Training of the perception probe's CNN."""

    epochs: int = 40  # passes over the training frames
    batch_size: int = 64  # frames per step
    lr: float = 1e-3  # Adam learning rate
    holdout: float = 0.25  # fraction of episodes held out for scoring
    image_hw: tuple[int, int] | None = None  # resize frames to (H, W) first (None: as stored)
    seed: int = 0  # split, initialisation and batch order


@dataclass
class ApproachFrames:
    """The probed frames of one camera: images, targets and the episode each frame comes from."""

    images: np.ndarray  # (N, H, W, 3) uint8
    target_mm: np.ndarray  # (N, 2) float32: fit position relative to the tip, base x and y, mm
    height_mm: np.ndarray  # (N,) float32: tip height above the fixture's top, mm
    episode: np.ndarray  # (N,) int64: index of the episode file


def approach_frames(files: Sequence[str | Path], camera: str, height_mm: tuple[float, float] = APPROACH_MM,
                    stride: int = 1) -> ApproachFrames:
    """The frames of `camera` ("wrist" or "tpv") where the tip is `height_mm` above the fixture (module doc)."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    lo, hi = height_mm
    if not 0 <= lo < hi:
        raise ValueError(f"height_mm must be (low, high) with 0 <= low < high, got {height_mm}")
    images, targets, heights, episodes = [], [], [], []
    for e, path in enumerate(files):
        with open_episode(path) as ep:
            pose = ep.read("privileged/object_pose")  # (T, 2, 7): held, fixture
            d = (pose[:, 1, :3] - pose[:, 0, :3]) * 1000.0
            up = -d[:, 2]
            steps = np.flatnonzero((up >= lo) & (up <= hi))[::stride]
            if len(steps) == 0:
                continue
            images.append(ep.read(f"obs/{camera}_rgb", steps))
            targets.append(d[steps, :2])
            heights.append(up[steps])
            episodes.append(np.full(len(steps), e))
    if not images:
        raise ValueError(f"no frame of {len(files)} episodes has the tip {lo}–{hi} mm above the fixture")
    return ApproachFrames(np.concatenate(images), np.concatenate(targets).astype(np.float32),
                          np.concatenate(heights).astype(np.float32), np.concatenate(episodes).astype(np.int64))


class ProbeCNN(nn.Module):
    """Four strided 3 × 3 convolutions and a two-layer head: an image → (x, y). Flattened, not pooled, so the
    head keeps where things are in the image."""

    def __init__(self, image_hw: tuple[int, int], width: int = 32):
        super().__init__()
        chans = [3, width, width, 2 * width, 2 * width]
        pairs = zip(chans[:-1], chans[1:], strict=True)
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3, stride=2, padding=1) for a, b in pairs)
        h, w = image_hw
        for _ in self.convs:
            h, w = (h + 1) // 2, (w + 1) // 2
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(chans[-1] * h * w, 128), nn.ReLU(), nn.Linear(128, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.relu(conv(x))
        return self.head(x)


def _tensor(images: np.ndarray, image_hw: tuple[int, int] | None) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    if image_hw is not None and tuple(x.shape[-2:]) != tuple(image_hw):
        x = F.interpolate(x, size=tuple(image_hw), mode="area")
    return x - 0.5


def episode_split(episode: np.ndarray, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (train, test) masks over frames, holding out whole episodes."""
    uniq = np.unique(episode)
    if len(uniq) < 2:
        raise ValueError(f"the probe needs frames of at least two episodes, got {len(uniq)}")
    rng = np.random.default_rng(seed)
    n_test = min(max(1, int(round(holdout * len(uniq)))), len(uniq) - 1)
    test_eps = rng.permutation(uniq)[:n_test]
    test = np.isin(episode, test_eps)
    return ~test, test


def fit_probe(frames: ApproachFrames, cfg: ProbeConfig = ProbeConfig()) -> dict[str, float]:
    """Train `ProbeCNN` on the training episodes; RMS errors (mm) on the held-out ones and of the mean."""
    train, test = episode_split(frames.episode, cfg.holdout, cfg.seed)
    torch.manual_seed(cfg.seed)
    x = _tensor(frames.images, cfg.image_hw)
    y = torch.from_numpy(frames.target_mm)
    mu, sd = y[train].mean(0), y[train].std(0) + 1e-6
    net = ProbeCNN(tuple(x.shape[-2:]))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    xtr, ytr = x[train], (y[train] - mu) / sd
    gen = torch.Generator().manual_seed(cfg.seed)
    net.train()
    for _ in range(cfg.epochs):
        for idx in torch.randperm(len(xtr), generator=gen).split(cfg.batch_size):
            loss = F.mse_loss(net(xtr[idx]), ytr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(b) for b in x[test].split(256)]) * sd + mu
    err = (pred - y[test]).numpy()
    base = (mu - y[test]).numpy()
    rms = lambda a: float(np.sqrt((a ** 2).mean()))  # noqa: E731
    return {"rmse_x_mm": rms(err[:, 0]), "rmse_y_mm": rms(err[:, 1]),
            "rms_mm": float(np.sqrt((err ** 2).sum(1).mean())),
            "baseline_rms_mm": float(np.sqrt((base ** 2).sum(1).mean())),
            "n_train": int(train.sum()), "n_test": int(test.sum()),
            "episodes_train": int(len(np.unique(frames.episode[train]))),
            "episodes_test": int(len(np.unique(frames.episode[test])))}


def perception_probe(folder: str | Path, tasks: Sequence[str] = INSERTION_TASKS, cameras: Sequence[str] = CAMERAS,
                     cfg: ProbeConfig = ProbeConfig(), max_episodes: int = 0) -> pd.DataFrame:
    """One row per (task, camera): the held-out RMS error of localising the fit at approach, the
    predict-the-mean baseline and the task's diametral clearance (the smallest over its variants), mm."""
    rows = []
    for task in tasks:
        if task not in INSERTION_TASKS:
            raise ValueError(f"tasks must be among {INSERTION_TASKS} (stabilisation has no fit), got {task!r}")
        files = list_episodes(Path(folder) / task)
        if max_episodes:
            files = files[:max_episodes]
        clearance = min(v.clearance for v in variants(task)) * 1000.0
        for camera in cameras:
            frames = approach_frames(files, camera)
            res = fit_probe(frames, cfg)
            rows.append({"task": task, "camera": camera, "image_hw": "x".join(map(str, cfg.image_hw or
                                                                                    frames.images.shape[1:3])),
                         **res, "clearance_mm": clearance})
    return pd.DataFrame(rows)


FEATURE_ALPHAS = (1e-1, 1.0, 10.0, 1e2, 1e3, 1e4, 1e5)  # ridge α grid for the flattened trunk features (~5000-d)


def feature_probe(train_files: Sequence[str | Path], test_files: Sequence[str | Path], encoders: Mapping[str, Any],
                  tasks: Sequence[str] = INSERTION_TASKS, stride: int = 2) -> pd.DataFrame:
    """What a frozen RGB trunk's features say about the fit at approach: a ridge (α by grouped CV over training
    episodes) from one camera's flattened features (`RGBEncoder.features`, the token cache's input) to the fit's
    offset from the tip (`approach_frames`), scored on the held-out episodes `test_files`. `encoders`: name →
    {camera: RGBEncoder} (a camera it lacks is skipped). One row per (task, camera, encoder) with the held-out
    RMS and median error (mm, over x and y) and the predict-the-training-mean baseline. The features are
    standardised per (token, channel) by the training frames exactly as the policy's `RGBEncoder` does
    (`feature_stats`). Unlike `fit_probe`'s CNN this trains nothing in the trunk: it says what a linear read-out
    of the cached features can place."""
    from dtlib.eval.metrics import ridge_probe
    from dtlib.models.encoders import feature_stats

    rows = []
    for task in tasks:
        tr = [f for f in train_files if Path(f).parent.name == task]
        te = [f for f in test_files if Path(f).parent.name == task]
        if not tr or not te:
            raise ValueError(f"feature_probe needs training and held-out episodes of {task!r}, got {len(tr)} and "
                             f"{len(te)}")
        for camera in CAMERAS:
            a, b = approach_frames(tr, camera, stride=stride), approach_frames(te, camera, stride=stride)
            base = float(np.sqrt(((b.target_mm - a.target_mm.mean(0)) ** 2).sum(1).mean()))
            for name, by_camera in encoders.items():
                if camera not in by_camera:  # an encoder set for some cameras only (e.g. a wrist crop)
                    continue
                enc = by_camera[camera]
                with torch.no_grad():
                    fa, fb = (np.concatenate([enc.features(f.images[i:i + 256]).numpy()
                                              for i in range(0, len(f.images), 256)]) for f in (a, b))
                mean, std = feature_stats([fa])  # as the policy standardises them (floored std: no blow-up of a
                xa, xb = (((f - mean) / std).reshape(len(f), -1) for f in (fa, fb))  # feature constant in training)
                res = ridge_probe(xa, a.target_mm, a.episode, xb, b.target_mm, alphas=FEATURE_ALPHAS)
                err = np.sqrt(((res["pred"] - b.target_mm) ** 2).sum(1))
                rows.append({"task": task, "camera": camera, "encoder": name,
                             "rms_mm": float(np.sqrt((err ** 2).mean())), "median_mm": float(np.median(err)),
                             "baseline_rms_mm": base,
                             "alpha": res["alpha"], "n_train": len(a.target_mm), "n_test": len(b.target_mm)})
    return pd.DataFrame(rows)


def parse_trunk(text: str) -> tuple[tuple[int, int], int]:
    """``"HxW/L"`` (e.g. ``"72x128/2"``) → ((H, W), L): a trunk's input size and ResNet-18 stages kept."""
    try:
        size, layers = text.split("/")
        h, w = (int(v) for v in size.split("x"))
        hw, n = (h, w), int(layers)
    except ValueError:
        raise ValueError(f"trunk must read 'HxW/L', e.g. '72x128/2', got {text!r}") from None
    if min(hw) < 8 or not 1 <= n <= 4:
        raise ValueError(f"trunk {text!r}: H and W must be ≥ 8 pixels and L one of 1–4 ResNet-18 stages")
    return hw, n


def feature_probe_split(preset: str, data: str | Path, rgb_weights: str = "",
                        wrist_crop: Sequence[float] | None = None,
                        trunks: Sequence[tuple[tuple[int, int], int]] = ()) -> pd.DataFrame:
    """`feature_probe` on the MuJoCo episodes of `data` split as the policy trainer splits them (its validation
    episodes held out), for the preset's seeded random trunks, with `rgb_weights` a trunk from that file, with
    `wrist_crop` (`ModelConfig.wrist_crop`) the random wrist trunk fed that crop (encoder ``random_crop``), and
    for each ((H, W), L) of `trunks` the same seeded random trunks at that input size and depth (encoder
    ``random_HxW_L``: what `ModelConfig.rgb_image_hw` and `rgb_layers` would give)."""
    from dtlib.core.config import get_preset
    from dtlib.data.clips import episode_files
    from dtlib.models.batch import CAMERAS as STREAMS
    from dtlib.models.encoders import RGBEncoder, check_crop
    from dtlib.train.policy import trainer_split
    from dtlib.train.rgb_pretrain import engine_of

    cfg = get_preset(preset)
    m = cfg.model
    split = {s: [f for f in part if engine_of(f) == "mujoco"]
             for s, part in trainer_split(episode_files(Path(data)), cfg).items()}
    def random_trunks(hw: tuple[int, int], layers: int) -> dict:  # the policy's seeds (dtlib.models.act)
        return {s.removesuffix("_rgb"): RGBEncoder(8, hw, layers, seed=i) for i, s in enumerate(STREAMS)}

    encoders = {"random": random_trunks(m.rgb_image_hw, m.rgb_layers)}
    if rgb_weights:
        encoders["in_domain"] = {c: RGBEncoder(8, m.rgb_image_hw, m.rgb_layers, weights=rgb_weights) for c in CAMERAS}
    if wrist_crop is not None:
        encoders["random_crop"] = {"wrist": RGBEncoder(8, m.rgb_image_hw, m.rgb_layers, seed=STREAMS.index("wrist_rgb"),
                                                       crop=check_crop(wrist_crop, "wrist_crop"))}
    for hw, layers in trunks:
        encoders[f"random_{hw[0]}x{hw[1]}_{layers}"] = random_trunks(hw, layers)
    return feature_probe(split["train"], split["val"], encoders)


def _cmd(args: argparse.Namespace) -> int:
    if args.features:
        crop = tuple(float(v) for v in args.wrist_crop.split(",")) if args.wrist_crop else None
        trunks = [parse_trunk(t) for t in args.trunk or ()]
        table = feature_probe_split(args.preset, args.data, args.rgb_weights, crop, trunks)
        print(table.to_string(index=False))
        if args.out:
            write_table_atomic(table, args.out)
        return 0
    hw = tuple(int(x) for x in args.image_hw.split("x")) if args.image_hw else None
    cfg = ProbeConfig(epochs=args.epochs, image_hw=hw)
    table = perception_probe(args.data, args.task or INSERTION_TASKS, args.camera or CAMERAS, cfg, args.max_episodes)
    print(table.to_string(index=False))
    if args.out:
        write_table_atomic(table, args.out)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("perception-probe", help="can the cameras localise the fit at approach? (held-out RMS, mm)")
    p.add_argument("--data", required=True, help="an engine folder holding <task>/ episodes, e.g. data/cpu/mujoco")
    p.add_argument("--task", nargs="*", help=f"among {INSERTION_TASKS} (default: all three)")
    p.add_argument("--camera", nargs="*", help=f"among {CAMERAS} (default: both)")
    p.add_argument("--max-episodes", type=int, default=0, help="first N episodes per task (0: all)")
    p.add_argument("--epochs", type=int, default=ProbeConfig.epochs)
    p.add_argument("--image-hw", default="", help="resize frames first, e.g. 36x64 (default: as stored)")
    p.add_argument("--out", default="", help="also write the table to this CSV")
    p.add_argument("--features", action="store_true",
                   help="probe the frozen trunks' features instead (ridge; --data: a manifest, split as the trainer)")
    p.add_argument("--preset", default="cpu", help="preset of --features")
    p.add_argument("--rgb-weights", default="", help="with --features: also a trunk from this weights file")
    p.add_argument("--wrist-crop", default="", help="with --features: also the wrist trunk on this crop, 'top,left,"
                                                     "height,width' shares of the frame (e.g. 0,0.25,0.75,0.5)")
    p.add_argument("--trunk", nargs="*", help="with --features: also the random trunks at these input sizes and "
                                              "depths, 'HxW/L' each (e.g. 72x128/2 72x128/3)")
    p.set_defaults(func=_cmd)

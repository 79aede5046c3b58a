"""Rollout videos and keyframe strips of closed-loop trials (§4.2, Fig. "qualitative rollouts"; notebook 07).

A trial recorded by `dtlib.eval.closed_loop.run_trial(..., record=True)` holds, per control step, what the
policy saw: ``obs/tpv_rgb`` (T, H, W, 3), ``obs/wrist_rgb`` (T, H, W, 3) and ``obs/tactile_rgb`` (T, 2, h, w, 3).
`compose` puts them side by side, TPV | wrist | tactile left | tactile right, each scaled to the cameras' height
(nearest neighbour, so that no pixel is invented). `write_video` writes an MP4 (H.264 through imageio-ffmpeg's
bundled ffmpeg; ``.gif`` through Pillow). `keyframe_strip` draws k evenly spaced composed frames with their step.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dtlib.core.io import write_atomic

KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb")
VIDEO_SUFFIXES = (".mp4", ".gif")


def _check_frames(frames: Mapping[str, np.ndarray]) -> int:
    missing = [k for k in KEYS if k not in frames]
    if missing:
        raise ValueError(f"frames must hold {KEYS} (run_trial(..., record=True)), missing {missing}")
    n = {k: len(frames[k]) for k in KEYS}
    if len(set(n.values())) != 1 or not n[KEYS[0]]:
        raise ValueError(f"frames must hold the same number (≥ 1) of steps per stream, got {n}")
    tac = np.asarray(frames["obs/tactile_rgb"])
    if tac.ndim != 5 or tac.shape[1] != 2 or tac.shape[-1] != 3:
        raise ValueError(f"frames['obs/tactile_rgb'] must be (T, 2, h, w, 3), got {tac.shape}")
    return n[KEYS[0]]


def _scale_to(img: np.ndarray, height: int) -> np.ndarray:
    """`img` (h, w, 3) scaled by nearest neighbour to `height` rows (width in proportion)."""
    h, w = img.shape[:2]
    width = max(1, round(w * height / h))
    rows = np.minimum((np.arange(height) * h / height).astype(int), h - 1)
    cols = np.minimum((np.arange(width) * w / width).astype(int), w - 1)
    return img[rows][:, cols]


def compose(frames: Mapping[str, np.ndarray], t: int, gap: int = 2) -> np.ndarray:
    """Step `t` of a recorded trial as one uint8 image: TPV | wrist | tactile left | tactile right."""
    steps = _check_frames(frames)
    if not -steps <= t < steps:
        raise ValueError(f"t must index the recorded steps (0 … {steps - 1}), got {t}")
    tpv, wrist = np.asarray(frames["obs/tpv_rgb"][t]), np.asarray(frames["obs/wrist_rgb"][t])
    height = tpv.shape[0]
    tiles = [tpv, _scale_to(wrist, height)] + [_scale_to(np.asarray(frames["obs/tactile_rgb"][t][s]), height)
                                               for s in range(2)]
    spacer = np.full((height, gap, 3), 255, np.uint8)
    out = []
    for i, tile in enumerate(tiles):
        out += ([spacer] if i else []) + [tile.astype(np.uint8)]
    return np.concatenate(out, axis=1)


def video_frames(frames: Mapping[str, np.ndarray], every: int = 1) -> np.ndarray:
    """Every `every`-th step composed (N, H, W, 3), W and H made even (H.264 needs it)."""
    steps = _check_frames(frames)
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be an integer ≥ 1, got {every!r}")
    out = np.stack([compose(frames, t) for t in range(0, steps, every)])
    h, w = out.shape[1] - out.shape[1] % 2, out.shape[2] - out.shape[2] % 2
    return np.ascontiguousarray(out[:, :h, :w])


def write_video(path: str | os.PathLike, frames: Mapping[str, np.ndarray], fps: int = 20, every: int = 1) -> Path:
    """Write the recorded trial as a video (``.mp4`` or ``.gif``), atomically; returns the path."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"path must end in one of {VIDEO_SUFFIXES}, got {path.name!r}")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps must be an integer ≥ 1, got {fps!r}")
    images = video_frames(frames, every)

    def write(tmp: Path) -> None:
        if path.suffix == ".mp4":
            with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7,
                                    macro_block_size=1, ffmpeg_log_level="error") as w:
                for img in images:
                    w.append_data(img)
        else:
            imageio.mimsave(tmp, list(images), format="GIF", duration=1000 / fps, loop=0)

    return write_atomic(path, write, suffix=path.suffix)  # ffmpeg and Pillow pick the format by extension


def keyframe_strip(frames: Mapping[str, np.ndarray], k: int = 6, title: str = ""):
    """A matplotlib figure of `k` evenly spaced composed steps (first and last included), one row per step."""
    import matplotlib.pyplot as plt

    steps = _check_frames(frames)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be an integer ≥ 1, got {k!r}")
    ts = np.unique(np.linspace(0, steps - 1, min(k, steps)).round().astype(int))
    imgs = [compose(frames, int(t)) for t in ts]
    h, w = imgs[0].shape[:2]
    fig, axes = plt.subplots(len(ts), 1, figsize=(8, 8 * h / w * len(ts) + 0.4), squeeze=False)
    for ax, t, img in zip(axes[:, 0], ts, imgs, strict=True):
        ax.imshow(img)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_ylabel(f"t = {t}", fontsize=7)
    axes[0, 0].set_title(title or "TPV | wrist | tactile left | tactile right", fontsize=8)
    fig.tight_layout()
    return fig


def example_videos(policy, results, task: str, preset, folder: str | os.PathLike, *, engine: str = "mujoco",
                   inference: str = "chunk", prefix: str = "07_video", outcomes: tuple[bool, ...] = (True, False),
                   fps: int = 20, every: int = 2) -> list[dict]:
    """For each wanted outcome (success, failure) of `policy` on `task` in a results table (`results`: rows of a
    `python -m dtlib evaluate` CSV), rerun the first such seed with `dtlib.eval.closed_loop.run_trial(...,
    record=True)` and write ``<prefix>_<policy>_<task>_<outcome>.mp4`` and a keyframe strip ``.png`` into `folder`.
    Files are named by the rerun's own outcome (a batched row may replay differently one episode at a time).
    Returns one row per wanted outcome: policy, task, wanted, seed (None when the table has no such trial),
    outcome, file."""
    import matplotlib.pyplot as plt

    from dtlib.eval.closed_loop import run_trial

    folder = Path(folder)
    mine = results[(results.policy == policy.name) & (results.inference == inference) & (results.engine == engine)
                   & (results.task == task)]
    rows = []
    for want in outcomes:
        seeds = mine[mine.success == want].seed.tolist()
        if not seeds:
            rows.append({"policy": policy.name, "task": task, "wanted": want, "seed": None,
                         "outcome": "none in the CSV"})
            continue
        trial, frames = run_trial(policy, task, int(seeds[0]), preset, engine=engine, record=True)
        outcome = "success" if trial.success else trial.failure
        name = f"{prefix}_{policy.name}_{task}_{'success' if trial.success else 'failure'}"
        write_video(folder / f"{name}.mp4", frames, fps=fps, every=every)
        fig = keyframe_strip(frames, 5, f"{policy.name} on {task}, seed {trial.seed}: {outcome}")
        fig.savefig(folder / f"{name}.png", dpi=100)
        plt.close(fig)
        rows.append({"policy": policy.name, "task": task, "wanted": want, "seed": trial.seed, "outcome": outcome,
                     "file": f"{folder.name}/{name}.mp4"})
    return rows

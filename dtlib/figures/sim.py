"""Figures of notebook 02: the task suite, keyframes, the three scales with sensor boxes (§4.1, Fig. 1).

Every function takes episode arrays (keyed by `dtlib.data.episode.SCHEMA` paths) and returns a matplotlib
figure; nothing here simulates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

SIDE_COLOURS = ("tab:orange", "tab:purple")  # left, right


def contact_frame(arrays: Mapping[str, np.ndarray]) -> int:
    """A representative contact step: the one with the largest total indentation in the second half."""
    depth = np.asarray(arrays["obs/tactile_depth"])
    load = depth.reshape(len(depth), -1).sum(1)
    half = len(load) // 3
    return int(half + np.argmax(load[half:]))


def _show(ax, img, title=None):
    ax.imshow(img)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)


def _boxes(ax, boxes: np.ndarray) -> None:
    for k, b in enumerate(boxes):
        if b[4] > 0:
            ax.add_patch(Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False, lw=1.0,
                                   ec=SIDE_COLOURS[k]))


def task_suite_figure(samples: Sequence[tuple[str, Mapping[str, np.ndarray], int]]):
    """Rows = (label, arrays, step); columns = TPV, wrist, left and right tactile image, left indentation."""
    fig, axes = plt.subplots(len(samples), 5, figsize=(12, 1.9 * len(samples)), squeeze=False)
    for row, (label, a, t) in zip(axes, samples, strict=True):
        _show(row[0], a["obs/tpv_rgb"][t], "TPV")
        _show(row[1], a["obs/wrist_rgb"][t], "wrist")
        _show(row[2], a["obs/tactile_rgb"][t, 0], "tactile left")
        _show(row[3], a["obs/tactile_rgb"][t, 1], "tactile right")
        im = row[4].imshow(a["obs/tactile_depth"][t, 0], cmap="magma", vmin=0)
        row[4].set_xticks([])
        row[4].set_yticks([])
        row[4].set_title("indentation left [mm]", fontsize=8)
        fig.colorbar(im, ax=row[4], fraction=0.04)
        row[0].set_ylabel(label, fontsize=8)
    fig.tight_layout()
    return fig


def keyframes_figure(episodes: Sequence[tuple[str, Mapping[str, np.ndarray]]], n: int = 6):
    """For each (label, arrays): `n` evenly spaced steps, wrist RGB above the left tactile image."""
    fig, axes = plt.subplots(2 * len(episodes), n, figsize=(1.9 * n, 2.3 * len(episodes)), squeeze=False)
    for e, (label, a) in enumerate(episodes):
        T = len(a["action"])
        for j, t in enumerate(np.linspace(0, T - 1, n).round().astype(int)):
            _show(axes[2 * e, j], a["obs/wrist_rgb"][t], f"step {t}")
            _show(axes[2 * e + 1, j], a["obs/tactile_rgb"][t, 0])
        axes[2 * e, 0].set_ylabel(label, fontsize=8)
        axes[2 * e + 1, 0].set_ylabel("tactile L", fontsize=8)
    fig.tight_layout()
    return fig


def three_scale_figure(arrays: Mapping[str, np.ndarray], t: int):
    """TPV and wrist images with the projected sensor boxes, and both tactile images (the three scales)."""
    fig, axes = plt.subplots(1, 4, figsize=(12, 2.4), gridspec_kw={"width_ratios": [1.6, 1.6, 1, 1]})
    _show(axes[0], arrays["obs/tpv_rgb"][t], "TPV: global (sensor boxes)")
    _boxes(axes[0], arrays["obs/box_tpv"][t])
    _show(axes[1], arrays["obs/wrist_rgb"][t], "wrist: local (sensor boxes)")
    _boxes(axes[1], arrays["obs/box_wrist"][t])
    for k, side in enumerate(("left", "right")):
        _show(axes[2 + k], arrays["obs/tactile_rgb"][t, k], f"tactile {side}: micro")
        for s in axes[2 + k].spines.values():
            s.set_edgecolor(SIDE_COLOURS[k])
            s.set_linewidth(2)
    fig.tight_layout()
    return fig


def probe_figure(table):
    """Bar chart of the touch-matters probe: RMSE per source and target, per task (pandas DataFrame)."""
    targets = list(dict.fromkeys(table["target"]))
    tasks = list(dict.fromkeys(table["task"]))
    sources = list(dict.fromkeys(table["source"]))
    fig, axes = plt.subplots(1, len(targets), figsize=(4 * len(targets), 3), squeeze=False)
    width = 0.8 / (len(sources) + 1)
    for ax, target in zip(axes[0], targets, strict=True):
        sub = table[table["target"] == target]
        x = np.arange(len(tasks))
        for i, source in enumerate(sources):
            vals = [sub[(sub["task"] == tk) & (sub["source"] == source)]["rmse"].mean() for tk in tasks]
            ax.bar(x + i * width, vals, width, label=source)
        base = [sub[sub["task"] == tk]["rmse_mean_baseline"].mean() for tk in tasks]
        ax.bar(x + len(sources) * width, base, width, label="mean (sees nothing)", color="0.8")
        ax.set_xticks(x + 0.4 - width / 2, [tk.replace("_", "\n") for tk in tasks], fontsize=7)
        ax.set_title(f"held-out RMSE: {target}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig

"""Figures of notebook 05 (tactile JEPA pretraining, §3.1.3, App. D; paper Fig. heatmap, Fig. predictions)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dtlib.models.masks import ClipMask  # noqa: E402


def draw_mask(clip: np.ndarray, mask: ClipMask, title: str = ""):
    """The clip's frames with the student's hidden patches greyed out (targets outlined in red)."""
    t_len = clip.shape[0]
    vis = mask.as_grid()
    gh, gw = mask.grid_hw
    h, w = clip.shape[1:3]
    fig, axes = plt.subplots(1, t_len, figsize=(1.9 * t_len, 1.9 * h / w + 0.5), squeeze=False)
    for t, ax in enumerate(axes[0]):
        ax.imshow(clip[t])
        for r in range(gh):
            for c in range(gw):
                if not vis[t, r, c]:
                    ax.add_patch(plt.Rectangle((c * w / gw, r * h / gh), w / gw, h / gh, facecolor="0.5",
                                               alpha=0.55, edgecolor="red", linewidth=0.6))
        ax.set_title("context" if t < t_len - mask.horizon else "hidden (N)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"student view: T={t_len}, N={mask.horizon}; grey = target patches", fontsize=9)
    fig.tight_layout()
    return fig


def plot_training(histories: dict[str, list[dict]], collapse_std: float, collapse_rank: float):
    """Loss, teacher per-dimension std and effective rank against step, one line per modality."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for name, hist in histories.items():
        df = pd.DataFrame(hist)
        axes[0].plot(df.step, df.loss.rolling(5, min_periods=1).mean(), label=name)
        if "std" in df:
            d = df.dropna(subset=["std"])
            axes[1].plot(d.step, d["std"], label=name)
            axes[2].plot(d.step, d["eff_rank"], label=name)
    axes[0].set(title="masked latent loss (rolling mean 5)", xlabel="step", yscale="log")
    axes[1].axhline(collapse_std, color="red", ls="--", lw=0.8, label="collapse threshold")
    axes[1].set(title="teacher per-dimension std", xlabel="step")
    axes[2].axhline(collapse_rank, color="red", ls="--", lw=0.8, label="collapse threshold")
    axes[2].set(title="teacher effective rank", xlabel="step")
    for ax in axes:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_heatmaps(steps: list[int], maps: np.ndarray):
    """Rows = snapshots across training, columns = hidden future frames: cos(ẑ, z_teacher) per patch."""
    s, n = maps.shape[:2]
    fig, axes = plt.subplots(s, n, figsize=(2.2 * n + 0.8, 1.8 * s), squeeze=False)
    im = None
    for i in range(s):
        for j in range(n):
            im = axes[i, j].imshow(maps[i, j], vmin=-1, vmax=1, cmap="RdBu_r")
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
            if j == 0:
                axes[i, j].set_ylabel(f"step {steps[i]}", fontsize=8)
            if i == 0:
                axes[i, j].set_title(f"t+{j + 1}", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.8, label="cosine(predicted, teacher)")
    return fig


def plot_forecast(curves: dict[str, pd.DataFrame], stride: int):
    """Predicted-vs-teacher error and the copy baseline against the horizon, per modality; one line per
    value of a `predictor` column when the curves have one (e.g. pretraining vs frozen-token forecaster)."""
    fig, axes = plt.subplots(1, len(curves), figsize=(4.5 * len(curves), 3.2), squeeze=False)
    for ax, (name, df) in zip(axes[0], curves.items(), strict=True):
        groups = df.groupby("predictor", sort=False) if "predictor" in df else [("predicted", df)]
        for (label, g), marker in zip(groups, "o^vD", strict=False):
            ax.plot(g.horizon * stride, g.pred_error, f"{marker}-", label=f"ẑ(t+N), {label}")
        first = df[df.predictor == df.predictor.iloc[0]] if "predictor" in df else df
        ax.plot(first.horizon * stride, first.copy_error, "s--", color="k", label="copy z(t)")
        ax.set(title=name, xlabel="horizon N (control steps)", ylabel="mean ‖· − z(t+N)‖² per token")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_predictions(context: np.ndarray, truth: np.ndarray, retrieved: np.ndarray, copy: np.ndarray):
    """Rows: ground-truth future frames, the training frame nearest to the predicted latent, and the
    frame nearest to the copy baseline's latent; the last context frame on the left."""
    n = truth.shape[0]
    fig, axes = plt.subplots(3, n + 1, figsize=(1.9 * (n + 1), 5.4), squeeze=False)
    rows = [("ground truth", truth), ("NN of predicted latent", retrieved), ("NN of copy z(t)", copy)]
    for r, (label, frames) in enumerate(rows):
        axes[r, 0].imshow(context)
        axes[r, 0].set_title("last context t" if r == 0 else "", fontsize=8)
        axes[r, 0].set_ylabel(label, fontsize=8)
        for j in range(n):
            axes[r, j + 1].imshow(frames[j])
            if r == 0:
                axes[r, j + 1].set_title(f"t+{j + 1}", fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig

"""Figures of the ablation grids (§4.3; `dtlib.eval.ablations`): bars for design choices, lines for data size, for
the world model's size and for success against training steps (`dtlib.eval.steps`)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd


def _average(table: pd.DataFrame) -> pd.DataFrame:
    if table.empty or "task" not in table:
        raise ValueError("table must be a non-empty dtlib.eval.ablations.grid_table")
    return table[table.task == "average"]


def plot_cells(table: pd.DataFrame, title: str = "design choices"):
    """Pooled success of each cell with its Wilson 95 % interval (bars), the trial count under each label."""
    avg = _average(table)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(avg) + 1), 3.2))
    x = np.arange(len(avg))
    err = np.stack([avg.rate - avg.lo, avg.hi - avg.rate]) * 100
    ax.bar(x, avg.rate * 100, yerr=err, capsize=3, color=[f"C{i % 10}" for i in range(len(avg))])
    ax.set_xticks(x, [f"{c}\nn={n}" for c, n in zip(avg.cell, avg.trials, strict=True)], rotation=30, ha="right",
                  fontsize=8)
    ax.set(ylabel="success % (Wilson 95 %)", ylim=(0, 105), title=title)
    fig.tight_layout()
    return fig


def plot_data_curve(table: pd.DataFrame, title: str = "success vs demonstrations"):
    """Pooled success vs the share of demonstrations per variant, with the Wilson band."""
    avg = _average(table)
    avg = avg[avg.episodes_per_task == 0]
    fig, ax = plt.subplots(figsize=(4.8, 3.2))
    for i, (variant, g) in enumerate(avg.groupby("variant", sort=False)):
        g = g.sort_values("data_fraction")
        x = g.data_fraction * 100
        ax.plot(x, g.rate * 100, "o-", color=f"C{i}", label=variant)
        ax.fill_between(x, g.lo * 100, g.hi * 100, color=f"C{i}", alpha=0.2)
    ax.set(xlabel="% of the demonstrations per task", ylabel="success % (Wilson 95 %)", ylim=(0, 105), title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_size_curve(table: pd.DataFrame, title: str = "success vs world-model size"):
    """Success against the tactile W_φ's parameter count (log axis): pooled with its Wilson band, each task as a
    thin line (the paper's size table is per task)."""
    if "world_model_params" not in table or table["world_model_params"].isna().all():
        raise ValueError("table must be a grid_table of cells with their own world model (world_model_params)")
    fig, ax = plt.subplots(figsize=(4.8, 3.2))
    for i, (task, g) in enumerate(table.groupby("task", sort=False)):
        g = g.sort_values("world_model_params")
        x = g.world_model_params.astype(float)
        if task == "average":
            ax.plot(x, g.rate * 100, "o-", color="k", lw=2, label=f"pooled (n={int(g.trials.iloc[0])} a cell)")
            ax.fill_between(x, g.lo * 100, g.hi * 100, color="k", alpha=0.15)
        else:
            ax.plot(x, g.rate * 100, ".-", color=f"C{i}", lw=1, label=task)
    ax.set_xscale("log")
    ax.set(xlabel="tactile world-model parameters", ylabel="success % (Wilson 95 %)", ylim=(0, 105), title=title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_success_vs_steps(tables: dict[str, pd.DataFrame], title: str = "success vs training steps"):
    """Pooled success of each run's snapshots (`dtlib.eval.steps.success_vs_steps` tables, keyed by the run's
    label) against the training step, with the Wilson band, and the validation loss on a second axis."""
    if not tables:
        raise ValueError("tables must map a run label to a non-empty dtlib.eval.steps.success_vs_steps table")
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    loss_ax = ax.twinx()
    for i, (label, table) in enumerate(tables.items()):
        g = _average(table).sort_values("step")
        ax.plot(g.step, g.rate * 100, "o-", color=f"C{i}", label=f"{label} (n={int(g.trials.iloc[0])} per step)")
        ax.fill_between(g.step, g.lo * 100, g.hi * 100, color=f"C{i}", alpha=0.2)
        loss_ax.plot(g.step, g.val_loss, "--", color=f"C{i}", alpha=0.6)
    ax.set(xlabel="training step", ylabel="success % (Wilson 95 %)", ylim=(0, 105), title=title)
    loss_ax.set_ylabel("held-out loss (dashed)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


def write_bars_and_paired(table: pd.DataFrame, root, reference: str, title: str, fig_dir, name: str) -> pd.DataFrame:
    """A bar grid's outputs: ``<name>.png`` (`plot_cells`) and ``<name>_paired.csv`` (each cell against `reference`
    on the same seeds, `dtlib.eval.ablations.paired_to` over the cells under `root`) in `fig_dir`; returns the
    paired table."""
    from pathlib import Path

    from dtlib.eval.ablations import paired_to

    fig_dir = Path(fig_dir)
    paired = paired_to(root, reference, list(table.cell.unique()))
    paired.to_csv(fig_dir / f"{name}_paired.csv", index=False)
    plot_cells(table, title).savefig(fig_dir / f"{name}.png", dpi=120)
    return paired

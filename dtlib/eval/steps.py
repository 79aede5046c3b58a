"""Closed-loop success against training steps (issue 15, item 8: "success vs training steps for the full model
and ACT").

The trainer writes a policy folder every `TrainerOptions.snapshot_every` steps into
``RUN/stage<k>/snapshots/step_<n>`` (`dtlib.train.policy.SNAPSHOTS`). `success_vs_steps` evaluates each of them
closed loop on the same evaluation seeds (`dtlib.eval.evaluate.evaluate`, one results CSV per snapshot under
`out`, so a killed sweep resumes trial by trial) and tabulates, per step and task and pooled, the successes with
their Wilson 95 % interval beside the validation loss logged at that step. Because the learning rate follows
one warm-up + cosine schedule over the whole stage, a snapshot at step n is that run part-way, not a run
trained for n steps.

    python -m dtlib success-vs-steps --run RUN [--stage 1] --engine mujoco --trials 10 [--out RUN/steps]
"""

from __future__ import annotations

import argparse
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from dtlib.core.config import PRESET_NAMES, Preset
from dtlib.eval.stats import wilson

STEP_DIR = re.compile(r"^step_(\d+)$")


def snapshot_folders(run: str | os.PathLike, stage: int = 1) -> list[tuple[int, Path]]:
    """``(step, folder)`` of every snapshot of `stage` in the run folder `run`, by step. ValueError naming the
    folder when there are none (train with ``TrainerOptions(snapshot_every=K)``)."""
    from dtlib.train.policy import SNAPSHOTS

    if stage not in (1, 2):
        raise ValueError(f"stage must be 1 or 2, got {stage!r}")
    folder = Path(run) / f"stage{stage}" / SNAPSHOTS
    found = []
    if folder.is_dir():
        for p in folder.iterdir():
            m = STEP_DIR.match(p.name)
            if m and (p / "policy.json").is_file():
                found.append((int(m.group(1)), p))
    if not found:
        raise ValueError(f"run {run}: no snapshots in {folder} (train with TrainerOptions(snapshot_every=K))")
    return sorted(found)


def ensure_snapshot_run(variant: str, preset: Preset | str, data: str | os.PathLike, out: str | os.PathLike,
                        steps: int, snapshots: int = 5, options: Any = None, **train_kw: Any) -> Path:
    """Train (or resume, or skip when done) `variant`'s Stage 1 for `steps` steps into the run folder `out` with
    `snapshots` evenly spaced snapshots, for `success_vs_steps`; returns `out`. The rest of the recipe is the
    preset's (and `options`', a `TrainerOptions`), so the last snapshot is that recipe run `steps` long;
    `train_kw` go to `dtlib.train.policy.train_policy` (threads, progress, world_model, cache_root)."""
    from dataclasses import replace

    from dtlib.train.policy import TrainerOptions, train_policy

    if steps < 1 or not 1 <= snapshots <= steps:
        raise ValueError(f"steps must be ≥ 1 and snapshots in [1, steps], got {steps}, {snapshots}")
    options = replace(options or TrainerOptions(), snapshot_every=steps // snapshots)
    train_policy(variant, preset, data, out, stage=1, steps=steps, options=options, **train_kw)
    return Path(out)


def _val_loss(run: Path, stage: int) -> dict[int, float]:
    from dtlib.train.policy import LOG

    log = run / f"stage{stage}" / LOG
    if not log.is_file():
        return {}
    df = pd.read_csv(log)
    val = df[df.split == "val"]
    return {int(s): float(v) for s, v in zip(val.step, val.loss, strict=True)}


def success_vs_steps(run: str | os.PathLike, engine: str = "mujoco", tasks: Sequence[str] | str = "all",
                     trials: int = 10, out: str | os.PathLike | None = None, stage: int = 1,
                     preset: Preset | str = "cpu", seed: int = 0, inference: str = "chunk", envs: int = 4,
                     workers: int = 1, progress: bool = False) -> pd.DataFrame:
    """Evaluate every snapshot of `run`'s `stage` (resuming what is done) and return one row per (step, task) and
    per step ``average`` (pooled): successes, trials, rate, Wilson 95 % lo / hi, and the validation loss logged at
    that step (NaN when none was). Results go to ``out/step_<n>.csv`` (default ``RUN/steps``)."""
    from dtlib.eval.evaluate import evaluate

    run = Path(run)
    snaps = snapshot_folders(run, stage)
    out = Path(out) if out is not None else run / "steps"
    val = _val_loss(run, stage)
    rows: list[dict[str, Any]] = []
    for step, folder in snaps:
        got = evaluate(folder, engine, tasks, trials=trials, seed=seed, out=out / f"step_{step:06d}.csv",
                       preset=preset, inference=inference, envs=envs, workers=workers, progress=progress)
        groups = [(t, g) for t, g in got.groupby("task", sort=False)] + [("average", got)]
        for task, g in groups:
            k, n = int(g["success"].sum()), len(g)
            lo, hi = wilson(k, n)
            rows.append({"step": step, "task": task, "successes": k, "trials": n, "rate": k / n, "lo": lo, "hi": hi,
                         "val_loss": val.get(step, float("nan")), "engine": engine})
    return pd.DataFrame(rows)


def _cmd(args: argparse.Namespace) -> int:
    table = success_vs_steps(args.run, args.engine, args.tasks, args.trials, args.out, args.stage, args.preset,
                             args.seed, args.inference, args.envs, args.workers, progress=True)
    if args.csv:
        from dtlib.core.io import write_text_atomic

        write_text_atomic(Path(args.csv), table.to_csv(index=False))
    print(table[table.task == "average"].to_string(index=False))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("success-vs-steps", help="evaluate every training snapshot of a run closed loop",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="run folder trained with snapshots (stage<k>/snapshots/step_<n>)")
    p.add_argument("--stage", type=int, default=1, help="1 or 2")
    p.add_argument("--engine", default="mujoco", help="mujoco or pybullet")
    p.add_argument("--tasks", default="all", help="task names, comma-separated, or 'all'")
    p.add_argument("--trials", type=int, default=10, help="trials per task per snapshot")
    p.add_argument("--out", default=None, help="folder of the per-snapshot results CSVs (default RUN/steps)")
    p.add_argument("--csv", default=None, help="also write the table here (e.g. figures/07_success_vs_steps.csv)")
    p.add_argument("--preset", default="cpu", choices=list(PRESET_NAMES))
    p.add_argument("--seed", type=int, default=0, help="base evaluation seed")
    p.add_argument("--inference", default="chunk", help="chunk or ensemble")
    p.add_argument("--envs", type=int, default=4, help="episodes side by side per evaluation process")
    p.add_argument("--workers", type=int, default=1, help="evaluation processes")
    p.set_defaults(func=_cmd)

"""How much the privileged expert rests on exact knowledge of the fit (§4.1; ARCHITECTURE §10).

The dataset's expert reads the fixture's true pose. `expert_study` rolls it out through the closed-loop
harness (`dtlib.eval.closed_loop`, physics only) while it acts on an estimate of the fixture's position with a
per-episode error of σ mm per axis (`dtlib.policies.expert.fixture_offset`, seeded by the episode), with its
default lateral servo, with the contact search (`ExpertConfig.search`), with the touch-guided one
(`ExpertConfig.touch`) or with the touch-guided one that also sweeps an axis touch leaves blank
(`ExpertConfig.sweep`). A learned policy whose cameras localise the fit to a few millimetres
(`dtlib.eval.perception_probe`) can do no better than the expert at that σ, so this table says how learnable
the demonstrations are.

`python -m dtlib expert-study --sigma 0,1,2 --trials 20 [--search | --touch | --sweep]` prints one row per (σ, task)
with the success count, its Wilson 95 % interval and the failure causes.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Sequence

import pandas as pd
from tqdm.auto import tqdm

from dtlib.core.config import PRESET_NAMES, get_preset
from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed
from dtlib.eval.closed_loop import run_trial
from dtlib.eval.perception_probe import INSERTION_TASKS
from dtlib.eval.stats import wilson
from dtlib.policies.registry import make_policy


def expert_study(sigmas_mm: Sequence[float], trials: int, search: bool = False, tasks: Sequence[str] = INSERTION_TASKS,
                 preset: str = "cpu", engine: str = "mujoco", progress: bool = True,
                 touch: bool = False, sweep: bool = False) -> pd.DataFrame:
    """One row per (σ, task): successes of the expert acting on a fixture estimate with σ mm error, on the
    seeds of the dataset's first `trials` attempts (`attempt_seed(0, task, i)`)."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    cfg = get_preset(preset)
    touch = touch or sweep  # the sweep extends the touch search, which is a contact search
    search = search or touch
    rows = []
    grid = [(float(s), t) for s in sigmas_mm for t in tasks]
    for sigma, task in tqdm(grid, desc="expert study", disable=not progress):
        policy = make_policy("expert", preset, fixture_sigma_mm=sigma, search=search, touch=touch, sweep=sweep)
        results = [run_trial(policy, task, attempt_seed(0, task, i), cfg, engine=engine, render=False)[0]
                   for i in range(trials)]
        k = sum(r.success for r in results)
        lo, hi = wilson(k, trials)
        causes = Counter(r.failure for r in results if not r.success)
        rows.append({"engine": engine, "search": search, "touch": touch, "sweep": sweep, "sigma_mm": sigma,
                     "task": task, "successes": k, "trials": trials, "rate": k / trials, "ci_low": lo, "ci_high": hi,
                     "failures": "; ".join(f"{c} {n}" for c, n in sorted(causes.items()))})
    return pd.DataFrame(rows)


def _cmd(args: argparse.Namespace) -> int:
    sigmas = [float(s) for s in args.sigma.split(",")]
    table = expert_study(sigmas, args.trials, args.search, preset=args.preset, engine=args.engine, touch=args.touch,
                         sweep=args.sweep)
    print(table.to_string(index=False))
    if args.out:
        write_table_atomic(table, args.out)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("expert-study", help="the expert's success when it acts on an inexact fixture estimate")
    p.add_argument("--sigma", default="0,1,2", help="comma-separated σ of the estimate's error, mm")
    p.add_argument("--trials", type=int, default=20, help="seeds per task")
    p.add_argument("--search", action="store_true", help="insert by contact search around the estimate")
    p.add_argument("--touch", action="store_true", help="… a search guided by the support's centre of pressure")
    p.add_argument("--sweep", action="store_true",
                   help="… that also sweeps an axis the centre of pressure leaves blank")
    p.add_argument("--preset", default="cpu", choices=list(PRESET_NAMES))
    p.add_argument("--engine", default="mujoco", choices=["mujoco", "pybullet"])
    p.add_argument("--out", default="", help="also write the table to this CSV")
    p.set_defaults(func=_cmd)

"""Issue 17's data-size lines for `act_tactile` and `full` on the DART data, with the best recipe (TRAINING §34).

    .venv/bin/python scripts/experiments/data_size.py [--variant act_tactile] [--fractions 20,40,60,80] [--trials 30]
    .venv/bin/python scripts/experiments/data_size.py --table-only

Each cell is the variant with the fine in-domain trunk, the first chunk step weighted 20×, bf16 and the fixed token
cache (the recipe of the `*_trunkfine_bf16_dart_w20_cachefix` cells, docs/TRAINING.md §30–32), trained on a nested
share of each task's demonstrations of `data/cpu_dart/hybrid.txt` (`dtlib.eval.ablations.data_subset`) at training
seed 0 and evaluated closed loop in MuJoCo on evaluation seeds 0 … trials − 1 of every task. The 100 % points are
the existing cells (50 seeds per task; the lines use their first `trials`, so every point has the same seeds).
Resumable: a rerun skips what is done. Writes, over every cell that has results:
``figures/08_data_dart.csv`` (one row per cell and task, plus the pooled ``average`` with its Wilson 95 % interval),
``figures/08_data_dart_paired.csv`` (each fraction against its variant's 100 %, for `act_tactile` also against its
100 % retrained at training seed 1 (§32: the same recipe scored 27 and 14 of 200), and `full` against `act_tactile`
at each fraction; exact McNemar on the shared seeds) and ``figures/08_data_dart.png`` (training seed 0).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402

from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402

DATA = "data/cpu_dart/hybrid.txt"
EXPERIMENTS = ROOT / "data" / "cpu" / "experiments"
VARIANTS = ("act_tactile", "full")
PERCENTS = (20, 40, 60, 80, 100)
RECIPE = dict(model={"rgb_weights": "data/cpu_dart/rgb_trunk_fine/resnet18.pt"},
              train={"first_action_weight": 20.0, "precision": "auto"})


def cell(variant: str, percent: int) -> A.Cell:
    """The `variant` cell on `percent` % of each task's demonstrations (100 %: the existing cell, §30–32)."""
    name = f"{variant}_trunkfine_bf16_dart_w20_cachefix" if percent == 100 else f"{variant}_dart_data{percent}"
    return A.Cell(name, variant, data_fraction=percent / 100, **RECIPE)


SEED1 = {"act_tactile": "act_tactile_trunkfine_bf16_dart_w20_cachefix_seed1"}  # 100 % at training seed 1 (§32)


def write_tables(trials_per_task: int) -> pd.DataFrame:
    """The committed CSVs and figure over the cells that have results; returns the table."""
    from dtlib.figures.ablations import plot_data_curve

    cells = [cell(v, p) for v in VARIANTS for p in PERCENTS
             if (EXPERIMENTS / cell(v, p).name / "results.csv").is_file()]
    names = [c.name for c in cells]
    seed1 = [n for v, n in SEED1.items() if (EXPERIMENTS / n / "results.csv").is_file()]
    table = A.grid_table(EXPERIMENTS, names + seed1, trials_per_task=trials_per_task)
    table.insert(2, "data_percent", table["data_fraction"].mul(100).round().astype(int))
    table.insert(3, "train_seed", table["cell"].isin(seed1).astype(int))
    out = ROOT / "figures" / "08_data_dart.csv"
    table.to_csv(out, index=False)
    trials = A.trials_table(EXPERIMENTS, names + seed1, trials_per_task=trials_per_task)
    paired = []
    for v in VARIANTS:  # each fraction against the same variant on all the data
        ref = cell(v, 100).name
        if ref in names:
            others = [c.name for c in cells if c.variant == v and c.name != ref]
            paired.append(A.paired_from_trials(trials, ref, others))
            if v in SEED1 and SEED1[v] in seed1:  # and against the same recipe retrained at another seed
                paired.append(A.paired_from_trials(trials, SEED1[v], others + [ref]))
    for p in PERCENTS:  # full against act_tactile at the same fraction
        a, b = cell("full", p).name, cell("act_tactile", p).name
        if a in names and b in names:
            paired.append(A.paired_from_trials(trials, b, [a]))
    paired = pd.concat(paired, ignore_index=True) if paired else pd.DataFrame()
    paired.to_csv(out.with_name(out.stem + "_paired.csv"), index=False)
    title = f"success vs data (MuJoCo, {trials_per_task} seeds a task)"
    plot_data_curve(table[table["train_seed"] == 0], title).savefig(out.with_suffix(".png"), dpi=120)
    print(table[table["task"] == "average"].to_string(index=False))
    print(paired.to_string(index=False))
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="act_tactile", choices=VARIANTS)
    ap.add_argument("--fractions", default="20,40,60,80", help="percentages to train (100 %% exists)")
    ap.add_argument("--trials", type=int, default=30, help="MuJoCo evaluation seeds per task")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs and the figure")
    args = ap.parse_args()
    if not args.table_only:
        for p in [int(p) for p in args.fractions.split(",") if p]:
            record = A.run_cell(cell(args.variant, p), "cpu", DATA, EXPERIMENTS, trials=args.trials, workers=2,
                                threads=2, world_model="data/cpu_dart/world_model_tactile", progress=True)
            print(f"{args.variant} {p} %: {record['episodes']} episodes, train {record['train_s']} s, "
                  f"eval {record['eval_s']} s", flush=True)
    write_tables(args.trials)


if __name__ == "__main__":
    main()

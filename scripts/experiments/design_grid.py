"""Issue 17's design-choice grid for `full` on the DART data, with the best recipe (TRAINING §34–36).

    .venv/bin/python scripts/experiments/design_grid.py [--cells lambda_hsa=0.1,N=1] [--trials 30]
    .venv/bin/python scripts/experiments/design_grid.py --table-only

The cells are `dtlib.eval.ablations.GRIDS["design"]` (λ_HSA 0.1 against the table's 1.0, the overlap token rule
against the centre rule, a learned H_null against zeros, dream horizon N = 1 and 3 against 5, κ = 0.2 against 0.07),
each with the recipe of `data_size.py` (the fine in-domain trunk, the first chunk step weighted 20×, bf16, the fixed
token cache) on all of `data/cpu_dart/hybrid.txt`, at training seed 0, evaluated closed loop in MuJoCo on evaluation
seeds 0 … trials − 1 of every task. The reference is the existing `full` cell of that recipe
(`full_trunkfine_bf16_dart_w20_cachefix`, 50 seeds a task; the table counts its first `trials`). Resumable: a rerun
skips what is done. Writes, over every cell that has results: ``figures/08_design_dart.csv`` (one row per cell and
task plus the pooled ``average`` with its Wilson 95 % interval), ``figures/08_design_dart_paired.csv`` (each cell
against the reference on the shared seeds, exact McNemar) and ``figures/08_design_dart.png`` (bars).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import DATA, EXPERIMENTS, RECIPE  # noqa: E402

from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402
from dtlib.eval.evaluate import eval_seeds  # noqa: E402

REFERENCE = "full_trunkfine_bf16_dart_w20_cachefix"  # `full` with the recipe, the grid's Cell("full")
CHOICES = tuple(c for c in A.GRIDS["design"] if c.name != "full")


def cell(choice: A.Cell) -> A.Cell:
    """The design `choice` on top of the recipe, under ``full_dart_<choice>``."""
    return A.Cell(f"full_dart_{choice.name}", choice.variant, model={**RECIPE["model"], **choice.model},
                  train={**RECIPE["train"], **choice.train})


def write_tables(trials_per_task: int) -> pd.DataFrame:
    """The committed CSVs and figure over the cells that have results; returns the table."""
    from dtlib.figures.ablations import plot_cells

    names = [REFERENCE] + [cell(c).name for c in CHOICES if (EXPERIMENTS / cell(c).name / "results.csv").is_file()]
    table = A.grid_table(EXPERIMENTS, names, trials_per_task=trials_per_task)
    table.insert(1, "choice", table["cell"].str.removeprefix("full_dart_").replace({REFERENCE: "full (reference)"}))
    out = ROOT / "figures" / "08_design_dart.csv"
    table.to_csv(out, index=False)
    trials = A.trials_table(EXPERIMENTS, names)
    first = {(task, s) for task in trials["task"].unique() for s in eval_seeds(0, task, trials_per_task)}
    trials = trials[[(t, int(s)) in first for t, s in zip(trials["task"], trials["seed"], strict=True)]]
    paired = A.paired_from_trials(trials, REFERENCE, names[1:])
    paired.to_csv(out.with_name(out.stem + "_paired.csv"), index=False)
    bars = table.assign(cell=table["choice"])
    plot_cells(bars, f"design choices of full (MuJoCo, {trials_per_task} seeds a task)").savefig(
        out.with_suffix(".png"), dpi=120)
    print(table[table["task"] == "average"].to_string(index=False))
    print(paired.to_string(index=False))
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default=",".join(c.name for c in CHOICES), help="design choices to train")
    ap.add_argument("--trials", type=int, default=30, help="MuJoCo evaluation seeds per task")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs and the figure")
    args = ap.parse_args()
    chosen = [c for c in args.cells.split(",") if c]
    unknown = sorted(set(chosen) - {c.name for c in CHOICES})
    if unknown:
        ap.error(f"--cells: unknown {unknown}; valid: {[c.name for c in CHOICES]}")
    if not args.table_only:
        for choice in (c for c in CHOICES if c.name in chosen):
            record = A.run_cell(cell(choice), "cpu", DATA, EXPERIMENTS, trials=args.trials, workers=2, threads=2,
                                world_model="data/cpu_dart/world_model_tactile", progress=True)
            print(f"{choice.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
    write_tables(args.trials)


if __name__ == "__main__":
    main()

"""Issue 17's design, world-model target and world-model size grids for `full` on the DART data, with the best
recipe (TRAINING §34, §36).

    .venv/bin/python scripts/experiments/dart_grid.py --grid design [--cells lambda_hsa=0.1,N=1] [--trials 30]
    .venv/bin/python scripts/experiments/dart_grid.py --grid world_model_target
    .venv/bin/python scripts/experiments/dart_grid.py --grid design --table-only

The cells are those of `dtlib.eval.ablations.GRIDS[grid]`, each with the recipe of `data_size.py` (the fine
in-domain trunk, the first chunk step weighted 20×, bf16, the fixed token cache) on all of
`data/cpu_dart/hybrid.txt`, at training seed 0, evaluated closed loop in MuJoCo on evaluation seeds 0 … trials − 1 of
every task, under ``data/cpu/experiments/full_dart_<cell>``:

* `design`: λ_HSA 0.1 against the table's 1.0, the overlap token rule against the centre rule, a learned H_null
  against zeros, dream horizon N = 1 and 3 against 5, κ = 0.2 against 0.07;
* `world_model_target`: the dream predicts the RGB world model's latents of both cameras (DreamVLA-like) or both
  targets. The RGB world model is pretrained once with notebook 05's recipe on `data/cpu_dart` (both engines) into
  ``data/cpu_dart/world_model_rgb`` (resumable), as the tactile one was;
* `world_model_size`: three tactile ViTs, each pretrained for its cell on the cell's data (`Cell.own_world_model`).

In `design` and `world_model_target` the reference is the existing `full` cell of the recipe
(`full_trunkfine_bf16_dart_w20_cachefix`: the preset's choices, dreaming tactile latents; 50 seeds a task, counted on
its first `trials`); in `world_model_size` it is the cpu preset's ViT (128 × 4). Resumable: a rerun skips what is
done. Writes, over every cell that has results: ``figures/08_<grid>_dart.csv`` (one row per cell and task plus the
pooled ``average`` with its Wilson 95 % interval), ``figures/08_<grid>_dart_paired.csv`` (each cell against the
reference on the shared seeds, exact McNemar) and ``figures/08_<grid>_dart.png`` (bars; a line over the ViT's
parameters for the size grid).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import DATA, EXPERIMENTS, RECIPE  # noqa: E402

from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402

FULL = "full_trunkfine_bf16_dart_w20_cachefix"  # `full` with the recipe: the preset's design, dreaming touch
WORLD_MODEL = "data/cpu_dart/world_model_tactile"
WORLD_MODEL_RGB = "data/cpu_dart/world_model_rgb"
GRIDS = ("design", "world_model_target", "world_model_size")
SAME_AS_FULL = {"design": "full", "world_model_target": "dream=tactile"}  # the grid's cell that is FULL


def cell(choice: A.Cell) -> A.Cell:
    """The `choice` on top of the recipe, under ``full_dart_<choice>``."""
    return A.Cell(f"full_dart_{choice.name}", choice.variant, model={**RECIPE["model"], **choice.model},
                  train={**RECIPE["train"], **choice.train}, own_world_model=choice.own_world_model)


def choices(grid: str) -> tuple[A.Cell, ...]:
    """The cells of `grid` that this script trains (not the one that is `FULL`)."""
    return tuple(c for c in A.GRIDS[grid] if c.name != SAME_AS_FULL.get(grid))


def reference(grid: str) -> str:
    """The cell every other one of `grid` is tested against."""
    return FULL if grid in SAME_AS_FULL else cell(A.GRIDS[grid][1]).name  # the size grid: the preset's ViT


def write_tables(grid: str, trials_per_task: int) -> pd.DataFrame:
    """The committed CSVs and figure of `grid` over the cells that have results; returns the table."""
    from dtlib.figures.ablations import plot_cells, plot_size_curve

    ref = reference(grid)
    names = list(dict.fromkeys([ref] + [cell(c).name for c in choices(grid)]))
    names = [n for n in names if (EXPERIMENTS / n / "results.csv").is_file()]
    if not names:
        print(f"no cell of {grid} has results under {EXPERIMENTS}: nothing written")
        return pd.DataFrame()
    table = A.grid_table(EXPERIMENTS, names, trials_per_task=trials_per_task)
    label = {FULL: f"{SAME_AS_FULL[grid]} (reference)"} if grid in SAME_AS_FULL else {}
    table.insert(1, "choice", table["cell"].str.removeprefix("full_dart_").replace(label))
    out = ROOT / "figures" / f"08_{grid}_dart.csv"
    table.to_csv(out, index=False)
    trials = A.trials_table(EXPERIMENTS, names, trials_per_task=trials_per_task)
    paired = A.paired_from_trials(trials, ref, [n for n in names if n != ref])
    paired.to_csv(out.with_name(out.stem + "_paired.csv"), index=False)
    title = f"{grid.replace('_', ' ')} of full (MuJoCo, {trials_per_task} seeds a task)"
    if grid == "world_model_size":
        fig = plot_size_curve(table, title)
    else:
        fig = plot_cells(table.assign(cell=table["choice"]), title)
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(table[table["task"] == "average"].to_string(index=False))
    print(paired.to_string(index=False))
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", required=True, choices=GRIDS)
    ap.add_argument("--cells", default=None, help="cells of the grid to train (default: all)")
    ap.add_argument("--trials", type=int, default=30, help="MuJoCo evaluation seeds per task")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs and the figure")
    args = ap.parse_args()
    todo = choices(args.grid)
    chosen = [c for c in args.cells.split(",") if c] if args.cells else [c.name for c in todo]
    unknown = sorted(set(chosen) - {c.name for c in todo})
    if unknown:
        ap.error(f"--cells: unknown {unknown}; valid for --grid {args.grid}: {[c.name for c in todo]}")
    if not args.table_only:
        rgb = None
        if args.grid == "world_model_target":
            from dtlib.core.config import get_preset
            from dtlib.models.world_model import ENCODER
            from dtlib.train.world_model import pretrain_from_dataset

            rgb = ROOT / WORLD_MODEL_RGB
            if not (rgb / ENCODER).is_file():
                pretrain_from_dataset(get_preset("cpu"), ROOT / "data" / "cpu_dart", rgb, "rgb")
        for choice in (c for c in todo if c.name in chosen):
            record = A.run_cell(cell(choice), "cpu", DATA, EXPERIMENTS, trials=args.trials, workers=2, threads=2,
                                world_model=WORLD_MODEL, world_model_rgb=rgb, progress=True)
            print(f"{choice.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
    write_tables(args.grid, args.trials)


if __name__ == "__main__":
    main()

"""Ablation grids (§4.3; issue 17): train each cell with the trainer's recipe, evaluate it closed loop, tabulate.

A cell is one policy variant with some config fields changed (`Cell.model` / `Cell.train`: fields of
`ModelConfig` / `TrainConfig`) and optionally a subset of the demonstrations (`Cell.data_fraction`, or
`Cell.episodes_per_task` for the paper's "only 50 demonstrations" point). `run_grid` trains every cell
(`dtlib.train.policy.train_policy`, into ``ROOT/<cell>/run``) and evaluates it (`dtlib.eval.evaluate.evaluate`, into
``ROOT/<cell>/results.csv``) on the evaluation seeds every row of notebook 07 uses; both resume, so a rerun skips
what is done and finishes what a kill interrupted. ``ROOT/<cell>/cell.json`` records the cell, its train and
evaluation seconds (written atomically after each part). `grid_table` gives one row per (cell, task) and a pooled
``average`` with the Wilson 95 % interval.

Data subsets are nested: the episodes of each task are shuffled once with `DATA_SEED` and a fraction f keeps the
first ⌈f·n⌉ of that order, so every fraction holds the smaller ones (`data_subset`).

The grids (`GRIDS`):

* `design`: full as configured; λ_HSA 0.1 (the draft text) vs 1.0 (the table); token rule overlap vs centre;
  learned vs zero H_null; dream horizon N = 1 / 3 / 5; κ = 0.2 vs 0.07.
* `data`: full and act_tactile on 20 / 40 / 60 / 80 / 100 % of the demonstrations, and full on 50 per task.
* `world_model_size`: full on three tactile ViTs (width × depth 64 × 2, 128 × 4 = the cpu preset's, 192 × 6), each
  pretrained for its cell with notebook 05's recipe on the cell's data (`Cell.own_world_model`, into
  ``ROOT/<cell>/world_model_tactile``; resumable like any pretraining). ``cell.json`` records the ViT's parameter
  count (`world_model_params`) and its pretraining seconds. The paper's 300M / 600M / 1B are out of reach here.

* `world_model_target`: full dreaming the tactile latents (the paper's DreamTacVLA), the RGB world model's latents
  of the two cameras (DreamVLA-like) or both (`ModelConfig.dream_target`; `dtlib.models.tda`). The RGB cells read
  notebook 05's RGB world model (`run_cell(world_model_rgb=...)`, default ``data/<preset>/world_model_rgb``).

    python -m dtlib ablations --grid design --preset cpu --trials 30 [--tasks peg_in_hole,usb_insert]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dtlib.core.config import (
    EXPERT_FIELDS,
    PRESET_NAMES,
    ModelConfig,
    Preset,
    TrainConfig,
    gel_model,
    get_preset,
    recorded_sim,
)
from dtlib.core.io import write_json_atomic, write_text_atomic
from dtlib.eval.stats import wilson

DATA_SEED = 0  # the shuffle of each task's episodes that the nested data subsets take prefixes of
CELL_JSON = "cell.json"


@dataclass(frozen=True)
class Cell:
    """One ablation cell (module docstring)."""

    name: str  # the cell's label and folder name
    variant: str = "full"  # the trainable variant (dtlib.policies.tda.TRAINABLE)
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig fields changed from the preset's
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields changed from the preset's
    data_fraction: float = 1.0  # share of each task's demonstrations (nested subsets)
    episodes_per_task: int = 0  # > 0: exactly this many demonstrations per task instead of a fraction
    own_world_model: bool = False  # pretrain this cell's own tactile W_φ (its ViT fields, notebook 05's recipe)

    def __post_init__(self) -> None:
        from dtlib.policies.tda import check_variant

        check_variant(self.variant)
        if not self.name or "/" in self.name:
            raise ValueError(f"cell name must be a non-empty folder name, got {self.name!r}")
        for cls, values, what in ((ModelConfig, self.model, "model"), (TrainConfig, self.train, "train")):
            bad = sorted(set(values) - {f.name for f in fields(cls)})
            if bad:
                raise ValueError(f"cell {self.name!r}: {what} has no fields {bad} ({cls.__name__})")
        if "dream_target" in self.model:
            from dtlib.models.act import check_dream_target

            check_dream_target(self.model["dream_target"])
        if not 0.0 < self.data_fraction <= 1.0:
            raise ValueError(f"cell {self.name!r}: data_fraction must lie in (0, 1], got {self.data_fraction}")
        if self.episodes_per_task < 0:
            raise ValueError(f"cell {self.name!r}: episodes_per_task must be ≥ 0, got {self.episodes_per_task}")
        if self.own_world_model and self.variant not in ("hsa_only", "dream_only", "full", "act_tactile"):
            raise ValueError(f"cell {self.name!r}: own_world_model needs a variant with touch, got {self.variant!r}")

    def preset(self, base: Preset) -> Preset:
        """`base` with this cell's model and training fields."""
        return replace(base, model=replace(base.model, **self.model), train=replace(base.train, **self.train))


GRIDS: dict[str, tuple[Cell, ...]] = {
    "design": (
        Cell("full"),
        Cell("lambda_hsa=0.1", train={"lambda_hsa": 0.1}),
        Cell("token_rule=overlap", model={"hsa_rule": "overlap"}),
        Cell("null=learned", model={"learned_null": True}),
        Cell("N=1", model={"dream_horizon": 1}),
        Cell("N=3", model={"dream_horizon": 3}),
        Cell("kappa=0.2", model={"temperature": 0.2}),
    ),
    "data": tuple(Cell(f"{v}@{p}%", v, data_fraction=p / 100) for v in ("full", "act_tactile")
                  for p in (20, 40, 60, 80, 100)) + (Cell("full@50demos", "full", episodes_per_task=50),),
    "world_model_target": tuple(Cell(f"dream={t}", model={"dream_target": t}) for t in ("tactile", "rgb", "both")),
    "world_model_size": tuple(Cell(f"vit_d{d}_L{n}", model={"tactile_dim": d, "tactile_depth": n, "tactile_heads": h},
                                   own_world_model=True) for d, n, h in ((64, 2, 2), (128, 4, 4), (192, 6, 6))),
}


def world_model_params(preset: Preset) -> int:
    """Parameters of the tactile W_φ (the world model's ViT encoder) that `preset` pretrains: the x-axis of the
    world-model size grid."""
    from dtlib.models.world_model import build

    return sum(p.numel() for p in build(preset, "tactile").student.parameters())


def _own_world_model(cell: Cell, preset: Preset, data: Path, folder: Path, record: dict, progress: bool) -> Path:
    """The cell's own W_φ under ``folder/world_model_tactile``, pretrained (or resumed) when it has no encoder."""
    from dtlib.models.world_model import ENCODER
    from dtlib.train.world_model import pretrain_from_dataset

    world = folder / "world_model_tactile"
    if not (world / ENCODER).is_file():
        t0 = time.perf_counter()
        pretrain_from_dataset(preset, data, world, "tactile", progress=progress)
        record["pretrain_call_s"] = round(record.get("pretrain_call_s", 0.0) + time.perf_counter() - t0, 1)
    record["world_model_params"] = world_model_params(preset)
    return world


def data_subset(files: Sequence[str | os.PathLike], fraction: float = 1.0, per_task: int = 0,
                seed: int = DATA_SEED) -> list[Path]:
    """The nested subset of episode `files` (module docstring): per (engine, task) folder, the first ⌈f·n⌉ (or
    `per_task`, split between the engines in proportion) of one seeded shuffle; the order of `files` is kept."""
    files = [Path(f) for f in files]
    groups: dict[tuple[str, str], list[Path]] = {}
    for f in files:
        groups.setdefault((f.parent.parent.name, f.parent.name), []).append(f)
    by_task: dict[str, int] = {}
    for (_, task), fs in groups.items():
        by_task[task] = by_task.get(task, 0) + len(fs)
    keep: set[Path] = set()
    for (engine, task), fs in sorted(groups.items()):
        order = np.random.default_rng([seed, *map(ord, f"{engine}/{task}")]).permutation(len(fs))
        ranked = [sorted(fs)[i] for i in order]
        n = per_task * len(fs) / by_task[task] if per_task else fraction * len(fs)
        keep.update(ranked[:max(1, min(len(fs), math.ceil(n - 1e-9)))])
    return [f for f in files if f in keep]


def _write_manifest(path: Path, files: Sequence[Path]) -> Path:
    write_text_atomic(path, "# ablation data subset (dtlib.eval.ablations.data_subset)\n"
                      + "".join(f"{Path(f).resolve()}\n" for f in files))
    return path


def run_cell(cell: Cell, preset: Preset | str, data: str | os.PathLike, root: str | os.PathLike, *,
             tasks: Sequence[str] | str = "all", trials: int = 30, engine: str = "mujoco", world_model=None,
             envs: int = 4, workers: int = 1, progress: bool = False, threads: int | None = None,
             gain: bool = False, world_model_rgb=None) -> dict[str, Any]:
    """Train (or resume / skip) and evaluate (or resume / skip) one cell; returns its ``cell.json`` record.
    `world_model` / `world_model_rgb`: the tactile / RGB world-model run folders `train_policy` reads. With
    `gain`, the record also gets the trained policy's pooled correction gain on the held-out episodes of `data`
    (`dtlib.eval.correction.correction_gain`; computed once, kept on reruns)."""
    from dtlib.data.clips import episode_files
    from dtlib.data.episode import open_episode
    from dtlib.eval.evaluate import evaluate, read_results
    from dtlib.eval.offline import final_checkpoint
    from dtlib.train.policy import train_policy

    base = get_preset(preset) if isinstance(preset, str) else preset
    folder = Path(root) / cell.name
    folder.mkdir(parents=True, exist_ok=True)
    record_path = folder / CELL_JSON
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    record.update(cell=asdict(cell), preset=base.name, engine=engine, trials=int(trials), data=str(data))
    files = episode_files(Path(data))
    subset = data_subset(files, cell.data_fraction, cell.episodes_per_task)
    manifest = _write_manifest(folder / "data.txt", subset) if len(subset) < len(files) else Path(data)
    record["episodes"] = len(subset)
    with open_episode(subset[0]) as ep:
        record["dart_sigma_mm"] = float(ep.attrs.get("dart_sigma_mm", 0.0))  # DART's noise in the demonstrations
    if cell.own_world_model:
        world_model = _own_world_model(cell, cell.preset(base), manifest, folder, record, progress)
        write_json_atomic(record_path, record)
    t0 = time.perf_counter()
    run = train_policy(cell.variant, cell.preset(base), manifest, folder / "run", world_model=world_model,
                       world_model_rgb=world_model_rgb, progress=progress, threads=threads)
    train_s = round(sum(float(s["history"][-1]["wall_s"]) for k, s in run.items()
                        if k.startswith("stage") and s["history"]), 1)  # the stages' logged wall time
    if train_s != record.get("train_s") or "train_call_s" not in record:  # the calls that trained, summed over
        record["train_call_s"] = round(record.get("train_call_s", 0.0) + time.perf_counter() - t0, 1)  # reruns
    record["train_s"] = train_s
    if gain and "correction_gain" not in record:
        from dtlib.eval.correction import correction_gain
        from dtlib.eval.offline import ALL
        from dtlib.policies import load_policy

        policy = load_policy(final_checkpoint(folder / "run"), preset=base.name, inference="chunk")
        table = correction_gain(policy, manifest, base).set_index("task")
        record["correction_gain"] = round(float(table.loc[ALL, "gain"]), 3)
    write_json_atomic(record_path, record)
    t1 = time.perf_counter()
    done = len(read_results(folder / "results.csv")) if (folder / "results.csv").is_file() else 0
    rows = evaluate(final_checkpoint(folder / "run"), engine, tasks, trials=trials, seed=0, out=folder / "results.csv",
                    preset=base, inference="chunk", envs=envs, workers=workers, progress=progress)
    record["eval_s"] = round(float(rows["wall_s"].sum()) if len(rows) else 0.0, 1)
    if len(rows) > done or "eval_call_s" not in record:  # the calls that ran trials, summed over resumes
        record["eval_call_s"] = round(record.get("eval_call_s", 0.0) + time.perf_counter() - t1, 1)
    write_json_atomic(record_path, record)
    return record


def run_grid(grid: str | Sequence[Cell], preset: Preset | str, data: str | os.PathLike, root: str | os.PathLike,
             **kw: Any) -> pd.DataFrame:
    """`run_cell` for every cell of `grid` (a `GRIDS` name or cells), then `grid_table` of them."""
    cells = _cells(grid)
    for cell in cells:
        run_cell(cell, preset, data, root, **kw)
    return grid_table(root, [c.name for c in cells])


def _cells(grid: str | Sequence[Cell]) -> tuple[Cell, ...]:
    if isinstance(grid, str):
        if grid not in GRIDS:
            raise ValueError(f"grid must be one of {tuple(GRIDS)}, got {grid!r}")
        return GRIDS[grid]
    cells = tuple(grid)
    if not cells or not all(isinstance(c, Cell) for c in cells):
        raise ValueError("grid must be a GRIDS name or a non-empty sequence of Cell")
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise ValueError(f"cell names must be unique, got {names}")
    return cells


def grid_table(root: str | os.PathLike, names: Sequence[str] | None = None,
               trials_per_task: int | None = None) -> pd.DataFrame:
    """One row per (cell, task) and per cell ``average`` (pooled): successes, trials, rate, Wilson 95 % low / high,
    the cell's variant, data share, train and evaluation seconds. Cells without results are left out.
    `trials_per_task`: count only each task's trials 0 … n − 1 (the evaluation seeds `eval_seeds(base, task, n)`),
    so that cells evaluated on more seeds than others enter a line on the same seeds."""
    from dtlib.eval.evaluate import read_results

    root = Path(root)
    names = list(names) if names is not None else sorted(p.name for p in root.iterdir() if (p / CELL_JSON).is_file())
    rows = []
    for name in names:
        folder = root / name
        if not (folder / "results.csv").is_file() or not (folder / CELL_JSON).is_file():
            continue
        record = json.loads((folder / CELL_JSON).read_text())
        trials = pd.DataFrame(read_results(folder / "results.csv"))
        if trials_per_task is not None:
            trials = trials[trials["trial"].astype(int) < int(trials_per_task)]
        groups = [(t, g) for t, g in trials.groupby("task", sort=False)] + [("average", trials)]
        for task, g in groups:
            k, n = int(g["success"].sum()), len(g)
            lo, hi = wilson(k, n)
            rows.append({"cell": name, "variant": record["cell"]["variant"], "task": task, "successes": k,
                         "trials": n, "rate": k / n, "lo": lo, "hi": hi, "episodes": record.get("episodes"),
                         "data_fraction": record["cell"]["data_fraction"],
                         "episodes_per_task": record["cell"]["episodes_per_task"],
                         "world_model_params": record.get("world_model_params"),
                         "train_s": record.get("train_s"), "eval_s": record.get("eval_s")})
    return pd.DataFrame(rows)


STUDY_COLUMNS = ("cell", "variant", "changes", "data", "dart_sigma_mm", "expert", "chunk", "stage1_steps",
                 "correction_gain")
STUDY_TOTALS = ("successes", "trials", "failures", "train_s", "eval_wall_s")  # after one column per task


def expert_label(attrs: Mapping[str, Any]) -> str:
    """How an episode's expert inserted (its attributes, `dtlib.sim.rollout`): ``"exact"``, or the search
    (``"spiral"`` / ``"touch"``) and its estimate's far / near σ, e.g. ``"touch, 5 / 2 mm"``; then the gel model when
    it is not the kinematic one, e.g. ``"touch, 5 / 2 mm; gel shear+normal"``."""
    e = recorded_sim(attrs, EXPERT_FIELDS)
    far, near = e["expert_far_sigma_mm"], e["expert_near_sigma_mm"]
    if not e["expert_search"]:
        label = "exact" if not (far or near) else f"servo, {far:g} / {near:g} mm"
    else:
        label = f"{'touch' if e['expert_touch'] else 'spiral'}, {far:g} / {near:g} mm"
    gel = gel_model(attrs)
    return label if gel == "kinematic" else f"{label}; gel {gel}"


def _data_expert(data: str | None) -> str | None:
    """`expert_label` of the first episode of a cell's data manifest (None when the data is not here)."""
    from dtlib.data.clips import episode_files
    from dtlib.data.episode import open_episode

    if not data or not Path(data).exists():
        return None
    with open_episode(episode_files(Path(data))[0]) as ep:
        return expert_label(ep.attrs)


def study_table(root: str | os.PathLike, names: Sequence[str], preset: Preset | str,
                results: str = "results.csv") -> pd.DataFrame:
    """One row per cell of `names` (each evaluated under `root`): its variant, the config fields it changes, its
    data manifest and that data's DART σ (mm, as run_cell recorded it), the chunk and Stage-1 steps it trained with,
    its correction gain when recorded (`run_cell(gain=True)`), successes per task and pooled, the failure causes
    by count, and its train / evaluation seconds: the table of notebook 07's correction study (TRAINING §14–20).
    `results`: the cell's results CSV to read (``results_pybullet.csv`` for a PyBullet evaluation written beside
    the MuJoCo one; its evaluation seconds are then not the cell's recorded ones and are left empty)."""
    from dtlib.eval.evaluate import read_results

    base = get_preset(preset) if isinstance(preset, str) else preset
    root, rows, tasks = Path(root), [], set()
    for name in names:
        folder = root / name
        if not (folder / results).is_file() or not (folder / CELL_JSON).is_file():
            raise ValueError(f"cell {name!r} has no {results} or {CELL_JSON} under {root}")
        record = json.loads((folder / CELL_JSON).read_text())
        cell = Cell(**record["cell"])
        cfg = cell.preset(base)
        trials = pd.DataFrame(read_results(folder / results))
        failures = trials.loc[~trials["success"].astype(bool), "failure"].value_counts()
        changes = {**cell.model, **{f"train.{k}": v for k, v in cell.train.items()}}
        row = {"cell": name, "variant": cell.variant, "changes": json.dumps(changes, sort_keys=True),
               "data": record.get("data"), "dart_sigma_mm": record.get("dart_sigma_mm"),
               "expert": _data_expert(record.get("data")), "chunk": cfg.model.chunk,
               "stage1_steps": cfg.train.stage1_steps,
               "correction_gain": record.get("correction_gain"), "successes": int(trials["success"].sum()),
               "trials": len(trials), "failures": "; ".join(f"{k} {v}" for k, v in failures.items()),
               "train_s": record.get("train_s"),
               "eval_wall_s": record.get("eval_call_s") if results == "results.csv" else None}
        for task, g in trials.groupby("task"):
            row[task] = int(g["success"].sum())
            tasks.add(task)
        rows.append(row)
    columns = [*STUDY_COLUMNS, *sorted(tasks), *STUDY_TOTALS]
    return pd.DataFrame(rows).reindex(columns=columns)


TRIAL_COLUMNS = ("cell", "engine", "task", "seed", "success", "failure")


def trials_table(root: str | os.PathLike, names: Sequence[str],
                 results: Sequence[str] = ("results.csv",), trials_per_task: int | None = None) -> pd.DataFrame:
    """Every trial of the cells `names` under `root` that have results: one row per (cell, engine, task, seed) with
    its success and failure cause. Small enough to commit beside a study (``figures/*_trials.csv``), so that its
    paired tests (`paired_from_trials`) can be rerun without the trained policies. `results`: the CSVs of each
    cell folder to read (add ``results_pybullet.csv`` for the PyBullet evaluations written beside the MuJoCo one).
    `trials_per_task`: only each task's trials 0 … n − 1, as in `grid_table`."""
    from dtlib.eval.evaluate import read_results

    rows = [{"cell": name, **{k: r[k] for k in TRIAL_COLUMNS[1:]}} for name in names for csv in results
            for r in read_results(Path(root) / name / csv)
            if trials_per_task is None or int(r["trial"]) < int(trials_per_task)]
    return pd.DataFrame(rows, columns=list(TRIAL_COLUMNS))


def paired_from_trials(trials: pd.DataFrame, reference: str, names: Sequence[str],
                       alpha: float = 0.05) -> pd.DataFrame:
    """Each cell of `names` against the `reference` cell on the seeds both ran (exact McNemar, pooled over engines
    and tasks; `trials` as `trials_table` gives it): ``verdict`` is "A beats B", "B beats A" or "no measurable
    difference" at `alpha`."""
    from dtlib.eval.stats import mcnemar_exact

    missing = [c for c in TRIAL_COLUMNS[:5] if c not in trials.columns]
    if missing:
        raise ValueError(f"trials must have the columns {list(TRIAL_COLUMNS[:5])} (trials_table), missing {missing}")

    def outcomes(name: str) -> dict[tuple[str, str, int], bool]:
        g = trials[trials.cell == name]
        return {(e, t, int(s)): bool(v) for e, t, s, v in zip(g.engine, g.task, g.seed, g.success, strict=True)}

    ref = outcomes(reference)
    rows = []
    for name in names:
        got = outcomes(name) if name != reference else {}
        seeds = sorted(set(ref) & set(got))
        if not seeds:
            continue
        test = mcnemar_exact([got[k] for k in seeds], [ref[k] for k in seeds])
        verdict = "no measurable difference"
        if test.pvalue < alpha:
            verdict = f"{name} beats {reference}" if test.a_only > test.b_only else f"{reference} beats {name}"
        rows.append({"cell": name, "reference": reference, "paired_seeds": len(seeds), "cell_only": test.a_only,
                     "reference_only": test.b_only, "p": test.pvalue, "verdict": verdict})
    return pd.DataFrame(rows, columns=["cell", "reference", "paired_seeds", "cell_only", "reference_only", "p",
                                       "verdict"])


def paired_to(root: str | os.PathLike, reference: str, names: Sequence[str], alpha: float = 0.05) -> pd.DataFrame:
    """Each cell of `names` against the `reference` cell on the same seeds (exact McNemar, pooled over tasks):
    `paired_from_trials` of the cells' results under `root`."""
    return paired_from_trials(trials_table(root, [reference, *names]), reference, names, alpha)


def _cmd_ablations(args: argparse.Namespace) -> int:
    from dtlib.core.paths import data_dir

    preset = get_preset(args.preset)
    root = Path(args.out) if args.out else data_dir(preset.name) / "ablations" / args.grid
    data = args.data or data_dir(preset.name) / "hybrid.txt"
    table = run_grid(args.grid, preset, data, root, tasks=args.tasks, trials=args.trials, envs=args.envs,
                     workers=args.workers, progress=True, threads=args.threads)
    print(table[table.task == "average"].to_string(index=False))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("ablations", help="train and evaluate an ablation grid (resumable)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", default="design", help=f"one of {tuple(GRIDS)}")
    p.add_argument("--preset", default="cpu", choices=list(PRESET_NAMES))
    p.add_argument("--data", default=None, help="episode folder or manifest (default data/<preset>/hybrid.txt)")
    p.add_argument("--out", default=None, help="grid folder (default data/<preset>/ablations/<grid>)")
    p.add_argument("--tasks", default="all", help="task names, comma-separated, or 'all'")
    p.add_argument("--trials", type=int, default=30, help="MuJoCo trials per task per cell")
    p.add_argument("--envs", type=int, default=4, help="episodes side by side per evaluation process")
    p.add_argument("--workers", type=int, default=1, help="evaluation processes")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads while training")
    p.set_defaults(func=_cmd_ablations)

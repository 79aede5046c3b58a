"""The paper's two results tables at the best recipe measured so far (issue 15 item 6; docs/TRAINING.md §40).

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/main_tables.py [--rows act,hsa_only,...] [--table-only]

Notebook 07 builds the tables from the cpu preset as it stands: the exact expert's demonstrations on the kinematic
gel, the random RGB trunk, a plain mean over the chunk. Sessions 7–17 found a recipe that does better, and every
part of it is an input a deployed policy also has (docs/TRAINING.md §20, §26, §36): the touch-guided expert's
demonstrations with DART noise on the elastic gel (``data/cpu_touch_elastic``, made as
``scripts/experiments/elastic_gel_policies.py`` says), the in-domain fine RGB trunk and the frozen tactile W_φ
pretrained on that data (``scripts/experiments/fit_aux.py`` names the commands), the first chunk step weighted 20×,
bf16. This script trains every trainable row of the tables with that recipe at training seed 0 (`act` and
`act_tactile` are the ``fit_aux.py`` cells of the same recipe, reused with their trials; `dream_only` starts its
Stage 2 from that `act_tactile`, `full` from this script's `hsa_only`, as `train_variants` does) and evaluates each
with chunk execution on the issue's minimum, 50 MuJoCo and 25 PyBullet seeds a task, beside the exact expert.
The fit auxiliary (§38) is left out: its gain is not settled. The baselines' action heads ignore the first-step
weight (they do not regress the chunk with ℓ1). Resumable: a finished training is skipped and a trial already in
the results CSV is not rerun. Writes ``figures/07_main_mujoco.csv``, ``07_main_pybullet.csv`` (`success_table`),
``07_main_paired.csv`` (exact McNemar on the paired seeds, the paper's ordering), ``07_main_summary.csv`` and
``07_main_training.csv`` (each row's stages: steps, wall seconds, last validation losses) and ``07_main_trials.csv``
(every trial, so that the paired tests can be rerun without the checkpoints).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import EXPERIMENTS  # noqa: E402
from fit_aux import CELLS, DATA, RECIPE, WORLD_MODEL  # noqa: E402

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402
from dtlib.eval import evaluate as E  # noqa: E402
from dtlib.eval import tables  # noqa: E402
from dtlib.eval.offline import final_checkpoint  # noqa: E402
from dtlib.policies.tda import TRAINABLE  # noqa: E402
from dtlib.train.policy import STAGE2_INIT, train_policy  # noqa: E402

FOLDER = EXPERIMENTS / "main_tables"
RESULTS = FOLDER / "results.csv"  # every trial of every row, both engines
TRIALS = {"mujoco": 50, "pybullet": 25}  # per task: the minimum on the cpu preset
TRIAL_COLUMNS = ["policy", "inference", "engine", "task", "seed", "success", "failure"]  # of 07_main_trials.csv
REUSED = {"act": CELLS["act"][0], "act_tactile": CELLS["base"][0]}  # rows that are fit_aux.py cells (same recipe)
ORDER = ["full (chunk)", "dream_only (chunk)", "hsa_only (chunk)", "act_tactile (chunk)", "act (chunk)"]
PAIRS = ([("expert", "full (chunk)")] + list(zip(ORDER[:-1], ORDER[1:], strict=True))
         + [("full (chunk)", "act (chunk)"), ("dream_only (chunk)", "act_tactile (chunk)"),
            ("full (chunk)", "hsa_only (chunk)"), ("dream_only (chunk)", "act (chunk)"),
            ("oracle (chunk)", "act (chunk)"), ("act (chunk)", "diffusion (chunk)"),
            ("act (chunk)", "flow (chunk)")])  # (A, B): the paper's ordering, then each Stage 2 against its own
# Stage 1, the best row and the oracle against act, the baselines against act


def preset():
    """The cpu preset with the recipe's model and training fields (as a `fit_aux.py` cell applies them)."""
    return A.Cell("main_tables", model=RECIPE["model"], train=RECIPE["train"]).preset(get_preset("cpu"))


def run_folder(variant: str):
    """Where `variant`'s training run lives (a reused cell's, or this script's)."""
    return EXPERIMENTS / REUSED[variant] / "run" if variant in REUSED else FOLDER / variant


def seed_results() -> None:
    """Start the results CSV from the reused cells' trials (the same checkpoints, the same seeds)."""
    if RESULTS.is_file():
        return
    FOLDER.mkdir(parents=True, exist_ok=True)
    parts = [pd.read_csv(EXPERIMENTS / cell / csv) for cell in REUSED.values()
             for csv in ("results.csv", "results_pybullet.csv") if (EXPERIMENTS / cell / csv).is_file()]
    tmp = RESULTS.with_suffix(".tmp")
    pd.concat(parts, ignore_index=True).to_csv(tmp, index=False)
    os.replace(tmp, RESULTS)


def train(variant: str) -> None:
    """Train `variant`'s row (skipped when finished; a reused cell is never retrained here)."""
    if variant not in REUSED:
        init = run_folder(STAGE2_INIT[variant]) if variant in STAGE2_INIT else None
        train_policy(variant, preset(), DATA, run_folder(variant), init=init, world_model=WORLD_MODEL, progress=True,
                     threads=2)


def evaluate(variant: str, engine: str) -> None:
    """The row's trials on `engine` not yet in the results CSV (``"expert"``: the exact expert)."""
    policy = "expert" if variant == "expert" else final_checkpoint(run_folder(variant))
    E.evaluate(policy, engine, "all", trials=TRIALS[engine], seed=0, out=RESULTS, preset="cpu", workers=2,
               **({} if variant == "expert" else {"inference": "chunk", "envs": 4, "progress": True}))


def training_table() -> pd.DataFrame:
    """Each trained row's stages: steps, logged wall seconds and the last validation losses (``log.csv``)."""
    out = []
    for v in TRAINABLE:
        for log in sorted(run_folder(v).glob("stage*/log.csv")):
            val = pd.read_csv(log)
            val = val[val.split == "val"].iloc[-1]
            start = STAGE2_INIT[v] if log.parent.name == "stage2" and v in STAGE2_INIT else ""  # whose Stage 1
            out.append({"row": v, "stage": log.parent.name, "from": start, "steps": int(val.step),
                        "wall_s": round(val.wall_s),
                        **{f"val_{k}": round(float(val[k]), 4) for k in ("loss", "l1", "kl", "hsa", "world")
                           if pd.notna(val[k])}})
    return pd.DataFrame(out)


def write_tables() -> None:
    results = pd.DataFrame(E.read_results(RESULTS))
    summary = E.summarise(results)
    fig = ROOT / "figures"
    have = set(zip(summary.engine, summary.policy, summary.inference, strict=True))
    if (committed := fig / "07_main_summary.csv").is_file():
        old = pd.read_csv(committed)
        if lost := sorted(set(zip(old.engine, old.policy, old.inference, strict=True)) - have):
            print(f"figures/07_main_*.csv not rewritten: the committed rows {lost} have no trials in {RESULTS} "
                  f"(a partial rerun on another machine would drop them)", flush=True)
            return
    training_table().to_csv(fig / "07_main_training.csv", index=False)
    results[TRIAL_COLUMNS].to_csv(fig / "07_main_trials.csv", index=False)  # every trial: the tests can be rerun
    summary.drop(columns=["checkpoint"]).to_csv(fig / "07_main_summary.csv", index=False)
    main = summary[summary.inference.isin(["chunk", "scripted"])]
    rows = {}
    for engine in TRIALS:
        table = tables.success_table(main, engine)
        table.to_csv(fig / f"07_main_{engine}.csv")
        print(table.to_string())
        rows[engine] = set(table.index)
    paired = pd.concat([tables.paired_table(results, e, [p for p in PAIRS if set(p) <= rows[e]]) for e in TRIALS],
                       ignore_index=True)
    paired.to_csv(fig / "07_main_paired.csv", index=False)
    print(paired.to_string(index=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default=",".join(TRAINABLE), help=f"trainable rows, in order ({', '.join(TRAINABLE)})")
    ap.add_argument("--engines", default="mujoco,pybullet", help="engines to evaluate on, in order")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    args = ap.parse_args()
    rows = [r for r in args.rows.split(",") if r]
    engines = [e for e in args.engines.split(",") if e]
    if bad := [r for r in rows if r not in TRAINABLE]:
        ap.error(f"--rows: unknown {bad}; expected some of {list(TRAINABLE)}")
    if bad := [e for e in engines if e not in TRIALS]:
        ap.error(f"--engines: unknown {bad}; expected some of {list(TRIALS)}")
    if not args.table_only:
        missing = [v for v in REUSED if v in rows and not (run_folder(v) / "stage1").is_dir()]
        if missing:
            raise SystemExit(f"{missing}: train them first with scripts/experiments/fit_aux.py --cells act,base")
        seed_results()
        for v in ["expert", *(v for v in TRAINABLE if v in rows)]:  # each row trained, then on the first engine
            if v != "expert":
                train(v)
            evaluate(v, engines[0])
        for engine in engines[1:]:
            for v in ["expert", *(v for v in TRAINABLE if v in rows)]:
                evaluate(v, engine)
    write_tables()


if __name__ == "__main__":
    main()

"""Is Stage 2's gain the dream's or the extra training's? A budget control (docs/TRAINING.md §42; §41 item 1).

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/stage2_control.py [--seeds 0,1] [--table-only]

§40 found `dream_only` beating its own Stage 1 (`act_tactile`) 14–4 in MuJoCo, and losing 2–6 on PyBullet. Its
Stage 2 also trains the decoder on the action loss for 800 more steps, so the gain may be the extra training's.
Per training seed this script compares four rows, all on the same 50 MuJoCo and 25 PyBullet seeds a task:

* ``act_tactile``: the Stage-1 checkpoint (``fit_aux.py``'s cell `base` at that seed);
* ``dream_only``: its Stage 2 (seed 0: ``main_tables.py``'s row; other seeds trained here), Think–Dream–Act at each
  query;
* ``dream_only (chunk, draft)``: the same checkpoint deployed on its THINK pass alone (`think_only`): what the
  dream adds at inference, given Stage 2's decoder;
* ``stage2_no_dream``: Stage 2's schedule and steps from the same Stage 1 on Stage 1's loss alone
  (`TrainConfig.stage2_dream=False`: no F_η, no L_W, the draft): the extra training without the dream.

The recipe is ``main_tables.py``'s (fit_aux.py's `RECIPE`). Resumable: a finished training is skipped and a trial
already in a results CSV is not rerun. Writes ``figures/07_stage2_control.csv`` (each row's successes per engine
and training seed with Wilson 95 % intervals) and ``figures/07_stage2_control_paired.csv`` (exact McNemar per seed
and engine, and over the seeds and engines pooled), ``figures/07_stage2_control_trials.csv`` (every trial) and
``figures/07_stage2_control_rebuild.csv`` (each Stage 1 trained here against the committed trials of the same
``fit_aux.py`` cell: what retraining on another machine moves).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import EXPERIMENTS  # noqa: E402
from fit_aux import CELLS, DATA, RECIPE, WORLD_MODEL, key, retrained  # noqa: E402
from main_tables import FOLDER as MAIN  # noqa: E402
from main_tables import RESULTS as MAIN_RESULTS  # noqa: E402
from main_tables import TRIAL_COLUMNS, TRIALS  # noqa: E402

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402
from dtlib.eval import evaluate as E  # noqa: E402
from dtlib.eval import tables  # noqa: E402
from dtlib.eval.offline import final_checkpoint  # noqa: E402
from dtlib.eval.stats import wilson  # noqa: E402
from dtlib.train.policy import train_policy  # noqa: E402

FOLDER = EXPERIMENTS / "stage2_control"
ROWS = ("act_tactile", "dream_only", "dream_only_draft", "stage2_no_dream")  # per training seed, in table order
LABELS = {"act_tactile": "act_tactile (chunk)", "dream_only": "dream_only (chunk)",
          "dream_only_draft": "dream_only (chunk, draft)", "stage2_no_dream": "stage2_no_dream (chunk)"}
PAIRS = (("dream_only", "act_tactile"), ("stage2_no_dream", "act_tactile"), ("dream_only", "stage2_no_dream"),
         ("dream_only", "dream_only_draft"), ("dream_only_draft", "stage2_no_dream"))  # (A, B)


def preset(seed: int, dream: bool = True):
    """The recipe at training `seed` (`dream=False`: the budget control's Stage 2)."""
    train = {**RECIPE["train"], **({"seed": seed} if seed else {}), **({} if dream else {"stage2_dream": False})}
    return A.Cell("stage2_control", model=RECIPE["model"], train=train).preset(get_preset("cpu"))


def stage1(seed: int) -> Path:
    """The Stage-1 run (`act_tactile`) at `seed`: fit_aux.py's cell `base`."""
    return EXPERIMENTS / CELLS[key("base", seed)][0] / "run"


def run_folder(row: str, seed: int) -> Path:
    if row == "act_tactile":
        return stage1(seed)
    if row in ("dream_only", "dream_only_draft"):
        return MAIN / "dream_only" if seed == 0 else FOLDER / f"dream_only_seed{seed}"
    return FOLDER / f"{row}_seed{seed}"


def results_csv(row: str, seed: int, engine: str) -> Path:
    """Where the row's trials on `engine` are (seed 0's Stage 1 and dream_only: main_tables.py's results)."""
    if seed == 0 and row in ("act_tactile", "dream_only"):
        return MAIN_RESULTS
    if row == "act_tactile":  # fit_aux.py's files
        return stage1(seed).parent / ("results.csv" if engine == "mujoco" else "results_pybullet.csv")
    return FOLDER / f"{row}_seed{seed}" / "results.csv"


def train(row: str, seed: int) -> None:
    if row in ("dream_only", "stage2_no_dream") and not (seed == 0 and row == "dream_only"):
        train_policy("dream_only", preset(seed, dream=row == "dream_only"), DATA, run_folder(row, seed),
                     init=stage1(seed), world_model=WORLD_MODEL, progress=True, threads=2)


def evaluate(row: str, seed: int, engine: str) -> None:
    E.evaluate(final_checkpoint(run_folder(row, seed)), engine, "all", trials=TRIALS[engine], seed=0,
               out=results_csv(row, seed, engine), preset="cpu", workers=2, inference="chunk", envs=4, progress=True,
               think_only=row == "dream_only_draft")


def trials(seeds: list[int]) -> pd.DataFrame:
    """Every trial of the rows at `seeds` that ran: the results CSVs' rows with ``policy`` the row's name and
    ``train_seed``."""
    out = []
    for s in seeds:
        for row in ROWS:
            for engine in TRIALS:
                path = results_csv(row, s, engine)
                if not path.is_file():
                    continue
                df = pd.DataFrame(E.read_results(path))
                policy, inference = LABELS[row].rstrip(")").split(" (")
                want = "dream_only" if row in ("dream_only_draft", "stage2_no_dream") else policy
                df = df[(df.engine == engine) & (df.policy == want) & (df.inference == inference)]
                if len(df):
                    out.append(df.assign(policy=row, inference="chunk", train_seed=s))
    return pd.concat(out, ignore_index=True)


def write_tables(seeds: list[int]) -> None:
    rows = trials(seeds)
    rows[["train_seed", *TRIAL_COLUMNS]].to_csv(ROOT / "figures" / "07_stage2_control_trials.csv", index=False)
    rates = []
    for (engine, s, row), g in rows.groupby(["engine", "train_seed", "policy"], sort=False):
        lo, hi = wilson(int(g.success.sum()), len(g))
        per_task = g.groupby("task", sort=False).success.sum().astype(int)
        rates.append({"engine": engine, "train_seed": s, "row": LABELS[row], "successes": int(g.success.sum()),
                      "trials": len(g), "wilson_lo": round(lo, 4), "wilson_hi": round(hi, 4),
                      **{f"{t}": int(k) for t, k in per_task.items()}})
    fig = ROOT / "figures"
    pd.DataFrame(rates).to_csv(fig / "07_stage2_control.csv", index=False)
    print(pd.DataFrame(rates).to_string(index=False))
    paired = []
    scopes = [(f"{e}, training seed {s}", rows[(rows.engine == e) & (rows.train_seed == s)])
              for s in seeds for e in TRIALS]
    scopes += [(f"{e}, training seeds {', '.join(map(str, seeds))}", rows[rows.engine == e]) for e in TRIALS]
    scopes += [(f"both engines, training seeds {', '.join(map(str, seeds))}", rows)]
    for scope, sub in scopes:  # a pooled scope counts each (engine, training seed, task, seed) as its own item
        sub = sub.assign(seed=sub.engine + "/" + sub.train_seed.astype(str) + "/" + sub.seed.astype(str),
                         engine="pooled")
        have = set(sub.policy)
        pairs = [(f"{a} (chunk)", f"{b} (chunk)") for a, b in PAIRS if {a, b} <= have]
        if pairs:
            paired.append(tables.paired_table(sub, "pooled", pairs).assign(engine=scope))
    paired = pd.concat(paired, ignore_index=True)
    paired.to_csv(fig / "07_stage2_control_paired.csv", index=False)
    print(paired.to_string(index=False))
    rebuilt = rebuild_table(seeds)
    if len(rebuilt):
        rebuilt.to_csv(fig / "07_stage2_control_rebuild.csv", index=False)
        print(rebuilt.to_string(index=False))


def rebuild_table(seeds: list[int]) -> pd.DataFrame:
    """Each Stage 1 trained on this machine against the committed trials of the same ``fit_aux.py`` cell
    (`fit_aux.retrained`: what retraining on another machine moves, docs/TRAINING.md §42)."""
    return retrained([key("base", s) for s in seeds])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1", help="training seeds, in order (fit_aux.py's `base` cell must exist)")
    ap.add_argument("--engines", default="mujoco,pybullet", help="engines to evaluate on, in order")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    engines = [e for e in args.engines.split(",") if e]
    if bad := [e for e in engines if e not in TRIALS]:
        ap.error(f"--engines: unknown {bad}; expected some of {list(TRIALS)}")
    if missing := [s for s in seeds if not (stage1(s) / "stage1").is_dir()]:
        ap.error(f"--seeds {missing}: no Stage 1; run scripts/experiments/fit_aux.py --cells "
                 f"{','.join(key('base', s) for s in missing)} first")
    if not args.table_only:
        for engine in engines:
            for s in seeds:
                for row in ROWS:
                    train(row, s)
                    evaluate(row, s, engine)
    write_tables(seeds)


if __name__ == "__main__":
    main()

"""The expert's two contact searches paired on the same seeds (docs/TRAINING.md §26, §30).

`dtlib.sim.expert.Expert._contact_search` sweeps a spiral around the estimate; `Expert._touch_search`
(`ExpertConfig.touch`) reads the fit's direction from the support's centre of pressure under the held object (away
from it on a hole, towards it on a shaft). Both act on a fixture estimate with a per-episode error of `--sigma` mm.

It prints, per task, successes on the seeds of the dataset's first `--trials` attempts for the spiral and for this
search, paired (exact McNemar):

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/touch_search.py --sigma 2 --trials 20 \\
        --out figures/02_touch_search_paired.csv
"""

from __future__ import annotations

import argparse

import pandas as pd

from dtlib.core.config import get_preset
from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed
from dtlib.eval.closed_loop import run_trial
from dtlib.eval.perception_probe import INSERTION_TASKS
from dtlib.eval.stats import mcnemar_exact
from dtlib.policies.registry import make_policy


def outcomes(task: str, sigma_mm: float, trials: int, touch: bool) -> list[bool]:
    policy = make_policy("expert", "cpu", fixture_sigma_mm=sigma_mm, search=True, touch=touch)
    cfg = get_preset("cpu")
    return [run_trial(policy, task, attempt_seed(0, task, i), cfg, engine="mujoco", render=False)[0].success
            for i in range(trials)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigma", type=float, default=2.0, help="σ of the fixture estimate's error per axis, mm")
    ap.add_argument("--trials", type=int, default=20, help="seeds per task")
    ap.add_argument("--out", default="", help="also write the table to this CSV")
    args = ap.parse_args()
    rows = []
    for task in INSERTION_TASKS:
        spiral, touch = (outcomes(task, args.sigma, args.trials, t) for t in (False, True))
        rows.append((task, spiral, touch))
    table = []
    for task, spiral, touch in rows + [("pooled", sum((r[1] for r in rows), []), sum((r[2] for r in rows), []))]:
        m = mcnemar_exact(touch, spiral)
        table.append({"sigma_mm": args.sigma, "task": task, "trials": len(spiral), "spiral_successes": sum(spiral),
                      "touch_successes": sum(touch), "touch_only": m.a_only, "spiral_only": m.b_only,
                      "mcnemar_exact_p": round(m.pvalue, 4)})
    table = pd.DataFrame(table)
    print(table.to_string(index=False))
    if args.out:
        write_table_atomic(table, args.out)


if __name__ == "__main__":
    main()

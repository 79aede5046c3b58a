"""`act_tactile` on demonstrations whose touch is rendered on the elastic gel (docs/TRAINING.md §36; §35 item 1).

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/elastic_gel_policies.py [--seeds 0] [--table-only]

The data is `data/cpu_touch` regenerated with the gel's elastic shear and normal response (`generate --gel
shear+normal`, same seeds and flags, so the same trajectories and camera frames; only the tactile maps differ):

    python -m dtlib generate --engine mujoco --task all --episodes 100 --seed 0 --preset cpu \\
        --out data/cpu_touch_elastic --workers 2 --dart-sigma-mm 5 --expert-sigma-mm 5,2 --expert-search touch \\
        --gel shear+normal                                  # then --engine pybullet --episodes 25
    python -m dtlib hybrid --sim data/cpu_touch_elastic --real data/cpu_touch_elastic \\
        --out data/cpu_touch_elastic/hybrid.json

Each cell is `act_tactile` with the recipe of the kinematic-gel cells of TRAINING §30 (the fine in-domain trunk, the
first chunk step weighted 20×, bf16) and the same frozen tactile W_φ (`data/cpu_dart/world_model_tactile`), so the
gel of the demonstrations, and of the deployment (`closed_loop.deployed_preset`), is the one difference. Evaluated
on the 50 MuJoCo and 25 PyBullet seeds a task of those cells. Writes ``figures/07_elastic_gel.csv`` (`study_table`
per engine: the new cells, `act_tactile` and `act` on the kinematic gel's data) and
``figures/07_elastic_gel_paired.csv`` (exact McNemar on the shared seeds, both engines pooled and apart).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import EXPERIMENTS, RECIPE  # noqa: E402

from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402

DATA = "data/cpu_touch_elastic/hybrid.txt"
KINEMATIC = ("act_tactile_touchdata_trunkfine_bf16_w20", "act_touchdata_trunkfine_bf16_w20")  # §30's cells
RESULTS = {"mujoco": ("results.csv", 50), "pybullet": ("results_pybullet.csv", 25)}


def cell(seed: int) -> A.Cell:
    """`act_tactile` on the elastic gel's demonstrations at training seed `seed`."""
    suffix = f"_seed{seed}" if seed else ""
    return A.Cell(f"act_tactile_touchdata_elastic_trunkfine_bf16_w20{suffix}", "act_tactile", model=RECIPE["model"],
                  train={**RECIPE["train"], **({"seed": seed} if seed else {})})


def evaluate_pybullet(name: str) -> None:
    """The cell's 25 PyBullet seeds a task beside its MuJoCo results (resumable)."""
    from dtlib.eval.evaluate import evaluate
    from dtlib.eval.offline import final_checkpoint

    out, trials = RESULTS["pybullet"]
    evaluate(final_checkpoint(EXPERIMENTS / name / "run"), "pybullet", "all", trials=trials, seed=0,
             out=EXPERIMENTS / name / out, preset="cpu", inference="chunk", envs=4, workers=2, progress=True)


def write_tables(names: list[str]) -> pd.DataFrame:
    """The committed CSVs over the cells of `names` and the kinematic-gel ones; returns the study table."""
    cells = [n for n in names if (EXPERIMENTS / n / "results.csv").is_file()] + list(KINEMATIC)
    study = pd.concat([A.study_table(EXPERIMENTS, [n for n in cells if (EXPERIMENTS / n / csv).is_file()], "cpu",
                                     results=csv).assign(engine=engine)
                       for engine, (csv, _) in RESULTS.items()], ignore_index=True)
    out = ROOT / "figures" / "07_elastic_gel.csv"
    study.to_csv(out, index=False)
    trials = A.trials_table(EXPERIMENTS, cells, results=tuple(csv for csv, _ in RESULTS.values()))
    paired = []
    for scope, rows in (("both", trials), *((e, trials[trials.engine == e]) for e in RESULTS)):
        for ref in KINEMATIC:
            paired.append(A.paired_from_trials(rows, ref, [n for n in cells if n not in KINEMATIC]).assign(
                engines=scope))
    paired = pd.concat(paired, ignore_index=True)
    paired.to_csv(out.with_name(out.stem + "_paired.csv"), index=False)
    print(study[["engine", "cell", "expert", "successes", "trials", "failures"]].to_string(index=False))
    print(paired.to_string(index=False))
    return study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="training seeds (comma-separated)")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    args = ap.parse_args()
    cells = [cell(int(s)) for s in args.seeds.split(",") if s]
    if not args.table_only:
        for c in cells:
            record = A.run_cell(c, "cpu", DATA, EXPERIMENTS, trials=RESULTS["mujoco"][1], workers=2, threads=2,
                                world_model="data/cpu_dart/world_model_tactile", progress=True, gain=True)
            print(f"{c.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
            evaluate_pybullet(c.name)
    write_tables([c.name for c in cells])


if __name__ == "__main__":
    main()

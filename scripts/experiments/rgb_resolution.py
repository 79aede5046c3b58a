"""The fine RGB trunk at the renders' own 72×128 instead of 36×64 (docs/TRAINING.md §42; the lever §21–25 left open).

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/rgb_resolution.py [--pybullet] [--table-only]

§22's probe: a frozen random trunk read at 72×128 halves the peg's wrist error at the approach (5.2 → 2.7 mm) and
changes USB and the gear little; at that size the policy reads 3.6× as many RGB tokens. Here the in-domain fine trunk
is pretrained at 72×128 with `pretrain-rgb`'s recipe (``--fine-mm 3``, the same data ``data/cpu_touch_elastic``)
and `act` is trained on it with ``fit_aux.py``'s recipe (first step 20×, bf16, training seed 0). Its trials are
paired with ``fit_aux.py``'s `act` cell (the 36×64 trunk) on the same 50 MuJoCo seeds a task (``--pybullet``: and
25 PyBullet seeds a task). Resumable. Writes ``figures/07_rgb_resolution.csv`` (`study_table` per engine),
``07_rgb_resolution_paired.csv`` (exact McNemar), ``07_rgb_resolution_trials.csv`` and
``07_rgb_resolution_trunk.csv`` (each trunk's held-out read-out of the fit offset from `pretrain-rgb`'s summary).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import EXPERIMENTS  # noqa: E402
from elastic_gel_policies import RESULTS, evaluate_pybullet  # noqa: E402
from fit_aux import CELLS, DATA, RECIPE, WORLD_MODEL, D  # noqa: E402

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402
from dtlib.train.rgb_pretrain import SUMMARY_FILE, RGBPretrainConfig, pretrain_rgb  # noqa: E402

HW = (72, 128)  # the renders' own size (SimConfig.image_hw of the cpu preset)
TRUNKS = {(36, 64): f"{D}/rgb_trunk_fine", HW: f"{D}/rgb_trunk_fine_72x128"}  # input size → trunk folder
REFERENCE = CELLS["act"][0]  # fit_aux.py's `act` (the 36×64 fine trunk)
CELL = A.Cell(f"{REFERENCE}_72x128", "act", model={"rgb_weights": f"{TRUNKS[HW]}/resnet18.pt", "rgb_image_hw": HW},
              train=RECIPE["train"])
FINE_MM = 3.0  # pretrain-rgb --fine-mm of the reference trunk


def pretrain() -> None:
    """The 72×128 fine trunk (skipped when its folder holds the same recipe's weights)."""
    cpu = get_preset("cpu")
    pretrain_rgb(replace(cpu, model=replace(cpu.model, rgb_image_hw=HW)), DATA, TRUNKS[HW],
                 RGBPretrainConfig(fine_mm=FINE_MM), threads=2)


def trunk_table() -> pd.DataFrame:
    """Each trunk's held-out read-out (xy RMS, mm, per engine and task) and its pretraining wall time."""
    out = []
    for hw, folder in TRUNKS.items():
        summary = json.loads((ROOT / folder / SUMMARY_FILE).read_text())
        for engine, tasks in summary["held_out"].items():
            for task, s in tasks.items():
                out.append({"rgb_image_hw": f"{hw[0]}x{hw[1]}", "engine": engine, "task": task,
                            **{k: round(s[k], 2) for k in ("wrist_xy_rms_mm", "tpv_xy_rms_mm")},
                            "train_s": summary["train_s"]})
    return pd.DataFrame(out)


def write_tables() -> None:
    names = [REFERENCE, CELL.name]
    fig = ROOT / "figures"
    engines = {e: csv for e, (csv, _) in RESULTS.items() if all((EXPERIMENTS / n / csv).is_file() for n in names)}
    study = pd.concat([A.study_table(EXPERIMENTS, names, "cpu", results=csv).assign(engine=e)
                       for e, csv in engines.items()], ignore_index=True)
    study.to_csv(fig / "07_rgb_resolution.csv", index=False)
    trials = A.trials_table(EXPERIMENTS, names, results=tuple(engines.values()))
    trials.to_csv(fig / "07_rgb_resolution_trials.csv", index=False)
    paired = pd.concat([A.paired_from_trials(trials[trials.engine == e], REFERENCE, [CELL.name]).assign(engines=e)
                        for e in sorted(set(trials.engine))], ignore_index=True)
    paired.to_csv(fig / "07_rgb_resolution_paired.csv", index=False)
    trunks = trunk_table()
    trunks.to_csv(fig / "07_rgb_resolution_trunk.csv", index=False)
    print(trunks.to_string(index=False))
    print(study[["engine", "cell", "successes", "trials", "failures"]].to_string(index=False))
    print(paired.to_string(index=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pybullet", action="store_true", help="also evaluate on the PyBullet twin")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    args = ap.parse_args()
    if not (EXPERIMENTS / REFERENCE / "results.csv").is_file():
        ap.error(f"no {REFERENCE}: run scripts/experiments/fit_aux.py --cells act first")
    if not args.table_only:
        pretrain()
        record = A.run_cell(CELL, "cpu", DATA, EXPERIMENTS, trials=RESULTS["mujoco"][1], workers=2, threads=2,
                            world_model=WORLD_MODEL, progress=True, gain=True)
        print(f"{CELL.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
        if args.pybullet:
            evaluate_pybullet(CELL.name)
    write_tables()


if __name__ == "__main__":
    main()

"""The fine RGB trunk at the renders' own 72×128 instead of 36×64 (docs/TRAINING.md §42; the lever §21–25 left open).

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/rgb_resolution.py [--seeds 0,1] [--pybullet] [--table-only]

§22's probe: a frozen random trunk read at 72×128 halves the peg's wrist error at the approach (5.2 → 2.7 mm) and
changes USB and the gear little; at that size the policy reads 3.6× as many RGB tokens. Here the in-domain fine trunk
is pretrained at 72×128 with `pretrain-rgb`'s recipe (``--fine-mm 3``, the same data ``data/cpu_touch_elastic``)
and `act` is trained on it with ``fit_aux.py``'s recipe (first step 20×, bf16) at each training seed of ``--seeds``.
Its trials are paired with ``fit_aux.py``'s `act` cell at the same training seed (the 36×64 trunk, trained on the
same machine first) on the same 50 MuJoCo seeds a task (``--pybullet``: and 25 PyBullet seeds a task), per seed and
pooled over the seeds (`fit_aux.pool_seeds`). Resumable. Writes ``figures/07_rgb_resolution.csv`` (`study_table`
per engine), ``07_rgb_resolution_paired.csv`` (exact McNemar), ``07_rgb_resolution_trials.csv`` and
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
from fit_aux import CELLS, DATA, RECIPE, WORLD_MODEL, D, key, pool_seeds  # noqa: E402

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402
from dtlib.train.rgb_pretrain import SUMMARY_FILE, RGBPretrainConfig, pretrain_rgb  # noqa: E402

HW = (72, 128)  # the renders' own size (SimConfig.image_hw of the cpu preset)
TRUNKS = {(36, 64): f"{D}/rgb_trunk_fine", HW: f"{D}/rgb_trunk_fine_72x128"}  # input size → trunk folder
FINE_MM = 3.0  # pretrain-rgb --fine-mm of the reference trunk
LABELS = ("act, 36x64 trunk", "act, 72x128 trunk")  # the pooled test's reference and other


def reference(seed: int) -> str:
    """fit_aux.py's `act` cell at training `seed` (the 36×64 fine trunk)."""
    return CELLS[key("act", seed)][0]


def cell(seed: int) -> A.Cell:
    """`act` on the 72×128 trunk at training `seed`, otherwise the reference's recipe."""
    return A.Cell(f"{reference(seed)}_72x128", "act", model={"rgb_weights": f"{TRUNKS[HW]}/resnet18.pt",
                                                             "rgb_image_hw": HW},
                  train={**RECIPE["train"], **({"seed": seed} if seed else {})})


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


def write_tables(seeds: list[int]) -> None:
    seeds = [s for s in seeds if all((EXPERIMENTS / n / "results.csv").is_file() for n in (reference(s),
                                                                                             cell(s).name))]
    names = [n for s in seeds for n in (reference(s), cell(s).name)]
    fig = ROOT / "figures"
    engines = {e: csv for e, (csv, _) in RESULTS.items() if all((EXPERIMENTS / n / csv).is_file() for n in names)}
    study = pd.concat([A.study_table(EXPERIMENTS, names, "cpu", results=csv).assign(engine=e)
                       for e, csv in engines.items()], ignore_index=True)
    study.to_csv(fig / "07_rgb_resolution.csv", index=False)
    trials = A.trials_table(EXPERIMENTS, names, results=tuple(engines.values()))
    trials.to_csv(fig / "07_rgb_resolution_trials.csv", index=False)
    paired = []
    for e in sorted(set(trials.engine)):
        rows = trials[trials.engine == e]
        paired += [A.paired_from_trials(rows, reference(s), [cell(s).name]).assign(engines=e) for s in seeds]
        if len(seeds) > 1:
            paired.append(pool_seeds(rows, [(s, reference(s), cell(s).name) for s in seeds], *LABELS).assign(
                engines=f"{e}, training seeds {', '.join(map(str, seeds))}"))
    paired = pd.concat(paired, ignore_index=True)
    paired.to_csv(fig / "07_rgb_resolution_paired.csv", index=False)
    trunks = trunk_table()
    trunks.to_csv(fig / "07_rgb_resolution_trunk.csv", index=False)
    print(trunks.to_string(index=False))
    print(study[["engine", "cell", "successes", "trials", "failures"]].to_string(index=False))
    print(paired.to_string(index=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="training seeds, in order (fit_aux.py's `act` cell must exist)")
    ap.add_argument("--pybullet", action="store_true", help="also evaluate on the PyBullet twin")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if missing := [reference(s) for s in seeds if not (EXPERIMENTS / reference(s) / "results.csv").is_file()]:
        ap.error(f"no {missing}: run scripts/experiments/fit_aux.py --cells "
                 f"{','.join(key('act', s) for s in seeds)} --mujoco-only first")
    if not args.table_only:
        pretrain()
        for s in seeds:
            c = cell(s)
            record = A.run_cell(c, "cpu", DATA, EXPERIMENTS, trials=RESULTS["mujoco"][1], workers=2, threads=2,
                                world_model=WORLD_MODEL, progress=True, gain=True)
            print(f"{c.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
            if args.pybullet:
                evaluate_pybullet(c.name)
    write_tables(seeds)


if __name__ == "__main__":
    main()

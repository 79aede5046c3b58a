"""Does an auxiliary read-out of the fit offset teach the policy to see the fit? (docs/TRAINING.md §38; §37 item 1)

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/fit_aux.py [--cells base,aux,act_aux] [--mujoco-only]
    MUJOCO_GL=egl .venv/bin/python scripts/experiments/fit_aux.py --table-only

§34–37 found that the trained policies steer the last centimetres by the cameras and correct as much of the fit's
offset as `act` does (correction gain about 0.4), whether or not they read touch. Here a linear head reads the
privileged fit offset (fixture − held object, `dtlib.models.batch.fit_offset`) back from the proprio token's encoder
output, weighted `fit_aux_weight` in the loss (`ModelConfig.fit_aux_weight`): the labels are used in training only,
the deployed policy reads what it always read. Every cell has the recipe of §36 (the fine in-domain trunk, the first
chunk step weighted 20×, bf16, training seed 0) on the touch expert's demonstrations rendered on the elastic gel,
with the trunk and the frozen tactile W_φ pretrained on that same data (`data/cpu_touch_elastic`, made as
`scripts/experiments/elastic_gel_policies.py` says, then `pretrain-world-model --data data/cpu_touch_elastic --out
data/cpu_touch_elastic/world_model_tactile --skip-forecaster` and `pretrain-rgb --data
data/cpu_touch_elastic/hybrid.txt --out data/cpu_touch_elastic/rgb_trunk_fine --fine-mm 3`). Each is evaluated on
the 50 MuJoCo and 25 PyBullet seeds a task of §36 (`--mujoco-only`: MuJoCo alone, as the training-seed-1 cells
were) and its correction gain recorded. A cell is a kind (`KINDS`: `base`, `aux`, `act`, `act_aux`) at a
training seed (`SEEDS`; key ``aux_seed2`` etc.); pairs are tested at each seed and pooled over the seeds that ran.
Resumable. Writes ``figures/07_fit_aux.csv`` (`study_table` per engine),
``figures/07_fit_aux_paired.csv`` (exact McNemar on the shared seeds, both engines pooled and apart, and each pair
pooled over its training seeds as one test), ``figures/07_fit_aux_trials.csv`` (every trial, to rerun the tests) and
``figures/07_fit_aux_readout.csv`` (`dtlib.eval.correction.fit_readout` of the cells with a fit head: how well it
reads the fit's lateral offset at the held-out approach steps).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pandas as pd  # noqa: E402
from data_size import EXPERIMENTS  # noqa: E402
from elastic_gel_policies import RESULTS, evaluate_pybullet  # noqa: E402

from dtlib.core.paths import ROOT  # noqa: E402
from dtlib.eval import ablations as A  # noqa: E402

D = "data/cpu_touch_elastic"
DATA, WORLD_MODEL = f"{D}/hybrid.txt", f"{D}/world_model_tactile"
RECIPE = dict(model={"rgb_weights": f"{D}/rgb_trunk_fine/resnet18.pt"},
              train={"first_action_weight": 20.0, "precision": "auto"})
WEIGHT = 1.0  # fit_aux_weight of the auxiliary cells: the read-out's MSE (features of about unit scale) beside ℓ1
KINDS = {  # kind → (cell name at training seed 0, variant, fit_aux_weight)
    "base": ("act_tactile_elastic_ownwm", "act_tactile", 0.0),
    "aux": ("act_tactile_elastic_ownwm_fitaux1", "act_tactile", WEIGHT),
    "act": ("act_elastic_ownwm", "act", 0.0),
    "act_aux": ("act_elastic_ownwm_fitaux1", "act", WEIGHT),
}
STEM = "07_fit_aux"  # the committed tables: figures/07_fit_aux*.csv
SEEDS = (0, 1, 2)  # training seeds a kind may run at: key ``kind`` (seed 0) or ``kind_seedS``, name ``…_seedS``


def key(kind: str, seed: int) -> str:
    """The `CELLS` key of `kind` at training `seed` (its cell name is the seed-0 name with the same suffix)."""
    return kind if seed == 0 else f"{kind}_seed{seed}"


CELLS = {key(k, s): (key(n, s), v, w, s) for s in SEEDS for k, (n, v, w) in KINDS.items()}  # key → (cell name,
# variant, fit_aux_weight, seed)
PAIRS = (("base", "aux"), ("act", "act_aux"), ("act", "base"), ("act", "aux"), ("base", "act_aux"))  # (reference,
# other) kinds: tested at every training seed both ran, and over those seeds pooled


def cell(key: str) -> A.Cell:
    """The cell of `key` (`CELLS`): the recipe at its training seed, plus the fit auxiliary at its weight."""
    name, variant, weight, seed = CELLS[key]
    model = {**RECIPE["model"], **({"fit_aux_weight": weight} if weight else {})}
    return A.Cell(name, variant, model=model, train={**RECIPE["train"], **({"seed": seed} if seed else {})})


def readout(name: str) -> pd.DataFrame:
    """`fit_readout` of the cell's trained policy (computed once, kept as ``fit_readout.csv`` in its folder)."""
    from dtlib.core.io import write_text_atomic
    from dtlib.eval.correction import fit_readout
    from dtlib.eval.offline import final_checkpoint
    from dtlib.policies import load_policy

    path = EXPERIMENTS / name / "fit_readout.csv"
    if not path.is_file():
        policy = load_policy(final_checkpoint(EXPERIMENTS / name / "run"), preset="cpu", inference="chunk")
        write_text_atomic(path, fit_readout(policy, DATA, "cpu").to_csv(index=False))
    return pd.read_csv(path).assign(cell=name)


def pool_seeds(trials: pd.DataFrame, pairs: list[tuple[int, str, str]], ref_label: str,
               other_label: str) -> pd.DataFrame:
    """Exact McNemar of each pair's second cell against its first over the training seeds as one test: `pairs` holds
    (training seed, reference cell, other cell); each seed's pair is relabelled `ref_label` / `other_label`, its trials
    counted as their own (engine, task, seed) items."""
    parts = []
    for s, ref, other in pairs:
        rows = trials[trials.cell.isin([ref, other])]
        parts.append(rows.assign(cell=rows.cell.map({ref: "reference", other: "other"}),
                                 engine=rows.engine + f"/train_seed{s}"))
    out = A.paired_from_trials(pd.concat(parts, ignore_index=True), "reference", ["other"])
    verdict = out.verdict.str.replace("other", other_label).str.replace("reference", ref_label)
    return out.assign(cell=other_label, reference=ref_label, verdict=verdict)


def pooled(trials: pd.DataFrame, names: dict[str, str], ref: str, other: str, seeds: list[int]) -> pd.DataFrame:
    """`pool_seeds` of kind `other` against `ref` over the training `seeds`, labelled by the seed-0 cell names."""
    return pool_seeds(trials, [(s, names[key(ref, s)], names[key(other, s)]) for s in seeds], KINDS[ref][0],
                      KINDS[other][0])


def retrained(keys: list[str]) -> pd.DataFrame:
    """Each cell of `keys` trained on this machine against the committed trials of the same cell
    (``figures/07_fit_aux_trials.csv``: the same recipe, data and training seed, trained on the machine that
    committed them), paired on the MuJoCo seeds both ran, with the CPU and the precision this machine's training
    recorded (`policy.json`'s provenance; "auto" resolves per CPU: `dtlib.train.precision`). Cells without
    local results or committed trials are left out (docs/TRAINING.md §42, §44)."""
    import json

    from dtlib.eval import evaluate as E
    from dtlib.eval.offline import final_checkpoint

    committed = pd.read_csv(ROOT / "figures" / "07_fit_aux_trials.csv")
    out = []
    for k in keys:
        name, _, _, seed = CELLS[k]
        here = EXPERIMENTS / name / "results.csv"
        before = committed[(committed.cell == name) & (committed.engine == "mujoco")]
        if not here.is_file() or before.empty:
            continue
        now = pd.DataFrame(E.read_results(here))
        now = now[now.engine == "mujoco"][list(before.columns[1:])]
        both = pd.concat([before.assign(cell="committed"), now.assign(cell="trained here")], ignore_index=True)
        saved = json.loads((final_checkpoint(EXPERIMENTS / name / "run") / "policy.json").read_text())
        host = (saved.get("provenance") or {}).get("host") or {}
        cpu = " ".join(str(v) for v in (host.get("cpu"), host.get("cpu_capability")) if v)
        out.append(A.paired_from_trials(both, "committed", ["trained here"]).assign(
            train_seed=seed, cell=name, committed_successes=int(before.success.sum()),
            here_successes=int(now.success.sum()), here_cpu=cpu, here_precision=saved["train"]["precision"]))
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def write_tables(keys: list[str], stem: str = STEM) -> pd.DataFrame:
    """The CSVs ``figures/<stem>*.csv`` over the cells of `keys` that have results; returns the study table. The
    committed stem (`STEM`) is not rewritten when a committed cell has no results here; another stem holds this
    machine's cells alone, beside the committed tables."""
    names = {k: CELLS[k][0] for k in keys if (EXPERIMENTS / CELLS[k][0] / "results.csv").is_file()}
    out = ROOT / "figures" / f"{stem}.csv"
    committed = out.with_name(out.stem + "_trials.csv")
    lost = sorted(set(pd.read_csv(committed).cell) - set(names.values())) if committed.is_file() else []
    if stem == STEM and lost:
        print(f"figures/{stem}*.csv not rewritten: the committed cells {lost} have no results in {EXPERIMENTS} "
              f"(a partial rerun on another machine would drop them; --stem writes them apart)", flush=True)
        return pd.DataFrame()
    study = pd.concat([A.study_table(EXPERIMENTS, [n for n in names.values() if (EXPERIMENTS / n / csv).is_file()],
                                     "cpu", results=csv).assign(engine=engine)
                       for engine, (csv, _) in RESULTS.items()], ignore_index=True)
    study.to_csv(out, index=False)
    trials = A.trials_table(EXPERIMENTS, list(names.values()), results=tuple(csv for csv, _ in RESULTS.values()))
    trials.to_csv(out.with_name(out.stem + "_trials.csv"), index=False)
    paired = []
    for ref, other in PAIRS:
        seeds = [s for s in SEEDS if key(ref, s) in names and key(other, s) in names]
        for s in seeds:
            engines = set(trials[trials.cell == names[key(ref, s)]].engine)
            engines &= set(trials[trials.cell == names[key(other, s)]].engine)
            scopes = (("both", trials), *((e, trials[trials.engine == e]) for e in sorted(engines)))
            for scope, rows in scopes[int(len(engines) < 2):]:  # "both" only where both engines ran
                paired.append(A.paired_from_trials(rows, names[key(ref, s)], [names[key(other, s)]]).assign(
                    engines=scope))
        if len(seeds) > 1:
            for scope, rows in (("both", trials), ("mujoco", trials[trials.engine == "mujoco"])):
                paired.append(pooled(rows, names, ref, other, seeds).assign(
                    engines=f"{scope}, training seeds {', '.join(map(str, seeds))}"))
    for kind in KINDS:  # one kind at two training seeds: how far seeds alone move a cell
        for s in [s for s in SEEDS[1:] if kind in names and key(kind, s) in names]:
            paired.append(A.paired_from_trials(trials[trials.engine == "mujoco"], names[kind],
                                               [names[key(kind, s)]]).assign(engines="mujoco"))
    paired = pd.concat(paired, ignore_index=True) if paired else pd.DataFrame()
    paired.to_csv(out.with_name(out.stem + "_paired.csv"), index=False)
    heads = [readout(n) for k, n in names.items() if CELLS[k][2] > 0]  # the cells with a fit head
    if heads:
        pd.concat(heads, ignore_index=True).to_csv(out.with_name(out.stem + "_readout.csv"), index=False)
        print(pd.concat(heads, ignore_index=True).to_string(index=False))
    print(study[["engine", "cell", "successes", "trials", "failures"]].to_string(index=False))
    print(paired.to_string(index=False))
    return study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="base,aux,act_aux", help=f"cells to run, in order ({', '.join(CELLS)})")
    ap.add_argument("--table-only", action="store_true", help="only rewrite the CSVs")
    ap.add_argument("--mujoco-only", action="store_true", help="leave the PyBullet evaluation out")
    ap.add_argument("--stem", default=STEM, help=f"write figures/STEM*.csv (default {STEM}, the committed tables; "
                                                 "another stem: this machine's cells alone)")
    ap.add_argument("--retrained", action="store_true", help="write figures/07_fit_aux_retrained.csv: the cells "
                                                             "trained here against their committed trials")
    args = ap.parse_args()
    keys = [k for k in args.cells.split(",") if k]
    unknown = [k for k in keys if k not in CELLS]
    if unknown:
        ap.error(f"--cells: unknown {unknown}; expected some of {list(CELLS)}")
    if not args.table_only:
        for k in keys:
            c = cell(k)
            record = A.run_cell(c, "cpu", DATA, EXPERIMENTS, trials=RESULTS["mujoco"][1], workers=2, threads=2,
                                world_model=WORLD_MODEL, progress=True, gain=True)
            print(f"{c.name}: train {record['train_s']} s, eval {record['eval_s']} s", flush=True)
            if not args.mujoco_only:
                evaluate_pybullet(c.name)
    write_tables(list(CELLS), args.stem)
    if args.retrained and len(table := retrained(list(CELLS))):
        table.to_csv(ROOT / "figures" / "07_fit_aux_retrained.csv", index=False)
        print(table.to_string(index=False))


if __name__ == "__main__":
    main()

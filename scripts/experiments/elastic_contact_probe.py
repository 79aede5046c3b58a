"""The contact probe on the kinematic gel and on the elastic ones, on the same rollouts (docs/TRAINING.md §32, §34).

`dtlib.tactile.elastic` adds to the twins' kinematic gel its deformation under the load it carries: the shear
(`SimConfig.gel_elastic_shear`, §32) and the normal response in the indentation (`gel_elastic_normal`, §34). They
change the observation, not the physics, so each of the touch expert's attempts (estimate 5 / 2 mm off, touch
search, DART 5 mm; `data/cpu_touch`'s expert) is rolled out once per gel model of `--gels` in MuJoCo, and
`dtlib.eval.contact_probe` reads the fit's direction from each:

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/elastic_contact_probe.py --episodes 30 --gels kinematic,shear \\
        --out figures/07_contact_probe_elastic.csv
    MUJOCO_GL=egl .venv/bin/python scripts/experiments/elastic_contact_probe.py --episodes 30 \\
        --gels kinematic,shear,shear+normal,normal --out figures/07_contact_probe_elastic_normal.csv
"""

from __future__ import annotations

import argparse

import pandas as pd

from dtlib.core.config import GEL_MODELS as GELS
from dtlib.core.config import with_gel
from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed, with_dart, with_expert
from dtlib.eval.contact_probe import KEYS, contact_frames, contact_probe
from dtlib.eval.trace import INSERTIONS
from dtlib.sim.rollout import run_expert_episode
from dtlib.sim.tasks import variants

SOURCES = ("tactile", "tactile_change", "shear_moments", "shear_change", "wrist_rgb")

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30, help="expert attempts per task")
    ap.add_argument("--gels", default="kinematic,shear,shear+normal", help=f"comma-separated models of {tuple(GELS)}")
    ap.add_argument("--out", required=True, help="CSV, one row per task, source and gel model")
    args = ap.parse_args()
    gels = [g for g in args.gels.split(",") if g]
    bad = [g for g in gels if g not in GELS]
    if bad:
        raise SystemExit(f"--gels: unknown models {bad}; choose from {tuple(GELS)}")
    base = with_dart(with_expert("cpu", 5.0, 2.0, "touch"), 5.0)
    presets = {gel: with_gel(base, gel) for gel in gels}  # the backend takes its gel from the preset
    rows = []
    for task in INSERTIONS:
        episodes: dict[str, list] = {g: [] for g in gels}
        for attempt in range(args.episodes):
            for gel in gels:
                arrays, meta = run_expert_episode(task, attempt_seed(0, task, attempt), presets[gel], "mujoco",
                                                  keep_failed=True)
                if arrays is not None:
                    episodes[gel].append(({k: arrays[k] for k in KEYS},
                                          {"task": task, "variant": meta.get("variant", "")}))
        clearance = min(v.clearance for v in variants(task))
        for gel in gels:
            for r in contact_probe(contact_frames(episodes[gel], clearance), sources=SOURCES):
                rows.append({**r, "gel": gel, "elastic_shear": GELS[gel][0], "elastic_normal": GELS[gel][1]})
    df = pd.DataFrame(rows)
    write_table_atomic(df, args.out)
    print(df.round(3).to_string(index=False))

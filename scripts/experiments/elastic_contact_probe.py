"""The contact probe with and without the gel's elastic shear, on the same rollouts (docs/TRAINING.md §32).

`dtlib.tactile.elastic` adds to the twins' kinematic shear the gel's deformation under the load it carries
(`backend.elastic_shear`, off in every dataset). Elastic shear changes the observation, not the physics, so each
of the touch expert's attempts (estimate 5 / 2 mm off, touch search, DART 5 mm; `data/cpu_touch`'s expert) is rolled
out twice in MuJoCo, once with each model, and `dtlib.eval.contact_probe` reads the fit's direction from each:

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/elastic_contact_probe.py --episodes 30 \\
        --out figures/07_contact_probe_elastic.csv
"""

from __future__ import annotations

import argparse

import pandas as pd

from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed, with_dart, with_expert
from dtlib.eval.contact_probe import KEYS, contact_frames, contact_probe
from dtlib.eval.trace import INSERTIONS
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import variants

SOURCES = ("tactile", "shear_moments", "shear_change", "wrist_rgb")

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30, help="expert attempts per task")
    ap.add_argument("--out", required=True, help="CSV, one row per task, source and shear model")
    args = ap.parse_args()
    preset = with_dart(with_expert("cpu", 5.0, 2.0, "touch"), 5.0)
    backend = get_backend("mujoco", preset)
    rows = []
    for task in INSERTIONS:
        episodes: dict[bool, list] = {False: [], True: []}
        for attempt in range(args.episodes):
            for elastic in (False, True):
                backend.elastic_shear = elastic
                arrays, meta = run_expert_episode(task, attempt_seed(0, task, attempt), preset, "mujoco",
                                                  keep_failed=True)
                if arrays is not None:
                    episodes[elastic].append(({k: arrays[k] for k in KEYS},
                                              {"task": task, "variant": meta.get("variant", "")}))
        backend.elastic_shear = False
        clearance = min(v.clearance for v in variants(task))
        for elastic in (False, True):
            for r in contact_probe(contact_frames(episodes[elastic], clearance), sources=SOURCES):
                rows.append({**r, "elastic_shear": elastic})
    df = pd.DataFrame(rows)
    write_table_atomic(df, args.out)
    print(df.round(3).to_string(index=False))

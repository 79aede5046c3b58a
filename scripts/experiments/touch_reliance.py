"""How much do the trained tactile policies' actions rest on touch? (docs/TRAINING.md §36)

    .venv/bin/python scripts/experiments/touch_reliance.py --out figures/07_touch_reliance.csv

Offline, on each policy's own held-out episodes (the trainer's split), `dtlib.eval.offline.action_errors` with the
real tactile frames and with every step's touch replaced by the episode's first frame (`blind_touch`: the gels
before contact), over all steps and over the fit phase (within `NEAR_MM` of where the episode leaves the object,
before the release). A policy whose chunk rests on touch gets worse when blinded; one that reads nothing from it
scores the same. `act`, which has no touch input, is the check: its two rows must be equal.
"""

from __future__ import annotations

import argparse

import pandas as pd

from dtlib.core.io import write_table_atomic
from dtlib.eval.offline import action_errors, final_checkpoint
from dtlib.policies import load_policy

EXPERIMENTS = "data/cpu/experiments"
NEAR_MM = 20.0  # notebook 06's fit phase (mm)
POLICIES = {  # cell → its data manifest
    "act_touchdata_trunkfine_bf16_w20": "data/cpu_touch/hybrid.txt",
    "act_tactile_touchdata_trunkfine_bf16_w20": "data/cpu_touch/hybrid.txt",
    "act_tactile_touchdata_elastic_trunkfine_bf16_w20": "data/cpu_touch_elastic/hybrid.txt",
    "act_tactile_trunkfine_bf16_dart_w20_cachefix": "data/cpu_dart/hybrid.txt",
    "full_trunkfine_bf16_dart_w20_cachefix": "data/cpu_dart/hybrid.txt",
}

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="CSV, one row per policy, touch, phase and task")
    ap.add_argument("--stride", type=int, default=4, help="every stride-th held-out step")
    args = ap.parse_args()
    rows = []
    for cell, data in POLICIES.items():
        policy = load_policy(final_checkpoint(f"{EXPERIMENTS}/{cell}/run"), preset="cpu", inference="chunk")
        for near in (None, NEAR_MM):
            for blind in (False, True):
                t = action_errors(policy, data, "cpu", stride=args.stride, near_mm=near, blind_touch=blind)
                rows.append(t.assign(cell=cell, touch="first frame" if blind else "real"))
        print(pd.concat(rows[-4:])[["cell", "touch", "phase", "task", "pos_mm", "rot_deg", "grip_mm"]].round(3)
              .to_string(index=False), flush=True)
    write_table_atomic(pd.concat(rows, ignore_index=True), args.out)

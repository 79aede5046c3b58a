"""How the demonstrations meet the fit (docs/TRAINING.md §32): `dtlib.eval.trace.approach_offsets` over a dataset.

Per task: the held object's lateral distance from the fit's axis 25 mm above the fixture, the closest it comes, the
control steps it rests at the face (`FACE_BAND`) and how far it turns in the grasp, for the first `--episodes`
episodes of each insertion task of each folder. Compare with a policy's (`python -m dtlib approach`):

    .venv/bin/python scripts/experiments/approach_demos.py --data data/cpu_dart/mujoco data/cpu_touch/mujoco \\
        --out figures/07_approach_demos.csv
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from dtlib.core.io import write_table_atomic
from dtlib.data.episode import list_episodes, read_episode
from dtlib.eval.trace import INSERTIONS, approach_offsets

KEYS = ("privileged/object_pose", "privileged/in_hand_offset")

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="engine folders of episodes")
    ap.add_argument("--episodes", type=int, default=40, help="episodes per task at most")
    ap.add_argument("--out", required=True, help="CSV, one row per episode")
    args = ap.parse_args()
    rows = []
    for folder in args.data:
        for task in INSERTIONS:
            for path in list_episodes(f"{folder}/{task}")[: args.episodes]:
                ep = read_episode(path, keys=KEYS)
                off = approach_offsets(ep.arrays)
                rows.append({"data": folder, "task": task, "episode": path.name,
                             "at_height_mm": 1e3 * off["at_height"], "closest_mm": 1e3 * off["closest"],
                             "face_steps": off["face_steps"], "pivot_deg": float(np.degrees(off["pivot"]))})
    df = pd.DataFrame(rows)
    write_table_atomic(df, args.out)
    print(df.groupby(["data", "task"])[["at_height_mm", "closest_mm", "face_steps", "pivot_deg"]].median().round(2)
          .to_string())

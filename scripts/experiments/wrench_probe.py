"""Is the fit's direction in the load the pads carry? (docs/TRAINING.md §32)

The contact probe (`python -m dtlib contact-probe`) finds nothing about the fit's direction in the twins' tactile
maps while the face blocks the object. This asks whether the information exists at the gels at all: it rolls the
touch-searching expert out in MuJoCo (the demonstrations of `data/cpu_touch`: estimate 5 / 2 mm off, touch search,
DART 5 mm), records at every control step the wrench each pad carries (`MujocoBackend.pad_loads` →
`dtlib.tactile.elastic.wrench_in_sensor`: tangential force, torque about the normal, normal force; 8 numbers) and
the support's centre of pressure under the object (privileged: what the expert's search reads), and runs the contact
probe's ridge (`grouped_cv`, held-out episodes) from each to the fit's offset on the blocked steps:

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/wrench_probe.py --episodes 30 --out figures/07_wrench_probe.csv
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed, with_dart, with_expert
from dtlib.eval.contact_probe import blocked_steps, direction_hit, fit_in_flange
from dtlib.eval.touch_probe import grouped_cv
from dtlib.eval.trace import INSERTIONS
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import inv, variants
from dtlib.tactile.elastic import wrench_in_sensor


def recorded_rollouts(task: str, episodes: int) -> tuple[np.ndarray, ...]:
    """(wrench (N, 8), support CoP in the object's frame (N, 2) mm, target (N, 2) mm, episode, variant) of the
    blocked steps of the expert's first `episodes` attempts."""
    preset = with_dart(with_expert("cpu", 5.0, 2.0, "touch"), 5.0)
    backend = get_backend("mujoco", preset)
    step, log = backend.step, []

    def recording_step(q, opening, index):
        step(q, opening, index)
        sensors, row = backend.sensor_poses(), []
        for k, (forces, points) in enumerate(backend.pad_loads()):
            f_t, m_n = wrench_in_sensor(forces, points, sensors[k]) if len(forces) else (np.zeros(2), 0.0)
            row += [*f_t, 1000.0 * m_n, float(-(forces @ sensors[k][:3, 2]).sum()) if len(forces) else 0.0]
        centre = backend.support_centre()
        held = backend.object_pose(backend.spec.variant.held.name)
        cop = (inv(held) @ np.r_[centre, 1.0])[:2] * 1000.0 if centre is not None else np.zeros(2)
        log.append((row, cop))

    backend.step = recording_step
    clearance = min(v.clearance for v in variants(task))
    out: list[list[np.ndarray]] = [[], [], [], [], []]
    try:
        for attempt in range(episodes):
            log.clear()
            arrays, meta = run_expert_episode(task, attempt_seed(0, task, attempt), preset, "mujoco", keep_failed=True)
            if arrays is None:
                continue
            idx = blocked_steps(arrays, clearance)
            idx = idx[idx < len(log)]
            if not len(idx):
                continue
            out[0].append(np.array([log[i][0] for i in idx]))
            out[1].append(np.array([log[i][1] for i in idx]))
            out[2].append(1000.0 * fit_in_flange(arrays, idx))
            out[3].append(np.full(len(idx), attempt))
            out[4].append(np.full(len(idx), str(meta.get("variant", ""))))
    finally:
        backend.step = step
    return tuple(np.concatenate(v) for v in out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30, help="expert attempts per task")
    ap.add_argument("--out", required=True, help="CSV, one row per task and source")
    args = ap.parse_args()
    rows = []
    for task in INSERTIONS:
        wrench, cop, y, groups, names = recorded_rollouts(task, args.episodes)
        for source, X in (("pad wrench", wrench), ("support CoP (privileged)", cop), ("both", np.c_[wrench, cop])):
            pred, base = grouped_cv(X, y, groups, variants=names)
            rows.append({"task": task, "source": source,
                         "rmse_mm": float(np.sqrt(((pred - y) ** 2).sum(1).mean())),
                         "rmse_mean_baseline_mm": float(np.sqrt(((base - y) ** 2).sum(1).mean())),
                         "direction_hit": direction_hit(pred, y), "direction_hit_mean": direction_hit(base, y),
                         "frames": len(y), "episodes": len(np.unique(groups))})
        print(pd.DataFrame(rows[-3:]).round(3).to_string(index=False), flush=True)
    write_table_atomic(pd.DataFrame(rows), args.out)

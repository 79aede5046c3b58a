"""Where the USB plug's load sits while the port's face blocks it (docs/TRAINING.md §36; §35 item 2).

No tactile source, not even the pads' own wrench or the support's privileged centre of pressure (CoP), reads the
USB fit's direction while the face blocks the plug (`figures/07_wrench_probe.csv`), where the same sources read the
peg's and the gear's. This traces the touch-searching expert of `data/cpu_touch` (estimate 5 / 2 mm off, touch
search, DART 5 mm) in MuJoCo and records, at every blocked step (`dtlib.eval.contact_probe.blocked_steps`), the
plug's origin and the support's CoP in the port's frame (x: the slot's long axis, y: its thin axis). If the
twin puts the load where the geometry says, the CoP sits in the middle of the part of the tip's face that rests on
the wall, and moves against the offset along each axis; the geometric shift is at most half the tip's width.

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/usb_trace.py --episodes 16 --out figures/07_usb_trace.csv

Writes one row per (variant, axis): blocked frames with a CoP, the Pearson correlation of the offset with the CoP's
shift from the plug's origin (`scipy.stats.pearsonr`), the median |offset| and |shift| (mm), and the geometric
shift the flat-face model predicts (median, mm).
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd
from scipy import stats

from dtlib.core.io import write_table_atomic
from dtlib.data.generate import attempt_seed, with_dart, with_expert
from dtlib.eval.contact_probe import blocked_steps
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import inv, variants

TASK = "usb_insert"


def geometric_shift(pose: np.ndarray, half_tip: tuple[float, float], half_slot: tuple[float, float],
                    n: int = 41) -> np.ndarray:
    """The flat-face model's CoP shift (2,), m, in the port's frame: the centroid of the part of the tip's face
    (half sizes `half_tip`, sampled on an n × n grid) that lies outside the slot's opening (half sizes `half_slot`)
    when the plug sits at `pose` (its 4 × 4 pose in the port's frame), minus the plug's origin; zeros when the whole
    face lies over the opening."""
    g = np.linspace(-1.0, 1.0, n)
    face = np.stack(np.meshgrid(g * half_tip[0], g * half_tip[1]), -1).reshape(-1, 2)
    points = face @ pose[:2, :2].T + pose[:2, 3]
    outside = (np.abs(points[:, 0]) >= half_slot[0]) | (np.abs(points[:, 1]) >= half_slot[1])
    return points[outside].mean(0) - pose[:2, 3] if outside.any() else np.zeros(2)


def traced(episodes: int) -> pd.DataFrame:
    """One row per blocked step of the expert's first `episodes` attempts: variant, attempt, success, the plug's
    origin and the support's CoP in the port's frame (mm)."""
    preset = with_dart(with_expert("cpu", 5.0, 2.0, "touch"), 5.0)
    backend = get_backend("mujoco", preset)
    step, log = backend.step, []

    def recording_step(q, opening, index):
        step(q, opening, index)
        spec = backend.spec.variant
        port = inv(backend.object_pose(spec.fixture.name))
        centre = backend.support_centre()
        tip, slot = spec.held.shapes[0].size[:2], [h + spec.clearance / 2 for h in spec.held.shapes[0].size[:2]]
        pose = port @ backend.object_pose(spec.held.name)
        log.append((pose[:2, 3], (port @ np.r_[centre, 1.0])[:2] if centre is not None else np.full(2, np.nan),
                    geometric_shift(pose, tip, slot)))

    backend.step = recording_step
    clearance = min(v.clearance for v in variants(TASK))
    rows = []
    try:
        for attempt in range(episodes):
            log.clear()
            arrays, meta = run_expert_episode(TASK, attempt_seed(0, TASK, attempt), preset, "mujoco",
                                              keep_failed=True)
            if arrays is None:
                continue
            for i in blocked_steps(arrays, clearance):
                if i < len(log):
                    (ox, oy), (cx, cy), (gx, gy) = log[i]
                    rows.append({"variant": meta["variant"], "attempt": attempt, "success": bool(meta["success"]),
                                 "x_mm": 1e3 * ox, "y_mm": 1e3 * oy, "cop_x_mm": 1e3 * cx, "cop_y_mm": 1e3 * cy,
                                 "model_shift_x_mm": 1e3 * gx, "model_shift_y_mm": 1e3 * gy})
    finally:
        backend.step = step
    return pd.DataFrame(rows)


def summary(frames: pd.DataFrame) -> pd.DataFrame:
    """One row per (variant, axis) of the traced frames (module docstring)."""
    rows = []
    for v in variants(TASK):
        g = frames[(frames.variant == v.name) & frames.cop_x_mm.notna()]
        tip = v.held.shapes[0].size
        for k, axis in enumerate("xy"):
            off, cop = g[f"{axis}_mm"].to_numpy(), g[f"cop_{axis}_mm"].to_numpy()
            shift, model = cop - off, g[f"model_shift_{axis}_mm"].to_numpy()
            r = stats.pearsonr(off, shift) if len(g) > 2 else None
            rows.append({"variant": v.name, "axis": axis, "half_tip_mm": 1e3 * tip[k], "frames": len(g),
                         "episodes": g.attempt.nunique(), "r_offset_shift": r.statistic if r else np.nan,
                         "p": r.pvalue if r else np.nan, "median_abs_offset_mm": np.median(np.abs(off)),
                         "median_abs_shift_mm": np.median(np.abs(shift)),
                         "median_abs_geometric_shift_mm": np.median(np.abs(model)),
                         "r_shift_geometric": stats.pearsonr(model, shift).statistic if len(g) > 2 else np.nan})
    return pd.DataFrame(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16, help="expert attempts")
    ap.add_argument("--out", required=True, help="CSV, one row per variant and axis")
    args = ap.parse_args()
    frames = traced(args.episodes)
    table = summary(frames)
    print(table.round(3).to_string(index=False))
    write_table_atomic(table, args.out)

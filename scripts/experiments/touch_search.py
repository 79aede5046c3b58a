"""Exploratory probe, not a library feature: a touch-guided contact search for the expert (docs/TRAINING.md §26).

The library's contact search (`dtlib.sim.expert.Expert._contact_search`) sweeps a spiral around the estimate. This
probe replaces it, for this process only, with a search that reads the direction of the fit from the support's
centre of pressure (CoP) under the held object: on a hole the face carries the object away from the hole (move away
from the CoP), on a shaft the shaft's top carries it (move towards it). Each axis moves at 4 mm/s and halves its
step when its sign flips; with no directional CoP (the object does not overlap the fit) it falls back to the
spiral. Inside the fit it follows the object laterally, nudged away from a wall contact, and it releases only
once nothing but the bottom touches. The CoP comes from MuJoCo's contacts (privileged), standing in for what the
tactile shear of the tilt it causes would show.

It prints, per task, successes on the seeds of the dataset's first `--trials` attempts for the spiral and for this
search, paired (exact McNemar):

    MUJOCO_GL=egl .venv/bin/python scripts/experiments/touch_search.py --sigma 2 --trials 20 \\
        --out figures/02_touch_search_paired.csv
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from dtlib.core.config import get_preset
from dtlib.core.io import write_table_atomic
from dtlib.core.se3 import inv
from dtlib.data.generate import attempt_seed
from dtlib.eval.closed_loop import run_trial
from dtlib.eval.perception_probe import INSERTION_TASKS
from dtlib.eval.stats import mcnemar_exact
from dtlib.policies.registry import make_policy
from dtlib.sim import expert as X

V_LATERAL = 0.004  # m/s, each axis's first lateral speed towards the fit
COP_DEAD = 0.0005  # m, CoP offsets smaller than this give no direction
INSIDE_NUDGE = 0.0001  # m per step away from a wall contact once inside the fit


def support_centre(backend, held: str, fixture: str) -> np.ndarray | None:
    """Force-weighted centre (base frame, m) of the contacts between the held object and the fixture (MuJoCo)."""
    bodies = backend._e["bodies"]
    contacts = backend.contacts_between(set(bodies[held]["geoms"]), set(bodies[fixture]["geoms"]))
    total = sum(f for f, _ in contacts)
    return sum(f * p for f, p in contacts) / total if total > 0.05 else None


def touch_search(self: X.Expert, target_depth: float):
    v = self.v
    toward = 1.0 if v.task == "gear_assembly" else -1.0  # a shaft carries the object where the fit is

    def cop_sign(rel: np.ndarray) -> np.ndarray | None:
        c = support_centre(self.b, v.held.name, v.fixture.name)
        if c is None:
            return None
        cf = (inv(self.fixture_pose()) @ np.append(c, 1.0))[:2] - rel[:2, 3]  # CoP from the object's axis
        return toward * np.sign(np.where(np.abs(cf) > COP_DEAD, cf, 0.0))

    z_cmd, speed = 0.003, X.SEARCH_DESCENT / self.hz
    inside, offset, centre, theta = False, np.zeros(2), np.zeros(2), 0.0
    step, last = np.full(2, V_LATERAL / self.hz), np.zeros(2)
    for _ in range(self.steps(X.SEARCH_SECONDS)):
        T_obj = self.b.object_pose(v.held.name)
        z_obj = float((inv(self.b.object_pose(v.fixture.name)) @ T_obj)[2, 3])
        rel = inv(self.fixture_pose()) @ T_obj
        if z_obj <= target_depth + 0.0005 and cop_sign(rel) is None:
            break  # deep enough and free of the walls: release
        if not inside and z_obj < -X.SEARCH_INSIDE:
            inside = True
            self.phase = "insert"
        s = cop_sign(rel)
        if inside:
            offset = rel[:2, 3] + (INSIDE_NUDGE * s if s is not None else 0.0)
        elif z_obj > -X.SEARCH_INSIDE and z_cmd < z_obj - 0.5 * X.SEARCH_PRESS and s is not None:
            self.phase = "search"
            if not s.any():  # no overlap with the fit: spiral out around where the direction was lost
                if theta == 0.0:
                    centre = offset.copy()
                theta = X.spiral_advance(theta, self.hz)
                offset = centre + X.spiral_offset(theta)
            else:
                theta = 0.0
                step = np.where(s * last < 0, np.maximum(step * 0.5, 0.00005), step)
                last = np.where(s != 0, s, last)
                offset = offset + s * step
        press, sp = (0.002, 2 * speed) if inside else (X.SEARCH_PRESS, speed)
        z_cmd = max(min(z_cmd - sp, z_obj - 0.0002), z_obj - press, target_depth)
        self.T_cmd = self.obj_goal(z_cmd, offset) @ inv(self.T_flange_obj())  # the grasp as touch measures it now
        yield self.T_cmd, self.opening


def outcomes(task: str, sigma_mm: float, trials: int) -> list[bool]:
    policy = make_policy("expert", "cpu", fixture_sigma_mm=sigma_mm, search=True)
    cfg = get_preset("cpu")
    return [run_trial(policy, task, attempt_seed(0, task, i), cfg, engine="mujoco", render=False)[0].success
            for i in range(trials)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigma", type=float, default=2.0, help="σ of the fixture estimate's error per axis, mm")
    ap.add_argument("--trials", type=int, default=20, help="seeds per task")
    ap.add_argument("--out", default="", help="also write the table to this CSV")
    args = ap.parse_args()
    spiral_search = X.Expert._contact_search
    rows = []
    for task in INSERTION_TASKS:
        X.Expert._contact_search = spiral_search
        spiral = outcomes(task, args.sigma, args.trials)
        X.Expert._contact_search = touch_search
        touch = outcomes(task, args.sigma, args.trials)
        rows.append((task, spiral, touch))
    X.Expert._contact_search = spiral_search
    table = []
    for task, spiral, touch in rows + [("pooled", sum((r[1] for r in rows), []), sum((r[2] for r in rows), []))]:
        m = mcnemar_exact(touch, spiral)
        table.append({"sigma_mm": args.sigma, "task": task, "trials": len(spiral), "spiral_successes": sum(spiral),
                      "touch_successes": sum(touch), "touch_only": m.a_only, "spiral_only": m.b_only,
                      "mcnemar_exact_p": round(m.pvalue, 4)})
    table = pd.DataFrame(table)
    print(table.to_string(index=False))
    if args.out:
        write_table_atomic(table, args.out)


if __name__ == "__main__":
    main()

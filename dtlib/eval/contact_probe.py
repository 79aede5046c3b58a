"""Can touch guide the last millimetres? The fit's direction while the face blocks the object (§1, §3.2; issue 15).

The paper's story is that touch guides the residual corrections near the hole: once the object rests on the
fixture's face beside the fit, the cameras no longer resolve the millimetre that remains, and the contact must
say which way to move. Notebook 02's touch probe asks what touch says about the grasp; this probe asks the
question of the insertion itself. Frames: every control step at which the held object rests at the face
(its origin within `dtlib.eval.trace.FACE_BAND` of the fixture's top) more than half the fit's clearance off
its axis, both gels holding it. Target: the fit's lateral offset from the object's origin in the flange frame
(x, y, mm): the correction a policy must find, in the frame the gels are fixed to. The same ridge probe as
notebook 02 (`dtlib.eval.touch_probe.grouped_cv`: held-out episodes, a shared plus a per-variant linear map,
λ by an inner grouped split) reads it from each source:

- ``tactile``: the 22 imprint moments (`imprint_moments`) of the two indentation maps;
- ``tactile_pixels`` / ``shear_pixels``: the indentation and shear maps, block-averaged;
- ``shear_moments``: per gel, the shear summed over the contact (x, y) and its moment about the gel's centre: the
  marker flow's translation and twist, 6 numbers (under `dtlib.tactile.elastic` they are the pads' wrench);
- ``tactile_change`` / ``shear_change``: the moments and the shear maps minus their values at the first step the
  object came within `FREE_HEIGHT` of the top, still in free space: what contact changed in the imprint, without
  the grasp's own pattern (a policy with one remembered frame could compute it);
- ``wrist_rgb`` / ``tpv_rgb``: the camera frames' raw pixels.

Scores: root-mean-square error (mm) against predicting the training mean, and the share of frames whose
predicted direction is within 45° of the true one (``direction_hit``; 0.25 for a guess). The frames come from
demonstrations whose expert searched by contact (``generate --expert-search touch``), the only ones that rest
on the face: the exact expert's insertions pass that band in a few steps (docs/TRAINING.md §32).

    python -m dtlib contact-probe --data data/cpu_touch/mujoco --out figures/07_contact_probe.csv
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from dtlib.core.se3 import pose7_to_matrix
from dtlib.eval.touch_probe import ProbeData, _pool, imprint_moments, source_predictions
from dtlib.eval.trace import FACE_BAND, INSERTIONS, held_in_fixture

SOURCES = ("tactile", "tactile_pixels", "shear_pixels", "shear_moments", "tactile_change", "shear_change", "wrist_rgb",
           "tpv_rgb")
FREE_HEIGHT = 0.01  # m: the reference frame of the *_change sources is the first step this close above the top
KEYS = ("obs/tactile_depth", "obs/tactile_shear", "obs/wrist_rgb", "obs/tpv_rgb", "obs/ee_pose",
        "privileged/object_pose", "privileged/contact_force")
DIRECTION_HIT_DEG = 45.0  # a predicted direction within this angle of the true one counts as a hit


def blocked_steps(arrays: Mapping[str, np.ndarray], clearance: float, min_force: float = 0.5) -> np.ndarray:
    """Indices of the steps at which the held object rests at the fixture's face beside the fit (module
    docstring): origin within `FACE_BAND` of the top, more than ``clearance / 2`` (m) off the axis, both gels
    pressing with at least `min_force` N."""
    rel = held_in_fixture(arrays["privileged/object_pose"])
    force = np.asarray(arrays["privileged/contact_force"])
    off = np.hypot(rel[:, 0], rel[:, 1])
    return np.flatnonzero((np.abs(rel[:, 2]) <= FACE_BAND) & (off > clearance / 2) & (force >= min_force).all(1))


def fit_in_flange(arrays: Mapping[str, np.ndarray], idx: np.ndarray) -> np.ndarray:
    """(len(idx), 2): the fit's axis minus the held object's origin, flange x and y (m), at steps `idx`."""
    poses = np.asarray(arrays["privileged/object_pose"], np.float64)[idx]
    flange = np.asarray(arrays["obs/ee_pose"], np.float64)[idx]
    out = np.empty((len(idx), 2))
    for i, (held, fix, ee) in enumerate(zip(poses[:, 0], poses[:, 1], flange, strict=True)):
        R = pose7_to_matrix(ee)[:3, :3]
        out[i] = (R.T @ (fix[:3] - held[:3]))[:2]
    return out


def shear_moments(shear_mm: np.ndarray, field_mm: tuple[float, float] = (18.0, 24.0)) -> np.ndarray:
    """(n, 6): per gel of shear maps (n, 2, h, w, 2) mm, the sum of the field (x, y; mm) and of its moment
    ``x u_y − y u_x`` about the gel's centre (mm²), pixel x along the columns (module docstring)."""
    u = np.asarray(shear_mm, np.float64)
    h, w = u.shape[-3:-1]
    y = (np.arange(h) + 0.5 - h / 2) * field_mm[0] / h
    x = (np.arange(w) + 0.5 - w / 2) * field_mm[1] / w
    total = u.sum((-3, -2))  # (n, 2, 2)
    twist = (x[None, :] * u[..., 1] - y[:, None] * u[..., 0]).sum((-2, -1))  # (n, 2)
    return np.concatenate([total, twist[..., None]], -1).reshape(len(u), -1)


def contact_frames(episodes: Iterable[tuple[Mapping[str, np.ndarray], Mapping]], clearance: float,
                   stride: int = 2, pool: int = 4, field_mm: tuple[float, float] = (18.0, 24.0)) -> ProbeData:
    """The probe's frames from ``(arrays, attrs)`` pairs of one task: every `stride`-th blocked step
    (`blocked_steps`); targets (N, 2) in mm (`fit_in_flange`)."""
    if stride < 1 or pool < 1:
        raise ValueError(f"stride and pool must be ≥ 1, got {stride}, {pool}")
    feats: dict[str, list[np.ndarray]] = {s: [] for s in SOURCES}
    ys, gs, vs, tasks = [], [], [], set()
    for g, (arrays, attrs) in enumerate(episodes):
        tasks.add(str(attrs["task"]))
        idx = blocked_steps(arrays, clearance)[::stride]
        if not len(idx):
            continue
        free = np.flatnonzero(held_in_fixture(arrays["privileged/object_pose"])[:, 2] <= FREE_HEIGHT)
        ref = int(free[0]) if len(free) and free[0] < idx[0] else int(idx[0])  # the free-space reference step
        depth = np.asarray(arrays["obs/tactile_depth"][np.r_[ref, idx]], np.float32)
        raw = np.asarray(arrays["obs/tactile_shear"][np.r_[ref, idx]], np.float32)  # (n + 1, 2, h, w, 2)
        shear = np.moveaxis(raw, -1, -3)
        moments = imprint_moments(depth, field_mm).reshape(len(idx) + 1, -1)
        shear = _pool(shear, pool).reshape(len(idx) + 1, -1)  # (n + 1, 2 gels · 2 axes · pooled pixels)
        feats["tactile"].append(moments[1:])
        feats["tactile_pixels"].append(_pool(depth[1:], pool).reshape(len(idx), -1))
        feats["shear_pixels"].append(shear[1:])
        feats["shear_moments"].append(shear_moments(raw[1:], field_mm))
        feats["tactile_change"].append(moments[1:] - moments[0])
        feats["shear_change"].append(shear[1:] - shear[0])
        for s in ("wrist_rgb", "tpv_rgb"):
            feats[s].append((np.asarray(arrays[f"obs/{s}"][idx], np.float32) / 255.0).reshape(len(idx), -1))
        ys.append(1000.0 * fit_in_flange(arrays, idx))
        gs.append(np.full(len(idx), g))
        vs.append(np.full(len(idx), str(attrs.get("variant", ""))))
    if len(tasks) > 1:
        raise ValueError(f"episodes must all be of one task, got {sorted(tasks)}")
    if not ys:
        raise ValueError("no probe frames: no episode rests its object on the fixture's face beside the fit "
                         "(demonstrations of `generate --expert-search touch` do)")
    return ProbeData({s: np.concatenate(v) for s, v in feats.items()}, np.concatenate(ys), np.concatenate(gs),
                     tasks.pop(), np.concatenate(vs))


def direction_hit(pred: np.ndarray, true: np.ndarray, deg: float = DIRECTION_HIT_DEG) -> float:
    """Share of rows whose 2-D direction `pred` lies within `deg` degrees of `true`'s."""
    cos = (pred * true).sum(1) / np.maximum(np.linalg.norm(pred, axis=1) * np.linalg.norm(true, axis=1), 1e-12)
    return float((cos >= np.cos(np.radians(deg))).mean())


def contact_probe(data: ProbeData, folds: int = 5, seed: int = 0, sources: Sequence[str] = SOURCES) -> list[dict]:
    """Rows (task, source, rmse_mm, rmse_mean_baseline_mm, direction_hit, direction_hit_mean, frames, episodes)."""
    rows = []
    for source, pred, base in source_predictions(data, sources, folds, seed):
        rows.append({"task": data.task, "source": source,
                     "rmse_mm": float(np.sqrt(((pred - data.targets) ** 2).sum(1).mean())),
                     "rmse_mean_baseline_mm": float(np.sqrt(((base - data.targets) ** 2).sum(1).mean())),
                     "direction_hit": direction_hit(pred, data.targets),
                     "direction_hit_mean": direction_hit(base, data.targets),
                     "frames": int(len(data.targets)), "episodes": int(len(np.unique(data.groups)))})
    return rows


def probe_folder(folder: str | Path, tasks: Sequence[str] = INSERTIONS, max_episodes: int = 60, stride: int = 2,
                 folds: int = 5, seed: int = 0) -> list[dict]:
    """`contact_probe` on the episodes of ``folder/<task>/*.h5`` (at most `max_episodes` per task)."""
    from dtlib.data.episode import list_episodes, read_episode
    from dtlib.sim.tasks import variants

    rows = []
    for task in tasks:
        if task not in INSERTIONS:
            raise ValueError(f"task must be one of {INSERTIONS}, got {task!r}")
        paths = list_episodes(Path(folder) / task)[:max_episodes]
        if len(paths) < 2:
            raise ValueError(f"{Path(folder) / task}: needs at least 2 episodes, found {len(paths)}")
        clearance = min(v.clearance for v in variants(task))

        def gen(paths=paths):
            for p in paths:
                ep = read_episode(p, keys=KEYS)
                yield ep.arrays, ep.attrs

        for r in contact_probe(contact_frames(gen(), clearance, stride), folds, seed):
            rows.append({**r, "clearance_mm": 1000 * clearance})
    return rows


def _cmd(args: argparse.Namespace) -> int:
    import pandas as pd

    from dtlib.core.io import write_table_atomic

    tasks = INSERTIONS if args.task == "all" else tuple(args.task.split(","))
    try:
        df = pd.DataFrame(probe_folder(args.data, tasks, args.episodes, args.stride))
    except (ValueError, FileNotFoundError) as err:
        print(f"python -m dtlib contact-probe: error: {err}", file=sys.stderr)
        return 2
    write_table_atomic(df, args.out)
    print(df.round(3).to_string(index=False))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("contact-probe", help="how well each sensor gives the fit's direction while the face blocks")
    p.add_argument("--data", required=True, help="an engine folder of episodes (e.g. data/cpu_touch/mujoco)")
    p.add_argument("--task", default="all", help=f"tasks of {INSERTIONS}, comma-separated, or 'all'")
    p.add_argument("--episodes", type=int, default=60, help="episodes per task at most")
    p.add_argument("--stride", type=int, default=2, help="every n-th blocked step")
    p.add_argument("--out", required=True, help="CSV of one row per task and source")
    p.set_defaults(func=_cmd)

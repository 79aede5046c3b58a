"""The cross-engine gap: the same task seeds run by the expert in MuJoCo ("sim") and PyBullet ("real").

The paper's policy crosses a sim-to-real gap (80 % sim / 20 % real training, evaluation on hardware,
§4). Our proxy is MuJoCo → PyBullet (docs/ARCHITECTURE.md §4), and this module measures how far apart the two twins
are on the same episodes. `dtlib.data.generate` draws attempt seeds independently of the engine, so the
MuJoCo and PyBullet datasets built with the same base seed hold episodes of the same seeds: the same
fixture pose, start pose, in-hand grasp, frictions and pushes. For every seed present in both:

- end-effector trajectories: RMS and largest distance of the flange positions over the common steps,
  and the RMS before the first contact with the fixture (the expert is closed-loop: after contact each
  engine's contacts decide when a phase ends, so the trajectories and lengths part there);
- contact onset: the first step at which the held object meets the fixture (insertion end within
  0.5 mm of the fit's top; for stabilization the cube's lowest vertex within 0.5 mm of the pen's top),
  from the privileged object poses;
- contact depth: the mean peak indentation of the gels (mm) and the mean contact area (fraction of
  the gel field) while the object is held;
- tactile images: the mean absolute per-pixel difference (0–255) between the engines' tactile RGB at
  the same steps, next to the part of it the "real" sensor's noise and wear alone cause (the PyBullet
  maps rendered once clean and once as stored), and the mean absolute difference of the indentation
  maps (mm);
- the touch probe (`dtlib.eval.touch_probe`, ridge from imprint features to the in-hand offset) trained on one
  engine and tested on the other, beside the in-domain held-out error.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dtlib.core.io import write_text_atomic
from dtlib.core.se3 import inv, quat_to_mat
from dtlib.data.episode import list_episodes, read_episode
from dtlib.data.hybrid import REAL_ENGINE, SIM_ENGINE, read_attrs

ONSET_TOL = 0.0005  # m: the held object "meets" the fixture within this distance
GAP_STRIDE = 4  # steps between compared tactile frames (the tactile RGB gap is costly to re-render)


def _engine_dir(folder: str | os.PathLike, engine: str) -> Path:
    folder = Path(folder)
    return folder / engine if (folder / engine).is_dir() else folder


def paired_files(sim: str | os.PathLike, real: str | os.PathLike, task: str,
                 max_pairs: int | None = None) -> list[tuple[Path, Path]]:
    """(MuJoCo file, PyBullet file) of the seeds both folders hold for `task`, in seed order."""
    by_seed = []
    for folder, engine in ((sim, SIM_ENGINE), (real, REAL_ENGINE)):
        sub = _engine_dir(folder, engine) / task
        files = list_episodes(sub) if sub.is_dir() else []
        by_seed.append({int(read_attrs(f)["seed"]): f for f in files})
    seeds = sorted(set(by_seed[0]) & set(by_seed[1]))[: max_pairs or None]
    return [(by_seed[0][s], by_seed[1][s]) for s in seeds]


def _poses(arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(arrays["privileged/object_pose"], dtype=float)
    T = np.zeros(P.shape[:2] + (4, 4))
    T[..., 3, 3] = 1.0
    T[..., :3, 3] = P[..., :3]
    for idx in np.ndindex(P.shape[:2]):
        T[idx][:3, :3] = quat_to_mat(P[idx][3:])
    return T[:, 0], T[:, 1]


def contact_onset(arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> int | None:
    """First control step at which the held object meets the fixture (module docstring), or None."""
    from dtlib.sim.tasks import sample_episode

    held, fix = _poses(arrays)
    v = sample_episode(str(attrs["task"]), int(attrs["seed"])).variant
    if v.task == "tool_stabilization":
        h = v.held.shapes[0].size[0]
        corners = np.array([[sx, sy, sz, 1.0] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
        low = (held @ corners.T)[:, 2, :].min(axis=1)
        top = (fix @ np.array([0.0, 0.0, 2 * v.fixture.shapes[0].size[1], 1.0]))[:, 2]
        gap = low - top
    else:
        gap = np.array([(inv(F) @ H)[2, 3] for H, F in zip(held, fix, strict=True)])
    hit = np.nonzero(gap <= ONSET_TOL)[0]
    return int(hit[0]) if len(hit) else None


def pair_gap(sim_arrays: Mapping[str, np.ndarray], sim_attrs: Mapping[str, Any],
             real_arrays: Mapping[str, np.ndarray], real_attrs: Mapping[str, Any]) -> dict[str, Any]:
    """The gap measures of one seed run in both engines (module docstring)."""
    from dtlib.sim.observer import tactile_rgb

    if sim_attrs["seed"] != real_attrs["seed"] or sim_attrs["task"] != real_attrs["task"]:
        raise ValueError(f"episodes must share task and seed, got {sim_attrs['task']}/{sim_attrs['seed']} and "
                         f"{real_attrs['task']}/{real_attrs['seed']}")
    a, b = sim_arrays, real_arrays
    n = min(len(a["obs/ee_pose"]), len(b["obs/ee_pose"]))
    d = np.linalg.norm(a["obs/ee_pose"][:n, :3] - b["obs/ee_pose"][:n, :3], axis=1) * 1000
    onset_a, onset_b = contact_onset(a, sim_attrs), contact_onset(b, real_attrs)
    pre = max(1, min([o for o in (onset_a, onset_b) if o is not None] + [n]))  # steps before the first contact
    idx = np.arange(0, n, GAP_STRIDE)
    rgb_a = a["obs/tactile_rgb"][idx].astype(np.int16)
    rgb_b = b["obs/tactile_rgb"][idx].astype(np.int16)
    clean_b = tactile_rgb(np.asarray(b["obs/tactile_depth"][idx]), np.asarray(b["obs/tactile_shear"][idx]))
    row = {
        "task": sim_attrs["task"], "seed": int(sim_attrs["seed"]), "variant": sim_attrs.get("variant", ""),
        "steps_mujoco": int(len(a["obs/ee_pose"])), "steps_pybullet": int(len(b["obs/ee_pose"])),
        "ee_rmse_mm": float(np.sqrt((d**2).mean())), "ee_max_mm": float(d.max()),
        "ee_rmse_precontact_mm": float(np.sqrt((d[:pre] ** 2).mean())),
        "onset_mujoco": onset_a, "onset_pybullet": onset_b,
        "onset_diff_steps": None if onset_a is None or onset_b is None else int(onset_b - onset_a),
    }
    for engine, arr in ((SIM_ENGINE, a), (REAL_ENGINE, b)):
        depth = np.asarray(arr["obs/tactile_depth"], dtype=np.float32)
        row[f"peak_depth_mm_{engine}"] = float(depth.max(axis=(2, 3)).mean())
        row[f"contact_area_{engine}"] = float((depth > 0).mean())
        row[f"pad_force_n_{engine}"] = float(np.asarray(arr["privileged/contact_force"]).mean())
    row["depth_mad_mm"] = float(np.abs(a["obs/tactile_depth"][idx] - b["obs/tactile_depth"][idx]).mean())
    row["tactile_rgb_mad"] = float(np.abs(rgb_a - rgb_b).mean())
    row["tactile_rgb_mad_noise_only"] = float(np.abs(clean_b.astype(np.int16) - rgb_b).mean())
    row["tactile_rgb_mad_clean"] = float(np.abs(rgb_a - clean_b.astype(np.int16)).mean())
    return row


def gap_table(sim: str | os.PathLike, real: str | os.PathLike, tasks: Sequence[str],
              max_pairs: int = 10) -> list[dict[str, Any]]:
    """`pair_gap` rows for up to `max_pairs` shared seeds per task."""
    rows = []
    for task in tasks:
        pairs = paired_files(sim, real, task, max_pairs)
        if not pairs:
            raise ValueError(f"no seed of task {task!r} is present in both {sim} and {real}")
        for fa, fb in pairs:
            ea, eb = read_episode(fa), read_episode(fb)
            rows.append(pair_gap(ea.arrays, ea.attrs, eb.arrays, eb.attrs))
    return rows


def summarize(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per-task means of the numeric gap measures (None values skipped), with the number of pairs."""
    out = []
    for task in dict.fromkeys(r["task"] for r in rows):
        sub = [r for r in rows if r["task"] == task]
        agg: dict[str, Any] = {"task": task, "pairs": len(sub)}
        for key in sub[0]:
            if key in ("task", "seed", "variant"):
                continue
            vals = [r[key] for r in sub if isinstance(r[key], (int, float)) and r[key] is not None]
            agg[key] = float(np.mean(vals)) if vals else math.nan
        out.append(agg)
    return out


# ------------------------------------------------------------------------------------------------
# the touch probe across engines


def _probe_data(files: Sequence[Path], stride: int):
    from dtlib.eval.touch_probe import PROBE_KEYS, probe_frames

    eps = []
    for f in files:
        ep = read_episode(f, keys=PROBE_KEYS)
        eps.append((ep.arrays, ep.attrs))
    return probe_frames(eps, stride=stride)


def _pick_lambda(X: np.ndarray, y: np.ndarray, groups: np.ndarray, variants: np.ndarray) -> float:
    """λ of the ridge probe by a grouped two-way split of the training episodes."""
    from dtlib.eval.metrics import cv_mse, group_folds
    from dtlib.eval.touch_probe import LAMBDAS, RIDGE

    if len(np.unique(groups)) < 2:
        return 1.0
    halves = group_folds(groups, 2)  # the sorted episodes cut in two
    return float(LAMBDAS[int(np.argmin(cv_mse(X, y, halves, LAMBDAS, RIDGE, variants).mean(axis=1)))])


def transfer_probe(sim: str | os.PathLike, real: str | os.PathLike, tasks: Sequence[str],
                   sources: Sequence[str] = ("tactile", "wrist_rgb"), max_episodes: int = 40,
                   stride: int = 8) -> list[dict[str, Any]]:
    """Rows (task, source, target, train, test, rmse, rmse_in_domain, rmse_mean_baseline) of the probe
    trained on one engine's episodes and tested on the other's; in-domain = held-out episodes of the
    test engine (`dtlib.eval.touch_probe.grouped_cv`)."""
    from dtlib.eval.metrics import ridge_path
    from dtlib.eval.touch_probe import RIDGE, TARGETS, grouped_cv

    rows = []
    for task in tasks:
        data = {}
        for folder, engine in ((sim, SIM_ENGINE), (real, REAL_ENGINE)):
            sub = _engine_dir(folder, engine) / task
            files = list_episodes(sub)[:max_episodes] if sub.is_dir() else []
            if len(files) < 2:
                raise ValueError(f"the probe needs ≥ 2 {engine} episodes of {task!r} under {sub}, found {len(files)}")
            data[engine] = _probe_data(files, stride)
        for train, test in ((SIM_ENGINE, REAL_ENGINE), (REAL_ENGINE, SIM_ENGINE)):
            tr, te = data[train], data[test]
            for source in sources:
                lam = _pick_lambda(tr.features[source], tr.targets, tr.groups, tr.variants)
                pred = ridge_path(tr.features[source], tr.targets, te.features[source], [lam], RIDGE,
                                  tr.variants, te.variants)[0]
                own, base = grouped_cv(te.features[source], te.targets, te.groups, variants=te.variants)
                for j, target in enumerate(TARGETS):
                    rows.append({
                        "task": task, "source": source, "target": target, "train": train, "test": test,
                        "rmse": float(np.sqrt(((pred[:, j] - te.targets[:, j]) ** 2).mean())),
                        "rmse_in_domain": float(np.sqrt(((own[:, j] - te.targets[:, j]) ** 2).mean())),
                        "rmse_mean_baseline": float(np.sqrt(((base[:, j] - te.targets[:, j]) ** 2).mean())),
                        "episodes_train": int(len(np.unique(tr.groups))),
                        "episodes_test": int(len(np.unique(te.groups))),
                    })
    return rows


# ------------------------------------------------------------------------------------------------
# figures


def plot_twins(sim_arrays: Mapping[str, np.ndarray], real_arrays: Mapping[str, np.ndarray], step: int,
               title: str = "", path: str | os.PathLike | None = None):
    """Both twins at one step of the same seed: TPV, wrist, both tactile images, one row per engine."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 5, figsize=(13, 4.2))
    for r, (engine, arr) in enumerate(((SIM_ENGINE, sim_arrays), (REAL_ENGINE, real_arrays))):
        t = min(step, len(arr["obs/tpv_rgb"]) - 1)
        panels = [(arr["obs/tpv_rgb"][t], "TPV"), (arr["obs/wrist_rgb"][t], "wrist"),
                  (arr["obs/tactile_rgb"][t, 0], "tactile left"), (arr["obs/tactile_rgb"][t, 1], "tactile right")]
        for c, (img, name) in enumerate(panels):
            axes[r, c].imshow(img)
            axes[r, c].set_title(f"{engine}: {name}", fontsize=8)
        im = axes[r, 4].imshow(arr["obs/tactile_depth"][t, 0], cmap="viridis", vmin=0, vmax=2.0)
        axes[r, 4].set_title(f"{engine}: indentation left (mm)", fontsize=8)
        fig.colorbar(im, ax=axes[r, 4], fraction=0.04)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"step {step}", fontsize=9)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def plot_gap(pairs: Mapping[str, tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]],
             summary: Sequence[Mapping[str, Any]], probe_rows: Sequence[Mapping[str, Any]] = (),
             path: str | os.PathLike | None = None):
    """Gap figure: flange height over time per task (both engines), per-task gap bars, probe transfer."""
    import matplotlib.pyplot as plt

    n = len(pairs)
    fig, axes = plt.subplots(1, n + 2, figsize=(3.1 * (n + 2), 3.0))
    for ax, (task, (a, b)) in zip(axes[:n], pairs.items(), strict=True):
        for arr, engine, style in ((a, SIM_ENGINE, "-"), (b, REAL_ENGINE, "--")):
            z = np.asarray(arr["obs/ee_pose"])[:, 2] * 1000
            ax.plot(z, style, label=engine)
        ax.set_title(task, fontsize=8)
        ax.set_xlabel("control step", fontsize=8)
        ax.set_ylabel("flange z (mm)", fontsize=8)
        ax.legend(fontsize=7)
    ax = axes[n]
    tasks = [s["task"] for s in summary]
    x = np.arange(len(tasks))
    for k, (key, label) in enumerate((("ee_rmse_mm", "EE RMS (mm)"), ("depth_mad_mm", "depth MAD ×10 (mm)"),
                                      ("tactile_rgb_mad_clean", "tactile RGB MAD /10"),
                                      ("tactile_rgb_mad_noise_only", "noise-only RGB MAD /10"))):
        scale = 10.0 if key == "depth_mad_mm" else (0.1 if "rgb" in key else 1.0)
        ax.bar(x + 0.2 * k - 0.3, [s[key] * scale for s in summary], 0.2, label=label)
    ax.set_xticks(x, [t.split("_")[0] for t in tasks], fontsize=8)
    ax.set_title("MuJoCo vs PyBullet, same seeds", fontsize=8)
    ax.legend(fontsize=6)
    ax = axes[n + 1]
    rows = [r for r in probe_rows if r["source"] == "tactile" and r["train"] == SIM_ENGINE]
    if rows:
        labels = [f"{r['task'].split('_')[0]}\n{r['target'].split('_')[0]}" for r in rows]
        x = np.arange(len(rows))
        ax.bar(x - 0.27, [r["rmse_in_domain"] for r in rows], 0.27, label="PyBullet → PyBullet")
        ax.bar(x, [r["rmse"] for r in rows], 0.27, label="MuJoCo → PyBullet")
        ax.bar(x + 0.27, [r["rmse_mean_baseline"] for r in rows], 0.27, label="mean (no sensor)")
        ax.set_xticks(x, labels, fontsize=6)
        ax.set_ylabel("RMSE (mm or deg)", fontsize=8)
        ax.legend(fontsize=6)
    ax.set_title("touch probe across engines", fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Rows as CSV (atomic write)."""
    import csv
    import io

    path = Path(path)
    buf = io.StringIO()
    keys = list(dict.fromkeys(k for r in rows for k in r))
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return write_text_atomic(path, buf.getvalue())

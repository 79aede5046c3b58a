"""The "touch matters" probe: how well each sensor reveals the in-hand pose (§1, §4.1 motivation).

The in-hand state of a grasped object — its offset along the finger, across it, and its tilt
(``privileged/in_hand_offset``) — is randomized in every episode and changes with slip. The paper's
premise is that touch resolves what the cameras cannot. We measure it with a linear probe: ridge
regression from one observation to the three in-hand quantities. Sources: ``tactile`` — 11 fixed
geometric moments of each finger's indentation map (`imprint_moments`: load, centroid, second
moments, contact extent, depth; a linear probe cannot find an imprint's position from raw pixels);
``tactile_pixels`` — the maps themselves, block-averaged; ``wrist_rgb`` and ``tpv_rgb`` — raw pixels
at the preset's resolution. The comparison is generous to the cameras (all their pixels, standardized)
and stingy to touch (22 numbers). Evaluation is on *held-out episodes* (grouped K-fold: frames of
one episode are never split between training and test, since the offset is almost constant within
an episode).

Ridge is solved in its dual form ``α = (K + λNI)⁻¹ y`` (`dtlib.eval.metrics.ridge_path`: scikit-learn's
`KernelRidge` on a Gram matrix computed once per training set, one Cholesky solve per λ; λ is per training
frame, so the grid means the same at any dataset size; features are standardized by their std, those with
std < 1e-8 only centred); λ is picked per fold and per target by an inner grouped split of the training
episodes (`dtlib.eval.metrics.group_folds`, `cv_mse`). The task's instruction names the object variant (e.g.
the peg's cross-section), so the probe is a shared linear map plus a per-variant one (a hierarchical kernel).
Errors are root-mean-square, in mm (along, across) and degrees (tilt), next to the error of predicting the
training mean (what a sensor that sees nothing achieves).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.model_selection import PredefinedSplit

from dtlib.eval.metrics import RidgeSpec, cv_mse, group_folds, ridge_path

SOURCES = ("tactile", "tactile_pixels", "wrist_rgb", "tpv_rgb")
TARGETS = ("along_mm", "across_mm", "tilt_deg")
LAMBDAS = tuple(10.0 ** k for k in range(-3, 5))  # ridge penalties tried (features are standardized)
RIDGE = RidgeSpec(std_offset=0.0, std_floor=1e-8, alpha_per_row=True)  # plain std, λ per frame (module docstring)


@dataclass(frozen=True)
class ProbeData:
    """Frames of several episodes: features per source, targets and the episode each frame came from."""

    features: dict[str, np.ndarray]  # source → (N, D) float32
    targets: np.ndarray  # (N, 3): along mm, across mm, tilt deg
    groups: np.ndarray  # (N,) episode index
    task: str  # task of the episodes
    variants: np.ndarray  # (N,) object variant of each frame (the instruction names it)


def _pool(x: np.ndarray, factor: int) -> np.ndarray:
    """Block-mean over the last two axes by `factor` (cropping the remainder)."""
    if factor <= 1:
        return x
    h, w = x.shape[-2] // factor * factor, x.shape[-1] // factor * factor
    x = x[..., :h, :w]
    return x.reshape(x.shape[:-2] + (h // factor, factor, w // factor, factor)).mean(axis=(-3, -1))


def imprint_moments(depth_mm: np.ndarray, field_mm: tuple[float, float] = (18.0, 24.0)) -> np.ndarray:
    """Fixed geometric features of indentation maps ``(..., h, w)`` → ``(..., 11)``.

    Load ``Σδ`` (mm³), centroid x, y (mm), second central moments xx, yy, xy (mm²), contact extent
    x_min, x_max, y_min, y_max (mm) and the deepest indentation (mm); zeros without contact.
    x runs along the columns (sensor x, along the finger), y along the rows.
    """
    d = np.asarray(depth_mm, dtype=np.float64)
    h, w = d.shape[-2:]
    py, px = field_mm[0] / h, field_mm[1] / w
    y = (np.arange(h) + 0.5 - h / 2) * py
    x = (np.arange(w) + 0.5 - w / 2) * px
    flat = d.reshape(-1, h, w)
    out = np.zeros((len(flat), 11))
    for i, m in enumerate(flat):
        load = m.sum()
        if load <= 1e-9:
            continue
        wy, wx = m.sum(1) / load, m.sum(0) / load
        cy, cx = float(wy @ y), float(wx @ x)
        sxx, syy = float(wx @ (x - cx) ** 2), float(wy @ (y - cy) ** 2)
        sxy = float(((m / load) * np.outer(y - cy, x - cx)).sum())
        rows, cols = np.nonzero(m > 0)
        out[i] = (load * px * py, cx, cy, sxx, syy, sxy, x[cols.min()], x[cols.max()], y[rows.min()],
                  y[rows.max()], m.max())
    return out.reshape(d.shape[:-2] + (11,))


def probe_frames(episodes: Iterable[tuple[Mapping[str, np.ndarray], Mapping]], stride: int = 4,
                 tactile_pool: int = 4, min_force: float = 0.5,
                 field_mm: tuple[float, float] = (18.0, 24.0), first_steps: int | None = None) -> ProbeData:
    """Collect probe frames from ``(arrays, attrs)`` pairs of one task: every `stride`-th step at which
    both gels press on the object with at least `min_force` N (the object is held); with `first_steps`
    only the episode's first steps (before the expert has turned the flange to compensate the grasp,
    so the cameras cannot read the in-hand pose off the arm's posture)."""
    if stride < 1 or tactile_pool < 1:
        raise ValueError(f"stride and tactile_pool must be ≥ 1, got {stride}, {tactile_pool}")
    feats: dict[str, list[np.ndarray]] = {s: [] for s in SOURCES}
    ys, gs, vs, tasks = [], [], [], set()
    for g, (arrays, attrs) in enumerate(episodes):
        tasks.add(str(attrs["task"]))
        force = np.asarray(arrays["privileged/contact_force"])
        held = (force >= min_force).all(axis=1)
        if first_steps is not None:
            held[first_steps:] = False
        idx = np.nonzero(held)[0][::stride]
        if len(idx) == 0:
            continue
        depth = np.asarray(arrays["obs/tactile_depth"][idx], dtype=np.float32)
        feats["tactile_pixels"].append(_pool(depth, tactile_pool).reshape(len(idx), -1))
        feats["tactile"].append(imprint_moments(depth, field_mm).reshape(len(idx), -1))
        for s in ("wrist_rgb", "tpv_rgb"):
            img = np.asarray(arrays[f"obs/{s}"][idx], dtype=np.float32) / 255.0
            feats[s].append(img.reshape(len(idx), -1))
        off = np.asarray(arrays["privileged/in_hand_offset"][idx], dtype=np.float64)
        ys.append(np.c_[off[:, 0] * 1000, off[:, 1] * 1000, np.degrees(off[:, 2])])
        gs.append(np.full(len(idx), g))
        vs.append(np.full(len(idx), str(attrs.get("variant", ""))))
    if len(tasks) != 1:
        raise ValueError(f"episodes must all be of one task, got {sorted(tasks)}")
    if not ys:
        raise ValueError("no probe frames: no episode holds its object with both gels")
    return ProbeData({s: np.concatenate(v) for s, v in feats.items()}, np.concatenate(ys), np.concatenate(gs),
                     tasks.pop(), np.concatenate(vs))


def ridge_predict(Xtr: np.ndarray, ytr: np.ndarray, Xte: np.ndarray, lambdas: Sequence[float],
                  vtr: np.ndarray | None = None, vte: np.ndarray | None = None) -> np.ndarray:
    """Ridge predictions for every λ: ``(len(lambdas), N_test, targets)`` (`dtlib.eval.metrics.ridge_path`
    with the probe's `RIDGE`: standardized X, λ per training frame).

    With variant labels `vtr`/`vte` the model is a shared linear map plus one per variant (each with
    an intercept, all under the same penalty): the Gram matrix is ``(XXᵀ + 1) ∘ (1 + [v_i = v_j])``.
    """
    variants = (vtr, vte) if vtr is not None and vte is not None else (None, None)
    return ridge_path(Xtr, ytr, Xte, lambdas, RIDGE, *variants)


def grouped_cv(X: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0,
               lambdas: Sequence[float] = LAMBDAS, variants: np.ndarray | None = None,
               inner_folds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Held-out-episode predictions of ridge (λ chosen by an inner grouped split) and of the mean.

    Episodes are shuffled (`seed`) into `folds` blocks; λ is picked per target by the least squared error
    over `inner_folds` blocks of the training episodes (shuffled with `seed` + 1).
    Returns ``(pred, mean_pred)``, each ``(N, targets)``; `variants` makes the probe per variant.
    """
    if len(np.unique(groups)) < 2:
        raise ValueError("grouped_cv needs frames from at least 2 episodes")
    v = np.zeros(len(y), dtype=int) if variants is None else np.unique(variants, return_inverse=True)[1]
    pred, base = np.zeros_like(y), np.zeros_like(y)
    for tr, test in PredefinedSplit(group_folds(groups, folds, seed)).split():
        inner = group_folds(groups[tr], inner_folds, seed + 1)
        best = np.full(y.shape[1], list(lambdas).index(1.0) if 1.0 in lambdas else 0)
        if len(np.unique(inner)) >= 2:  # λ per target, by the inner grouped split
            best = cv_mse(X[tr], y[tr], inner, lambdas, RIDGE, v[tr]).argmin(axis=0)
        p = ridge_path(X[tr], y[tr], X[test], lambdas, RIDGE, v[tr], v[test])
        pred[test] = p[best, :, np.arange(y.shape[1])].T
        base[test] = y[tr].mean(0)
    return pred, base


def source_predictions(data: ProbeData, sources: Sequence[str], folds: int = 5, seed: int = 0):
    """Yield ``(source, pred, mean_pred)`` of `grouped_cv` (per-variant maps) for each of `sources` (validated)."""
    for source in sources:
        if source not in data.features:
            raise ValueError(f"source must be one of {tuple(data.features)}, got {source!r}")
        yield (source, *grouped_cv(data.features[source], data.targets, data.groups, folds, seed,
                                   variants=data.variants))


def touch_probe(data: ProbeData, folds: int = 5, seed: int = 0, sources: Sequence[str] = SOURCES) -> list[dict]:
    """Rows (task, source, target, rmse, rmse_mean_baseline, frames, episodes) of the probe."""
    rows = []
    for source, pred, base in source_predictions(data, sources, folds, seed):
        for j, target in enumerate(TARGETS):
            rows.append({
                "task": data.task, "source": source, "target": target,
                "rmse": float(np.sqrt(((pred[:, j] - data.targets[:, j]) ** 2).mean())),
                "rmse_mean_baseline": float(np.sqrt(((base[:, j] - data.targets[:, j]) ** 2).mean())),
                "frames": int(len(data.targets)), "episodes": int(len(np.unique(data.groups))),
            })
    return rows


PROBE_KEYS = ("obs/tactile_depth", "obs/wrist_rgb", "obs/tpv_rgb", "privileged/in_hand_offset",
              "privileged/contact_force")


def probe_dataset(folder, tasks: Sequence[str], max_episodes: int = 40, stride: int = 8, folds: int = 5,
                  first_steps: int | None = None) -> list[dict]:
    """The probe on the episodes of `folder/<task>/*.h5` (at most `max_episodes` per task).

    Adds the task's diametral ``clearance_mm`` and ``tactile_within_third`` (RMSE ≤ clearance / 3,
    the target of the issue) to each row of the offset targets (mm).
    """
    from pathlib import Path

    from dtlib.data.episode import list_episodes, read_episode
    from dtlib.sim.tasks import variants

    rows = []
    for task in tasks:
        paths = list_episodes(Path(folder) / task)[:max_episodes]
        if len(paths) < 2:
            continue

        def gen(paths=paths):
            for p in paths:
                ep = read_episode(p, keys=PROBE_KEYS)
                yield ep.arrays, ep.attrs

        data = probe_frames(gen(), stride=stride, first_steps=first_steps)
        clearance = 1000 * max(v.clearance for v in variants(task))
        for r in touch_probe(data, folds=folds):
            r["clearance_mm"] = clearance
            r["frames_from"] = "all held steps" if first_steps is None else f"first {first_steps} steps"
            r["tactile_within_third"] = bool(r["target"] != "tilt_deg" and clearance > 0
                                             and r["rmse"] <= clearance / 3)
            rows.append(r)
    return rows


def dataset_statistics(folder, tasks: Sequence[str]) -> list[dict]:
    """Per task: episodes, mean steps, in-hand offset spread, largest indentation, MB on disk."""
    from pathlib import Path

    from dtlib.data.episode import list_episodes, read_episode

    rows = []
    for task in tasks:
        paths = list_episodes(Path(folder) / task)
        steps, offs, depth, size = [], [], [], 0
        variants = set()
        for p in paths:
            ep = read_episode(p, keys=("privileged/in_hand_offset", "obs/tactile_depth"))
            steps.append(len(ep.arrays["privileged/in_hand_offset"]))
            offs.append(ep.arrays["privileged/in_hand_offset"][0])
            depth.append(float(ep.arrays["obs/tactile_depth"].max()))
            size += p.stat().st_size
            variants.add(ep.attrs["variant"])
        if not paths:
            continue
        o = np.array(offs)
        rows.append({"task": task, "episodes": len(paths), "variants": len(variants),
                     "mean_steps": float(np.mean(steps)), "max_steps": int(np.max(steps)),
                     "along_std_mm": float(o[:, 0].std() * 1000), "across_std_mm": float(o[:, 1].std() * 1000),
                     "tilt_std_deg": float(np.degrees(o[:, 2].std())), "max_indentation_mm": float(np.max(depth)),
                     "mb": size / 1e6})
    return rows

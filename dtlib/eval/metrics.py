"""Metrics every probe and evaluation shares: R², ridge probes, pooling of patch tokens, bootstrap intervals.

A leaf of `dtlib.eval`: it imports nothing from the rest of the package, so the probes
(`dtlib.eval.world_model`, `attentive_probe`, `finetune_probe`, `touch_probe`) and the closed-loop
statistics can all build on it without import cycles.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)



def pool_tokens(tokens: torch.Tensor, grid_hw: tuple[int, int], pool: tuple[int, int] = (2, 2)) -> torch.Tensor:
    """(M, n, D) tokens → (M, D·(1 + pool_h·pool_w)): patch mean + coarse grid average (differentiable)."""
    m, n, d = tokens.shape
    grid = tokens.reshape(m, *grid_hw, d).permute(0, 3, 1, 2)
    coarse = F.adaptive_avg_pool2d(grid, (min(pool[0], grid_hw[0]), min(pool[1], grid_hw[1])))
    return torch.cat([tokens.mean(1), coarse.flatten(1)], dim=1)



def pooled_features(tokens: torch.Tensor, grid_hw: tuple[int, int], pool: tuple[int, int] = (2, 2)) -> np.ndarray:
    """`pool_tokens` as float64 numpy: the ridge probe's features."""
    return pool_tokens(tokens, grid_hw, pool).double().numpy()



def r2_score(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination averaged over output columns (1 − SSE/SST per column)."""
    y, pred = np.asarray(y, float).reshape(len(y), -1), np.asarray(pred, float).reshape(len(y), -1)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    sse = ((y - pred) ** 2).sum(0)
    ok = sst > 0
    return float(np.mean(1 - sse[ok] / sst[ok])) if ok.any() else float("nan")



def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ridge on standardised x: returns (mean, scale, weights, bias) so ŷ = ((x − mean)/scale) W + b."""
    mu, sd = x.mean(0), x.std(0) + 1e-8
    xs = (x - mu) / sd
    b = y.mean(0)
    w = np.linalg.solve(xs.T @ xs + alpha * np.eye(xs.shape[1]), xs.T @ (y - b))
    return mu, sd, w, b



def ridge_predict(params, x: np.ndarray) -> np.ndarray:
    mu, sd, w, b = params
    return ((x - mu) / sd) @ w + b



def ridge_probe(x_train, y_train, groups, x_test, y_test, alphas=ALPHAS, folds: int = 3) -> dict:
    """Fit ridge with α chosen by grouped k-fold CV (groups = episodes); R², RMSE and predictions on the test split."""
    y_train = np.asarray(y_train, float).reshape(len(y_train), -1)
    y_test = np.asarray(y_test, float).reshape(len(y_test), -1)
    uniq = np.unique(groups)
    fold_of = {g: i % folds for i, g in enumerate(uniq)}
    fold = np.array([fold_of[g] for g in groups])
    best, best_score = alphas[0], -np.inf
    if len(uniq) >= 2:
        for a in alphas:
            scores = []
            for k in range(min(folds, len(uniq))):
                tr, va = fold != k, fold == k
                if tr.sum() < 2 or va.sum() < 2:
                    continue
                scores.append(r2_score(y_train[va], ridge_predict(ridge_fit(x_train[tr], y_train[tr], a), x_train[va])))
            if scores and np.nanmean(scores) > best_score:
                best, best_score = a, float(np.nanmean(scores))
    pred = ridge_predict(ridge_fit(x_train, y_train, best), x_test)
    return {"r2": r2_score(y_test, pred), "rmse": float(np.sqrt(np.mean((y_test - pred) ** 2))), "alpha": best,
            "pred": pred}



def standardised_targets(y_train: np.ndarray, rows: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Probe targets `y_train` (rows, k) → (float32 (y − mean) / std, mean, std), the form a trained probe fits
    (MSE on standardised targets); predictions map back as pred · std + mean."""
    y = np.asarray(y_train, np.float64).reshape(rows, -1)
    if len(y) < 2 or not np.isfinite(y).all():
        raise ValueError("y_train must hold at least two finite rows")
    mu, sd = y.mean(0), y.std(0) + 1e-12
    return torch.tensor((y - mu) / sd, dtype=torch.float32), mu, sd



def episode_bootstrap_gain(y: np.ndarray, pred_a: np.ndarray, pred_b: np.ndarray, groups: np.ndarray,
                           n_boot: int = 1000, level: float = 0.9, seed: int = 0) -> tuple[float, float]:
    """(low, high): the `level` interval of R²(pred_a) − R²(pred_b) over resamples of whole episodes."""


    y = np.asarray(y, float).reshape(len(y), -1)
    pred_a, pred_b = (np.asarray(p, float).reshape(y.shape) for p in (pred_a, pred_b))
    groups = np.asarray(groups)
    if len(groups) != len(y):
        raise ValueError(f"groups must hold one episode id per row ({len(y)}), got {len(groups)}")
    uniq = np.unique(groups)
    rows = [np.flatnonzero(groups == g) for g in uniq]
    rng = np.random.default_rng(seed)
    gains = []
    for _ in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(uniq), len(uniq))])
        gains.append(r2_score(y[idx], pred_a[idx]) - r2_score(y[idx], pred_b[idx]))
    lo, hi = np.nanquantile(gains, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)

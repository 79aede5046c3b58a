"""Metrics every probe and evaluation shares: R², ridge probes with grouped cross-validation, pooling of patch
tokens, bootstrap intervals (the world-model probes of §3.1.3 and the touch probe motivating §1 / §4.1).

A leaf of `dtlib.eval`: it imports nothing from the rest of the package, so the probes
(`dtlib.eval.world_model`, `attentive_probe`, `finetune_probe`, `touch_probe`) and the closed-loop
statistics can all build on it without import cycles.

The numerics are scikit-learn's, with the probes' conventions kept where scikit-learn's defaults differ:

* R² is `sklearn.metrics.r2_score` averaged over the target columns that vary. A constant column is left
  out of the average (scikit-learn would score it 1.0 or 0.0 with ``force_finite``, or NaN / −inf without).
* The ridge is `sklearn.linear_model.Ridge` on standardised features (`sklearn.preprocessing.StandardScaler`,
  its scale set by `RidgeSpec`: std + 1e-8 for the world-model probes, the plain std with near-constant
  features left unscaled and α per training row for the touch probe). The bias is not penalised
  (``fit_intercept``: on centred features it is the target mean). The touch probe's per-variant model,
  whose Gram matrix ``(XXᵀ + 1) ∘ (1 + [vᵢ = vⱼ])`` has no cheaper primal form, is
  `sklearn.kernel_ridge.KernelRidge` on that precomputed Gram (target mean unpenalised, as above).
* Grouped CV splits are `sklearn.model_selection.PredefinedSplit` over the episode → fold assignment of
  `group_folds`, not `GroupKFold`: unshuffled, `GroupKFold` balances folds by frame count (largest episode
  into the lightest fold), shuffled it permutes with a legacy ``RandomState``; neither gives the round-robin
  or ``default_rng``-shuffled blocks the probes were published with, so their chosen α and numbers would move.
* Bootstrap intervals are numpy quantiles (`np.nanquantile`) of whole-episode resamples drawn with
  ``default_rng``; `scipy.stats.bootstrap` draws its resampling indices in another order (and propagates the
  NaN of a resample without a varying column), which would move the published intervals.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.kernel_ridge import KernelRidge
from sklearn.linear_model import Ridge
from sklearn.metrics import r2_score as _sk_r2_score
from sklearn.model_selection import PredefinedSplit
from sklearn.preprocessing import StandardScaler

ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


@dataclass(frozen=True)
class RidgeSpec:
    """How the ridge standardises its features and scales its penalty (the defaults: the world-model probes)."""

    std_offset: float = 1e-8  # added to every feature's std to give its scale (keeps constant features finite)
    std_floor: float = 0.0  # features whose std is below this keep scale 1 (are only centred)
    alpha_per_row: bool = False  # α is multiplied by the number of training rows (a per-sample penalty)

    def __post_init__(self):
        if self.std_offset < 0 or self.std_floor < 0 or (self.std_offset == 0 and self.std_floor == 0):
            raise ValueError(f"std_offset and std_floor must be ≥ 0 and not both 0 (a constant feature would be "
                             f"divided by 0), got {self.std_offset}, {self.std_floor}")


PROBE_RIDGE = RidgeSpec()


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
    """Coefficient of determination averaged over the output columns that vary (1 − SSE/SST per column).

    Columns with zero (or non-finite) variance are left out; NaN when none is left, or when `pred` is not
    finite on the columns scored.
    """
    y, pred = np.asarray(y, float).reshape(len(y), -1), np.asarray(pred, float).reshape(len(y), -1)
    ok = ((y - y.mean(0)) ** 2).sum(0) > 0
    if not ok.any() or not np.isfinite(pred[:, ok]).all():
        return float("nan")
    return float(_sk_r2_score(y[:, ok], pred[:, ok]))


def standardiser(x: np.ndarray, spec: RidgeSpec = PROBE_RIDGE) -> StandardScaler:
    """A `StandardScaler` fitted on `x` whose scale follows `spec`: std + ``std_offset``, or 1 below ``std_floor``."""
    scaler = StandardScaler().fit(x)
    sd = np.sqrt(scaler.var_)
    scaler.scale_ = np.where(sd < spec.std_floor, 1.0, sd + spec.std_offset)
    return scaler


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float,
              spec: RidgeSpec = PROBE_RIDGE) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ridge on standardised x: returns (mean, scale, weights, bias) so ŷ = ((x − mean)/scale) W + b.

    The bias is not penalised (it is the mean of y); see `RidgeSpec` for the scale and the penalty.
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    scaler = standardiser(x, spec)
    model = Ridge(alpha=alpha * len(x) if spec.alpha_per_row else alpha, solver="cholesky")
    model.fit(scaler.transform(x), y)
    # scikit-learn drops the target axis of a one-column y: weights (features, *y's columns), bias (*y's columns)
    return (scaler.mean_, scaler.scale_, model.coef_.T.reshape(x.shape[1], *y.shape[1:]),
            np.reshape(model.intercept_, y.shape[1:]))


def ridge_predict(params, x: np.ndarray) -> np.ndarray:
    """Predictions of a `ridge_fit` result on `x`."""
    mu, sd, w, b = params
    return ((np.asarray(x, np.float64) - mu) / sd) @ w + b


def ridge_path(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, alphas: Sequence[float],
               spec: RidgeSpec = PROBE_RIDGE, variants_train: np.ndarray | None = None,
               variants_test: np.ndarray | None = None) -> np.ndarray:
    """Ridge predictions on `x_test` for every α of `alphas`: ``(len(alphas), N_test, targets)``.

    With variant labels for both splits the model is a shared linear map plus one per variant, each with a
    (penalised) intercept — the kernel ``(XXᵀ + 1) ∘ (1 + [vᵢ = vⱼ])`` on the standardised features — and the
    mean of y unpenalised on top.
    """
    if (variants_train is None) != (variants_test is None):
        raise ValueError("variants_train and variants_test must be given together or not at all")
    y = np.asarray(y_train, np.float64).reshape(len(y_train), -1)
    if variants_train is None:
        return np.stack([ridge_predict(ridge_fit(x_train, y, a, spec), x_test) for a in alphas])
    scaler = standardiser(np.asarray(x_train, np.float64), spec)
    xs, xt = scaler.transform(np.asarray(x_train, np.float64)), scaler.transform(np.asarray(x_test, np.float64))
    vtr, vte = np.asarray(variants_train), np.asarray(variants_test)
    gram = (xs @ xs.T + 1.0) * (1.0 + (vtr[:, None] == vtr[None, :]))
    gram_test = (xt @ xs.T + 1.0) * (1.0 + (vte[:, None] == vtr[None, :]))
    y_mean = y.mean(0)
    per = len(xs) if spec.alpha_per_row else 1
    return np.stack([KernelRidge(alpha=a * per, kernel="precomputed").fit(gram, y - y_mean).predict(gram_test)
                     + y_mean for a in alphas])


def group_folds(groups: np.ndarray, folds: int, seed: int | None = None, interleave: bool = False) -> np.ndarray:
    """The fold (0 … min(folds, groups) − 1) of every row, whole groups (episodes) per fold.

    The sorted distinct groups are dealt out in turn (`interleave`: group i → fold i mod `folds`) or cut into
    contiguous blocks (`np.array_split`), after a shuffle by ``np.random.default_rng(seed)`` when `seed` is given.
    """
    if folds < 1:
        raise ValueError(f"folds must be ≥ 1, got {folds}")
    uniq, inverse = np.unique(np.asarray(groups), return_inverse=True)
    if interleave:
        return (np.arange(len(uniq)) % folds)[inverse]
    order = uniq.copy()
    if seed is not None:
        np.random.default_rng(seed).shuffle(order)
    fold_of = np.empty(len(uniq), dtype=int)
    for k, part in enumerate(np.array_split(order, min(folds, len(uniq)))):
        fold_of[np.searchsorted(uniq, part)] = k
    return fold_of[inverse]


def cv_ridge_path(x: np.ndarray, y: np.ndarray, fold: np.ndarray, alphas: Sequence[float],
                  spec: RidgeSpec = PROBE_RIDGE, variants: np.ndarray | None = None,
                  min_rows: int = 1) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(train rows, validation rows, `ridge_path` predictions on them) for each fold of `fold` in turn
    (`PredefinedSplit`); folds with fewer than `min_rows` training or validation rows are skipped."""
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    for tr, va in PredefinedSplit(fold).split():
        if len(tr) < min_rows or len(va) < min_rows:
            continue
        vs = (None, None) if variants is None else (variants[tr], variants[va])
        yield tr, va, ridge_path(x[tr], y[tr], x[va], alphas, spec, *vs)


def cv_mse(x: np.ndarray, y: np.ndarray, fold: np.ndarray, alphas: Sequence[float], spec: RidgeSpec = PROBE_RIDGE,
           variants: np.ndarray | None = None) -> np.ndarray:
    """Per-target mean squared validation error of every α, summed over the folds: ``(len(alphas), targets)``."""
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    errs = np.zeros((len(alphas), y.shape[1]))
    for _, va, pred in cv_ridge_path(x, y, fold, alphas, spec, variants):
        errs += ((pred - y[va]) ** 2).mean(axis=1)
    return errs


def ridge_probe(x_train, y_train, groups, x_test, y_test, alphas=ALPHAS, folds: int = 3) -> dict:
    """Fit ridge with α chosen by grouped k-fold CV (groups = episodes, dealt to the folds in turn; best mean
    validation R²); R², RMSE and predictions on the test split."""
    y_train = np.asarray(y_train, float).reshape(len(y_train), -1)
    y_test = np.asarray(y_test, float).reshape(len(y_test), -1)
    best = alphas[0]
    if len(np.unique(groups)) >= 2:
        fold = group_folds(groups, folds, interleave=True)
        scores = [[r2_score(y_train[va], p) for p in pred]
                  for _, va, pred in cv_ridge_path(x_train, y_train, fold, alphas, min_rows=2)]
        if scores:
            mean = np.nanmean(np.array(scores), axis=0)  # per α, over the folds
            mean[np.isnan(mean)] = -np.inf
            if mean.max() > -np.inf:
                best = alphas[int(np.argmax(mean))]
    pred = ridge_path(x_train, y_train, x_test, [best])[0]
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
    """(low, high): the `level` interval (numpy quantiles) of R²(pred_a) − R²(pred_b) over `n_boot` resamples
    of whole episodes with replacement."""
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

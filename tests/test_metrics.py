"""dtlib.eval.metrics against independent references: R² as 1 − SSE/SST, ridge as least squares on the augmented
system (numpy's lstsq), the per-variant kernel as ridge on explicit per-variant features, the fold assignments
as the probes' own shuffles, and the CV choice of α as a brute-force search."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.eval.metrics import (
    ALPHAS,
    RidgeSpec,
    cv_mse,
    group_folds,
    r2_score,
    ridge_fit,
    ridge_path,
    ridge_predict,
    ridge_probe,
)

PROBE = RidgeSpec()  # the world-model probes (the default)
TOUCH = RidgeSpec(std_offset=0.0, std_floor=1e-8, alpha_per_row=True)  # dtlib.eval.touch_probe.RIDGE


def reference_r2(y, pred):
    """Mean over the columns of y that vary of 1 − SSE/SST."""
    y, pred = y.reshape(len(y), -1), pred.reshape(len(y), -1)
    vals = [1 - ((y[:, j] - pred[:, j]) ** 2).sum() / ((y[:, j] - y[:, j].mean()) ** 2).sum()
            for j in range(y.shape[1]) if np.ptp(y[:, j]) > 0]
    return float(np.mean(vals)) if vals else float("nan")


def reference_scale(x, spec):
    sd = x.std(0)
    return np.where(sd < spec.std_floor, 1.0, sd + spec.std_offset)


def reference_ridge(x, y, x_test, alpha, spec=PROBE):
    """Ridge as least squares on the augmented system [[Z, 1], [√α I, 0]] [w; b] = [y; 0] (bias unpenalised)."""
    mu, sd = x.mean(0), reference_scale(x, spec)
    z = (x - mu) / sd
    a = alpha * len(x) if spec.alpha_per_row else alpha
    n, d = z.shape
    lhs = np.block([[z, np.ones((n, 1))], [np.sqrt(a) * np.eye(d), np.zeros((d, 1))]])
    rhs = np.vstack([y.reshape(n, -1), np.zeros((d, y.reshape(n, -1).shape[1]))])
    sol = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    w, b = sol[:d], sol[d]
    return w, b, ((x_test - mu) / sd) @ w + b


def reference_variant_ridge(x, y, x_test, v, v_test, alpha, spec):
    """The per-variant model as ridge on explicit features [z, 1, onehot(v) ⊗ [z, 1]] (all penalised), centred y."""
    mu, sd = x.mean(0), reference_scale(x, spec)
    labels = np.unique(np.concatenate([v, v_test]))

    def feats(xx, vv):
        z1 = np.c_[(xx - mu) / sd, np.ones(len(xx))]
        onehot = (vv[:, None] == labels[None, :]).astype(float)
        return np.c_[z1, (onehot[:, :, None] * z1[:, None, :]).reshape(len(xx), -1)]

    phi, phi_test = feats(x, v), feats(x_test, v_test)
    a = alpha * len(x) if spec.alpha_per_row else alpha
    ym = y.mean(0)
    lhs = np.vstack([phi, np.sqrt(a) * np.eye(phi.shape[1])])
    rhs = np.vstack([y - ym, np.zeros((phi.shape[1], y.shape[1]))])
    return phi_test @ np.linalg.lstsq(lhs, rhs, rcond=None)[0] + ym


def linear_data(n, d, k, seed, noise=0.3):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * rng.uniform(0.1, 5, d) + rng.normal(size=d)
    y = x @ rng.normal(size=(d, k)) + noise * rng.normal(size=(n, k))
    return x, y


# ------------------------------------------------------------------------------------------------ R²


def test_r2_matches_one_minus_sse_over_sst_on_the_columns_that_vary():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(40, 4))
    pred = y + 0.7 * rng.normal(size=y.shape)
    assert r2_score(y, pred) == pytest.approx(reference_r2(y, pred), abs=1e-12)
    y[:, 1] = 2.5  # a constant column is left out (scikit-learn's force_finite would score it 0)
    assert r2_score(y, pred) == pytest.approx(reference_r2(y, pred), abs=1e-12)
    assert r2_score(y, pred) == pytest.approx(r2_score(y[:, [0, 2, 3]], pred[:, [0, 2, 3]]), abs=1e-15)
    assert r2_score(y[:, 0], pred[:, 0]) == pytest.approx(reference_r2(y[:, :1], pred[:, :1]), abs=1e-12)


def test_r2_is_nan_without_a_column_to_score():
    assert np.isnan(r2_score(np.ones((5, 2)), np.zeros((5, 2))))
    assert np.isnan(r2_score(np.ones((1, 2)), np.zeros((1, 2))))
    y = np.arange(6.0).reshape(3, 2)
    assert np.isnan(r2_score(y, np.full_like(y, np.nan)))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 30), k=st.integers(1, 4),
       scale=st.floats(-50, 50).filter(lambda s: abs(s) > 1e-3), shift=st.floats(-100, 100))
def test_r2_is_at_most_one_and_invariant_to_affine_rescaling(seed, n, k, scale, shift):
    rng = np.random.default_rng(seed)
    y = rng.normal(size=(n, k))
    pred = y + rng.normal(size=(n, k))
    r = r2_score(y, pred)
    assert r <= 1.0 and r2_score(y, y) == pytest.approx(1.0)
    assert r2_score(scale * y + shift, scale * pred + shift) == pytest.approx(r, rel=1e-7, abs=1e-9)
    assert r == pytest.approx(reference_r2(y, pred), rel=1e-9, abs=1e-12)


# ------------------------------------------------------------------------------------------------ ridge


@pytest.mark.parametrize("alpha", [1e-2, 1.0, 100.0])
def test_ridge_fit_matches_lstsq_on_the_augmented_system(alpha):
    x, y = linear_data(50, 6, 3, 1)
    x[:, 2] = 4.0  # constant: scale 1e-8, the feature is 0 after centring
    xt, _ = linear_data(9, 6, 3, 2)
    xt[:, 2] = 4.0
    mu, sd, w, b = ridge_fit(x, y, alpha)
    ref_w, ref_b, ref_pred = reference_ridge(x, y, xt, alpha)
    np.testing.assert_allclose(mu, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(sd, x.std(0) + 1e-8, rtol=1e-12)
    np.testing.assert_allclose(w, ref_w, atol=1e-9)
    np.testing.assert_allclose(b, ref_b, atol=1e-9)
    np.testing.assert_allclose(b, y.mean(0), atol=1e-9)  # the bias is not penalised: it is the mean of y
    np.testing.assert_allclose(ridge_predict((mu, sd, w, b), xt), ref_pred, atol=1e-9)


def test_ridge_fit_keeps_the_shape_of_y():
    x, y = linear_data(20, 3, 1, 3)
    assert ridge_fit(x, y, 1.0)[2].shape == (3, 1) and ridge_fit(x, y, 1.0)[3].shape == (1,)
    mu, sd, w, b = ridge_fit(x, y[:, 0], 1.0)
    assert w.shape == (3,) and np.ndim(b) == 0
    np.testing.assert_allclose(ridge_predict((mu, sd, w, b), x), reference_ridge(x, y[:, 0], x, 1.0)[2][:, 0],
                               atol=1e-9)


def test_the_touch_spec_uses_the_plain_std_and_a_penalty_per_row():
    x, y = linear_data(30, 4, 2, 4)
    x[:, 0] = 0.5 + 1e-10 * np.random.default_rng(5).normal(size=30)  # std < 1e-8: only centred
    xt, _ = linear_data(6, 4, 2, 6)
    _, sd, _, _ = ridge_fit(x, y, 0.1, TOUCH)
    assert sd[0] == 1.0 and sd[1] == pytest.approx(x[:, 1].std(), rel=1e-12)
    np.testing.assert_allclose(ridge_path(x, y, xt, [0.1, 3.0], TOUCH),
                               [reference_ridge(x, y, xt, a, TOUCH)[2] for a in (0.1, 3.0)], atol=1e-9)


@pytest.mark.parametrize("n,d", [(40, 5), (25, 60)])  # primal and dual regimes
def test_ridge_path_with_variants_is_ridge_on_per_variant_features(n, d):
    x, y = linear_data(n, d, 3, 7)
    xt, _ = linear_data(8, d, 3, 8)
    rng = np.random.default_rng(9)
    v = np.array(["round", "square", "hex"])[rng.integers(0, 3, n)]
    vt = np.array(["round", "square", "star"])[rng.integers(0, 3, 8)]  # "star" never seen in training
    got = ridge_path(x, y, xt, [1e-3, 0.1, 10.0], TOUCH, v, vt)
    want = [reference_variant_ridge(x, y, xt, v, vt, a, TOUCH) for a in (1e-3, 0.1, 10.0)]
    np.testing.assert_allclose(got, want, atol=1e-7)
    with pytest.raises(ValueError, match="variants_train and variants_test"):
        ridge_path(x, y, xt, [1.0], TOUCH, v)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 40), d=st.integers(1, 12), k=st.integers(1, 3),
       alpha=st.sampled_from(ALPHAS), touch=st.booleans())
def test_ridge_matches_the_augmented_lstsq_for_any_shape(seed, n, d, k, alpha, touch):
    x, y = linear_data(n, d, k, seed)
    xt, _ = linear_data(5, d, k, seed + 1)
    spec = TOUCH if touch else PROBE
    want = reference_ridge(x, y, xt, alpha, spec)[2]
    np.testing.assert_allclose(ridge_path(x, y, xt, [alpha], spec)[0], want,
                               atol=1e-7 * (1 + np.abs(want).max()))


def test_ridge_spec_rejects_a_zero_scale():
    with pytest.raises(ValueError, match="std_offset and std_floor"):
        RidgeSpec(std_offset=0.0, std_floor=0.0)
    with pytest.raises(ValueError, match="std_offset and std_floor"):
        RidgeSpec(std_offset=-1.0)


# ------------------------------------------------------------------------------------------------ grouped CV


def test_group_folds_reproduce_the_probes_assignments():
    groups = np.array([7, 3, 3, 9, 1, 7, 12, 1, 5, 5, 5, 20])
    uniq = np.unique(groups)
    inter = {g: i % 3 for i, g in enumerate(uniq)}  # the world-model probes: dealt out in turn
    np.testing.assert_array_equal(group_folds(groups, 3, interleave=True), [inter[g] for g in groups])
    order = uniq.copy()
    np.random.default_rng(4).shuffle(order)  # the touch probe: shuffled, then cut into blocks
    block = {g: k for k, part in enumerate(np.array_split(order, 4)) for g in part}
    np.testing.assert_array_equal(group_folds(groups, 4, seed=4), [block[g] for g in groups])
    halves = {g: k for k, part in enumerate(np.array_split(uniq, 2)) for g in part}  # cross-engine: sorted halves
    np.testing.assert_array_equal(group_folds(groups, 2), [halves[g] for g in groups])
    with pytest.raises(ValueError, match="folds"):
        group_folds(groups, 0)


@settings(max_examples=60, deadline=None)
@given(groups=st.lists(st.integers(0, 15), min_size=1, max_size=60), folds=st.integers(1, 7),
       seed=st.one_of(st.none(), st.integers(0, 1000)), interleave=st.booleans())
def test_group_folds_never_split_a_group(groups, folds, seed, interleave):
    groups = np.array(groups)
    fold = group_folds(groups, folds, seed, interleave)
    n_groups = len(np.unique(groups))
    assert len(np.unique(fold)) == min(folds, n_groups) and fold.min() == 0
    for g in np.unique(groups):
        assert len(np.unique(fold[groups == g])) == 1


def test_cv_mse_sums_the_per_target_error_over_the_folds():
    x, y = linear_data(45, 4, 2, 10, noise=1.0)
    groups = np.repeat(np.arange(9), 5)
    fold = group_folds(groups, 3, seed=0)
    want = np.zeros((3, 2))
    for k in range(3):
        tr, va = fold != k, fold == k
        for i, a in enumerate((0.01, 1.0, 100.0)):
            want[i] += ((reference_ridge(x[tr], y[tr], x[va], a, TOUCH)[2] - y[va]) ** 2).mean(0)
    np.testing.assert_allclose(cv_mse(x, y, fold, (0.01, 1.0, 100.0), TOUCH), want, rtol=1e-9)


def test_ridge_probe_picks_the_alpha_of_best_mean_validation_r2():
    x, y = linear_data(130, 20, 2, 11, noise=10.0)  # noisy enough that a middle α wins (10)
    rng = np.random.default_rng(12)
    groups = np.sort(rng.integers(0, 8, 100))  # episodes of unequal length
    res = ridge_probe(x[:100], y[:100], groups, x[100:], y[100:])
    fold = np.searchsorted(np.unique(groups), groups) % 3
    scores = [np.mean([reference_r2(y[:100][fold == k], reference_ridge(x[:100][fold != k], y[:100][fold != k],
                                                                         x[:100][fold == k], a)[2])
                       for k in range(3)]) for a in ALPHAS]
    best = ALPHAS[int(np.argmax(scores))]
    assert res["alpha"] == best and best not in (ALPHAS[0], ALPHAS[-1])
    want = reference_ridge(x[:100], y[:100], x[100:], best)[2]
    np.testing.assert_allclose(res["pred"], want, atol=1e-9)
    assert res["r2"] == pytest.approx(reference_r2(y[100:], want), abs=1e-9)
    assert res["rmse"] == pytest.approx(np.sqrt(((y[100:] - want) ** 2).mean()), abs=1e-9)
    one = ridge_probe(x[:100], y[:100], np.zeros(100), x[100:], y[100:])  # one episode: no CV, the first α
    assert one["alpha"] == ALPHAS[0]

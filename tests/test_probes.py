"""The touch-matters probe: ridge against a closed form, grouped CV never peeks, imprint moments."""

from __future__ import annotations

import numpy as np
import pytest

from dtlib.eval.touch_probe import ProbeData, grouped_cv, imprint_moments, ridge_predict, touch_probe


def test_ridge_matches_the_primal_closed_form():
    rng = np.random.default_rng(0)
    X, Xte = rng.normal(size=(40, 5)), rng.normal(size=(7, 5))
    y = X @ rng.normal(size=(5, 2)) + 0.1 * rng.normal(size=(40, 2))
    lam = 0.3
    got = ridge_predict(X, y, Xte, [lam])[0]
    mu, sd = X.mean(0), X.std(0)
    Z, Zte = (X - mu) / sd, (Xte - mu) / sd
    w = np.linalg.solve(Z.T @ Z + lam * len(X) * np.eye(5), Z.T @ (y - y.mean(0)))
    np.testing.assert_allclose(got, Zte @ w + y.mean(0), atol=1e-9)


def test_grouped_cv_never_sees_the_test_episode():
    # each episode has its own constant target and a feature that only identifies the episode:
    # memorizing is useless on a held-out episode, so the error stays near the mean baseline
    episodes, frames = 12, 10
    groups = np.repeat(np.arange(episodes), frames)
    X = np.eye(episodes)[groups]
    y = np.repeat(np.random.default_rng(1).normal(size=(episodes, 1)), frames, axis=0)
    pred, base = grouped_cv(X, y, groups, folds=4)
    assert np.sqrt(((pred - y) ** 2).mean()) > 0.8 * np.sqrt(((base - y) ** 2).mean())


def test_grouped_cv_learns_a_shared_relation():
    rng = np.random.default_rng(2)
    groups = np.repeat(np.arange(10), 8)
    X = rng.normal(size=(80, 3))
    y = X @ np.array([[1.0], [-2.0], [0.5]])
    pred, base = grouped_cv(X, y, groups, folds=5)
    assert np.sqrt(((pred - y) ** 2).mean()) < 0.05 * np.sqrt(((base - y) ** 2).mean())
    with pytest.raises(ValueError, match="2 episodes"):
        grouped_cv(X, y, np.zeros(80, dtype=int))


def test_imprint_moments_of_a_rectangle():
    h, w = 60, 80  # 0.3 mm pixels over 18 × 24 mm
    d = np.zeros((h, w))
    d[10:20, 40:60] = 0.5  # rows 10..19, cols 40..59
    m = imprint_moments(d)
    px = 0.3
    cx, cy = (50 - w / 2) * px, (15 - h / 2) * px  # centre of the block (pixel centres at +0.5)
    assert m[1] == pytest.approx(cx) and m[2] == pytest.approx(cy)
    assert m[0] == pytest.approx(0.5 * 200 * px * px)
    assert m[6] == pytest.approx((40.5 - w / 2) * px) and m[7] == pytest.approx((59.5 - w / 2) * px)
    assert m[10] == pytest.approx(0.5)
    assert not imprint_moments(np.zeros((h, w))).any()


def test_touch_probe_rows():
    rng = np.random.default_rng(3)
    groups = np.repeat(np.arange(6), 5)
    y = rng.normal(size=(30, 3))
    data = ProbeData({"tactile": y + 0.01 * rng.normal(size=(30, 3)), "noise": rng.normal(size=(30, 4))},
                     y, groups, "peg_in_hole", np.array(["round"] * 30))
    rows = touch_probe(data, folds=3, sources=("tactile", "noise"))
    assert len(rows) == 6
    by = {(r["source"], r["target"]): r for r in rows}
    assert by[("tactile", "along_mm")]["rmse"] < 0.2 * by[("noise", "along_mm")]["rmse"]
    with pytest.raises(ValueError, match="source"):
        touch_probe(data, sources=("sonar",))

"""dtlib.eval.attentive_probe: the attentive probe reads where a token is (a mean-pooled linear probe cannot),
is seeded, and the episode bootstrap brackets R² gains; probe_table's probe kinds and gain rows."""

import numpy as np
import pytest
import torch
from conftest import SMOKE, streams

from dtlib.eval.attentive_probe import AttentiveProbeConfig, attentive_probe
from dtlib.eval.metrics import episode_bootstrap_gain, r2_score, ridge_probe
from dtlib.eval.world_model import probe_gains, probe_table
from dtlib.models.world_model import build


def hot_token_data(m, n=12, d=8, seed=0):
    """Tokens that are noise except one 'hot' token; the target is that token's index (position only)."""
    g = torch.Generator().manual_seed(seed)
    x = 0.1 * torch.randn(m, 1, n, d, generator=g)
    where = torch.randint(0, n, (m,), generator=g)
    hot = torch.linspace(-2.0, 2.0, d)  # one fixed pattern (not constant: the probe layer-norms tokens)
    x[torch.arange(m), 0, where] += hot
    return x, where.double().numpy()[:, None] / n


def test_attentive_probe_reads_position_that_a_mean_pool_cannot():
    xtr, ytr = hot_token_data(600)
    xte, yte = hot_token_data(200, seed=1)
    cfg = AttentiveProbeConfig(steps=1000, lr=3e-3, heads=2)
    pred = attentive_probe(xtr, ytr, xte, cfg)
    assert r2_score(yte, pred) > 0.85
    mean = lambda x: x.mean(2).flatten(1).double().numpy()  # noqa: E731  (the patch mean loses position)
    ridge = ridge_probe(mean(xtr), ytr, np.arange(len(ytr)), mean(xte), yte)
    assert ridge["r2"] < 0.2
    np.testing.assert_array_equal(pred, attentive_probe(xtr, ytr, xte, cfg))  # seeded


def test_bootstrap_gain_brackets_the_gain_and_is_zero_for_equal_predictions():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(20), 10)
    y = rng.normal(size=(200, 2)) + groups[:, None] * 0.1
    good, bad = y + 0.1 * rng.normal(size=y.shape), y + 1.0 * rng.normal(size=y.shape)
    lo, hi = episode_bootstrap_gain(y, good, bad, groups, n_boot=300)
    assert 0 < lo <= r2_score(y, good) - r2_score(y, bad) <= hi
    assert episode_bootstrap_gain(y, good, good, groups, n_boot=50) == (0.0, 0.0)
    with pytest.raises(ValueError, match="groups"):
        episode_bootstrap_gain(y, good, bad, groups[:-1])


def test_bad_input_names_the_argument():
    x, y = hot_token_data(10)
    with pytest.raises(ValueError, match="x_train and x_test"):
        attentive_probe(x, y, x[:, :, :5])
    with pytest.raises(ValueError, match="y_train"):
        attentive_probe(x, np.full_like(y, np.nan), x)


def test_probe_table_probe_kinds_and_gain_rows():
    enc = {"pretrained": build(SMOKE, "tactile"), "random": build(SMOKE, "tactile", seed=1)}
    df = probe_table(enc, streams(4), streams(2, seed0=10), max_frames=60, probes=("ridge", "attentive"),
                     reference="random", attentive=AttentiveProbeConfig(steps=5, heads=2))
    assert set(df.probe) == {"ridge", "attentive"}
    gains = df[df.metric.str.startswith("r2_gain")]
    assert set(gains.encoder) == {"pretrained"} and len(gains) == 2 * 2 * df.target.nunique()
    wide = gains.pivot_table(index=["target", "probe"], columns="metric", values="value")
    assert (wide.r2_gain_lo <= wide.r2_gain_hi).all()
    with pytest.raises(ValueError, match="probes"):
        probe_table(enc, streams(2), streams(2), probes=("lasso",))
    with pytest.raises(ValueError, match="reference"):
        probe_table(enc, streams(2), streams(2), reference="imagenet")


def test_probe_gains_summarises_and_demands_the_interval():
    enc = {"pretrained": build(SMOKE, "tactile"), "random": build(SMOKE, "tactile", seed=1)}
    df = probe_table(enc, streams(4), streams(2, seed0=10), max_frames=60, reference="random")
    g = probe_gains(df)
    r2 = df[df.metric == "r2"].pivot_table(index="target", columns="encoder", values="value")
    ridge = g.xs("ridge", level="probe")
    np.testing.assert_allclose(ridge.gain, (r2.pretrained - r2.random)[ridge.index])
    assert (ridge.clear == (ridge.gain_lo > 0)).all() and (ridge.gain_lo <= ridge.gain_hi).all()
    with pytest.raises(ValueError, match="reference"):
        probe_gains(df[~df.metric.str.startswith("r2_gain")])

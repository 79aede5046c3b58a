"""dtlib.train.latent_forecast: the frozen-token forecaster starts at "nothing changes", reads only the context,
learns a predictable drift that copying cannot, is seeded, and is refit only when its recipe changes."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from dtlib.core.config import LatentForecastConfig, WorldModelConfig, get_preset
from dtlib.data.clips import streams_from_arrays, synthetic_episode
from dtlib.eval.world_model import eval_clips, forecast_curve
from dtlib.models.world_model import build, encoder_kwargs
from dtlib.train import latent_forecast as lf

SMOKE = get_preset("smoke")
WM = WorldModelConfig(clip_len=3, horizon_max=1, predictor_dim=16, predictor_depth=1, predictor_heads=2)


def drift_streams(n=12, length=10, grid=(1, 2), dim=8, seed=0):
    """Token streams z(t) = z(0) + t·v with one drift v shared by all streams (what copying misses)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(1, grid[0] * grid[1], dim, generator=g)
    return [torch.randn(1, grid[0] * grid[1], dim, generator=g) + torch.arange(length)[:, None, None] * v
            for _ in range(n)], v


def test_untrained_forecaster_is_exactly_the_copy_baseline():
    model = build(SMOKE, "tactile", seed=0).eval()
    eps = [synthetic_episode(24, SMOKE.sim.tactile_hw, SMOKE.sim.image_hw, seed=i) for i in range(2)]
    kw = encoder_kwargs(SMOKE.model, SMOKE.world_model, "tactile")
    streams = streams_from_arrays(eps, "tactile", kw["image_hw"], SMOKE.world_model.clip_stride)
    net = lf.LatentForecaster(model.dim, model.grid_hw, SMOKE.world_model)
    curve = forecast_curve(model, eval_clips(streams, SMOKE.world_model.clip_len), forecaster=net)
    assert (curve.copy_error > 0).all()
    np.testing.assert_allclose(curve.pred_error, curve.copy_error, rtol=1e-6)
    np.testing.assert_allclose(curve.pred_cos, curve.copy_cos, rtol=1e-6)


def test_forecast_reads_only_the_context_frames():
    wm = replace(WM, clip_len=5, horizon_max=3)
    net = lf.LatentForecaster(8, (1, 2), wm)
    torch.nn.init.normal_(net.predictor.out.weight)  # a non-trivial Δ
    z = torch.randn(2, 5, 2, 8)
    for h in (1, 2, 3):
        changed = z.clone()
        changed[:, 5 - h:] = torch.randn(2, h, 2, 8)
        torch.testing.assert_close(net(z, h), net(changed, h))
        assert net(z, h).shape == (2, h * 2, 8)


def test_fit_learns_a_drift_that_copying_misses_and_is_seeded():
    train, v = drift_streams(seed=0)
    test, _ = drift_streams(n=4, seed=0)  # same drift, new starting points
    test = [t + torch.randn_like(t[:1]) for t in test]
    cfg = LatentForecastConfig(steps=150, batch_size=8, lr=3e-3, seed=1)
    net, history = lf.fit(train, (1, 2), WM, cfg, progress=False)
    clips = torch.stack([t[s:s + 3] for t in test for s in range(len(t) - 2)])
    with torch.no_grad():
        err = (net(clips, 1) - clips[:, 2]).pow(2).sum(-1).mean()
    copy = float(v.pow(2).sum(-1).mean())  # ‖z(t+1) − z(t)‖² = ‖v‖², by hand
    torch.testing.assert_close((clips[:, 2] - clips[:, 1]).pow(2).sum(-1).mean(), torch.tensor(copy))
    assert float(err) < 0.1 * copy
    assert history[-1]["loss"] < 0.1 * history[0]["loss"]
    again, _ = lf.fit(train, (1, 2), WM, cfg, progress=False)
    for a, b in zip(net.state_dict().values(), again.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_bad_input_names_the_argument():
    net = lf.LatentForecaster(8, (1, 2), WM)
    with pytest.raises(ValueError, match="tokens must be"):
        net(torch.zeros(1, 4, 2, 8), 1)
    with pytest.raises(ValueError, match="horizon"):
        net(torch.zeros(1, 3, 2, 8), 3)
    with pytest.raises(ValueError, match="clip_len"):
        lf.fit([torch.zeros(2, 2, 8)], (1, 2), WM, LatentForecastConfig(steps=1), progress=False)
    with pytest.raises(ValueError, match="grid_hw"):
        lf.fit([torch.zeros(5, 2, 8)], (2, 2), WM, LatentForecastConfig(steps=1), progress=False)
    with pytest.raises(ValueError, match="does not exist"):
        lf.load_forecaster("no/such/latent_forecaster.pt")


def test_fitted_forecaster_is_reused_only_for_the_same_recipe(tmp_path, monkeypatch):
    preset = replace(SMOKE, latent_forecast=LatentForecastConfig(steps=3, batch_size=2))
    model = build(preset, "tactile", seed=0).eval()
    eps = [synthetic_episode(24, preset.sim.tactile_hw, preset.sim.image_hw, seed=i) for i in range(2)]
    kw = encoder_kwargs(preset.model, preset.world_model, "tactile")
    streams = streams_from_arrays(eps, "tactile", kw["image_hw"], preset.world_model.clip_stride)
    net, history = lf.fit_latent_forecaster(model, streams, preset, tmp_path, progress=False)
    assert (tmp_path / lf.FORECASTER).is_file() and len(history) == 3
    assert not list(tmp_path.glob("*.tmp*"))
    calls = []
    real_fit = lf.fit
    monkeypatch.setattr(lf, "fit", lambda *a, **k: calls.append(1) or real_fit(*a, **k))
    again, _ = lf.fit_latent_forecaster(model, streams, preset, tmp_path, progress=False)
    assert calls == []
    for a, b in zip(net.state_dict().values(), again.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    other = build(preset, "tactile", seed=1).eval()  # the same recipe, other encoder weights
    lf.fit_latent_forecaster(other, streams, preset, tmp_path, progress=False)
    assert calls == [1]
    longer = replace(preset, latent_forecast=replace(preset.latent_forecast, steps=4))
    lf.fit_latent_forecaster(other, streams, longer, tmp_path, progress=False)
    assert calls == [1, 1]

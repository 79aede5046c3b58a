"""dtlib.eval.world_model: probes, forecasting against the copy baseline, retrieval, heatmaps."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import SMOKE, streams

from dtlib.data.clips import ClipSampler
from dtlib.eval.metrics import pooled_features, r2_score, ridge_probe
from dtlib.eval.world_model import (
    eval_clips,
    forecast_curve,
    frame_bank,
    linear_cka,
    nearest,
    pixel_features,
    probe_table,
    representation_drift,
    sample_frames,
    similarity_maps,
)
from dtlib.models.world_model import build
from dtlib.train.world_model import pretrain


def test_r2_reference_values():
    y = np.array([[1.0], [2.0], [3.0]])
    assert r2_score(y, y) == 1.0
    assert r2_score(y, np.full_like(y, 2.0)) == 0.0
    assert r2_score(y, np.array([[1.0], [2.0], [4.0]])) == pytest.approx(1 - 1 / 2)


def test_ridge_probe_recovers_linear_map_held_out_by_group():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 5))
    w = rng.normal(size=(5, 2))
    y = x @ w + 0.01 * rng.normal(size=(300, 2))
    groups = np.repeat(np.arange(10), 30)
    res = ridge_probe(x[:240], y[:240], groups[:240], x[240:], y[240:])
    assert res["r2"] > 0.99 and res["rmse"] < 0.05
    noise = ridge_probe(x[:240], rng.normal(size=(240, 1)), groups[:240], x[240:], rng.normal(size=(60, 1)))
    assert noise["r2"] < 0.1


def test_pooled_features_hold_the_mean():
    tok = torch.randn(3, 6, 4)
    f = pooled_features(tok, (2, 3))
    assert f.shape == (3, 4 * 5)
    np.testing.assert_allclose(f[:, :4], tok.mean(1).double().numpy(), atol=1e-6)


def test_forecast_copy_baseline_is_zero_on_static_clips_and_matches_hand_computation():
    model = build(SMOKE)
    h, w = SMOKE.model.tactile_image_hw
    frame = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    static = np.broadcast_to(frame, (3, 4, h, w, 3)).copy()
    df = forecast_curve(model, static, horizons=[1, 2])
    assert list(df.horizon) == [1, 2] and np.allclose(df.copy_error, 0, atol=1e-8)
    moving = eval_clips(streams(1), 4, max_clips=2)
    row = forecast_curve(model, moving, horizons=[2]).iloc[0]
    x = torch.from_numpy(moving).permute(0, 1, 4, 2, 3).float() / 255
    z = model.targets(x)  # independent reference from the full clip
    n = model.student.num_patches
    from dtlib.models.masks import future_mask
    with torch.no_grad():
        pred = model.predict(x, future_mask(4, model.grid_hw, 2))[:, -n:]
    assert row.pred_error == pytest.approx(float((pred - z[:, -n:]).pow(2).sum(-1).mean()), rel=1e-5)
    assert row.copy_error == pytest.approx(float((z[:, n:2 * n] - z[:, -n:]).pow(2).sum(-1).mean()), rel=1e-5)


def test_nearest_finds_itself():
    bank = torch.randn(10, 4, 3)
    assert nearest(bank[[7, 2]] + 1e-4, bank).tolist() == [7, 2]


@pytest.mark.parametrize("modality", ["tactile", "rgb"])
def test_probe_table_columns(modality):
    df = probe_table({"pretrained": build(SMOKE, modality), "random": build(SMOKE, modality, seed=1)},
                     streams(4, modality), streams(2, modality, seed0=10), max_frames=80)
    assert list(df.columns[:4]) == ["target", "encoder", "metric", "value"]
    assert set(df.encoder) == {"pretrained", "random"} and set(df.metric) == {"r2", "rmse"}
    assert np.isfinite(df.value).all() and len(df) >= 4


def test_pixel_features_are_block_means_and_probe_like_an_encoder():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 12, 16, 3), dtype=np.uint8)
    feats = pixel_features(frames, (3, 4))
    manual = frames.reshape(3, 3, 4, 4, 4, 3).mean(axis=(2, 4)).reshape(3, -1) / 255  # 4×4 blocks
    np.testing.assert_allclose(feats, manual, atol=0.5 / 255 + 1e-9)  # cv2 rounds uint8 means
    assert pixel_features(frames[:0]).shape == (0, 6 * 8 * 3)
    df = probe_table({"pixels": pixel_features}, streams(4), streams(2, seed0=10), max_frames=80)
    assert set(df.encoder) == {"pixels"} and np.isfinite(df.value).all()
    # the synthetic blob's contact position is a smooth function of the pixels: the probe must find it
    r2 = df[(df.target == "contact_position") & (df.metric == "r2")].value.item()
    assert r2 > 0.5


def hsic_cka(a, b):
    """Independent reference: CKA from the linear-kernel HSIC with an explicit centring matrix."""
    m = len(a)
    h = np.eye(m) - np.ones((m, m)) / m
    ka, kb = h @ (a @ a.T) @ h, h @ (b @ b.T) @ h
    return (ka * kb).sum() / np.sqrt((ka * ka).sum() * (kb * kb).sum())


def test_linear_cka_matches_hsic_and_is_rotation_and_scale_invariant():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 6)), rng.normal(size=(40, 4))
    assert linear_cka(a, b) == pytest.approx(hsic_cka(a, b), rel=1e-10)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    assert linear_cka(a, 3.0 * a @ q + 1.0) == pytest.approx(1.0, abs=1e-12)
    assert linear_cka(rng.normal(size=(4000, 3)), rng.normal(size=(4000, 3))) < 0.01
    with pytest.raises(ValueError, match="same M"):
        linear_cka(a, b[:10])


def test_representation_drift_is_zero_for_the_initialisation_itself():
    frames = streams(2).frames[0][:6]
    model = build(SMOKE)
    same = representation_drift(model, model, frames)
    assert same["cka_tokens"] == pytest.approx(1.0) and same["weight_change"] == 0.0
    other = representation_drift(build(SMOKE, seed=5), model, frames)
    assert other["weight_change"] > 0.5 and other["cka_tokens"] < 1.0
    assert 0.0 <= other["time_variance_share_random"] <= 1.0


def test_sample_frames_are_evenly_spaced_and_match_the_frame_bank():
    s = streams(3)
    frames = sample_frames(s, max_frames=20)
    assert 0 < len(frames) <= 20 and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[0], s.frames[0][0])
    bank, tokens = frame_bank(build(SMOKE), s, max_frames=20)
    np.testing.assert_array_equal(bank, frames)
    assert tokens.shape[0] == len(frames)


def test_similarity_maps_over_snapshots(tmp_path):
    p = replace(SMOKE, world_model=replace(SMOKE.world_model, steps=2, batch_size=2, snapshots=2))
    pretrain(build(p), ClipSampler(streams(2).frames, 4, 0), p, tmp_path, progress=False)
    snaps = sorted(tmp_path.glob("snapshot_*.pt"))
    steps, maps = similarity_maps(snaps, eval_clips(streams(1), 4, 1)[0], 2)
    assert steps == [0, 2] and maps.shape == (2, 2, *build(p).grid_hw)
    assert (np.abs(maps) <= 1 + 1e-6).all()

"""dtlib.train.rgb_pretrain: the in-domain RGB trunk — its targets, its weights file as the policy loads it, and a
smoke run (held-out scores, idempotent rerun)."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dtlib.core.config import get_preset
from dtlib.data.generate import ensure_dataset
from dtlib.models.encoders import RGBEncoder
from dtlib.train.rgb_pretrain import (
    CAMERAS,
    SUMMARY_FILE,
    RGBPretrainConfig,
    TrunkRegressor,
    pretrain_rgb,
    relative_offset,
    trunk_state_dict,
)

SMOKE = get_preset("smoke")
pytestmark = pytest.mark.usefixtures("one_thread")


def test_relative_offset_is_fixture_minus_held_in_mm():
    rng = np.random.default_rng(0)
    pose = np.concatenate([rng.normal(size=(5, 2, 3)), Rotation.random(10, random_state=1).as_quat().reshape(5, 2, 4)],
                          axis=2)
    np.testing.assert_allclose(relative_offset(pose), (pose[:, 1, :3] - pose[:, 0, :3]) * 1000.0, rtol=1e-6)
    with pytest.raises(ValueError, match=r"object_pose must have shape \(T, 2, 7\)"):
        relative_offset(pose[:, :, :3])


def test_saved_trunk_is_what_the_policy_encoder_loads(tmp_path):
    """A trained trunk (weights and BatchNorm statistics moved), saved under torchvision's names, gives the same
    features in a frozen RGBEncoder built from the file; a file without the kept stages is refused."""
    cfg = SMOKE.model
    net = TrunkRegressor(cfg, seed=0)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    images = np.random.default_rng(0).integers(0, 255, (4, 36, 64, 3), dtype=np.uint8)
    net.train()
    for _ in range(2):
        loss = net(images, "tpv").pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    path = tmp_path / "trunk.pt"
    torch.save(trunk_state_dict(net.encoder), path)
    frozen = RGBEncoder(8, cfg.rgb_image_hw, cfg.rgb_layers, frozen=True, weights=str(path), seed=5)
    with torch.no_grad():
        torch.testing.assert_close(frozen.features(images), net.encoder.features(images))
    seeded = RGBEncoder(8, cfg.rgb_image_hw, cfg.rgb_layers, frozen=True, seed=5)
    assert not torch.allclose(seeded.features(images), frozen.features(images))
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="lacks .* kept ResNet-18 stages"):
        RGBEncoder(8, cfg.rgb_image_hw, cfg.rgb_layers, weights=str(tmp_path / "partial.pt"))


def test_smoke_pretraining_scores_held_out_episodes_and_is_idempotent(tmp_path):
    data = ensure_dataset(SMOKE, progress=False)
    cfg = RGBPretrainConfig(steps=3, batch_size=8, stride=4)
    path = pretrain_rgb(SMOKE, data, tmp_path / "trunk", cfg, progress=False)
    summary = json.loads((path.parent / SUMMARY_FILE).read_text())
    assert summary["frames"] > 0 and summary["episodes"] > 0
    scores = summary["held_out"]["mujoco"]
    for row in scores.values():
        for cam in CAMERAS:
            assert np.isfinite(row[f"{cam}_rms_mm"]) and row[f"{cam}_rms_mm"] >= row[f"{cam}_xy_rms_mm"]
    stamp = path.stat().st_mtime_ns
    assert pretrain_rgb(SMOKE, data, tmp_path / "trunk", cfg, progress=False) == path
    assert path.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="engines"):
        pretrain_rgb(SMOKE, data, tmp_path / "other", RGBPretrainConfig(steps=1, engines=("pybullet",)),
                     progress=False)


def test_the_fine_scale_adds_a_saturating_target_and_refuses_a_negative_scale(tmp_path, monkeypatch):
    """With `fine_mm` the heads also fit tanh(offset / fine_mm): the targets they see are the standardised offsets
    and, per axis, that tanh (about linear near the fit, ±1 far from it)."""
    import dtlib.train.rgb_pretrain as rp

    data = ensure_dataset(SMOKE, progress=False)
    seen = {}
    mse = rp.F.mse_loss

    def spy(pred, target):
        seen["target"] = target.detach().clone()
        return mse(pred, target)

    monkeypatch.setattr(rp.F, "mse_loss", spy)
    cfg = RGBPretrainConfig(steps=1, batch_size=8, stride=4, fine_mm=2.0)
    path = pretrain_rgb(SMOKE, data, tmp_path / "fine", cfg, progress=False)
    assert path.is_file() and seen["target"].shape == (8, 6)
    fine = seen["target"][:, 3:]
    assert (fine.abs() <= 1).all() and fine.abs().max() > 0.9  # far frames saturate
    with pytest.raises(ValueError, match="fine_mm"):
        pretrain_rgb(SMOKE, data, tmp_path / "neg", RGBPretrainConfig(steps=1, fine_mm=-1.0), progress=False)


def test_a_policy_on_pretrained_weights_stores_its_trunk(tmp_path):
    """Trained with `rgb_weights`, the checkpoint holds the trunk: it loads (same features) after the file is gone,
    and the recipe records the file's digest."""
    from dataclasses import replace

    from dtlib.policies import load_policy
    from dtlib.train.policy import TrainerOptions, train_policy

    net = TrunkRegressor(SMOKE.model, seed=3)
    weights = tmp_path / "w" / "trunk.pt"
    weights.parent.mkdir()
    torch.save(trunk_state_dict(net.encoder), weights)
    preset = replace(SMOKE, model=replace(SMOKE.model, rgb_weights=str(weights)))
    data = ensure_dataset(SMOKE, progress=False)
    run = train_policy("act", preset, data, tmp_path / "act", steps=1, world_model=tmp_path / "none",
                       cache_root=tmp_path / "cache", progress=False,
                       options=TrainerOptions(val_every=1, val_batches=1), threads=1)
    state = torch.load(run["stage1"]["last"] / "trainer.pt", weights_only=False)
    assert "rgb_weights_digest" in state["recipe"]
    weights.unlink()
    policy = load_policy(run["policy"])
    assert policy.model_cfg.rgb_weights == str(weights)
    images = np.random.default_rng(1).integers(0, 255, (2, 36, 64, 3), dtype=np.uint8)
    net.eval()
    with torch.no_grad():
        for cam in CAMERAS:
            loaded = policy.model.policy.rgb[f"{cam}_rgb"]
            torch.testing.assert_close(loaded.features(images), net.encoder.features(images))

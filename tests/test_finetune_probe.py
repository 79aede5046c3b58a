"""dtlib.eval.finetune_probe: fine-tuning the encoder with the head learns what a frozen probe on the same
random network cannot read, leaves the world model unchanged, is seeded, and names bad input."""

import numpy as np
import pytest
import torch
from conftest import SMOKE, streams

from dtlib.eval.finetune_probe import FinetuneProbeConfig, finetune_probe
from dtlib.eval.metrics import pooled_features, r2_score, ridge_probe
from dtlib.eval.world_model import probe_table
from dtlib.models.world_model import build


def blob_frames(m, hw=(48, 64), seed=0):
    """uint8 frames (m, 1, h, w, 3) of one bright disc at a random place; target: its distance from the
    image centre (normalised), a nonlinear function of the pixels."""
    rng = np.random.default_rng(seed)
    h, w = hw
    yy, xx = np.mgrid[:h, :w]
    centre = rng.uniform([6, 6], [h - 6, w - 6], size=(m, 2))
    disc = (yy[None] - centre[:, 0, None, None]) ** 2 + (xx[None] - centre[:, 1, None, None]) ** 2 < 25
    frames = np.repeat((disc * 200 + 20).astype(np.uint8)[..., None], 3, axis=-1)[:, None]
    dist = np.hypot((centre[:, 0] - h / 2) / h, (centre[:, 1] - w / 2) / w)
    return frames, dist[:, None]


def test_finetuning_learns_what_the_frozen_random_network_does_not_expose():
    model = build(SMOKE, "tactile")
    before = [p.clone() for p in model.teacher.parameters()]
    xtr, ytr = blob_frames(400)
    xte, yte = blob_frames(150, seed=1)
    cfg = FinetuneProbeConfig(steps=250, lr=1e-3)
    pred, losses = finetune_probe(model, xtr, ytr, xte, cfg)
    tuned = r2_score(yte, pred)
    feats = lambda x: pooled_features(model.encode(x[:, 0]), model.grid_hw)  # noqa: E731
    frozen = ridge_probe(feats(xtr), ytr, np.arange(len(ytr)) % 8, feats(xte), yte)["r2"]
    assert tuned > 0.7 and tuned > frozen + 0.2, (tuned, frozen)
    assert np.mean(losses[-30:]) < 0.3 * np.mean(losses[:30])
    assert all(torch.equal(p, q) for p, q in zip(before, model.teacher.parameters(), strict=True))
    short = FinetuneProbeConfig(steps=5)
    np.testing.assert_array_equal(finetune_probe(model, xtr, ytr, xte, short)[0],
                                  finetune_probe(model, xtr, ytr, xte, short)[0])  # seeded


def test_bad_input_names_the_argument():
    model = build(SMOKE, "tactile")
    x, y = blob_frames(6)
    with pytest.raises(ValueError, match="x_train and x_test"):
        finetune_probe(model, x, y, x[:, :, :, :, :1])
    with pytest.raises(ValueError, match="x_train and x_test"):
        finetune_probe(model, x.astype(np.float32), y, x)
    with pytest.raises(ValueError, match="y_train"):
        finetune_probe(model, x, np.full_like(y, np.nan), x)


def test_probe_table_runs_the_finetuned_probe_for_world_models_only():
    enc = {"pretrained": build(SMOKE, "tactile"), "random": build(SMOKE, "tactile", seed=1),
           "pixels": lambda f: f.reshape(len(f), -1)[:, ::97].astype(float)}
    df = probe_table(enc, streams(4), streams(2, seed0=10), targets=("slip_direction", "in_hand_offset"),
                     max_frames=60, probes=("finetune",), reference="random", finetune=FinetuneProbeConfig(steps=3))
    r2 = df[df.metric == "r2"]
    assert set(r2.probe) == {"finetune"} and set(r2.encoder) == {"pretrained", "random"}
    assert set(r2.target) == {"slip_direction", "in_hand_offset"}  # per view, and both views of a step
    assert set(df[df.metric.str.startswith("r2_gain")].encoder) == {"pretrained"}

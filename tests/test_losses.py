"""dtlib.models.losses against independent references (F.cross_entropy, torch.distributions, hand sums)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import get_preset
from dtlib.models import losses


def ce_reference(anchor, positive, negatives, temperature):
    """InfoNCE as the cross-entropy of [positive, negatives] cosine logits at class 0."""
    a, p, n = F.normalize(anchor, dim=-1), F.normalize(positive, dim=-1), F.normalize(negatives, dim=-1)
    logits = torch.cat([(a * p).sum(-1, keepdim=True), torch.einsum("bd,bkd->bk", a, n)], 1) / temperature
    return F.cross_entropy(logits, torch.zeros(len(a), dtype=torch.long), reduction="none")


@settings(max_examples=25, deadline=None)
@given(b=st.integers(1, 6), k=st.integers(1, 7), d=st.integers(2, 9), seed=st.integers(0, 10_000),
       temperature=st.sampled_from([0.07, 0.5, 1.0]))
def test_info_nce_matches_cross_entropy(b, k, d, seed, temperature):
    g = torch.Generator().manual_seed(seed)
    a, p, n = torch.randn(b, d, generator=g), torch.randn(b, d, generator=g), torch.randn(b, k, d, generator=g)
    got = losses.info_nce(a, p, n, temperature, in_batch=False, reduction="none")
    torch.testing.assert_close(got, ce_reference(a, p, n, temperature), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(losses.info_nce(a, p, n, temperature, in_batch=False),
                               ce_reference(a, p, n, temperature).mean(), rtol=1e-5, atol=1e-5)


def test_info_nce_in_batch_and_masks_equal_explicit_negatives():
    g = torch.Generator().manual_seed(1)
    b, k, d = 4, 5, 6
    a, p, n = torch.randn(b, d, generator=g), torch.randn(b, d, generator=g), torch.randn(b, k, d, generator=g)
    mask = torch.rand(b, k, generator=g) > 0.4
    got = losses.info_nce(a, p, n, 0.1, in_batch=True, neg_mask=mask, reduction="none")
    for i in range(b):
        negs = [n[i, j] for j in range(k) if mask[i, j]] + [p[j] for j in range(b) if j != i]
        want = ce_reference(a[i:i + 1], p[i:i + 1], torch.stack(negs)[None], 0.1)
        torch.testing.assert_close(got[i:i + 1], want, rtol=1e-5, atol=1e-5)


def test_info_nce_valid_mask_drops_samples_and_their_in_batch_negatives():
    g = torch.Generator().manual_seed(2)
    a, p = torch.randn(3, 4, generator=g), torch.randn(3, 4, generator=g)
    valid = torch.tensor([True, False, True])
    got = losses.info_nce(a, p, None, 0.2, valid=valid, reduction="none")
    assert got[1] == 0
    sub = losses.info_nce(a[[0, 2]], p[[0, 2]], None, 0.2, reduction="none")
    torch.testing.assert_close(got[[0, 2]], sub)
    torch.testing.assert_close(losses.info_nce(a, p, None, 0.2, valid=valid), sub.mean())


def test_info_nce_stable_and_never_nan():
    a = torch.full((2, 3), 1e4, requires_grad=True)
    p = torch.full((2, 3), 1e4)
    n = torch.full((2, 4, 3), -1e4)
    loss = losses.info_nce(a, p, n, 1e-3, normalize=False)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(a.grad).all()
    # every negative absent and no valid sample: 0, with finite gradients
    z = torch.zeros(2, 3, requires_grad=True)
    loss = losses.info_nce(z, torch.zeros(2, 3), torch.zeros(2, 4, 3), 0.07, neg_mask=torch.zeros(2, 4, dtype=bool),
                           valid=torch.zeros(2, dtype=bool))
    loss.backward()
    assert loss.item() == 0 and torch.isfinite(z.grad).all()


def test_info_nce_rejects_bad_arguments():
    a = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="temperature"):
        losses.info_nce(a, a, None, 0.0)
    with pytest.raises(ValueError, match="negatives"):
        losses.info_nce(a, a, torch.zeros(2, 3), 0.1)
    with pytest.raises(ValueError, match="positive"):
        losses.info_nce(a, torch.zeros(3, 3), None, 0.1)


def _hsa_inputs(seed=0, b=6, s=2, g=12, d=16):
    gen = torch.Generator().manual_seed(seed)
    wrist, tpv = torch.randn(b, g, d, generator=gen), torch.randn(b, g, d, generator=gen)
    masks = torch.zeros(b, s, g, dtype=torch.bool)
    for i in range(b):
        for k in range(s):
            start = int(torch.randint(0, g - 3, (1,), generator=gen))
            masks[i, k, start:start + 3] = True
    # tactile tokens that really are what the wrist/TPV boxes see, plus noise
    tac = torch.stack([(losses.masked_mean(wrist, masks[:, k]) + losses.masked_mean(tpv, masks[:, k])) / 2
                       for k in range(s)], 1) + 0.05 * torch.randn(b, s, d, generator=gen)
    return tac, wrist, tpv, masks


def test_hsa_lower_for_aligned_than_shuffled_pairs():
    tac, wrist, tpv, masks = _hsa_inputs()
    alpha = torch.ones(tac.shape[:2])
    aligned = losses.hsa_loss(tac, wrist, tpv, masks, masks, alpha)
    shuffled = losses.hsa_loss(tac[torch.roll(torch.arange(len(tac)), 1)], wrist, tpv, masks, masks, alpha)
    assert aligned["hsa"] < shuffled["hsa"] - 1.0
    assert aligned["hsa_wrist"] < shuffled["hsa_wrist"] and aligned["hsa_tpv"] < shuffled["hsa_tpv"]
    torch.testing.assert_close(aligned["hsa"], aligned["hsa_wrist"] + aligned["hsa_tpv"])


def test_hsa_masks_invisible_frames_and_weights_tpv_by_visibility():
    tac, wrist, tpv, masks = _hsa_inputs(seed=3)
    alpha = torch.ones(tac.shape[:2])
    full = losses.hsa_loss(tac, wrist, tpv, masks, masks, alpha)
    half = losses.hsa_loss(tac, wrist, tpv, masks, masks, 0.5 * alpha)
    torch.testing.assert_close(half["hsa_tpv"], 0.5 * full["hsa_tpv"])
    torch.testing.assert_close(half["hsa_wrist"], full["hsa_wrist"])
    empty = torch.zeros_like(masks)
    t = tac.clone().requires_grad_(True)
    none = losses.hsa_loss(t, wrist, tpv, empty, empty, alpha)
    none["hsa"].backward()
    assert none["hsa"].item() == 0 and torch.isfinite(t.grad).all()
    # a frame whose box is empty contributes nothing: same loss as leaving the frame out
    part = masks.clone()
    part[0] = False
    got = losses.hsa_loss(tac, wrist, tpv, part, part, alpha, in_batch=False)
    ref = losses.hsa_loss(tac[1:], wrist[1:], tpv[1:], masks[1:], masks[1:], alpha[1:], in_batch=False)
    torch.testing.assert_close(got["hsa"], ref["hsa"])


def test_action_l1_masks_padding():
    g = torch.Generator().manual_seed(4)
    pred, target = torch.randn(3, 5, 7, generator=g), torch.randn(3, 5, 7, generator=g)
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[0, 3:] = True
    pad[2, 1:] = True
    want = np.mean([np.abs(pred[i, j] - target[i, j]).sum() for i in range(3) for j in range(5) if not pad[i, j]])
    torch.testing.assert_close(losses.action_l1(pred, target, pad), torch.tensor(want, dtype=torch.float32))
    pred2 = pred.clone()
    pred2[pad] = 1e6  # padded predictions do not matter
    torch.testing.assert_close(losses.action_l1(pred2, target, pad), losses.action_l1(pred, target, pad))
    assert losses.action_l1(pred, target, torch.ones(3, 5, dtype=torch.bool)).item() == 0


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(5)
    mu, logvar = torch.randn(4, 8, generator=g), torch.randn(4, 8, generator=g)
    q = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros(4, 8), torch.ones(4, 8))
    want = torch.distributions.kl_divergence(q, p).sum(-1).mean()
    torch.testing.assert_close(losses.kl_divergence(mu, logvar), want)
    assert losses.kl_divergence(torch.zeros(2, 3), torch.zeros(2, 3)).item() == 0


def test_world_model_loss_stops_gradient_at_target():
    dream = torch.randn(3, 4, requires_grad=True)
    target = torch.randn(3, 4, requires_grad=True)
    loss = losses.world_model_loss(dream, target)
    loss.backward()
    assert target.grad is None and dream.grad is not None
    torch.testing.assert_close(loss, ((dream - target) ** 2).mean())
    valid = torch.tensor([True, False, True])
    torch.testing.assert_close(losses.world_model_loss(dream, target, valid),
                               ((dream - target)[[0, 2]] ** 2).mean())


def test_stage_totals_use_preset_weights():
    tr = get_preset("cpu").train
    a, kl, h, w = (torch.tensor(v) for v in (1.0, 0.5, 2.0, 3.0))
    s1 = losses.stage1_loss(a, kl, h, tr, kl_weight=10.0)
    assert math.isclose(s1.item(), tr.lambda_action * (1.0 + 10.0 * 0.5) + tr.lambda_hsa * 2.0)
    s2 = losses.stage2_loss(a, kl, h, w, tr, kl_weight=10.0)
    assert math.isclose(s2.item(), s1.item() + tr.lambda_w * 3.0)


def test_the_first_action_weight_is_a_weighted_mean_of_the_steps():
    from dtlib.models.losses import action_l1

    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(3, 5, 7, generator=g), torch.randn(3, 5, 7, generator=g)
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[2, 3:] = True
    step = (pred - target).abs().sum(-1)
    keep = (~pad).float()
    assert torch.allclose(action_l1(pred, target, pad, 1.0), (step * keep).sum() / keep.sum())
    w = keep.clone()
    w[:, 0] *= 4.0
    assert torch.allclose(action_l1(pred, target, pad, 4.0), (step * w).sum() / w.sum())
    # a large weight tends to the first step's mean alone
    assert torch.allclose(action_l1(pred, target, pad, 1e6), step[:, 0].mean(), rtol=1e-4)
    with pytest.raises(ValueError, match="first_weight"):
        action_l1(pred, target, pad, 0.0)


def test_per_step_weights_multiply_the_first_step_weight():
    from dtlib.models.losses import action_l1

    g = torch.Generator().manual_seed(1)
    pred, target = torch.randn(3, 5, 7, generator=g), torch.randn(3, 5, 7, generator=g)
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[1, 4:] = True
    weight = torch.rand(3, 5, generator=g) * 3
    step = (pred - target).abs().sum(-1)
    w = (~pad).float() * weight
    w[:, 0] *= 2.0
    assert torch.allclose(action_l1(pred, target, pad, 2.0, weight), (step * w).sum() / w.sum())
    assert torch.allclose(action_l1(pred, target, pad, 1.0, torch.ones(3, 5)), action_l1(pred, target, pad))
    for bad in (torch.ones(3, 4), -torch.ones(3, 5), torch.full((3, 5), float("nan"))):
        with pytest.raises(ValueError, match="weight must be finite"):
            action_l1(pred, target, pad, 1.0, bad)

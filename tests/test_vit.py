"""dtlib.models.vit: shapes, grids, positional embeddings, determinism, bad input."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import PRESET_NAMES, get_preset
from dtlib.models.vit import ViT, from_config, parameter_count, sincos_1d, sincos_2d, to_input


def test_sincos_1d_matches_formula():
    emb = sincos_1d(8, [0, 3])
    i = 1
    omega = 1 / 10000 ** (i / 4)
    assert emb[1, i].item() == pytest.approx(math.sin(3 * omega), abs=1e-6)
    assert emb[1, 4 + i].item() == pytest.approx(math.cos(3 * omega), abs=1e-6)
    assert torch.allclose(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))


def test_sincos_2d_rows_then_columns():
    emb = sincos_2d(8, (2, 3))
    assert emb.shape == (6, 8)
    # token 4 is row 1, column 1: first half encodes the row, second half the column
    assert torch.allclose(emb[4, :4], sincos_1d(4, [1])[0])
    assert torch.allclose(emb[5, 4:], sincos_1d(4, [2])[0])
    assert len({tuple(r.tolist()) for r in emb}) == 6


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_from_config_every_preset(name):
    cfg = get_preset(name).model
    vit = from_config(cfg)
    h, w = cfg.tactile_image_hw
    assert vit.grid_hw == (h // cfg.tactile_patch, w // cfg.tactile_patch)
    assert vit.num_patches == vit.grid_hw[0] * vit.grid_hw[1]
    assert len(vit.blocks) == cfg.tactile_depth and vit.dim == cfg.tactile_dim
    if name == "paper":  # ViT-L/16 at 224²: ~303 M parameters, 14×14 grid; built, not run
        assert vit.grid_hw == (14, 14)
        assert 300e6 < parameter_count(vit) < 310e6
    else:
        x = torch.rand(2, 3, h, w)
        assert vit(x).shape == (2, vit.num_patches, cfg.tactile_dim)


def test_non_square_grid_and_layers():
    vit = ViT((96, 128), patch=16, dim=32, depth=3, heads=4)
    assert vit.grid_hw == (6, 8)
    out, layers = vit(torch.rand(1, 3, 96, 128), return_layers=True)
    assert out.shape == (1, 48, 32) and len(layers) == 3
    out2, (mid,) = vit(torch.rand(1, 3, 96, 128), return_layers=[2])
    assert mid.shape == (1, 48, 32)
    with pytest.raises(ValueError, match="return_layers"):
        vit(torch.rand(1, 3, 96, 128), return_layers=[4])


@settings(max_examples=8, deadline=None)
@given(gh=st.integers(1, 4), gw=st.integers(1, 4), patch=st.sampled_from([4, 8]),
       pos=st.sampled_from(["sincos", "learned"]))
def test_token_count(gh, gw, patch, pos):
    vit = ViT((gh * patch, gw * patch), patch=patch, dim=16, depth=1, heads=2, pos_embed=pos)
    assert vit(torch.rand(3, 3, gh * patch, gw * patch)).shape == (3, gh * gw, 16)


def test_tokens_depend_on_position():
    vit = ViT((16, 16), patch=8, dim=16, depth=1, heads=2).eval()
    x = torch.zeros(1, 3, 16, 16)  # identical patches: only the positional embedding tells them apart
    tok = vit(x)[0]
    assert not torch.allclose(tok[0], tok[3])


def test_same_seed_same_bytes():
    def build():
        torch.manual_seed(5)
        return ViT((32, 48), patch=16, dim=32, depth=2, heads=4, pos_embed="learned")

    a, b = build(), build()
    x = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a(x), b(x))
    torch.manual_seed(6)
    c = ViT((32, 48), patch=16, dim=32, depth=2, heads=4, pos_embed="learned")
    assert not torch.equal(a(x), c(x))


def test_bad_input_names_argument():
    vit = ViT((32, 32), patch=16, dim=16, depth=1, heads=2)
    with pytest.raises(ValueError, match="images"):
        vit(torch.rand(1, 3, 32, 48))
    with pytest.raises(ValueError, match="images"):
        vit(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="images"):
        vit(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match="image_hw"):
        ViT((30, 32), patch=16, dim=16, depth=1, heads=2)
    with pytest.raises(ValueError, match="dim"):
        ViT((32, 32), patch=16, dim=18, depth=1, heads=4)
    with pytest.raises(ValueError, match="pos_embed"):
        ViT((32, 32), patch=16, dim=16, depth=1, heads=2, pos_embed="rope")


def test_to_input_resizes_uint8():
    imgs = torch.full((2, 5, 20, 30, 3), 255, dtype=torch.uint8)
    x = to_input(imgs, (16, 24))
    assert x.shape == (10, 3, 16, 24) and x.dtype == torch.float32
    assert torch.allclose(x, torch.ones_like(x))
    with pytest.raises(ValueError, match="images"):
        to_input(torch.zeros(4, 4), (4, 4))


def test_input_reference_subtracts_a_fixed_image_and_travels_with_the_weights():
    torch.manual_seed(0)
    vit = ViT((32, 48), patch=16, dim=16, depth=1, heads=2)
    x = torch.rand(2, 3, 32, 48)
    plain = vit.patch_embed(x * 2.0 - 1.0).flatten(2).transpose(1, 2) + vit.pos_embed  # independent formula
    assert torch.equal(vit.embed(x), plain)  # the zero reference changes nothing, bit for bit
    ref = torch.rand(3, 32, 48)
    vit.set_input_reference(ref)
    want = vit.patch_embed(2.0 * (x - ref)).flatten(2).transpose(1, 2) + vit.pos_embed
    assert torch.allclose(vit.embed(x), want, atol=1e-5)
    bias_only = vit.patch_embed.bias[None, None] + vit.pos_embed  # the reference itself embeds as "nothing"
    assert torch.allclose(vit.embed(ref[None]), bias_only, atol=1e-5)
    other = ViT((32, 48), patch=16, dim=16, depth=1, heads=2)
    other.load_state_dict(vit.state_dict())
    assert torch.allclose(other(x), vit(x))
    vit.set_input_reference(None)
    assert torch.equal(vit.embed(x), plain)
    with pytest.raises(ValueError, match="image"):
        vit.set_input_reference(torch.rand(3, 16, 16))
    gain = torch.tensor([2.0, 3.0, 4.0])
    vit.set_input_reference(ref, gain)
    want = vit.patch_embed(2.0 * (x - ref) * gain[None, :, None, None]).flatten(2).transpose(1, 2) + vit.pos_embed
    assert torch.allclose(vit.embed(x), want, atol=1e-5)
    with pytest.raises(ValueError, match="scale"):
        vit.set_input_reference(ref, -1.0)
    with pytest.raises(ValueError, match="scale"):
        vit.set_input_reference(ref, torch.ones(2))

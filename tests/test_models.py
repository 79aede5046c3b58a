"""dtlib.models: shapes, gradient isolation, one pass of the encoder, bad batches, ensembling, paper preset."""

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import get_preset
from dtlib.models import TemporalEnsembler, ThinkDreamAct, offline_ensemble, trainable_parameters
from dtlib.models.encoders import RGBEncoder, TactileHead, box_token_masks, rgb_grid_hw
from dtlib.models.token_cache import TokenCache, build_token_cache

pytestmark = pytest.mark.usefixtures("one_thread")


def make_batch(preset, b=3, seed=0, cached_model=None):
    g = torch.Generator().manual_seed(seed)
    cfg = preset.model
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    u8 = dict(dtype=torch.uint8, generator=g)
    box = torch.tensor([[0.1 * W, 0.1 * H, 0.5 * W, 0.6 * H, 1.0], [0.5 * W, 0.3 * H, 0.9 * W, 0.9 * H, 0.6]])
    boxes = box.expand(b, 2, 5).clone()
    boxes[0, 1] = 0  # one sensor out of view
    batch = {"obs/tpv_rgb": torch.randint(0, 256, (b, H, W, 3), **u8),
             "obs/wrist_rgb": torch.randint(0, 256, (b, H, W, 3), **u8),
             "obs/tactile_rgb": torch.randint(0, 256, (b, 2, h, w, 3), **u8),
             "future/tactile_rgb": torch.randint(0, 256, (b, 2, h, w, 3), **u8),
             "obs/joint_pos": torch.randn(b, 6, generator=g), "obs/gripper": torch.rand(b, generator=g),
             "lang_emb": torch.randn(b, 384, generator=g),
             "action": torch.randn(b, cfg.chunk, 7, generator=g),
             "action_is_pad": torch.arange(cfg.chunk).expand(b, -1) >= cfg.chunk - 2,
             "obs/box_wrist": boxes, "obs/box_tpv": boxes.clone()}
    return batch


def to_cached(model, batch):
    rgb, tac = model.policy.frozen_features(batch)
    _, fut = model.policy.frozen_features({**batch, "obs/tactile_rgb": batch["future/tactile_rgb"]})
    out = {k: v for k, v in batch.items() if not k.endswith("_rgb")}
    out.update({"tokens/tpv_rgb": rgb[0], "tokens/wrist_rgb": rgb[1], "tokens/tactile_rgb": tac,
                "tokens/future_tactile_rgb": fut})
    return out


@pytest.fixture(scope="module")
def smoke():
    torch.manual_seed(0)
    preset = get_preset("smoke")
    return preset, ThinkDreamAct(preset.model)


@pytest.mark.parametrize("name", ["smoke", "cpu"])
def test_shapes(name):
    torch.manual_seed(0)
    preset = get_preset(name)
    cfg = preset.model
    model = ThinkDreamAct(cfg)
    batch = make_batch(preset)
    out = model(batch, stage=2)
    G = model.policy.num_rgb_tokens
    assert model.policy.grid_hw == rgb_grid_hw(cfg.rgb_image_hw, cfg.rgb_layers)
    assert out.actions.shape == out.draft.shape == (3, cfg.chunk, 7)
    assert out.dream.shape == out.target.shape == (3, 2 * cfg.tactile_dim)
    assert out.encoded.memory.shape == (3, 3 + 2 * G + 2, cfg.hidden_dim)
    assert out.encoded.tap_tpv.shape == out.encoded.tap_wrist.shape == (3, G, cfg.hidden_dim)
    assert out.encoded.tap_tactile.shape == (3, 2, cfg.hidden_dim)
    model.eval()
    assert model.act({k: v for k, v in batch.items() if k != "action"}).shape == (3, cfg.chunk, 7)
    terms = model.losses(batch, preset.train, 2, preset.sim.image_hw)
    assert all(torch.isfinite(v) for v in terms.values())


@pytest.mark.parametrize("hw,layers", [((36, 64), 2), ((72, 128), 3), ((37, 65), 1), ((120, 160), 4)])
def test_rgb_grid_matches_trunk(hw, layers):
    enc = RGBEncoder(8, hw, layers)
    feat = enc.features(torch.zeros(1, *hw, 3, dtype=torch.uint8))
    assert feat.shape == (1, enc.num_tokens, enc.channels)
    assert enc.grid_hw == rgb_grid_hw(hw, layers)


def test_frozen_encoders_are_seeded_independently_of_the_global_rng():
    cfg = get_preset("smoke").model
    torch.manual_seed(1)
    a = ThinkDreamAct(cfg)
    torch.manual_seed(2)
    b = ThinkDreamAct(cfg)
    for ma, mb in ((a.policy.rgb["tpv_rgb"].trunk, b.policy.rgb["tpv_rgb"].trunk), (a.world_model, b.world_model)):
        for pa, pb in zip(ma.parameters(), mb.parameters(), strict=True):
            assert torch.equal(pa, pb)
    assert not torch.equal(a.policy.queries, b.policy.queries)


def test_no_gradient_reaches_the_draft_or_the_frozen_world_model(smoke):
    preset, model = smoke
    model.train()
    model.zero_grad(set_to_none=True)
    batch = make_batch(preset)
    out = model(batch, stage=2)
    assert not out.draft.requires_grad and not out.target.requires_grad
    # L_W alone trains F_η only: nothing flows back into the policy through the (stop-gradient) draft
    from dtlib.models import losses

    losses.world_model_loss(out.dream, out.target).backward()
    assert all(p.grad is None for p in model.policy.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.forecaster.parameters())
    model.zero_grad(set_to_none=True)
    terms = model.losses(batch, preset.train, 2, preset.sim.image_hw)
    terms["total"].backward()
    assert all(p.grad is None for p in model.world_model.parameters())
    for cam in ("tpv_rgb", "wrist_rgb"):
        assert all(p.grad is None for p in model.policy.rgb[cam].trunk.parameters())
    assert model.policy.decoder[-1].linear1.weight.grad is not None
    assert model.policy.tactile.heads[0].adapter.alpha.grad is not None


def test_draft_gets_no_gradient_even_when_final_depends_on_it(smoke):
    preset, model = smoke
    model.train()
    batch = make_batch(preset)
    torch.manual_seed(3)
    out = model(batch, stage=2)
    d = torch.autograd.grad(out.actions.sum(), model.forecaster.net[-1].weight, retain_graph=True)[0]
    assert d.abs().sum() > 0  # the final action does depend on the dream (and thus on F_η)
    assert out.draft.grad_fn is None


def test_encoder_runs_once_decoder_twice_per_control_step(smoke):
    preset, model = smoke
    model.eval()
    calls = {"enc": 0, "dec": 0, "vit": 0}
    hooks = [model.policy.encoder[0].register_forward_hook(lambda *a: calls.__setitem__("enc", calls["enc"] + 1)),
             model.policy.decoder[0].register_forward_hook(lambda *a: calls.__setitem__("dec", calls["dec"] + 1)),
             model.world_model.register_forward_hook(lambda *a: calls.__setitem__("vit", calls["vit"] + 1))]
    obs = {k: v for k, v in make_batch(preset).items() if k != "action"}
    model.act(obs)
    for h in hooks:
        h.remove()
    assert calls == {"enc": 1, "dec": 2, "vit": 1}


def test_inference_uses_zero_latent_and_last_decoder_layer(smoke):
    preset, model = smoke
    model.eval()
    obs = {k: v for k, v in make_batch(preset).items() if k != "action"}
    a1, a2 = model.act(obs), model.act(obs)
    assert torch.equal(a1, a2)
    enc = model.policy.encode(obs, with_actions=False)
    # latent 0: the encoder's first token is latent_proj(0) + its position
    with torch.no_grad():
        want = model.act(obs, dream=False)
        got = model.policy.decode(enc.memory, model.policy.null(3))
    torch.testing.assert_close(got, want)
    # the last decoder layer shapes the output (ACT #25 used the first)
    last = model.policy.decoder[-1]
    saved = {k: v.clone() for k, v in last.state_dict().items()}
    with torch.no_grad():
        last.linear2.weight.mul_(3.0)
    changed = model.act(obs)
    last.load_state_dict(saved)
    assert not torch.allclose(changed, a1)


def test_cached_tokens_give_the_same_actions(smoke):
    preset, model = smoke
    model.eval()
    batch = make_batch(preset)
    obs = {k: v for k, v in batch.items() if k != "action"}
    cached = {k: v for k, v in to_cached(model, batch).items() if k != "action"}
    torch.testing.assert_close(model.act(cached), model.act(obs))


def test_tap_is_the_hsa_layer_output(smoke):
    preset, model = smoke
    model.eval()
    seen = {}
    layer = model.policy.encoder[preset.model.hsa_layer - 1]
    h = layer.register_forward_hook(lambda m, i, o: seen.__setitem__("out", o))
    with torch.no_grad():
        enc = model.policy.encode(make_batch(preset))
    h.remove()
    G = model.policy.num_rgb_tokens
    torch.testing.assert_close(enc.tap_wrist, seen["out"][:, 3 + G:3 + 2 * G])
    torch.testing.assert_close(enc.tap_tactile, seen["out"][:, -2:])


@pytest.mark.parametrize("key,bad,match", [
    ("obs/joint_pos", None, "obs/joint_pos"),
    ("lang_emb", torch.zeros(3, 5), "lang_emb"),
    ("obs/tactile_rgb", torch.zeros(3, 1, 60, 80, 3, dtype=torch.uint8), "obs/tactile_rgb"),
    ("obs/gripper", torch.tensor([0.0, float("nan"), 0.0]), "obs/gripper"),
    ("action", torch.zeros(3, 2, 7), "action"),
    ("obs/box_wrist", torch.zeros(3, 2, 4), "obs/box_wrist"),
    ("future/tactile_rgb", None, "future/tactile_rgb"),
])
def test_bad_batch_names_the_key(smoke, key, bad, match):
    preset, model = smoke
    batch = make_batch(preset)
    if bad is None:
        del batch[key]
    else:
        batch[key] = bad
    with pytest.raises(ValueError, match=match):
        model.losses(batch, preset.train, 2, preset.sim.image_hw)


def test_box_token_masks_follow_box_to_patch_mask():
    from dtlib.core.camera import Box, box_to_patch_mask

    boxes = np.array([[[4.0, 2.0, 30.0, 20.0, 0.7], [0, 0, 0, 0, 0]]], np.float32)
    masks, alpha = box_token_masks(boxes, (5, 8), (36, 64), "overlap")
    want = box_to_patch_mask(Box(4.0, 2.0, 30.0, 20.0, 0.7), (5, 8), (36, 64), "overlap").ravel()
    assert np.array_equal(masks[0, 0].numpy(), want) and not masks[0, 1].any()
    np.testing.assert_allclose(alpha.numpy(), [[0.7, 0.0]])


def test_adapter_and_pooling_count_5_5M_per_sensor_at_D1024():
    cfg = get_preset("paper").model
    head = TactileHead(cfg)
    D, h = 1024, 512
    adapter = 2 * D + (D * h + h) + (h * h + h) + (h * D + D) + 1  # LN, 3 linears, α
    pooling = D + 3 * D * D + 3 * D + D * D + D  # query, in-projection, out-projection
    n = sum(p.numel() for p in head.parameters() if p.requires_grad)
    assert n == adapter + pooling
    assert 5.4e6 < n < 5.6e6
    assert abs(head.adapter.alpha.item() - 0.1) < 1e-7 and head.adapter.alpha.requires_grad


@settings(max_examples=30, deadline=None)
@given(T=st.integers(1, 25), H=st.integers(1, 8), k=st.sampled_from([0.0, 0.01, 0.5]),
       order=st.sampled_from(["age", "act"]), seed=st.integers(0, 1000))
def test_online_ensembling_equals_offline(T, H, k, order, seed):
    rng = np.random.default_rng(seed)
    chunks = rng.normal(size=(T, H, 3))
    chunks[rng.random((T, H)) < 0.3] = 0.0  # rows with exact zeros must not be dropped (docs/ARCHITECTURE.md §9)
    ens = TemporalEnsembler(k, H, 3, order)
    online = np.stack([ens.step(c) for c in chunks])
    np.testing.assert_allclose(online, offline_ensemble(chunks, k, order), rtol=1e-10, atol=1e-12)


def test_ensembling_weights_by_age_hand_example():
    ens = TemporalEnsembler(k=1.0, chunk=2, action_dim=1, order="age")
    ens.step(np.array([[1.0], [10.0]]))
    got = ens.step(np.array([[0.0], [5.0]]))  # step 1: old prediction 10 (age 1), new 0 (age 0)
    np.testing.assert_allclose(got, [(np.exp(-1) * 10 + 0) / (np.exp(-1) + 1)])
    with pytest.raises(ValueError, match="chunk"):
        ens.step(np.zeros((3, 1)))


def test_token_cache_roundtrip(tmp_path, smoke):
    from dtlib.data.episode import open_episode

    h5py = pytest.importorskip("h5py")
    preset, model = smoke
    path = tmp_path / "ep.h5"
    rng = np.random.default_rng(0)
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    frames = {"obs/tpv_rgb": rng.integers(0, 255, (4, H, W, 3), dtype=np.uint8),
              "obs/wrist_rgb": rng.integers(0, 255, (4, H, W, 3), dtype=np.uint8),
              "obs/tactile_rgb": rng.integers(0, 255, (4, 2, h, w, 3), dtype=np.uint8)}

    class FakeEpisode:  # the cache only reads the three image streams
        steps = 4

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def read(self, key, index=slice(None), check=True):
            return frames[key][index]

    import dtlib.data.episode

    with h5py.File(path, "w"):
        pass
    saved = dtlib.data.episode.open_episode
    dtlib.data.episode.open_episode = lambda p: FakeEpisode()
    try:
        folder = build_token_cache([path], model.policy, root=tmp_path / "cache", batch_size=3, progress=False)
    finally:
        dtlib.data.episode.open_episode = saved
    assert open_episode is saved
    cache = TokenCache(folder)
    batch = {"episode": torch.tensor([0, 0]), "t": torch.tensor([1, 3]), "obs/joint_pos": torch.zeros(2, 6)}
    out = cache.attach(batch, [path], dream_horizon=2)
    rgb, tac = model.policy.frozen_features({"obs/tpv_rgb": frames["obs/tpv_rgb"][[1, 3]],
                                             "obs/wrist_rgb": frames["obs/wrist_rgb"][[1, 3]],
                                             "obs/tactile_rgb": frames["obs/tactile_rgb"][[1, 3]]})
    torch.testing.assert_close(out["tokens/tpv_rgb"], rgb[0], atol=2e-2, rtol=2e-3)  # float16 storage
    torch.testing.assert_close(out["tokens/tactile_rgb"], tac, atol=2e-2, rtol=2e-3)
    torch.testing.assert_close(out["tokens/future_tactile_rgb"][1], out["tokens/tactile_rgb"][1])  # clamped
    assert "obs/tpv_rgb" not in out


def test_language_encoder_offline_and_cached(tmp_path):
    from dtlib.models.encoders import LanguageEncoder

    enc = LanguageEncoder("minilm", cache_dir=tmp_path)
    e = enc.embed(["insert the peg into the hole", "insert the peg in the hole", "stabilise the tool"])
    assert e.shape == (3, 384) and torch.isfinite(e).all()
    sim = e @ e.T
    assert sim[0, 1] > sim[0, 2]
    again = LanguageEncoder("minilm", cache_dir=tmp_path)  # from the disk cache: no model load
    torch.testing.assert_close(again.embed(["stabilise the tool"]), e[2:])
    assert again._model is None
    # `known` instructions ride along with the first load, so a later process never loads the model for them
    alone = LanguageEncoder("minilm").embed(["put the large gear onto the shaft"])
    primed = LanguageEncoder("minilm", cache_dir=tmp_path / "k", known=("put the large gear onto the shaft",))
    primed.embed(["stabilise the tool"])
    later = LanguageEncoder("minilm", cache_dir=tmp_path / "k")
    torch.testing.assert_close(later.embed(["put the large gear onto the shaft"]), alone, atol=1e-5, rtol=0)
    assert later._model is None and len(list((tmp_path / "k").glob("lang-*.npy"))) == 2
    with pytest.raises(ValueError, match="clip_text_path"):
        LanguageEncoder("clip", clip_path=str(tmp_path / "missing"))


def test_paper_preset_one_optimisation_step_batch_2():
    torch.manual_seed(0)
    preset = get_preset("paper")
    cfg = preset.model
    model = ThinkDreamAct(cfg)
    assert model.policy.tactile.head_parameter_count() == pytest.approx(5.5e6, rel=0.01)
    assert len(model.policy.decoder) == 7 and len(model.policy.encoder) == 4 and cfg.chunk == 45
    batch = make_batch(preset, b=2)
    # the frozen ViT-L's patch tokens are what the cache stores (it is never trained); RGB runs from images
    D, N = cfg.tactile_dim, model.world_model.num_patches
    g = torch.Generator().manual_seed(1)
    for key in ("obs/tactile_rgb", "future/tactile_rgb"):
        del batch[key]
    batch["tokens/tactile_rgb"] = torch.randn(2, 2, N, D, generator=g)
    batch["tokens/future_tactile_rgb"] = torch.randn(2, 2, N, D, generator=g)
    params = trainable_parameters(model)
    opt = torch.optim.AdamW(params, lr=preset.train.lr, weight_decay=preset.train.weight_decay)
    before = model.policy.decoder[-1].linear1.weight.detach().clone()
    terms = model.losses(batch, preset.train, 2, preset.sim.image_hw)
    terms["total"].backward()
    opt.step()
    assert torch.isfinite(terms["total"])
    assert not torch.equal(before, model.policy.decoder[-1].linear1.weight)
    assert model.policy.rgb["tpv_rgb"].proj.weight.grad is not None  # the 1×1 projection trains
    assert all(p.grad is None for p in model.policy.rgb["tpv_rgb"].trunk.parameters())  # frozen (App. B)
    assert all(p.grad is None for p in model.world_model.parameters())


def test_hsa_probe_on_the_synthetic_stand_in_learns_alignment():
    from dtlib.models.act import ACTPolicy
    from dtlib.train import hsa_alignment as hp

    preset = get_preset("smoke")
    frames = hp.synthetic_frames(preset, 24, seed=0)
    assert "SYNTHETIC" in frames.source and len(frames) == 24
    assert frames.tpv.shape == (24, *preset.sim.image_hw, 3) and frames.tactile.shape[1] == 2
    assert (frames.box_wrist[:, :, 4].max(1) > 0).all()
    again = hp.synthetic_frames(preset, 24, seed=0)
    assert np.array_equal(frames.wrist, again.wrist) and np.array_equal(frames.box_tpv, again.box_tpv)
    torch.manual_seed(0)
    policy = ACTPolicy(preset.model)
    feat = hp.frozen_features(policy, frames)
    before = hp.evaluate(policy, feat)
    history = hp.train_hsa(policy, feat, steps=40, batch_size=8, lr=3e-3, seed=0, progress=False)
    after = hp.evaluate(policy, feat)
    assert len(history) == 40 and np.isfinite(history).all()
    assert float(after["hsa"]) < float(before["hsa"]) - 1.0
    assert hp.hit_rate(after["sim_wrist"], feat.wrist_mask) > hp.chance_rate(feat.wrist_mask)


def test_hit_rate_and_chance():
    from dtlib.train.hsa_alignment import chance_rate, hit_rate

    mask = torch.tensor([[[True, False, False, False]], [[False, False, False, False]]])
    sim = torch.tensor([[[0.9, 0.1, 0.0, 0.0]], [[0.0, 1.0, 0.0, 0.0]]])
    assert hit_rate(sim, mask) == 1.0 and chance_rate(mask) == 0.25
    assert hit_rate(-sim, mask) == 0.0


def test_same_seed_same_model_and_losses():
    from dataclasses import replace

    preset = get_preset("smoke")
    cfg = replace(preset.model, dropout=0.1)
    outs = []
    for _ in range(2):
        torch.manual_seed(7)
        model = ThinkDreamAct(cfg)
        terms = model.losses(make_batch(preset), preset.train, 2, preset.sim.image_hw)
        outs.append((model.state_dict(), {k: v.item() for k, v in terms.items()}))
    assert outs[0][1] == outs[1][1]
    assert all(torch.equal(v, outs[1][0][k]) for k, v in outs[0][0].items())


def test_learned_null_dream_trains_in_stage_1():
    from dataclasses import replace

    preset = get_preset("smoke")
    torch.manual_seed(0)
    model = ThinkDreamAct(replace(preset.model, learned_null=True))
    model.losses(make_batch(preset), preset.train, 1, preset.sim.image_hw)["total"].backward()
    assert model.policy.null_dream.grad is not None and model.policy.null_dream.grad.abs().sum() > 0
    torch.manual_seed(0)
    zeros = ThinkDreamAct(preset.model)
    assert not zeros.policy.null_dream.requires_grad and not zeros.policy.null_dream.any()


def test_trainable_rgb_trunk_gets_gradients_and_refuses_cached_features():
    from dataclasses import replace

    preset = get_preset("smoke")
    torch.manual_seed(0)
    model = ThinkDreamAct(replace(preset.model, rgb_frozen=False))
    batch = make_batch(preset)
    model.losses(batch, preset.train, 1, preset.sim.image_hw)["total"].backward()
    assert model.policy.rgb["wrist_rgb"].trunk[0].weight.grad is not None
    assert all(p.grad is None for p in model.world_model.parameters())
    with pytest.raises(ValueError, match="tokens/tpv_rgb"):
        model.policy.frozen_features({**batch, "tokens/tpv_rgb": torch.zeros(3, 40, 128)})


def test_a_fresh_frozen_rgb_trunk_uses_its_stored_batchnorm_statistics():
    """Before any .train()/.eval() call: a frame's features do not depend on the other frames of its batch."""
    enc = RGBEncoder(16, (36, 64), layers=2, frozen=True)
    assert not enc.trunk.training
    x = torch.rand(4, 3, 36, 64)
    with torch.no_grad():
        alone, together = enc.trunk(x[:1]), enc.trunk(x)[:1]
    torch.testing.assert_close(alone, together, rtol=1e-4, atol=1e-5)


def test_a_wrist_crop_feeds_the_trunk_the_cut_out_pixels(smoke):
    from dataclasses import replace

    from dtlib.models.encoders import crop_pixels
    from dtlib.models.token_cache import encoder_fingerprint

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 255, (2, 72, 128, 3), dtype=np.uint8)
    crop = (0.0, 0.25, 0.75, 0.5)
    rows, cols = crop_pixels(crop, (72, 128))
    assert (rows, cols) == (slice(0, 54), slice(32, 96))
    whole = RGBEncoder(8, (36, 64), 2, seed=1)
    cut = RGBEncoder(8, (36, 64), 2, seed=1, crop=crop)
    torch.testing.assert_close(cut.features(frames), whole.features(frames[:, 0:54, 32:96]))
    assert not torch.allclose(cut.features(frames), whole.features(frames))
    preset, _ = smoke
    plain = ThinkDreamAct(preset.model).policy
    cropped = ThinkDreamAct(replace(preset.model, wrist_crop=crop)).policy
    assert cropped.rgb["wrist_rgb"].crop == crop and cropped.rgb["tpv_rgb"].crop == (0.0, 0.0, 1.0, 1.0)
    assert encoder_fingerprint(cropped) != encoder_fingerprint(plain)  # a cropped cache is another cache
    assert encoder_fingerprint(ThinkDreamAct(preset.model).policy) == encoder_fingerprint(plain)
    for bad in [(0.0, 0.5, 1.0, 0.6), (0.0, 0.0, 0.0, 1.0), (-0.1, 0.0, 0.5, 0.5), (0.0, 0.0, 1.0)]:
        with pytest.raises(ValueError, match="wrist_crop"):
            ThinkDreamAct(replace(preset.model, wrist_crop=bad))


def _fake_episodes(frames: dict):
    """An `open_episode` stand-in over in-memory frames {path: {key: array}} (the cache reads only the image
    streams)."""

    class FakeEpisode:
        def __init__(self, path):
            self.data = frames[Path(path)]
            self.steps = len(self.data["obs/tpv_rgb"])

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def read(self, key, index=slice(None), check=True):
            return self.data[key][index]

    return FakeEpisode


def test_the_token_cache_keeps_a_hybrid_manifests_namesakes_apart(tmp_path, smoke, monkeypatch):
    """A hybrid manifest holds ``mujoco/<task>/<name>.h5`` and the PyBullet episode of the same name: each gets its
    own tokens (before TRAINING §30 the PyBullet one was given its MuJoCo namesake's), and two files that would still
    share a name are refused."""
    import dtlib.data.episode

    preset, model = smoke
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    rng = np.random.default_rng(1)
    paths = [tmp_path / engine / "peg_in_hole" / "peg_in_hole_s0_00000.h5" for engine in ("mujoco", "pybullet")]
    frames = {}
    for path, steps in zip(paths, (4, 3), strict=True):
        path.parent.mkdir(parents=True)
        path.touch()
        frames[path] = {"obs/tpv_rgb": rng.integers(0, 255, (steps, H, W, 3), dtype=np.uint8),
                        "obs/wrist_rgb": rng.integers(0, 255, (steps, H, W, 3), dtype=np.uint8),
                        "obs/tactile_rgb": rng.integers(0, 255, (steps, 2, h, w, 3), dtype=np.uint8)}

    monkeypatch.setattr(dtlib.data.episode, "open_episode", _fake_episodes(frames))
    folder = build_token_cache(paths, model.policy, root=tmp_path / "cache", batch_size=2, progress=False)
    cache = TokenCache(folder)
    for path in paths:
        tokens = cache.episode(path, "tpv_rgb")
        rgb, _ = model.policy.frozen_features({k: v for k, v in frames[path].items()})
        assert len(tokens) == len(frames[path]["obs/tpv_rgb"])
        torch.testing.assert_close(torch.from_numpy(np.asarray(tokens, np.float32)), rgb[0], atol=2e-2, rtol=2e-3)
    twin = tmp_path / "other" / "mujoco" / "peg_in_hole" / "peg_in_hole_s0_00000.h5"
    twin.parent.mkdir(parents=True)
    twin.touch()
    frames[twin] = frames[paths[0]]
    with pytest.raises(ValueError, match="would share the token cache's name"):
        build_token_cache([paths[0], twin], model.policy, root=tmp_path / "cache", progress=False)


def test_a_subsets_token_cache_links_its_supersets_tokens_and_never_a_changed_files(tmp_path, smoke, monkeypatch):
    """A build takes each episode's tokens from a complete cache of the same encoders that holds it unchanged (hard
    links, nothing encoded), and encodes the episodes whose file changed since that cache was built."""
    import os

    import dtlib.data.episode
    import dtlib.models.token_cache as TC

    preset, model = smoke
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    rng = np.random.default_rng(2)
    paths = [tmp_path / "mujoco" / "peg_in_hole" / f"peg_in_hole_s0_{i:05d}.h5" for i in range(3)]
    frames = {}
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
        frames[path] = {"obs/tpv_rgb": rng.integers(0, 255, (3, H, W, 3), dtype=np.uint8),
                        "obs/wrist_rgb": rng.integers(0, 255, (3, H, W, 3), dtype=np.uint8),
                        "obs/tactile_rgb": rng.integers(0, 255, (3, 2, h, w, 3), dtype=np.uint8)}

    monkeypatch.setattr(dtlib.data.episode, "open_episode", _fake_episodes(frames))
    root = tmp_path / "cache"
    full = build_token_cache(paths, model.policy, root=root, progress=False)
    encoded = []
    real = TC.episode_tokens
    monkeypatch.setattr(TC, "episode_tokens", lambda policy, f, bs=32: encoded.append(Path(f)) or real(policy, f, bs))
    subset = build_token_cache(paths[:2], model.policy, root=root, progress=False)
    assert subset != full and encoded == []
    for path in paths[:2]:
        for stream in TC.streams_of(model.policy):
            a, b = (folder / f"{TC._stem(path)}.{stream}.npy" for folder in (full, subset))
            assert os.path.samefile(a, b)  # a hard link: no second copy on disk
            np.testing.assert_array_equal(TokenCache(subset).episode(path, stream), TokenCache(full).episode(path,
                                                                                                            stream))
    paths[2].write_bytes(b"changed")  # the superset's key no longer matches its files: nothing is taken from it
    build_token_cache([paths[1], paths[2]], model.policy, root=root, progress=False)
    assert encoded == [paths[2]]  # paths[1] from the subset's cache, which still matches; paths[2] encoded anew

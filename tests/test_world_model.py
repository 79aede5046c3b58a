"""dtlib.models.world_model / jepa_masks / jepa_data: masks, loss over masked indices, EMA, collapse watch,
checkpoint resume, the frozen-encoder contract, the CLI."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import get_preset
from dtlib.data.clips import (
    ClipSampler,
    clips_to_float,
    split_episodes,
    streams_from_arrays,
    synthetic_episode,
    tactile_labels,
)
from dtlib.models.masks import ClipMask, block_mask, future_mask, sample_mask
from dtlib.models.vit import ViT
from dtlib.models.world_model import (
    CHECKPOINT,
    ENCODER,
    CollapseError,
    WorldModel,
    build,
    embedding_stats,
    encoder_kwargs,
    load_encoder,
    model_from_checkpoint,
    sincos_3d,
)
from dtlib.train.world_model import check_collapse, ema_momentum, pretrain

SMOKE = get_preset("smoke")


def tiny_preset(**wm):
    base = dict(steps=6, batch_size=2, log_every=2, collapse_after=10_000, snapshots=3)
    base.update(wm)
    return replace(SMOKE, world_model=replace(SMOKE.world_model, **base))


def smoke_streams(n=2, steps=24, modality="tactile", preset=SMOKE):
    eps = [synthetic_episode(steps, preset.sim.tactile_hw, preset.sim.image_hw, seed=i) for i in range(n)]
    kw = encoder_kwargs(preset.model, preset.world_model, modality)
    return streams_from_arrays(eps, modality, kw["image_hw"], preset.world_model.clip_stride)


# ----- masks ----------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(clip_len=st.integers(2, 8), gh=st.integers(1, 4), gw=st.integers(1, 5), spatial=st.booleans(),
       seed=st.integers(0, 1000), data=st.data())
def test_mask_partitions_tokens(clip_len, gh, gw, spatial, seed, data):
    horizon_max = data.draw(st.integers(1, clip_len - 1))
    m = sample_mask(clip_len, (gh, gw), horizon_max, torch.Generator().manual_seed(seed), spatial)
    n = gh * gw
    ctx, tgt = set(m.context_index().tolist()), set(m.target_index().tolist())
    assert ctx.isdisjoint(tgt) and ctx | tgt == set(range(clip_len * n))
    assert 1 <= m.horizon <= horizon_max and ctx
    future = set(range((clip_len - m.horizon) * n, clip_len * n))
    assert future <= tgt  # every patch of the hidden future frames is a target
    assert all(i // n < clip_len - m.horizon for i in ctx)  # the student never sees the future
    if not spatial:
        assert tgt == future


def test_block_mask_area_and_never_everything():
    g = torch.Generator().manual_seed(0)
    areas = [block_mask((6, 8), 0.25, g).mean() for _ in range(200)]
    assert 0.15 < np.mean(areas) < 0.35
    assert all(not block_mask((1, 2), 0.9, g).all() for _ in range(20))


def test_mask_rejects_bad_horizon():
    with pytest.raises(ValueError, match="horizon"):
        future_mask(4, (2, 2), 4)
    with pytest.raises(ValueError, match="horizon_max"):
        sample_mask(4, (2, 2), 0, torch.Generator())


def test_sincos_3d_distinct_positions():
    pos = sincos_3d(16, 3, (2, 2))
    assert pos.shape == (12, 16)
    assert len({tuple(r.round(decimals=5).tolist()) for r in pos}) == 12


# ----- data -----------------------------------------------------------------------------------------
def test_tactile_labels_against_hand_computation():
    depth = np.zeros((2, 4, 6), np.float32)
    depth[1, 1, 4] = 0.5  # one pixel pressed: row 1, column 4
    shear = np.zeros((2, 4, 6, 2), np.float32)
    shear[1, 1, 4] = (0.0, -0.3)
    lab = tactile_labels(depth, shear)
    assert np.isnan(lab["contact_position"][0]).all() and np.isnan(lab["slip_direction"][0]).all()
    np.testing.assert_allclose(lab["contact_position"][1], [4.5 / 6, 1.5 / 4])
    np.testing.assert_allclose(lab["indentation_depth"][:, 0], [0.0, 0.5])
    np.testing.assert_allclose(lab["slip_direction"][1], [0.0, -1.0])


def test_in_hand_offset_is_labelled_only_while_both_gels_touch():
    t = 5
    depth = np.zeros((t, 2, 4, 6), np.float32)
    depth[1:, 0, 1, 2] = 0.4  # left gel touches from step 1
    depth[3:, 1, 2, 3] = 0.4  # right gel from step 3
    arrays = {"obs/tactile_rgb": np.zeros((t, 2, 4, 6, 3), np.uint8), "obs/tactile_depth": depth,
              "obs/tactile_shear": np.zeros((t, 2, 4, 6, 2), np.float32),
              "privileged/in_hand_offset": np.arange(3 * t, dtype=np.float32).reshape(t, 3)}
    s = streams_from_arrays([arrays], "tactile", (4, 6), 1)
    for side in (0, 1):
        lab = s.labels["in_hand_offset"][side]
        assert np.isnan(lab[:3]).all()
        np.testing.assert_array_equal(lab[3:], arrays["privileged/in_hand_offset"][3:])
    assert np.isfinite(s.labels["contact_position"][0][1:]).all()  # per-finger labels are unaffected


def test_streams_and_sampler_are_seeded():
    s = smoke_streams()
    assert len(s.frames) == 4 and s.view == [0, 1, 0, 1] and s.episode == [0, 0, 1, 1]
    assert s.frames[0].shape == (12, *SMOKE.model.tactile_image_hw, 3)
    a = ClipSampler(s.frames, 4, seed=3).sample(5)
    b = ClipSampler(s.frames, 4, seed=3).sample(5)
    assert a.shape == (5, 4, *SMOKE.model.tactile_image_hw, 3) and torch.equal(a, b)
    with pytest.raises(ValueError, match="clip_len"):
        ClipSampler(s.frames, 99, seed=0)
    with pytest.raises(ValueError, match="modality"):
        streams_from_arrays([], "audio", (8, 8), 1)


def test_split_holds_out_whole_episodes():
    train, held = split_episodes(8, 0.25, seed=1)
    assert len(held) == 2 and set(train) | set(held) == set(range(8)) and not set(train) & set(held)
    assert split_episodes(8, 0.25, seed=1) == (train, held)


# ----- model ----------------------------------------------------------------------------------------
def clips(b=2, preset=SMOKE, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = preset.model.tactile_image_hw
    return torch.rand(b, preset.world_model.clip_len, 3, h, w, generator=g)


@pytest.mark.parametrize("scope", ["frame", "clip"])
def test_student_never_sees_masked_frames(scope):
    p = tiny_preset(encoder_scope=scope)
    model = build(p)
    x = clips(preset=p)
    mask = future_mask(p.world_model.clip_len, model.grid_hw, 2)
    y = x.clone()
    y[:, -2:] = torch.rand_like(y[:, -2:])  # change only the hidden future
    assert torch.equal(model.predict(x, mask), model.predict(y, mask))
    assert not torch.equal(model.targets(x), model.targets(y))


def test_loss_is_l2_over_masked_indices_only():
    p = tiny_preset()
    model = build(p)
    x = clips(preset=p)
    mask = sample_mask(p.world_model.clip_len, model.grid_hw, 2, torch.Generator().manual_seed(0), True)
    loss, _ = model.loss(x, mask)
    full = model.targets(x)  # independent reference: full clip, then pick M
    pred = model.predict(x, mask)
    ref = ((pred - full[:, mask.target_index()]) ** 2).sum(-1).mean()
    assert loss.item() == pytest.approx(ref.item(), rel=1e-5)
    l1 = WorldModel(model.encoder_kwargs, replace(p.world_model, loss="l1"))
    l1.load_state_dict(model.state_dict())
    assert l1.loss(x, mask)[0].item() == pytest.approx((pred - full[:, mask.target_index()]).abs().mean().item(),
                                                       rel=1e-5)


def test_norm_targets_are_layer_normed():
    p = tiny_preset(norm_targets=True)
    z = build(p).targets(clips(preset=p))
    assert torch.allclose(z.mean(-1), torch.zeros(z.shape[:-1]), atol=1e-5)


def test_ema_update_matches_formula_and_teacher_gets_no_grad():
    p = tiny_preset()
    model = build(p)
    with torch.no_grad():
        for q in model.student.parameters():
            q.add_(torch.randn_like(q) * 0.1)
    t0 = [q.clone() for q in model.teacher.parameters()]
    s0 = [q.clone() for q in model.student.parameters()]
    model.update_teacher(0.9)
    for t, a, b in zip(model.teacher.parameters(), t0, s0, strict=True):
        assert torch.allclose(t, 0.9 * a + 0.1 * b, atol=1e-7)
    loss, _ = model.loss(clips(preset=p), future_mask(p.world_model.clip_len, model.grid_hw, 1))
    loss.backward()
    assert all(q.grad is None for q in model.teacher.parameters())
    assert any(q.grad is not None for q in model.student.parameters())
    wm = p.world_model
    assert ema_momentum(0, wm) == wm.ema_start and ema_momentum(wm.steps - 1, wm) == pytest.approx(wm.ema_end)


def test_encode_is_the_frozen_per_image_teacher():
    p = tiny_preset()
    model = build(p)
    h, w = p.model.tactile_image_hw
    imgs = torch.rand(3, 3, h, w)
    tok = model.encode(imgs)
    assert tok.shape == (3, model.student.num_patches, p.model.tactile_dim)
    assert torch.allclose(tok, model.teacher(imgs), atol=1e-6)
    u8 = (imgs.permute(0, 2, 3, 1) * 255).round().to(torch.uint8)
    assert model.encode(u8).shape == tok.shape
    with pytest.raises(ValueError, match="tactile_images"):
        model.encode(torch.rand(3, 3, h + 1, w))


def test_bad_config_names_field():
    kw = encoder_kwargs(SMOKE.model, SMOKE.world_model, "tactile")
    with pytest.raises(ValueError, match="encoder_scope"):
        WorldModel(kw, replace(SMOKE.world_model, encoder_scope="video"))
    with pytest.raises(ValueError, match="loss"):
        WorldModel(kw, replace(SMOKE.world_model, loss="huber"))
    with pytest.raises(ValueError, match="modality"):
        WorldModel(kw, SMOKE.world_model, "audio")
    with pytest.raises(ValueError, match="clips"):
        build(SMOKE).loss(torch.rand(1, 2, 3, 8, 8), future_mask(4, (3, 4), 1))


# ----- collapse watch -------------------------------------------------------------------------------
def test_embedding_stats_reference_values():
    const = torch.ones(50, 8)
    assert embedding_stats(const) == {"std": 0.0, "eff_rank": 0.0}
    iso = torch.randn(4000, 8, generator=torch.Generator().manual_seed(0))
    st_iso = embedding_stats(iso)
    assert st_iso["std"] == pytest.approx(1.0, abs=0.05) and st_iso["eff_rank"] == pytest.approx(8, abs=0.2)
    rank1 = torch.randn(500, 1) * torch.randn(1, 8)
    assert embedding_stats(rank1)["eff_rank"] == pytest.approx(1.0, abs=1e-3)


def test_collapse_stops_with_clear_message(tmp_path):
    wm = replace(SMOKE.world_model, collapse_after=0)
    with pytest.raises(CollapseError, match="collapse at step 5"):
        check_collapse({"std": 0.0, "eff_rank": 0.0}, 5, wm)
    check_collapse({"std": 0.5, "eff_rank": 4.0}, 5, wm)
    p = tiny_preset(collapse_after=0, collapse_rank=1e6)  # impossible threshold: must stop at first log
    with pytest.raises(CollapseError, match="effective rank"):
        pretrain(build(p), ClipSampler(smoke_streams().frames, 4, 0), p, tmp_path, progress=False)
    assert (tmp_path / CHECKPOINT).is_file()


# ----- training, checkpoints ------------------------------------------------------------------------
def test_resume_reproduces_uninterrupted_losses(tmp_path):
    p = tiny_preset()
    frames = smoke_streams().frames
    full = pretrain(build(p), ClipSampler(frames, 4, 0), p, tmp_path / "a", progress=False)
    assert len(full) == 6 and all(np.isfinite(h["loss"]) for h in full)
    first = pretrain(build(p), ClipSampler(frames, 4, 0), p, tmp_path / "b", stop_at=3, progress=False,
                     checkpoint_every=3)
    assert len(first) == 3
    resumed = pretrain(build(p, seed=123), ClipSampler(frames, 4, 99), p, tmp_path / "b", progress=False)
    assert [h["loss"] for h in resumed] == [h["loss"] for h in full]
    a, b = load_encoder(tmp_path / "a" / CHECKPOINT), load_encoder(tmp_path / "b" / CHECKPOINT)
    x = clips(1, p)[0]
    assert torch.equal(a.encode(x), b.encode(x))
    assert not any(q.requires_grad for q in a.parameters())
    assert not list((tmp_path / "b").glob("*.tmp*"))  # atomic writes leave no temporary files
    vit = ViT(**a.encoder_kwargs)  # encoder.pt is the frozen W_φ as a plain ViT state dict
    vit.load_state_dict(torch.load(tmp_path / "a" / ENCODER, weights_only=True))
    assert torch.allclose(vit.eval()(x), a.encode(x), atol=1e-6)
    assert sorted(f.name for f in (tmp_path / "a").glob("snapshot_*.pt")) == [
        "snapshot_000000.pt", "snapshot_000003.pt", "snapshot_000006.pt"]


def test_training_lowers_the_loss(tmp_path):
    p = tiny_preset(steps=20, lr=1e-3, warmup_steps=3, batch_size=4, snapshots=2)
    hist = pretrain(build(p), ClipSampler(smoke_streams(n=3, steps=40).frames, 4, 0), p, tmp_path,
                    progress=False)
    assert np.mean([h["loss"] for h in hist[-5:]]) < 0.7 * np.mean([h["loss"] for h in hist[:5]])


def test_rgb_modality_runs(tmp_path):
    p = tiny_preset(steps=2)
    s = smoke_streams(modality="rgb")
    assert s.frames[0].shape[1:3] == tuple(p.world_model.rgb_image_hw)
    hist = pretrain(build(p, "rgb"), ClipSampler(s.frames, 4, 0), p, tmp_path, progress=False)
    assert len(hist) == 2 and load_encoder(tmp_path / CHECKPOINT).modality == "rgb"


def test_mask_dataclass_validates():
    with pytest.raises(ValueError, match="spatial_hidden"):
        ClipMask(clip_len=3, grid_hw=(1, 2), horizon=1, spatial_hidden=(True, True))
    batch = clips_to_float(torch.full((1, 2, 4, 4, 3), 255, dtype=torch.uint8))
    assert batch.shape == (1, 2, 3, 4, 4) and float(batch.max()) == 1.0


def write_synthetic_dataset(folder, n=3, steps=24, engines=("mujoco",)):
    """Schema-valid episode files whose tactile / RGB fields are moving-blob sequences (engines in turn)."""
    from conftest import fake_episode

    from dtlib.data.episode import write_episode

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        h, w = SMOKE.sim.tactile_hw
        H, W = SMOKE.sim.image_hw
        arrays, attrs = fake_episode(T=steps, seed=i, H=H, W=W, h=h, w=w, K=1, engine=engines[i % len(engines)])
        syn = synthetic_episode(steps, (h, w), (H, W), seed=i)
        arrays.update({k: v for k, v in syn.items() if k in arrays})
        write_episode(folder / f"ep{i}.h5", arrays, attrs)


@pytest.mark.parametrize("modality", ["tactile", "rgb"])
def test_cli_pretrains_from_episode_files(tmp_path, modality, capsys):
    from dtlib.__main__ import main

    write_synthetic_dataset(tmp_path / "data")
    out = tmp_path / "out"
    rc = main(["pretrain-world-model", "--preset", "smoke", "--data", str(tmp_path / "data"), "--out", str(out),
               "--modality", modality, "--steps", "2"])
    assert rc == 0 and "final loss" in capsys.readouterr().out
    enc = load_encoder(out / CHECKPOINT)
    assert enc.modality == modality and (out / "split.json").is_file() and (out / ENCODER).is_file()
    assert (out / "latent_forecaster.pt").is_file()  # the frozen-token forecaster is fitted afterwards
    before = (out / CHECKPOINT).stat().st_mtime_ns
    assert main(["pretrain-world-model", "--preset", "smoke", "--data", str(tmp_path / "data"), "--out", str(out),
                 "--modality", modality, "--steps", "2"]) == 0  # finished: returns without training
    assert (out / CHECKPOINT).stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="data"):
        main(["pretrain-world-model", "--preset", "smoke", "--data", str(tmp_path / "none"), "--out", str(out)])


def test_a_checkpoint_of_another_recipe_is_refused(tmp_path):
    from dtlib.train.world_model import pretrain_from_dataset

    write_synthetic_dataset(tmp_path / "data", n=3)
    p = tiny_preset(steps=1)
    pretrain_from_dataset(p, tmp_path / "data", tmp_path / "wm", progress=False)
    with pytest.raises(ValueError, match="lr: 0.001 → 0.002"):
        pretrain_from_dataset(replace(p, world_model=replace(p.world_model, lr=2e-3)), tmp_path / "data",
                              tmp_path / "wm", progress=False)
    longer = pretrain_from_dataset(replace(p, world_model=replace(p.world_model, steps=2)), tmp_path / "data",
                                   tmp_path / "wm", progress=False)  # extending the same recipe is fine
    assert longer["history"][-1]["step"] == 2


def test_the_rgb_world_model_takes_its_own_steps_and_batch_size(tmp_path):
    from dtlib.models.world_model import load_checkpoint
    from dtlib.train.world_model import check_resumable, modality_recipe, pretrain_streams

    p = tiny_preset(steps=3, batch_size=2, rgb_steps=2, rgb_batch_size=3)
    assert modality_recipe(p.world_model, "tactile") == p.world_model
    rgb = modality_recipe(p.world_model, "rgb")
    assert (rgb.steps, rgb.batch_size) == (2, 3)
    assert modality_recipe(tiny_preset(steps=3).world_model, "rgb").steps == 3  # 0 = the shared value
    runs = {m: pretrain_streams(p, smoke_streams(modality=m), tmp_path / m, m, progress=False)
            for m in ("tactile", "rgb")}
    assert [runs[m]["history"][-1]["step"] for m in ("tactile", "rgb")] == [3, 2]
    assert (tmp_path / "rgb" / ENCODER).is_file()  # finished at its own step count
    # each run is checked against its own recipe: the RGB batch size is no concern of the tactile run
    other = replace(p, world_model=replace(p.world_model, rgb_batch_size=2))
    ck = {m: load_checkpoint(tmp_path / m / CHECKPOINT) for m in ("tactile", "rgb")}
    check_resumable(ck["tactile"], other, "tactile", tmp_path)
    with pytest.raises(ValueError, match="batch_size: 3 → 2"):
        check_resumable(ck["rgb"], other, "rgb", tmp_path)
    check_resumable(ck["rgb"], replace(p, world_model=replace(p.world_model, rgb_steps=5)), "rgb", tmp_path)


def test_a_manifest_selects_episodes_and_another_split_is_refused(tmp_path):
    from dtlib.train.world_model import pretrain_from_dataset

    write_synthetic_dataset(tmp_path / "data", n=4)
    two = tmp_path / "data" / "two.txt"
    two.write_text("# a manifest, as dtlib.data.hybrid writes it\nep0.h5\nep2.h5\n")
    p = tiny_preset(steps=1, holdout_fraction=0.5)
    s = pretrain_from_dataset(p, two, tmp_path / "wm", progress=False)
    assert sorted(Path(f).name for f in s["split"]["files"]) == ["ep0.h5", "ep2.h5"]
    with pytest.raises(ValueError, match="another episode split"):  # the same checkpoint, other episodes
        pretrain_from_dataset(p, tmp_path / "data", tmp_path / "wm", progress=False)
    (tmp_path / "data" / "gone.txt").write_text("ep0.h5\nep9.h5\n")
    with pytest.raises(ValueError, match="missing episode file.*ep9.h5"):
        pretrain_from_dataset(p, tmp_path / "data" / "gone.txt", tmp_path / "wm2", progress=False)


def test_split_streams_of_one_engine(tmp_path):
    import json

    from dtlib.train.world_model import engine_streams, pretrain_from_dataset, split_streams

    write_synthetic_dataset(tmp_path / "data", n=8, engines=("mujoco", "pybullet"))  # ep0 mujoco, ep1 pybullet, …
    p = tiny_preset(steps=1, holdout_fraction=0.5)
    pretrain_from_dataset(p, tmp_path / "data", tmp_path / "wm", progress=False)
    split = json.loads((tmp_path / "wm" / "split.json").read_text())
    odd = {k: sum(int(Path(split["files"][i]).stem[2:]) % 2 for i in split[k]) for k in ("train", "holdout")}
    both = split_streams(p, tmp_path / "wm", "tactile")
    if min(odd.values()) == 0:
        with pytest.raises(ValueError, match="no pybullet episodes"):
            split_streams(p, tmp_path / "wm", "tactile", engine="pybullet")
    else:
        train, held = split_streams(p, tmp_path / "wm", "tactile", engine="pybullet")
        assert len(set(train.episode)) == odd["train"] and len(set(held.episode)) == odd["holdout"]
    train, held = split_streams(p, tmp_path / "wm", "tactile", engine="mujoco")
    assert len(set(train.episode)) + len(set(held.episode)) + sum(odd.values()) == 8
    assert len(set(both[0].episode)) + len(set(both[1].episode)) == 8
    picked = engine_streams(both, tmp_path / "wm", "mujoco")  # the same streams, without a second read
    for a, b in zip((train, held), picked, strict=True):
        assert a.view == b.view and len(a.frames) == len(b.frames)
        for fa, fb in zip(a.frames, b.frames, strict=True):
            np.testing.assert_array_equal(fa, fb)


def test_split_survives_moving_the_data_root(tmp_path):
    from dtlib.train.world_model import pretrain_from_dataset, split_streams

    root = tmp_path / "root"
    write_synthetic_dataset(root / "episodes", n=3)
    p = tiny_preset(steps=1)
    pretrain_from_dataset(p, root / "episodes", root / "wm", progress=False)
    train, held = split_streams(p, root / "wm", "tactile")
    moved = tmp_path / "moved"
    root.rename(moved)  # the whole data root, episodes and world-model folder together
    train2, held2 = split_streams(p, moved / "wm", "tactile")
    assert train2.num_frames == train.num_frames > 0 and held2.num_frames == held.num_frames > 0
    np.testing.assert_array_equal(train2.frames[0], train.frames[0])
    with pytest.raises(ValueError, match="split.json"):
        split_streams(p, tmp_path / "nowhere", "tactile")


def residual_delta(spatial: bool, **wm):
    """(model, clips, mask, prediction minus the same model's prediction without the residual)."""
    p = tiny_preset(predictor_residual=True, **wm)
    model = build(p)
    x = clips(preset=p)
    mask = sample_mask(p.world_model.clip_len, model.grid_hw, 2, torch.Generator().manual_seed(3), spatial)
    plain = WorldModel(model.encoder_kwargs, replace(p.world_model, predictor_residual=False))
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        delta = model.predict(x, mask) - plain.predict(x, mask)
    return model, x, mask, delta


@pytest.mark.parametrize("spatial", [False, True])
def test_teacher_residual_adds_the_teachers_last_context_token(spatial):
    model, x, mask, delta = residual_delta(spatial, residual_source="teacher")
    with torch.no_grad():
        now = model.teacher(x[:, mask.context_frames[-1]])  # reference: the teacher ViT on that frame, all patches
    n = mask.num_patches
    for j, i in enumerate(mask.target_index().tolist()):
        assert torch.allclose(delta[:, j], now[:, i % n], atol=1e-5)
    loss, _ = model.loss(x, mask)
    loss.backward()  # the skip carries no gradient: only the predictor path reaches the student
    assert all(p.grad is None for p in model.teacher.parameters())


def test_no_contact_reference_makes_the_blank_gel_embed_as_nothing(tmp_path):
    from dtlib.models.world_model import no_contact_frame

    p = tiny_preset(input_reference="no_contact")
    model = build(p)
    blank = no_contact_frame(p, model.image_hw)
    assert blank.shape == (1, 3, *model.image_hw) and 0.2 < float(blank.mean()) < 0.9  # a lit gel, not black
    tok = model.student.embed(blank)
    assert torch.allclose(tok, model.student.patch_embed.bias[None, None] + model.student.pos_embed, atol=1e-5)
    assert torch.equal(model.teacher.input_reference, model.student.input_reference)
    frames = smoke_streams(2, preset=p).frames[0]
    gain = model.standardise_inputs(frames)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    diff = (x * 2 - 1 - model.student.input_reference) * model.student.input_scale
    np.testing.assert_allclose(diff.transpose(0, 1).reshape(3, -1).std(1).numpy(), 1.0, rtol=1e-4)
    assert torch.equal(model.teacher.input_scale.reshape(-1), gain)
    with pytest.raises(ValueError, match="no difference"):
        model.standardise_inputs(np.repeat((blank[0].permute(1, 2, 0) * 255).round().byte().numpy()[None], 2, 0))
    pretrain(model, ClipSampler(smoke_streams(3, preset=p).frames, p.world_model.clip_len, 0), p, tmp_path,
             progress=False)
    again = model_from_checkpoint(tmp_path / CHECKPOINT)
    assert torch.equal(again.teacher.input_reference, model.teacher.input_reference)
    assert float(build(p, "rgb").student.input_reference.abs().sum()) == 0.0  # RGB frames stay plain
    with pytest.raises(ValueError, match="input_reference"):
        build(tiny_preset(input_reference="mean"))
    with pytest.raises(ValueError, match="residual_source"):
        build(tiny_preset(residual_source="both"))


def test_stop_gradient_skip_changes_gradients_not_predictions():
    p = tiny_preset(predictor_residual=True, mask_tokens="learned")
    mask = future_mask(p.world_model.clip_len, build(p).grid_hw, 2)
    x = clips(preset=p)
    grads, preds = {}, {}
    for source in ("student", "student_sg"):
        model = build(replace(p, world_model=replace(p.world_model, residual_source=source)))
        pred = model.predict(x, mask)
        pred.sum().backward()
        preds[source] = pred.detach()
        grads[source] = model.student.patch_embed.weight.grad.clone()
        # with the skip detached, the identity path is gone: the student's gradient comes via the predictor only
        assert model.predictor.out.weight.grad is not None
    assert torch.allclose(preds["student"], preds["student_sg"], atol=1e-6)
    assert not torch.allclose(grads["student"], grads["student_sg"])


@pytest.mark.parametrize("spatial", [False, True])
def test_last_context_mask_tokens_carry_that_patch_token(spatial):
    p = tiny_preset(predictor_residual=False, mask_tokens="last_context")
    model = build(p)
    x = clips(preset=p)
    mask = sample_mask(p.world_model.clip_len, model.grid_hw, 2, torch.Generator().manual_seed(3), spatial)
    with torch.no_grad():
        got = model.predict(x, mask)
        last_frame = x[:, mask.context_frames[-1]]  # reference: the student on that frame alone
        last = torch.zeros(x.shape[0], mask.num_patches, model.dim)
        last[:, mask.keep_patches] = model.student.run_blocks(model.student.embed(last_frame)[:, mask.keep_patches])
        seed = last[:, mask.target_index() % mask.num_patches]
        ctx = model.encode_clip(model.student, x, mask.context_frames,
                                None if bool(mask.keep_patches.all()) else mask.keep_patches)
        pr = model.predictor
        tokens = torch.cat([pr.embed(ctx) + pr.pos[mask.context_index()],
                            pr.mask_token + pr.pos[mask.target_index()] + pr.embed(seed)], dim=1)
        for block in pr.blocks:
            tokens = block(tokens)
        want = pr.out(pr.norm(tokens[:, ctx.shape[1]:]))
    assert torch.allclose(got, want, atol=1e-5)
    with pytest.raises(ValueError, match="mask_tokens"):
        build(tiny_preset(mask_tokens="copy"))


@pytest.mark.parametrize("spatial", [False, True])
def test_residual_predictor_adds_the_last_context_token(spatial):
    model, x, mask, delta = residual_delta(spatial)
    with torch.no_grad():
        last_frame = x[:, mask.context_frames[-1]]  # reference: the student on that frame alone
        tok = model.student.embed(last_frame)[:, mask.keep_patches]
        last = torch.zeros(x.shape[0], mask.num_patches, model.dim)
        last[:, mask.keep_patches] = model.student.run_blocks(tok)
    n = mask.num_patches
    for j, i in enumerate(mask.target_index().tolist()):
        want = last[:, i % n]
        assert torch.allclose(delta[:, j], want, atol=1e-5)

"""dtlib.policies.tda and dtlib.train.policy on the smoke preset: the five variants, Stage 1 / Stage 2 (Alg. 1),
checkpoints, resume, recipe refusal, bad input, two processes, chunk queue and temporal ensembling."""

import csv
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import first_observation

from dtlib.core.config import get_preset
from dtlib.data.dataset import EpisodeDataset
from dtlib.data.episode import list_episodes, open_episode
from dtlib.models.ensembling import offline_ensemble
from dtlib.models.token_cache import TokenCache, cache_dir_for
from dtlib.policies import Normalizer, load_policy, make_policy
from dtlib.policies.tda import VARIANTS, WORLD_MODEL, FullPolicy, TDAPolicy
from dtlib.train import policy as TP
from dtlib.train.policy import NonFiniteLossError, TrainerOptions, make_batch, train_policy
from dtlib.train.schedules import warmup_cosine

SMOKE = get_preset("smoke")
OPTIONS = TrainerOptions(val_every=3, val_batches=2)  # one validation per 3-step stage, 8 held-out samples
ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def env(tmp_path_factory, smoke_world_model):
    """The smoke dataset, a few-step world model and a token-cache root."""
    root = tmp_path_factory.mktemp("policy")
    data, wm = smoke_world_model
    return {"root": root, "data": data, "wm": wm, "cache": root / "cache"}


def run(env, variant, out, **kw):
    kw = {"world_model": env["wm"], "cache_root": env["cache"], "progress": False, "options": OPTIONS, "threads": 1,
          **kw}
    return train_policy(variant, SMOKE, env["data"], env["root"] / out, **kw)


@pytest.fixture(scope="module")
def runs(env):
    """Five variants for three Stage-1 runs: Stage 2 of dream_only / full starts from act_tactile / hsa_only."""
    out = {v: run(env, v, v) for v in ("act", "act_tactile", "hsa_only")}
    out["dream_only"] = run(env, "dream_only", "dream_only", init=env["root"] / "act_tactile")
    out["full"] = run(env, "full", "full", init=env["root"] / "hsa_only")
    return out


@pytest.fixture(scope="module")
def observation():
    """One real observer dict: the MuJoCo twin rendered at the first control step of a peg-in-hole episode."""
    return first_observation("peg_in_hole", 3)[0]


def read_log(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def episode_obs(path, t):
    """What the observer would hand a policy at step t of a stored episode (raw units, uint8 images)."""
    with open_episode(path) as ep:
        obs = {k: ep.read(k, t) for k in ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/joint_pos",
                                          "obs/ee_pose", "obs/gripper")}
        obs["instruction"] = ep.attrs["instruction"]
    return obs


# ----- every variant ------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_trains_and_its_checkpoint_acts(env, runs, observation, variant):
    result = runs[variant]
    stage = 2 if variant in ("dream_only", "full") else 1
    assert set(k for k in result if k.startswith("stage")) == {f"stage{stage}"}
    folder = result["policy"]
    assert folder == folder.parent.parent / f"stage{stage}" / "best"
    policy = load_policy(folder, name=variant, preset="smoke")
    assert isinstance(policy, TDAPolicy) and policy.name == variant and policy.stage == stage
    assert policy.dreams == (stage == 2) and policy.touch == (variant != "act")
    assert (folder / WORLD_MODEL).is_file() == (variant != "act")
    assert policy.provenance["data_digest"] == TP.data_digest(list_episodes(env["data"]))
    host = policy.provenance["host"]  # which machine trained it (training is not bit-identical across CPUs)
    assert host["torch"] == torch.__version__ and host["cores"] == os.cpu_count() and host["torch_threads"] >= 1
    policy.reset()
    action = policy.select_action(observation)
    assert action.shape == (7,) and action.dtype == np.float32 and np.isfinite(action).all()
    rows = read_log(folder.parent / "log.csv")
    train = [r for r in rows if r["split"] == "train"]
    assert [int(r["step"]) for r in train] == [1, 2, 3] and [r["split"] for r in rows].count("val") == 1
    lr = SMOKE.train.lr * (TP.STAGE2_FINETUNE if stage == 2 else 1.0)  # the log shows the policy's group
    assert [float(r["lr"]) for r in train] == pytest.approx([warmup_cosine(k, lr, 1, 3) for k in range(3)])
    terms = {"loss", "l1", "kl"} | ({"hsa"} if variant in ("hsa_only", "full") else set()) \
        | ({"world"} if stage == 2 else set())
    for r in rows:
        assert {k for k in ("loss", "l1", "kl", "hsa", "world") if r[k]} == terms
        assert all(np.isfinite(float(r[k])) for k in terms)


def test_a_policy_records_its_episodes_gel_and_the_closed_loop_renders_touch_with_it(runs):
    from dtlib.eval.closed_loop import _checked, deployed_preset

    policy = load_policy(runs["act_tactile"]["policy"], preset="smoke")
    assert policy.provenance["gel"] == "kinematic"  # the smoke episodes' (SimConfig's default)
    assert deployed_preset(policy, SMOKE) is SMOKE
    policy.provenance["gel"] = "shear+normal"  # as a policy trained on elastic-gel episodes records it
    sim = _checked(policy, "peg_in_hole", "smoke").sim  # what every trial's backend is made from
    assert (sim.gel_elastic_shear, sim.gel_elastic_normal) == (True, True)
    assert replace(sim, gel_elastic_shear=False, gel_elastic_normal=False) == SMOKE.sim


def test_stage1_twins_are_the_same_run(env, runs):
    """`full`'s own Stage 1 is exactly `hsa_only`'s, which is why Stage 2 may start from the twin."""
    own = run(env, "full", "full_own", stage=1)
    twin = read_log(runs["hsa_only"]["stage1"]["best"].parent / "log.csv")
    mine = read_log(own["stage1"]["best"].parent / "log.csv")
    key = [{k: v for k, v in r.items() if k != "wall_s"} for r in mine]
    assert key == [{k: v for k, v in r.items() if k != "wall_s"} for r in twin]
    with pytest.raises(ValueError, match="holds variant 'act'; Stage 2 of 'full' starts from"):
        run(env, "full", "full_bad", init=env["root"] / "act")


def test_stage2_starts_where_stage1_ended(env, runs, observation):
    """With the dream's projection zeroed, the Stage-2 starting point acts exactly like its Stage-1 folder: the
    final chunk is the draft, whatever the dream."""
    start = TP.stage2_start(runs["hsa_only"]["stage1"]["best"], "full")
    assert start.stage == 2 and start.dreams and not start.model.policy.dream_proj.weight.any()
    stage1 = load_policy(runs["hsa_only"]["stage1"]["best"])
    np.testing.assert_allclose(start.predict_chunk(observation), stage1.predict_chunk(observation), atol=1e-6)


def test_stage2_budget_control_trains_the_draft_alone(env, runs, observation):
    """`TrainConfig.stage2_dream=False` (TRAINING §42): Stage 2's schedule on Stage 1's loss. It starts from the
    Stage-1 twin although that recipe recorded the default, logs no L_W, leaves F_η and the dream's (zeroed)
    projection weight as they started, trains the decoder, and the checkpoint acts on its draft."""
    preset = replace(SMOKE, train=replace(SMOKE.train, stage2_dream=False))
    init = runs["act_tactile"]["stage1"]["best"]
    result = train_policy("dream_only", preset, env["data"], env["root"] / "dream_only_nodream", init=init,
                          world_model=env["wm"], cache_root=env["cache"], progress=False, options=OPTIONS, threads=1)
    rows = read_log(result["policy"].parent / "log.csv")
    assert [int(r["step"]) for r in rows if r["split"] == "train"] == [1, 2, 3]
    assert all(r["l1"] and r["kl"] and not r["world"] for r in rows)
    start, control = TP.stage2_start(init, "dream_only"), load_policy(result["policy"], name="dream_only")
    assert control.stage == 2 and not control.dreams and not control.train_cfg.stage2_dream
    before, after = start.model.state_dict(), control.model.state_dict()
    for k in after:
        if k.startswith("forecaster.") or k == "policy.dream_proj.weight":  # its bias carries H_null = 0: trains
            torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)
    assert any(not torch.equal(after[k], before[k]) for k in after if k.startswith("policy.decoder"))
    batch = control.observations_batch([observation])
    np.testing.assert_array_equal(control.chunks_of_batch(batch), control.chunks_of_batch(batch, dream=False))


def test_think_only_deploys_a_dreaming_checkpoint_on_its_draft(runs, observation):
    from dtlib.eval.evaluate import evaluate, inference_label

    folder = runs["dream_only"]["policy"]
    dreaming, draft = load_policy(folder, inference="chunk"), load_policy(folder, inference="chunk", think_only=True)
    assert dreaming.dreams and not draft.dreams and inference_label(draft) == "chunk, draft"
    batch = draft.observations_batch([observation])
    np.testing.assert_array_equal(draft.predict_chunk(observation), dreaming.chunks_of_batch(batch, dream=False)[0])
    assert not np.array_equal(draft.predict_chunk(observation), dreaming.predict_chunk(observation))
    with pytest.raises(ValueError, match="think_only applies to a Stage-2 checkpoint that dreams"):
        evaluate(runs["act_tactile"]["policy"], "mujoco", "peg_in_hole", trials=1, out=folder.parent / "x.csv",
                 preset="smoke", think_only=True, progress=False)


def test_checkpoint_refuses_another_variant_or_preset(runs):
    folder = runs["hsa_only"]["policy"]
    with pytest.raises(ValueError, match="holds variant 'hsa_only', not 'full'"):
        FullPolicy.load(folder)
    with pytest.raises(ValueError, match="holds policy 'hsa_only', not 'full'"):
        load_policy(folder, name="full")
    with pytest.raises(ValueError, match="preset 'smoke', not 'cpu'"):
        load_policy(folder, preset="cpu")
    chunked = load_policy(folder, inference="chunk", n_action_steps=2)  # deployment fields may change
    assert chunked.config.inference == "chunk" and chunked.n_action_steps == 2 and chunked.variant == "hsa_only"
    with pytest.raises(ValueError, match="overrides must be deployment fields"):
        load_policy(folder, variant="full")


# ----- deployment: image path vs the cache of training, chunk queue, ensembling --------------------------
def test_image_path_gives_the_training_tokens_and_actions(env, runs):
    policy = load_policy(runs["full"]["policy"])
    files = list_episodes(env["data"])
    ds = EpisodeDataset(files, SMOKE, split="all", stats=policy.normalizer.stats)
    cache = TokenCache(cache_dir_for(files, policy.model.policy, env["cache"]))
    e, t = 2, 17
    obs = episode_obs(ds.files[e], t)
    policy.model.eval()  # as select_action runs it (frozen BatchNorm statistics)
    rgb, tac = policy.model.policy.frozen_features(policy.observation_batch(obs))
    for cam, feat in zip(("tpv_rgb", "wrist_rgb"), rgb, strict=True):
        torch.testing.assert_close(feat[0], torch.from_numpy(cache.episode(ds.files[e], cam)[t].astype(np.float32)),
                                   rtol=2e-3, atol=2e-3)  # the cache stores float16
    torch.testing.assert_close(tac[0], torch.from_numpy(cache.episode(ds.files[e], "tactile_rgb")[t]
                                                        .astype(np.float32)), rtol=2e-3, atol=2e-3)
    index = sum(len(EpisodeDataset([f], SMOKE, split="all", stats=ds.stats)) for f in ds.files[:e]) + t
    batch = make_batch(ds, cache, np.array([index]), policy.model_cfg.dream_horizon)
    assert int(batch["episode"][0]) == e and int(batch["t"][0]) == t
    want = policy.normalizer.action(policy.model.act(batch)[0].double().numpy())
    np.testing.assert_allclose(policy.predict_chunk(obs), want, rtol=1e-2, atol=1e-6)


@pytest.fixture(scope="module")
def stats(env):
    return EpisodeDataset(env["data"], SMOKE, split="train").stats


def test_temporal_ensembling_matches_the_offline_average(env, stats):
    policy = make_policy("act_tactile", "smoke", inference="ensemble", temporal_k=0.3)
    policy.normalizer = Normalizer(stats)
    path = list_episodes(env["data"])[0]
    obs = [episode_obs(path, t) for t in range(0, 24, 2)]  # 12 steps: more than one chunk (8) of overlap
    chunks = np.stack([policy.predict_chunk(o) for o in obs])
    policy.reset()
    got = np.stack([policy.select_action(o) for o in obs])
    np.testing.assert_allclose(got, offline_ensemble(chunks, k=0.3), rtol=1e-5, atol=1e-7)
    policy.reset()  # a new episode forgets the old predictions
    np.testing.assert_allclose(policy.select_action(obs[5]), chunks[5, 0], rtol=1e-5, atol=1e-7)


def test_chunk_queue_executes_n_action_steps_per_query(env, stats, monkeypatch):
    policy = make_policy("act", "smoke", inference="chunk", n_action_steps=3)
    policy.normalizer = Normalizer(stats)
    path = list_episodes(env["data"])[1]
    obs = [episode_obs(path, t) for t in range(7)]
    chunks = [policy.predict_chunk(o) for o in obs]
    queried = []
    real = policy.predict_chunk
    monkeypatch.setattr(policy, "predict_chunk", lambda o: queried.append(o) or real(o))
    got = [policy.select_action(o) for o in obs]
    assert len(queried) == 3  # steps 0, 3, 6
    want = [chunks[0][0], chunks[0][1], chunks[0][2], chunks[3][0], chunks[3][1], chunks[3][2], chunks[6][0]]
    np.testing.assert_allclose(np.stack(got), np.stack(want), rtol=1e-6)
    policy.reset()
    np.testing.assert_allclose(policy.select_action(obs[4]), chunks[4][0], rtol=1e-6)
    assert make_policy("act", "smoke", inference="chunk").n_action_steps == SMOKE.model.chunk
    with pytest.raises(ValueError, match="n_action_steps must be 0 or 1 with inference='ensemble'"):
        make_policy("act", "smoke", inference="ensemble", n_action_steps=4)
    with pytest.raises(ValueError, match="inference must be one of"):
        make_policy("act", "smoke", inference="mean")
    with pytest.raises(ValueError, match="n_action_steps must be ≤ the chunk length"):
        make_policy("act", "smoke", inference="chunk", n_action_steps=SMOKE.model.chunk + 1)


def test_optimizer_gives_the_encoders_their_own_learning_rate():
    policy = make_policy("full", "smoke")
    opt = TP.make_optimizer(policy, replace(SMOKE.train, lr=1e-3, lr_encoder=1e-5))
    lr_of = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
    named = dict(policy.model.named_parameters())
    assert lr_of[id(named["policy.tactile.heads.0.adapter.alpha"])] == 1e-5
    assert lr_of[id(named["policy.rgb.tpv_rgb.proj.weight"])] == 1e-5
    assert lr_of[id(named["policy.queries"])] == 1e-3
    assert id(named["forecaster.net.0.weight"]) not in lr_of  # F_η trains in Stage 2 only
    assert not any(id(p) in lr_of for n, p in named.items() if n.startswith("policy.tactile.vit."))
    policy.set_stage(2)
    assert id(named["forecaster.net.0.weight"]) in {id(p) for g in TP.make_optimizer(policy, SMOKE.train)
                                                     .param_groups for p in g["params"]}
    tuned = TP.make_optimizer(policy, replace(SMOKE.train, lr=1e-3, lr_encoder=1e-5), TP.STAGE2_FINETUNE)
    lr_of = {id(p): g["lr"] for g in tuned.param_groups for p in g["params"]}
    assert lr_of[id(named["policy.queries"])] == pytest.approx(1e-3 * TP.STAGE2_FINETUNE)  # Stage 1's floor
    assert lr_of[id(named["policy.rgb.tpv_rgb.proj.weight"])] == pytest.approx(1e-5 * TP.STAGE2_FINETUNE)
    assert lr_of[id(named["forecaster.net.0.weight"])] == lr_of[id(named["policy.dream_proj.weight"])] == 1e-3  # new
    assert all(g["peak_lr"] == g["lr"] for g in tuned.param_groups)
    with pytest.raises(ValueError, match="finetune must be"):
        TP.make_optimizer(policy, SMOKE.train, 0.0)


# ----- the model options the variants need ---------------------------------------------------------------
def test_act_has_no_touch_and_the_cvae_draw_can_come_from_the_batch(stats):
    policy = make_policy("act", "smoke")
    model = policy.model
    assert not any(p.requires_grad for p in model.policy.tactile.parameters())
    assert not any(p.requires_grad for p in model.policy.tactile_proj.parameters())
    g = torch.Generator().manual_seed(0)
    H, W = SMOKE.sim.image_hw
    batch = {"obs/tpv_rgb": torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8, generator=g),
             "obs/wrist_rgb": torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8, generator=g),
             "obs/joint_pos": torch.randn(2, 6, generator=g), "obs/gripper": torch.rand(2, generator=g),
             "lang_emb": torch.randn(2, 384, generator=g), "action": torch.randn(2, SMOKE.model.chunk, 7, generator=g),
             "action_is_pad": torch.zeros(2, SMOKE.model.chunk, dtype=torch.bool)}
    model.train()
    eps = torch.randn(2, SMOKE.model.latent_dim, generator=g)
    a1 = model(dict(batch, cvae_noise=eps), 1).actions  # no tactile key needed
    a2 = model(dict(batch, cvae_noise=eps), 1).actions
    a3 = model(dict(batch, cvae_noise=-eps), 1).actions
    torch.testing.assert_close(a1, a2)
    assert not torch.allclose(a1, a3)
    with pytest.raises(ValueError, match="cvae_noise"):
        model(dict(batch, cvae_noise=eps[:1]), 1)
    model.eval()
    h, w = SMOKE.sim.tactile_hw
    touch = torch.randint(0, 256, (2, 2, h, w, 3), dtype=torch.uint8, generator=g)
    torch.testing.assert_close(model.act(batch, dream=False), model.act(dict(batch, **{"obs/tactile_rgb": touch}),
                                                                        dream=False))
    with pytest.raises(ValueError, match="needs the tactile streams"):
        model(batch, 2)
    assert model.losses(batch | {"obs/box_wrist": torch.zeros(2, 2, 5), "obs/box_tpv": torch.zeros(2, 2, 5)},
                        SMOKE.train, 1, SMOKE.sim.image_hw)["hsa"] == 0


# ----- resume, recipe, bad input -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def act_run(env):
    """An uninterrupted 4-step `act` run (validation and `last` every 2 steps), the reference of two tests."""
    return run(env, "act", "act4", steps=4, options=TrainerOptions(val_every=2, val_batches=1))


def _losses(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_a_killed_run_resumes_and_reproduces_the_losses(env, act_run, monkeypatch):
    real = TDAPolicy.compute_loss
    calls = []

    def killed_at_step_3(self, batch, **kw):
        if torch.is_grad_enabled():
            calls.append(1)
            if len(calls) == 3:
                raise KeyboardInterrupt  # killed after the step-2 checkpoint
        return real(self, batch, **kw)

    opts = TrainerOptions(val_every=2, val_batches=1)
    monkeypatch.setattr(TDAPolicy, "compute_loss", killed_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        run(env, "act", "act_killed", steps=4, options=opts)
    monkeypatch.setattr(TDAPolicy, "compute_loss", real)
    stage = env["root"] / "act_killed" / "stage1"
    assert [r["step"] for r in read_log(stage / "log.csv")] == ["1", "2", "2"]  # train 1, 2 and val 2
    run(env, "act", "act_killed", steps=4, options=opts)
    reference = act_run["stage1"]["best"].parent
    assert _losses(read_log(stage / "log.csv")) == _losses(read_log(reference / "log.csv"))
    for kind in ("last", "best"):
        weights = (stage / kind / "model.safetensors").read_bytes()
        assert weights == (reference / kind / "model.safetensors").read_bytes()


def test_later_fields_are_recorded_only_when_they_differ_from_their_defaults():
    # runs recorded before these fields existed hold none of them and must still resume
    model = TP._model_recipe(SMOKE, "act")
    train = TP._train_recipe(SMOKE)
    assert not set(TP.LATER_MODEL_FIELDS) & set(model) and not set(TP.LATER_TRAIN_FIELDS) & set(train)
    for field, value in TP.LATER_MODEL_FIELDS.items():
        assert getattr(SMOKE.model, field) == value
    changed = replace(SMOKE, model=replace(SMOKE.model, wrist_crop=(0.0, 0.25, 0.75, 0.5), oracle_fit=True),
                      train=replace(SMOKE.train, first_action_weight=20.0))
    assert TP._model_recipe(changed, "oracle")["wrist_crop"] == (0.0, 0.25, 0.75, 0.5)
    assert TP._model_recipe(changed, "oracle")["oracle_fit"] is True
    assert TP._train_recipe(changed)["first_action_weight"] == 20.0


def test_another_recipe_is_refused_naming_the_fields(env, act_run):
    other = replace(SMOKE, train=replace(SMOKE.train, lr=3e-4))
    with pytest.raises(ValueError, match=re.escape(f"another recipe (train.lr: {SMOKE.train.lr} → 0.0003); delete")
                       + ".* --fresh"):
        train_policy("act", other, env["data"], env["root"] / "act4", world_model=env["wm"], cache_root=env["cache"],
                     progress=False, steps=4, options=TrainerOptions(val_every=2, val_batches=1))
    with pytest.raises(ValueError, match=r"trainer.val_batches: 1 → 8"):
        run(env, "act", "act4", steps=4, options=TrainerOptions(val_every=2))
    again = run(env, "act", "act4", steps=4, options=TrainerOptions(val_every=2, val_batches=1))  # finished: no work
    assert again["stage1"]["history"] == act_run["stage1"]["history"] and np.isnan(again["stage1"]["samples_per_s"])


def test_bad_input_is_named(env, tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match=r"variant must be one of \('act', 'act_tactile', 'hsa_only', 'dream_only', "
                                         r"'full', 'diffusion', 'flow', 'oracle'\), got 'dream'"):
        run(env, "dream", "x")
    with pytest.raises(ValueError, match="python -m dtlib pretrain-world-model --preset smoke"):
        run(env, "hsa_only", "x", world_model=tmp_path / "no_world_model")
    with pytest.raises(ValueError, match=r"stage must be one of \(1,\) for variant 'act'"):
        run(env, "act", "x", stage=2)
    from dtlib.cli import main

    assert main(["train", "--variant", "dream", "--preset", "smoke", "--data", str(env["data"]),
                 "--out", str(tmp_path / "cli")]) == 2
    assert "python -m dtlib train: error: variant must be one of" in capsys.readouterr().err
    with pytest.raises(ValueError, match="run `python -m dtlib train --variant full --stage 1"):
        run(env, "full", "never_trained", stage=2)
    for attr, value, match in (("preset", "cpu", "holds episodes of preset 'cpu'"),
                               ("schema_version", 3, "has schema_version 3"),
                               ("gel_elastic_normal", True, r"mixes episodes of the gel models \['kinematic', "
                                                            r"'normal'\].*train on one")):
        folder = tmp_path / attr
        folder.mkdir()
        for i, f in enumerate(list_episodes(env["data"])[:2]):
            (folder / f.name).write_bytes(f.read_bytes())
            if i == 1:
                with h5py.File(folder / f.name, "a") as h:
                    h.attrs[attr] = value
        with pytest.raises(ValueError, match=match):
            train_policy("act", SMOKE, folder, tmp_path / "out", progress=False)
    real = TDAPolicy.compute_loss
    calls = []

    def nan_at_step_2(self, batch, **kw):
        terms = real(self, batch, **kw)
        if torch.is_grad_enabled():
            calls.append(1)
            if len(calls) == 2:
                terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(TDAPolicy, "compute_loss", nan_at_step_2)
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss at step 2 of act stage 1.*smoke/mujoco/.*\.h5"):
        run(env, "act", "nan", fresh=True)


# ----- two processes -------------------------------------------------------------------------------------
def test_two_processes_follow_the_one_process_run(env, act_run):
    """torchrun, 2 CPU processes (gloo), per-process batch 2 of the global 4: the same losses as 1 process."""
    out = env["root"] / "act4_ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "dtlib",
           "train", "--variant", "act", "--preset", "smoke", "--data", str(env["data"]), "--out", str(out),
           "--steps", "4", "--cache", str(env["cache"]), "--world-model", str(env["wm"]),  # W_φ: the same token cache
           "--val-every", "2", "--val-batches", "1"]
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env_vars, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    one = read_log(act_run["stage1"]["best"].parent / "log.csv")
    two = read_log(out / "stage1" / "log.csv")
    assert [(r["step"], r["split"]) for r in two] == [(r["step"], r["split"]) for r in one]
    for a, b in zip(one, two, strict=True):
        for k in ("loss", "l1", "kl", "grad_norm"):
            if a[k]:
                np.testing.assert_allclose(float(b[k]), float(a[k]), rtol=1e-4, err_msg=f"{k} at step {a['step']}")


def test_rgb_features_are_standardised_by_the_training_episodes(env, runs):
    from dtlib.models.encoders import feature_stats

    fresh = make_policy("act", "smoke")
    enc = fresh.model.policy.rgb["tpv_rgb"]
    assert torch.equal(enc.feat_mean, torch.zeros_like(enc.feat_mean)) and torch.equal(enc.feat_std,
                                                                                     torch.ones_like(enc.feat_std))
    policy = load_policy(runs["act"]["policy"])
    train = EpisodeDataset(env["data"], SMOKE, split="train")
    for cam in ("tpv_rgb", "wrist_rgb"):
        with torch.no_grad():  # the frozen trunk's features of every training frame (what the cache stores, in fp16)
            frames = []
            for f in train.files:
                with open_episode(f) as ep:
                    images = ep.read(f"obs/{cam}")
                frames.append(policy.model.policy.rgb[cam].features(images).numpy().astype(np.float16)
                              .astype(np.float64))
        mean, std = feature_stats(frames)
        x = np.concatenate(frames)
        np.testing.assert_allclose(mean, x.mean(0), rtol=1e-4, atol=1e-5)
        floor = 0.1 * x.reshape(-1, x.shape[-1]).std(0)
        np.testing.assert_allclose(std, np.maximum(x.std(0), floor[None]), rtol=1e-3, atol=1e-5)
        got = policy.model.policy.rgb[cam]
        np.testing.assert_allclose(got.feat_mean.numpy(), mean, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(got.feat_std.numpy(), std, rtol=1e-3, atol=1e-4)
        f = torch.as_tensor(frames[0][:2], dtype=torch.float32)
        torch.testing.assert_close(got.tokens(f), got.proj((f - torch.as_tensor(mean)) / torch.as_tensor(std)))
    with pytest.raises(ValueError, match="feature std must be > 0"):
        enc.set_feature_stats(np.zeros(tuple(enc.feat_mean.shape)), np.zeros(tuple(enc.feat_std.shape)))
    with pytest.raises(ValueError, match="feature mean must be finite with shape"):
        enc.set_feature_stats(np.zeros((1, 1)), np.ones((1, 1)))


def test_snapshots_are_loadable_policies_and_not_part_of_the_recipe(env):
    """Every `snapshot_every` steps the stage writes a policy folder (what success-vs-steps evaluates); the last
    one is the final weights; a finished run resumes unchanged under another snapshot interval."""
    opts = replace(OPTIONS, val_every=4, snapshot_every=2)
    run(env, "act", "act_snap", steps=4, options=opts)
    snaps = sorted((env["root"] / "act_snap" / "stage1" / TP.SNAPSHOTS).iterdir())
    assert [p.name for p in snaps] == ["step_000002", "step_000004"]
    first, final = load_policy(snaps[0]), load_policy(snaps[1])
    last = load_policy(env["root"] / "act_snap" / "stage1" / "last")
    for k, v in last.weights().items():
        assert torch.equal(final.weights()[k], v), k
    assert any(not torch.equal(first.weights()[k], v) for k, v in last.weights().items())
    run(env, "act", "act_snap", steps=4, options=replace(opts, snapshot_every=0))  # no recipe refusal
    with pytest.raises(ValueError, match="snapshot_every must be"):
        TrainerOptions(snapshot_every=-1)


# ----- mixed precision ----------------------------------------------------------------------------------
def test_bf16_autocast_runs_the_products_in_bfloat16_and_follows_fp32(env, runs):
    from dtlib.train.precision import autocast

    policy = load_policy(runs["hsa_only"]["policy"])
    files = list_episodes(env["data"])
    ds = EpisodeDataset(files, SMOKE, split="all", stats=policy.normalizer.stats, images=False)
    cache = TokenCache(cache_dir_for(files, policy.model.policy, env["cache"]))
    batch = make_batch(ds, cache, np.arange(0, 40, 5), policy.model_cfg.dream_horizon)
    batch["cvae_noise"] = torch.zeros(8, policy.model_cfg.latent_dim)
    seen = []
    hook = policy.model.policy.action_head.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    grads = {}
    for precision in ("fp32", "bf16"):
        policy.model.zero_grad(set_to_none=True)
        with autocast(precision):
            terms = policy.compute_loss(batch)
        terms["loss"].backward()
        grads[precision] = (torch.cat([p.grad.flatten() for p in policy.model.parameters() if p.grad is not None]),
                            {k: float(v.detach()) for k, v in terms.items()})
    hook.remove()
    assert seen == [torch.float32, torch.bfloat16]
    assert all(p.dtype == torch.float32 for p in policy.model.parameters())  # the weights stay float32
    fp32, bf16 = grads["fp32"], grads["bf16"]
    assert bf16[1] == pytest.approx(fp32[1], rel=3e-2, abs=1e-3)
    assert float(F.cosine_similarity(fp32[0], bf16[0], dim=0)) > 0.98


SHORT = {"progress": False, "threads": 1, "options": TrainerOptions(val_every=2, val_batches=1), "steps": 4}


def another_recipe_run(env, act_run, preset, refusal, out):
    """`preset`'s 4-step act run: refused over act4 (`refusal`: the differing field, as named), then trained into
    `out`; returns (its log rows, act4's log rows) and the run's result."""
    kw = {"world_model": env["wm"], "cache_root": env["cache"], **SHORT}
    with pytest.raises(ValueError, match=refusal):
        train_policy("act", preset, env["data"], env["root"] / "act4", **kw)
    result = train_policy("act", preset, env["data"], env["root"] / out, **kw)
    rows = read_log(result["stage1"]["best"].parent / "log.csv")
    return rows, read_log(act_run["stage1"]["best"].parent / "log.csv"), result


def test_a_bf16_run_trains_and_is_another_recipe(env, act_run):
    bf16 = replace(SMOKE, train=replace(SMOKE.train, precision="bf16"))
    rows, reference, result = another_recipe_run(env, act_run, bf16, r"train.precision: None → 'bf16'", "act4_bf16")
    kw = {"world_model": env["wm"], "cache_root": env["cache"], **SHORT}
    assert [r["step"] for r in rows] == [r["step"] for r in reference]
    for mine, ref in zip(rows, reference, strict=True):  # same batches, same draws: close, not equal
        assert float(mine["l1"]) == pytest.approx(float(ref["l1"]), rel=5e-2)
    assert load_policy(result["policy"]).train_cfg.precision == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        train_policy("act", replace(SMOKE, train=replace(SMOKE.train, precision="fp16")), env["data"],
                     env["root"] / "x", **kw)


@pytest.mark.parametrize("avx512_bf16, amx", [(False, False), (True, False), (False, True)])
def test_auto_precision_is_bf16_only_where_the_cpu_has_it_natively(monkeypatch, avx512_bf16, amx):
    from dtlib.core.host import native_bf16
    from dtlib.train.precision import resolve_precision

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert native_bf16() == (avx512_bf16 or amx)
    assert resolve_precision("auto") == ("bf16" if avx512_bf16 or amx else "fp32")
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"  # asked for: kept
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16")


@pytest.mark.parametrize("native", [False, True])
def test_auto_precision_is_resolved_before_the_recipe_is_recorded(env, act_run, monkeypatch, native):
    """The cpu preset's "auto": on a CPU without native bfloat16 it is the float32 recipe (act4 resumes as itself);
    with it, it is the bf16 recipe, refused over act4 with the field named."""
    from dtlib.train import precision

    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": native)
    auto = replace(SMOKE, train=replace(SMOKE.train, precision="auto"))
    kw = {"world_model": env["wm"], "cache_root": env["cache"], **SHORT}
    if native:
        with pytest.raises(ValueError, match=r"train.precision: None → 'bf16'"):
            train_policy("act", auto, env["data"], env["root"] / "act4", **kw)
        return
    result = train_policy("act", auto, env["data"], env["root"] / "act4", **kw)
    assert result["policy"] == act_run["policy"] and load_policy(result["policy"]).train_cfg.precision == "fp32"


def test_a_fit_phase_weight_weighs_those_chunk_entries_and_is_another_recipe(env, act_run):
    from dtlib.data.dataset import FIT_PHASE_KEY
    from dtlib.policies.tda import fit_phase_weights

    heavy = replace(SMOKE, train=replace(SMOKE.train, fit_phase_weight=5.0))
    inside = torch.tensor([[True, False, True], [False, False, False]])
    assert fit_phase_weights({FIT_PHASE_KEY: inside}, heavy.train).tolist() == [[5.0, 1.0, 5.0], [1.0, 1.0, 1.0]]
    assert fit_phase_weights({}, SMOKE.train) is None
    with pytest.raises(ValueError, match="needs the batch's 'action_in_fit'"):
        fit_phase_weights({}, heavy.train)
    rows, reference, result = another_recipe_run(env, act_run, heavy, r"train.fit_phase_weight: None → 5.0",
                                                 "act4_fit")
    assert [r["l1"] for r in rows] != [r["l1"] for r in reference]  # the same batches, weighed otherwise
    assert load_policy(result["policy"]).train_cfg.fit_phase_weight == 5.0


def test_a_clock_run_reads_the_control_step_in_training_and_at_deployment(env, act_run, observation):
    from dtlib.models.batch import CLOCK_KEY, clock
    from dtlib.policies.tda import TDAPolicy, TDAPolicyConfig

    clocked = replace(SMOKE, model=replace(SMOKE.model, clock=True))
    rows, reference, result = another_recipe_run(env, act_run, clocked, r"model.clock: None → True", "act4_clock")
    assert [r["l1"] for r in rows] != [r["l1"] for r in reference]  # the same batches, read with their steps
    policy = load_policy(result["policy"], inference="chunk")
    assert policy.model_cfg.clock and policy.model.policy.clock is not None
    policy.reset()
    first = policy.observation_batch(observation)
    assert first[CLOCK_KEY].tolist() == [0]
    for _ in range(3):
        policy.select_action(observation)  # each control step advances the clock
    assert policy.steps == 3 and policy.fork().steps == 0
    policy.steps = 40
    later = policy.observation_batch(observation)
    assert later[CLOCK_KEY].tolist() == [40]
    assert not np.allclose(policy.chunks_of_batch(first), policy.chunks_of_batch(later))  # the model reads it
    policy.reset()
    assert policy.steps == 0
    assert policy.observation_batch({**observation, CLOCK_KEY: 7})[CLOCK_KEY].tolist() == [7]  # a stored step's own
    with pytest.raises(ValueError, match="batch has no 't'"):
        clock({})
    with pytest.raises(ValueError, match="integers ≥ 0"):
        clock({CLOCK_KEY: torch.tensor([-1])})
    with pytest.raises(ValueError, match="ACT-family models only"):
        TDAPolicy(TDAPolicyConfig(variant="diffusion", preset="smoke"), model_cfg=clocked.model)


def test_a_fit_aux_run_reads_the_fit_offset_back_from_the_encoder_and_is_another_recipe(env, act_run, observation):
    from dtlib.models import losses
    from dtlib.models.act import check_fit_aux
    from dtlib.models.batch import FIT_KEY, fit_offset
    from dtlib.policies.tda import TDAPolicyConfig

    aux = replace(SMOKE, model=replace(SMOKE.model, fit_aux_weight=2.0))
    rows, reference, result = another_recipe_run(env, act_run, aux, r"model.fit_aux_weight: None → 2.0", "act4_aux")
    assert all(r["fit"] == "" for r in reference) and all(float(r["fit"]) > 0 for r in rows)
    for r in rows:  # the total is Stage 1's loss plus the weighted read-out error
        l1, kl, fit = (torch.tensor(float(r[k])) for k in ("l1", "kl", "fit"))
        expected = losses.stage1_loss(l1, kl, torch.zeros(()), SMOKE.train, SMOKE.model.kl_weight) + 2.0 * fit
        assert float(r["loss"]) == pytest.approx(float(expected), rel=1e-4)
    policy = load_policy(result["policy"], inference="chunk")
    model = policy.model.policy
    assert model.fit_head is not None and load_policy(act_run["policy"]).model.policy.fit_head is None
    policy.reset()
    assert policy.select_action(observation).shape == (7,)  # deployment needs no privileged pose
    batch = policy.observation_batch(observation)
    batch[FIT_KEY] = torch.tensor([[[0.40, 0.02, 0.10, 1, 0, 0, 0], [0.401, 0.018, 0.09, 1, 0, 0, 0]]])
    target = fit_offset(batch)
    model.train()
    model.zero_grad()
    losses.fit_aux_loss(model.fit_prediction(model.encode(batch, with_actions=False)), target).backward()
    assert model.fit_head.weight.grad.abs().sum() > 0  # the read-out shapes the encoder, not the decoder
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.parameters())
    assert all(p.grad is None for p in model.decoder.parameters())
    pred, tgt = torch.randn(5, 6), torch.randn(5, 6)
    assert float(losses.fit_aux_loss(pred, tgt)) == pytest.approx(float(F.mse_loss(pred, tgt)), rel=1e-6)
    with pytest.raises(ValueError, match=r"both be \(B, 6\)"):
        losses.fit_aux_loss(pred[:, :3], tgt[:, :3])
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="fit_aux_weight must be a finite number ≥ 0"):
            check_fit_aux(bad)
    with pytest.raises(ValueError, match="fit_aux_weight must be a finite number ≥ 0"):
        TDAPolicy(TDAPolicyConfig(variant="act", preset="smoke"), model_cfg=replace(SMOKE.model, fit_aux_weight=-2.0))
    with pytest.raises(ValueError, match="ACT-family models only"):
        TDAPolicy(TDAPolicyConfig(variant="diffusion", preset="smoke"), model_cfg=aux.model)
    with pytest.raises(ValueError, match="no fit head"):
        load_policy(act_run["policy"]).model.policy.fit_prediction(model.encode(batch, with_actions=False))
    del batch[FIT_KEY]
    batch.update(action=torch.zeros(1, SMOKE.model.chunk, 7), action_is_pad=torch.zeros(1, SMOKE.model.chunk,
                                                                                            dtype=torch.bool))
    with pytest.raises(ValueError, match="privileged/object_pose"):  # training without the labels is refused
        policy.compute_loss(batch)

"""The external baselines (issue 16): Diffusion Policy (dtlib.models.diffusion, dtlib.policies.diffusion) and the
π0-style flow head (dtlib.models.flow, dtlib.policies.flow), against independent references, and trained,
checkpointed and rolled out on the smoke preset."""

from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch
from conftest import first_observation

from dtlib.core.config import get_preset
from dtlib.data.dataset import EpisodeDataset
from dtlib.data.generate import ensure_dataset
from dtlib.eval.closed_loop import run_trial, run_trials
from dtlib.models.diffusion import PREV, SpatialSoftmax, schedulers
from dtlib.models.flow import TAU_MIN, flow_target
from dtlib.policies import Normalizer, load_policy, make_policy
from dtlib.policies.diffusion import DiffusionPolicy
from dtlib.policies.flow import FlowPolicy
from dtlib.policies.tda import BASELINES
from dtlib.train.policy import TrainerOptions, train_policy

SMOKE = get_preset("smoke")
pytestmark = pytest.mark.usefixtures("one_thread")


def fake_batch(cfg, b=3, seed=0, pad_last=2):
    """A cached-token batch of the smoke model's shapes, with the last `pad_last` actions of row 0 padded."""
    g = torch.Generator().manual_seed(seed)
    policy = make_policy("diffusion", "smoke")
    net = policy.model.policy
    batch = {f"tokens/{cam}": torch.rand(b, net.num_rgb_tokens, net.rgb_channels, generator=g)
             for cam in ("tpv_rgb", "wrist_rgb")}
    batch.update({"obs/joint_pos": torch.randn(b, 6, generator=g), "obs/gripper": torch.randn(b, generator=g),
                  "lang_emb": torch.randn(b, net.lang_dim, generator=g),
                  "action": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
                  "action_is_pad": torch.zeros(b, cfg.chunk, dtype=torch.bool)})
    if pad_last:
        batch["action_is_pad"][0, -pad_last:] = True
    return batch


def model_batch_noise(name, seed):
    """A fresh smoke model of baseline `name`, a fake batch, its actions and a seeded noise draw of their shape."""
    batch = fake_batch(SMOKE.model)
    a = batch["action"]
    noise = torch.randn(a.shape, generator=torch.Generator().manual_seed(seed))
    return make_policy(name, "smoke").model, batch, a, noise


# ----- references ---------------------------------------------------------------------------------------
def test_dp_loss_is_the_ddpm_objective_on_diffusers_noising():
    model, batch, a, noise = model_batch_noise("diffusion", 1)
    k = torch.tensor([0, 37, 99])
    # the forward process in closed form, from the scheduler's own ᾱ (squaredcos_cap_v2, 100 steps)
    ddpm, _ = schedulers(SMOKE.baselines)
    abar = ddpm.alphas_cumprod[k].float()[:, None, None]
    x_k = abar.sqrt() * a + (1 - abar).sqrt() * noise
    torch.testing.assert_close(ddpm.add_noise(a, noise, k), x_k, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        eps = model.policy.unet(x_k, k, model.policy.condition(batch))
        valid = ~batch["action_is_pad"]
        want = ((eps - noise) ** 2)[valid].mean()
        got = model.loss(batch, noise=noise, steps=k)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    assert ddpm.config.num_train_timesteps == 100 and ddpm.config.beta_schedule == "squaredcos_cap_v2"


def test_flow_loss_at_a_fixed_time_is_the_velocity_regression():
    model, batch, a, eps = model_batch_noise("flow", 2)
    tau = torch.tensor([0.9, 0.4, TAU_MIN])
    with torch.no_grad():
        x = tau[:, None, None] * eps + (1 - tau[:, None, None]) * a
        v = model.policy.velocity_of(model.policy.prefix(batch), x, tau)
        valid = ~batch["action_is_pad"]
        want = ((v - (eps - a)) ** 2)[valid].mean()
        got = model.loss(batch, noise=eps, tau=tau)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    x2, u = flow_target(a, eps, tau)
    torch.testing.assert_close(x2, x)
    torch.testing.assert_close(u, eps - a)


def test_flow_time_follows_the_scaled_beta_of_pi0():
    model = make_policy("flow", "smoke").model
    tau = model.sample_tau(20000, torch.Generator().manual_seed(0)).numpy()
    assert tau.min() >= TAU_MIN and tau.max() <= 1.0
    ref = scipy.stats.beta(1.5, 1.0, loc=TAU_MIN, scale=1 - TAU_MIN)
    assert scipy.stats.kstest(tau, ref.cdf).pvalue > 1e-3
    assert scipy.stats.kstest(tau, scipy.stats.uniform(TAU_MIN, 1 - TAU_MIN).cdf).pvalue < 1e-6  # not uniform


def test_spatial_softmax_finds_a_peaked_map():
    ss = SpatialSoftmax(channels=3, grid_hw=(5, 8), keypoints=1)
    with torch.no_grad():
        ss.maps.weight.copy_(torch.tensor([[50.0, 0.0, 0.0]]))
        ss.maps.bias.zero_()
    f = torch.zeros(1, 40, 3)
    f[0, 2 * 8 + 6, 0] = 1.0  # row 2 (the middle), column 6 of 8
    xy = ss(f)[0].detach().numpy()
    np.testing.assert_allclose(xy, [np.linspace(-1, 1, 8)[6], 0.0], atol=1e-3)


@pytest.mark.parametrize("name", BASELINES)
def test_each_baseline_memorises_one_chunk(name):
    torch.manual_seed(0)
    model = make_policy(name, "smoke").model
    one = fake_batch(SMOKE.model, b=1, pad_last=0)
    batch = {k: v.repeat(32, *([1] * (v.dim() - 1))) for k, v in one.items()}  # 32 noise draws of one chunk a step
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-3, weight_decay=0.0)
    for _ in range(400):
        loss = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        chunk = model.act(one, generator=torch.Generator().manual_seed(3), steps=10)  # 10 DDIM / Euler steps
        zero = (one["action"]).abs().mean().item()  # the error of predicting 0
    err = (chunk - one["action"]).abs().mean().item()
    assert err < 0.35 * zero, (name, float(loss.detach()), err, zero)


# ----- policies ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines")
    data = ensure_dataset(SMOKE, progress=False)
    return {"root": root, "data": data, "stats": EpisodeDataset(data, SMOKE, split="train").stats}


@pytest.fixture(scope="module")
def trained(env):
    opts = TrainerOptions(val_every=3, val_batches=2)
    return {v: train_policy(v, SMOKE, env["data"], env["root"] / v, cache_root=env["root"] / "cache", progress=False,
                            options=opts, threads=1) for v in BASELINES}


@pytest.fixture(scope="module")
def observation():
    return first_observation("peg_in_hole", 3)[0]


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_trains_checkpoints_and_acts(env, trained, observation, name):
    folder = trained[name]["policy"]
    policy = load_policy(folder, name=name, preset="smoke", inference="chunk")
    assert isinstance(policy, DiffusionPolicy if name == "diffusion" else FlowPolicy)
    assert not policy.touch and not policy.dreams and policy.stage == 1
    assert not (Path(folder) / "world_model.safetensors").exists()
    stored = load_policy(folder).baseline_cfg
    assert stored == SMOKE.baselines
    log = (Path(folder).parent / "log.csv").read_text().splitlines()
    assert len(log) == 1 + 3 + 1  # header, 3 steps, one validation
    policy.reset()
    a = policy.select_action(observation)
    assert a.shape == (7,) and np.isfinite(a).all()
    with pytest.raises(ValueError, match="holds policy"):
        load_policy(folder, name="act")


@pytest.mark.parametrize("name", BASELINES)
def test_sampling_repeats_per_episode_seed_and_batching_changes_nothing(env, observation, name):
    policy = make_policy(name, "smoke", inference="chunk")
    policy.normalizer = Normalizer(env["stats"])
    ctx = type("Ctx", (), {"seed": 5})()
    policy.reset(ctx)
    one = policy.predict_chunk(observation)
    policy.reset(ctx)
    np.testing.assert_allclose(policy.predict_chunk(observation), one)  # same episode seed: same noise
    policy.reset(type("Ctx", (), {"seed": 6})())
    assert not np.allclose(policy.predict_chunk(observation), one)
    forks = [policy.fork(), policy.fork()]
    forks[0].reset(ctx)
    forks[1].reset(type("Ctx", (), {"seed": 6})())
    alone = [f.fork() for f in forks]
    for f, src in zip(alone, forks, strict=True):
        f.generator.set_state(src.generator.get_state())
    both = policy.predict_chunks_for(forks, [observation, observation])
    for i, f in enumerate(alone):
        np.testing.assert_allclose(both[i], f.predict_chunk(observation), rtol=1e-4, atol=1e-6)


def test_diffusion_policy_conditions_on_the_previous_step(env, observation):
    policy = make_policy("diffusion", "smoke", inference="chunk")
    policy.normalizer = Normalizer(env["stats"])
    assert policy.history_steps == 1
    policy.reset()
    first = policy.observation_batch(observation)
    assert not any(k.startswith(PREV) for k in first)  # the first step is its own past (the model uses t twice)
    moved = dict(observation, **{"obs/joint_pos": observation["obs/joint_pos"] + 0.1})
    policy.observe(moved)
    batch = policy.observation_batch(observation)
    torch.testing.assert_close(batch[f"{PREV}obs/joint_pos"], policy.observation_batch(moved)["obs/joint_pos"])
    net = policy.model.policy
    with torch.no_grad():
        c_first, c_prev = net.condition(first), net.condition(batch)
    half = net.obs_dim
    torch.testing.assert_close(c_first[:, :half], c_first[:, half:])
    torch.testing.assert_close(c_prev[:, half:], c_first[:, half:])
    assert not torch.allclose(c_prev[:, :half], c_first[:, :half])


def test_baselines_roll_out_in_both_twins(trained):
    policy = load_policy(trained["diffusion"]["policy"], inference="chunk")
    trial, _ = run_trial(policy, "peg_in_hole", 11, "smoke", "mujoco")
    assert trial.policy == "diffusion" and trial.steps > 0
    flow = load_policy(trained["flow"]["policy"], inference="chunk")
    trials = run_trials(flow, [("peg_in_hole", 11), ("usb_insert", 12)], "smoke", "pybullet", envs=2)
    assert [t.policy for t in trials] == ["flow", "flow"] and all(t.steps > 0 for t in trials)


def test_bad_baseline_config_is_named():
    from dataclasses import replace

    from dtlib.models.diffusion import DiffusionModel

    cfg = replace(SMOKE.model, tactile=False)
    with pytest.raises(ValueError, match="reads no touch"):
        DiffusionModel(SMOKE.model, SMOKE.baselines)
    with pytest.raises(ValueError, match="dp_down_dims"):
        DiffusionModel(cfg, replace(SMOKE.baselines, dp_down_dims=(15, 32)))
    with pytest.raises(ValueError, match="dp_obs_steps"):
        DiffusionModel(cfg, replace(SMOKE.baselines, dp_obs_steps=3))
    model = DiffusionModel(cfg, SMOKE.baselines)
    with pytest.raises(ValueError, match="noise must have shape"):
        model.act(fake_batch(SMOKE.model), noise=torch.zeros(1, 2, 7))

"""The world-model target (§4.3; `ModelConfig.dream_target`): the dream predicts the tactile latent, the RGB world
model's latent, or both. Checked against the RGB world model run directly, through the token cache, Stage 1 and 2
of `train_policy`, the checkpoint, and the bad inputs (smoke preset)."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import first_observation

from dtlib.core.config import get_preset
from dtlib.data.dataset import EpisodeDataset
from dtlib.data.episode import list_episodes, open_episode
from dtlib.models.token_cache import RGB_WORLD, TokenCache, cache_dir_for
from dtlib.models.world_model import ENCODER
from dtlib.policies import load_policy
from dtlib.policies.tda import TDAPolicy, rgb_world_vit
from dtlib.train.policy import TrainerOptions, make_batch, train_policy
from dtlib.train.world_model import pretrain_from_dataset

SMOKE = get_preset("smoke")
OPTIONS = TrainerOptions(val_every=3, val_batches=1)

pytestmark = pytest.mark.usefixtures("one_thread")


def preset_with(target: str):
    return replace(SMOKE, model=replace(SMOKE.model, dream_target=target))


@pytest.fixture(scope="module")
def env(tmp_path_factory, smoke_world_model):
    """The smoke dataset, its tactile world model and an RGB world model pretrained for a few steps."""
    root = tmp_path_factory.mktemp("dream_target")
    data, wm = smoke_world_model
    rgb = root / "wm_rgb"
    pretrain_from_dataset(SMOKE, data, rgb, modality="rgb", progress=False)
    return {"root": root, "data": data, "wm": wm, "rgb": rgb, "cache": root / "cache"}


def frames_of(path, t):
    with open_episode(path) as ep:
        return {k: ep.read(k, t) for k in ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb")}


def reference_latent(vit, frame: np.ndarray) -> torch.Tensor:
    """The RGB world model's mean patch token of one uint8 frame, resized the way pretraining resizes."""
    x = torch.from_numpy(frame).permute(2, 0, 1)[None].float() / 255.0
    x = F.interpolate(x, size=vit.image_hw, mode="bilinear", align_corners=False, antialias=True)
    with torch.no_grad():
        return vit(x)[0].mean(0)


def test_the_dream_targets_latent_is_the_rgb_world_models(env):
    vit = rgb_world_vit(env["rgb"] / ENCODER, SMOKE.model, "smoke")
    files = list_episodes(env["data"])
    obs = frames_of(files[0], 5)
    batch = {k: v[None] for k, v in obs.items()}
    batch.update({"obs/joint_pos": np.zeros((1, 6), np.float32), "obs/gripper": np.zeros(1, np.float32),
                  "lang_emb": np.zeros((1, 384), np.float32)})
    want_rgb = torch.cat([reference_latent(vit, obs[k]) for k in ("obs/tpv_rgb", "obs/wrist_rgb")])
    z = {}
    for target in ("tactile", "rgb", "both"):
        extra = {"world_model_rgb": vit} if target != "tactile" else {}
        policy = TDAPolicy.build("smoke", variant="full", model_cfg=replace(SMOKE.model, dream_target=target), **extra)
        policy.model.eval()
        enc = policy.model.policy.encode(batch, with_actions=False)
        assert enc.z_tau.shape == (1, policy.model.policy.z_dim)
        forecaster = policy.model.forecaster
        assert forecaster.net[0].in_features == policy.model.policy.z_dim + forecaster.horizon * 7
        z[target] = enc.z_tau[0]
    d = SMOKE.model.tactile_dim
    assert z["tactile"].shape == (2 * d,) and z["rgb"].shape == (2 * vit.dim,)
    torch.testing.assert_close(z["rgb"], want_rgb, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(z["both"], torch.cat([z["tactile"], z["rgb"]]))


@pytest.fixture(scope="module")
def both_run(env):
    preset = preset_with("both")
    kw = {"world_model": env["wm"], "world_model_rgb": env["rgb"], "cache_root": env["cache"], "progress": False,
          "options": OPTIONS, "threads": 1}
    return train_policy("full", preset, env["data"], env["root"] / "full_both", **kw)


def test_both_trains_through_stage_2_and_its_checkpoint_dreams_from_the_cameras(env, both_run):
    folder = both_run["policy"]
    policy = load_policy(folder, name="full", preset="smoke")
    assert policy.stage == 2 and policy.dreams and policy.model_cfg.dream_target == "both"
    stored = torch.load(env["rgb"] / ENCODER, weights_only=True)  # the RGB world model is frozen and kept
    for k, v in policy.model.policy.rgb_world.state_dict().items():
        torch.testing.assert_close(v, stored[k])
    log = (folder.parent / "log.csv").read_text().splitlines()
    assert "world" in log[0] and all(row.split(",")[log[0].split(",").index("world")] for row in log[1:])
    # the cache carries the RGB world model's latents at t and t+N; the camera path computes the same ones
    files = list_episodes(env["data"])
    cache = TokenCache(cache_dir_for(files, policy.model.policy, env["cache"]))
    assert RGB_WORLD in cache.manifest["streams"]
    ds = EpisodeDataset(files, SMOKE, split="all", stats=policy.normalizer.stats, images=False)
    e, t = 1, 4
    index = sum(len(EpisodeDataset([f], SMOKE, split="all", images=False)) for f in ds.files[:e]) + t
    batch = make_batch(ds, cache, np.array([index]), policy.model_cfg.dream_horizon)
    vit = policy.model.policy.rgb_world
    for key, step in (("tokens/rgb_world", t), ("tokens/future_rgb_world", t + policy.model_cfg.dream_horizon)):
        obs = frames_of(ds.files[e], step)
        want = torch.stack([reference_latent(vit, obs[k]) for k in ("obs/tpv_rgb", "obs/wrist_rgb")])
        torch.testing.assert_close(batch[key][0], want, rtol=2e-3, atol=2e-3)  # the cache stores float16
    target = policy.model.policy.future_latent(batch)
    assert target.shape == (1, policy.model.policy.z_dim)
    action = policy.select_action(first_observation("peg_in_hole", 3)[0])
    assert action.shape == (7,) and np.isfinite(action).all()


def test_a_run_of_another_target_or_rgb_world_model_is_refused(env, both_run, tmp_path):
    kw = {"world_model": env["wm"], "cache_root": env["cache"], "progress": False, "options": OPTIONS, "threads": 1}
    with pytest.raises(ValueError, match="dream_target"):  # same folder, another target: the recipe differs
        train_policy("full", preset_with("rgb"), env["data"], env["root"] / "full_both", world_model_rgb=env["rgb"],
                     stage=1, **kw)
    other = tmp_path / "other.pt"
    vit = rgb_world_vit(None, SMOKE.model, "smoke")
    torch.save({k: v + 1.0 for k, v in vit.state_dict().items()}, other)
    with pytest.raises(ValueError, match="world_model_rgb_digest"):
        train_policy("full", preset_with("both"), env["data"], env["root"] / "full_both", world_model_rgb=other,
                     stage=1, **kw)


def test_bad_input_is_named(env, tmp_path):
    with pytest.raises(ValueError, match="dream_target must be one of"):
        TDAPolicy.build("smoke", variant="full", model_cfg=replace(SMOKE.model, dream_target="depth"))
    with pytest.raises(ValueError, match="'act' has no touch"):
        TDAPolicy.build("smoke", variant="act", model_cfg=replace(SMOKE.model, dream_target="rgb"))
    with pytest.raises(ValueError, match="--modality rgb"):
        train_policy("full", preset_with("rgb"), env["data"], tmp_path / "run", world_model=env["wm"],
                     world_model_rgb=tmp_path / "nothing", progress=False)
    with pytest.raises(ValueError, match="does not fit preset 'smoke'"):
        bad = tmp_path / "bad.pt"
        torch.save({"w": torch.zeros(1)}, bad)
        rgb_world_vit(bad, SMOKE.model, "smoke")
    policy = TDAPolicy.build("smoke", variant="full", model_cfg=replace(SMOKE.model, dream_target="rgb"))
    cached = {"tokens/tpv_rgb": torch.zeros(1, 1, 1)}
    with pytest.raises(ValueError, match="tokens/rgb_world"):
        policy.model.policy.rgb_latent(cached)
    with pytest.raises(ValueError, match="tokens/future_rgb_world"):
        policy.model.policy.rgb_latent({}, future=True)

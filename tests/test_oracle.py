"""The oracle row (dtlib.policies.oracle): ACT given the privileged in-hand offset."""

import numpy as np
import pytest
import torch

from dtlib.core.config import get_preset
from dtlib.data.generate import ensure_dataset
from dtlib.eval.closed_loop import run_trial, run_trials
from dtlib.models.batch import IN_HAND_KEY
from dtlib.policies import load_policy, make_policy
from dtlib.sim.observer import EpisodeContext, Observer
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import sample_episode
from dtlib.train.policy import TrainerOptions, train_policy

SMOKE = get_preset("smoke")
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle")
    data = ensure_dataset(SMOKE, progress=False)
    result = train_policy("oracle", SMOKE, data, root / "oracle", cache_root=root / "cache", progress=False,
                          options=TrainerOptions(val_every=3, val_batches=2), threads=1)
    return load_policy(result["policy"], name="oracle", preset="smoke", inference="chunk")


def _first_observation(policy, task: str, seed: int):
    """The twin reset to (task, seed), its first observation, and `policy` reset with the episode's context."""
    backend = get_backend("mujoco", SMOKE)
    spec = sample_episode(task, seed)
    backend.reset(spec)
    observer = Observer(backend, SMOKE)
    observer.reset(spec, seed)
    obs, _ = observer.observe()
    policy.reset(EpisodeContext(spec=spec, backend=backend, preset=SMOKE, seed=seed))
    return obs


def test_the_oracle_reads_the_offset_the_dataset_records(oracle):
    arrays, meta = run_expert_episode("usb_insert", 21, SMOKE)
    assert meta["success"]
    obs = _first_observation(oracle, "usb_insert", 21)
    np.testing.assert_allclose(oracle.in_hand_now(), arrays["privileged/in_hand_offset"][0], atol=1e-6)
    batch = oracle.observation_batch(obs)
    np.testing.assert_allclose(batch[IN_HAND_KEY][0].numpy(), arrays["privileged/in_hand_offset"][0], atol=1e-6)
    # the offset changes the chunk: it is an input, not a passenger
    with torch.no_grad():
        a = oracle.chunks_of_batch(batch)
        batch[IN_HAND_KEY] = batch[IN_HAND_KEY] + torch.tensor([[0.004, -0.004, 0.05]])
        b = oracle.chunks_of_batch(batch)
    assert not np.allclose(a, b)
    assert oracle.model_cfg.oracle_in_hand and not oracle.touch


def test_the_oracle_rolls_out_and_refuses_to_act_blind(oracle):
    trial, _ = run_trial(oracle, "peg_in_hole", 11, "smoke", "mujoco")
    assert trial.policy == "oracle" and trial.steps > 0
    trials = run_trials(oracle, [("peg_in_hole", 11), ("gear_assembly", 12)], "smoke", "pybullet", envs=2)
    assert all(t.steps > 0 for t in trials)
    blind = make_policy("oracle", "smoke")
    with pytest.raises(ValueError, match="the oracle is privileged"):
        blind.in_hand_now()
    with pytest.raises(ValueError, match="the oracle reads the privileged in-hand offset"):
        from dtlib.models.batch import in_hand

        in_hand({})


def test_the_perception_oracle_reads_the_object_poses_the_dataset_records(tmp_path):
    from dataclasses import replace

    from dtlib.models.batch import FIT_KEY, fit_offset
    from dtlib.policies.tda import TDAPolicy, TDAPolicyConfig

    preset = replace(SMOKE, model=replace(SMOKE.model, oracle_fit=True))
    data = ensure_dataset(SMOKE, progress=False)
    result = train_policy("oracle", preset, data, tmp_path / "fit", cache_root=tmp_path / "cache", progress=False,
                          options=TrainerOptions(val_every=3, val_batches=2), threads=1)
    policy = load_policy(result["policy"], name="oracle", preset="smoke", inference="chunk")
    assert policy.model_cfg.oracle_fit and policy.model.policy.fit is not None
    arrays, meta = run_expert_episode("peg_in_hole", 11, SMOKE)
    obs = _first_observation(policy, "peg_in_hole", 11)
    batch = policy.observation_batch(obs)
    np.testing.assert_allclose(batch[FIT_KEY][0].numpy(), arrays["privileged/object_pose"][0], atol=1e-5)
    features = fit_offset(batch)[0].numpy()
    offset = arrays["privileged/object_pose"][0, 1, :3] - arrays["privileged/object_pose"][0, 0, :3]
    np.testing.assert_allclose(features, np.r_[10 * offset, np.tanh(300 * offset)], atol=1e-5)
    with torch.no_grad():  # a 2 mm move of the fit changes the chunk
        a = policy.chunks_of_batch(batch)
        batch[FIT_KEY][:, 1, 0] += 0.002
        b = policy.chunks_of_batch(batch)
    assert not np.allclose(a, b)
    with pytest.raises(ValueError, match="oracle_fit needs a privileged variant"):
        TDAPolicy(TDAPolicyConfig(variant="act", preset="smoke"), model_cfg=preset.model)
    with pytest.raises(ValueError, match="privileged/object_pose"):
        fit_offset({})

"""Absolute action targets (`ModelConfig.action_targets`, dtlib.data.dataset.to_action_targets): the labels, the
deployment's conversion back to the twin's Δ-pose, the viewer's chain, and a trained policy that uses them."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import tiny_act_run
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dtlib.core.config import get_preset
from dtlib.core.se3 import pose7_to_matrix
from dtlib.data.dataset import EpisodeDataset, chunk_as_deltas, to_action_targets, to_command
from dtlib.data.episode import open_episode
from dtlib.data.generate import ensure_dataset
from dtlib.policies import load_policy
from dtlib.viewer.chunks import integrate_chunk

SMOKE = get_preset("smoke")
ABSOLUTE = replace(SMOKE, model=replace(SMOKE.model, action_targets="absolute"))
finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)

pytestmark = pytest.mark.usefixtures("one_thread")


def _poses(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return np.c_[rng.uniform(-0.6, 0.6, (n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)].astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, (6, 7), elements=finite), st.integers(0, 2**31))
def test_targets_and_commands_are_inverse(action, seed):
    ee = _poses(6, np.random.default_rng(seed))
    assert np.array_equal(to_action_targets(action, ee, "delta"), action)
    target = to_action_targets(action, ee, "absolute")
    np.testing.assert_allclose(target[:, :3], action[:, :3].astype(np.float64) + ee[:, :3], atol=1e-6)
    assert np.array_equal(target[:, 3:], action[:, 3:])  # rotation Δ and gripper stay as stored
    for t in range(6):
        np.testing.assert_allclose(to_command(target[t], ee[t], "absolute"), action[t], atol=2e-6)
        np.testing.assert_allclose(to_command(action[t], ee[t], "delta"), action[t], atol=0)
    path = integrate_chunk(pose7_to_matrix(ee[0]), chunk_as_deltas(target, ee[0], "absolute"))
    np.testing.assert_allclose(path[1:, :3, 3], target[:, :3], atol=1e-6)  # the chain visits the targets


def test_bad_modes_and_shapes_are_named():
    with pytest.raises(ValueError, match="action_targets must be one of"):
        to_action_targets(np.zeros((2, 7)), np.zeros((2, 7)), "relative")
    with pytest.raises(ValueError, match="ee_pose must be"):
        to_action_targets(np.zeros((2, 7)), np.zeros((3, 7)), "absolute")
    with pytest.raises(ValueError, match="action_targets must be one of"):
        EpisodeDataset(ensure_dataset(SMOKE, progress=False), SMOKE, images=False, action_targets="nope")


@pytest.fixture(scope="module")
def absolute_run(tmp_path_factory):
    data, run = tiny_act_run(tmp_path_factory.mktemp("absolute"), ABSOLUTE)
    return data, run / "stage1" / "best"


def test_the_dataset_labels_are_the_commanded_positions(absolute_run):
    data, folder = absolute_run
    policy = load_policy(folder)
    assert policy.model_cfg.action_targets == "absolute"
    ds = EpisodeDataset(data, ABSOLUTE, split="all", images=False, normalize=False)
    with open_episode(ds.files[0]) as ep:
        action, ee = ep.read("action"), ep.read("obs/ee_pose")
    got = ds[3]["action"].numpy()
    np.testing.assert_allclose(got[0, :3], action[3, :3].astype(np.float64) + ee[3, :3], atol=1e-6)
    np.testing.assert_allclose(got[1, 3:], action[4, 3:], atol=0)
    # the stored statistics are the targets': their position mean is the workspace's, not a Δ's
    mean = policy.normalizer.stats.mean["action"][:3]
    assert np.abs(mean - ds.stats.mean["action"][:3]).max() < 1e-6 and np.abs(mean).max() > 0.05


def test_deployment_turns_each_target_into_the_delta_from_the_measured_pose(absolute_run):
    data, folder = absolute_run
    with open_episode(EpisodeDataset(data, ABSOLUTE, split="all", images=False).files[0]) as ep:
        obs = [{k: ep.read(k, t) for k in ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/joint_pos",
                                           "obs/ee_pose", "obs/gripper")} | {"instruction": ep.attrs["instruction"]}
               for t in range(3)]
    for inference in ("chunk", "ensemble"):
        policy = load_policy(folder, inference=inference)
        policy.reset()
        chunk = policy.predict_chunk(obs[0])
        a0 = policy.select_action(obs[0])
        np.testing.assert_allclose(a0[:3], chunk[0, :3] - obs[0]["obs/ee_pose"][:3], atol=1e-5)
        np.testing.assert_allclose(a0[3:], chunk[0, 3:], atol=1e-5)
        moved = dict(obs[1], **{"obs/ee_pose": obs[1]["obs/ee_pose"] + np.float32([0.01, 0, 0, 0, 0, 0, 0])})
        a1 = policy.select_action(moved)  # the same target from a flange 1 cm further in x: 1 cm less in x
        policy.reset()
        policy.select_action(obs[0])
        np.testing.assert_allclose(policy.select_action(obs[1])[0] - a1[0], 0.01, atol=1e-5)
    with pytest.raises(ValueError, match="needs the step's observation"):
        load_policy(folder, inference="chunk").act_on_chunk(np.zeros((SMOKE.model.chunk, 7), np.float32))

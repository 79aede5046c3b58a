"""The correction-gain probe (dtlib.eval.correction): the statistics, and the probe against a manual deployment pass."""

import numpy as np
import pytest
from conftest import tiny_act_run
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.data.dataset import to_action_targets
from dtlib.data.episode import open_episode
from dtlib.eval.correction import INSERTIONS, PRIVILEGED, correction_gain, gain_stats
from dtlib.eval.offline import OBS_KEYS, episode_infos, held_out_split, trainer_val_fraction
from dtlib.eval.trace import held_in_fixture
from dtlib.policies import load_policy

pytestmark = pytest.mark.usefixtures("one_thread")


@settings(max_examples=25, deadline=None)
@given(g=st.floats(-2.0, 2.0), n=st.integers(1, 40), seed=st.integers(0, 1000))
def test_gain_is_the_scale_of_a_scaled_label(g, n, seed):
    label = np.random.default_rng(seed).normal(0, 0.003, (n, 2)) + 1e-4
    s = gain_stats(g * label, label)
    assert s["gain"] == pytest.approx(g, abs=1e-9)
    assert s["residual_mm"] == pytest.approx(abs(1 - g) * s["label_mm"], rel=1e-6, abs=1e-9)
    with pytest.raises(ValueError, match="pred and label"):
        gain_stats(label[:, :1], label[:, :1])


def test_the_probe_is_the_deployment_pass_at_the_approach_steps(tmp_path):
    data, run = tiny_act_run(tmp_path)
    policy = load_policy(run / "stage1" / "best", preset="smoke", inference="chunk")
    table = correction_gain(policy, data, "smoke", low=0.0, high=0.2)
    assert set(table["task"]) <= {*INSERTIONS, "all"} and table["task"].iloc[-1] == "all"
    assert (table["n_samples"] > 0).all() and np.isfinite(table["gain"]).all()
    # the same numbers one observation at a time through predict_chunk
    infos = episode_infos(data)
    val = held_out_split(infos, trainer_val_fraction(policy))["val"]
    preds, labels = [], []
    for info in val:
        if info.task not in INSERTIONS:
            continue
        with open_episode(info.path) as ep:
            arrays = {k: ep.read(k) for k in (*OBS_KEYS, "action", *PRIVILEGED)}
        z = held_in_fixture(arrays["privileged/object_pose"])[:, 2]
        label = to_action_targets(arrays["action"], arrays["obs/ee_pose"], "delta")
        for t in np.flatnonzero((z >= 0.0) & (z <= 0.2)):
            obs = {**{k: arrays[k][t] for k in OBS_KEYS}, "instruction": info.instruction}
            preds.append(policy.predict_chunk(obs)[0, :2])
            labels.append(label[t, :2])
    want = gain_stats(np.array(preds), np.array(labels))
    row = table[table["task"] == "all"].iloc[0]
    assert row["n_samples"] == len(preds)
    assert row["gain"] == pytest.approx(want["gain"], rel=1e-4, abs=1e-6)
    assert row["label_mm"] == pytest.approx(want["label_mm"], rel=1e-5)
    with pytest.raises(ValueError, match="low and high"):
        correction_gain(policy, data, "smoke", low=0.03, high=0.01)


@settings(max_examples=40, deadline=None)
@given(offset=st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
def test_offset_from_features_inverts_the_fit_offset_features(offset):
    import torch

    from dtlib.eval.correction import offset_from_features
    from dtlib.models.batch import FIT_KEY, fit_offset

    poses = torch.zeros(1, 2, 7)
    poses[0, 0, :3] = torch.tensor([0.4, 0.0, 0.1])
    poses[0, 1, :3] = poses[0, 0, :3] + torch.tensor(offset)
    got = offset_from_features(fit_offset({FIT_KEY: poses}).numpy())[0]
    np.testing.assert_allclose(got, (poses[0, 1, :3] - poses[0, 0, :3]).numpy(), atol=2e-6)


def test_readout_stats_score_a_perfect_and_a_blank_readout():
    from dtlib.eval.correction import readout_stats

    label = np.random.default_rng(0).normal(0, 0.003, (50, 2))
    perfect = readout_stats(label, label)
    assert perfect["error_mm"] == 0 and perfect["r2_x"] == perfect["r2_y"] == 1
    blank = readout_stats(np.zeros_like(label), label)
    assert blank["error_mm"] == pytest.approx(blank["offset_mm"]) and blank["r2_x"] < 0.05
    with pytest.raises(ValueError, match="pred and label"):
        readout_stats(label[:, :1], label[:, :1])


def test_the_fit_readout_is_the_fit_head_on_the_deployment_pass(tmp_path):
    from dataclasses import replace

    import torch

    from dtlib.core.config import get_preset
    from dtlib.eval.correction import fit_readout, offset_from_features, readout_stats

    smoke = get_preset("smoke")
    data, run = tiny_act_run(tmp_path, preset=replace(smoke, model=replace(smoke.model, fit_aux_weight=1.0)))
    policy = load_policy(run / "stage1" / "best", preset="smoke", inference="chunk")
    table = fit_readout(policy, data, "smoke", low=0.0, high=0.2)
    assert table["task"].iloc[-1] == "all" and (table["n_samples"] > 0).all()
    preds, labels = [], []  # one observation at a time through the deployment batch
    for info in held_out_split(episode_infos(data), trainer_val_fraction(policy))["val"]:
        if info.task not in INSERTIONS:
            continue
        with open_episode(info.path) as ep:
            arrays = {k: ep.read(k) for k in (*OBS_KEYS, "action", *PRIVILEGED)}
        z = held_in_fixture(arrays["privileged/object_pose"])[:, 2]
        for t in np.flatnonzero((z >= 0.0) & (z <= 0.2)):
            batch = policy.observation_batch({**{k: arrays[k][t] for k in OBS_KEYS}, "instruction": info.instruction})
            with torch.no_grad():
                head = policy.model.policy.fit_prediction(policy.model.policy.encode(batch, with_actions=False))
            preds.append(offset_from_features(head.numpy())[0, :2])
            pose = arrays["privileged/object_pose"][t]
            labels.append(pose[1, :2] - pose[0, :2])
    want = readout_stats(np.array(preds), np.array(labels))
    row = table[table["task"] == "all"].iloc[0]
    assert row["n_samples"] == len(preds)
    assert row["error_mm"] == pytest.approx(want["error_mm"], rel=1e-4)
    assert row["offset_mm"] == pytest.approx(want["offset_mm"], rel=1e-6)
    _, plain = tiny_act_run(tmp_path / "plain")
    with pytest.raises(ValueError, match="has no fit head"):
        fit_readout(load_policy(plain / "stage1" / "best", preset="smoke"), data, "smoke")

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

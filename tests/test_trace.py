"""dtlib.eval.trace and `view --policy`: a trained policy's rollout as an episode with Think–Dream–Act's draft and
final chunks, served by the viewer (its TDA layer) and drawn by headless Chromium."""

from dataclasses import replace

import numpy as np
import pytest

from dtlib.core.config import get_preset
from dtlib.eval.trace import policy_episode
from dtlib.policies import load_policy
from dtlib.train.policy import TrainerOptions, train_policy
from dtlib.viewer import TDAChunks, coloured_fraction, find_chromium, load_episode, screenshot, start_viewer
from dtlib.viewer.cli import policy_source

SMOKE = get_preset("smoke")
SHORT = replace(SMOKE, sim=replace(SMOKE.sim, max_steps=12))
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, smoke_world_model):
    """A few-step `full` run (Stage 1 with HSA, then Stage 2) on the smoke dataset."""
    root = tmp_path_factory.mktemp("trace")
    data, wm = smoke_world_model
    train_policy("full", SMOKE, data, root / "full", steps=3, world_model=wm, cache_root=root / "cache",
                 progress=False, options=TrainerOptions(val_every=3, val_batches=1), threads=1)
    return root / "full"


def test_the_rollout_is_an_episode_whose_actions_are_the_final_chunks(full_run):
    policy = load_policy(full_run / "stage2" / "best", inference="chunk")
    arrays, attrs, chunks = policy_episode(policy, "peg_in_hole", 7, SHORT)
    tda = TDAChunks(*chunks)
    episode = load_episode((arrays, attrs))  # the episode contract, as the viewer reads it
    T = episode.steps
    assert 0 < T <= SHORT.sim.max_steps and tda.steps == T
    assert attrs["policy"] == "full" and isinstance(attrs["success"], bool)
    n = policy.n_action_steps
    for t in range(0, T, n):  # chunk execution: each query's first n final actions are what was executed
        k = min(n, T - t)
        np.testing.assert_allclose(arrays["action"][t : t + k], tda.final[t, :k], atol=1e-5)
    assert np.abs(tda.final - tda.draft).max() > 0  # Stage 2 moved the dream's projection off zero


def test_viewer_serves_the_policy_layer(full_run, tmp_path):
    (arrays, attrs), tda = policy_source(str(full_run), "usb_insert", 3, "mujoco")
    handle = start_viewer((arrays, attrs), port=_port(), tda=tda, verbose=False)
    try:
        assert "TDA draft / final" in handle.layers
        handle.set_step(min(5, tda.steps - 1))
        if find_chromium() is None:
            pytest.skip("no Chromium on this machine (Debian package `chromium`; .ci installs it)")
        shot = screenshot(handle.url, tmp_path / "policy.png", wait_s=1.0, size=(800, 500), wait_text="usb_insert",
                          timeout_s=40, min_drawn=0.10)
    finally:
        handle.stop()
    assert "usb_insert" in shot.page_text and "TDA" in shot.page_text
    x, y, w, h = shot.canvas_box
    assert coloured_fraction(shot.image[y : y + h, x : x + int(0.55 * w)], 40) > 0.002


def test_policy_view_needs_a_task(full_run):
    with pytest.raises(ValueError, match="--policy needs --task"):
        policy_source(str(full_run), None, None, "mujoco")


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

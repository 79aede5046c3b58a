"""DART-style noise injection while collecting demonstrations (dtlib.sim.dart, dtlib.sim.rollout)."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.config import get_preset
from dtlib.sim.dart import DART_PHASES, DartNoise
from dtlib.sim.rollout import run_expert_episode


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sigma=st.floats(0.5, 10.0), tau=st.floats(0.1, 2.0))
def test_the_perturbation_is_a_stationary_ou_process_of_the_episode_seed(seed, sigma, tau):
    a, b = DartNoise(seed, sigma, tau, 30.0), DartNoise(seed, sigma, tau, 30.0)
    xs = np.array([a.step() for _ in range(6000)])
    np.testing.assert_array_equal(xs, np.array([b.step() for _ in range(6000)]))  # the seed alone fixes it
    rho = np.exp(-1 / (30.0 * tau))
    # increments of an AR(1) with coefficient ρ: x_{t+1} − ρ x_t ~ N(0, σ²(1 − ρ²)) independently
    eps = (xs[1:] - rho * xs[:-1]) / (sigma / 1000 * np.sqrt(1 - rho**2))
    assert scipy.stats.kstest(eps.ravel(), "norm").pvalue > 1e-4
    assert abs(np.corrcoef(xs[:-1, 0], xs[1:, 0])[0, 1] - rho) < 0.05


def test_only_free_space_phases_are_perturbed():
    noise = DartNoise(3, 5.0, 0.5, 30.0)
    T = np.eye(4)
    for _ in range(30):
        noise.executed(T, "transport")
    moved = noise.executed(T, "approach")
    assert np.abs(moved[:2, 3]).max() > 0 and moved[2, 3] == 0 and np.array_equal(moved[:3, :3], np.eye(3))
    for phase in ("settle", "insert", "press", "release", "retreat"):
        assert phase not in DART_PHASES
        assert noise.executed(T, phase) is T
    assert DartNoise(3, 0.0, 0.5, 30.0).executed(T, "transport") is T
    with pytest.raises(ValueError, match="dart_sigma_mm"):
        DartNoise(0, -1.0, 0.5, 30.0)
    with pytest.raises(ValueError, match="dart_tau_s"):
        DartNoise(0, 1.0, 0.0, 30.0)


def test_a_perturbed_demonstration_records_the_experts_correction():
    smoke = get_preset("smoke")
    clean = replace(smoke, sim=replace(smoke.sim, dart_sigma_mm=0.0))
    noisy = replace(smoke, sim=replace(smoke.sim, dart_sigma_mm=5.0))
    a, ma = run_expert_episode("peg_in_hole", 7, clean, render=False, keep_failed=True)
    b, mb = run_expert_episode("peg_in_hole", 7, noisy, render=False, keep_failed=True)
    assert ma["dart_sigma_mm"] == 0.0 and mb["dart_sigma_mm"] == 5.0
    assert ma["success"] and mb["success"]
    # arrays only come with rendering; re-run rendered to compare the recorded actions
    a, _ = run_expert_episode("peg_in_hole", 7, clean)
    b, _ = run_expert_episode("peg_in_hole", 7, noisy)
    n = min(len(a["action"]), len(b["action"]))
    lateral = np.abs(a["action"][:n, :2] - b["action"][:n, :2]).max()
    assert lateral > 1e-4  # the labels differ: they carry the way back onto the plan
    # the perturbed arm is off the clean path, and the labels point back towards it
    off = b["obs/ee_pose"][:n, :2] - a["obs/ee_pose"][:n, :2]
    back = b["action"][:n - 1, :2] - a["action"][:n - 1, :2]
    big = np.linalg.norm(off[:n - 1], axis=1) > 1e-3
    assert big.sum() > 5
    assert np.mean(np.sum(off[:n - 1][big] * back[big], axis=1) < 0) > 0.8


def test_the_recorded_offset_makes_chunk_labels_match_the_unperturbed_plan():
    """Same seed with and without DART: the expert's free-space plan is the same, so a chunk element k ≥ 1 built
    as a_{t+k} + δ_{t+k−1} (`dtlib.data.dataset.chunk_offsets`) is the clean rollout's action, where the raw
    perturbed label is not."""
    smoke = get_preset("smoke")
    clean = replace(smoke, sim=replace(smoke.sim, dart_sigma_mm=0.0))
    noisy = replace(smoke, sim=replace(smoke.sim, dart_sigma_mm=5.0))
    a, _ = run_expert_episode("peg_in_hole", 7, clean)
    b, _ = run_expert_episode("peg_in_hole", 7, noisy)
    delta = b["privileged/command_offset"]
    assert not a["privileged/command_offset"].any()
    on = np.linalg.norm(delta, axis=1) > 0
    assert on.sum() > 20 and not on[-10:].any()  # free space only: none in the insertion and the retreat
    ts = np.flatnonzero(on[:-1] & (np.linalg.norm(delta[:-1], axis=1) > 1e-3)) + 1  # steps after a shift
    ts = ts[ts < min(len(a["action"]), len(b["action"]))]
    raw = np.linalg.norm(b["action"][ts, :2] - a["action"][ts, :2], axis=1)
    fixed = np.linalg.norm(b["action"][ts, :2] + delta[ts - 1] - a["action"][ts, :2], axis=1)
    assert len(ts) > 10
    assert np.median(fixed) < 0.3 * np.median(raw)

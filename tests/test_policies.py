"""The policy contract, the registry, the normalisation processor and the closed-loop harness."""

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest
import torch

from dtlib.core.config import get_preset
from dtlib.data.dataset import NORM_KEYS, compute_stats
from dtlib.data.generate import attempt_seed
from dtlib.eval.closed_loop import FAILURES, run_trial
from dtlib.policies import Normalizer, Policy, PolicyConfig, available_policies, load_policy, make_policy
from dtlib.policies.expert import ExpertPolicy
from dtlib.sim.rollout import run_expert_episode

SMOKE = get_preset("smoke")


@dataclass(frozen=True)
class ToyConfig(PolicyConfig):
    mode: Literal["chunk", "ensemble"] = "chunk"  # a validated choice
    width: int = 8  # a free field


def test_config_choices_are_validated_at_construction():
    assert ToyConfig(mode="ensemble").mode == "ensemble"
    with pytest.raises(ValueError, match=r"ToyConfig.mode must be one of \('chunk', 'ensemble'\), got 'sum'"):
        ToyConfig(mode="sum")
    cfg = ToyConfig(width=3)
    assert ToyConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown ToyConfig fields"):
        ToyConfig.from_json({"width": 3, "depth": 2})


def test_registry_builds_and_names_the_valid_choices():
    assert "expert" in available_policies()
    policy = make_policy("expert", "smoke", in_hand_aware=False)
    assert isinstance(policy, Policy) and isinstance(policy, ExpertPolicy)
    assert policy.config.in_hand_aware is False and policy.config.preset == "smoke"
    with pytest.raises(ValueError, match=r"policy must be one of \('expert'"):
        make_policy("act_tactile_v2", "smoke")
    with pytest.raises(ValueError, match="preset must be one of"):
        make_policy("expert", "laptop")
    with pytest.raises(TypeError):
        make_policy("expert", "smoke", chunk=3)  # not a field of the expert's config


def test_expert_checkpoint_round_trip_and_bad_folders(tmp_path):
    policy = make_policy("expert", "smoke", in_hand_aware=False)
    policy.save(tmp_path / "run")
    again = load_policy(tmp_path / "run")
    assert isinstance(again, ExpertPolicy) and again.config == policy.config
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left behind
    with pytest.raises(ValueError, match="is not a policy checkpoint folder"):
        load_policy(tmp_path)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "policy.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot be read"):
        load_policy(tmp_path / "bad")


def test_expert_is_privileged_and_untrainable():
    policy = make_policy("expert", "smoke")
    with pytest.raises(ValueError, match="needs the episode's"):
        policy.reset(None)
    with pytest.raises(TypeError, match="no loss"):
        policy.compute_loss({})


def _small(seed: int, T: int = 30) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"action": rng.normal(0.01, 0.02, (T, 7)).astype(np.float32),
            "obs/joint_pos": rng.normal(0.5, 1.0, (T, 6)).astype(np.float32),
            "obs/ee_pose": rng.normal(0.3, 0.1, (T, 7)).astype(np.float32),
            "obs/gripper": rng.uniform(0.0, 0.04, T).astype(np.float32)}


def test_normalizer_round_trips_through_the_checkpoint_folder(tmp_path):
    stats = compute_stats([_small(0), _small(1)])
    norm = Normalizer(stats)
    norm.save(tmp_path)
    again = Normalizer.load(tmp_path)
    for key in NORM_KEYS:
        assert np.array_equal(again.stats.mean[key], stats.mean[key])
        assert np.array_equal(again.stats.std[key], stats.std[key])
    obs = {"obs/joint_pos": _small(2)["obs/joint_pos"][0], "obs/gripper": np.float32(0.02), "instruction": "x"}
    out = again.observation(obs)
    expected = (obs["obs/joint_pos"] - stats.mean["obs/joint_pos"]) / stats.std["obs/joint_pos"]
    assert np.allclose(out["obs/joint_pos"], expected) and out["instruction"] == "x"
    a = torch.randn(4, 5, 7)
    assert torch.allclose(again.normalize_action(again.action(a)), a, atol=1e-5)
    assert np.allclose(again.action(np.zeros(7, np.float32)), stats.mean["action"])


def test_normalizer_refuses_missing_or_tampered_files(tmp_path):
    with pytest.raises(ValueError, match="has no processor.safetensors"):
        Normalizer.load(tmp_path)
    Normalizer(compute_stats([_small(0)])).save(tmp_path)
    from safetensors.numpy import load_file, save_file

    tensors = load_file(str(tmp_path / "processor.safetensors"))
    tensors["std/action"] = np.zeros(7, np.float32)  # a std of zero would divide by zero at deployment
    save_file(tensors, str(tmp_path / "processor.safetensors"))
    with pytest.raises(ValueError, match="positive std"):
        Normalizer.load(tmp_path)
    with pytest.raises(ValueError, match="stats must be a NormStats"):
        Normalizer({"mean": 0})


@pytest.mark.parametrize("engine, task", [("mujoco", "peg_in_hole"), ("mujoco", "tool_stabilization"),
                                          ("pybullet", "usb_insert")])
def test_expert_through_the_harness_succeeds_where_generation_did(engine, task):
    seed = attempt_seed(0, task, 0)
    _, meta = run_expert_episode(task, seed, SMOKE, engine=engine, render=False)
    trial, frames = run_trial(make_policy("expert", "smoke"), task, seed, SMOKE, engine=engine, record=True)
    assert meta["success"] and trial.success and trial.failure == ""
    assert trial.steps == meta["steps"]  # ends where the demonstration ended
    assert frames["obs/tactile_rgb"].shape == (trial.steps + 1, 2, *SMOKE.sim.tactile_hw, 3)


class NaNPolicy(ExpertPolicy):
    """The expert, except that its tenth action is NaN."""

    def select_action(self, obs):
        self.calls = getattr(self, "calls", 0) + 1
        action = super().select_action(obs)
        return action * np.nan if self.calls == 10 else action


def test_a_non_finite_action_ends_the_trial_as_a_recorded_failure():
    policy = NaNPolicy(make_policy("expert", "smoke").config)
    trial, _ = run_trial(policy, "gear_assembly", 5, SMOKE)
    assert not trial.success and trial.failure == "non_finite_action" and trial.steps == 9
    assert trial.failure in FAILURES


def test_harness_rejects_bad_arguments():
    with pytest.raises(ValueError, match="task must be one of"):
        run_trial(make_policy("expert", "smoke"), "stacking", 0, SMOKE)
    with pytest.raises(ValueError, match="policy must be a dtlib.policies.Policy"):
        run_trial(object(), "peg_in_hole", 0, SMOKE)
    with pytest.raises(ValueError, match="engine must be one of"):
        run_trial(make_policy("expert", "smoke"), "peg_in_hole", 0, SMOKE, engine="isaac")


def test_the_fixture_estimate_error_is_seeded_and_validated():
    from dtlib.policies.expert import ExpertConfig, fixture_offset
    from dtlib.sim.expert import Expert

    assert np.array_equal(fixture_offset(3, 0.0), np.zeros(2))
    assert np.array_equal(fixture_offset(3, 2.0), fixture_offset(3, 2.0))
    assert not np.array_equal(fixture_offset(3, 2.0), fixture_offset(4, 2.0))
    offsets = np.array([fixture_offset(s, 2.0) for s in range(400)])
    assert abs(offsets.std() - 0.002) < 0.0002  # σ in metres
    with pytest.raises(ValueError, match="fixture_sigma_mm must be a finite number >= 0"):
        ExpertConfig(fixture_sigma_mm=-1.0)
    with pytest.raises(ValueError, match="fixture_offset must be two finite numbers"):
        Expert(None, None, fixture_offset=(0.0, float("nan")))


def test_the_expert_plans_on_its_estimate_of_the_fixture():
    from dtlib.sim.expert import Expert
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import sample_episode

    backend = get_backend("mujoco", SMOKE)
    backend.render_enabled = False
    spec = sample_episode("peg_in_hole", 11)
    backend.reset(spec)
    exact, off = Expert(backend, spec), Expert(backend, spec, fixture_offset=(0.003, -0.001))
    true = backend.object_pose(spec.variant.fixture.name)
    assert np.allclose(off.fixture_pose()[:3, 3] - true[:3, 3], [0.003, -0.001, 0.0])
    assert np.allclose(off.obj_goal(0.01)[:3, 3] - exact.obj_goal(0.01)[:3, 3], [0.003, -0.001, 0.0])
    backend.render_enabled = True

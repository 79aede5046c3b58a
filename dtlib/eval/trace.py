"""A learned policy's rollout as an episode, with Think–Dream–Act's two chunks at every step (issue 18: the viewer
shows a trained policy).

`policy_episode` rolls a policy out exactly as closed-loop evaluation does (`dtlib.eval.closed_loop._Episode`: the
same observer, IK, physics, success test and failure taxonomy) and records what the episode contract
(`dtlib.data.episode.SCHEMA`) holds, the observation fields plus the executed action and the privileged poses
(for drawing the scene), so the viewer reads it like a dataset episode (`dtlib.viewer.app.load_episode`). For
`TDAPolicy` variants it also records, at every control step and from that step's observation, the chunk of the
THINK pass (H_null: ``model.act(dream=False)``) and of the ACT pass after the dream (``dream=True``): draft and
final of §3.2. Variants that do not dream record their one chunk as both; the baselines (Diffusion Policy, the
flow head) have neither pass and record none. These are extra model passes for the viewer; the policy acts on
its own queries, as in evaluation.

    python -m dtlib view --policy data/cpu/policies/full --task peg_in_hole --seed 100000
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dtlib.core.config import Preset
from dtlib.core.se3 import pose7
from dtlib.data.dataset import chunk_as_deltas
from dtlib.eval.closed_loop import _checked, _Episode
from dtlib.policies.base import Policy
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import in_hand_offset, inv

OBS_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/tactile_depth", "obs/tactile_shear",
            "obs/joint_pos", "obs/ee_pose", "obs/gripper", "obs/sensor_pose", "obs/box_wrist", "obs/box_tpv")


def tda_chunks(policy: Any, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(draft, final) chunks (H, 7) of Δ-poses of a `TDAPolicy` for one observation (module docstring); absolute
    targets (`ModelConfig.action_targets`) come as the Δ chain from the flange pose that visits them."""
    batch = policy.observation_batch(obs)
    mode = policy.model_cfg.action_targets  # absolute targets are drawn as the Δ chain that visits them

    def deltas(chunk: np.ndarray) -> np.ndarray:
        return chunk_as_deltas(chunk, obs["obs/ee_pose"], mode)

    draft = deltas(policy.chunks_of_batch(batch, dream=False)[0])
    return draft, (deltas(policy.chunks_of_batch(batch)[0]) if policy.dreams else draft)


def policy_episode(policy: Policy, task: str, seed: int, preset: Preset | str = "cpu", engine: str = "mujoco"
                   ) -> tuple[dict[str, np.ndarray], dict[str, Any], tuple[np.ndarray, np.ndarray] | None]:
    """Roll `policy` out for one seed; returns (arrays, attrs) in the episode contract and, for a `TDAPolicy`
    that is not a baseline, the draft and final chunks of every step, each (T, H, 7) (else None;
    `dtlib.viewer.TDAChunks` takes them). attrs carry the trial's success and failure cause."""
    from dtlib.policies.tda import BASELINES, TDAPolicy

    preset = _checked(policy, task, preset)
    ep = _Episode(policy, task, seed, preset, engine, get_backend(engine, preset), record=False, render=True)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in (*OBS_KEYS, "action", "privileged/object_pose",
                                                       "privileged/in_hand_offset", "privileged/contact_force")}
    drafts, finals = [], []
    traced = isinstance(policy, TDAPolicy) and policy.name not in BASELINES  # the baselines do not think or dream
    while not ep.done:
        obs = ep.observe()
        if traced:
            d, f = tda_chunks(policy, obs)
            drafts.append(d)
            finals.append(f)
        try:
            action = policy.select_action(obs)
        except ValueError as err:
            action = err
        ep.apply(action)
        if len(ep.oks) > len(rec["action"]):  # the step was executed: keep it
            for k in OBS_KEYS:
                rec[k].append(np.asarray(obs[k]))
            rec["action"].append(np.asarray(action, np.float32))
            rec["privileged/object_pose"].append(np.stack([pose7(ep._T_held), pose7(ep._T_fix)]))
            T_flange = ep.backend.flange_pose()
            rec["privileged/in_hand_offset"].append(in_hand_offset(ep.spec.variant, inv(T_flange) @ ep._T_held))
            rec["privileged/contact_force"].append(np.asarray(ep.raw["contact_force"]))
        elif traced:
            drafts.pop()
            finals.pop()
    trial, _ = ep.result()
    if not rec["action"]:
        raise ValueError(f"policy {policy.name!r} ended {task} seed {seed} before its first step ({trial.failure})")
    arrays = {k: np.stack(v).astype(np.uint8 if k.endswith("rgb") else np.float32) for k, v in rec.items()}
    attrs = {"task": task, "engine": engine, "seed": int(seed), "success": bool(trial.success),
             "instruction": ep.spec.variant.instruction, "preset": preset.name, "variant": ep.spec.variant.name,
             "control_hz": float(preset.sim.control_hz), "physics_dt": float(ep.backend.physics_dt),
             "policy": policy.name, "failure": trial.failure}
    return arrays, attrs, ((np.stack(drafts), np.stack(finals)) if traced else None)

"""Closed-loop trials: a `Policy` drives a twin through the per-step observer (§4.2, App. E).

One trial is one task, one seed, one engine. At each control step t, exactly as data generation does
(`dtlib.sim.rollout`): the observer renders what the policy sees (`dtlib.sim.observer.Observer`), the task's
geometric test is evaluated on the state at t (`dtlib.sim.tasks.step_ok`), the policy returns its action,
the action becomes a flange target (`dtlib.sim.expert.target_from_action`), IK solves it and the physics
steps. A trial runs for ``preset.sim.max_steps`` control steps, or until a scripted policy reports
`episode_done` (the expert's plan ended: where generation ends a demonstration). It succeeds when the test
holds over the task's final window (`dtlib.sim.tasks.success_window`), the rule that labels demonstrations.

Every failed trial gets one cause from `FAILURES`, checked in this order:

| cause | meaning |
|---|---|
| `non_finite_action` | the policy returned NaN/inf or a wrong shape; the trial stops at once |
| `unreachable` | IK could not reach the commanded flange pose (2 mm / 2° after a long retry) |
| `dropped` | the held object left the hand (> `DROP_M` from where it was grasped) |
| `tool_fell` | stabilization: the pen tilted past twice its bound at the end |
| `jammed` | the held object pressed on the fixture with more than `JAM_FORCE_N` in the final window |
| `misaligned` | the object ended near the fixture (within `NEAR_M`) but failed the test: off-axis or tilted |
| `timeout` | none of the above: the policy ran out of steps before completing the task |
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dtlib.core.config import Preset, get_preset
from dtlib.policies.base import Policy, check_action
from dtlib.sim.expert import solve_ik, target_from_action
from dtlib.sim.observer import EpisodeContext, Observer
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import check_task, inv, sample_episode, step_ok, success_window, tilt_of

FAILURES = ("non_finite_action", "unreachable", "dropped", "tool_fell", "jammed", "misaligned", "timeout")
DROP_M = 0.02  # m the held object may move in the hand before it counts as dropped
JAM_FORCE_N = 30.0  # N of object–fixture normal force that counts as jamming
NEAR_M = 0.01  # m from the fixture within which a failed insertion counts as misaligned rather than a timeout


@dataclass(frozen=True)
class Trial:
    """One closed-loop trial's outcome (one row of a results CSV)."""

    engine: str  # "mujoco" or "pybullet"
    task: str  # task name
    seed: int  # episode seed (task sample and sensor noise)
    policy: str  # registry name of the policy
    success: bool  # the labelling rule held over the final window
    steps: int  # control steps run
    failure: str  # "" on success, else one of FAILURES
    wall_s: float  # seconds the trial took

    def as_row(self) -> dict[str, Any]:
        return asdict(self)


def failure_cause(task: str, oks: list[bool], in_hand_drift: float, tilt_end: float, tilt_bound: float,
                  support_end: float, distance_end: float) -> str:
    """The cause of a failed trial from its final state (the table of the module docstring)."""
    if in_hand_drift > DROP_M:
        return "dropped"
    if task == "tool_stabilization" and tilt_end > 2 * tilt_bound:
        return "tool_fell"
    if support_end > JAM_FORCE_N:
        return "jammed"
    if distance_end < NEAR_M:
        return "misaligned"
    return "timeout"


def run_trial(policy: Policy, task: str, seed: int, preset: Preset | str = "cpu", engine: str = "mujoco",
              record: bool = False, render: bool = True) -> tuple[Trial, dict[str, np.ndarray] | None]:
    """Roll `policy` out for one seed (module docstring); with `record`, also the frames it saw
    (``obs/tpv_rgb``, ``obs/wrist_rgb``, ``obs/tactile_rgb`` per step) for videos. `render=False` skips images
    and touch (physics and proprioception only): for policies that read neither, i.e. the expert."""
    check_task(task)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or a preset name, got {preset!r}")
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a dtlib.policies.Policy, got {type(policy).__name__}")
    t0 = time.perf_counter()
    backend = get_backend(engine, preset)
    backend.render_enabled = bool(render)
    spec = sample_episode(task, seed)
    backend.reset(spec)
    observer = Observer(backend, preset)
    observer.reset(spec, seed)
    policy.reset(EpisodeContext(spec=spec, backend=backend, preset=preset, seed=int(seed)))
    held, fixture = spec.variant.held.name, spec.variant.fixture.name
    T_grasp = inv(backend.flange_pose()) @ backend.object_pose(held)
    frames: dict[str, list[np.ndarray]] = {"obs/tpv_rgb": [], "obs/wrist_rgb": [], "obs/tactile_rgb": []}
    oks: list[bool] = []
    supports: list[float] = []
    failure = ""
    for t in range(preset.sim.max_steps):
        obs, _ = observer.observe()
        if record and render:
            for key in frames:
                frames[key].append(obs[key])
        T_held, T_fix = backend.object_pose(held), backend.object_pose(fixture)
        support = backend.support_force()
        try:
            action = check_action(policy.select_action(obs), policy.name)
        except ValueError:
            failure = "non_finite_action"
            break
        if getattr(policy, "episode_done", False):
            break
        oks.append(step_ok(spec, T_held, T_fix, support if task == "tool_stabilization" else 0.0))
        supports.append(support)
        T_flange = backend.flange_pose()
        T_cmd, opening = target_from_action(action, T_flange)
        q = backend.joint_pos()
        q_target, ok, _ = solve_ik(backend, T_cmd, q)
        if not ok:
            q_target, ok, _ = solve_ik(backend, T_cmd, q, iters=300, damping=0.005)
        if not ok:
            failure = "unreachable"
            break
        backend.step(q_target, opening, t)
    success = not failure and success_window(task, oks)
    if not success and not failure:
        T_flange, T_held, T_fix = backend.flange_pose(), backend.object_pose(held), backend.object_pose(fixture)
        drift = float(np.linalg.norm((inv(T_flange) @ T_held)[:3, 3] - T_grasp[:3, 3]))
        window = supports[-10:] or [0.0]
        distance = float(np.linalg.norm(T_held[:3, 3] - T_fix[:3, 3]))
        failure = failure_cause(task, oks, drift, tilt_of(T_fix), spec.variant.insert_depth, float(np.median(window)),
                                distance)
    trial = Trial(engine=engine, task=task, seed=int(seed), policy=policy.name, success=bool(success),
                  steps=len(oks), failure=failure, wall_s=round(time.perf_counter() - t0, 3))
    return trial, ({k: np.stack(v) for k, v in frames.items() if v} if record else None)

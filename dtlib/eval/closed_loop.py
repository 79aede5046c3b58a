"""Closed-loop trials: a `Policy` drives a twin through the per-step observer (§4.2, App. E).

One trial is one task, one seed, one engine. At each control step t, exactly as data generation does
(`dtlib.sim.rollout`): the observer renders what the policy sees (`dtlib.sim.observer.Observer`), the task's
geometric test is evaluated on the state at t (`dtlib.sim.tasks.step_ok`), the policy returns its action,
the action becomes a flange target (`dtlib.sim.expert.target_from_action`), IK solves it and the physics
steps. A trial runs for ``preset.sim.max_steps`` control steps, or until a scripted policy reports
`episode_done` (the expert's plan ended: where generation ends a demonstration). The twin renders touch with the
gel model the policy's demonstrations were made with (`deployed_preset`). It succeeds when the test
holds over the task's final window (`dtlib.sim.tasks.success_window`), the rule that labels demonstrations.

Every failed trial gets one cause from `FAILURES`, checked in this order:

| cause | meaning |
|---|---|
| `non_finite_action` | the policy returned NaN/inf or a wrong shape; the trial stops at once |
| `unreachable` | IK could not reach the commanded flange pose (2 mm / 2° after a long retry) |
| `released` | the gripper ended open (wider than the grasp by `RELEASE_M`) with the object left away from the fit |
| `dropped` | the held object left the closed hand (> `DROP_M` from where it was grasped) |
| `tool_fell` | stabilization: the pen tilted past twice its bound at the end |
| `jammed` | the held object pressed on the fixture with more than `JAM_FORCE_N` in the final window |
| `misaligned` | the object ended near the fixture (within `NEAR_M`) but failed the test: off-axis or tilted, held or
  let go there |
| `timeout` | none of the above: the policy ran out of steps before completing the task |
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dtlib.core.config import Preset, gel_model, get_preset, with_gel
from dtlib.policies.base import Policy, check_action
from dtlib.sim.expert import solve_ik, target_from_action
from dtlib.sim.observer import EpisodeContext, Observer
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import check_task, inv, sample_episode, step_ok, success_window, tilt_of

FAILURES = ("non_finite_action", "unreachable", "released", "dropped", "tool_fell", "jammed", "misaligned", "timeout")
DROP_M = 0.02  # m the held object may move in the hand before it counts as dropped
RELEASE_M = 0.004  # m the final opening may exceed the grasp's width before the gripper counts as opened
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
                  support_end: float, distance_end: float, opened: bool = False) -> str:
    """The cause of a failed trial from its final state (the table of the module docstring). `opened`: the
    gripper ended open, so an object away from the hand was let go rather than lost from a closed grasp."""
    if in_hand_drift > DROP_M:
        if not opened:
            return "dropped"
        if distance_end >= NEAR_M:
            return "released"
    if task == "tool_stabilization" and tilt_end > 2 * tilt_bound:
        return "tool_fell"
    if support_end > JAM_FORCE_N:
        return "jammed"
    if distance_end < NEAR_M:
        return "misaligned"
    return "timeout"


class _Episode:
    """One trial in progress on one backend: `observe` the step, `apply` the policy's action, `result` at the end
    (the loop of `run_trial`, split so that `run_trials` can step several side by side)."""

    def __init__(self, policy: Policy, task: str, seed: int, preset: Preset, engine: str, backend: Any,
                 record: bool, render: bool):
        self.t0 = time.perf_counter()
        self.policy, self.task, self.seed, self.preset, self.engine = policy, task, int(seed), preset, engine
        self.backend, self.record, self.render = backend, bool(record), bool(render)
        backend.render_enabled = self.render
        self.spec = spec = sample_episode(task, seed)
        backend.reset(spec)
        self.observer = Observer(backend, preset)
        self.observer.reset(spec, seed)
        policy.reset(EpisodeContext(spec=spec, backend=backend, preset=preset, seed=int(seed)))
        self.held, self.fixture = spec.variant.held.name, spec.variant.fixture.name
        self.T_grasp = inv(backend.flange_pose()) @ backend.object_pose(self.held)
        self.frames: dict[str, list[np.ndarray]] = {"obs/tpv_rgb": [], "obs/wrist_rgb": [], "obs/tactile_rgb": []}
        self.oks: list[bool] = []
        self.supports: list[float] = []
        self.failure = ""
        self.t = 0
        self.done = preset.sim.max_steps <= 0

    def observe(self) -> dict[str, Any]:
        """What the policy sees at this step (and the state the step's test reads)."""
        obs, self.raw = self.observer.observe()  # raw: the twin's measurements behind obs (contact force, ...)
        if self.record and self.render:
            for key in self.frames:
                self.frames[key].append(obs[key])
        self._T_held, self._T_fix = self.backend.object_pose(self.held), self.backend.object_pose(self.fixture)
        self._support = self.backend.support_force()
        return obs

    def apply(self, action: Any) -> None:
        """Check `action` (or the exception the policy raised), score the step, move the twin one control step."""
        backend = self.backend
        try:
            if isinstance(action, Exception):
                raise action
            action = check_action(action, self.policy.name)
        except ValueError:
            self.failure, self.done = "non_finite_action", True
            return
        if getattr(self.policy, "episode_done", False):
            self.done = True
            return
        self.oks.append(step_ok(self.spec, self._T_held, self._T_fix,
                                self._support if self.task == "tool_stabilization" else 0.0))
        self.supports.append(self._support)
        T_cmd, opening = target_from_action(action, backend.flange_pose())
        q = backend.joint_pos()
        q_target, ok, _ = solve_ik(backend, T_cmd, q)
        if not ok:
            q_target, ok, _ = solve_ik(backend, T_cmd, q, iters=300, damping=0.005)
        if not ok:
            self.failure, self.done = "unreachable", True
            return
        backend.step(q_target, opening, self.t)
        self.t += 1
        self.done = self.t >= self.preset.sim.max_steps

    def result(self) -> tuple[Trial, dict[str, np.ndarray] | None]:
        backend, task = self.backend, self.task
        success = not self.failure and success_window(task, self.oks)
        failure = self.failure
        if not success and not failure:
            T_flange, T_held = backend.flange_pose(), backend.object_pose(self.held)
            T_fix = backend.object_pose(self.fixture)
            drift = float(np.linalg.norm((inv(T_flange) @ T_held)[:3, 3] - self.T_grasp[:3, 3]))
            window = self.supports[-10:] or [0.0]
            distance = float(np.linalg.norm(T_held[:3, 3] - T_fix[:3, 3]))
            opened = backend.gripper_opening() > self.spec.variant.grip_width + RELEASE_M
            failure = failure_cause(task, self.oks, drift, tilt_of(T_fix), self.spec.variant.insert_depth,
                                    float(np.median(window)), distance, opened)
        trial = Trial(engine=self.engine, task=task, seed=self.seed, policy=self.policy.name, success=bool(success),
                      steps=len(self.oks), failure=failure, wall_s=round(time.perf_counter() - self.t0, 3))
        return trial, ({k: np.stack(v) for k, v in self.frames.items() if v} if self.record else None)


def deployed_preset(policy: Any, preset: Preset) -> Preset:
    """`preset` with the gel model the policy was trained on (``provenance["gel"]``, recorded by
    `dtlib.train.policy.train_policy` from its episodes): a policy sees touch rendered as in its demonstrations."""
    gel = (getattr(policy, "provenance", None) or {}).get("gel")
    return with_gel(preset, gel) if gel is not None and gel != gel_model(preset.sim) else preset


def _checked(policy: Any, task: str, preset: Preset | str) -> Preset:
    check_task(task)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or a preset name, got {preset!r}")
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a dtlib.policies.Policy, got {type(policy).__name__}")
    return deployed_preset(policy, preset)


def run_trial(policy: Policy, task: str, seed: int, preset: Preset | str = "cpu", engine: str = "mujoco",
              record: bool = False, render: bool = True) -> tuple[Trial, dict[str, np.ndarray] | None]:
    """Roll `policy` out for one seed (module docstring); with `record`, also the frames it saw
    (``obs/tpv_rgb``, ``obs/wrist_rgb``, ``obs/tactile_rgb`` per step) for videos. `render=False` skips images
    and touch (physics and proprioception only): for policies that read neither, i.e. the expert."""
    preset = _checked(policy, task, preset)
    episode = _Episode(policy, task, seed, preset, engine, get_backend(engine, preset), record, render)
    while not episode.done:
        obs = episode.observe()
        try:
            action = policy.select_action(obs)
        except ValueError as err:
            action = err
        episode.apply(action)
    return episode.result()


def batched_actions(policies: Sequence[Policy], observations: Sequence[dict[str, Any]]) -> list[Any]:
    """This step's action of each policy for its observation, the model queries of all of them in ONE pass when
    they are forks of one learned policy (`TDAPolicy.needs_chunk` / `predict_chunks` / `act_on_chunk`); a policy's
    ValueError (e.g. a non-finite action) is returned in its place."""
    out: list[Any] = [None] * len(policies)
    lead = policies[0] if policies else None
    if lead is not None and all(hasattr(p, "needs_chunk") and p.model is lead.model for p in policies):
        query = [i for i, p in enumerate(policies) if p.needs_chunk()]
        forks, seen = [policies[i] for i in query], [observations[i] for i in query]
        chunks = dict(zip(query, lead.predict_chunks_for(forks, seen), strict=True)) if query else {}
        for i, p in enumerate(policies):
            try:
                out[i] = p.act_on_chunk(chunks.get(i), observations[i])
            except ValueError as err:
                out[i] = err
            p.observe(observations[i])
        return out
    for i, (p, obs) in enumerate(zip(policies, observations, strict=True)):
        try:
            out[i] = p.select_action(obs)
        except ValueError as err:
            out[i] = err
    return out


def run_trials(policy: Policy, jobs: Sequence[tuple[str, int]], preset: Preset | str = "cpu", engine: str = "mujoco",
               envs: int = 4, render: bool = True,
               on_result: Callable[[int, Trial], None] | None = None) -> list[Trial]:
    """`run_trial` of every (task, seed) of `jobs`, `envs` episodes side by side in this process (each on its own
    backend, `get_backend(..., slot=i)`, and its own `Policy.fork`), the learned policy's queries batched into one
    model pass per control step (`batched_actions`). A slot that finishes starts the next job. Returns the trials in
    the order of `jobs`; `on_result(index, trial)` is called as each one ends. With ``envs=1`` every trial is
    `run_trial`'s; with more, a learned policy's actions differ from it by float rounding (batched matrix products),
    which a contact-rich rollout may amplify."""
    if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
        raise ValueError(f"envs must be an integer >= 1, got {envs!r}")
    jobs = list(jobs)
    for task, _ in jobs:
        preset = _checked(policy, task, preset)
    if not jobs:
        return []
    slots = min(envs, len(jobs))
    forks = [policy] + [policy.fork() for _ in range(slots - 1)]
    results: list[Trial | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))
    active: dict[int, tuple[int, _Episode]] = {}

    def start(slot: int) -> None:
        while pending:
            j = pending.pop(0)
            task, seed = jobs[j]
            episode = _Episode(forks[slot], task, seed, preset, engine, get_backend(engine, preset, slot), False,
                               render)
            if not episode.done:
                active[slot] = (j, episode)
                return
            finish(j, episode)

    def finish(j: int, episode: _Episode) -> None:
        trial, _ = episode.result()
        results[j] = trial
        if on_result is not None:
            on_result(j, trial)

    for slot in range(slots):
        start(slot)
    while active:
        order = sorted(active)
        observations = [active[s][1].observe() for s in order]
        actions = batched_actions([forks[s] for s in order], observations)
        for s, action in zip(order, actions, strict=True):
            j, episode = active[s]
            episode.apply(action)
            if episode.done:
                del active[s]
                finish(j, episode)
                start(s)
    return [r for r in results if r is not None]

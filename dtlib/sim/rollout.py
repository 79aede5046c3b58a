"""Expert rollouts: expert + simulator twin + observations → one episode's arrays (App. A.2–A.4).

`run_expert_episode(task, seed, preset, engine="mujoco") -> (arrays | None, meta)` is the contract
`dtlib.data.generate` builds the dataset on (docs/CONTRACTS.md): `arrays` are keyed by the HDF5 paths of
`dtlib.data.episode.SCHEMA`; `meta` holds the file attributes plus ``failure_reason`` and ``steps``.

Per control step ``t`` (30 Hz): the observer (`dtlib.sim.observer.Observer`, shared with closed-loop
evaluation) turns the twin's state into what a policy sees — TPV + wrist RGB, both indentation maps and
shear fields, both tactile images rendered now, the sensor boxes, proprioception — then the expert gives
the next flange target and gripper opening, the action is recorded (`dtlib.sim.expert.action_from`), IK is
solved and the physics stepped. The episode ends when the expert's plan ends or at
``preset.sim.max_steps``. Only successful episodes return arrays: the task's geometric test
(`dtlib.sim.tasks.step_ok`) must hold over its final window (`dtlib.sim.tasks.success_window`); an IK
failure, a non-finite value or a missing modality at any step discards the episode (App. A.4).

The tactile RGB is rendered by `dtlib.tactile` (Taxim-style optics over our gel field) once the episode
is known to be kept: the observer records the float32 maps the twin measured (``Observer(..., tactile=False)``)
and `dtlib.sim.observer.tactile_rgb` renders the whole sequence at the end, with the "real" twin's drift and
read noise continuing through it, which gives the bytes the observer renders step by step in closed-loop
evaluation (tests/test_observer.py) and skips the images of discarded episodes. A broken optics module raises
instead of writing placeholder images. The files store the maps as float16, so stored maps re-render to the
same images up to that rounding.

The returned arrays are views of the episode's recording buffers (preallocated for ``max_steps``, trimmed to
the steps taken), not copies: each call records into buffers of its own.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dtlib.core.config import Preset, get_preset, sim_record
from dtlib.core.se3 import pose7
from dtlib.sim import mjcf
from dtlib.sim.dart import DartNoise
from dtlib.sim.expert import APPROACH_SALT, Expert, action_from, fixture_offset, solve_ik
from dtlib.sim.observer import Observer, tactile_rgb
from dtlib.sim.tasks import check_task, in_hand_offset, inv, sample_episode, step_ok, success_window

ENGINES = ("mujoco", "pybullet")
_BACKENDS: dict[tuple, Any] = {}


def get_backend(engine: str, preset: Preset, slot: int = 0):
    """A cached backend of `engine` at the preset's resolutions (models compile once per process). `slot` > 0 gives
    another, independent instance (its own model, data and renderer): batched evaluation steps several episodes
    side by side (`dtlib.eval.closed_loop.run_trials`); slot 0 is the one every other caller shares. The backend's
    gel model (`elastic_shear`, `elastic_normal`) is set from `preset` on every call."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if isinstance(slot, bool) or not isinstance(slot, int) or slot < 0:
        raise ValueError(f"slot must be an integer >= 0, got {slot!r}")
    key = (engine, preset.sim.image_hw, preset.sim.tactile_hw, preset.sim.control_hz, preset.sim.mujoco_dt)
    if engine == "pybullet":  # the "real" twin (dtlib.sim.pybullet_twin)
        key = key[:4] + (preset.sim.pybullet_dt,)
    key = key + ((slot,) if slot else ())
    if key not in _BACKENDS and engine == "pybullet":
        from dtlib.sim.pybullet_twin import PybulletBackend

        _BACKENDS[key] = PybulletBackend(preset.sim.image_hw, preset.sim.tactile_hw, preset.sim.control_hz,
                                         preset.sim.pybullet_dt)
    if key not in _BACKENDS:
        from dtlib.sim.mujoco_twin import MujocoBackend

        opts = mjcf.MjcfOptions(timestep=preset.sim.mujoco_dt)
        _BACKENDS[key] = MujocoBackend(preset.sim.image_hw, preset.sim.tactile_hw, preset.sim.control_hz, opts)
    backend = _BACKENDS[key]
    backend.elastic_shear = bool(preset.sim.gel_elastic_shear)  # the gel model is the preset's, whoever cached it
    backend.elastic_normal = bool(preset.sim.gel_elastic_normal)
    return backend


def expert_estimate(preset: Preset, seed: int) -> dict[str, Any]:
    """The `Expert` arguments of the preset's fixture estimate (`SimConfig.expert_far_sigma_mm`,
    `expert_near_sigma_mm`, `expert_search`): {} for the exact expert, else the episode's seeded errors."""
    sim = preset.sim
    if not (sim.expert_far_sigma_mm or sim.expert_near_sigma_mm or sim.expert_search):
        return {}
    return {"fixture_offset": fixture_offset(seed, sim.expert_far_sigma_mm),
            "approach_offset": fixture_offset(seed, sim.expert_near_sigma_mm, APPROACH_SALT),
            "search": bool(sim.expert_search), "touch": bool(sim.expert_touch)}


def run_expert_episode(task: str, seed: int, preset: Preset | str, engine: str = "mujoco",
                       render: bool = True, in_hand_aware: bool = True,
                       keep_failed: bool = False) -> tuple[dict[str, np.ndarray] | None, dict[str, Any]]:
    """Roll the privileged expert out for one seed; arrays only when the episode succeeded.

    `render=False` skips images and maps (physics + expert only, for quick success-rate checks):
    arrays are then always None. `in_hand_aware=False` runs the blind expert (`dtlib.sim.expert.Expert`);
    `keep_failed=True` returns the arrays of a failed episode too (for figures; never for datasets).
    """
    check_task(task)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or a preset name, got {preset!r}")
    backend = get_backend(engine, preset)
    backend.render_enabled = bool(render)
    spec = sample_episode(task, seed)
    meta: dict[str, Any] = {
        "task": task, "engine": engine, "seed": int(seed), "success": False,
        "instruction": spec.variant.instruction, "preset": preset.name, "variant": spec.variant.name,
        "control_hz": float(preset.sim.control_hz), "physics_dt": float(backend.physics_dt),
        "failure_reason": "", "steps": 0, "dart_sigma_mm": float(preset.sim.dart_sigma_mm),
        **sim_record(preset.sim),
    }
    t0 = time.perf_counter()
    try:
        backend.reset(spec)
    except RuntimeError as err:
        meta["failure_reason"] = f"reset: {err}"
        return None, meta
    H, W = preset.sim.image_hw
    observer = Observer(backend, preset, tactile=False)  # tactile RGB: rendered at the end
    observer.reset(spec, seed)
    expert = Expert(backend, spec, preset.sim.control_hz, in_hand_aware=in_hand_aware, **expert_estimate(preset, seed))
    plan = expert.plan()
    dart = DartNoise(seed, preset.sim.dart_sigma_mm, preset.sim.dart_tau_s, preset.sim.control_hz)
    h, w = preset.sim.tactile_hw
    shapes = {  # preallocated for max_steps, trimmed at the end (no per-step allocation)
        "obs/joint_pos": (6,), "obs/ee_pose": (7,), "obs/gripper": (), "obs/sensor_pose": (2, 4, 4),
        "action": (7,), "privileged/object_pose": (2, 7), "privileged/in_hand_offset": (3,),
        "privileged/contact_force": (2,), "privileged/command_offset": (2,),
    }
    if render:
        shapes.update({"obs/tpv_rgb": (H, W, 3), "obs/wrist_rgb": (H, W, 3), "obs/tactile_depth": (2, h, w),
                       "obs/tactile_shear": (2, h, w, 2), "obs/box_wrist": (2, 5), "obs/box_tpv": (2, 5)})
    n_max = preset.sim.max_steps
    rec = {k: np.zeros((n_max,) + shape, dtype=np.uint8 if k.endswith("rgb") else np.float32)
           for k, shape in shapes.items()}
    oks: list[bool] = []
    phases: list[str] = []
    held, fixture = spec.variant.held.name, spec.variant.fixture.name
    failure = ""
    for t in range(preset.sim.max_steps):
        obs, raw = observer.observe()
        try:
            T_cmd, opening = next(plan)
        except StopIteration:
            break
        T_flange = backend.flange_pose()
        T_held, T_fix = backend.object_pose(held), backend.object_pose(fixture)
        for key in rec:
            if key in obs:
                rec[key][t] = obs[key]
        q = backend.joint_pos()
        rec["action"][t] = action_from(T_cmd, T_flange, opening)
        rec["privileged/object_pose"][t] = (pose7(T_held), pose7(T_fix))
        rec["privileged/in_hand_offset"][t] = in_hand_offset(spec.variant, inv(T_flange) @ T_held)
        rec["privileged/contact_force"][t] = raw["contact_force"]
        support = backend.support_force() if spec.variant.task == "tool_stabilization" else 0.0
        oks.append(step_ok(spec, T_held, T_fix, support))
        phases.append(expert.phase)
        T_exec = dart.executed(T_cmd, expert.phase)  # the recorded action stays the expert's clean one
        rec["privileged/command_offset"][t] = T_exec[:2, 3] - T_cmd[:2, 3]
        q_target, ok, (pe, re) = solve_ik(backend, T_exec, q)
        if not ok:  # rare: retry longer with less damping before declaring the step unreachable
            q_target, ok, (pe, re) = solve_ik(backend, T_exec, q, iters=300, damping=0.005)
        if not ok:
            failure = f"ik: {pe * 1000:.1f} mm / {np.degrees(re):.1f} deg at step {t} ({expert.phase})"
            break
        backend.step(q_target, opening, t)
    steps = len(oks)
    meta["steps"] = steps
    meta["wall_s"] = round(time.perf_counter() - t0, 3)
    success = not failure and success_window(task, oks)
    if not success:
        if not failure:
            failure = ("max_steps" if steps >= preset.sim.max_steps else
                       f"success test failed (last phase {phases[-1] if phases else 'none'})")
        meta["failure_reason"] = failure
        if not (keep_failed and render and steps):
            return None, meta
    meta["success"] = success
    if not render:
        return None, meta
    arrays = {k: v[:steps] for k, v in rec.items()}  # views: the buffers are this call's own
    meta["tactile_optics"] = "dtlib.tactile"
    bad = next((k for k, a in arrays.items() if a.dtype.kind == "f" and not np.isfinite(a).all()), None)
    if bad is not None:
        meta["success"], meta["failure_reason"] = False, f"non-finite values in {bad}"
        if not keep_failed:
            return None, meta
        arrays["obs/tactile_rgb"] = np.zeros((steps, 2, h, w, 3), np.uint8)  # the optics refuse such maps
        return arrays, meta
    arrays["obs/tactile_rgb"] = tactile_rgb(arrays["obs/tactile_depth"], arrays["obs/tactile_shear"],
                                            observer.noise, seed)
    meta["wall_s"] = round(time.perf_counter() - t0, 3)
    return arrays, meta

"""Expert rollouts: expert + simulator twin + observations → one episode's arrays (App. A.2–A.4).

`run_expert_episode(task, seed, preset, engine="mujoco") -> (arrays | None, meta)` is the contract
`dtlib.generate` builds the dataset on (docs/CONTRACTS.md): `arrays` are keyed by the HDF5 paths of
`dtlib.episode.SCHEMA`; `meta` holds the file attributes plus ``failure_reason`` and ``steps``.

Per control step ``t`` (30 Hz): observe (TPV + wrist RGB, both indentation maps and shear fields,
pad forces), compute the sensor boxes in both images (`dtlib.camera.sensor_box` on the measured
sensor poses), ask the expert for the next flange target and gripper opening, record the action
(`dtlib.expert.action_from`), solve IK and step the physics. The episode ends when the expert's plan
ends or at ``preset.sim.max_steps``. Only successful episodes return arrays: the task's geometric
test (`dtlib.tasks.step_ok`) must hold over its final window (`dtlib.tasks.success_window`); an
IK failure, a non-finite value or a missing modality at any step discards the episode (App. A.4).

Tactile RGB: rendered from the indentation map and shear by `dtlib.tactile.render_rgb` when the
optics module provides it; until then `placeholder_tactile_rgb` (a flat grey gel shaded by the
indentation) fills the field and ``meta["tactile_optics"]`` says ``"placeholder"``, so the RGB can
be re-rendered from the stored maps without re-simulating.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dtlib import mjcf
from dtlib.camera import sensor_box, tpv_camera, wrist_camera
from dtlib.config import Preset, get_preset
from dtlib.expert import Expert, action_from, solve_ik
from dtlib.tasks import check_task, in_hand_offset, inv, sample_episode, step_ok, success_window

ENGINES = ("mujoco",)
_BACKENDS: dict[tuple, Any] = {}


def get_backend(engine: str, preset: Preset):
    """A cached backend of `engine` at the preset's resolutions (models compile once per process)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    key = (engine, preset.sim.image_hw, preset.sim.tactile_hw, preset.sim.control_hz, preset.sim.mujoco_dt)
    if key not in _BACKENDS:
        from dtlib.sim_mujoco import MujocoBackend

        opts = mjcf.MjcfOptions(timestep=preset.sim.mujoco_dt)
        _BACKENDS[key] = MujocoBackend(preset.sim.image_hw, preset.sim.tactile_hw, preset.sim.control_hz, opts)
    return _BACKENDS[key]


def placeholder_tactile_rgb(depth_mm: np.ndarray) -> np.ndarray:
    """Stand-in GelSight image until `dtlib.tactile.render_rgb` exists: grey gel darkened by indentation."""
    d = np.clip(np.asarray(depth_mm, dtype=np.float32), 0.0, None)
    gy, gx = np.gradient(d, axis=(-2, -1))
    base = np.array([150.0, 150.0, 160.0], dtype=np.float32)
    shade = 60.0 * np.stack([gx, gy, -0.5 * (gx + gy)], -1) - 20.0 * d[..., None]
    return np.clip(base + shade, 0, 255).astype(np.uint8)


def tactile_rgb(depth_mm: np.ndarray, shear_mm: np.ndarray, seed: int) -> tuple[np.ndarray, str]:
    """Tactile RGB for (T, 2, h, w) maps and which optics produced it ("dtlib.tactile" or "placeholder")."""
    try:
        from dtlib.tactile import render_rgb  # the optics issue's function (docs/CONTRACTS.md)
    except ImportError:
        return placeholder_tactile_rgb(depth_mm), "placeholder"
    rng = np.random.default_rng([int(seed), 7])
    out = np.empty(depth_mm.shape + (3,), dtype=np.uint8)
    for t in range(depth_mm.shape[0]):
        for k in range(depth_mm.shape[1]):
            out[t, k] = render_rgb(depth_mm[t, k], shear=shear_mm[t, k], rng=rng)
    return out, "dtlib.tactile"


def _box(camera, T_sensor: np.ndarray) -> np.ndarray:
    box = sensor_box(camera, T_sensor)
    return np.zeros(5, dtype=np.float32) if box is None else box.as_array()


def _pose7(T: np.ndarray) -> np.ndarray:
    return np.r_[T[:3, 3], mjcf.mat_to_quat(T[:3, :3])].astype(np.float32)


def run_expert_episode(task: str, seed: int, preset: Preset | str, engine: str = "mujoco",
                       render: bool = True) -> tuple[dict[str, np.ndarray] | None, dict[str, Any]]:
    """Roll the privileged expert out for one seed; arrays only when the episode succeeded.

    `render=False` skips images and maps (physics + expert only, for quick success-rate checks):
    arrays are then always None.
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
        "failure_reason": "", "steps": 0,
    }
    t0 = time.perf_counter()
    try:
        backend.reset(spec)
    except RuntimeError as err:
        meta["failure_reason"] = f"reset: {err}"
        return None, meta
    H, W = preset.sim.image_hw
    tpv = tpv_camera(W, H)
    expert = Expert(backend, spec, preset.sim.control_hz)
    plan = expert.plan()
    rec: dict[str, list] = {k: [] for k in (
        "obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_depth", "obs/tactile_shear", "obs/joint_pos", "obs/ee_pose",
        "obs/gripper", "obs/sensor_pose", "obs/box_wrist", "obs/box_tpv", "action", "privileged/object_pose",
        "privileged/in_hand_offset", "privileged/contact_force")}
    oks: list[bool] = []
    phases: list[str] = []
    held, fixture = spec.variant.held.name, spec.variant.fixture.name
    failure = ""
    for t in range(preset.sim.max_steps):
        obs = backend.observe()
        try:
            T_cmd, opening = next(plan)
        except StopIteration:
            break
        T_flange = backend.flange_pose()
        T_held, T_fix = backend.object_pose(held), backend.object_pose(fixture)
        sensors = backend.sensor_poses()
        if render:
            rec["obs/tpv_rgb"].append(obs["tpv_rgb"])
            rec["obs/wrist_rgb"].append(obs["wrist_rgb"])
            rec["obs/tactile_depth"].append(obs["tactile_depth"])
            rec["obs/tactile_shear"].append(obs["tactile_shear"])
            wrist = wrist_camera(T_flange, W, H)
            rec["obs/box_wrist"].append(np.stack([_box(wrist, S) for S in sensors]))
            rec["obs/box_tpv"].append(np.stack([_box(tpv, S) for S in sensors]))
        q = backend.joint_pos()
        rec["obs/joint_pos"].append(q.astype(np.float32))
        rec["obs/ee_pose"].append(_pose7(T_flange))
        rec["obs/gripper"].append(np.float32(max(backend.gripper_opening(), 0.0)))
        rec["obs/sensor_pose"].append(sensors.astype(np.float32))
        rec["action"].append(action_from(T_cmd, T_flange, opening))
        rec["privileged/object_pose"].append(np.stack([_pose7(T_held), _pose7(T_fix)]))
        rec["privileged/in_hand_offset"].append(in_hand_offset(spec.variant, inv(T_flange) @ T_held).astype(np.float32))
        rec["privileged/contact_force"].append(obs["contact_force"])
        support = backend.support_force() if spec.variant.task == "tool_stabilization" else 0.0
        oks.append(step_ok(spec, T_held, T_fix, support))
        phases.append(expert.phase)
        q_target, ok, (pe, re) = solve_ik(backend, T_cmd, q)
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
        return None, meta
    meta["success"] = True
    if not render:
        return None, meta
    arrays = {k: np.stack(v) for k, v in rec.items()}
    arrays["obs/gripper"] = arrays["obs/gripper"].astype(np.float32)
    arrays["obs/tactile_rgb"], meta["tactile_optics"] = tactile_rgb(
        arrays["obs/tactile_depth"], arrays["obs/tactile_shear"], seed)
    for k, a in arrays.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            meta["success"], meta["failure_reason"] = False, f"non-finite values in {k}"
            return None, meta
    return arrays, meta

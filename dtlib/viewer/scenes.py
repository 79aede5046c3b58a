"""Which MuJoCo model the viewer draws for an episode, and how an episode step poses it.

`scene_model_for(episode)` prefers the simulator's own model: `dtlib.sim.mujoco_twin.MujocoBackend`
builds it from the episode's task and variant attributes (`model_for(variant)`, the same MJCF the
rollout stepped). A step is posed from the episode alone: arm ``qpos[:6] = obs/joint_pos`` (the
twin's ``qpos = q`` convention), each finger slide at half of `obs/gripper`, and the task objects
from `privileged/object_pose` in the order (held, fixture) — free bodies through their free
joint, fixtures through their mocap pose; the TPV occluder from `dtlib.sim.tasks.occluder_pose` of the
episode's seed. Where the twin has no model of the episode (an unknown task or variant), the stand-in
model of `dtlib.viewer.standin` is drawn instead and the GUI says why; a twin that fails to import
raises.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class SceneModel:
    """A MuJoCo model the viewer draws, and how to pose it from an episode step."""

    model: object  # mujoco.MjModel
    data: object  # mujoco.MjData
    set_state: Callable[[np.ndarray, float, np.ndarray], None]  # (q (6,), opening m, object_pose (K, 7))
    source: str  # where the model comes from, shown in the GUI
    groups: tuple[int, ...] = (0, 1, 2)  # geom groups drawn


def sim_scene(task: str, variant: str, seed: int | None, image_hw: tuple[int, int],
              tactile_hw: tuple[int, int]) -> SceneModel:
    """The simulator's model of (`task`, `variant`) with a state setter (module docstring)."""
    import mujoco

    from dtlib.sim import tasks
    from dtlib.sim.mujoco_twin import MujocoBackend

    found = [v for v in tasks.variants(task) if v.name == variant]
    if not found:
        names = [v.name for v in tasks.variants(task)]
        raise ValueError(f"variant must be one of {names} for task {task!r}, got {variant!r}")
    v = found[0]
    backend = MujocoBackend(tuple(image_hw), tuple(tactile_hw), render=False)
    entry = backend.model_for(v)
    model, data = entry["model"], entry["data"]
    fingers = list(entry["finger_qpos"])
    objects = [entry["bodies"][o.name] for o in (v.held, v.fixture)]
    mujoco.mj_resetData(model, data)
    occ = entry.get("occluder", -1)
    if occ is not None and occ >= 0 and seed is not None and seed >= 0:
        data.mocap_pos[occ] = tasks.occluder_pose(tasks.sample_episode(task, int(seed)))[:3, 3]

    def set_state(q: np.ndarray, opening: float, object_pose: np.ndarray) -> None:
        data.qpos[:6] = np.asarray(q, dtype=float)
        data.qpos[fingers] = float(opening) / 2
        for b, pose in zip(objects, np.asarray(object_pose, dtype=float), strict=False):
            if b["free"]:
                data.qpos[b["qpos"] : b["qpos"] + 7] = pose
            else:
                data.mocap_pos[b["mocap"]], data.mocap_quat[b["mocap"]] = pose[:3], pose[3:]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)  # camera poses, for renders of the synthetic episode

    return SceneModel(model, data, set_state, f"the MuJoCo twin's model (dtlib.sim.mujoco_twin, variant {variant})",
                      groups=(0, 1, 2, 5))



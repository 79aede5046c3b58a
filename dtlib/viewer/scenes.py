"""Which MuJoCo model the viewer draws for an episode, and how an episode step poses it.

`scene_model_for(episode)` prefers the simulator's own model: `dtlib.sim_mujoco.MujocoBackend`
builds it from the episode's task and variant attributes (`model_for(variant)`, the same MJCF the
rollout stepped). A step is posed from the episode alone: arm ``qpos[:6] = obs/joint_pos`` (the
twin's ``qpos = q`` convention), each finger slide at half of `obs/gripper`, and the task objects
from `privileged/object_pose` in the order (held, fixture) — free bodies through their free
joint, fixtures through their mocap pose; the TPV occluder from `dtlib.tasks.occluder_pose` of the
episode's seed. Where the twin is missing or the variant unknown, the stand-in model of
`dtlib.viewer.standin` is drawn instead and the GUI says why.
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

    from dtlib import tasks
    from dtlib.sim_mujoco import MujocoBackend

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

    return SceneModel(model, data, set_state, f"the MuJoCo twin's model (dtlib.sim_mujoco, variant {variant})",
                      groups=(0, 1, 2, 5))


def scene_model_for(arrays: dict, attrs: dict) -> tuple[SceneModel, str | None]:
    """The twin's model for this episode, else the stand-in; second item: why the stand-in (or None)."""
    from dtlib.viewer.standin import standin_scene

    H, W = arrays["obs/tpv_rgb"].shape[1:3]
    h, w = arrays["obs/tactile_rgb"].shape[2:4]
    reason = None
    if attrs.get("variant") == "standin":
        reason = "a synthetic stand-in episode"
    else:
        try:
            return sim_scene(str(attrs.get("task")), str(attrs.get("variant")), attrs.get("seed"),
                             (int(H), int(W)), (int(h), int(w))), None
        except ImportError as err:
            reason = f"the MuJoCo twin is not importable ({err})"
        except (ValueError, KeyError) as err:
            reason = f"the twin has no model for this episode ({err})"
    n_objects = int(arrays["privileged/object_pose"].shape[1])
    return standin_scene(n_objects, (int(H), int(W))), reason



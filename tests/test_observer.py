"""The per-step observer: what a closed-loop policy sees equals what the dataset stores."""

import numpy as np
import pytest
from conftest import first_observation

from dtlib.core.config import get_preset
from dtlib.data.episode import SCHEMA, list_episodes, read_episode
from dtlib.data.generate import generate
from dtlib.sim.expert import Expert, solve_ik
from dtlib.sim.observer import Observer, tactile_rgb
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import sample_episode

SMOKE = get_preset("smoke")
OBS_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/tactile_depth", "obs/tactile_shear",
            "obs/joint_pos", "obs/ee_pose", "obs/gripper", "obs/sensor_pose", "obs/box_wrist", "obs/box_tpv")


@pytest.fixture(scope="module", params=["mujoco", "pybullet"])
def stored(request, tmp_path_factory):
    """One stored smoke episode per engine, written by the dataset generator."""
    out = tmp_path_factory.mktemp(f"obs_{request.param}")
    generate(request.param, "peg_in_hole", 1, seed=0, preset="smoke", out=out, progress=False)
    (path,) = list_episodes(out / request.param)
    return read_episode(path)


def test_step_by_step_regeneration_equals_the_stored_episode(stored):
    """Re-run the stored episode's seed one control step at a time through the observer (and the expert's
    commands); every observation array equals the stored one exactly."""
    attrs, arrays = stored.attrs, stored.arrays
    backend = get_backend(attrs["engine"], SMOKE)
    backend.render_enabled = True
    spec = sample_episode(attrs["task"], attrs["seed"])
    backend.reset(spec)
    observer = Observer(backend, SMOKE)
    observer.reset(spec, attrs["seed"])
    plan = Expert(backend, spec, SMOKE.sim.control_hz).plan()
    T = len(arrays["action"])
    maps = []
    for t in range(T):
        obs, _ = observer.observe()
        maps.append((obs["obs/tactile_depth"], obs["obs/tactile_shear"]))
        for key in OBS_KEYS:
            seen = obs[key]
            if SCHEMA[key].storage:  # what the file stores (float16 maps), read back as the dataset reads it
                seen = seen.astype(SCHEMA[key].storage).astype(arrays[key].dtype)
            assert np.array_equal(seen, arrays[key][t]), f"{key} differs at step {t}"
        assert obs["instruction"] == attrs["instruction"]
        T_cmd, opening = next(plan)
        q_target, ok, _ = solve_ik(backend, T_cmd, backend.joint_pos())
        if not ok:
            q_target, ok, _ = solve_ik(backend, T_cmd, backend.joint_pos(), iters=300, damping=0.005)
        assert ok
        backend.step(q_target, opening, t)
    # the images rendered step by step are those of the same float32 maps rendered afterwards as one sequence,
    # with the "real" twin's drift and read noise continuing through it (one generator per finger)
    depth, shear = np.stack([m[0] for m in maps]), np.stack([m[1] for m in maps])
    noise = backend.tactile_noise if attrs["engine"] == "pybullet" else None
    again = tactile_rgb(depth, shear, noise, attrs["seed"])
    assert np.array_equal(again, arrays["obs/tactile_rgb"])
    if noise is not None:  # the noise is really there: a clean render differs
        assert not np.array_equal(tactile_rgb(depth, shear), again)


def test_without_rendering_only_proprioception():
    obs, raw = first_observation("usb_insert", 3, render=False)
    assert set(obs) == {"obs/joint_pos", "obs/ee_pose", "obs/gripper", "obs/sensor_pose", "instruction"}
    assert obs["obs/ee_pose"].dtype == np.float32 and np.isclose(np.linalg.norm(obs["obs/ee_pose"][3:]), 1.0)
    assert "contact_force" in raw


def test_tactile_rgb_rejects_bad_shapes():
    with pytest.raises(ValueError, match="depth_mm must be"):
        tactile_rgb(np.zeros((3, 60, 80)), np.zeros((3, 60, 80, 2)))

"""The per-step observer: what a closed-loop policy sees equals what the dataset stores."""

import numpy as np
import pytest
from conftest import first_observation

from dtlib.core.config import get_preset
from dtlib.data.episode import SCHEMA, list_episodes, read_episode
from dtlib.data.generate import generate
from dtlib.sim.expert import Expert, solve_ik
from dtlib.sim.observer import Observer, tactile_renderer, tactile_rgb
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


@pytest.mark.parametrize("engine", ["mujoco", "pybullet"])
def test_rollout_renders_at_the_end_what_the_observer_renders_step_by_step(engine, monkeypatch):
    """`run_expert_episode` renders the tactile RGB of the whole episode at its end (`tactile_rgb`); the images
    equal those the observer renders at each step of the same rollout (the old way, and closed-loop
    evaluation's), the "real" twin's drift and read noise included, and every other array is unchanged."""
    from dtlib.sim import rollout

    seen = []

    class PerStep(Observer):
        def __init__(self, backend, preset, tactile=True):
            super().__init__(backend, preset, tactile=True)

        def observe(self):
            obs, raw = super().observe()
            seen.append(obs["obs/tactile_rgb"])
            return obs, raw

    arrays, meta = rollout.run_expert_episode("peg_in_hole", 0, SMOKE, engine=engine)
    monkeypatch.setattr(rollout, "Observer", PerStep)
    again, meta_again = rollout.run_expert_episode("peg_in_hole", 0, SMOKE, engine=engine)
    assert arrays is not None and meta["steps"] == meta_again["steps"]
    assert len(seen) >= meta["steps"]  # one observation per step (and one more when the plan ends)
    assert np.array_equal(np.stack(seen[:meta["steps"]]), arrays["obs/tactile_rgb"])
    assert arrays["obs/tactile_rgb"].shape == (meta["steps"], 2, *SMOKE.sim.tactile_hw, 3)
    assert set(again) == set(arrays) == set(SCHEMA)
    for key in SCHEMA:
        assert arrays[key].dtype == again[key].dtype and arrays[key].tobytes() == again[key].tobytes(), key


def test_held_frames_of_a_sequence_render_as_each_frame_alone(monkeypatch):
    """A noise-free sequence repeats the image of a frame whose maps have the previous frame's bits (a held
    contact) instead of rendering it again; the images equal those of every frame rendered on its own."""
    h, w = SMOKE.sim.tactile_hw
    rng = np.random.default_rng(0)
    depth = np.zeros((6, 2, h, w), np.float32)
    depth[:5, :, 20:40, 30:50] = rng.random((1, 2, 20, 20)) * 0.8  # frames 0-1: one contact, held
    depth[2:5, :, 25:35, 35:45] += 0.3  # frames 2-4: another; frame 5: none
    shear = np.zeros(depth.shape + (2,), np.float32)
    shear[:5, :, 20:40, 30:50, 0] = 0.05
    shear[3:5, 1] *= -1  # finger 1 slips at frame 3, then holds
    shear[4, 0, 0, 0, 1] = -0.0  # finger 0 at frame 4: frame 3's maps but for the sign of one zero
    renderer = tactile_renderer((h, w))
    alone = np.stack([[renderer.render_frames(depth[t, k], shear[t, k], markers=True)[0] for k in range(2)]
                      for t in range(len(depth))])
    calls = []
    frame = renderer._frame
    monkeypatch.setattr(renderer, "_frame", lambda *a, **kw: calls.append(1) or frame(*a, **kw))
    seq = tactile_rgb(depth, shear)
    assert np.array_equal(seq, alone)
    assert len(calls) == 12 - 4  # held: frame 1 (both fingers), 3 (finger 0), 4 (finger 1)
    assert not np.array_equal(seq[3, 1], seq[2, 1]) and not np.array_equal(seq[5], seq[4])

"""Shared test setup, and the helpers more than one test module uses (`from conftest import fake_episode`).

pytest puts `tests/` on `sys.path` (rootdir-relative conftest, no package), so test modules and the
subprocess scripts some tests start (with `tests/` inserted into `sys.path`) import these helpers by name.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from dtlib.core import egl  # noqa: E402
from dtlib.core.config import get_preset  # noqa: E402

egl.preload()  # tests create MuJoCo EGL contexts directly; load triton's LLVM first

SMOKE = get_preset("smoke")


def fake_episode(T: int = 12, seed: int = 0, H: int = 9, W: int = 16, h: int = 6, w: int = 8, K: int = 2,
                 task: str = "peg_in_hole", engine: str = "mujoco", preset: str = "smoke"):
    """A schema-valid episode of random values (a pure function of its arguments)."""
    rng = np.random.default_rng(seed)

    def f(*shape):
        return rng.normal(size=shape).astype(np.float32)

    box = np.abs(f(T, 2, 5))
    box[..., -1] = rng.uniform(0, 1, (T, 2)).astype(np.float32)
    arrays = {
        "obs/tpv_rgb": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        "obs/wrist_rgb": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        "obs/tactile_rgb": rng.integers(0, 256, (T, 2, h, w, 3), dtype=np.uint8),
        "obs/tactile_depth": np.abs(f(T, 2, h, w)),
        "obs/tactile_shear": f(T, 2, h, w, 2),
        "obs/joint_pos": f(T, 6),
        "obs/ee_pose": f(T, 7),
        "obs/gripper": np.abs(f(T)),
        "obs/sensor_pose": f(T, 2, 4, 4),
        "obs/box_wrist": box,
        "obs/box_tpv": box.copy(),
        "action": f(T, 7),
        "privileged/object_pose": f(T, K, 7),
        "privileged/in_hand_offset": f(T, 3),
        "privileged/contact_force": np.abs(f(T, 2)),
        "privileged/command_offset": np.zeros((T, 2), np.float32),
    }
    attrs = dict(task=task, engine=engine, seed=seed, success=True, instruction="insert the peg",
                 preset=preset, variant="square", control_hz=30.0, physics_dt=1 / 60)
    return arrays, attrs


def h5_frame(f: h5py.File, key: str, t: int) -> np.ndarray:
    """Frame t of `key` read with plain h5py, undoing the documented delta coding by hand."""
    raw = f[key]
    if raw.attrs.get("encoding") == "delta_frame0_mod256":
        return raw[0] if t == 0 else (raw[t].astype(np.int16) + raw[0]).astype(np.uint8)  # mod 256
    return raw[t]


def streams(n: int, modality: str = "tactile", seed0: int = 0):
    """World-model streams of `n` synthetic smoke-preset episodes (30 steps each, seeds seed0, seed0 + 1, …)."""
    from dtlib.data.clips import streams_from_arrays, synthetic_episode
    from dtlib.models.world_model import encoder_kwargs

    eps = [synthetic_episode(30, SMOKE.sim.tactile_hw, SMOKE.sim.image_hw, seed=seed0 + i) for i in range(n)]
    kw = encoder_kwargs(SMOKE.model, SMOKE.world_model, modality)
    return streams_from_arrays(eps, modality, kw["image_hw"], 2)


def first_observation(task: str = "peg_in_hole", seed: int = 3, render: bool = True, engine: str = "mujoco"):
    """(observation, raw) of the observer at the first control step of a smoke-preset episode."""
    from dtlib.sim.observer import Observer
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import sample_episode

    backend = get_backend(engine, SMOKE)
    backend.render_enabled = render
    spec = sample_episode(task, seed)
    backend.reset(spec)
    observer = Observer(backend, SMOKE)
    observer.reset(spec, seed)
    try:
        return observer.observe()
    finally:
        backend.render_enabled = True


@pytest.fixture
def one_thread():
    """Small models run fastest on one thread, and much faster than on two when the cores are shared."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def tiny_act_run(root, preset=SMOKE, snapshot_every: int = 0):
    """A two-step `act` run on the smoke dataset into ``root/act`` (no world model: act never reads touch), with a
    validation at step 2; returns ``(dataset folder, run folder)``."""
    from dtlib.data.generate import ensure_dataset
    from dtlib.train.policy import TrainerOptions, train_policy

    data = ensure_dataset(SMOKE, progress=False)
    train_policy("act", preset, data, root / "act", steps=2, world_model=root / "no_world_model",
                 cache_root=root / "cache", progress=False, threads=1,
                 options=TrainerOptions(val_every=2, val_batches=1, snapshot_every=snapshot_every))
    return data, root / "act"


@pytest.fixture(scope="session")
def smoke_world_model(tmp_path_factory):
    """The smoke dataset and a few-step world model pretrained on it, shared read-only by the policy tests:
    ``(dataset folder, world-model run folder)``."""
    from dtlib.core.config import get_preset
    from dtlib.data.generate import ensure_dataset
    from dtlib.train.world_model import pretrain_from_dataset

    smoke = get_preset("smoke")
    data = ensure_dataset(smoke, progress=False)
    wm = tmp_path_factory.mktemp("smoke_wm") / "wm"
    pretrain_from_dataset(smoke, data, wm, progress=False)
    return data, wm

"""Training samples (dtlib.data.dataset): shapes, padding, future frame, normalization, split, bad files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from conftest import fake_episode, h5_frame
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from dtlib.core.config import get_preset
from dtlib.data import dataset as D
from dtlib.data.episode import write_episode

CHUNK, HORIZON = 4, 3


def _make(folder, specs):
    """specs: list of (task, seed, T); returns the written paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for task, seed, T in specs:
        arrays, attrs = fake_episode(T=T, seed=seed, task=task)
        arrays["action"][:, 6] = 0.02  # a constant dimension (gripper command held)
        paths.append(write_episode(folder / f"{task}_{seed}.h5", arrays, attrs))
    return paths


SPECS = [(t, s, 5 + s % 4) for t in ("peg_in_hole", "usb_insert", "gear_assembly") for s in range(4)]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("episodes")
    _make(root / "mujoco", SPECS)
    return root


def _ds(folder, **kw):
    return D.EpisodeDataset(folder, "smoke", chunk=CHUNK, dream_horizon=HORIZON, **kw)


def test_sample_keys_shapes_and_dtypes(folder):
    ds = _ds(folder, split="all")
    assert ds.num_episodes == len(SPECS) and len(ds) == sum(T for *_, T in SPECS)
    s = ds[0]
    assert s["obs/tpv_rgb"].shape == (9, 16, 3) and s["obs/tpv_rgb"].dtype == torch.uint8
    assert s["obs/wrist_rgb"].shape == (9, 16, 3)
    assert s["obs/tactile_rgb"].shape == (2, 6, 8, 3) and s["future/tactile_rgb"].shape == (2, 6, 8, 3)
    assert s["obs/joint_pos"].shape == (6,) and s["obs/ee_pose"].shape == (7,) and s["obs/gripper"].shape == ()
    assert s["obs/box_wrist"].shape == (2, 5) and s["obs/box_tpv"].shape == (2, 5)
    assert s["action"].shape == (CHUNK, 7) and s["action"].dtype == torch.float32
    assert s["action_is_pad"].shape == (CHUNK,) and s["action_is_pad"].dtype == torch.bool
    assert isinstance(s["instruction"], str) and s["task"] in ds.task_names
    batch = next(iter(DataLoader(ds, batch_size=5)))
    assert batch["obs/tactile_rgb"].shape == (5, 2, 6, 8, 3) and batch["action"].shape == (5, CHUNK, 7)
    assert batch["obs/gripper"].shape == (5,) and len(batch["instruction"]) == 5
    assert batch["task_id"].dtype == torch.int64


def test_every_sample_matches_h5py_reference(folder):
    ds = _ds(folder, split="all", normalize=False)
    for i in range(len(ds)):
        s = ds[i]
        e, t = int(s["episode"]), int(s["t"])
        with h5py.File(ds.files[e], "r") as f:
            T = f["action"].shape[0]
            np.testing.assert_array_equal(s["obs/tpv_rgb"].numpy(), f["obs/tpv_rgb"][t])
            np.testing.assert_array_equal(s["obs/tactile_rgb"].numpy(), h5_frame(f, "obs/tactile_rgb", t))
            np.testing.assert_array_equal(s["obs/joint_pos"].numpy(), f["obs/joint_pos"][t])
            np.testing.assert_array_equal(s["obs/box_tpv"].numpy(), f["obs/box_tpv"][t])
            n = min(CHUNK, T - t)
            np.testing.assert_array_equal(s["action"][:n].numpy(), f["action"][t:t + n])
            assert (s["action"][n:] == 0).all()
            assert s["action_is_pad"].tolist() == [False] * n + [True] * (CHUNK - n)
            future = h5_frame(f, "obs/tactile_rgb", min(t + HORIZON, T - 1))
            np.testing.assert_array_equal(s["future/tactile_rgb"].numpy(), future)
            assert bool(s["future/is_pad"]) == (t + HORIZON > T - 1)
            assert s["instruction"] == f.attrs["instruction"] and s["task"] == f.attrs["task"]


def test_normalization_stats_over_training_files(folder, tmp_path):
    ds = _ds(folder)  # train split
    acts = []
    for path in ds.files:
        with h5py.File(path, "r") as f:
            acts.append(f["action"][()].astype(np.float64))
    ref = np.concatenate(acts)
    np.testing.assert_allclose(ds.stats.mean["action"], ref.mean(0), rtol=1e-5, atol=1e-6)
    std = ref.std(0)
    std[6] = 1.0  # the constant dimension is not blown up
    np.testing.assert_allclose(ds.stats.std["action"], std, rtol=1e-5, atol=1e-6)
    assert ds.stats.episodes == ds.num_episodes
    normed = np.concatenate([s["action"] for s in ds._small])
    np.testing.assert_allclose(normed[:, :6].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(normed[:, :6].std(0), 1, atol=1e-4)
    np.testing.assert_allclose(normed[:, 6], 0, atol=1e-6)
    a = torch.randn(3, CHUNK, 7)
    torch.testing.assert_close(ds.stats.unnormalize("action", ds.stats.normalize("action", a)), a)
    g = np.array([0.01, 0.03], np.float32)
    np.testing.assert_allclose(ds.stats.unnormalize("obs/gripper", ds.stats.normalize("obs/gripper", g)), g, rtol=1e-6)
    path = ds.stats.save(tmp_path / "stats.json")
    loaded = D.NormStats.load(path)
    for k in D.NORM_KEYS:
        np.testing.assert_array_equal(loaded.mean[k], ds.stats.mean[k])
    val = _ds(folder, split="val", stats=path)
    np.testing.assert_array_equal(val.stats.std["obs/ee_pose"], ds.stats.std["obs/ee_pose"])
    (tmp_path / "bad.json").write_text('{"mean": {}}')
    with pytest.raises(ValueError, match="bad.json"):
        D.NormStats.load(tmp_path / "bad.json")


def test_train_and_val_split_by_episode(folder):
    train, val = _ds(folder, split="train"), _ds(folder, split="val")
    assert set(train.files).isdisjoint(val.files)
    assert sorted(train.files + val.files) == sorted(_ds(folder, split="all").files)
    assert sorted(a["task"] for a in val.attrs) == ["gear_assembly", "peg_in_hole", "usb_insert"]
    # a val episode's steps never appear in train
    assert {int(train[i]["episode"]) for i in range(len(train))} == set(range(train.num_episodes))


@settings(max_examples=40, deadline=None)
@given(seeds=st.lists(st.integers(0, 2**31 - 1), min_size=1, max_size=30, unique=True),
       frac=st.floats(0.0, 0.5), drop=st.integers(0, 29))
def test_split_properties(seeds, frac, drop):
    tasks = ["a" if s % 3 else "b" for s in seeds]
    parts = D.split_indices(tasks, seeds, frac)
    assert sorted(parts["train"] + parts["val"]) == list(range(len(seeds)))
    for task in set(tasks):
        n = tasks.count(task)
        nv = sum(tasks[i] == task for i in parts["val"])
        if frac > 0 and n >= 2:
            assert 1 <= nv <= n - 1
        assert nv <= max(1, round(frac * n)) if frac > 0 else nv == 0
    # the split of an episode depends on its seed, not on its position in the list
    perm = seeds[::-1]
    again = D.split_indices(tasks[::-1], perm, frac)
    assert {seeds[i] for i in parts["val"]} == {perm[i] for i in again["val"]}


def test_bad_file_reported_by_name(tmp_path):
    paths = _make(tmp_path, SPECS[:3])
    paths[1].write_bytes(paths[1].read_bytes()[:500])
    with pytest.raises(ValueError, match=paths[1].name):
        _ds(tmp_path)
    paths = _make(tmp_path / "nan", SPECS[:2])
    with h5py.File(paths[0], "a") as f:
        f["obs/joint_pos"][2, 0] = np.inf
    with pytest.raises(ValueError, match=rf"{paths[0].name}: obs/joint_pos holds 1 non-finite"):
        _ds(tmp_path / "nan")


def test_manifest_list_extra_keys_and_bad_arguments(folder, tmp_path):
    files = sorted((folder / "mujoco").glob("*.h5"))[:3]
    (tmp_path / "m.txt").write_text("# two episodes\n" + "\n".join(str(p) for p in files[:2]) + "\n")
    assert len(D.EpisodeDataset(tmp_path / "m.txt", "smoke", split="all").files) == 2
    ds = D.EpisodeDataset(files, "smoke", split="all", extra_keys=["privileged/in_hand_offset"])
    smoke = get_preset("smoke").model
    assert ds.chunk == smoke.chunk and ds.dream_horizon == smoke.dream_horizon  # the preset's H and N
    with h5py.File(files[0], "r") as f:
        np.testing.assert_array_equal(ds[1]["privileged/in_hand_offset"].numpy(), f["privileged/in_hand_offset"][1])
    with pytest.raises(ValueError, match="extra_keys"):
        D.EpisodeDataset(files, "smoke", extra_keys=["obs/tpv_rgb"])
    with pytest.raises(ValueError, match="split must be one of"):
        D.EpisodeDataset(files, "smoke", split="test")
    with pytest.raises(ValueError, match="holds no episode files"):
        (tmp_path / "empty").mkdir()
        D.EpisodeDataset(tmp_path / "empty", "smoke")
    with pytest.raises(ValueError, match="val_fraction"):
        D.EpisodeDataset(files, "smoke", val_fraction=1.0)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_mixed_image_sizes_refused(tmp_path):
    a = write_episode(tmp_path / "a.h5", *fake_episode(H=9, W=16))
    b = write_episode(tmp_path / "b.h5", *fake_episode(H=10, W=16, seed=1))
    with pytest.raises(ValueError, match="b.h5 has image sizes"):
        D.EpisodeDataset([a, b], "smoke")


def test_worker_processes_give_the_same_batches(folder):
    ds = _ds(folder, split="all")
    ref = [b["obs/tpv_rgb"] for b in DataLoader(ds, batch_size=7)]
    got = [b["obs/tpv_rgb"] for b in DataLoader(ds, batch_size=7, num_workers=2)]
    assert all(torch.equal(x, y) for x, y in zip(ref, got, strict=True))


def test_without_images_the_samples_are_the_rest_and_no_file_is_opened(folder):
    """images=False (a trainer over the token cache) gives every non-image entry of the full sample, equal, and
    never opens an episode file after the constructor."""
    full, lean = _ds(folder, split="all"), _ds(folder, split="all", images=False)
    image_keys = {*D.IMAGE_KEYS, "future/tactile_rgb"}
    for i in np.random.default_rng(1).permutation(len(full))[:25]:
        a, b = full[int(i)], lean[int(i)]
        assert set(b) == set(a) - image_keys
        for k, v in b.items():
            assert torch.equal(v, a[k]) if isinstance(v, torch.Tensor) else v == a[k]
    assert lean._handles == {}
    with pytest.raises(ValueError, match="images must be True or False"):
        _ds(folder, images="no")


def test_open_file_cap(folder, monkeypatch):
    monkeypatch.setattr(D, "MAX_OPEN_FILES", 2)
    ds = _ds(folder, split="all")
    order = np.random.default_rng(0).permutation(len(ds))
    for i in order:
        s = ds[int(i)]
        assert len(ds._handles) <= 2
        with h5py.File(ds.files[int(s["episode"])], "r") as f:
            np.testing.assert_array_equal(s["obs/wrist_rgb"].numpy(), f["obs/wrist_rgb"][int(s["t"])])
    ds.close()
    assert ds._handles == {}


@settings(max_examples=20, deadline=None)
@given(chunk=st.integers(1, 12), horizon=st.integers(0, 10), t=st.integers(0, 7))
def test_padding_and_future_for_any_chunk(folder, chunk, horizon, t):
    ds = D.EpisodeDataset(sorted((folder / "mujoco").glob("*.h5"))[:1], "smoke", split="all", normalize=False,
                          chunk=chunk, dream_horizon=horizon)
    T = len(ds)
    t = min(t, T - 1)
    s = ds[t]
    valid = min(chunk, T - t)
    assert int((~s["action_is_pad"]).sum()) == valid and not s["action_is_pad"][:valid].any()
    with h5py.File(ds.files[0], "r") as f:
        np.testing.assert_array_equal(s["action"][:valid].numpy(), f["action"][t:t + valid])
        future = h5_frame(f, "obs/tactile_rgb", min(t + horizon, T - 1))
        np.testing.assert_array_equal(s["future/tactile_rgb"].numpy(), future)


@pytest.mark.parametrize("targets", ["delta", "absolute"])
def test_dart_chunks_take_later_actions_from_the_plan(tmp_path, targets):
    arrays, attrs = fake_episode(T=9, seed=5)
    rng = np.random.default_rng(0)
    arrays["privileged/command_offset"] = rng.normal(0, 0.004, (9, 2)).astype(np.float32)
    (tmp_path / "mujoco").mkdir()
    write_episode(tmp_path / "mujoco" / "dart.h5", arrays, attrs)
    ds = D.EpisodeDataset(tmp_path, "smoke", chunk=CHUNK, dream_horizon=HORIZON, split="all", normalize=False,
                          action_targets=targets)
    label = D.to_action_targets(arrays["action"], arrays["obs/ee_pose"], targets)
    delta = arrays["privileged/command_offset"] if targets == "delta" else np.zeros((9, 2), np.float32)
    for t in range(9):
        chunk = ds[t]["action"].numpy()
        n = min(CHUNK, 9 - t)
        np.testing.assert_allclose(chunk[0], label[t], atol=1e-6)  # the first action sees the shifted arm
        want = label[t + 1: t + n].copy()
        want[:, :2] += delta[t: t + n - 1]  # later ones start from the plan a_t brought the arm back to
        np.testing.assert_allclose(chunk[1:n], want, atol=1e-6)
    # normalised labels shift by δ / std alone
    normed = D.EpisodeDataset(tmp_path, "smoke", chunk=CHUNK, dream_horizon=HORIZON, split="all",
                              action_targets=targets)
    np.testing.assert_allclose(normed.stats.unnormalize("action", normed[2]["action"]).numpy(),
                               ds[2]["action"].numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="command_offset must be finite"):
        D.chunk_offsets(np.zeros((4, 3)), "delta")


def test_fit_phase_is_near_the_final_relative_pose_and_before_the_release():
    from dtlib.data.phase import fit_phase

    T = 12
    poses = np.zeros((T, 2, 7))
    poses[:, :, 3] = 1.0
    poses[:, 1, :3] = [0.4, 0.1, 0.2]  # the fixture
    poses[:, 0, :3] = poses[:, 1, :3] + np.array([0.0, 0.0, 1.0]) * np.linspace(0.1, 0.0, T)[:, None]  # descends 1 cm
    opening = np.zeros(T)
    assert fit_phase(poses, opening, 20.0).tolist() == (np.linspace(0.1, 0.0, T) <= 0.02 + 1e-12).tolist()
    opening[9:] = 0.024  # released at step 9: that step and the rest are out
    got = fit_phase(poses, opening, 20.0)
    assert not got[9:].any() and got[:9].tolist() == (np.linspace(0.1, 0.0, T)[:9] <= 0.02 + 1e-12).tolist()
    poses[:, 1, :3] += np.linspace(0, 0.05, T)[:, None]  # a moving fixture: the relative pose is what counts
    poses[:, 0, :3] += np.linspace(0, 0.05, T)[:, None]
    np.testing.assert_array_equal(fit_phase(poses, opening, 20.0), got)
    with pytest.raises(ValueError, match="near_mm must be a positive distance"):
        fit_phase(poses, opening, 0.0)
    with pytest.raises(ValueError, match=r"object_pose must be \(T, 2, 7\)"):
        fit_phase(poses[:, :1], opening)


def test_samples_mark_the_chunk_entries_in_the_fit_phase(folder):
    from dtlib.data.phase import fit_phase

    ds = _ds(folder, split="all", fit_phase_mm=30.0)
    assert D.FIT_PHASE_KEY not in _ds(folder, split="all")[0]  # only when asked for
    seen = 0
    for i in range(len(ds)):
        s = ds[i]
        e, t = int(s["episode"]), int(s["t"])
        with h5py.File(ds.files[e], "r") as f:
            mask = fit_phase(f["privileged/object_pose"][:], f["action"][:, 6], 30.0)
        want = np.zeros(CHUNK, bool)
        want[: min(CHUNK, len(mask) - t)] = mask[t:t + CHUNK]
        assert s[D.FIT_PHASE_KEY].tolist() == want.tolist()
        seen += int(want.any())
    assert 0 < seen
    with pytest.raises(ValueError, match="near_mm"):
        _ds(folder, fit_phase_mm=-1.0)

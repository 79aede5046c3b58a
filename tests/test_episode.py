"""Episode files (dtlib.data.episode): schema validation, atomic writes, validated reads, determinism."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import fake_episode, h5_frame
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dtlib.core.paths import ROOT
from dtlib.data import episode as E


def as_read(key: str, value: np.ndarray) -> np.ndarray:
    """What reading back gives: fields with an on-disk float16 storage lose their low mantissa bits."""
    storage = E.SCHEMA[key].storage
    return value if storage is None else value.astype(storage).astype(value.dtype)


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def test_round_trip_against_h5py(tmp_path):
    arrays, attrs = fake_episode(T=7)
    path = E.write_episode(tmp_path / "ep.h5", arrays, attrs)
    with h5py.File(path, "r") as f:  # independent reader
        for key, value in arrays.items():
            assert f[key].dtype == (E.SCHEMA[key].storage or value.dtype) and f[key].shape == value.shape
            decoded = np.stack([h5_frame(f, key, t) for t in range(len(value))])
            np.testing.assert_array_equal(decoded, as_read(key, value))
            assert (f[key].attrs.get("encoding") == "delta_frame0_mod256") == E.SCHEMA[key].delta
        for name, value in attrs.items():
            assert f.attrs[name] == value
        assert f.attrs["schema_version"] == E.SCHEMA_VERSION
    ep = E.read_episode(path)
    assert ep.steps == 7 and ep.dims == {"T": 7, "H": 9, "W": 16, "h": 6, "w": 8, "K": 2}
    for key, value in arrays.items():
        assert ep[key].dtype == value.dtype
        np.testing.assert_array_equal(ep[key], as_read(key, value))
    assert ep.attrs == {**attrs, "schema_version": 2}
    assert isinstance(ep.attrs["success"], bool) and isinstance(ep.attrs["seed"], int)
    sub = E.read_episode(path, keys=["action"])
    assert list(sub.arrays) == ["action"]


def test_same_arrays_give_identical_files(tmp_path):
    arrays, attrs = fake_episode(seed=3)
    a = E.write_episode(tmp_path / "a.h5", arrays, attrs)
    b = E.write_episode(tmp_path / "b.h5", {k: v.copy() for k, v in arrays.items()}, dict(attrs))
    assert _md5(a) == _md5(b)
    other = E.write_episode(tmp_path / "c.h5", *fake_episode(seed=4))
    assert _md5(other) != _md5(a)


def test_images_are_chunked_per_frame_and_compressed(tmp_path):
    path = E.write_episode(tmp_path / "ep.h5", *fake_episode(T=5))
    with h5py.File(path, "r") as f:
        for key, spec in E.SCHEMA.items():
            assert f[key].fletcher32
            if spec.image:
                assert f[key].chunks == (1, *f[key].shape[1:])
                plist = f[key].id.get_create_plist()
                filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
                assert E.ZSTD_FILTER in filters, (key, filters)
                assert (h5py.h5z.FILTER_SHUFFLE in filters) == (f[key].dtype.kind == "f"), (key, filters)


@pytest.mark.parametrize("key", list(E.SCHEMA))
def test_missing_key_is_named_and_nothing_written(tmp_path, key):
    arrays, attrs = fake_episode()
    del arrays[key]
    with pytest.raises(ValueError, match=key):
        E.write_episode(tmp_path / "ep.h5", arrays, attrs)
    assert list(tmp_path.iterdir()) == []


def test_unknown_key_wrong_dtype_wrong_shape(tmp_path):
    arrays, attrs = fake_episode()
    with pytest.raises(ValueError, match="obs/extra"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "obs/extra": np.zeros(3)}, attrs)
    with pytest.raises(ValueError, match="action must have dtype float32"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "action": arrays["action"].astype(np.float64)}, attrs)
    with pytest.raises(ValueError, match=r"obs/joint_pos must have shape \(T, 6\)"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "obs/joint_pos": np.zeros((12, 5), np.float32)}, attrs)
    with pytest.raises(ValueError, match="obs/tpv_rgb must be a numpy array"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "obs/tpv_rgb": arrays["obs/tpv_rgb"].tolist()}, attrs)
    with pytest.raises(ValueError, match="path must name"):
        E.write_episode(tmp_path / "ep.hdf", arrays, attrs)
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(list(E.SCHEMA)), delta=st.integers(1, 3))
def test_inconsistent_steps_name_the_key(tmp_path, key, delta):
    arrays, attrs = fake_episode(T=6)
    arrays[key] = np.concatenate([arrays[key]] + [arrays[key][:1]] * delta)  # T + delta steps
    first = next(iter(E.SCHEMA))  # binds T; the first field that disagrees is named
    expected = key if key != first else list(E.SCHEMA)[1]
    with pytest.raises(ValueError, match=rf"{expected} has steps T"):
        E.write_episode(tmp_path / "ep.h5", arrays, attrs)


FLOAT_KEYS = [k for k, s in E.SCHEMA.items() if s.dtype == "float32"]


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(FLOAT_KEYS), bad=st.sampled_from([np.nan, np.inf, -np.inf]),
       frac=st.floats(0, 1, exclude_max=True))
def test_non_finite_rejected_naming_key(tmp_path, key, bad, frac):
    arrays, attrs = fake_episode(T=4)
    flat = arrays[key].reshape(-1)
    flat[int(frac * flat.size)] = bad
    with pytest.raises(ValueError, match=rf"{key} holds 1 non-finite"):
        E.write_episode(tmp_path / "ep.h5", arrays, attrs)
    assert not (tmp_path / "ep.h5").exists()


def test_value_ranges(tmp_path):
    arrays, attrs = fake_episode()
    depth = arrays["obs/tactile_depth"].copy()
    depth[0, 0, 0, 0] = -0.1
    with pytest.raises(ValueError, match="obs/tactile_depth must be ≥ 0"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "obs/tactile_depth": depth}, attrs)
    box = arrays["obs/box_tpv"].copy()
    box[2, 1, 4] = 1.5
    with pytest.raises(ValueError, match="obs/box_tpv: last entry"):
        E.write_episode(tmp_path / "ep.h5", {**arrays, "obs/box_tpv": box}, attrs)


@pytest.mark.parametrize(("name", "value", "match"), [
    ("task", "juggling", "must be one of"),
    ("engine", "isaac", "must be one of"),
    ("seed", 1.5, "must be int"),
    ("seed", True, "must be int"),
    ("success", 1, "must be bool"),
    ("physics_dt", float("nan"), "must be finite"),
    ("schema_version", 3, "must be one of"),
    ("extra", [1, 2], "extra attribute 'extra'"),
])
def test_bad_attributes(tmp_path, name, value, match):
    arrays, attrs = fake_episode()
    with pytest.raises(ValueError, match=match):
        E.write_episode(tmp_path / "ep.h5", arrays, {**attrs, name: value})


def test_missing_attribute(tmp_path):
    arrays, attrs = fake_episode()
    del attrs["instruction"]
    with pytest.raises(ValueError, match="instruction"):
        E.write_episode(tmp_path / "ep.h5", arrays, attrs)


def test_extra_scalar_attributes_round_trip(tmp_path):
    arrays, attrs = fake_episode()
    path = E.write_episode(tmp_path / "ep.h5", arrays, {**attrs, "substeps": np.int64(2)})
    assert E.read_episode(path).attrs["substeps"] == 2


def test_crash_mid_write_leaves_nothing_a_loader_accepts(tmp_path, monkeypatch):
    arrays, attrs = fake_episode()
    calls = {"n": 0}
    original = h5py.Group.create_dataset

    def failing(self, name, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt  # e.g. Ctrl-C in the middle of the file
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(KeyboardInterrupt):
        E.write_episode(tmp_path / "ep.h5", arrays, attrs)
    assert list(tmp_path.iterdir()) == []  # the temporary file was removed too


def test_hard_kill_mid_write_leaves_only_a_hidden_tmp(tmp_path):
    script = f"""
import os, sys, h5py
sys.path.insert(0, {str(Path(__file__).parent)!r})
from conftest import fake_episode
from dtlib.data.episode import write_episode
orig = h5py.Group.create_dataset
n = [0]
def dying(self, *a, **k):
    n[0] += 1
    if n[0] == 6:
        os._exit(9)  # no cleanup at all, like SIGKILL
    return orig(self, *a, **k)
h5py.Group.create_dataset = dying
write_episode({str(tmp_path / "ep.h5")!r}, *fake_episode())
"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 1 and names[0].startswith(".ep.h5.tmp")  # .<name>.tmp<pid> (dtlib.core.io.atomic_path)
    assert E.list_episodes(tmp_path) == []
    with pytest.raises(ValueError, match="ep.h5 does not exist"):
        E.read_episode(tmp_path / "ep.h5")


def test_truncated_file_reported_by_name(tmp_path):
    path = E.write_episode(tmp_path / "trunc.h5", *fake_episode(T=20))
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 100, 200):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="trunc.h5"):
            E.read_episode(path)


def test_corrupted_chunk_reported_by_file_and_field(tmp_path):
    arrays, attrs = fake_episode(T=20)
    path = E.write_episode(tmp_path / "bad.h5", arrays, attrs)
    with h5py.File(path, "r") as f:
        offset = f["action"].id.get_chunk_info(0).byte_offset  # chunked: one chunk
    data = bytearray(path.read_bytes())
    data[offset + 10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"bad.h5: field action cannot be read"):
        E.read_episode(path)
    E.read_episode(path, keys=["obs/joint_pos"])  # the other fields are intact


def test_missing_field_and_other_schema_version_reported(tmp_path):
    path = E.write_episode(tmp_path / "ep.h5", *fake_episode())
    with h5py.File(path, "a") as f:
        del f["obs/wrist_rgb"]
    with pytest.raises(ValueError, match=r"ep.h5 is missing field 'obs/wrist_rgb'"):
        E.read_episode(path)
    path = E.write_episode(tmp_path / "v.h5", *fake_episode())
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 0
    with pytest.raises(ValueError, match=r"v.h5 has schema_version 0"):
        E.open_episode(path)
    with pytest.raises(ValueError, match="not_there.h5 does not exist"):
        E.read_episode(tmp_path / "not_there.h5")


def test_non_finite_in_file_reported(tmp_path):
    path = E.write_episode(tmp_path / "nan.h5", *fake_episode())
    with h5py.File(path, "a") as f:  # a file written by someone else's writer
        f["obs/ee_pose"][3, 2] = np.nan
    with pytest.raises(ValueError, match=r"nan.h5: obs/ee_pose holds 1 non-finite"):
        E.read_episode(path)
    with E.open_episode(path) as ep:  # lazy open checks layout only; reading the field checks values
        ep.read("action")
        with pytest.raises(ValueError, match="obs/ee_pose"):
            ep.read("obs/ee_pose", 3)


def test_wrong_dtype_in_file_reported(tmp_path):
    path = E.write_episode(tmp_path / "dt.h5", *fake_episode())
    with h5py.File(path, "a") as f:
        del f["obs/gripper"]
        f["obs/gripper"] = np.zeros(12, np.float64)
    with pytest.raises(ValueError, match="dt.h5: obs/gripper must have dtype float32"):
        E.read_episode(path)


def test_list_episodes_skips_temporary_and_hidden(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    arrays, attrs = fake_episode()
    keep = [E.write_episode(tmp_path / "a" / "x.h5", arrays, attrs),
            E.write_episode(tmp_path / "a" / "b" / "y.h5", arrays, attrs)]
    (tmp_path / "a" / ".x.h5.tmp").write_bytes(b"partial")
    (tmp_path / "a" / ".hidden.h5").write_bytes(b"partial")
    assert E.list_episodes(tmp_path) == sorted(keep)
    with pytest.raises(ValueError, match="does not exist"):
        E.list_episodes(tmp_path / "nope")


def test_data_readme_documents_the_schema():
    readme = (ROOT / "data" / "README.md").read_text()
    assert E.schema_markdown() in readme, "data/README.md is out of date: paste dtlib.data.episode.schema_markdown()"


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(T=st.integers(1, 6), H=st.integers(1, 5), W=st.integers(1, 5), h=st.integers(1, 4), w=st.integers(1, 4),
       K=st.integers(1, 3), seed=st.integers(0, 2**31 - 1))
def test_round_trip_any_sizes(tmp_path, T, H, W, h, w, K, seed):
    arrays, attrs = fake_episode(T=T, seed=seed, H=H, W=W, h=h, w=w, K=K)
    ep = E.read_episode(E.write_episode(tmp_path / "p.h5", arrays, attrs))
    assert ep.dims == {"T": T, "H": H, "W": W, "h": h, "w": w, "K": K}
    for key, value in arrays.items():
        assert ep[key].dtype == value.dtype
        np.testing.assert_array_equal(ep[key], as_read(key, value))


def test_float16_storage_is_close_idempotent_and_range_checked(tmp_path):
    arrays, attrs = fake_episode()
    ep = E.read_episode(E.write_episode(tmp_path / "a.h5", arrays, attrs))
    for key in ("obs/tactile_depth", "obs/tactile_shear"):
        x = arrays[key]
        assert E.SCHEMA[key].storage == "float16"
        np.testing.assert_allclose(ep[key], x, rtol=2.0**-11, atol=2.0**-25)  # half an ulp (subnormals: absolute)
    again = E.read_episode(E.write_episode(tmp_path / "b.h5", ep.arrays, ep.attrs))
    for key in E.SCHEMA:  # writing what was read loses nothing more
        np.testing.assert_array_equal(again[key], ep[key])
    shear = arrays["obs/tactile_shear"].copy()
    shear[1, 0, 0, 0, 1] = 1e5
    with pytest.raises(ValueError, match="obs/tactile_shear must stay within"):
        E.write_episode(tmp_path / "c.h5", {**arrays, "obs/tactile_shear": shear}, attrs)


def test_delta_coding_any_index(tmp_path):
    arrays, attrs = fake_episode(T=9)
    x = arrays["obs/tactile_rgb"]
    x[3:6] = x[0]  # a static gel: stored as zeros
    path = E.write_episode(tmp_path / "d.h5", arrays, attrs)
    with h5py.File(path, "r") as f:
        assert not f["obs/tactile_rgb"][3:6].any() and np.array_equal(f["obs/tactile_rgb"][0], x[0])
    with E.open_episode(path) as ep:
        for index in (0, 4, -1, slice(None), slice(1, 7, 2), slice(None, None, 3), slice(2, 100, 4),
                      slice(8, 0, -2), slice(5, 2), np.array([0, 2, 8]),
                      (5, 1), (slice(0, 3), 0, slice(2, 4)), (np.array([0, 3]), slice(None), 1)):
            np.testing.assert_array_equal(ep.read("obs/tactile_rgb", index), x[index])


def test_files_of_the_first_layout_still_read(tmp_path):
    """Files written before float16 maps and delta coding (float32, raw frames) read the same."""
    arrays, attrs = fake_episode()
    path = E.write_episode(tmp_path / "old.h5", arrays, attrs)
    with h5py.File(path, "a") as f:
        for key in ("obs/tactile_depth", "obs/tactile_shear", "obs/tactile_rgb"):
            del f[key]
            f.create_dataset(key, data=arrays[key], chunks=(1, *arrays[key].shape[1:]), compression="gzip")
    ep = E.read_episode(path)
    for key in ("obs/tactile_depth", "obs/tactile_shear", "obs/tactile_rgb"):
        np.testing.assert_array_equal(ep[key], arrays[key])


def test_float16_storage_has_numpys_bits_for_any_float32():
    """The writer's fast float32 → float16 conversion (OpenCV) gives exactly `astype(float16)`'s bits: random bit
    patterns (every exponent, subnormals, overflow to inf), signed zeros, rounding ties, and shapes whose last
    axis OpenCV could take for channels."""
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**32, 2**20, dtype=np.uint64).astype(np.uint32).view(np.float32)
    bits = bits[np.isfinite(bits)]
    ties = (np.arange(2**16, dtype=np.uint32) << 13 | 0x1000).view(np.float32)  # halfway between float16 values
    special = np.array([0.0, -0.0, 65504, 65519.99, 65520, -65520, 6.1e-5, 6e-8, 2.98e-8, 1e-45, -1e-45, 1e30],
                       np.float32)
    values = np.concatenate([bits, ties[np.isfinite(ties)], special])
    with np.errstate(over="ignore"):
        for x in (values[: len(values) // 4 * 4].reshape(-1, 2, 2), values[:6000].reshape(10, 2, 3, 100),
                  values[:4000].reshape(1000, 2, 2), values[:30].reshape(5, 3, 2)):
            got = E.to_storage(x, "float16")
            assert got.dtype == np.float16 and got.shape == x.shape
            assert np.array_equal(got.view(np.uint16), x.astype(np.float16).view(np.uint16))
        x = values[:24].reshape(4, 6)[:, ::2]  # not contiguous: numpy's own conversion
        assert np.array_equal(E.to_storage(x, "float16").view(np.uint16), x.astype(np.float16).view(np.uint16))

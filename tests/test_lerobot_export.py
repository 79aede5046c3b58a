"""LeRobot v3.0 export (dtlib.data.lerobot_export): layout, schemas, stats against numpy, exact round trip.

Two smoke-preset episodes of the real MuJoCo expert are exported; the checks read the files back with
pyarrow, pandas and PIL only (never through the exporter), and compare with the HDF5 arrays.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import fake_episode
from PIL import Image

from dtlib.core.paths import ROOT
from dtlib.data import generate as G
from dtlib.data import lerobot_export as L
from dtlib.data.episode import list_episodes, read_episode, write_episode

TASKS = ["usb_insert", "peg_in_hole"]
IMAGES = {"observation.images.tpv": ("obs/tpv_rgb", None), "observation.images.wrist": ("obs/wrist_rgb", None),
          "observation.images.tactile_left": ("obs/tactile_rgb", 0),
          "observation.images.tactile_right": ("obs/tactile_rgb", 1)}
EPISODE_COLUMNS = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                   "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"]


@pytest.fixture(scope="module")
def smoke_data(tmp_path_factory) -> tuple[Path, list[Path]]:
    """One real smoke-preset MuJoCo episode per task in TASKS, and a manifest listing them in TASKS order."""
    root = tmp_path_factory.mktemp("smoke")
    G.generate("mujoco", TASKS, 1, 0, "smoke", root / "gen", progress=False)
    files = [next(p for p in list_episodes(root / "gen") if f"/{t}/" in str(p)) for t in TASKS]
    manifest = root / "list.txt"
    manifest.write_text("".join(f"{p.relative_to(root)}\n" for p in files))
    return manifest, files


@pytest.fixture(scope="module")
def exported(smoke_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    L.export_lerobot(smoke_data[0], out, progress=False)
    return out


def _episodes(out: Path) -> list[dict]:
    """Rows of the episodes metadata (every meta/episodes file, in order)."""
    paths = sorted((out / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    return [row for p in paths for row in pq.read_table(p).to_pylist()]


def _frames(out: Path, row) -> pa.Table:
    """The data rows of one episode, located through the episodes metadata."""
    info = json.loads((out / "meta" / "info.json").read_text())
    path = out / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    table = pq.read_table(path)
    index = table.column("index").to_numpy()
    keep = (index >= row["dataset_from_index"]) & (index < row["dataset_to_index"])
    return table.filter(pa.array(keep))


def _decode(column: pa.ChunkedArray) -> np.ndarray:
    cells = column.to_pylist()
    assert all(c["path"] is None for c in cells)
    return np.stack([np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")) for c in cells])


def _vec(column: pa.ChunkedArray) -> np.ndarray:
    return np.asarray(column.to_pylist())


def test_layout_and_info(exported, smoke_data):
    smoke = G.get_preset("smoke")
    files = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    info = json.loads((exported / "meta" / "info.json").read_text())
    eps = [read_episode(p, keys=["action"]) for p in smoke_data[1]]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and isinstance(info["fps"], int)
    assert info["fps"] == eps[0].attrs["control_hz"]
    assert info["total_episodes"] == 2 and info["total_tasks"] == 2
    assert info["total_frames"] == sum(e.steps for e in eps)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["splits"] == {"train": "0:2"}
    assert info["chunks_size"] == 1000 and info["data_files_size_in_mb"] == 100
    feats = info["features"]
    assert list(feats) == [*IMAGES, "observation.state", "action", "timestamp", "frame_index", "episode_index",
                           "index", "task_index"]
    for key, (_, side) in IMAGES.items():
        hw = smoke.sim.image_hw if side is None else smoke.sim.tactile_hw
        assert feats[key] == {"dtype": "image", "shape": [*hw, 3], "names": ["height", "width", "channels"]}
    assert feats["observation.state"] == {"dtype": "float32", "shape": [7],
                                          "names": ["q0", "q1", "q2", "q3", "q4", "q5", "gripper"]}
    assert feats["action"] == {"dtype": "float32", "shape": [7],
                               "names": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]}
    assert feats["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        assert feats[key] == {"dtype": "int64", "shape": [1], "names": None}


def test_parquet_schemas_and_rows_per_episode(exported, smoke_data):
    info = json.loads((exported / "meta" / "info.json").read_text())
    fps = info["fps"]
    data = pq.ParquetFile(exported / "data" / "chunk-000" / "file-000.parquet")
    schema = data.schema_arrow
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for key in IMAGES:
        assert schema.field(key).type == image
    for key in ("observation.state", "action"):
        t = schema.field(key).type
        assert pa.types.is_fixed_size_list(t) and t.list_size == 7 and t.value_type == pa.float32()
    assert schema.field("timestamp").type == pa.float32()
    for key in ("frame_index", "episode_index", "index", "task_index"):
        assert schema.field(key).type == pa.int64()
    assert schema.names == list(info["features"])
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert {k for k, v in hf.items() if v["_type"] == "Image"} == set(IMAGES)
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 7, "_type": "List"}
    assert data.metadata.num_row_groups == 2  # one row group per episode, as LeRobot writes them

    eps = _episodes(exported)
    assert list(eps[0])[:len(EPISODE_COLUMNS)] == EPISODE_COLUMNS
    assert [r["episode_index"] for r in eps] == [0, 1]
    tasks = pd.read_parquet(exported / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and tasks["task_index"].tolist() == [0, 1]
    table = data.read()
    assert table.column("index").to_pylist() == list(range(info["total_frames"]))
    start = 0
    for row, path in zip(eps, smoke_data[1], strict=True):
        ep = read_episode(path, keys=["action"])
        assert row["length"] == ep.steps and row["dataset_from_index"] == start
        assert row["dataset_to_index"] == start + ep.steps
        assert row["tasks"] == [ep.attrs["instruction"]]
        assert data.metadata.row_group(int(row["episode_index"])).num_rows == ep.steps
        assert Path(row["dtlib/file"]) == path and row["dtlib/task"] == ep.attrs["task"]
        frames = _frames(exported, row)
        assert frames.num_rows == ep.steps
        assert frames.column("frame_index").to_pylist() == list(range(ep.steps))
        assert set(frames.column("episode_index").to_pylist()) == {row["episode_index"]}
        ts = frames.column("timestamp").to_numpy()
        np.testing.assert_array_equal(ts, (np.arange(ep.steps) / fps).astype(np.float32))
        (task_index,) = set(frames.column("task_index").to_pylist())
        assert tasks.index[task_index] == ep.attrs["instruction"]
        start += ep.steps


def _numpy_stats(x: np.ndarray, axes) -> dict[str, np.ndarray]:
    x = x.astype(np.float64)
    return {"min": x.min(axis=axes), "max": x.max(axis=axes), "mean": x.mean(axis=axes), "std": x.std(axis=axes)}


def _all_arrays(out: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    arrays = {key: _decode(table.column(key)) for key in IMAGES}
    for key in ("observation.state", "action"):
        arrays[key] = _vec(table.column(key))
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        arrays[key] = table.column(key).to_numpy()[:, None]
    return arrays


def test_stats_equal_numpy_over_the_data(exported):
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    arrays = _all_arrays(exported)
    assert set(stats) == set(arrays)
    for key, x in arrays.items():
        st = stats[key]
        assert set(st) == {"min", "max", "mean", "std", "count"} and st["count"] == [len(x)]
        if key in IMAGES:
            want = {k: (v / 255.0).reshape(3, 1, 1) for k, v in _numpy_stats(x, (0, 1, 2)).items()}
        else:
            want = _numpy_stats(x, 0)
        for name, value in want.items():
            got = np.asarray(st[name])
            assert got.shape == value.shape, (key, name)
            np.testing.assert_allclose(got, value, rtol=1e-9, atol=1e-15, err_msg=f"{key} {name}")  # float64 rounding
    # per-episode stats in the episodes metadata, over each episode's rows
    for row in _episodes(exported):
        frames = _frames(exported, row)
        for key in ("observation.state", "observation.images.tactile_left"):
            x = _decode(frames.column(key)) if key in IMAGES else _vec(frames.column(key))
            want = _numpy_stats(x, (0, 1, 2) if key in IMAGES else 0)
            scale = 255.0 if key in IMAGES else 1.0
            for name, value in want.items():
                got = np.asarray(row[f"stats/{key}/{name}"])
                assert got.shape == ((3, 1, 1) if key in IMAGES else (7,))
                np.testing.assert_allclose(got.reshape(-1), np.ravel(value) / scale, rtol=1e-9, atol=1e-15)
            assert row[f"stats/{key}/count"] == [frames.num_rows]


def test_round_trip_to_the_hdf5_arrays_exactly(exported, smoke_data):
    for row in _episodes(exported):
        ep = read_episode(smoke_data[1][int(row["episode_index"])])
        frames = _frames(exported, row)
        for key, (field, side) in IMAGES.items():
            want = ep[field] if side is None else ep[field][:, side]
            got = _decode(frames.column(key))
            assert got.dtype == np.uint8 and got.shape == want.shape
            np.testing.assert_array_equal(got, want, err_msg=key)
        state = np.asarray(frames.column("observation.state").to_pylist(), dtype=np.float32)
        np.testing.assert_array_equal(state[:, :6], ep["obs/joint_pos"])
        np.testing.assert_array_equal(state[:, 6], ep["obs/gripper"])
        np.testing.assert_array_equal(np.asarray(frames.column("action").to_pylist(), dtype=np.float32), ep["action"])


def test_same_input_same_bytes_and_files_roll_over(smoke_data, exported, tmp_path):
    again = tmp_path / "again"
    L.export_lerobot(smoke_data[1], again, progress=False)  # a list of files, in the manifest's order
    files = sorted(p.relative_to(exported) for p in exported.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (again / rel).read_bytes() == (exported / rel).read_bytes(), rel
    small = tmp_path / "small"  # 1 MB files, one file per chunk: each episode lands in its own chunk
    info = L.export_lerobot(smoke_data[0], small, L.LeRobotExportConfig(data_files_size_in_mb=1, chunks_size=1),
                            progress=False)
    eps = _episodes(small)
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in eps] == [(0, 0), (1, 0)]
    assert sorted(str(p.relative_to(small)) for p in (small / "data").rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet", "data/chunk-001/file-000.parquet"]
    assert info["chunks_size"] == 1 and info["data_files_size_in_mb"] == 1
    for row in eps:
        assert _frames(small, row).num_rows == row["length"]


KILL = """
import os, sys
import pyarrow.parquet as pq
from dtlib.data.lerobot_export import export_lerobot
orig = pq.ParquetWriter.write_table
def dying(self, *a, **k):
    orig(self, *a, **k)
    os._exit(9)  # killed after the first episode's rows: no cleanup at all
pq.ParquetWriter.write_table = dying
export_lerobot({data!r}, {out!r}, progress=False)
"""


def test_killed_export_leaves_nothing_a_loader_accepts(smoke_data, exported, tmp_path):
    out = tmp_path / "lerobot"
    proc = subprocess.run([sys.executable, "-c", KILL.format(data=str(smoke_data[0]), out=str(out))],
                          cwd=ROOT, capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()
    assert not out.exists()
    (tmp,) = [p for p in tmp_path.iterdir() if p.name.startswith(".lerobot.tmp")]
    assert (tmp / "data").is_dir() and not (tmp / "meta" / "info.json").exists()
    L.export_lerobot(smoke_data[0], out, progress=False)
    assert not tmp.exists()  # the dead process's leftover is removed
    assert (out / "meta" / "info.json").read_bytes() == (exported / "meta" / "info.json").read_bytes()
    assert (out / "data/chunk-000/file-000.parquet").read_bytes() == \
        (exported / "data/chunk-000/file-000.parquet").read_bytes()


def _write_fake(folder: Path, name: str, **kw) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    arrays, attrs = fake_episode(**{k: v for k, v in kw.items() if k != "control_hz"})
    if "control_hz" in kw:
        attrs["control_hz"] = kw["control_hz"]
    return write_episode(folder / name, arrays, attrs)


def test_refusals(tmp_path, smoke_data, exported):
    with pytest.raises(ValueError, match="exists; pass overwrite=True"):
        L.export_lerobot(smoke_data[0], exported, progress=False)
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="is not a LeRobot export"):
        L.export_lerobot(smoke_data[0], other, overwrite=True, progress=False)
    assert (other / "notes.txt").read_text() == "keep me"
    a = _write_fake(tmp_path / "mixed", "a.h5", T=3, H=9, W=16)
    b = _write_fake(tmp_path / "mixed", "b.h5", T=3, H=10, W=16, seed=1)
    with pytest.raises(ValueError, match="one fps and one shape per feature"):
        L.export_lerobot([a, b], tmp_path / "o", progress=False)
    c = _write_fake(tmp_path / "odd", "c.h5", T=3, control_hz=12.5)
    with pytest.raises(ValueError, match="fps must be a positive integer"):
        L.export_lerobot([c], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="twice"):
        L.export_lerobot([a, a], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="png_compression"):
        L.export_lerobot([a], tmp_path / "o", L.LeRobotExportConfig(png_compression=12), progress=False)
    with pytest.raises(ValueError, match="chunks_size"):
        L.export_lerobot([a], tmp_path / "o", L.LeRobotExportConfig(chunks_size=0), progress=False)
    assert not (tmp_path / "o").exists()
    again = L.export_lerobot([a], tmp_path / "fake", progress=False)
    assert again["total_frames"] == 3
    replaced = L.export_lerobot([a, _write_fake(tmp_path / "mixed2", "d.h5", T=4, seed=2)], tmp_path / "fake",
                                overwrite=True, progress=False)
    assert replaced["total_frames"] == 7 and replaced["total_tasks"] == 1


def test_cli(tmp_path, smoke_data):
    from dtlib.cli import main

    assert main(["export-lerobot", "--data", str(smoke_data[1][0]), "--out", str(tmp_path / "o")]) == 0
    info = json.loads((tmp_path / "o" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1
    assert main(["export-lerobot", "--data", str(smoke_data[1][0]), "--out", str(tmp_path / "o")]) == 2

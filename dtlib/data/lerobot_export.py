"""Export episode files in LeRobot's dataset format v3.0 (the demonstrations of paper §4.1 and App. A).

The paper's demonstrations are synchronized streams of two RGB views, two tactile images, proprioception
and actions at the control rate (App. A.4). LeRobot's format v3.0 stores such data as *files holding many
episodes* plus relational metadata; `export_lerobot` writes our HDF5 episodes (`dtlib.data.episode`) that
way, so LeRobot-based training stacks can read them. LeRobot itself is not a dependency (it pins an older
torch): the layout below follows LeRobot's own code and docs (``src/lerobot/datasets/utils.py``,
``io_utils.py``, ``compute_stats.py``, ``scripts/convert_dataset_v21_to_v30.py``,
``docs/source/lerobot-dataset-v3.mdx``), and nothing of it is copied.

Layout of the output folder::

    meta/info.json                                 codebase_version "v3.0", fps, features, path templates, totals
    meta/stats.json                                {feature: {min, max, mean, std, count}} over all frames
    meta/tasks.parquet                             task_index (int64) with the task string as index "task"
    meta/episodes/chunk-000/file-000.parquet       one row per episode: episode_index, tasks, length,
                                                   data/chunk_index, data/file_index, dataset_from_index,
                                                   dataset_to_index, meta/episodes/{chunk,file}_index,
                                                   stats/<feature>/<stat>, and dtlib/* provenance
    data/chunk-CCC/file-FFF.parquet                frames of many episodes, one row group per episode

Frame features (one parquet row per control step ``t``):

| feature | dtype, shape | from the episode file |
|---|---|---|
| `observation.images.tpv` | image (H, W, 3) | `obs/tpv_rgb[t]` |
| `observation.images.wrist` | image (H, W, 3) | `obs/wrist_rgb[t]` |
| `observation.images.tactile_left` / `_right` | image (h, w, 3) | `obs/tactile_rgb[t, 0]` / `[t, 1]` |
| `observation.state` | float32 (7,) | `obs/joint_pos[t]` (q0..q5, rad) then `obs/gripper[t]` (m) |
| `action` | float32 (7,) | `action[t]` (flange Δ-pose, rotation vector, gripper target) |
| `timestamp` | float32 (1,) | t / fps, fps = the `control_hz` attribute (30) |
| `frame_index`, `episode_index` | int64 (1,) | t; the episode's position in the export (0, 1, …) |
| `index`, `task_index` | int64 (1,) | the frame's position in the export; its instruction's row in tasks.parquet |

The task string of an episode is its `instruction` attribute.

Images are stored as **image features**: PNG-encoded ``struct<bytes: binary, path: string>`` cells in the
data parquet (the `datasets` ``Image`` type, which v3.0 keeps for ``dtype: "image"`` features; `path` is
null), not as MP4 videos. PNG is lossless, so the export round-trips to our uint8 arrays exactly, and it needs
no video encoder; the tactile images carry small contact signals that a lossy codec would blur. The price is
size (PNG frames compress far less than a video does). `meta/info.json` therefore has ``video_path: null``.

Statistics are exact over every frame (LeRobot samples images): vectors per dimension in float64, images
per channel over all pixels scaled to [0, 1] and shaped (3, 1, 1) as LeRobot's are. No quantiles are written.

The export is atomic: it is built in a hidden sibling folder ``.<out>.tmp<pid>`` and renamed onto `out`
when complete (`dtlib.core.io.atomic_folder`), so a killed export leaves no folder a loader would accept
(leftovers of dead processes are removed by the next export). The same input gives the same bytes.

Command line::

    python -m dtlib export-lerobot --data data/cpu/hybrid.txt --out data/cpu/lerobot
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtlib.core.io import atomic_folder, process_alive
from dtlib.data.episode import open_episode, read_episode

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
VIDEO_FILES_SIZE_IN_MB = 200  # LeRobot's default, recorded in info.json (no videos are written)

IMAGE_FEATURES = {  # LeRobot feature → (episode field, tactile side or None)
    "observation.images.tpv": ("obs/tpv_rgb", None),
    "observation.images.wrist": ("obs/wrist_rgb", None),
    "observation.images.tactile_left": ("obs/tactile_rgb", 0),
    "observation.images.tactile_right": ("obs/tactile_rgb", 1),
}
STATE_NAMES = ("q0", "q1", "q2", "q3", "q4", "q5", "gripper")
ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")
INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")
READ_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/joint_pos", "obs/gripper", "action")


@dataclass(frozen=True)
class LeRobotExportConfig:
    """How the export lays out its files."""

    data_files_size_in_mb: int = 100  # a data file takes episodes until it would pass this (LeRobot's default)
    chunks_size: int = 1000  # files per chunk-CCC folder before the next chunk starts (LeRobot's default)
    png_compression: int = 1  # zlib level of the PNG images, 0–9 (lossless at every level; 1 is fast)
    robot_type: str = "dobot_nova2"  # info.json's robot_type: the arm of docs/ARCHITECTURE.md (NOVA2_DH)


def features(image_hw: tuple[int, int], tactile_hw: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """The ``features`` of info.json (dtype, shape, names) for these image sizes, in column order."""
    out: dict[str, dict[str, Any]] = {}
    for key, (_, side) in IMAGE_FEATURES.items():
        h, w = image_hw if side is None else tactile_hw
        out[key] = {"dtype": "image", "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"]}
    out["observation.state"] = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)}
    out["action"] = {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)}
    out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in INDEX_FEATURES:
        out[key] = {"dtype": "int64", "shape": [1], "names": None}
    return out


def arrow_schema(feats: dict[str, dict[str, Any]]):
    """The data parquet schema, with the `datasets` feature types in its ``huggingface`` metadata."""
    import pyarrow as pa

    fields, hf = [], {}
    for key, ft in feats.items():
        if ft["dtype"] == "image":
            fields.append(pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
            hf[key] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            fields.append(pa.field(key, pa.from_numpy_dtype(np.dtype(ft["dtype"]))))
            hf[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            fields.append(pa.field(key, pa.list_(pa.from_numpy_dtype(np.dtype(ft["dtype"])), ft["shape"][0])))
            hf[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "List"}
    return pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": hf}})})


def encode_png(rgb: np.ndarray, level: int = 1) -> bytes:
    """One (H, W, 3) uint8 RGB image as PNG bytes (lossless)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {rgb.shape}")
    return buf.tobytes()


def _vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """min/max/mean/std (float64, per column) and count of an (N, D) array."""
    x = x.astype(np.float64)
    return {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
            "count": np.array([len(x)], dtype=np.int64)}


@dataclass
class _ImageSums:
    """Exact per-channel integer sums of uint8 images (sum, sum of squares), for stats over all pixels."""

    frames: int = 0
    pixels: int = 0
    s1: np.ndarray | None = None
    s2: np.ndarray | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None

    @classmethod
    def of(cls, images: np.ndarray) -> _ImageSums:
        """The sums of (N, …, C) uint8 images (in blocks of frames: int64 copies stay small)."""
        out = cls()
        for start in range(0, len(images), 32):
            flat = images[start:start + 32].reshape(-1, images.shape[-1]).astype(np.int64)
            out.add(cls(min(32, len(images) - start), len(flat), flat.sum(axis=0),
                        np.einsum("ij,ij->j", flat, flat), flat.min(axis=0), flat.max(axis=0)))
        return out

    def add(self, other: _ImageSums) -> None:
        if self.s1 is None:
            self.s1, self.s2, self.lo, self.hi = other.s1, other.s2, other.lo, other.hi
        else:
            self.s1, self.s2 = self.s1 + other.s1, self.s2 + other.s2
            self.lo, self.hi = np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi)
        self.frames += other.frames
        self.pixels += other.pixels

    def stats(self) -> dict[str, np.ndarray]:
        n = self.pixels
        mean = self.s1 / n
        # N² · var = N · Σx² − (Σx)², exactly in Python integers (no cancellation), then one rounding
        var = np.array([(n * int(s2) - int(s1) ** 2) / n**2 for s1, s2 in zip(self.s1, self.s2, strict=True)])
        shape = (-1, 1, 1)  # LeRobot's per-channel image stats are (C, 1, 1), in [0, 1]
        return {"min": (self.lo / 255.0).reshape(shape), "max": (self.hi / 255.0).reshape(shape),
                "mean": (mean / 255.0).reshape(shape), "std": (np.sqrt(var) / 255.0).reshape(shape),
                "count": np.array([self.frames], dtype=np.int64)}


def _resolve(data: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    from dtlib.data.dataset import resolve_files  # lazily: it imports torch

    files = resolve_files(data)
    seen: dict[Path, Path] = {}
    for f in files:
        key = Path(f).resolve()
        if key in seen:
            raise ValueError(f"data lists the episode file {f} twice; each episode is exported once")
        seen[key] = Path(f)
    return [Path(f) for f in files]


def _check_config(config: LeRobotExportConfig) -> None:
    for name in ("data_files_size_in_mb", "chunks_size"):
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"config.{name} must be an integer ≥ 1, got {v!r}")
    if config.png_compression not in range(10):
        raise ValueError(f"config.png_compression must be an integer in 0..9, got {config.png_compression!r}")


def _headers(files: list[Path]) -> tuple[int, tuple[int, int], tuple[int, int], list[dict[str, Any]]]:
    """fps, image and tactile sizes shared by all files, and each file's attributes (ValueError when they differ)."""
    attrs, first = [], None
    for path in files:
        with open_episode(path) as ep:
            hz = float(ep.attrs["control_hz"])
            shape = (round(hz) if abs(hz - round(hz)) < 1e-9 else None,
                     (ep.dims["H"], ep.dims["W"]), (ep.dims["h"], ep.dims["w"]))
            attrs.append(dict(ep.attrs))
        if shape[0] is None or shape[0] < 1:
            raise ValueError(f"episode file {path} has control_hz {hz}; LeRobot's fps must be a positive integer")
        if first is None:
            first = (path, shape)
        elif shape != first[1]:
            raise ValueError(f"episode file {path} has (fps, image HW, tactile HW) = {shape} but {first[0]} has "
                             f"{first[1]}; one LeRobot dataset has one fps and one shape per feature")
    return first[1][0], first[1][1], first[1][2], attrs


def _listify(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _stale_temps(out: Path) -> None:
    """Remove ``.<out>.tmp<pid>`` / ``.<out>.old<pid>`` folders that processes no longer alive left."""
    for p in out.parent.glob(f".{out.name}.*"):
        tail = p.name[len(out.name) + 2:]
        for tag in ("tmp", "old"):
            if tail.startswith(tag) and tail[len(tag):].isdigit() and not process_alive(int(tail[len(tag):])):
                shutil.rmtree(p, ignore_errors=True)


def _is_export(folder: Path) -> bool:
    try:
        return json.loads((folder / INFO_PATH).read_text()).get("codebase_version") == CODEBASE_VERSION
    except (OSError, ValueError, AttributeError):
        return False




def export_lerobot(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike,
                   config: LeRobotExportConfig = LeRobotExportConfig(), overwrite: bool = False,
                   progress: bool = True) -> dict[str, Any]:
    """Write the episodes of `data` (a folder, a manifest ``.txt`` or a list of files) to `out` in LeRobot v3.0.

    Episodes keep the order of `data` (a folder: sorted paths). Refuses (ValueError, before writing) an
    existing `out` unless `overwrite`, files listed twice, and files whose fps or image sizes differ.
    Returns the info.json written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    _check_config(config)
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"--out {out} exists and is not a folder")
        if not overwrite:
            raise ValueError(f"--out {out} exists; pass overwrite=True (--overwrite) to replace it")
        if any(out.iterdir()) and not _is_export(out):
            raise ValueError(f"--out {out} is not a LeRobot export (no {INFO_PATH} of codebase_version "
                             f"{CODEBASE_VERSION}); --overwrite replaces only an earlier export or an empty folder")
    files = _resolve(data)
    fps, image_hw, tactile_hw, attrs = _headers(files)
    tasks: list[str] = []
    for a in attrs:
        if a["instruction"] not in tasks:
            tasks.append(a["instruction"])
    feats = features(image_hw, tactile_hw)
    schema = arrow_schema(feats)
    vectors: dict[str, list[np.ndarray]] = {k: [] for k, ft in feats.items() if ft["dtype"] != "image"}
    images = {k: _ImageSums() for k in IMAGE_FEATURES}
    episodes: list[dict[str, Any]] = []
    limit = config.data_files_size_in_mb * 1024**2
    _stale_temps(out)
    with atomic_folder(out) as tmp:
        chunk, file, size, writer, frames = 0, 0, 0, None, 0
        try:
            for e, path in enumerate(tqdm(files, desc="export-lerobot", unit="ep", disable=not progress)):
                ep = read_episode(path, keys=READ_KEYS)
                T = ep.steps
                task_index = tasks.index(ep.attrs["instruction"])
                cols: dict[str, Any] = {}
                ep_stats: dict[str, dict[str, np.ndarray]] = {}
                for key, (field, side) in IMAGE_FEATURES.items():
                    frames_rgb = ep[field] if side is None else ep[field][:, side]
                    pngs = [encode_png(f, config.png_compression) for f in frames_rgb]
                    cols[key] = pa.StructArray.from_arrays(
                        [pa.array(pngs, pa.binary()), pa.nulls(T, pa.string())], names=["bytes", "path"])
                    sums = _ImageSums.of(frames_rgb)
                    images[key].add(sums)
                    ep_stats[key] = sums.stats()
                values = {
                    "observation.state": np.concatenate([ep["obs/joint_pos"], ep["obs/gripper"][:, None]], axis=1),
                    "action": ep["action"],
                    "timestamp": (np.arange(T, dtype=np.float64) / fps).astype(np.float32)[:, None],
                    "frame_index": np.arange(T, dtype=np.int64)[:, None],
                    "episode_index": np.full((T, 1), e, dtype=np.int64),
                    "index": frames + np.arange(T, dtype=np.int64)[:, None],
                    "task_index": np.full((T, 1), task_index, dtype=np.int64),
                }
                for key, v in values.items():
                    v = np.ascontiguousarray(v, dtype=feats[key]["dtype"])
                    vectors[key].append(v)
                    ep_stats[key] = _vector_stats(v)
                    flat = pa.array(v.reshape(-1))
                    cols[key] = flat if v.shape[1] == 1 and feats[key]["shape"] == [1] else \
                        pa.FixedSizeListArray.from_arrays(flat, v.shape[1])
                table = pa.Table.from_arrays([cols[k] for k in feats], schema=schema)
                if writer is not None and size + table.nbytes >= limit:  # LeRobot's rule: the file is full
                    writer.close()
                    writer, size = None, 0
                    file += 1
                    if file == config.chunks_size:
                        chunk, file = chunk + 1, 0
                if writer is None:
                    target = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(target, schema, compression="snappy")
                writer.write_table(table)  # one row group per episode
                size += table.nbytes
                row = {"episode_index": e, "tasks": [ep.attrs["instruction"]], "length": T,
                       "data/chunk_index": chunk, "data/file_index": file,
                       "dataset_from_index": frames, "dataset_to_index": frames + T,
                       "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                for key, st in _listify(ep_stats).items():
                    for name, value in st.items():
                        row[f"stats/{key}/{name}"] = value
                row.update({"dtlib/file": str(path), "dtlib/engine": ep.attrs["engine"],
                            "dtlib/task": ep.attrs["task"], "dtlib/seed": int(ep.attrs["seed"]),
                            "dtlib/variant": ep.attrs["variant"], "dtlib/preset": ep.attrs["preset"]})
                episodes.append(row)
                frames += T
        finally:
            if writer is not None:
                writer.close()
        meta = tmp / "meta"
        meta.mkdir()
        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(episodes), ep_path, compression="snappy")
        _write_tasks(tmp / TASKS_PATH, tasks)
        stats = {k: _vector_stats(np.concatenate(v)) for k, v in vectors.items()}
        stats.update({k: s.stats() for k, s in images.items()})
        (tmp / STATS_PATH).write_text(json.dumps(_listify({k: stats[k] for k in feats}), indent=2) + "\n")
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": config.robot_type,
            "total_episodes": len(files), "total_frames": frames, "total_tasks": len(tasks),
            "chunks_size": config.chunks_size, "data_files_size_in_mb": config.data_files_size_in_mb,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps, "splits": {"train": f"0:{len(files)}"},
            "data_path": DATA_PATH, "video_path": None, "features": feats,
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
    return info


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as LeRobot writes it: column task_index, the task string as the pandas index "task"."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    df = pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=pd.Index(tasks, name="task"))
    pq.write_table(pa.Table.from_pandas(df), path, compression="snappy")


def _cmd_export(args: argparse.Namespace) -> int:
    try:
        config = LeRobotExportConfig(data_files_size_in_mb=args.data_file_mb)
        info = export_lerobot(args.data, args.out, config, overwrite=args.overwrite)
    except ValueError as err:  # bad arguments or a bad file: say so without a traceback
        print(f"python -m dtlib export-lerobot: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames, {info['total_tasks']} tasks at {info['fps']} fps")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-lerobot", help="write episodes in LeRobot's dataset format v3.0")
    p.add_argument("--data", required=True, help="episode folder, manifest .txt (e.g. data/cpu/hybrid.txt) or .h5")
    p.add_argument("--out", required=True, help="dataset folder to create (meta/, data/)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--data-file-mb", type=int, default=LeRobotExportConfig.data_files_size_in_mb,
                   help="start a new data parquet file past this size (MB)")
    p.set_defaults(func=_cmd_export)

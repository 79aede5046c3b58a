"""Episode files: one HDF5 file per demonstration, schema version 2 (docs/ARCHITECTURE.md §5, paper App. A.4).

The paper logs every modality "with strict step-level synchronization; if any modality is missing
at a timestep, the entire episode is discarded" (App. A.4). Here that is a schema: `SCHEMA` lists
every array of an episode (HDF5 path → shape pattern, dtype, unit, frame, description) and
`ATTRS` every file attribute. It is the single source of truth; `data/README.md` is generated
from it (`schema_markdown()`), and both the writer and the reader validate against it.

Shape patterns use the symbols ``T`` (control steps, 30 Hz), ``H, W`` (RGB image size,
``preset.sim.image_hw``), ``h, w`` (tactile size, ``preset.sim.tactile_hw``) and ``K`` (task objects);
each symbol must take one value across the whole file. Sides are ordered ``("left", "right")``.

- `write_episode(path, arrays, attrs)` validates everything first (missing or unknown key, dtype,
  shape, inconsistent ``T``, non-finite floats, out-of-range values: `ValueError` naming the key),
  then writes ``.<name>.tmp<pid>`` in the same folder and renames it with `os.replace`
  (`dtlib.core.io.atomic_path`), so a crash leaves no file that looks like an episode (loaders only
  take ``*.h5`` not starting with ``.``).
  Images are chunked one frame per chunk (random access by the data loader) and Zstandard-1 compressed
  (`hdf5plugin`'s filter 32015; a plain h5py reader needs ``import hdf5plugin`` first); float fields use the
  shuffle filter before it. Zstandard-1 replaced gzip-1 in the sixteenth session: on the cpu preset's
  episodes it writes the image fields in 0.94 instead of 1.53 ms a step and makes the files 10 % smaller
  (5.05 vs 5.64 MB an episode; `bench/episode_io.py`); files written with gzip still read.
  The two tactile float maps (indentation, shear) are
  stored as float16 (relative error ≤ 2⁻¹¹, i.e. < 1 µm at the gel's 4 mm) and read back as float32:
  in float32 the shear field alone was 70 kB a step compressed and 4 ms a step to write at the cpu
  preset, in float16 15 kB and 1.2 ms (measured on the first cpu-preset episodes). The tactile
  RGB is stored losslessly as frame 0 followed by ``(x[t] − x[0]) mod 256`` (dataset attribute
  ``encoding = "delta_frame0_mod256"``): the gel's static background and markers become zeros, which
  took it from 84 to 32 kB a step. The float16 conversion goes through OpenCV (`to_storage`, numpy's bits,
  a sixth of its time). Every dataset carries a Fletcher-32 checksum, so a flipped byte
  is reported on read instead of returned. Timestamps are off, so the same arrays give the same
  bytes.
- `read_episode(path, keys=None) -> Episode` reads and validates (names the file and the field when
  something is missing, truncated, corrupted, non-finite or of another schema version).
- `open_episode(path) -> EpisodeFile` opens lazily for random frame access (validates attributes,
  keys, shapes and dtypes on open; `EpisodeFile.read(key, index)` decodes and checks the values it
  reads).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtlib.core.io import atomic_path

SCHEMA_VERSION = 2  # 2: + privileged/command_offset (DART's perturbation, for chunk-consistent labels)
ENGINES = ("mujoco", "pybullet")
TASK_NAMES = ("peg_in_hole", "usb_insert", "gear_assembly", "tool_stabilization")
SIDES = ("left", "right")
SYMBOLS = ("T", "H", "W", "h", "w", "K")
ZSTD_FILTER = 32015  # HDF5's registered id of the Zstandard filter (hdf5plugin.Zstd)
COMPRESSION_LEVEL = 1  # Zstandard level: 1 is the fastest; 10 % smaller than gzip-1, 1.6× faster to write
DELTA_ENCODING = "delta_frame0_mod256"  # dataset attribute `encoding` of delta-coded fields


@dataclass(frozen=True)
class FieldSpec:
    """One array of an episode file."""

    shape: tuple[str | int, ...]  # shape pattern: symbols from SYMBOLS or fixed sizes
    dtype: str  # numpy dtype name the array must have exactly
    unit: str  # physical unit ("" when dimensionless)
    frame: str  # coordinate frame the values are expressed in ("" when none)
    description: str  # one sentence for data/README.md
    image: bool = False  # stored one frame per chunk (read frame by frame by the loader)
    min_value: float | None = None  # smallest allowed value (checked on write and read)
    max_value: float | None = None  # largest allowed value
    last_min: float | None = None  # smallest allowed value of the last axis' final entry only
    last_max: float | None = None  # largest allowed value of the last axis' final entry only
    storage: str | None = None  # on-disk dtype when it differs from `dtype` (read back as `dtype`)
    delta: bool = False  # frames t ≥ 1 stored as (x[t] − x[0]) mod 256 (lossless; uint8 fields only)


@dataclass(frozen=True)
class AttrSpec:
    """One attribute of an episode file."""

    kind: type  # python type the value must have (int, float, str, bool)
    description: str  # one sentence for data/README.md
    choices: tuple[Any, ...] | None = None  # allowed values, when restricted


SCHEMA: dict[str, FieldSpec] = {
    "obs/tpv_rgb": FieldSpec(("T", "H", "W", 3), "uint8", "", "image (row-major, top-left origin)",
                             "third-person RGB render", image=True),
    "obs/wrist_rgb": FieldSpec(("T", "H", "W", 3), "uint8", "", "image (row-major, top-left origin)",
                               "wrist-camera RGB render (camera on the flange)", image=True),
    "obs/tactile_rgb": FieldSpec(("T", 2, "h", "w", 3), "uint8", "", "sensor image per side",
                                 "GelSight-style tactile image per finger (dtlib.tactile.render_rgb)",
                                 image=True, delta=True),
    "obs/tactile_depth": FieldSpec(("T", 2, "h", "w"), "float32", "mm", "sensor image per side",
                                   "indentation of the object into the gel (0 = no contact)",
                                   image=True, min_value=0.0, storage="float16"),
    "obs/tactile_shear": FieldSpec(("T", 2, "h", "w", 2), "float32", "mm", "sensor x, y",
                                   "tangential displacement of the gel surface", image=True,
                                   storage="float16"),
    "obs/joint_pos": FieldSpec(("T", 6), "float32", "rad", "joint space (NOVA2_DH order)",
                               "arm joint positions q0..q5"),
    "obs/ee_pose": FieldSpec(("T", 7), "float32", "m, quaternion wxyz", "robot base",
                             "flange pose: position x y z then unit quaternion w x y z"),
    "obs/gripper": FieldSpec(("T",), "float32", "m", "", "opening between the two gel surfaces",
                             min_value=0.0),
    "obs/sensor_pose": FieldSpec(("T", 2, 4, 4), "float32", "m", "robot base",
                                 "T_base_sensor per finger (homogeneous transform)"),
    "obs/box_wrist": FieldSpec(("T", 2, 5), "float32", "px, visibility in [0, 1]", "wrist image",
                               "sensor box u0 v0 u1 v1 + visibility per side; all 0 when out of view",
                               last_min=0.0, last_max=1.0),
    "obs/box_tpv": FieldSpec(("T", 2, 5), "float32", "px, visibility in [0, 1]", "TPV image",
                             "sensor box u0 v0 u1 v1 + visibility per side; all 0 when out of view",
                             last_min=0.0, last_max=1.0),
    "action": FieldSpec(("T", 7), "float32", "m, rad, m", "robot base",
                        "flange Δ-pose (dx dy dz, rotation vector) + gripper target opening"),
    "privileged/object_pose": FieldSpec(("T", "K", 7), "float32", "m, quaternion wxyz", "robot base",
                                        "pose of each task object (position + quaternion w x y z)"),
    "privileged/in_hand_offset": FieldSpec(("T", 3), "float32", "m, m, rad", "flange",
                                           "held object's grasp relative to the nominal one "
                                           "(`dtlib.sim.tasks.in_hand_offset`): along = grasp centre's flange z "
                                           "minus its nominal, across = its flange x, tilt = rotation about "
                                           "flange y (the closing axis), 0 when nominal"),
    "privileged/contact_force": FieldSpec(("T", 2), "float32", "N", "sensor normal",
                                          "normal force on each gel", min_value=0.0),
    "privileged/command_offset": FieldSpec(("T", 2), "float32", "m", "robot base x, y",
                                           "offset DART added to the executed flange command at this step "
                                           "(`dtlib.sim.dart`; 0 when off): the recorded action stays the expert's"),
}

ATTRS: dict[str, AttrSpec] = {
    "schema_version": AttrSpec(int, "schema version of the file (this is version 2)", (SCHEMA_VERSION,)),
    "task": AttrSpec(str, "task name", TASK_NAMES),
    "engine": AttrSpec(str, "simulator that produced the episode", ENGINES),
    "seed": AttrSpec(int, "seed of the attempt (the rollout is a pure function of it)"),
    "success": AttrSpec(bool, "the task's success test held at the end"),
    "instruction": AttrSpec(str, "language instruction given to the policy"),
    "preset": AttrSpec(str, "preset the episode was generated with", ("smoke", "cpu", "paper")),
    "variant": AttrSpec(str, "object variant (e.g. the peg cross-section)"),
    "control_hz": AttrSpec(float, "control frequency of obs/action, Hz"),
    "physics_dt": AttrSpec(float, "physics timestep used by the simulator, s"),
}

_EXTRA_ATTR_TYPES = (str, int, float, bool)


@dataclass(frozen=True)
class Episode:
    """An episode read into memory: `arrays` keyed by HDF5 path, `attrs` as python scalars."""

    path: Path  # file it was read from
    arrays: dict[str, np.ndarray]  # HDF5 path → array
    attrs: dict[str, Any]  # file attributes (schema + extras)
    dims: dict[str, int] = field(default_factory=dict)  # value of every shape symbol

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return self.dims["T"]


def _fmt_shape(pattern: Sequence[str | int]) -> str:
    return "(" + ", ".join(str(s) for s in pattern) + ("," if len(pattern) == 1 else "") + ")"


def match_shape(key: str, shape: tuple[int, ...], dims: dict[str, int], where: str = "") -> None:
    """Check `shape` against `SCHEMA[key].shape`, binding symbols in `dims` (updated in place)."""
    pattern = SCHEMA[key].shape
    prefix = f"{where}: " if where else ""
    if len(shape) != len(pattern):
        raise ValueError(f"{prefix}{key} must have shape {_fmt_shape(pattern)}, got {shape}")
    for size, sym in zip(shape, pattern, strict=True):
        if isinstance(sym, int):
            if size != sym:
                raise ValueError(f"{prefix}{key} must have shape {_fmt_shape(pattern)}, got {shape}")
            continue
        if size < 1:
            raise ValueError(f"{prefix}{key}: {sym} must be ≥ 1, got shape {shape}")
        if sym in dims and dims[sym] != size:
            what = "steps T" if sym == "T" else f"size {sym}"
            raise ValueError(f"{prefix}{key} has {what} = {size} but earlier fields have {dims[sym]} "
                             f"(shape {shape}, expected {_fmt_shape(pattern)})")
        dims[sym] = size


def check_values(key: str, array: np.ndarray, where: str = "") -> None:
    """Finite floats and the schema's value ranges, else ValueError naming `key` (and `where`)."""
    spec = SCHEMA[key]
    prefix = f"{where}: " if where else ""
    # the extremes, once: a NaN or an infinity shows in them (no temporary of the array's size)
    lo, hi = (array.min(), array.max()) if array.size else (0, 0)
    if array.dtype.kind == "f" and not (np.isfinite(lo) and np.isfinite(hi)):
        bad = ~np.isfinite(array)
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{prefix}{key} holds {int(bad.sum())} non-finite values "
                         f"(first at index {idx}: {array[idx]})")
    if spec.storage is not None and array.size and max(-lo, hi) > np.finfo(spec.storage).max:
        raise ValueError(f"{prefix}{key} must stay within ±{np.finfo(spec.storage).max} "
                         f"(stored as {spec.storage}), got max |x| = {np.abs(array).max()}")
    if spec.min_value is not None and array.size and lo < spec.min_value:
        raise ValueError(f"{prefix}{key} must be ≥ {spec.min_value}, got min {lo}")
    if spec.max_value is not None and array.size and hi > spec.max_value:
        raise ValueError(f"{prefix}{key} must be ≤ {spec.max_value}, got max {hi}")
    if spec.last_min is not None or spec.last_max is not None:
        last = array[..., -1]
        lo, hi = spec.last_min, spec.last_max
        if (lo is not None and last.min() < lo) or (hi is not None and last.max() > hi):
            raise ValueError(f"{prefix}{key}: last entry (visibility) must lie in [{lo}, {hi}], "
                             f"got [{last.min()}, {last.max()}]")


def _check_attr(name: str, value: Any, where: str = "") -> Any:
    prefix = f"{where}: " if where else ""
    if name in ATTRS:
        spec = ATTRS[name]
        if spec.kind is float and isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = float(value)
        if spec.kind is int and isinstance(value, np.integer):
            value = int(value)
        if spec.kind is bool and isinstance(value, np.bool_):
            value = bool(value)
        if spec.kind is float and isinstance(value, np.floating):
            value = float(value)
        if not isinstance(value, spec.kind) or (spec.kind is int and isinstance(value, bool)):
            raise ValueError(f"{prefix}attribute {name!r} must be {spec.kind.__name__}, "
                             f"got {type(value).__name__} {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise ValueError(f"{prefix}attribute {name!r} must be one of {spec.choices}, got {value!r}")
        if spec.kind is float and not np.isfinite(value):
            raise ValueError(f"{prefix}attribute {name!r} must be finite, got {value!r}")
        return value
    if isinstance(value, np.generic):
        value = value.item()
    if not isinstance(value, _EXTRA_ATTR_TYPES):
        raise ValueError(f"{prefix}extra attribute {name!r} must be a str/int/float/bool scalar, "
                         f"got {type(value).__name__}")
    return value


def h5py_with_filters():
    """h5py, with hdf5plugin's filters (Zstandard) registered: every reader and writer of episodes imports it
    through here."""
    import h5py
    import hdf5plugin  # noqa: F401 - registers the filters with HDF5 on import

    return h5py


def compression_kwargs(shuffle: bool) -> dict[str, Any]:
    """`h5py.Group.create_dataset` keywords of an image field: Zstandard level `COMPRESSION_LEVEL`, after the
    byte shuffle filter when `shuffle` (float fields)."""
    import hdf5plugin

    return {**hdf5plugin.Zstd(clevel=COMPRESSION_LEVEL), "shuffle": bool(shuffle)}


def validate_episode(arrays: Mapping[str, Any], attrs: Mapping[str, Any]) -> tuple[dict, dict, dict]:
    """Validate a whole episode; return (arrays as numpy, attrs as python scalars, dims)."""
    if not isinstance(arrays, Mapping):
        raise ValueError(f"arrays must be a mapping from HDF5 path to array, got {type(arrays).__name__}")
    if not isinstance(attrs, Mapping):
        raise ValueError(f"attrs must be a mapping, got {type(attrs).__name__}")
    missing = [k for k in SCHEMA if k not in arrays]
    if missing:
        raise ValueError(f"arrays is missing {missing} (schema version {SCHEMA_VERSION}: see data/README.md)")
    unknown = [k for k in arrays if k not in SCHEMA]
    if unknown:
        raise ValueError(f"arrays has unknown keys {unknown}; add them to dtlib.data.episode.SCHEMA first")
    out: dict[str, np.ndarray] = {}
    dims: dict[str, int] = {}
    for key, spec in SCHEMA.items():
        value = arrays[key]
        if not isinstance(value, np.ndarray):
            raise ValueError(f"{key} must be a numpy array of dtype {spec.dtype}, got {type(value).__name__}")
        if value.dtype != np.dtype(spec.dtype):
            raise ValueError(f"{key} must have dtype {spec.dtype}, got {value.dtype}")
        match_shape(key, value.shape, dims)
        check_values(key, value)
        out[key] = np.ascontiguousarray(value)
    attrs = dict(attrs)
    attrs.setdefault("schema_version", SCHEMA_VERSION)
    missing_attrs = [k for k in ATTRS if k not in attrs]
    if missing_attrs:
        raise ValueError(f"attrs is missing {missing_attrs}")
    clean = {str(name): _check_attr(str(name), value) for name, value in attrs.items()}
    return out, clean, dims


def _chunks(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """One frame per chunk for images (random access), one chunk for the small arrays."""
    if SCHEMA[key].image:
        return (1, *shape[1:])
    return tuple(shape)


def write_episode(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> Path:
    """Validate, then atomically write one episode to `path` (``*.h5``); return the path.

    Nothing is written when validation fails. The file appears under its final name only when
    complete (temporary ``.<name>.tmp<pid>`` + `os.replace`, `dtlib.core.io.atomic_path`); an existing
    file is replaced.
    """

    path = Path(path)
    if path.suffix != ".h5" or path.name.startswith("."):
        raise ValueError(f"path must name a '*.h5' file not starting with '.', got {path}")
    if not path.parent.is_dir():
        raise ValueError(f"path's folder {path.parent} does not exist")
    data, clean_attrs, _ = validate_episode(arrays, attrs)
    return write_validated(path, data, clean_attrs)


def write_validated(path: Path, data: dict[str, np.ndarray], clean_attrs: dict[str, Any]) -> Path:
    """Atomically write what `validate_episode` returned (no second validation pass)."""
    h5py = h5py_with_filters()

    with atomic_path(path) as tmp, h5py.File(tmp, "w", libver="earliest", track_order=False) as f:
        for key in sorted(clean_attrs):
            value = clean_attrs[key]
            f.attrs[key] = np.bool_(value) if isinstance(value, bool) else value
        for key, value in data.items():
            spec = SCHEMA[key]
            kwargs: dict[str, Any] = {"track_times": False, "fletcher32": True,
                                      "chunks": _chunks(key, value.shape)}
            if spec.image:
                kwargs.update(compression_kwargs(value.dtype.kind == "f"))
            if spec.storage is not None:
                value = to_storage(value, spec.storage)
            if spec.delta:
                value = encode_delta(value)
            dset = f.create_dataset(key, data=value, **kwargs)
            if spec.delta:
                dset.attrs["encoding"] = DELTA_ENCODING
    return path


def to_storage(x: np.ndarray, storage: str) -> np.ndarray:
    """`x.astype(storage)`, with float32 → float16 through OpenCV's vectorised conversion: the same bits as
    numpy's (round to nearest even, overflow to ±inf, subnormals kept; tests/test_episode.py compares the two
    over random bit patterns) in a sixth of the time (measured: 0.4 → 0.07 ms of a cpu-preset step's writing)."""
    if np.dtype(storage) == np.float16 and x.dtype == np.float32 and x.ndim >= 2 and x.size and x.flags.c_contiguous:
        import cv2

        # one channel, (rows, columns): OpenCV would read a last axis of ≤ 4 as channels and the scalar 1.0
        # as (1, 0, 0, 0), one factor per channel
        out = cv2.multiply(x.reshape(x.shape[0], -1), 1.0, dtype=cv2.CV_16F)  # × 1.0 keeps −0.0 (+ 0.0 would not)
        return out.view(np.float16).reshape(x.shape)
    return x.astype(storage)


def encode_delta(x: np.ndarray) -> np.ndarray:
    """Frame 0 as is, frames t ≥ 1 as (x[t] − x[0]) mod 256: a static gel background becomes zeros."""
    out = x.copy()
    out[1:] -= x[0]  # uint8 arithmetic wraps modulo 256, so this is lossless
    return out


def decode_delta(stored: np.ndarray, frame0: np.ndarray, index: Any, steps: int) -> np.ndarray:
    """Invert `encode_delta` for `stored = dataset[index]` (index: int, slice, int array or a tuple of them)."""
    first, rest = (index[0], index[1:]) if isinstance(index, tuple) else (index, ())
    if first is Ellipsis:
        first, rest = slice(None), ()
        if stored.ndim != frame0.ndim + 1:
            raise ValueError("decode_delta supports Ellipsis only as the whole index")
    ref = frame0[rest] if rest else frame0
    if np.ndim(first) == 0 and not isinstance(first, slice):
        t = int(first) % steps
        return stored if t == 0 else stored + ref
    times = np.arange(steps)[first]
    out = np.array(stored, copy=True)
    out[times != 0] += ref
    return out


def _open_h5(path: Path):
    h5py = h5py_with_filters()

    if not path.is_file():
        raise ValueError(f"episode file {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"episode file {path} cannot be opened as HDF5 (truncated or corrupted?): {err}") from err


def _read_attrs(f: Any, path: Path) -> dict[str, Any]:
    raw = {}
    for name in f.attrs:
        value = f.attrs[name]
        if isinstance(value, bytes):
            value = value.decode()
        if isinstance(value, np.generic):
            value = value.item()
        raw[name] = value
    version = raw.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ValueError(f"episode file {path} has schema_version {version!r}; this code reads "
                         f"version {SCHEMA_VERSION} (regenerate the dataset)")
    missing = [k for k in ATTRS if k not in raw]
    if missing:
        raise ValueError(f"episode file {path} is missing attributes {missing}")
    return {k: _check_attr(k, v, where=f"episode file {path}") for k, v in raw.items()}


def _check_layout(f: Any, path: Path) -> dict[str, int]:
    import h5py

    dims: dict[str, int] = {}
    where = f"episode file {path}"
    for key, spec in SCHEMA.items():
        obj = f.get(key)
        if not isinstance(obj, h5py.Dataset):
            raise ValueError(f"{where} is missing field {key!r}")
        allowed = {np.dtype(spec.dtype)} | ({np.dtype(spec.storage)} if spec.storage else set())
        if obj.dtype not in allowed:  # float32 maps of files written before float16 storage still read
            want = " or ".join(sorted(str(d) for d in allowed))
            raise ValueError(f"{where}: {key} must have dtype {want}, got {obj.dtype}")
        match_shape(key, obj.shape, dims, where=where)
    return dims


class EpisodeFile:
    """A lazily opened, layout-validated episode (use as a context manager or call `close`)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._f = _open_h5(self.path)
        self._frame0: dict[str, np.ndarray] = {}  # first frame of delta-coded fields, read once
        self._dsets: dict[str, Any] = {}  # h5py datasets already looked up
        try:
            self.attrs = _read_attrs(self._f, self.path)
            self.dims = _check_layout(self._f, self.path)
        except BaseException:
            self._f.close()
            raise

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return self.dims["T"]

    def read(self, key: str, index: Any = slice(None), check: bool = True) -> np.ndarray:
        """Read `key[index]`; wrap HDF5 read errors (corrupted chunk) in a ValueError naming file and key."""
        if key not in SCHEMA:
            raise ValueError(f"key must be one of {list(SCHEMA)}, got {key!r}")
        if isinstance(index, slice) and index.step not in (None, 1):
            # HDF5 reads a strided selection of chunked, compressed data about 10× slower than the
            # contiguous range it spans (measured: 1.4 s vs 0.13 s for an episode's tactile fields),
            # and h5py refuses negative steps: read the range, then step through it in memory
            rows = np.arange(self.dims["T"])[index]
            if not len(rows):
                return self.read(key, slice(0, 0), check)
            return self.read(key, slice(int(rows.min()), int(rows.max()) + 1), check)[rows - rows.min()]
        try:
            dset = self._dsets.get(key)
            if dset is None:
                dset = self._dsets[key] = self._f[key]
            value = dset[index]
            if SCHEMA[key].storage is not None:
                value = np.asarray(value).astype(SCHEMA[key].dtype)
            if dset.attrs.get("encoding") == DELTA_ENCODING:
                if key not in self._frame0:
                    self._frame0[key] = dset[0]
                value = decode_delta(value, self._frame0[key], index, self.dims["T"])
        except (OSError, RuntimeError, KeyError) as err:
            raise ValueError(f"episode file {self.path}: field {key} cannot be read "
                             f"(truncated or corrupted?): {err}") from err
        if check:
            check_values(key, np.asarray(value), where=f"episode file {self.path}")
        return value

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> EpisodeFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_episode(path: str | os.PathLike) -> EpisodeFile:
    """Open one episode for lazy reads; attributes, keys, dtypes and shapes are validated now."""
    return EpisodeFile(path)


def read_episode(path: str | os.PathLike, keys: Iterable[str] | None = None) -> Episode:
    """Read (all or `keys` of) one episode and validate it completely; ValueError names file and field."""
    wanted = list(SCHEMA) if keys is None else list(keys)
    unknown = [k for k in wanted if k not in SCHEMA]
    if unknown:
        raise ValueError(f"keys must be fields of the schema {list(SCHEMA)}, got unknown {unknown}")
    with open_episode(path) as ep:
        arrays = {key: ep.read(key) for key in wanted}
        return Episode(path=ep.path, arrays=arrays, attrs=dict(ep.attrs), dims=dict(ep.dims))


def is_episode_name(name: str) -> bool:
    """True for names a loader takes as an episode: ``*.h5`` not hidden (temporary files are hidden)."""
    return name.endswith(".h5") and not name.startswith(".")


def list_episodes(folder: str | os.PathLike) -> list[Path]:
    """All episode files under `folder` (recursive, sorted); temporary ``.*.tmp*`` files are ignored."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"folder {folder} does not exist")
    return sorted(p for p in folder.rglob("*.h5") if is_episode_name(p.name)
                  and not any(part.startswith(".") for part in p.relative_to(folder).parts[:-1]))


def schema_markdown() -> str:
    """The field and attribute tables of data/README.md, generated from `SCHEMA` and `ATTRS`."""
    lines = [f"Schema version {SCHEMA_VERSION}. Symbols: `T` control steps, `H, W` = `preset.sim.image_hw`, "
             "`h, w` = `preset.sim.tactile_hw`, `K` task objects. Sides are ordered `(\"left\", \"right\")`.",
             "", "| key | shape | dtype | unit | frame | description |", "|---|---|---|---|---|---|"]
    for key, s in SCHEMA.items():
        extra = []
        if s.min_value is not None:
            extra.append(f"≥ {s.min_value:g}")
        if s.last_min is not None:
            extra.append(f"last entry in [{s.last_min:g}, {s.last_max:g}]")
        if s.storage is not None:
            extra.append(f"stored as {s.storage}, read back as {s.dtype}")
        if s.delta:
            extra.append("frames t ≥ 1 stored as (x[t] − x[0]) mod 256, attribute encoding = "
                         f"\"{DELTA_ENCODING}\"")
        desc = s.description + (f" ({', '.join(extra)})" if extra else "")
        lines.append(f"| `{key}` | {_fmt_shape(s.shape)} | {s.dtype} | {s.unit} | {s.frame} | {desc} |")
    lines += ["", "| attribute | type | description |", "|---|---|---|"]
    for name, a in ATTRS.items():
        choices = f" (one of {', '.join(map(str, a.choices))})" if a.choices else ""
        lines.append(f"| `{name}` | {a.kind.__name__} | {a.description}{choices} |")
    return "\n".join(lines)


README_BEGIN = "<!-- schema:begin (generated by dtlib.data.episode.update_readme) -->"
README_END = "<!-- schema:end -->"


def update_readme(path: str | os.PathLike) -> Path:
    """Replace the generated schema block of `path` (data/README.md) with `schema_markdown()`."""
    path = Path(path)
    text = path.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{path} must contain the markers {README_BEGIN!r} and {README_END!r}")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    path.write_text(f"{head}{README_BEGIN}\n{schema_markdown()}\n{README_END}{tail}")
    return path


if __name__ == "__main__":
    from dtlib.core.paths import ROOT

    print("updated", update_readme(ROOT / "data" / "README.md"))

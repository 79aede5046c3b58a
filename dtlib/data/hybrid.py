"""The hybrid dataset: simulated and "real" demonstrations mixed at a chosen ratio (paper §4.1, Fig. data-composition).

The paper trains on 80 % simulated (IsaacSim) and 20 % real demonstrations per task. Here the MuJoCo
twin is "sim" and the PyBullet twin plays "real" (docs/ARCHITECTURE.md §4). `build_manifest` takes folders that
`python -m dtlib generate` wrote (``<out>/<engine>/<task>/*.h5``, or the engine folders themselves)
and selects, per task, the largest set with ``n_sim : n_real = ratio : 1 − ratio`` that the
folders hold (or exactly ``per_task`` episodes). The selection is the first episodes in file-name
order, i.e. generation-attempt order, so a smaller hybrid set is a subset of a larger one.

Before anything is selected, the attributes of every candidate file are read (not its arrays):
files of different schema versions, presets or tactile resolutions cannot be mixed, and a file whose
``engine`` attribute contradicts its folder is an error — each with a message naming the files.

The manifest is JSON (atomic write) with the ratio, counts and files per task and engine; a sibling
``.txt`` lists the same files one per line, which `dtlib.data.dataset.EpisodeDataset` reads directly.
`plot_composition` draws the data-composition figure: stacked bars per task, sim vs "real".
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dtlib.core.io import write_text_atomic
from dtlib.data.episode import list_episodes

SIM_ENGINE, REAL_ENGINE = "mujoco", "pybullet"  # the roles the two twins play
DEFAULT_SIM_FRACTION = 0.8  # the paper's 80 % simulated / 20 % real
MANIFEST_VERSION = 1  # layout version of the manifest JSON


def _engine_folder(folder: str | os.PathLike, engine: str) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{engine} folder {folder} does not exist")
    return folder / engine if (folder / engine).is_dir() else folder


def read_attrs(path: Path) -> dict[str, Any]:
    """The HDF5 attributes of one episode file, without validating its arrays."""
    from dtlib.data.episode import h5py_with_filters

    h5py = h5py_with_filters()

    try:
        with h5py.File(path, "r") as f:
            out = {}
            for k, v in f.attrs.items():
                v = v.decode() if isinstance(v, bytes) else v
                out[k] = v.item() if hasattr(v, "item") else v
            if "obs/tactile_depth" in f:
                out["tactile_hw"] = tuple(int(x) for x in f["obs/tactile_depth"].shape[-2:])
            return out
    except OSError as err:
        raise ValueError(f"episode file {path} cannot be opened as HDF5 (truncated or corrupted?): {err}") from err


def scan(folder: str | os.PathLike, engine: str, tasks: tuple[str, ...] | None = None) -> dict[str, list[Path]]:
    """Episode files of `engine` per task under `folder` (``<folder>/<engine>/<task>/`` or ``<folder>/<task>/``)."""
    from dtlib.sim.tasks import TASKS

    root = _engine_folder(folder, engine)
    out = {}
    for task in tasks or TASKS:
        sub = root / task
        out[task] = list_episodes(sub) if sub.is_dir() else []
    return out


def _check_mixable(files: Mapping[str, Mapping[str, list[Path]]]) -> dict[str, Any]:
    """Refuse mixing files of different schema versions / presets / resolutions; returns the common values."""
    seen: dict[str, dict[Any, tuple[str, Path]]] = {"schema_version": {}, "preset": {}, "tactile_hw": {}}
    for engine, per_task in files.items():
        for task, paths in per_task.items():
            for path in paths:
                attrs = read_attrs(path)
                if attrs.get("engine") != engine:
                    raise ValueError(f"episode file {path} has engine {attrs.get('engine')!r} but lies in the "
                                     f"{engine!r} folder")
                if attrs.get("task") != task:
                    raise ValueError(f"episode file {path} has task {attrs.get('task')!r} but lies in {task!r}/")
                for key, values in seen.items():
                    values.setdefault(attrs.get(key), (engine, path))
    for key, values in seen.items():
        if len(values) > 1:
            detail = "; ".join(f"{engine} file {path} has {key} {value!r}" for value, (engine, path) in values.items())
            what = "schema versions" if key == "schema_version" else f"{key} values"
            raise ValueError(f"cannot mix episodes of different {what}: {detail} "
                             "(regenerate one engine's dataset with the same code and preset)")
    return {key: next(iter(values), None) for key, values in seen.items()}


def split_counts(n_sim: int, n_real: int, sim_fraction: float, per_task: int | None = None) -> tuple[int, int]:
    """How many sim and real episodes a task gets: the ratio `sim_fraction`, at most what is available."""
    if not 0.0 <= sim_fraction <= 1.0 or not math.isfinite(sim_fraction):
        raise ValueError(f"sim_fraction must be in [0, 1], got {sim_fraction!r}")
    if per_task is not None:
        if isinstance(per_task, bool) or not isinstance(per_task, int) or per_task < 1:
            raise ValueError(f"per_task must be a positive integer, got {per_task!r}")
        want_sim = round(sim_fraction * per_task)
        want_real = per_task - want_sim
        if want_sim > n_sim or want_real > n_real:
            raise ValueError(f"per_task={per_task} at {sim_fraction:.0%} sim needs {want_sim} sim and {want_real} "
                             f"real episodes; the folders hold {n_sim} and {n_real}")
        return want_sim, want_real
    best = (0, 0)
    for total in range(n_sim + n_real, 0, -1):
        s = round(sim_fraction * total)
        if s <= n_sim and total - s <= n_real:
            best = (s, total - s)
            break
    return best


def build_manifest(sim: str | os.PathLike, real: str | os.PathLike, out: str | os.PathLike,
                   sim_fraction: float = DEFAULT_SIM_FRACTION, per_task: int | None = None,
                   tasks: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Write the hybrid manifest ``out`` (.json) and its ``.txt`` file list; return the manifest."""
    from dtlib.sim.tasks import TASKS, check_task

    out = Path(out)
    if out.suffix != ".json":
        raise ValueError(f"out must be a .json path, got {out}")
    tasks = tuple(check_task(t) for t in (tasks or TASKS))
    found = {SIM_ENGINE: scan(sim, SIM_ENGINE, tasks), REAL_ENGINE: scan(real, REAL_ENGINE, tasks)}
    common = _check_mixable(found)
    manifest: dict[str, Any] = {
        "manifest_version": MANIFEST_VERSION, "sim_engine": SIM_ENGINE, "real_engine": REAL_ENGINE,
        "sim_fraction": float(sim_fraction), "schema_version": common["schema_version"],
        "preset": common["preset"], "tasks": {},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    base = out.parent.resolve()
    lines = []
    for task in tasks:
        n_s, n_r = split_counts(len(found[SIM_ENGINE][task]), len(found[REAL_ENGINE][task]), sim_fraction, per_task)
        if n_s + n_r == 0:
            raise ValueError(f"no episodes of task {task!r} in {sim} and {real} to mix")
        entry = {}
        for engine, n in ((SIM_ENGINE, n_s), (REAL_ENGINE, n_r)):
            chosen = [os.path.relpath(p.resolve(), base) for p in found[engine][task][:n]]
            entry[engine] = chosen
            lines += chosen
        entry["available"] = {e: len(found[e][task]) for e in found}
        manifest["tasks"][task] = entry
    manifest["counts"] = {t: {e: len(v[e]) for e in (SIM_ENGINE, REAL_ENGINE)} for t, v in manifest["tasks"].items()}
    write_text_atomic(out, json.dumps(manifest, indent=1) + "\n")
    write_text_atomic(out.with_suffix(".txt"), "# hybrid dataset " + out.name + "\n" + "\n".join(lines) + "\n")
    return manifest


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """Read a manifest JSON written by `build_manifest` (ValueError naming the file when malformed)."""
    path = Path(path)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"manifest {path} cannot be read as JSON: {err}") from err
    if manifest.get("manifest_version") != MANIFEST_VERSION or "tasks" not in manifest:
        raise ValueError(f"manifest {path} is not a hybrid manifest of version {MANIFEST_VERSION}")
    return manifest


def manifest_files(path: str | os.PathLike) -> list[Path]:
    """Absolute episode paths of a manifest, task by task, sim then real."""
    path = Path(path)
    m = load_manifest(path)
    return [(path.parent / p).resolve() for entry in m["tasks"].values()
            for e in (m["sim_engine"], m["real_engine"]) for p in entry[e]]


def plot_composition(manifest: Mapping[str, Any], path: str | os.PathLike | None = None, ax=None):
    """Stacked bars per task: sim (MuJoCo) below, "real" (PyBullet) on top, with the real share labelled."""
    import matplotlib.pyplot as plt

    tasks = list(manifest["tasks"])
    sim = [len(manifest["tasks"][t][manifest["sim_engine"]]) for t in tasks]
    real = [len(manifest["tasks"][t][manifest["real_engine"]]) for t in tasks]
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.5, 3.2))
    x = range(len(tasks))
    ax.bar(x, sim, color="tab:blue", label=f"sim ({manifest['sim_engine']})")
    ax.bar(x, real, bottom=sim, color="tab:orange", label=f"\"real\" ({manifest['real_engine']})")
    for i, (s, r) in enumerate(zip(sim, real, strict=True)):
        ax.text(i, s + r, f"{r / max(s + r, 1):.0%} real", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(list(x), [t.replace("_", "\n") for t in tasks], fontsize=8)
    ax.set_ylabel("demonstrations")
    ax.set_ylim(0, max(s + r for s, r in zip(sim, real, strict=True)) * 1.18 + 0.5)
    ax.set_title(f"hybrid dataset: {manifest['sim_fraction']:.0%} sim / {1 - manifest['sim_fraction']:.0%} \"real\"")
    ax.legend(fontsize=8, loc="lower right")
    if own:
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120)
        return fig
    return ax


def ensure_real_dataset(preset, workers: int | None = None, progress: bool = True) -> Path:
    """Generate `preset.sim.pybullet_episodes_per_task` PyBullet episodes per task under ``data/<preset>/``.

    Same base seed as the MuJoCo dataset (`dtlib.data.generate.DATASET_SEED`), so both hold the same seeds.
    Returns ``data/<preset>/pybullet/``.
    """
    from dtlib.core.config import get_preset
    from dtlib.core.paths import data_dir
    from dtlib.data.generate import DATASET_SEED, count_episodes, generate, task_names

    preset = get_preset(preset) if isinstance(preset, str) else preset
    out = data_dir(preset.name)
    n = preset.sim.pybullet_episodes_per_task
    if any(count_episodes(out, REAL_ENGINE, t) < n for t in task_names()):
        generate(REAL_ENGINE, "all", n, DATASET_SEED, preset, out, workers=workers or preset.sim.workers,
                 progress=progress)
    return out / REAL_ENGINE


def ensure_hybrid(preset, workers: int | None = None, sim_fraction: float = DEFAULT_SIM_FRACTION) -> Path:
    """Both engines' datasets of `preset` (generated when missing) and their manifest ``data/<preset>/hybrid.json``."""
    from dtlib.core.config import get_preset
    from dtlib.core.paths import data_dir
    from dtlib.data.generate import ensure_dataset

    preset = get_preset(preset) if isinstance(preset, str) else preset
    sim = ensure_dataset(preset, SIM_ENGINE, workers=workers)
    real = ensure_real_dataset(preset, workers=workers)
    out = data_dir(preset.name) / "hybrid.json"
    build_manifest(sim, real, out, sim_fraction)
    return out


def _cmd_hybrid(args: argparse.Namespace) -> int:
    tasks = None if args.task == ["all"] else tuple(args.task)
    m = build_manifest(args.sim, args.real, args.out, args.sim_fraction, args.per_task, tasks)
    for task, c in m["counts"].items():
        print(f"{task}: {c[SIM_ENGINE]} {SIM_ENGINE} + {c[REAL_ENGINE]} {REAL_ENGINE}")
    print(f"manifest: {args.out} (+ {Path(args.out).with_suffix('.txt').name})")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hybrid", help="mix MuJoCo (sim) and PyBullet (\"real\") episodes into a manifest")
    p.add_argument("--sim", required=True, help="folder generated with --engine mujoco (holds mujoco/<task>/)")
    p.add_argument("--real", required=True, help="folder generated with --engine pybullet (holds pybullet/<task>/)")
    p.add_argument("--sim-fraction", type=float, default=DEFAULT_SIM_FRACTION, help="share of sim episodes per task")
    p.add_argument("--per-task", type=int, default=None, help="episodes per task (default: all the ratio allows)")
    p.add_argument("--task", nargs="+", default=["all"], help="tasks to mix (default: all)")
    p.add_argument("--out", required=True, help="manifest .json path (a .txt file list is written beside it)")
    p.set_defaults(func=_cmd_hybrid)

"""Dataset generation: N successful expert episodes per task, in parallel, resumable (paper §4.1, App. A).

The paper collects expert demonstrations per task and keeps only the successful ones, dropping any
episode with a modality missing at some step (App. A.4). `generate` does this over worker
processes, one HDF5 file per kept episode (`dtlib.data.episode`), and records every attempt in
``DIR/attempts.csv`` so the expert's success rate can be read off.

Determinism: attempt ``i`` of task ``k`` with base seed ``S`` runs the expert with
`attempt_seed(S, k, i)`; the dataset is the first ``N`` successful attempts in attempt order. At
most ``N − successes`` attempts of a task are in flight at once, so no attempt past the ``N``-th
success is ever started and the set of files does not depend on the number of workers.

Resumability: an episode appears under its final name only when complete (atomic write); a rerun
counts the files present, skips attempts recorded as failed in ``attempts.csv``, deletes leftover
``.*.tmp*`` files and runs the rest. Files present are checked (`open_episode`) and a bad one is
reported by name, never skipped.

Several machines (`shard=(i, n)`, ``--shard i/n``): shard ``i`` runs only the attempts whose index is
≡ i (mod n), with the same attempt seeds, until it holds ``⌈N / n⌉ + margin`` successes of its own
(`shard_quota`) and has run every attempt of its class up to ``through_attempt``; it records its shard and
the runs it was asked for in ``DIR/shard.json``. No shard can know alone where the ``N``-th success of the
whole sequence falls, so `merge_shards` (``python -m dtlib merge-shards``) takes the union of the shards'
attempt logs, keeps the first ``N`` successes in global attempt order and copies exactly those files (byte
for byte) and their log rows into one folder, which then equals a single-machine run. It refuses, naming
the attempt indices, when an attempt before the ``N``-th success was run by no shard, and prints the
``--through-attempt`` run that fills the gap (a resumed shard run). With an expert that never fails the
margin is never needed; each extra success per shard covers one more failure of imbalance between shards.

Command line::

    python -m dtlib generate --engine mujoco --task all --episodes 100 --seed 0 --preset cpu \\
        --out data/cpu --workers 2
    python -m dtlib generate ... --shard 0/2 --out /scratch/shard0    # machine 0 (machine 1: --shard 1/2)
    python -m dtlib merge-shards --out data/cpu /scratch/shard0 /scratch/shard1
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import hashlib
import io
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from dtlib.core.config import GEL_MODELS, PRESET_NAMES, Preset, get_preset, recorded_sim, sim_record, with_gel
from dtlib.core.io import atomic_path, process_alive, write_json_atomic
from dtlib.core.workers import render_in_this_thread, spawn_pool
from dtlib.data.episode import (
    ENGINES,
    TASK_NAMES,
    list_episodes,
    open_episode,
    validate_episode,
    write_validated,
)

DATASET_SEED = 0  # base seed of the datasets `ensure_dataset` builds
ATTEMPTS_CSV = "attempts.csv"
LOCK_NAME = ".generate.lock"
SHARD_JSON = "shard.json"  # written by a sharded run: its shard and the runs it was asked for
SHARD_FORMAT = 1  # layout version of shard.json
SHARD_MARGIN = 1  # default successes a shard makes per task beyond ⌈N / n⌉ (covers uneven failures)
RUN_META = ("failure_reason", "steps", "wall_s")  # meta keys that are not file attributes (timing would break bytes)
RolloutFn = Callable[..., tuple[dict | None, dict]]


def task_names() -> tuple[str, ...]:
    """The task names, in `dtlib.sim.tasks.TASKS` order (the schema's `TASK_NAMES` lists the same)."""
    from dtlib.sim.tasks import TASKS

    return tuple(TASKS)


def attempt_seed(base_seed: int, task: str, attempt: int) -> int:
    """Seed of attempt `attempt` of `task` (31 bits of SHA-256 of ``"base/task/attempt"``)."""
    digest = hashlib.sha256(f"{base_seed}/{task}/{attempt}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def episode_name(task: str, base_seed: int, attempt: int) -> str:
    """File name of a kept episode: ``<task>_s<base seed>_<attempt:05d>.h5``."""
    return f"{task}_s{base_seed}_{attempt:05d}.h5"


@dataclass(frozen=True)
class Attempt:
    """One row of attempts.csv."""

    engine: str  # simulator
    task: str  # task name
    preset: str  # preset name
    base_seed: int  # --seed of the run
    attempt: int  # attempt index within (task, base seed)
    seed: int  # attempt_seed(base_seed, task, attempt), given to the expert
    success: bool  # kept as an episode file
    failure_reason: str  # "" on success
    steps: int  # control steps the rollout ran
    wall_s: float  # seconds the attempt took (rollout + write)
    file: str  # episode file relative to the output folder ("" for failures)


_COLUMNS = [f.name for f in fields(Attempt)]


def _row(a: Attempt) -> list[str]:
    d = asdict(a)
    d["success"] = int(a.success)
    d["wall_s"] = f"{a.wall_s:.3f}"
    return [str(d[c]) for c in _COLUMNS]


def read_attempts(path: str | os.PathLike) -> list[Attempt]:
    """Rows of an attempts.csv; a torn last line (killed run) is ignored."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = []
    for rec in csv.DictReader(io.StringIO(text)):
        try:
            rows.append(Attempt(
                engine=rec["engine"], task=rec["task"], preset=rec["preset"],
                base_seed=int(rec["base_seed"]), attempt=int(rec["attempt"]), seed=int(rec["seed"]),
                success=rec["success"] == "1", failure_reason=rec["failure_reason"],
                steps=int(rec["steps"]), wall_s=float(rec["wall_s"] or 0), file=rec["file"],
            ))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: malformed row {rec} ({err}); fix or delete the file") from err
    return rows


def _append_attempt(path: Path, a: Attempt) -> None:
    if path.exists() and path.stat().st_size:
        data = path.read_bytes()
        if not data.endswith(b"\n"):  # a killed run tore the last line: cut it off
            with path.open("r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)
    new = not path.exists() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        if new:
            w.writerow(_COLUMNS)
        w.writerow(_row(a))
        f.flush()
        os.fsync(f.fileno())


def _default_rollout() -> RolloutFn:
    from dtlib.sim.rollout import run_expert_episode

    return run_expert_episode


def run_attempt(engine: str, task: str, preset: Preset, base_seed: int, attempt: int, out: str,
                rollout: RolloutFn | None = None) -> Attempt:
    """Run one expert attempt and, when it succeeds, write its episode (runs in a worker)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    fn = rollout or _default_rollout()
    seed = attempt_seed(base_seed, task, attempt)
    t0 = time.perf_counter()
    arrays, meta = fn(task, seed, preset, engine=engine)
    steps = int(meta.get("steps", 0))
    reason = str(meta.get("failure_reason") or "")
    rel = ""
    success = bool(meta.get("success")) and arrays is not None
    if success:
        attrs = {k: v for k, v in meta.items() if k not in RUN_META}
        rel = f"{engine}/{task}/{episode_name(task, base_seed, attempt)}"
        try:
            data, clean, _ = validate_episode(arrays, attrs)
        except ValueError as err:  # e.g. a non-finite field: the episode is dropped (App. A.4)
            success, reason, rel = False, f"invalid episode: {err}", ""
        else:
            path = Path(out) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            write_validated(path, data, clean)
    elif not reason:
        reason = "no arrays" if arrays is None else "not successful"
    return Attempt(engine, task, preset.name, base_seed, attempt, seed, success, reason, steps,
                   time.perf_counter() - t0, rel)


class _Lock:
    """``DIR/.generate.lock`` holding the pid of the one generator writing DIR."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK_NAME
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pid = self._holder()
                if pid is not None and process_alive(pid):
                    raise ValueError(f"--out {out} is being written by another generator (pid {pid}); "
                                     f"wait for it or delete {self.path} if that process is gone") from None
                self.path.unlink(missing_ok=True)  # stale lock of a killed run
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return
        raise ValueError(f"cannot take the lock {self.path}")

    def _holder(self) -> int | None:
        try:
            return int(self.path.read_text().strip())
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        if self._holder() == os.getpid():
            self.path.unlink(missing_ok=True)




def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` (the ``--shard`` argument) → ``(i, n)`` with 0 ≤ i < n."""
    parts = str(text).split("/")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--shard must be i/n with integers 0 ≤ i < n (e.g. 0/4), got {text!r}")
    return check_shard((int(parts[0]), int(parts[1])))


def check_shard(shard: object) -> tuple[int, int]:
    """Validate ``shard = (i, n)``: integers with n ≥ 1 and 0 ≤ i < n."""
    ok = (isinstance(shard, (tuple, list)) and len(shard) == 2
          and all(isinstance(v, int) and not isinstance(v, bool) for v in shard))
    if not ok or not (shard[1] >= 1 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard must be (i, n) with integers n ≥ 1 and 0 ≤ i < n, got {shard!r}")
    return int(shard[0]), int(shard[1])


def shard_quota(episodes: int, n: int, margin: int = SHARD_MARGIN) -> int:
    """Successes per task a shard of ``n`` makes towards a dataset of ``episodes``: ⌈episodes / n⌉ + margin."""
    return math.ceil(episodes / n) + margin


def _check_args(engine: str, tasks: Sequence[str] | str, episodes: int, seed: int,
                preset: Preset | str, workers: int, rollout: RolloutFn | None) -> tuple[list[str], Preset]:
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    names = task_names()
    if isinstance(tasks, str):
        tasks = list(names) if tasks == "all" else [tasks]
    tasks = list(tasks)
    unknown = [t for t in tasks if t not in names]
    if unknown or not tasks:
        raise ValueError(f"task must be one of {names} or 'all', got {unknown or tasks}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must not repeat, got {tasks}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer ≥ 1 (successful episodes per task), got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer ≥ 0, got {seed!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer ≥ 1, got {workers!r}")
    if isinstance(preset, str):
        preset = get_preset(preset)
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or one of {PRESET_NAMES}, got {preset!r}")
    if rollout is None:
        import dtlib.sim.rollout as mod

        supported = tuple(getattr(mod, "ENGINES", ENGINES))
        if engine not in supported:
            raise ValueError(f"engine {engine!r} is not implemented by dtlib.sim.rollout yet (it offers {supported})")
    return tasks, preset


def _prepare_out(out: str | os.PathLike) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"--out {out} is not a writable folder: {err}") from err
    return out


@dataclass
class _TaskState:
    task: str
    quota: int = 0  # successes this run must hold (episodes; a shard's shard_quota)
    have: int = 0  # episode files present (of this run's attempt class)
    next_attempt: int = 0  # next attempt index to consider
    stride: int = 1  # attempt indices step by this (n of a shard)
    through: int = -1  # every attempt of the class up to this index runs, whatever the successes
    in_flight: int = 0  # attempts submitted, not finished
    known_failed: frozenset[int] = frozenset()  # attempts recorded as failed
    present: frozenset[int] = frozenset()  # attempts whose file is present


def _group_rows(rows: list[Attempt], engine: str, task: str, seed: int) -> list[Attempt]:
    return [r for r in rows if r.engine == engine and r.task == task and r.base_seed == seed]


def _check_preset(out: Path, engine: str, task: str, seed: int, preset: str, mine: list[Attempt]) -> None:
    other = {r.preset for r in mine if r.preset != preset}
    if other:
        raise ValueError(f"--out {out} already holds {engine}/{task} seed {seed} episodes of preset "
                         f"{sorted(other)}; use another --out for preset {preset!r}")


def _present_files(folder: Path, task: str, seed: int) -> dict[int, Path]:
    """Episode files of (task, base seed) in `folder`, by attempt index."""
    prefix = f"{task}_s{seed}_"
    present: dict[int, Path] = {}
    if not folder.is_dir():
        return present
    for path in list_episodes(folder):
        stem = path.stem
        if stem.startswith(prefix) and stem[len(prefix):].isdigit():
            present[int(stem[len(prefix):])] = path
    return present


def _check_file(path: Path, engine: str, task: str, preset: str, seed: int, attempt: int,
                dart_sigma_mm: float = 0.0, recorded: dict[str, Any] | None = None) -> int:
    """Open an episode file (a bad one raises ValueError naming it), check its attributes (with `recorded`, also the
    expert's and the gel's, `dtlib.core.config.RECORDED_FIELDS`); return its steps."""
    with open_episode(path) as ep:
        if recorded is not None:
            got = recorded_sim(ep.attrs)
            if got != recorded:
                differ = {k: got[k] for k in recorded if got[k] != recorded[k]}
                raise ValueError(f"episode file {path} was made with {differ}, expected "
                                 f"{ {k: recorded[k] for k in differ} } (the expert's and the gel's RECORDED_FIELDS): "
                                 "use another --out")
        want = {"task": task, "engine": engine, "preset": preset, "seed": attempt_seed(seed, task, attempt),
                "dart_sigma_mm": float(dart_sigma_mm)}
        got = {k: ep.attrs[k] for k in want if k != "dart_sigma_mm"}
        got["dart_sigma_mm"] = float(ep.attrs.get("dart_sigma_mm", 0.0))  # absent before DART existed: off
        if got != want:
            raise ValueError(f"episode file {path} has attributes {got}, expected {want}"
                             + ("; DART's σ differs: use another --out" if got["dart_sigma_mm"] != want["dart_sigma_mm"]
                                else ""))
        return ep.steps


def _scan(out: Path, engine: str, task: str, preset: Preset, seed: int, rows: list[Attempt],
          csv_path: Path) -> _TaskState:
    folder = out / engine / task
    folder.mkdir(parents=True, exist_ok=True)
    for tmp in folder.glob(".*.tmp*"):
        tmp.unlink()  # left by a killed run (`dtlib.core.io.atomic_path` names them .<name>.tmp<pid>)
    mine = _group_rows(rows, engine, task, seed)
    _check_preset(out, engine, task, seed, preset.name, mine)
    present = _present_files(folder, task, seed)
    logged = {r.attempt for r in mine if r.success}
    for attempt, path in sorted(present.items()):
        steps = _check_file(path, engine, task, preset.name, seed, attempt, preset.sim.dart_sigma_mm,
                            sim_record(preset.sim))  # a bad file is reported, never skipped
        if attempt not in logged:  # killed between writing the file and logging it
            _append_attempt(csv_path, Attempt(engine, task, preset.name, seed, attempt,
                                              attempt_seed(seed, task, attempt), True, "", steps, 0.0,
                                              str(path.relative_to(out))))
    failed = frozenset(r.attempt for r in mine if not r.success) - set(present)
    return _TaskState(task, have=len(present), known_failed=failed, present=frozenset(present))


def generate(engine: str, tasks: Sequence[str] | str, episodes: int, seed: int, preset: Preset | str,
             out: str | os.PathLike, workers: int = 1, rollout: RolloutFn | None = None,
             progress: bool = True, max_attempts: int | None = None, shard: tuple[int, int] | None = None,
             shard_margin: int = SHARD_MARGIN, through_attempt: int | None = None) -> dict[str, dict[str, int]]:
    """Make `out/<engine>/<task>/` hold `episodes` successful episodes per task; return counts per task.

    `rollout(task, seed, preset, engine=...) -> (arrays | None, meta)` defaults to
    `dtlib.sim.rollout.run_expert_episode`; `workers` > 1 runs attempts in spawned processes (the
    callable must then be importable by name). `max_attempts` bounds the attempt indices of one task
    before a RuntimeError reports the expert's failure reasons: by default ``max(20, 5 · episodes)``, and
    ``n · max(20, 5 · quota)`` for a shard (so that it, too, may make up to ``max(20, 5 · quota)`` attempts).

    `shard=(i, n)` runs shard ``i`` of ``n`` of the same dataset (module docstring): only attempts ≡ i
    (mod n), until `shard_quota(episodes, n, shard_margin)` successes per task and every attempt of the
    class up to `through_attempt` have run; `merge_shards` then builds the dataset of `episodes`.
    """
    tasks, preset = _check_args(engine, tasks, episodes, seed, preset, workers, rollout)
    if shard is not None:
        shard = check_shard(shard)
    if isinstance(shard_margin, bool) or not isinstance(shard_margin, int) or shard_margin < 0:
        raise ValueError(f"shard_margin must be an integer ≥ 0, got {shard_margin!r}")
    if through_attempt is not None:
        if shard is None:
            raise ValueError("through_attempt (--through-attempt) needs shard (--shard i/n): a single-machine "
                             "run keeps exactly the first N successes")
        if isinstance(through_attempt, bool) or not isinstance(through_attempt, int) or through_attempt < 0:
            raise ValueError(f"through_attempt must be an integer ≥ 0, got {through_attempt!r}")
    if not max_attempts:
        quota = episodes if shard is None else shard_quota(episodes, shard[1], shard_margin)
        max_attempts = max(20, 5 * quota) * (1 if shard is None else shard[1])
    out = _prepare_out(out)
    lock = _Lock(out)
    try:
        _check_shard_folder(out, shard, engine, tasks, episodes, seed, preset)
        return _generate(engine, tasks, episodes, seed, preset, out, workers, rollout, progress,
                         max_attempts, shard, shard_margin, through_attempt)
    finally:
        lock.release()


def read_shard_json(folder: str | os.PathLike) -> dict | None:
    """``folder/shard.json`` as a dict (None when absent); ValueError naming the file when malformed."""
    path = Path(folder) / SHARD_JSON
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
        check_shard((info["shard"], info["of"]))
        ok = info.get("format") == SHARD_FORMAT and isinstance(info["runs"], list) and all(
            isinstance(r, dict) and set(r) == {"engine", "task", "seed", "preset", "episodes"} for r in info["runs"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is not a shard.json of format {SHARD_FORMAT}: {err}") from err
    if not ok:
        raise ValueError(f"{path} is not a shard.json of format {SHARD_FORMAT} (keys format, shard, of, runs)")
    return info


def _check_shard_folder(out: Path, shard: tuple[int, int] | None, engine: str, tasks: list[str],
                        episodes: int, seed: int, preset: Preset) -> None:
    """Refuse mixing sharded and unsharded runs (or two shards) in one folder; record a shard's runs."""
    info = read_shard_json(out)
    if shard is None:
        if info is not None:
            raise ValueError(f"--out {out} holds shard {info['shard']}/{info['of']} ({SHARD_JSON}): pass "
                             f"--shard {info['shard']}/{info['of']} to resume it, or use another --out")
        return
    i, n = shard
    if info is None:
        if read_attempts(out / ATTEMPTS_CSV):
            raise ValueError(f"--out {out} holds a run without --shard (attempts.csv, no {SHARD_JSON}); "
                             f"use another --out for shard {i}/{n}")
        info = {"format": SHARD_FORMAT, "shard": i, "of": n, "runs": []}
    elif (info["shard"], info["of"]) != (i, n):
        raise ValueError(f"--out {out} holds shard {info['shard']}/{info['of']}, not {i}/{n}; use another --out")
    runs = {(r["engine"], r["task"], r["seed"]): r for r in info["runs"]}
    for task in tasks:
        run = runs.setdefault((engine, task, seed), {"engine": engine, "task": task, "seed": seed,
                                                     "preset": preset.name, "episodes": episodes})
        if run["preset"] != preset.name:
            raise ValueError(f"--out {out} already holds {engine}/{task} seed {seed} of preset {run['preset']!r}; "
                             f"use another --out for preset {preset.name!r}")
        run["episodes"] = max(int(run["episodes"]), episodes)
    info["runs"] = sorted(runs.values(), key=lambda r: (r["engine"], r["task"], r["seed"]))
    write_json_atomic(out / SHARD_JSON, info)


def _generate(engine: str, tasks: list[str], episodes: int, seed: int, preset: Preset, out: Path,
              workers: int, rollout: RolloutFn | None, progress: bool, max_attempts: int,
              shard: tuple[int, int] | None = None, shard_margin: int = SHARD_MARGIN,
              through_attempt: int | None = None) -> dict[str, dict[str, int]]:
    from tqdm import tqdm

    csv_path = out / ATTEMPTS_CSV
    rows = read_attempts(csv_path)
    states = {t: _scan(out, engine, t, preset, seed, rows, csv_path) for t in tasks}
    if shard is not None:
        i, n = shard
        for state in states.values():
            stray = sorted(a for a in state.present | state.known_failed if a % n != i)
            if stray:
                raise ValueError(f"--out {out} holds attempts {stray[:10]} of {engine}/{state.task}, which are "
                                 f"not in shard {i}/{n} (attempt ≡ {i} mod {n}); use another --out")
            state.quota = shard_quota(episodes, n, shard_margin)
            state.next_attempt, state.stride = i, n
            state.through = -1 if through_attempt is None else through_attempt
    else:
        for state in states.values():
            state.quota = episodes
    counts = {t: {"episodes": s.have, "attempts": 0, "failures": 0} for t, s in states.items()}
    needed = sum(max(0, s.quota - s.have) for s in states.values())
    bar = tqdm(total=needed, desc=f"generate {engine}/{preset.name}", unit="ep", disable=not progress)
    pool = None
    if workers > 1 and needed:
        pool = spawn_pool(workers, render_in_this_thread)
    pending: dict[Future, tuple[str, int]] = {}
    reasons: dict[str, dict[str, int]] = {t: {} for t in tasks}

    def next_job(state: _TaskState) -> int | None:
        """The next attempt to start, or None; never one past the quota-th success unless ≤ `through`."""
        while state.next_attempt in state.known_failed or state.next_attempt in state.present:
            state.next_attempt += state.stride
        if state.next_attempt >= max_attempts:
            return None
        if state.have + state.in_flight >= state.quota and state.next_attempt > state.through:
            return None
        state.next_attempt += state.stride
        return state.next_attempt - state.stride

    def record(a: Attempt) -> None:
        state = states[a.task]
        state.in_flight -= 1
        _append_attempt(csv_path, a)
        counts[a.task]["attempts"] += 1
        if a.success:
            state.have += 1
            counts[a.task]["episodes"] += 1
            bar.update(1)
        else:
            counts[a.task]["failures"] += 1
            key = a.failure_reason[:80]
            reasons[a.task][key] = reasons[a.task].get(key, 0) + 1
        bar.set_postfix(attempts=sum(c["attempts"] for c in counts.values()),
                        failed=sum(c["failures"] for c in counts.values()))

    try:
        while True:
            capacity = workers * 2 if pool else 1
            for state in states.values():
                while len(pending) < capacity:
                    attempt = next_job(state)
                    if attempt is None:
                        break
                    state.in_flight += 1
                    args = (engine, state.task, preset, seed, attempt, str(out), rollout)
                    if pool is None:
                        try:
                            result = run_attempt(*args)
                        except Exception as err:
                            raise _attempt_error(state.task, seed, attempt, err) from err
                        record(result)
                    else:
                        pending[pool.submit(run_attempt, *args)] = (state.task, attempt)
            if pool is None:
                if all(s.next_attempt >= max_attempts or (s.have >= s.quota and s.next_attempt > s.through)
                       for s in states.values()):
                    break
                continue
            if not pending:
                break
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                task, attempt = pending.pop(fut)
                try:
                    result = fut.result()
                except Exception as err:
                    raise _attempt_error(task, seed, attempt, err) from err
                record(result)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    short = {t: s.have for t, s in states.items() if s.have < s.quota}
    if short:
        quota = max(s.quota for s in states.values())
        raise RuntimeError(f"the expert did not reach {quota} successes within {max_attempts} attempts: "
                           f"episodes {short}, failure reasons {({t: reasons[t] for t in short})}")
    return counts


def _attempt_error(task: str, base_seed: int, attempt: int, err: Exception) -> RuntimeError:
    seed = attempt_seed(base_seed, task, attempt)
    return RuntimeError(f"attempt {attempt} of task {task!r} (expert seed {seed}) raised {err!r}; "
                        f"reproduce with dtlib.sim.rollout.run_expert_episode({task!r}, {seed}, preset)")


@dataclass(frozen=True)
class _Known:
    """What one attempt gave, as a shard folder records it."""

    success: bool  # an episode file is present
    row: Attempt  # its attempts.csv row (made up, as `_scan` does, for a file written but not logged)
    path: Path | None  # the episode file (successes only)
    folder: Path  # the shard folder it came from


def _shard_outcomes(folder: Path, i: int, n: int, engine: str, task: str, seed: int, preset: str,
                    rows: list[Attempt]) -> dict[int, _Known]:
    """Attempts of (engine, task, seed) that shard folder `folder` (shard i of n) ran, by index."""
    mine = _group_rows(rows, engine, task, seed)
    _check_preset(folder, engine, task, seed, preset, mine)
    last = {r.attempt: r for r in mine}  # a success logged, its file deleted, then rerun: the last row counts
    known: dict[int, _Known] = {}
    for a, path in _present_files(folder / engine / task, task, seed).items():
        steps = _check_file(path, engine, task, preset, seed, a)
        row = last.get(a)
        if row is None or not row.success:
            row = Attempt(engine, task, preset, seed, a, attempt_seed(seed, task, a), True, "", steps, 0.0,
                          str(path.relative_to(folder)))
        known[a] = _Known(True, row, path, folder)
    for a, row in last.items():
        if a not in known and not row.success:  # a success row without its file: not run (generate reruns it)
            known[a] = _Known(False, row, None, folder)
    stray = sorted(a for a in known if a % n != i)
    if stray:
        raise ValueError(f"shard folder {folder} (shard {i}/{n}) holds attempts {_fmt_indices(stray)} of "
                         f"{engine}/{task} seed {seed}, which are not ≡ {i} (mod {n})")
    return known


def _fmt_indices(indices: Sequence[int], limit: int = 40) -> str:
    shown = ", ".join(str(a) for a in indices[:limit])
    return f"[{shown}]" if len(indices) <= limit else f"[{shown}, … ({len(indices)} in all)]"


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def _live_lock(folder: Path) -> int | None:
    """Pid of a live generator holding `folder`'s lock, else None."""
    try:
        pid = int((folder / LOCK_NAME).read_text().strip())
    except (OSError, ValueError):
        return None
    return pid if process_alive(pid) else None


def merge_shards(shard_dirs: Sequence[str | os.PathLike] | str | os.PathLike, out: str | os.PathLike,
                 episodes: int | None = None, progress: bool = True) -> dict[str, dict[str, int]]:
    """Merge shard folders of ``generate(..., shard=(i, n))`` into `out`, as one machine would have built it.

    For every (engine, task, base seed) the shards ran, the dataset is the first `episodes` successes in
    global attempt order (default: the ``--episodes`` the shards were run with, recorded in shard.json):
    their episode files are copied byte for byte to ``out/<engine>/<task>/`` and the attempts.csv rows of
    attempts 0 … (that N-th success) are appended to ``out/attempts.csv``. Refuses (ValueError, before
    writing anything) when an attempt before the N-th success was run by no shard, naming the attempt
    indices and the ``generate --shard j/n --through-attempt A`` run that fills the gap. `out` may already
    hold episodes (another engine, or an earlier merge): files of the same attempts must be identical.
    Returns ``{"engine/task/s<seed>": {"episodes", "attempts", "copied"}}``.
    """
    from tqdm import tqdm

    folders = [Path(shard_dirs)] if isinstance(shard_dirs, (str, os.PathLike)) else [Path(d) for d in shard_dirs]
    if not folders:
        raise ValueError("shard_dirs must name at least one shard folder (made by generate --shard i/n)")
    if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1):
        raise ValueError(f"episodes must be an integer ≥ 1 (successful episodes per task), got {episodes!r}")
    out_path = Path(out)
    by_index: dict[int, tuple[Path, dict]] = {}
    for folder in folders:
        if not folder.is_dir():
            raise ValueError(f"shard folder {folder} does not exist")
        if out_path.exists() and folder.resolve() == out_path.resolve():
            raise ValueError(f"--out {out_path} must not be one of the shard folders")
        info = read_shard_json(folder)
        if info is None:
            raise ValueError(f"{folder} is not a shard folder (no {SHARD_JSON}); shard folders are made by "
                             "`python -m dtlib generate ... --shard i/n --out DIR`")
        pid = _live_lock(folder)
        if pid is not None:
            raise ValueError(f"shard folder {folder} is being written by a generator (pid {pid}); merge after it ends")
        first = next(iter(by_index.values()), (folder, info))
        if info["of"] != first[1]["of"]:
            raise ValueError(f"the shard folders split the attempts differently: {first[0]} is shard "
                             f"{first[1]['shard']}/{first[1]['of']}, {folder} is {info['shard']}/{info['of']}; "
                             "merge the shards of one n")
        if info["shard"] in by_index:
            raise ValueError(f"shard {info['shard']}/{info['of']} is given twice: {by_index[info['shard']][0]} "
                             f"and {folder}")
        by_index[info["shard"]] = (folder, info)
    n = next(iter(by_index.values()))[1]["of"]
    absent = [j for j in range(n) if j not in by_index]

    runs: dict[tuple[str, str, int], dict[int, dict]] = {}
    for j, (_, info) in sorted(by_index.items()):
        for r in info["runs"]:
            runs.setdefault((r["engine"], r["task"], int(r["seed"])), {})[j] = r
    order = {t: k for k, t in enumerate(task_names())}
    logs = {j: read_attempts(folder / ATTEMPTS_CSV) for j, (folder, _) in by_index.items()}
    plans, problems = [], []
    for key in sorted(runs, key=lambda k: (k[0], order.get(k[1], len(order)), k[1], k[2])):
        engine, task, seed = key
        per_shard = runs[key]
        presets = {r["preset"] for r in per_shard.values()}
        if len(presets) != 1:
            raise ValueError(f"the shards ran {engine}/{task} seed {seed} with different presets "
                             f"{ {j: r['preset'] for j, r in per_shard.items()} }")
        preset = presets.pop()
        counts = {j: int(r["episodes"]) for j, r in per_shard.items()}
        if episodes is None and len(set(counts.values())) != 1:
            raise ValueError(f"the shards ran {engine}/{task} seed {seed} with different --episodes {counts} "
                             "(shard: N); pass --episodes N to merge-shards to choose")
        want = episodes if episodes is not None else next(iter(counts.values()))
        known: dict[int, _Known] = {}
        for j, (folder, _) in sorted(by_index.items()):
            for a, k in _shard_outcomes(folder, j, n, engine, task, seed, preset, logs[j]).items():
                if a in known and known[a].success != k.success:
                    raise ValueError(f"attempt {a} of {engine}/{task} seed {seed} succeeded in one shard folder "
                                     f"and failed in another ({known[a].folder}, {folder}): the shards were not "
                                     "run with the same code and settings")
                known.setdefault(a, k)
        successes = sorted(a for a, k in known.items() if k.success)
        if len(successes) >= want:
            last = successes[want - 1]
            missing = [a for a in range(last) if a not in known]
            short = ""
        else:
            last = max(known, default=-1)
            missing = [a for a in range(last + 1) if a not in known]
            short = (f" The shards hold only {len(successes)} of the {want} successes (attempts 0 … {last} "
                     f"looked at): the attempts after {last} are needed too.")
        if missing or short:
            where = f"{engine}/{task} seed {seed}"
            before = "" if short else f" come before its {_ordinal(want)} success and"
            lines = [f"cannot merge {where}: attempts {_fmt_indices(missing)}{before} were run by no shard.{short}"
                     if missing else f"cannot merge {where}:{short}"]
            reach = last + (want - len(successes)) * n if short else last
            for j in range(n):
                mine = [a for a in missing if a % n == j]
                through = max(mine + ([reach] if short else []), default=None)
                if through is None:
                    continue
                folder = by_index[j][0] if j in by_index else f"DIR_{j}"
                note = "" if j in by_index else f"  (shard {j}/{n} was not among the folders given)"
                lines.append(f"  python -m dtlib generate --engine {engine} --task {task} --episodes {want} "
                             f"--seed {seed} --preset {preset} --shard {j}/{n} --shard-margin 0 "
                             f"--through-attempt {through} --out {folder}{note}")
            problems.append("\n".join(lines + ["then merge again (the runs above resume their shard folders)."]))
            continue
        plans.append((engine, task, seed, preset, want, last, known, successes[:want]))
    if absent and problems:
        problems.append(f"shards {absent} of {n} were not given")
    if problems:
        raise ValueError("\n".join(problems))

    out_path = _prepare_out(out_path)
    lock = _Lock(out_path)
    try:
        csv_path = out_path / ATTEMPTS_CSV
        rows_out = read_attempts(csv_path)
        for engine, task, seed, preset, _, _, known, selected in plans:  # check all before writing any
            mine = _group_rows(rows_out, engine, task, seed)
            _check_preset(out_path, engine, task, seed, preset, mine)
            for r in mine:
                if r.attempt in known and known[r.attempt].success and not r.success:
                    raise ValueError(f"--out {out_path} logs attempt {r.attempt} of {engine}/{task} seed {seed} "
                                     f"as failed, but it succeeded in shard folder {known[r.attempt].folder}")
            for a, path in _present_files(out_path / engine / task, task, seed).items():
                if a in known and not known[a].success:
                    raise ValueError(f"{path} is attempt {a}, which failed in shard folder {known[a].folder}")
                if a in selected and not filecmp.cmp(path, known[a].path, shallow=False):
                    raise ValueError(f"{path} differs from {known[a].path} (the same attempt): --out holds "
                                     "another run's episodes; use another --out")
        result: dict[str, dict[str, int]] = {}
        total = sum(len(p[-1]) for p in plans)
        bar = tqdm(total=total, desc="merge-shards", unit="ep", disable=not progress)
        try:
            for engine, task, seed, _, want, last, known, selected in plans:
                folder = out_path / engine / task
                folder.mkdir(parents=True, exist_ok=True)
                for tmp in folder.glob(".*.tmp*"):
                    tmp.unlink()  # left by a killed merge or run
                copied = 0
                for a in selected:  # file first, then its row (as generate does): a killed merge resumes
                    dst = folder / episode_name(task, seed, a)
                    if not dst.exists():
                        with atomic_path(dst) as tmp:
                            shutil.copyfile(known[a].path, tmp)
                        copied += 1
                    bar.update(1)
                logged = {r.attempt for r in _group_rows(rows_out, engine, task, seed)}
                for a in range(last + 1):
                    if a not in logged:
                        _append_attempt(csv_path, known[a].row)
                result[f"{engine}/{task}/s{seed}"] = {"episodes": want, "attempts": last + 1, "copied": copied}
        finally:
            bar.close()
        return result
    finally:
        lock.release()


def count_episodes(folder: str | os.PathLike, engine: str, task: str, seed: int = DATASET_SEED) -> int:
    """Episode files of (engine, task, base seed) under `folder`."""
    sub = Path(folder) / engine / task
    return len(list(sub.glob(f"{task}_s{seed}_[0-9]*.h5"))) if sub.is_dir() else 0


def ensure_dataset(preset: Preset | str, engine: str = "mujoco", workers: int | None = None,
                   progress: bool = True, rollout: RolloutFn | None = None) -> Path:
    """Build the preset's episodes per task for `engine` under `data_dir(preset)` unless present.

    The count is `preset.sim.episodes_per_task` for MuJoCo and `preset.sim.pybullet_episodes_per_task` for the
    PyBullet ("real") twin, as `dtlib.data.hybrid.ensure_real_dataset` builds it. Returns the engine folder
    ``data/<preset>/<engine>/`` holding ``<task>/*.h5``.
    """
    from dtlib.core.paths import data_dir

    if isinstance(preset, str):
        preset = get_preset(preset)
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    out = data_dir(preset.name)
    n = preset.sim.pybullet_episodes_per_task if engine == "pybullet" else preset.sim.episodes_per_task
    if any(count_episodes(out, engine, t) < n for t in task_names()):
        generate(engine, "all", n, DATASET_SEED, preset, out, workers=workers or preset.sim.workers,
                 rollout=rollout, progress=progress)
    return out / engine


def with_dart(preset: Preset | str, sigma_mm: float) -> Preset:
    """`preset` with `SimConfig.dart_sigma_mm = sigma_mm` (TRAINING §15): the DART datasets' one difference."""
    if isinstance(preset, str):
        preset = get_preset(preset)
    if not (isinstance(sigma_mm, int | float) and math.isfinite(sigma_mm) and sigma_mm >= 0):
        raise ValueError(f"dart_sigma_mm must be a finite number >= 0 (mm), got {sigma_mm!r}")
    return replace(preset, sim=replace(preset.sim, dart_sigma_mm=float(sigma_mm)))


EXPERT_SEARCHES = ("none", "spiral", "touch")  # the expert's insertion: servo on its estimate, spiral or touch search


def _sigmas(text: str | None) -> tuple[float, float]:
    """``"FAR,NEAR"`` → (far, near) mm; None → (0, 0)."""
    if text is None:
        return 0.0, 0.0
    parts = text.split(",")
    try:
        far, near = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"--expert-sigma-mm must be FAR,NEAR in mm (e.g. 5,2), got {text!r}") from None
    return far, near


def with_expert(preset: Preset | str, far_sigma_mm: float, near_sigma_mm: float, search: str) -> Preset:
    """`preset` whose expert acts on an inexact fixture estimate (`SimConfig.expert_far_sigma_mm`,
    `expert_near_sigma_mm`) and inserts by `search` (one of `EXPERT_SEARCHES`; TRAINING §10, §30)."""
    if isinstance(preset, str):
        preset = get_preset(preset)
    for name, value in (("expert_far_sigma_mm", far_sigma_mm), ("expert_near_sigma_mm", near_sigma_mm)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0 (mm), got {value!r}")
    if search not in EXPERT_SEARCHES:
        raise ValueError(f"expert search must be one of {EXPERT_SEARCHES}, got {search!r}")
    return replace(preset, sim=replace(preset.sim, expert_far_sigma_mm=float(far_sigma_mm),
                                       expert_near_sigma_mm=float(near_sigma_mm),
                                       expert_search=search != "none", expert_touch=search == "touch"))


def _cmd_generate(args: argparse.Namespace) -> int:
    preset = get_preset(args.preset)
    try:
        if args.dart_sigma_mm is not None:
            preset = with_dart(preset, args.dart_sigma_mm)
        if args.expert_search is not None or args.expert_sigma_mm is not None:
            far, near = _sigmas(args.expert_sigma_mm)
            preset = with_expert(preset, far, near, args.expert_search or "none")
        if args.gel is not None:
            preset = with_gel(preset, args.gel)
        shard = parse_shard(args.shard) if args.shard is not None else None
        counts = generate(args.engine, args.task, args.episodes, args.seed, preset, args.out,
                          workers=args.workers or preset.sim.workers, shard=shard,
                          shard_margin=args.shard_margin, through_attempt=args.through_attempt)
    except ValueError as err:  # bad arguments or a bad file: say so without a traceback
        print(f"python -m dtlib generate: error: {err}", file=sys.stderr)
        return 2
    print(f"{'task':<20} {'episodes':>8} {'new attempts':>12} {'new failures':>12}")
    for task, c in counts.items():
        print(f"{task:<20} {c['episodes']:>8} {c['attempts']:>12} {c['failures']:>12}")
    print(f"attempts log: {Path(args.out) / ATTEMPTS_CSV}")
    if shard is not None:
        print(f"shard {shard[0]}/{shard[1]}: merge all {shard[1]} shard folders with "
              "`python -m dtlib merge-shards --out DIR SHARD_DIRS...`")
    return 0


def _cmd_merge_shards(args: argparse.Namespace) -> int:
    try:
        counts = merge_shards(args.shards, args.out, episodes=args.episodes)
    except ValueError as err:  # missing attempts, mixed shards, a bad file: say so without a traceback
        print(f"python -m dtlib merge-shards: error: {err}", file=sys.stderr)
        return 2
    print(f"{'engine/task/seed':<32} {'episodes':>8} {'attempts':>8} {'copied':>6}")
    for key, c in counts.items():
        print(f"{key:<32} {c['episodes']:>8} {c['attempts']:>8} {c['copied']:>6}")
    print(f"attempts log: {Path(args.out) / ATTEMPTS_CSV}")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate N successful expert episodes per task (resumable)")
    p.add_argument("--engine", default="mujoco", help=f"simulator: one of {ENGINES}")
    p.add_argument("--task", default="all", help=f"one of {TASK_NAMES} or 'all'")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    p.add_argument("--seed", type=int, default=0, help="base seed (attempt seeds derive from it)")
    p.add_argument("--preset", default="cpu", choices=list(PRESET_NAMES))
    p.add_argument("--out", required=True, help="output folder (holds <engine>/<task>/ and attempts.csv)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: preset.sim.workers)")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="run shard I of N (attempts ≡ I mod N) into --out; then merge-shards the N folders")
    p.add_argument("--shard-margin", type=int, default=SHARD_MARGIN,
                   help=f"successes per task a shard makes beyond ceil(episodes / N) (default {SHARD_MARGIN})")
    p.add_argument("--through-attempt", type=int, default=None, metavar="A",
                   help="with --shard: also run every attempt of the shard up to index A (merge-shards says which)")
    p.add_argument("--dart-sigma-mm", type=float, default=None, metavar="S",
                   help="DART: perturb the executed command by S mm (σ, base x and y) while the expert's clean "
                        "command is recorded (default: the preset's SimConfig.dart_sigma_mm)")
    p.add_argument("--expert-sigma-mm", default=None, metavar="FAR,NEAR",
                   help="the expert's fixture estimate: σ (mm per axis) of its error until the approach and after it "
                        "re-localises the fit 30 mm above it (default: the preset's, exact)")
    p.add_argument("--expert-search", default=None, choices=list(EXPERT_SEARCHES),
                   help="how the expert inserts from its estimate: its servo (none), the spiral or the touch-guided "
                        "search (default: the preset's)")
    p.add_argument("--gel", default=None, choices=list(GEL_MODELS),
                   help="the gel model of the tactile maps: the kinematic imprint, or with its elastic shear, "
                        "normal response or both (default: the preset's, kinematic)")
    p.set_defaults(func=_cmd_generate)
    m = sub.add_parser("merge-shards", help="merge the folders of generate --shard i/n into one dataset folder")
    m.add_argument("--out", required=True, help="dataset folder to write (may already hold other episodes)")
    m.add_argument("shards", nargs="+", metavar="SHARD_DIR", help="the shard folders, one per shard")
    m.add_argument("--episodes", type=int, default=None,
                   help="successful episodes per task (default: the --episodes the shards were run with)")
    m.set_defaults(func=_cmd_merge_shards)

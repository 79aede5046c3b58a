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

Command line::

    python -m dtlib generate --engine mujoco --task all --episodes 100 --seed 0 --preset cpu \\
        --out data/cpu --workers 2
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from dtlib.core.config import PRESET_NAMES, Preset, get_preset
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


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


class _Lock:
    """``DIR/.generate.lock`` holding the pid of the one generator writing DIR."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK_NAME
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pid = self._holder()
                if pid is not None and _alive(pid):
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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    have: int = 0  # episode files present
    next_attempt: int = 0  # next attempt index to consider
    in_flight: int = 0  # attempts submitted, not finished
    known_failed: frozenset[int] = frozenset()  # attempts recorded as failed
    present: frozenset[int] = frozenset()  # attempts whose file is present


def _scan(out: Path, engine: str, task: str, preset: Preset, seed: int, rows: list[Attempt],
          csv_path: Path) -> _TaskState:
    folder = out / engine / task
    folder.mkdir(parents=True, exist_ok=True)
    for tmp in folder.glob(".*.tmp*"):
        tmp.unlink()  # left by a killed run (`dtlib.core.io.atomic_path` names them .<name>.tmp<pid>)
    mine = [r for r in rows if r.engine == engine and r.task == task and r.base_seed == seed]
    other = {r.preset for r in mine if r.preset != preset.name}
    if other:
        raise ValueError(f"--out {out} already holds {engine}/{task} seed {seed} episodes of preset "
                         f"{sorted(other)}; use another --out for preset {preset.name!r}")
    prefix = f"{task}_s{seed}_"
    present: dict[int, Path] = {}
    for path in list_episodes(folder):
        stem = path.stem
        if stem.startswith(prefix) and stem[len(prefix):].isdigit():
            present[int(stem[len(prefix):])] = path
    logged = {r.attempt for r in mine if r.success}
    for attempt, path in sorted(present.items()):
        with open_episode(path) as ep:  # a bad file is reported by name (ValueError), never skipped
            want = {"task": task, "engine": engine, "preset": preset.name,
                    "seed": attempt_seed(seed, task, attempt)}
            got = {k: ep.attrs[k] for k in want}
            if got != want:
                raise ValueError(f"episode file {path} has attributes {got}, expected {want}")
            steps = ep.steps
        if attempt not in logged:  # killed between writing the file and logging it
            _append_attempt(csv_path, Attempt(engine, task, preset.name, seed, attempt,
                                              want["seed"], True, "", steps, 0.0,
                                              str(path.relative_to(out))))
    failed = frozenset(r.attempt for r in mine if not r.success) - set(present)
    return _TaskState(task, have=len(present), known_failed=failed, present=frozenset(present))


def generate(engine: str, tasks: Sequence[str] | str, episodes: int, seed: int, preset: Preset | str,
             out: str | os.PathLike, workers: int = 1, rollout: RolloutFn | None = None,
             progress: bool = True, max_attempts: int | None = None) -> dict[str, dict[str, int]]:
    """Make `out/<engine>/<task>/` hold `episodes` successful episodes per task; return counts per task.

    `rollout(task, seed, preset, engine=...) -> (arrays | None, meta)` defaults to
    `dtlib.sim.rollout.run_expert_episode`; `workers` > 1 runs attempts in spawned processes (the
    callable must then be importable by name). `max_attempts` (default ``max(20, 5 · episodes)``)
    bounds the attempts of one task before a RuntimeError reports the expert's failure reasons.
    """
    tasks, preset = _check_args(engine, tasks, episodes, seed, preset, workers, rollout)
    max_attempts = max_attempts or max(20, 5 * episodes)
    out = _prepare_out(out)
    lock = _Lock(out)
    try:
        return _generate(engine, tasks, episodes, seed, preset, out, workers, rollout, progress,
                         max_attempts)
    finally:
        lock.release()


def _generate(engine: str, tasks: list[str], episodes: int, seed: int, preset: Preset, out: Path,
              workers: int, rollout: RolloutFn | None, progress: bool,
              max_attempts: int) -> dict[str, dict[str, int]]:
    from tqdm import tqdm

    csv_path = out / ATTEMPTS_CSV
    rows = read_attempts(csv_path)
    states = {t: _scan(out, engine, t, preset, seed, rows, csv_path) for t in tasks}
    counts = {t: {"episodes": s.have, "attempts": 0, "failures": 0} for t, s in states.items()}
    needed = sum(max(0, episodes - s.have) for s in states.values())
    bar = tqdm(total=needed, desc=f"generate {engine}/{preset.name}", unit="ep", disable=not progress)
    pool = None
    if workers > 1 and needed:
        import multiprocessing

        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init)
    pending: dict[Future, tuple[str, int]] = {}
    reasons: dict[str, dict[str, int]] = {t: {} for t in tasks}

    def next_job(state: _TaskState) -> int | None:
        while state.next_attempt in state.known_failed or state.next_attempt in state.present:
            state.next_attempt += 1
        if state.next_attempt >= max_attempts:
            return None
        state.next_attempt += 1
        return state.next_attempt - 1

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
                while state.have + state.in_flight < episodes and len(pending) < capacity:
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
                if all(s.have >= episodes or s.next_attempt >= max_attempts for s in states.values()):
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
    short = {t: s.have for t, s in states.items() if s.have < episodes}
    if short:
        raise RuntimeError(f"the expert did not reach {episodes} successes within {max_attempts} attempts: "
                           f"episodes {short}, failure reasons {({t: reasons[t] for t in short})}")
    return counts


def _attempt_error(task: str, base_seed: int, attempt: int, err: Exception) -> RuntimeError:
    seed = attempt_seed(base_seed, task, attempt)
    return RuntimeError(f"attempt {attempt} of task {task!r} (expert seed {seed}) raised {err!r}; "
                        f"reproduce with dtlib.sim.rollout.run_expert_episode({task!r}, {seed}, preset)")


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


def _cmd_generate(args: argparse.Namespace) -> int:
    preset = get_preset(args.preset)
    try:
        counts = generate(args.engine, args.task, args.episodes, args.seed, preset, args.out,
                          workers=args.workers or preset.sim.workers)
    except ValueError as err:  # bad arguments or a bad file: say so without a traceback
        print(f"python -m dtlib generate: error: {err}", file=sys.stderr)
        return 2
    print(f"{'task':<20} {'episodes':>8} {'new attempts':>12} {'new failures':>12}")
    for task, c in counts.items():
        print(f"{task:<20} {c['episodes']:>8} {c['attempts']:>12} {c['failures']:>12}")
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
    p.set_defaults(func=_cmd_generate)

"""Closed-loop evaluation of a policy over tasks and seeds: `python -m dtlib evaluate` (§4.2, Table main_results,
App. E; docs/ARCHITECTURE.md §10).

The paper evaluates each policy with 100 trials per task in simulation. `evaluate` rolls a policy (a trained
checkpoint folder, or the privileged `expert`) through `dtlib.eval.closed_loop.run_trial` on `trials` seeds per
task in one twin, appends every finished trial to a results CSV and resumes a killed run; `summarise` turns the
rows into success rates with Wilson intervals and failure-cause counts (`dtlib.eval.stats`).

```
 --policy RUN | folder | expert ──► load_policy (refuses another --variant / --preset) ──► W worker processes
 --seed S ──► eval_seed(S, task, i), i < trials                                          (one policy, one twin each)
                                     run_trial ──► Trial ──► parent ──► RESULTS.csv (whole file, os.replace)
```

* **Seeds.** Trial i of `task` runs seed `eval_seed(S, task, i)`: `attempt_seed(10_000 + S, "eval/" + task, i)`
  (the generator's hash with its own salt) with bit 31 set. Data generation's seeds are 31-bit
  (`dtlib.data.generate.attempt_seed` masks them), so no evaluation seed can be the seed of a training episode,
  whatever the dataset size or base seed (`generator_seeds` lists the ones a preset's datasets can use; the tests
  check both). Every policy sees the same seeds, so two policies are compared pairwise
  (`dtlib.eval.stats.mcnemar_exact`).
* **Results CSV** (`COLUMNS`): one row per trial. It is rewritten whole through a temporary file and
  `os.replace` (`dtlib.core.io.write_text_atomic`) after every trial, so a killed run leaves the old table or the
  new one, never a torn line. Rows are kept in a canonical order (engine, policy, inference, task, base seed,
  trial), so the file does not depend on the number of workers or on which trial finished first; only
  ``wall_s`` differs between runs. A rerun skips the trials whose key (`KEY`: engine, task, policy, inference,
  seed) is present: a killed evaluation resumes without redoing or double-counting a trial. One CSV may hold
  several policies, engines and inference modes, but rows of one (policy, inference) must come from one
  checkpoint and preset (another is refused). An exclusive lock (``.RESULTS.csv.lock``, `fcntl.flock`, released
  by the kernel when the process dies) keeps two evaluations from writing one CSV.
* **Workers.** ``--workers W`` > 1 runs trials in W spawned processes; each loads the policy once and keeps its
  cached twin (`dtlib.sim.rollout.get_backend`); the parent writes. Every process that runs trials (this one
  with one worker) uses `threads` torch threads (default 1: small models run fastest on one, and a trial's
  floats then do not depend on the worker count).
* **Episodes side by side.** ``--envs E`` > 1 steps E episodes in each process, each on its own twin instance
  and `Policy.fork`, with the learned policy's queries of a control step batched into one model pass
  (`dtlib.eval.closed_loop.run_trials`); a slot that finishes takes the next trial. The expert's rows are the
  same for any E; a learned policy's actions then differ by float rounding from E = 1 (batched products), which
  a contact-rich rollout may amplify, so a table states its E.
* **Inference.** ``--inference chunk|ensemble`` and ``--n-action-steps K`` override the checkpoint's deployment
  fields (`dtlib.policies.tda.DEPLOYMENT_FIELDS`); the ``inference`` column says what ran: ``scripted`` (the
  expert), ``ensemble``, ``chunk`` (whole chunks) or ``chunk:K``.
* **Failures.** A policy that returns a non-finite action fails that trial (``non_finite_action``, `run_trial`)
  and the evaluation goes on; an exception of the twin names the task and seed and stops the run (what finished
  is kept).

Command line::

    python -m dtlib evaluate --policy RUN_OR_NAME --engine mujoco --task all --trials 100 --seed 0 \\
        --out results.csv [--preset cpu] [--variant full] [--workers 2] [--envs 8] [--inference chunk] \\
        [--n-action-steps K]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import io
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from dtlib.core.config import PRESET_NAMES, Preset, get_preset
from dtlib.core.io import write_text_atomic
from dtlib.core.workers import render_in_this_thread, spawn_pool
from dtlib.data.generate import attempt_seed, read_attempts
from dtlib.eval.closed_loop import FAILURES, run_trial, run_trials
from dtlib.eval.stats import binomial_floor, wilson
from dtlib.policies.base import Policy
from dtlib.policies.expert import ExpertPolicy
from dtlib.policies.registry import available_policies, load_policy, make_policy
from dtlib.policies.tda import DREAM_VARIANTS, TDAPolicy
from dtlib.sim.rollout import ENGINES
from dtlib.sim.tasks import TASKS

EVAL_SALT = 10_000  # added to --seed before hashing: evaluation seeds never reuse the generator's base seeds
EVAL_SEED_BIT = 1 << 31  # set in every evaluation seed; the generator's seeds are < 2**31
COLUMNS = ("engine", "task", "policy", "checkpoint", "inference", "preset", "base_seed", "trial", "seed", "success",
           "steps", "failure", "wall_s")
KEY = ("engine", "task", "policy", "inference", "seed")  # one trial; present in the CSV = done
GROUP = ("engine", "policy", "checkpoint", "inference")  # one evaluated configuration in `summarise`
EXPERT = "expert"
INFERENCE = ("chunk", "ensemble")
OnTrial = Callable[[dict[str, Any], int], None]


# ---------------------------------------------------------------------------------------------- seeds
def eval_seed(seed: int, task: str, trial: int) -> int:
    """The seed of evaluation trial `trial` of `task` under base seed `seed` (module docstring): 32-bit, bit 31 set."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    return attempt_seed(EVAL_SALT + seed, f"eval/{task}", trial) | EVAL_SEED_BIT


def eval_seeds(seed: int, task: str, trials: int) -> list[int]:
    """The seeds of trials 0 … `trials` − 1 of `task`."""
    return [eval_seed(seed, task, i) for i in range(trials)]


def generator_seeds(preset: Preset | str, attempts_csv: str | os.PathLike | None = None,
                    base_seed: int = 0) -> set[int]:
    """Every seed data generation can give the expert for `preset`'s datasets: the first ``max_attempts`` attempts
    (`dtlib.data.generate.generate`'s default, ``max(20, 5 · episodes)``, for the larger of the MuJoCo and PyBullet
    counts) of every task under `base_seed`, plus the seeds recorded in `attempts_csv` when given."""
    preset = get_preset(preset) if isinstance(preset, str) else preset
    episodes = max(preset.sim.episodes_per_task, preset.sim.pybullet_episodes_per_task)
    max_attempts = max(20, 5 * episodes)
    seeds = {attempt_seed(base_seed, task, i) for task in TASKS for i in range(max_attempts)}
    if attempts_csv is not None:
        seeds |= {a.seed for a in read_attempts(attempts_csv)}
    return seeds


# ---------------------------------------------------------------------------------------------- policies
@dataclass(frozen=True)
class PolicySpec:
    """What a process needs to build the evaluated policy (pickled into the workers)."""

    checkpoint: str  # resolved checkpoint folder, "" for the expert
    preset: Preset  # the preset the trials run on (a checkpoint of another preset is refused)
    variant: str | None  # the registry name the checkpoint must hold (None: any)
    overrides: tuple[tuple[str, Any], ...]  # deployment fields given to `load_policy` (inference, n_action_steps)


def resolve_checkpoint(policy: str | os.PathLike) -> Path:
    """The policy folder of `policy`: a folder with ``policy.json``, or a training run folder (``RUN/stage2/best``,
    else ``RUN/stage1/best``: the best checkpoint of its last stage). ValueError saying what is expected."""
    if isinstance(policy, str) and policy in available_policies() and not Path(policy).exists():
        raise ValueError(f"policy {policy!r} is a registry name; only {EXPERT!r} can be evaluated without training: "
                         f"pass a checkpoint folder (RUN, RUN/stage<k>/best) for it")
    folder = Path(policy)
    for cand in (folder, folder / "stage2" / "best", folder / "stage1" / "best"):
        if (cand / "policy.json").is_file():
            return cand.resolve()
    raise ValueError(f"policy must be {EXPERT!r}, a policy checkpoint folder (with policy.json) or a training run "
                     f"folder (with stage1/best or stage2/best), got {str(policy)!r}")


def policy_spec(policy: str | os.PathLike, preset: Preset | str, variant: str | None = None,
                inference: str | None = None, n_action_steps: int | None = None,
                think_only: bool = False) -> PolicySpec:
    """Validate the policy arguments (no loading): `policy` is ``"expert"`` or a checkpoint / run folder."""
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or one of {PRESET_NAMES}, got {preset!r}")
    if variant is not None and variant not in available_policies():
        raise ValueError(f"variant must be one of {available_policies()}, got {variant!r}")
    if inference is not None and inference not in INFERENCE:
        raise ValueError(f"inference must be one of {INFERENCE}, got {inference!r}")
    if n_action_steps is not None and (isinstance(n_action_steps, bool) or not isinstance(n_action_steps, int)
                                       or n_action_steps < 0):
        raise ValueError(f"n_action_steps must be an integer >= 0 (0: the whole chunk), got {n_action_steps!r}")
    if not isinstance(think_only, bool):
        raise ValueError(f"think_only must be True or False, got {think_only!r}")
    overrides = tuple((k, v) for k, v in (("inference", inference), ("n_action_steps", n_action_steps),
                                          ("think_only", think_only or None)) if v is not None)
    if str(policy) == EXPERT:
        if variant not in (None, EXPERT):
            raise ValueError(f"policy 'expert' is not variant {variant!r}")
        if overrides:
            raise ValueError(f"{' and '.join(k for k, _ in overrides)} apply to learned policies only; the expert "
                             "is scripted")
        return PolicySpec("", preset, EXPERT, ())
    return PolicySpec(str(resolve_checkpoint(policy)), preset, variant, overrides)


def build_policy(spec: PolicySpec) -> Policy:
    """The policy of `spec`: the expert, or `load_policy` of the checkpoint, which refuses another variant or
    preset than requested, naming both."""
    if not spec.checkpoint:
        return make_policy(EXPERT, spec.preset.name)
    return load_policy(spec.checkpoint, name=spec.variant, preset=spec.preset.name, **dict(spec.overrides))


def inference_label(policy: Policy) -> str:
    """How `policy` acts: ``scripted`` (not a learned policy), ``ensemble``, ``chunk`` (whole chunks) or
    ``chunk:K`` (the first K actions of each chunk); ``, draft`` follows when a Stage-2 checkpoint that dreams is
    deployed `think_only` (its THINK pass alone)."""
    if not isinstance(policy, TDAPolicy):
        return "scripted"
    draft = ", draft" if policy.config.think_only else ""
    if policy.config.inference == "ensemble":
        return "ensemble" + draft
    k = policy.n_action_steps
    return ("chunk" if k == policy.model_cfg.chunk else f"chunk:{k}") + draft


# ---------------------------------------------------------------------------------------------- results CSV
def _cell(key: str, value: Any) -> str:
    if key == "success":
        return "1" if value else "0"
    if key == "wall_s":
        return f"{float(value):.3f}"
    return str(value)


def results_text(rows: Sequence[dict[str, Any]]) -> str:
    """The CSV text of `rows` (header + one line per row, `COLUMNS`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(k, r[k]) for k in COLUMNS])
    return buf.getvalue()


def read_results(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a results CSV (typed: ints, `success` bool, `wall_s` float); [] when it does not exist.
    ValueError naming the file on another header or a malformed row."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text()
    if not text:
        return []
    reader = csv.DictReader(io.StringIO(text))
    if tuple(reader.fieldnames or ()) != COLUMNS:
        raise ValueError(f"{path} is not a results CSV of `python -m dtlib evaluate`: its header is "
                         f"{reader.fieldnames}, expected {list(COLUMNS)}")
    rows = []
    for rec in reader:
        try:
            rows.append({**rec, "base_seed": int(rec["base_seed"]), "trial": int(rec["trial"]),
                         "seed": int(rec["seed"]), "success": {"1": True, "0": False}[rec["success"]],
                         "steps": int(rec["steps"]), "wall_s": float(rec["wall_s"])})
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: malformed row {rec} ({err!r}); fix or delete the file") from err
    return rows


def _order(row: dict[str, Any]) -> tuple:
    task = TASKS.index(row["task"]) if row["task"] in TASKS else len(TASKS)
    return (row["engine"], row["policy"], row["checkpoint"], row["inference"], row["preset"], task, row["task"],
            row["base_seed"], row["trial"], row["seed"])


def write_results(path: str | os.PathLike, rows: Sequence[dict[str, Any]]) -> Path:
    """Write `rows` in canonical order to `path` atomically (temporary file + `os.replace`)."""
    return write_text_atomic(path, results_text(sorted(rows, key=_order)))


@contextlib.contextmanager
def results_lock(path: Path) -> Iterator[None]:
    """Hold ``.<name>.lock`` beside the results CSV exclusively (`fcntl.flock`: the kernel drops it when the
    process dies, so a killed run never leaves a stale lock). ValueError when another evaluation holds it."""
    lock = path.with_name(f".{path.name}.lock")
    while True:
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ValueError(f"--out {path} is being written by another evaluation (it holds {lock}); wait for it or "
                             "use another --out") from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino  # not unlinked by a finishing holder meanwhile
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(fd)


def _check_compatible(path: Path, rows: list[dict[str, Any]], name: str, label: str, checkpoint: str,
                      preset: str) -> None:
    for r in rows:
        if r["policy"] == name and r["inference"] == label and (r["checkpoint"], r["preset"]) != (checkpoint, preset):
            raise ValueError(f"--out {path} already holds {name!r} ({label}) trials of checkpoint "
                             f"{r['checkpoint'] or EXPERT!r} on preset {r['preset']!r}; this run is checkpoint "
                             f"{checkpoint or EXPERT!r} on preset {preset!r}: use another --out")


# ---------------------------------------------------------------------------------------------- running trials
_WORKER: dict[str, Any] = {}


def _worker_init(spec: PolicySpec, threads: int) -> None:
    render_in_this_thread()
    import torch

    torch.set_num_threads(max(1, int(threads)))
    _WORKER["policy"] = build_policy(spec)
    _WORKER["preset"] = spec.preset


def _one_trial(policy: Policy, preset: Preset, engine: str, task: str, seed: int) -> dict[str, Any]:
    try:
        trial, _ = run_trial(policy, task, seed, preset, engine=engine, render=not isinstance(policy, ExpertPolicy))
    except Exception as err:  # a twin failure (e.g. an unreachable start pose): name the trial
        raise RuntimeError(f"trial of task {task!r} seed {seed} on {engine} raised {err!r}; reproduce with "
                           f"dtlib.eval.closed_loop.run_trial(policy, {task!r}, {seed}, preset, engine={engine!r})"
                           ) from err
    return trial.as_row()


def _worker_trial(engine: str, task: str, seed: int) -> dict[str, Any]:
    return _one_trial(_WORKER["policy"], _WORKER["preset"], engine, task, seed)


def _some_trials(policy: Policy, preset: Preset, engine: str, jobs: Sequence[tuple[str, int]], envs: int,
                 on_row: Callable[[int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """`run_trials` of (task, seed) `jobs`, `envs` side by side; rows in the order of `jobs`."""
    try:
        trials = run_trials(policy, jobs, preset, engine, envs=envs, render=not isinstance(policy, ExpertPolicy),
                            on_result=None if on_row is None else (lambda j, t: on_row(j, t.as_row())))
    except Exception as err:
        raise RuntimeError(f"trials {list(jobs)} on {engine} raised {err!r}; reproduce one with "
                           f"dtlib.eval.closed_loop.run_trial(policy, task, seed, preset, engine={engine!r})") from err
    return [t.as_row() for t in trials]


def _worker_trials(engine: str, jobs: list[tuple[str, int]], envs: int) -> list[dict[str, Any]]:
    return _some_trials(_WORKER["policy"], _WORKER["preset"], engine, jobs, envs)


def _tasks(tasks: Sequence[str] | str) -> list[str]:
    if isinstance(tasks, str):
        tasks = list(TASKS) if tasks == "all" else [t.strip() for t in tasks.split(",")]
    tasks = list(tasks)
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        raise ValueError(f"task must be one of {TASKS} or 'all' (or a comma-separated list), got {unknown or tasks}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must not repeat, got {tasks}")
    return tasks


def _positive(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def evaluate(policy: str | os.PathLike, engine: str, tasks: Sequence[str] | str = "all", trials: int = 100,
             seed: int = 0, out: str | os.PathLike = "results.csv", preset: Preset | str = "cpu", workers: int = 1,
             inference: str | None = None, n_action_steps: int | None = None, variant: str | None = None,
             threads: int = 1, progress: bool = True, on_trial: OnTrial | None = None, envs: int = 1,
             think_only: bool = False) -> pd.DataFrame:
    """Run the trials of `policy` on `engine` not yet in the results CSV `out` and return this evaluation's rows
    (those run now and those found), typed as `read_results` types them.

    `policy`: ``"expert"`` or a checkpoint / run folder (`resolve_checkpoint`); `tasks`: names, a comma-separated
    string or ``"all"``; `trials` seeds per task (`eval_seeds`); `preset`: a name or a `Preset` (its name must be
    the checkpoint's); `variant`: the registry name the checkpoint must hold; `inference` / `n_action_steps`:
    deployment overrides; `think_only`: a Stage-2 checkpoint that dreams acts on its draft alone (the THINK pass,
    docs/TRAINING.md §42); `workers` > 1: spawned processes; `threads`: torch threads of each process running
    trials (this one with one worker); `on_trial(row, n_done)` is called after each row is written; `envs` > 1:
    episodes stepped side by side in each process with the policy's queries batched (`run_trials`).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    task_list = _tasks(tasks)
    _positive("trials", trials)
    _positive("workers", workers)
    _positive("threads", threads)
    _positive("envs", envs)
    eval_seed(seed, task_list[0], 0)  # validates the seed
    spec = policy_spec(policy, preset, variant, inference, n_action_steps, think_only)
    out = Path(out)
    if out.exists() and not out.is_file():
        raise ValueError(f"--out {out} exists and is not a file")
    out.parent.mkdir(parents=True, exist_ok=True)
    built = build_policy(spec)
    if think_only and not (isinstance(built, TDAPolicy) and built.variant in DREAM_VARIANTS and built.stage == 2
                           and built.train_cfg.stage2_dream):
        raise ValueError(f"think_only applies to a Stage-2 checkpoint that dreams (dream_only, full); "
                         f"{spec.checkpoint} does not dream")
    name, label = built.name, inference_label(built)
    base = {"engine": engine, "policy": name, "checkpoint": spec.checkpoint, "inference": label,
            "preset": spec.preset.name, "base_seed": seed}
    jobs = [(task, i, s) for task in task_list for i, s in enumerate(eval_seeds(seed, task, trials))]
    with results_lock(out):
        for tmp in out.parent.glob(f".{out.name}.tmp*"):
            tmp.unlink()  # left by a killed run (`dtlib.core.io.atomic_path`); the lock says no one else writes
        rows = read_results(out)
        _check_compatible(out, rows, name, label, spec.checkpoint, spec.preset.name)
        done = {tuple(r[k] for k in KEY) for r in rows}
        todo = [(t, i, s) for t, i, s in jobs if (engine, t, name, label, s) not in done]
        _run(built, spec, engine, todo, base, rows, out, workers, threads, progress, on_trial, envs)
        mine = {(engine, t, name, label, s) for t, _, s in jobs}
        result = [r for r in read_results(out) if tuple(r[k] for k in KEY) in mine]
    return pd.DataFrame(result, columns=list(COLUMNS))


def _run(policy: Policy, spec: PolicySpec, engine: str, todo: list[tuple[str, int, int]], base: dict[str, Any],
         rows: list[dict[str, Any]], out: Path, workers: int, threads: int, progress: bool,
         on_trial: OnTrial | None, envs: int = 1) -> None:
    from tqdm.auto import tqdm

    from dtlib.models.encoders import torch_threads

    bar = tqdm(total=len(todo), desc=f"evaluate {base['policy']} ({base['inference']}) on {engine}", unit="trial",
               disable=not progress)
    count = {"done": 0, "successes": 0}

    def record(task: str, i: int, result: dict[str, Any]) -> None:
        row = {**base, "task": task, "trial": i, "seed": result["seed"], "success": result["success"],
               "steps": result["steps"], "failure": result["failure"], "wall_s": result["wall_s"]}
        rows.append(row)
        write_results(out, rows)
        count["done"] += 1
        count["successes"] += bool(row["success"])
        bar.update(1)
        bar.set_postfix(success=f"{count['successes']}/{count['done']}")
        if on_trial is not None:
            on_trial(row, count["done"])

    try:
        if (workers == 1 or len(todo) <= 1) and envs > 1:
            with torch_threads(threads):
                _some_trials(policy, spec.preset, engine, [(t, s) for t, _, s in todo], envs,
                             on_row=lambda j, row: record(todo[j][0], todo[j][1], row))
            return
        if workers == 1 or len(todo) <= 1:
            with torch_threads(threads):
                for task, i, s in todo:
                    record(task, i, _one_trial(policy, spec.preset, engine, task, s))
            return
        pool = spawn_pool(min(workers, len(todo)), _worker_init, (spec, threads))
        pending: dict[Future, list[tuple[str, int]]] = {}
        queue = list(todo)
        try:
            while queue or pending:
                while queue and len(pending) < 2 * workers:
                    batch, queue = queue[:envs], queue[envs:]
                    if envs == 1:
                        task, i, s = batch[0]
                        fut = pool.submit(_worker_trial, engine, task, s)
                    else:
                        fut = pool.submit(_worker_trials, engine, [(t, s) for t, _, s in batch], envs)
                    pending[fut] = [(t, i) for t, i, _ in batch]
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    keys, result = pending.pop(fut), fut.result()
                    for (task, i), row in zip(keys, result if isinstance(result, list) else [result], strict=True):
                        record(task, i, row)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------------- summary
def summarise(results: pd.DataFrame | Sequence[dict[str, Any]] | str | os.PathLike) -> pd.DataFrame:
    """Success per (engine, policy, checkpoint, inference, task) and pooled over the tasks (``task = "all"``):
    successes, trials, rate, Wilson 95 % interval, the binomial floor √(r(1 − r)/n) at the observed rate, and one
    count column per failure cause of `dtlib.eval.closed_loop.FAILURES`. `results`: rows, a DataFrame or a CSV."""
    if isinstance(results, (str, os.PathLike)):
        results = read_results(results)
    df = pd.DataFrame(results) if not isinstance(results, pd.DataFrame) else results
    missing = [c for c in (*KEY, "checkpoint", "success", "failure") if c not in df.columns]
    if missing:
        raise ValueError(f"results lack the columns {missing} (rows of `python -m dtlib evaluate`)")
    cols = [*GROUP, "task", "successes", "trials", "rate", "ci_low", "ci_high", "binomial_std", *FAILURES]
    if df.empty:
        return pd.DataFrame(columns=cols)
    dup = df.duplicated(list(KEY))
    if dup.any():
        raise ValueError(f"results count {int(dup.sum())} trials twice (same {list(KEY)}), e.g. "
                         f"{df.loc[dup, list(KEY)].iloc[0].to_dict()}")
    df = df.fillna({"checkpoint": ""})
    out = []
    for keys, group in df.groupby(list(GROUP), sort=False):
        order = sorted(group["task"].unique(), key=lambda t: (TASKS.index(t) if t in TASKS else len(TASKS), t))
        for task in [*order, "all"]:
            g = group if task == "all" else group[group["task"] == task]
            k, n = int(g["success"].astype(bool).sum()), len(g)
            lo, hi = wilson(k, n)
            causes = g.loc[~g["success"].astype(bool), "failure"].value_counts()
            unknown = sorted(set(causes.index) - set(FAILURES))
            if unknown:
                raise ValueError(f"results hold failure causes {unknown} not in {FAILURES}")
            out.append({**dict(zip(GROUP, keys, strict=True)), "task": task, "successes": k, "trials": n,
                        "rate": k / n, "ci_low": lo, "ci_high": hi, "binomial_std": binomial_floor(k / n, n),
                        **{c: int(causes.get(c, 0)) for c in FAILURES}})
    return pd.DataFrame(out, columns=cols)


# ---------------------------------------------------------------------------------------------- CLI
def _cmd(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        rows = evaluate(args.policy, args.engine, args.task, args.trials, args.seed, args.out, preset=args.preset,
                        workers=args.workers, inference=args.inference, n_action_steps=args.n_action_steps,
                        variant=args.variant, threads=args.threads, envs=args.envs, think_only=args.think_only)
    except ValueError as err:  # bad arguments, another checkpoint or a bad CSV: say so without a traceback
        print(f"python -m dtlib evaluate: error: {err}", file=sys.stderr)
        return 2
    table = summarise(rows)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(table.drop(columns=["checkpoint"]).to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"{len(rows)} trials in {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="closed-loop success of a policy over tasks and seeds (resumable)")
    p.add_argument("--policy", required=True, help="'expert', a policy checkpoint folder or a training run folder")
    p.add_argument("--engine", default="mujoco", help=f"twin: one of {ENGINES}")
    p.add_argument("--task", default="all", help=f"one of {TASKS}, a comma-separated list or 'all'")
    p.add_argument("--trials", type=int, default=100, help="seeds per task")
    p.add_argument("--seed", type=int, default=0, help="base seed of the evaluation seeds (eval_seed)")
    p.add_argument("--out", required=True, help="results CSV (appended to; a rerun resumes)")
    p.add_argument("--preset", default="cpu", help=f"one of {PRESET_NAMES}; a checkpoint of another is refused")
    p.add_argument("--variant", default=None, help="refuse a checkpoint that holds another policy than this")
    p.add_argument("--workers", type=int, default=1, help="trial processes")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads of each process running trials")
    p.add_argument("--envs", type=int, default=1,
                   help="episodes stepped side by side per process, the policy queries batched across them")
    p.add_argument("--inference", default=None, help="chunk or ensemble (default: the checkpoint's)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="actions executed per chunk with --inference chunk (0: the whole chunk)")
    p.add_argument("--think-only", action="store_true",
                   help="a Stage-2 dream_only / full checkpoint acts on its draft alone (no dream)")
    p.set_defaults(func=_cmd)

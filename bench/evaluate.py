"""Closed-loop evaluation throughput: episodes per minute in MuJoCo and PyBullet, 1 and 2 workers (§4.2, App. E).

    .venv/bin/python bench/evaluate.py [--checkpoint FOLDER] [--expert-trials 8] [--learned-trials 2]
                                       [--engines mujoco,pybullet] [--no-parallel] [--profile] [--envs 8]

Every number goes through `dtlib.eval.evaluate.evaluate` (the `python -m dtlib evaluate` path: results CSV,
resume bookkeeping, worker processes) on the cpu preset:

* the privileged **expert** (physics, IK and its plan; no images: it reads none, so `evaluate` skips them);
* a **learned** policy: `--checkpoint`, or a randomly initialised Stage-2 `full` (`make_policy("full", "cpu",
  stage=2)`: Think–Dream–Act at every query, temporal ensembling) with a `Normalizer` of a few synthetic steps
  whose actions are near zero, so the arm holds still and each trial runs all `max_steps` control steps with
  every render (the worst case; it does not need to succeed). `episodes_per_min_at_expert_length` rescales its
  steps/s to the expert's mean episode length, what a policy that succeeds like the expert would take.
  `full_chunk_*` is the same policy with ``inference="chunk"`` (one model query per chunk instead of one per
  step with temporal ensembling).

With 1 worker the trials run in this process and the wall time is split (`share_*`) into the policy's
`select_action`, the observer (RGB renders, tactile maps and images, boxes), the physics step, IK, the episode
resets (the twin's and the policy's: the expert plans there) and the rest (CSV writes, the harness).
With 2 workers, `*_w2_episodes_per_min` is the steady rate 2 / (mean trial wall time) of two busy workers; the
rate over the whole call, with the spawning of two processes that import torch and build a twin, is
`*_episodes_per_min_incl_startup` (and `startup_s` the time to the first result less that trial's own); with
``--envs N`` also ``full_chunk_w2_envsN_*``, the evaluations' own setting. The issue's
targets on the cpu preset: ≥ 60 episodes/min in MuJoCo and ≥ 20 in PyBullet for the full model. With
``--envs N`` the learned policy also runs N episodes side by side in one process, its model queries batched into
one pass per control step (`dtlib.eval.closed_loop.run_trials`): ``full_envsN_*`` and ``full_chunk_envsN_*``
(`--learned-trials` × N trials each, no time split). The machine's
load average is printed: its two cores are shared, so the wall rates are lower bounds.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import tempfile
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # llvmpipe renders in the calling thread (as in bench/generate.py)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.throughput import Report  # noqa: E402
from dtlib.data.dataset import compute_stats  # noqa: E402
from dtlib.eval import closed_loop  # noqa: E402
from dtlib.eval import evaluate as E  # noqa: E402
from dtlib.policies import Normalizer, make_policy  # noqa: E402
from dtlib.policies.expert import ExpertPolicy  # noqa: E402
from dtlib.policies.tda import TDAPolicy  # noqa: E402
from dtlib.sim.observer import Observer  # noqa: E402
from dtlib.sim.rollout import get_backend  # noqa: E402
from dtlib.sim.tasks import TASKS  # noqa: E402

PRESET = get_preset("cpu")


def random_full_policy(folder: Path) -> Path:
    """A randomly initialised Stage-2 `full` of the cpu preset with near-zero actions, saved to `folder`."""
    rng = np.random.default_rng(0)
    steps = 64
    small = [{"action": rng.normal(0.0, 1e-4, (steps, 7)).astype(np.float32),
              "obs/joint_pos": rng.normal(0.0, 1.0, (steps, 6)).astype(np.float32),
              "obs/ee_pose": rng.normal(0.0, 0.2, (steps, 7)).astype(np.float32),
              "obs/gripper": rng.uniform(0.02, 0.04, steps).astype(np.float32)}]
    torch.manual_seed(0)
    policy = make_policy("full", "cpu", stage=2, normalizer=Normalizer(compute_stats(small)))
    return policy.save(folder)


class Timers:
    """Wall time inside a few methods, patched in place for the in-process (1-worker) runs."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self._undo: list = []

    def wrap(self, owner, attr: str, name: str) -> None:
        orig = getattr(owner, attr)
        total = self.total

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                total[name] += time.perf_counter() - t

        setattr(owner, attr, timed)
        self._undo.append((owner, attr, orig))

    def restore(self) -> None:
        for owner, attr, orig in reversed(self._undo):
            setattr(owner, attr, orig)
        self._undo.clear()


REPORT = Report("evaluate")  # every figure printed below, recorded in figures/throughput.csv at the end


def run(label: str, policy: str | Path, engine: str, trials: int, workers: int, out_dir: Path,
        inference: str | None = None, envs: int = 1) -> dict[str, float]:
    """Evaluate `trials` seeds spread over the four tasks; print and return the rates."""
    tasks = list(TASKS)
    per_task = max(1, -(-trials // len(tasks)))
    tasks = tasks[: min(len(tasks), trials)]
    done: list[float] = []
    timers = Timers()
    if workers == 1 and envs == 1:
        cls = ExpertPolicy if str(policy) == "expert" else TDAPolicy
        timers.wrap(cls, "select_action", "policy")
        timers.wrap(cls, "reset", "reset")
        timers.wrap(Observer, "observe", "observer")
        timers.wrap(closed_loop, "solve_ik", "ik")
        backend = get_backend(engine, PRESET)
        timers.wrap(backend, "step", "physics")
        timers.wrap(backend, "reset", "reset")
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        rows = E.evaluate(policy, engine, tasks, trials=per_task, seed=0,
                          out=out_dir / f"{label}_{engine}_{workers}.csv", preset=PRESET, workers=workers, threads=1,
                          inference=inference, progress=False, envs=envs,
                          on_trial=lambda row, n: done.append(time.perf_counter()))
    finally:
        timers.restore()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(rows)
    steps = int(rows["steps"].sum())
    tag = f"{label}_{engine}" + ("" if workers == 1 else f"_w{workers}") + ("" if envs == 1 else f"_envs{envs}")
    res = {"episodes": n, "steps": steps, "mean_steps": steps / n, "success": float(rows["success"].mean())}
    if workers == 1:
        res["episodes_per_min"] = 60 * n / wall
        res["steps_per_s"] = steps / wall
        res["cpu_s_per_episode"] = cpu / n
        if envs == 1:
            for part in ("policy", "observer", "physics", "ik", "reset"):
                res[f"share_{part}"] = timers.total[part] / wall
            res["share_other"] = 1 - sum(timers.total.values()) / wall
    else:  # each worker runs `envs` trials at a time: W · envs / (mean trial time) once they have started
        res["episodes_per_min"] = 60 * workers * envs / float(rows["wall_s"].mean())
        res["episodes_per_min_incl_startup"] = 60 * n / wall
        res["startup_s"] = done[0] - t0 - float(rows["wall_s"].min())  # first result minus its own trial time
    for key, value in res.items():
        REPORT(f"{tag}_{key}", value)
    return res


def profile(policy: str | Path, engine: str, out_dir: Path, top: int = 18) -> None:
    """cProfile of one learned trial in this process: the functions with the most own time."""
    prof = cProfile.Profile()
    prof.enable()
    E.evaluate(policy, engine, "peg_in_hole", trials=1, seed=1, out=out_dir / f"profile_{engine}.csv", preset=PRESET,
               threads=1, progress=False)
    prof.disable()
    print(f"--- profile of one learned {engine} trial (tottime) ---")
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="a trained cpu-preset policy folder (default: random full)")
    ap.add_argument("--expert-trials", type=int, default=8, help="expert trials per engine and worker count")
    ap.add_argument("--learned-trials", type=int, default=1, help="learned-policy trials per engine with 1 worker "
                                                                   "(twice as many with 2)")
    ap.add_argument("--engines", default="mujoco,pybullet", help="comma-separated engines")
    ap.add_argument("--no-parallel", action="store_true", help="skip the 2-worker runs")
    ap.add_argument("--profile", action="store_true", help="also cProfile one learned trial per engine")
    ap.add_argument("--envs", type=int, default=1, help="also run the learned policy N episodes side by side")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"load_average_1min: {os.getloadavg()[0]:.2f}")
    print(f"cpu_count: {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        learned = Path(args.checkpoint) if args.checkpoint else random_full_policy(out / "full_random")
        print(f"learned_policy: {'checkpoint ' + str(learned) if args.checkpoint else 'random full (stage 2)'}")
        for engine in args.engines.split(","):
            expert = run("expert", "expert", engine, args.expert_trials, 1, out)
            full = run("full", learned, engine, args.learned_trials, 1, out)
            at = 60 * full["steps_per_s"] / expert["mean_steps"]
            REPORT(f"full_{engine}_episodes_per_min_at_expert_length", at)
            chunk = run("full_chunk", learned, engine, args.learned_trials, 1, out, inference="chunk")
            REPORT(f"full_chunk_{engine}_episodes_per_min_at_expert_length",
                   60 * chunk["steps_per_s"] / expert["mean_steps"])
            if args.envs > 1:
                for label, inference in (("full", None), ("full_chunk", "chunk")):
                    r = run(label, learned, engine, args.envs * args.learned_trials, 1, out, inference=inference,
                            envs=args.envs)
                    REPORT(f"{label}_{engine}_envs{args.envs}_episodes_per_min_at_expert_length",
                           60 * r["steps_per_s"] / expert["mean_steps"])
            if not args.no_parallel:
                run("expert", "expert", engine, args.expert_trials, 2, out)
                w2 = run("full", learned, engine, 2 * args.learned_trials, 2, out)
                REPORT(f"full_{engine}_w2_episodes_per_min_at_expert_length",
                       w2["episodes_per_min"] * w2["mean_steps"] / expert["mean_steps"])
                if args.envs > 1:  # how the evaluations run: 2 processes, chunks, `envs` episodes batched in each
                    w2c = run("full_chunk", learned, engine, 2 * args.envs * args.learned_trials, 2, out,
                              inference="chunk", envs=args.envs)
                    REPORT(f"full_chunk_{engine}_w2_envs{args.envs}_episodes_per_min_at_expert_length",
                           w2c["episodes_per_min"] * w2c["mean_steps"] / expert["mean_steps"])
            if args.profile:
                profile(learned, engine, out)
    print(f"load_average_1min_end: {os.getloadavg()[0]:.2f}")
    REPORT.save()


if __name__ == "__main__":
    main()

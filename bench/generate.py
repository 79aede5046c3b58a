"""Dataset generation throughput: synchronized steps per second per core, expert success, extrapolations.

    .venv/bin/python bench/generate.py [--engine mujoco|pybullet|both] [--episodes 2] [--success-attempts 40]

One synchronized step = 30 Hz control step of the expert: physics (8 MuJoCo steps of 1/240 s), IK,
TPV + wrist RGB, two indentation maps + shear fields, the tactile RGB of both fingers
(`dtlib.tactile`) and writing the episode (`dtlib.data.episode.write_episode`). Costs are process CPU
time on one core (Mesa's llvmpipe renders in the calling thread: ``LP_NUM_THREADS=0``), so they do
not depend on how busy the other core is; wall time on a shared machine is longer.

The expert's success rate is measured on `--success-attempts` seeds per task without rendering
(the physics and the expert are identical with and without cameras). The last lines are
``name: value``: steps/s per core, per-part costs, expert success per task, the cpu dataset's build time
on 2 cores and the paper-scale extrapolation (4 × 1000 demonstrations at cpu-preset resolution).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

from dtlib.core.config import get_preset  # noqa: E402
from dtlib.core.throughput import Report  # noqa: E402
from dtlib.core.workers import render_in_this_thread  # noqa: E402
from dtlib.sim import rollout  # noqa: E402
from dtlib.sim.tasks import TASKS  # noqa: E402


def measure(engine: str, episodes: int, attempts: int) -> dict[str, float]:
    render_in_this_thread()  # what a generation worker runs first: one render and one OpenCV thread
    preset = get_preset("cpu")
    if engine not in rollout.ENGINES:
        print(f"{engine}: not available (dtlib.sim.rollout offers {rollout.ENGINES})")
        return {}
    try:
        from dtlib.data.episode import write_episode
    except ImportError:
        write_episode = None
    tmp = Path(tempfile.mkdtemp(prefix="bench_generate_"))
    out: dict[str, float] = {}
    cost = {"sim": 0.0, "tactile_rgb": 0.0, "write": 0.0}
    steps_total, bytes_total, kept = 0, 0, 0
    original = rollout.tactile_rgb
    timer = {"t": 0.0}

    def timed_tactile(*args):
        t0 = time.process_time()
        result = original(*args)
        timer["t"] += time.process_time() - t0
        return result

    rollout.tactile_rgb = timed_tactile
    rollout.run_expert_episode(TASKS[0], 10_000, preset, engine=engine)  # warm-up: compile models, build renderers
    timer["t"] = 0.0
    try:
        for task in TASKS:
            rollout.run_expert_episode(task, 10_001, preset, engine=engine)  # warm this task's model
            timer["t"] = 0.0
            for seed in range(episodes):
                t0 = time.process_time()
                arrays, meta = rollout.run_expert_episode(task, seed, preset, engine=engine)
                t1 = time.process_time()
                if arrays is None:
                    continue
                cost["sim"] += t1 - t0 - timer["t"]
                cost["tactile_rgb"] += timer["t"]
                timer["t"] = 0.0
                if write_episode is not None:
                    attrs = {k: v for k, v in meta.items() if k not in ("failure_reason", "steps")}
                    path = tmp / f"{task}_{seed}.h5"
                    t2 = time.process_time()
                    write_episode(path, arrays, attrs)
                    cost["write"] += time.process_time() - t2
                    bytes_total += path.stat().st_size
                steps_total += meta["steps"]
                kept += 1
                print(f"{engine} {task} seed {seed}: {meta['steps']} steps, optics {meta.get('tactile_optics')}")
    finally:
        rollout.tactile_rgb = original
        shutil.rmtree(tmp, ignore_errors=True)
    if steps_total == 0:
        print(f"{engine}: no successful episode to time")
        return {}
    total = sum(cost.values())
    out["steps_per_s_per_core"] = steps_total / total
    out["sim_render_ms_per_step"] = 1000 * cost["sim"] / steps_total
    out["tactile_rgb_ms_per_step"] = 1000 * cost["tactile_rgb"] / steps_total
    out["write_ms_per_step"] = 1000 * cost["write"] / steps_total
    out["steps_per_s_per_core_without_tactile_rgb"] = steps_total / (cost["sim"] + cost["write"])
    out["steps_per_s_per_core_physics_rgb_maps"] = steps_total / cost["sim"]  # physics + 2 RGB + 2 maps + expert
    out["mean_steps_per_episode"] = steps_total / kept
    if bytes_total:
        out["mb_per_episode"] = bytes_total / kept / 1e6
    rates = []
    for task in TASKS:
        ok = sum(bool(rollout.run_expert_episode(task, 1000 + s, preset, engine=engine, render=False)[1]["success"])
                 for s in range(attempts))
        out[f"expert_success_{task}"] = ok / attempts
        print(f"{engine} {task}: expert {ok}/{attempts} (seeds 1000..{1000 + attempts - 1}, no render)")
        rates.append(max(ok / attempts, 1e-3))
    seconds_per_demo = sum(out["mean_steps_per_episode"] / out["steps_per_s_per_core"] / r for r in rates) / len(rates)
    n_cpu = preset.sim.episodes_per_task * len(TASKS)
    out["cpu_dataset_minutes_2cores"] = n_cpu * seconds_per_demo / 2 / 60
    if bytes_total:
        out["cpu_dataset_gb"] = n_cpu * out["mb_per_episode"] / 1000
    out["paper_scale_hours_2cores"] = 4 * 1000 * seconds_per_demo / 2 / 3600
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="mujoco", choices=("mujoco", "pybullet", "both"))
    parser.add_argument("--episodes", type=int, default=2, help="timed episodes per task")
    parser.add_argument("--success-attempts", type=int, default=40, help="seeds per task for the success rate")
    args = parser.parse_args()
    if args.episodes < 1 or args.success_attempts < 1:
        raise SystemExit("--episodes and --success-attempts must be ≥ 1")
    engines = ("mujoco", "pybullet") if args.engine == "both" else (args.engine,)
    results = {}
    for engine in engines:
        t0 = time.perf_counter()
        res = measure(engine, args.episodes, args.success_attempts)
        print(f"{engine}: bench took {time.perf_counter() - t0:.0f} s wall")
        results[engine] = res
    report = Report("generate")
    for engine, res in results.items():
        if not res:
            print(f"{engine}_steps_per_s_per_core: not available")
        for name, value in res.items():
            report(f"{engine}_{name}", float(value))
    report.save()


if __name__ == "__main__":
    main()

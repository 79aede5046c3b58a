"""Episode file cost: write time per episode and per step, bytes per field, dataset size on disk.

    .venv/bin/python bench/episode_io.py [FOLDER_OR_FILES ...] [--episodes-per-task N]

Without arguments it generates one cpu-preset episode per task with the real expert
(`dtlib.sim.rollout`) into a temporary folder; with a folder it re-writes the episodes found there.
Each episode is written 3 times (median kept) with `dtlib.data.episode.write_episode` on one core.
Extrapolates to the cpu dataset (preset.sim.episodes_per_task per task) and to the paper's
4 × 1000 demonstrations (scaled by pixel counts of the paper preset).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py

from dtlib.core.config import get_preset
from dtlib.data.episode import SCHEMA, list_episodes, read_episode, write_episode
from dtlib.data.generate import generate, task_names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sources", nargs="*", help="episode folders or files (default: generate 1/task)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="episode_io_"))
    cpu = get_preset("cpu")
    files: list[Path] = []
    if args.sources:
        for s in args.sources:
            p = Path(s)
            files += list_episodes(p) if p.is_dir() else [p]
    else:
        t0 = time.perf_counter()
        generate("mujoco", "all", 1, 0, cpu, tmp / "gen", workers=1, progress=False)
        print(f"generated {len(task_names())} cpu episodes in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        files = list_episodes(tmp / "gen")
    per_field: dict[str, int] = {k: 0 for k in SCHEMA}
    steps = total_bytes = 0
    write_s: list[float] = []
    cpu_s: list[float] = []
    raw = 0
    for path in files:
        ep = read_episode(path)
        times, cpu_t = [], []
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            out = write_episode(tmp / "rewrite.h5", ep.arrays, ep.attrs)
            times.append(time.perf_counter() - t0)
            cpu_t.append(time.process_time() - c0)
        write_s.append(statistics.median(times))
        cpu_s.append(statistics.median(cpu_t))
        with h5py.File(out, "r") as f:
            for key in SCHEMA:
                per_field[key] += f[key].id.get_storage_size()
        steps += ep.steps
        total_bytes += out.stat().st_size
        raw += sum(a.nbytes for a in ep.arrays.values())
        print(f"{path.name}: T={ep.steps} {out.stat().st_size / 1e6:.2f} MB write {write_s[-1] * 1e3:.1f} ms",
              file=sys.stderr)
    n = len(files)
    for key, b in sorted(per_field.items(), key=lambda kv: -kv[1]):
        print(f"  {key:28s} {b / steps / 1e3:8.2f} kB/step  {100 * b / total_bytes:5.1f} %", file=sys.stderr)
    per_ep = total_bytes / n
    per_step = total_bytes / steps
    cpu_eps = cpu.sim.episodes_per_task * len(task_names())
    paper = get_preset("paper").sim
    pix = lambda s: s.image_hw[0] * s.image_hw[1], lambda s: s.tactile_hw[0] * s.tactile_hw[1]  # noqa: E731
    img_b = sum(per_field[k] for k in ("obs/tpv_rgb", "obs/wrist_rgb"))
    tac_b = sum(per_field[k] for k in ("obs/tactile_rgb", "obs/tactile_depth", "obs/tactile_shear"))
    rest = total_bytes - img_b - tac_b
    paper_per_ep = (img_b * pix[0](paper) / pix[0](cpu.sim) + tac_b * pix[1](paper) / pix[1](cpu.sim) + rest) / n
    print(f"load_average_1min: {os.getloadavg()[0]:.1f} (timings are inflated when the machine is shared)")
    print(f"episodes: {n}")
    print(f"mean_steps: {steps / n:.1f}")
    print(f"compression_ratio: {raw / total_bytes:.2f}")
    print(f"write_ms_per_episode: {1e3 * statistics.mean(write_s):.1f}")
    print(f"write_ms_per_step: {1e3 * sum(write_s) / steps:.3f}")
    print(f"write_cpu_ms_per_step: {1e3 * sum(cpu_s) / steps:.3f}")
    print(f"mb_per_episode: {per_ep / 1e6:.2f}")
    print(f"kb_per_step: {per_step / 1e3:.1f}")
    print(f"cpu_dataset_gb ({cpu_eps} episodes): {cpu_eps * per_ep / 1e9:.2f}")
    print(f"paper_dataset_gb (4000 episodes, paper resolutions, same steps): {4000 * paper_per_ep / 1e9:.1f}")


if __name__ == "__main__":
    main()

"""Tactile optics speed on one core: dtlib.tactile vs the taxim package's JAX CPU backend, in one run.

Frames: the nine task objects and the six agreement shapes pressed at a few poses (our side: markers on and
a shear field, no noise; the reference: no markers, no shadows — it has no markers). Reports the median
time per frame at 240 × 320 and 120 × 160 and the speed ratio at 240 × 320. The process is pinned to one
CPU and every thread pool is set to one thread. Run: `.venv/bin/python bench/tactile_render.py`.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from dtlib.shapes import TASK_OBJECTS, indentation_map  # noqa: E402
from dtlib.tactile import TactileRenderer, contact_shear, reference_renderer  # noqa: E402

cv2.setNumThreads(1)
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

SHAPES = ["sphere", "cylinder", "box", "hex_prism", "usb_plug", "gear_teeth"]


def frames(hw: tuple[int, int]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for k, name in enumerate(list(TASK_OBJECTS) + SHAPES):
        for j, pose in enumerate(((0.0, 0.0, 0.0), (2.0, -1.5, 0.5), (-3.0, 1.0, -0.3))):
            ind = indentation_map(name, hw, None if name in TASK_OBJECTS else 0.8,
                                  center_mm=pose[:2], angle_rad=pose[2] + 0.1 * k)
            out.append((ind, contact_shear(ind, (0.1 * (j - 1), 0.05), twist_rad=0.02)))
    return out


def time_per_frame(fn, items, rounds: int) -> float:
    for it in items[:3]:
        fn(it)
    times = []
    for _ in range(rounds):
        for it in items:
            t0 = time.perf_counter()
            fn(it)
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main() -> None:
    try:
        ref = reference_renderer("gelsight_mini")
    except ImportError as err:
        ref, why = None, str(err)
    results = {}
    for hw in ((240, 320), (120, 160)):
        items = frames(hw)
        r = TactileRenderer(hw)
        ours = time_per_frame(lambda it, r=r: r.render(it[0], shear=it[1]), items, rounds=5)
        nomark = time_per_frame(lambda it, r=r: r.render(it[0], markers=False), items, rounds=3)
        full = np.full(hw, 0.3, np.float32)  # worst case: contact over the whole field
        worst = time_per_frame(lambda it, r=r: r.render(it), [full] * 5, rounds=4)
        print(f"ours {hw[0]}x{hw[1]}: {ours:.2f} ms/frame markers+shear, {nomark:.2f} without markers, "
              f"{worst:.2f} full-field contact ({len(items)} frames)")
        theirs = None
        if ref is not None:
            theirs = time_per_frame(lambda it: ref(it[0]), items, rounds=2)
            print(f"reference {hw[0]}x{hw[1]}: {theirs:.2f} ms/frame (taxim JAX CPU, no shadow)")
        results[hw] = (ours, theirs)
    if ref is not None:
        print(f"speedup_120x160: {results[(120, 160)][1] / results[(120, 160)][0]:.1f}")
    print(f"ms_240x320: {results[(240, 320)][0]:.3f}")
    print(f"ms_120x160: {results[(120, 160)][0]:.3f}")
    if ref is None:
        print(f"speedup_vs_reference: n/a ({why})")
    else:
        print(f"speedup_vs_reference: {results[(240, 320)][1] / results[(240, 320)][0]:.1f}")


if __name__ == "__main__":
    main()

"""Tactile optics speed on one core: dtlib.tactile vs the taxim package's JAX CPU backend, in one run.

Frames: the nine task objects and the six agreement shapes pressed at a few poses (our side: markers on and
a shear field, no noise; the reference: no markers, no shadows — it has no markers). Reports the median
time per frame at 240 × 320 and 120 × 160 and the speed ratio at 240 × 320. The process is pinned to one
CPU and every thread pool is set to one thread. Run: `.venv/bin/python bench/tactile_render.py`.

With Taxim's optional shadows at 240 × 320 (ours: `shadow=True`, markers and shear as above; the reference:
`with_shadow=True`, on the first pose of each object, two rounds, as it takes ~0.5 s a frame) the figures are
printed above the last three lines, which stay the shadow-free targets.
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

from dtlib.tactile import TactileRenderer, contact_shear, reference_renderer  # noqa: E402
from dtlib.tactile.shapes import TASK_OBJECTS, indentation_map  # noqa: E402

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


def time_per_frame(fn, items, rounds: int) -> tuple[float, float]:
    """(median over frames of each frame's fastest round, median over all calls), ms. The first is robust to
    other processes sharing the core (timeit's rule: the minimum is the machine's speed, the rest is noise)."""
    for it in items[:3]:
        fn(it)
    times = np.empty((rounds, len(items)))
    for r in range(rounds):
        for i, it in enumerate(items):
            t0 = time.perf_counter()
            fn(it)
            times[r, i] = time.perf_counter() - t0
    return float(np.median(times.min(axis=0)) * 1e3), float(np.median(times) * 1e3)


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
        print(f"ours {hw[0]}x{hw[1]} (best-of-rounds / all-calls median): markers+shear {ours[0]:.2f} / "
              f"{ours[1]:.2f} ms, no markers {nomark[0]:.2f} / {nomark[1]:.2f} ms, full-field contact "
              f"{worst[0]:.2f} / {worst[1]:.2f} ms ({len(items)} frames)")
        theirs = (float("nan"), float("nan"))
        if ref is not None:
            theirs = time_per_frame(lambda it: ref(it[0]), items, rounds=3)
            print(f"reference {hw[0]}x{hw[1]} (taxim JAX CPU, no shadow): {theirs[0]:.2f} / {theirs[1]:.2f} ms")
        results[hw] = (ours[0], theirs[0])
        if hw == (240, 320):
            shadow = time_per_frame(lambda it, r=r: r.render(it[0], shear=it[1], shadow=True), items, rounds=5)
            print(f"ours {hw[0]}x{hw[1]} with shadows (markers+shear): {shadow[0]:.2f} / {shadow[1]:.2f} ms")
            theirs_shadow = (float("nan"), float("nan"))
            if ref is not None:
                ref_shadow = reference_renderer("gelsight_mini", with_shadow=True)
                first_pose = items[::3]
                theirs_shadow = time_per_frame(lambda it, f=ref_shadow: f(it[0]), first_pose, rounds=2)
                print(f"reference {hw[0]}x{hw[1]} (taxim JAX CPU, with shadow, {len(first_pose)} frames): "
                      f"{theirs_shadow[0]:.2f} / {theirs_shadow[1]:.2f} ms")
            results["shadow"] = (shadow[0], theirs_shadow[0])
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"shadow_ms_240x320: {results['shadow'][0]:.3f}")
    if ref is not None:
        print(f"shadow_reference_ms_240x320: {results['shadow'][1]:.1f}")
        print(f"shadow_speedup_vs_reference: {results['shadow'][1] / results['shadow'][0]:.1f}")
        print(f"speedup_120x160: {results[(120, 160)][1] / results[(120, 160)][0]:.1f}")
    print(f"ms_240x320: {results[(240, 320)][0]:.3f}")
    print(f"ms_120x160: {results[(120, 160)][0]:.3f}")
    if ref is None:
        print(f"speedup_vs_reference: n/a ({why})")
    else:
        print(f"speedup_vs_reference: {results[(240, 320)][1] / results[(240, 320)][0]:.1f}")


if __name__ == "__main__":
    main()

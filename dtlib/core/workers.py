"""Worker processes that die with their parent.

`spawn_pool` is a `concurrent.futures.ProcessPoolExecutor` on the "spawn" start method (a fresh interpreter: no
forked EGL or torch state) whose workers watch their parent. When the parent is killed (SIGKILL, SIGTERM, a closed
terminal) it runs no cleanup, and its workers would otherwise finish their running task and linger (seen: two
evaluation workers of a killed `python -m dtlib evaluate` still alive 20 minutes later, competing for the cores).
`exit_with_parent` ends a worker within about a second of the parent's death instead; whatever the worker had not
handed back is lost, which the atomic writes of `dtlib.core.io` and the resumable loops already allow for.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any


def exit_with_parent(poll_s: float = 0.5) -> None:
    """Start a daemon thread that ends this process (`os._exit(1)`) once its parent process has died."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _start(initializer: Callable[..., Any] | None, initargs: Sequence[Any]) -> None:
    exit_with_parent()
    if initializer is not None:
        initializer(*initargs)


def render_in_this_thread() -> None:
    """Configure a worker process of a pool that already shares the cores out: headless EGL rendering in the
    calling thread (Mesa's llvmpipe, ``LP_NUM_THREADS=0``) and one OpenCV thread. Per-worker thread pools on
    small frames cost CPU for nothing: 15–38 % more a generation step (`bench/generate.py`). Call it before the
    first GL context or OpenCV call."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import cv2

    cv2.setNumThreads(1)


def spawn_pool(workers: int, initializer: Callable[..., Any] | None = None,
               initargs: Sequence[Any] = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes, each running `initializer(*initargs)` once, that exit when this process dies."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start,
                               initargs=(initializer, tuple(initargs)))

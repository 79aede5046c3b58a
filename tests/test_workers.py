"""`dtlib.core.workers.spawn_pool`: its workers run their initializer and end when the parent is killed."""

import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from dtlib.core.workers import spawn_pool

ROOT = Path(__file__).resolve().parents[1]

KILLED_PARENT = """
import os, time
from dtlib.core.workers import spawn_pool
if __name__ == "__main__":
    pool = spawn_pool(1)
    pid = pool.submit(os.getpid).result()
    pool.submit(time.sleep, 120)  # the worker is busy when its parent dies
    time.sleep(0.5)
    print(pid, flush=True)
    os._exit(9)  # like SIGKILL: no cleanup, no pool shutdown
"""


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_a_busy_worker_exits_when_its_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(KILLED_PARENT)
    proc = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 9, proc.stderr[-2000:]
    pid = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 15
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _gone(pid), f"worker {pid} outlived its killed parent"


def _initialised(_: int) -> str:
    import os

    return os.environ.get("DTLIB_TEST_INIT", "")


def _set(value: str) -> None:
    import os

    os.environ["DTLIB_TEST_INIT"] = value


def test_the_initializer_runs_in_each_worker_and_bad_counts_are_refused():
    with spawn_pool(2, _set, ("ready",)) as pool:
        assert list(pool.map(_initialised, range(4))) == ["ready"] * 4
    with pytest.raises(ValueError, match="workers must be >= 1"):
        spawn_pool(0)

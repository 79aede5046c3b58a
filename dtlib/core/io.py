"""Atomic file writes: a temporary file beside the target, then `os.replace`.

Every file a loader may read (episodes, manifests, checkpoints, token caches, results CSVs) is written
through `atomic_path`, so a killed run leaves either the old file or the new one, never a half-written
file that a loader would accept. The temporary name carries the process id, so two processes writing
the same target do not clobber each other's partial file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`, on error delete it.

    `suffix` is appended to the temporary name (libraries such as numpy add ``.npy`` themselves when a
    name lacks it; pass the extension they expect). The parent folder is created on demand.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(path: str | os.PathLike, write: Callable[[Path], Any], suffix: str = "") -> Path:
    """Call `write(tmp)` on a temporary path, then rename it onto `path` (`atomic_path`)."""
    with atomic_path(path, suffix) as tmp:
        write(tmp)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    """Write `obj` as JSON to `path` atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent) + "\n")


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """`torch.save(obj)` to `path` atomically (never a half-written checkpoint)."""
    import torch

    return write_atomic(path, lambda tmp: torch.save(obj, tmp))


@contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success it replaces `path` as a whole (a policy checkpoint:
    config, weights and processor appear together or not at all), on error it is deleted."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    old = path.with_name(f".{path.name}.old{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def process_alive(pid: int) -> bool:
    """Whether a process with id `pid` exists (a lock's holder, a leftover temporary file's writer)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True



def write_table_atomic(table: Any, path: str | os.PathLike) -> Path:
    """A pandas table as CSV (no index) at `path`, atomically."""
    return write_text_atomic(path, table.to_csv(index=False))

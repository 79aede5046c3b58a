"""Which machine produced a result (the brief's "Determinism": the same seed gives the same data).

Generation is byte-identical across machines, but floating-point training is not: the same recipe, data and
seed, retrained on another CPU, gave 4 instead of 11 successes of 200 (docs/TRAINING.md §42). A checkpoint
therefore records the host that trained it (`host_info`, in ``policy.json``'s provenance), so that two results can
be told apart by machine as well as by recipe.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def cpu_model(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; `platform.processor()` elsewhere, ``""`` when unknown)."""
    path = Path(cpuinfo)
    if path.is_file():
        for line in path.read_text(errors="replace").splitlines():
            name, _, value = line.partition(":")
            if name.strip() == "model name":
                return value.strip()
    return platform.processor()


def host_info() -> dict[str, Any]:
    """The machine and library versions a training run depends on numerically: CPU model, logical cores,
    Python, torch and its intra-op thread count."""
    import torch

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else ""}

"""Which machine produced a result (the brief's "Determinism": the same seed gives the same data).

Generation is byte-identical across machines, but floating-point training is not: the same recipe, data and
seed, retrained on another CPU, gave 4 instead of 11 successes of 200 (docs/TRAINING.md §42). A checkpoint
therefore records the host that trained it (`host_info`, in ``policy.json``'s provenance), so that two results can
be told apart by machine as well as by recipe. Two machines that both report "AMD EPYC" may run different vector
code: torch's CPU capability (AVX2 or AVX-512) and native bfloat16 are recorded too (§44).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch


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
    """The machine and library versions a training run depends on numerically: CPU model, logical cores, the
    vector code torch runs on it (`torch.backends.cpu.get_cpu_capability`: "AVX2", "AVX512", ...) and whether it
    computes bfloat16 natively (`native_bf16`), Python, torch and its intra-op threads."""
    import torch

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bf16": native_bf16(), "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else ""}


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether `device` computes bfloat16 matrix products natively: on the CPU, AVX-512 BF16 or AMX tiles (torch's
    own CPU-capability probes, `torch.cpu._is_avx512_bf16_supported`; private, hence the fallback to False); on
    CUDA, `torch.cuda.is_bf16_supported`."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    probes = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(probe()) for probe in probes if callable(probe))

"""Headless OpenGL hygiene for MuJoCo's EGL rendering on a CPU (Mesa llvmpipe).

Mesa's software rasterizer and triton (which torch and torchvision import lazily, e.g. through
`torchvision.ops` → `torch._dynamo`) each load their own LLVM. Loading triton *after* an EGL context
exists crashes the process with a segmentation fault; loading it first is safe. `preload()` imports
triton when it is installed (≈ 0.2 s) and is called by every dtlib module that creates a GL context,
so the order in which a notebook or a test imports things no longer matters.
"""

from __future__ import annotations

_done = False


def preload() -> None:
    """Load triton's LLVM before Mesa's; a no-op when triton is absent or already loaded."""
    global _done
    if _done:
        return
    _done = True
    try:
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 — absent or broken triton: nothing to protect against
        pass

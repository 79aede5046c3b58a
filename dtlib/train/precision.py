"""Mixed precision for the policy's training step (ours; `TrainConfig.precision`).

"fp32" trains in float32 throughout (the paper does not say; the smoke and paper presets'). "bf16" runs each step's
forward pass under `torch.autocast` with bfloat16: matrix products take bfloat16 inputs and accumulate in float32,
while the weights, their gradients and AdamW's state stay float32 (the usual mixed-precision recipe; the backward
pass follows the forward's casts). On a CPU with AVX-512 BF16 a bfloat16 matrix product is 4–5× faster than a
float32 one (`bench/train.py`), and on the CPU the attention runs in PyTorch's math kernel: its flash kernel's
bfloat16 backward is slower there than the float32 one. The cpu preset trains in "bf16": paired on 200 MuJoCo seeds,
a bf16 run of `act_tactile` could not be told from its float32 twin (docs/TRAINING.md §24). Evaluation and
deployment stay float32.
"""

from __future__ import annotations

import contextlib

import torch

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: object) -> str:
    """`precision` when it is one of `PRECISIONS`, else ValueError naming the field."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return str(precision)


def autocast(precision: str, device: torch.device | str = "cpu") -> contextlib.AbstractContextManager:
    """The context a training step's forward pass runs in for `precision` on `device` (module docstring)."""
    device = torch.device(device)
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    if device.type == "cpu":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
    stack.enter_context(torch.autocast(device.type, dtype=torch.bfloat16))
    return stack

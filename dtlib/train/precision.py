"""Mixed precision for the policy's training step (ours; `TrainConfig.precision`).

"fp32" trains in float32 throughout (the paper does not say; the smoke and paper presets'). "bf16" runs each step's
forward pass under `torch.autocast` with bfloat16: matrix products take bfloat16 inputs and accumulate in float32,
while the weights, their gradients and AdamW's state stay float32 (the usual mixed-precision recipe; the backward
pass follows the forward's casts). On a CPU with AVX-512 BF16 a bfloat16 matrix product is 4–5× faster than a
float32 one (`bench/train.py`), and on the CPU the attention runs in PyTorch's math kernel: its flash kernel's
bfloat16 backward is slower there than the float32 one. Paired on 200 MuJoCo seeds, a bf16 run of `act_tactile`
could not be told from its float32 twin (docs/TRAINING.md §24). Evaluation and deployment stay float32.

On a CPU without native bfloat16 (AVX2 alone, no AVX-512 BF16 or AMX) oneDNN emulates it, and a bf16 step is about
14× *slower* than a float32 one (`bench/train.py` on such a machine, docs/TRAINING.md §44). So the cpu preset asks
for "auto": `resolve_precision` turns it into "bf16" where the device computes bfloat16 natively (`native_bf16`) and
"fp32" elsewhere, before the recipe is recorded, so that a checkpoint names the precision it was trained in and a
run resumed on a machine that resolves otherwise is refused as another recipe.
"""

from __future__ import annotations

import contextlib

import torch

from dtlib.core.host import native_bf16

PRECISIONS = ("fp32", "bf16", "auto")  # "auto": bf16 where the device computes it natively, else fp32


def check_precision(precision: object) -> str:
    """`precision` when it is one of `PRECISIONS`, else ValueError naming the field."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return str(precision)


def resolve_precision(precision: object, device: torch.device | str = "cpu") -> str:
    """The precision a training step on `device` runs in: "fp32" or "bf16" as asked; "auto" → "bf16" where
    `native_bf16(device)`, else "fp32" (module docstring)."""
    if check_precision(precision) != "auto":
        return str(precision)
    return "bf16" if native_bf16(device) else "fp32"


def autocast(precision: str, device: torch.device | str = "cpu") -> contextlib.AbstractContextManager:
    """The context a training step's forward pass runs in for `precision` on `device` (module docstring; "auto" as
    `resolve_precision` resolves it)."""
    device = torch.device(device)
    if resolve_precision(precision, device) == "fp32":
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    if device.type == "cpu":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
    stack.enter_context(torch.autocast(device.type, dtype=torch.bfloat16))
    return stack

"""The five study variants trained end to end, as `ensure_policies` trains them (§4.2, Alg. 1; issue 14's budget).

`dtlib.train.policy.train_variants` runs act, act_tactile and hsa_only (Stage 1), then dream_only and full (Stage 2
from the Stage-1 runs of act_tactile and hsa_only): three Stage-1 and two Stage-2 runs at the preset's step counts,
start-up, validation and checkpoints included. The token cache of the data must exist (any earlier training on it
builds it): its build is a one-off per dataset and trunk, reported apart when this run had to make it.

Prints each variant's seconds and the total, and records them in ``figures/throughput.csv`` (bench "train_variants").

    .venv/bin/python bench/train_variants.py --data data/cpu_dart/hybrid.txt \\
        --world-model data/cpu_dart/world_model_tactile --out /tmp/variants [--precision bf16] \\
        [--rgb-weights data/cpu_dart/rgb_trunk_fine/resnet18.pt] [--threads 2]
"""

from __future__ import annotations

import argparse
import shutil
import time
from dataclasses import replace
from pathlib import Path

from dtlib.core.config import get_preset
from dtlib.core.throughput import Report
from dtlib.policies.tda import VARIANTS
from dtlib.train.policy import train_variants


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu", help="preset to train (smoke / cpu / paper)")
    ap.add_argument("--data", required=True, help="the hybrid manifest (.txt) or folder of episodes")
    ap.add_argument("--world-model", required=True, help="the tactile world model's run folder (W_φ)")
    ap.add_argument("--out", required=True, help="a folder for the five run folders (emptied first)")
    ap.add_argument("--precision", default=None, choices=("fp32", "bf16", "auto"), help="default: the preset's")
    ap.add_argument("--rgb-weights", default=None, help="ModelConfig.rgb_weights (default: the preset's)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = ap.parse_args()
    preset = get_preset(args.preset)
    if args.precision:
        preset = replace(preset, train=replace(preset.train, precision=args.precision))
    if args.rgb_weights is not None:
        preset = replace(preset, model=replace(preset.model, rgb_weights=args.rgb_weights))
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    seconds: dict[str, float] = {}
    last = [time.perf_counter()]

    def done(variant: str, result: dict) -> None:
        now = time.perf_counter()
        seconds[variant] = now - last[0]
        last[0] = now
        vals = {k: v["best_val"] for k, v in result.items() if k.startswith("stage")}
        print(f"{variant}: {seconds[variant]:.0f} s (best held-out loss {vals})", flush=True)

    t0 = time.perf_counter()
    train_variants(preset, VARIANTS, args.data, args.world_model, out, progress=True, threads=args.threads,
                   on_done=done)
    total = time.perf_counter() - t0
    report = Report("train_variants")
    print(f"{preset.name} preset, precision {preset.train.precision}, {args.threads} threads, "
          f"Stage 1 {preset.train.stage1_steps} steps, Stage 2 {preset.train.stage2_steps} steps")
    for v in VARIANTS:
        report(f"{v}_s", seconds[v], 0)
    report("five_variants_min", total / 60, 1)
    report.save()


if __name__ == "__main__":
    main()

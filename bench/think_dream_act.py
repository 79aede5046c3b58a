"""Control-step latency of Think–Dream–Act vs single-pass ACT on ONE CPU core (issue 6, §3.2).

A control step goes from the raw observation (two RGB renders, two tactile images, proprio, a
cached instruction embedding) to the action chunk: frozen RGB trunks + tactile ViT, the
transformer encoder, then one decoder pass (ACT) or draft → F_η → final (Think–Dream–Act).
Both variants are timed in the same run, interleaved step by step. The headline figures are the
minimum over many steps (timeit's convention: on a machine whose cores are shared with other jobs the
minimum approximates the cost on an uncontended core; the medians, printed too, include the waiting).
Targets (cpu preset): TDA ≤ 1.25× single pass and ≤ 15 ms per step.

    .venv/bin/python bench/think_dream_act.py [--steps 200] [--no-paper]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from dtlib.core.config import get_preset
from dtlib.models import ThinkDreamAct


def observation(preset, b: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    u8 = dict(dtype=torch.uint8, generator=g)
    return {"obs/tpv_rgb": torch.randint(0, 256, (b, H, W, 3), **u8),
            "obs/wrist_rgb": torch.randint(0, 256, (b, H, W, 3), **u8),
            "obs/tactile_rgb": torch.randint(0, 256, (b, 2, h, w, 3), **u8),
            "obs/joint_pos": torch.randn(b, 6, generator=g), "obs/gripper": torch.rand(b, generator=g),
            "lang_emb": torch.randn(b, 384, generator=g)}


def cached(model: ThinkDreamAct, obs: dict) -> dict:
    rgb, tac = model.policy.frozen_features(obs)
    out = {k: obs[k] for k in ("obs/joint_pos", "obs/gripper", "lang_emb")}
    out.update({"tokens/tpv_rgb": rgb[0], "tokens/wrist_rgb": rgb[1], "tokens/tactile_rgb": tac})
    return out


def interleaved(fns: dict, steps: int, warmup: int = 10) -> dict[str, tuple[float, float]]:
    """{name: (min ms, median ms)} of each function, timed in turn at every step."""
    times = {k: [] for k in fns}
    for i in range(warmup + steps):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            if i >= warmup:
                times[k].append((time.perf_counter() - t) * 1000)
    return {k: (min(v), statistics.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200, help="timed control steps per variant")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper preset's step time")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    preset = get_preset("cpu")
    model = ThinkDreamAct(preset.model).eval()
    obs = observation(preset)
    tok = cached(model, obs)
    pol = model.policy
    with torch.inference_mode():
        enc = pol.encode(obs, with_actions=False)
        res = interleaved({
            "single": lambda: model.act(obs, dream=False),
            "tda": lambda: model.act(obs),
            "single_cached": lambda: model.act(tok, dream=False),
            "tda_cached": lambda: model.act(tok),
            "frozen_encoders": lambda: pol.frozen_features(obs),
            "decoder_pass": lambda: pol.decode(enc.memory, pol.null(1)),
            "forecaster": lambda: model.forecaster(enc.z_tau, torch.zeros(1, preset.model.chunk, 7)),
        }, args.steps)
    print(f"cpu preset, one core, batch 1, {args.steps} interleaved steps; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"  tokens in memory: {enc.memory.shape[1]} (+1 dream), width {preset.model.hidden_dim}, "
          f"chunk {preset.model.chunk}")
    print(f"  {'':16s} {'min':>8s} {'median':>8s}")
    for k, (lo, med) in res.items():
        print(f"  {k:16s} {lo:8.2f} {med:8.2f} ms")
    best = {k: v[0] for k, v in res.items()}
    print(f"median_tda_over_single_ratio: {res['tda'][1] / res['single'][1]:.3f}")
    print(f"policy_only_ratio: {best['tda_cached'] / best['single_cached']:.3f}")
    if not args.no_paper:
        paper = get_preset("paper")
        torch.manual_seed(0)
        t0 = time.perf_counter()
        big = ThinkDreamAct(paper.model).eval()
        build_s = time.perf_counter() - t0
        pobs = observation(paper)
        with torch.inference_mode():
            big.act(pobs)
            paper_ms = float("inf")
            for _ in range(2):
                t0 = time.perf_counter()
                big.act(pobs)
                paper_ms = min(paper_ms, (time.perf_counter() - t0) * 1000)
        print(f"paper preset: built in {build_s:.1f} s; TDA control step on one core: {paper_ms:.0f} ms")
        print(f"paper_control_step_ms: {paper_ms:.0f}")
    print(f"single_pass_ms: {best['single']:.2f}")
    print(f"control_step_ms: {best['tda']:.2f}")
    print(f"tda_over_single_ratio: {best['tda'] / best['single']:.3f}")


if __name__ == "__main__":
    main()

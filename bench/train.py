"""Policy-training throughput on the cpu preset: a Stage-1 and a Stage-2 step of `full` (§3.1–3.2, Alg. 1).

A step is what `dtlib.train.policy` runs per batch once the frozen encoders' tokens are cached: the loss terms
of `TDAPolicy.compute_loss` (Stage 1: L_action + β_KL KL + λ_HSA L_HSA; Stage 2: + draft → F_η → final and L_W),
backward, gradient clipping and the AdamW update, in float32 and with the forward pass under bfloat16 autocast
(`TrainConfig.precision = "bf16"`, `dtlib.train.precision`). The batch is synthetic, with the shapes of a cached
`EpisodeDataset` batch (no dataset needed). The forward pass is `compute_loss` alone, under `torch.no_grad`.
Figures are the minimum over the timed steps (timeit's convention on a machine whose cores are shared).

With ``--data MANIFEST`` (a built dataset and its token cache) it also times the batch a step reads: the
`EpisodeDataset` samples with their frames (``images=True``, what the trainer read before) and without them
(``images=False``: the token cache stands in for the frames, what the trainer reads now), each plus
`TokenCache.attach`.

    .venv/bin/python bench/train.py [--steps 10] [--threads 2] [--data data/cpu/hybrid.txt]
"""

from __future__ import annotations

import argparse
import time

import torch

from dtlib.core.config import get_preset
from dtlib.core.host import native_bf16
from dtlib.core.throughput import Report
from dtlib.policies import make_policy
from dtlib.train.policy import make_optimizer
from dtlib.train.precision import autocast, resolve_precision


def cached_batch(policy, preset, b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch of cached-token shapes for `policy` (the keys `TokenCache.attach` gives a dataset batch)."""
    g = torch.Generator().manual_seed(seed)
    cfg, enc = preset.model, policy.model.policy
    H, W = preset.sim.image_hw
    box = torch.tensor([[0.3 * W, 0.3 * H, 0.5 * W, 0.6 * H, 1.0], [0.5 * W, 0.3 * H, 0.7 * W, 0.6 * H, 0.8]])
    n_rgb, c_rgb, n_tac = enc.num_rgb_tokens, enc.rgb_channels, enc.tactile.vit.num_patches
    return {"tokens/tpv_rgb": torch.randn(b, n_rgb, c_rgb, generator=g),
            "tokens/wrist_rgb": torch.randn(b, n_rgb, c_rgb, generator=g),
            "tokens/tactile_rgb": torch.randn(b, 2, n_tac, cfg.tactile_dim, generator=g),
            "tokens/future_tactile_rgb": torch.randn(b, 2, n_tac, cfg.tactile_dim, generator=g),
            "obs/joint_pos": torch.randn(b, 6, generator=g), "obs/gripper": torch.randn(b, generator=g),
            "lang_emb": torch.randn(b, 384, generator=g), "action": torch.randn(b, cfg.chunk, 7, generator=g),
            "action_is_pad": torch.zeros(b, cfg.chunk, dtype=torch.bool),
            "future/is_pad": torch.zeros(b, dtype=torch.bool),
            "obs/box_wrist": box.expand(b, 2, 5).clone(), "obs/box_tpv": box.expand(b, 2, 5).clone(),
            "cvae_noise": torch.randn(b, cfg.latent_dim, generator=g)}


def best_ms(fn, steps: int, warmup: int = 2) -> float:
    times = []
    for i in range(warmup + steps):
        t = time.perf_counter()
        fn()
        if i >= warmup:
            times.append((time.perf_counter() - t) * 1000)
    return min(times)


def batch_ms(manifest: str, policy, batch_size: int, steps: int) -> dict[str, float]:
    """Best ms to assemble one training batch of `manifest` with and without reading the frames."""
    import numpy as np

    from dtlib.data.dataset import EpisodeDataset, resolve_files
    from dtlib.models.token_cache import TokenCache, cache_dir_for
    from dtlib.train.policy import make_batch

    files = sorted(resolve_files(manifest))
    folder = cache_dir_for(files, policy.model.policy, None)
    if not (folder / "manifest.json").is_file():
        raise SystemExit(f"--data {manifest}: no token cache at {folder} (train a policy on it first)")
    cache = TokenCache(folder)
    out = {}
    for images in (True, False):
        ds = EpisodeDataset(files, "cpu", split="train", images=images)
        rng = np.random.default_rng(0)
        out[f"images={images}"] = best_ms(lambda ds=ds, rng=rng: make_batch(
            ds, cache, rng.choice(len(ds), batch_size, replace=False), policy.model_cfg.dream_horizon), steps)
        ds.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="timed steps per measurement")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--data", default="", help="manifest of a built dataset with a token cache: time its batches")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    preset = get_preset("cpu")
    b = preset.train.batch_size
    policy = make_policy("full", "cpu")
    batch = cached_batch(policy, preset, b)
    trainable = sum(p.numel() for p in policy.model.parameters() if p.requires_grad)
    print(f"cpu preset, {args.threads} threads, batch {b}, best of {args.steps} steps; "
          f"{trainable / 1e6:.2f} M trainable parameters (Stage 1); native bfloat16 on this CPU: {native_bf16()}, "
          f"so the preset's precision {preset.train.precision!r} trains in {resolve_precision(preset.train.precision)}")
    out, mixed = {}, {}
    for stage in (1, 2):
        policy.set_stage(stage)
        policy.model.train()
        opt = make_optimizer(policy, preset.train)
        params = [p for g in opt.param_groups for p in g["params"]]

        def train_step(opt=opt, params=params, precision="fp32"):
            with autocast(precision):  # TrainConfig.precision
                loss = policy.compute_loss(batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0, foreach=True)
            opt.step()

        def forward():
            with torch.no_grad():
                policy.compute_loss(batch)

        step_ms, fwd_ms = best_ms(train_step, args.steps), best_ms(forward, args.steps)
        out[stage] = (step_ms, fwd_ms)
        mixed[stage] = best_ms(lambda step=train_step: step(precision="bf16"), args.steps)
        print(f"  stage {stage}: train step {step_ms:7.1f} ms, forward {fwd_ms:7.1f} ms; "
              f"bf16 autocast step {mixed[stage]:7.1f} ms")
    report = Report("train")
    for stage, (step_ms, fwd_ms) in out.items():
        report(f"stage{stage}_samples_per_s", b / step_ms * 1000, 1)
        report(f"stage{stage}_step_ms", step_ms, 1)
        report(f"stage{stage}_train_over_forward_ratio", step_ms / fwd_ms, 2)
        report(f"stage{stage}_bf16_step_ms", mixed[stage], 1)
        report(f"stage{stage}_fp32_over_bf16_step_ratio", step_ms / mixed[stage], 2)
    if args.data:
        ms = batch_ms(args.data, policy, b, args.steps)
        for k, v in ms.items():
            report(f"batch_ms[{k}]", v, 1)
        report("batch_with_over_without_images_ratio", ms["images=True"] / ms["images=False"], 1)
    report.save()


if __name__ == "__main__":
    main()

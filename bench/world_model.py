"""World-model pretraining throughput (§3.1.3, App. D): clips/s of a training step on the cpu preset.

Times `--steps` optimisation steps per modality on synthetic moving-blob streams of the preset's sizes
(the cost does not depend on the pixels), after 2 warm-up steps, and extrapolates the preset's
pretraining wall time (tactile + RGB). If a finished pretraining run exists under
data/<preset>/world_model_<modality>/, its recorded wall time is printed too. The frozen-token
latent forecaster (`dtlib.train.latent_forecast`) is timed the same way on random tokens of the encoder's
grid and width.

    .venv/bin/python bench/world_model.py [--preset cpu] [--steps 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import data_root
from dtlib.data.clips import ClipSampler, streams_from_arrays, synthetic_episode
from dtlib.models.world_model import CHECKPOINT, build, encoder_kwargs, load_checkpoint
from dtlib.train.world_model import modality_recipe, pretrain


def clips_per_second(preset, modality: str, steps: int) -> float:
    wm = modality_recipe(preset.world_model, modality)
    eps = [synthetic_episode(4 * wm.clip_len * wm.clip_stride, preset.sim.tactile_hw, preset.sim.image_hw, i)
           for i in range(4)]
    kw = encoder_kwargs(preset.model, wm, modality)
    frames = streams_from_arrays(eps, modality, kw["image_hw"], wm.clip_stride).frames
    # wm is this modality's resolved recipe: clearing the RGB overrides keeps its batch size
    p = replace(preset, world_model=replace(wm, steps=steps + 2, rgb_steps=0, rgb_batch_size=0, snapshots=2,
                                            log_every=10**6))
    with tempfile.TemporaryDirectory() as d:
        hist = pretrain(build(p, modality), ClipSampler(frames, wm.clip_len, 0), p, Path(d), progress=False,
                        checkpoint_every=10**6)
    elapsed = hist[-1]["wall_s"] - hist[1]["wall_s"]  # steps 3 .. steps+2 (the final save included)
    return steps * wm.batch_size / elapsed


def forecaster_clips_per_second(preset, modality: str, steps: int) -> float:
    from dtlib.train import latent_forecast as lf

    wm, cfg = preset.world_model, preset.latent_forecast
    model = build(preset, modality)
    tokens = [torch.randn(4 * wm.clip_len, model.student.num_patches, model.dim) for _ in range(4)]
    lf.fit(tokens, model.grid_hw, wm, replace(cfg, steps=2), progress=False)  # warm-up
    t0 = time.perf_counter()
    lf.fit(tokens, model.grid_hw, wm, replace(cfg, steps=steps), progress=False)
    return steps * cfg.batch_size / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(args.preset)
    total = 0.0
    rates = {}
    for modality in ("tactile", "rgb"):
        wm = modality_recipe(preset.world_model, modality)
        rates[modality] = clips_per_second(preset, modality, args.steps)
        est = wm.steps * wm.batch_size / rates[modality]
        total += est
        print(f"{modality}: {rates[modality]:.2f} clips/s ({wm.batch_size} clips of {wm.clip_len} frames a step, "
              f"{args.threads} threads) -> {wm.steps} steps ≈ {est:.0f} s")
    for modality in ("tactile", "rgb"):
        ck = data_root() / args.preset / f"world_model_{modality}" / CHECKPOINT
        if ck.is_file():
            h = load_checkpoint(ck)["history"]
            print(f"recorded {modality} pretraining: {len(h)} steps in {h[-1]['wall_s']:.0f} s")
    fc = {m: forecaster_clips_per_second(preset, m, args.steps) for m in ("tactile", "rgb")}
    cfg = preset.latent_forecast
    fc_total = sum(cfg.steps * cfg.batch_size / r for r in fc.values())
    print(f"latent forecaster: tactile {fc['tactile']:.1f} / rgb {fc['rgb']:.1f} clips/s "
          f"({cfg.batch_size} clips a step) -> {cfg.steps} steps each ≈ {fc_total:.0f} s")
    print(f"tactile_clips_per_s: {rates['tactile']:.2f}")
    print(f"rgb_clips_per_s: {rates['rgb']:.2f}")
    print(f"pretraining_wall_s_estimate: {total:.0f}")


if __name__ == "__main__":
    main()

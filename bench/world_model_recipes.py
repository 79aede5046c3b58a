"""World-model recipe study (§3.1.3, App. D): what each pretraining choice does to the probes and forecasts.

Each recipe overrides fields of the cpu preset's `WorldModelConfig`, pretrains the tactile (or RGB) world
model on the episode split of an existing cpu run (`data/cpu/world_model_<modality>/split.json`, written
by notebook 05 or `python -m dtlib pretrain-world-model`), then prints the held-out linear-probe R² of
the pretrained teacher and of the same network at initialisation, and the forecast errors against the
"nothing changes" baseline. A recipe of 1200 steps of 8 clips takes about 5 minutes on one core of this
machine; the current cpu recipe (4800 tactile steps of 4 clips) about 11 (plus 3–4 for loading the
streams).

    .venv/bin/python bench/world_model_recipes.py --list
    .venv/bin/python bench/world_model_recipes.py --recipe v1 [--modality tactile] [--threads 1]

`figures/05_recipe_study.csv` holds one row per recipe from such runs on this machine (two recipes at a
time, one thread each; tactile; probe R² pretrained / random, forecast ratio = predicted ÷ copy error; the
`split` column says which split). Most rows were measured on the earlier split (64 MuJoCo episodes,
probes on all held-out frames); the script now uses the current one (200 episodes of both engines,
ridge probes on the MuJoCo episodes, with the episode-bootstrap interval of the gain), and rows of the
two splits are not comparable.

Last lines `name: value`: per probe target `r2_<target>_pretrained` / `_random`, and `forecast_ratio_N<k>`
(predicted ÷ copy error; below 1 the forecast beats copying).
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import data_dir
from dtlib.eval.world_model import eval_clips, forecast_curve, probe_gains, probe_table
from dtlib.models.world_model import CHECKPOINT, model_from_checkpoint
from dtlib.train.world_model import engine_streams, pretrain_streams, split_streams

SLOW_EMA = dict(ema_start=0.996, ema_end=1.0)  # the EMA of every recipe measured before cpu_fast_ema
# the cpu recipe until this study (raw frames, identity skip from the student's last context token)
V1 = dict(predictor_dim=64, predictor_depth=2, lr=3e-4, predictor_residual=True, mask_tokens="learned",
          input_reference="none", **SLOW_EMA)
DIFF = dict(input_reference="no_contact", predictor_residual=False, lr=1e-3)  # difference input, no skip
# the tactile steps and batch of every recipe measured before cpu_steps_4800_batch4 was adopted
STEPS_1200 = dict(steps=1200, batch_size=8)
_EARLIER: dict[str, dict] = {
    "v1": V1,
    "v1_norm_targets_lr1e-3": {**V1, "lr": 1e-3, "norm_targets": True},
    "v1_spatial_mask": {**V1, "norm_targets": True, "spatial_mask": True, "spatial_mask_scale": 0.5},
    "v1_no_skip_lr1e-3": {**V1, "predictor_residual": False, "lr": 1e-3},
    "v1_no_skip_spatial": {**V1, "predictor_residual": False, "norm_targets": True, "spatial_mask": True,
                           "spatial_mask_scale": 0.5, "lr": 1e-3},
    "v1_fast_ema": {**V1, "ema_start": 0.99, "ema_end": 0.999, "lr": 1e-3, "norm_targets": True},
    "v1_l1_batch16": {**V1, "ema_start": 0.99, "ema_end": 0.999, "lr": 1e-3, "norm_targets": True, "loss": "l1",
                      "batch_size": 16, "steps": 800},
    "diff_skip": {**V1, "input_reference": "no_contact", "lr": 1e-3},
    "diff_teacher_skip_norm": {**V1, "input_reference": "no_contact", "residual_source": "teacher",
                               "norm_targets": True, "lr": 1e-3},
    "diff_no_skip": {**V1, **DIFF},
    "diff_no_skip_last_context": {**V1, **DIFF, "mask_tokens": "last_context"},
    "diff_no_skip_wide": {**V1, **DIFF, "predictor_dim": 128, "predictor_depth": 3},
    "cpu_1200": {},  # diff_no_skip_wide + last-context mask tokens + cpu_fast_ema, 1200 steps of 8 clips
    "cpu_sg_skip": {**SLOW_EMA, "predictor_residual": True, "residual_source": "student_sg"},
    "cpu_sg_skip_norm_targets": {**SLOW_EMA, "predictor_residual": True, "residual_source": "student_sg",
                                 "norm_targets": True},
    "cpu_ema_end_0.999": {**SLOW_EMA, "ema_end": 0.999},
    "cpu_spatial_mask": {**SLOW_EMA, "spatial_mask": True},
    "cpu_norm_targets": {**SLOW_EMA, "norm_targets": True},
    "cpu_fast_ema": {"ema_start": 0.99, "ema_end": 0.999},  # adopted: the cpu preset's EMA
    "cpu_ema_0.996_1.0": SLOW_EMA,  # the cpu preset before cpu_fast_ema
    "cpu_steps_2400": {"steps": 2400},  # twice the pretraining compute
    "cpu_steps_4800": {"steps": 4800},  # four times
    "cpu_fast_ema_spatial_mask": {"spatial_mask": True},
}
RECIPES: dict[str, dict] = {
    **{name: {**STEPS_1200, **over} for name, over in _EARLIER.items()},
    "cpu": {},  # the current cpu preset: cpu_1200 with 4800 tactile steps of 4 clips (cpu_steps_4800_batch4)
    "cpu_steps_4800_batch4": {"steps": 4800, "batch_size": 4},  # adopted: twice the steps, the compute of 2400
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", choices=sorted(RECIPES), default="cpu")
    ap.add_argument("--modality", choices=["tactile", "rgb"], default="tactile")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--list", action="store_true", help="print the recipes and exit")
    args = ap.parse_args()
    if args.list:
        for name, over in RECIPES.items():
            print(f"{name}: {over}")
        return
    torch.set_num_threads(args.threads)
    preset = get_preset("cpu")
    preset = replace(preset, world_model=replace(preset.world_model, **RECIPES[args.recipe]))
    run = data_dir("cpu") / f"world_model_{args.modality}"
    if not (run / "split.json").is_file():
        raise SystemExit(f"{run}/split.json is missing: run notebook 05 (cpu) or pretrain-world-model first")
    train, held = split_streams(preset, run, args.modality)
    with tempfile.TemporaryDirectory() as tmp:
        summary = pretrain_streams(preset, train, Path(tmp), args.modality, progress=True)
        enc = {"pretrained": model_from_checkpoint(Path(tmp) / CHECKPOINT),
               "random": model_from_checkpoint(Path(tmp) / "snapshot_000000.pt")}
        table = probe_table(enc, *engine_streams((train, held), run, "mujoco"), max_frames=3000,
                            reference="random")  # probes on MuJoCo episodes, as notebook 05
        curve = forecast_curve(enc["pretrained"], eval_clips(held, preset.world_model.clip_len, 256),
                               range(1, preset.world_model.horizon_max + 1))
    r2 = table[table.metric == "r2"].pivot_table(index="target", columns="encoder", values="value")
    print(f"recipe {args.recipe}: {RECIPES[args.recipe]}; pretraining {summary['wall_s']:.0f} s")
    print(probe_gains(table).round(3).to_string())
    print(curve[["horizon", "pred_error", "copy_error", "pred_better_fraction"]].round(4).to_string())
    for target, row in r2.iterrows():
        print(f"r2_{target}_pretrained: {row['pretrained']:.4f}")
        print(f"r2_{target}_random: {row['random']:.4f}")
    for _, row in curve.iterrows():
        print(f"forecast_ratio_N{int(row.horizon)}: {row.pred_error / row.copy_error:.4f}")


if __name__ == "__main__":
    main()

"""Pretraining the world model W_φ (§3.1.3, App. D): the loop, its schedules, checkpoints and the CLI.

The model itself (student, EMA teacher, predictor, masks) is `dtlib.models.world_model`.

* Teacher: θ̄ ← m θ̄ + (1 − m) θ with m rising linearly from `ema_start` to `ema_end` (App. D.1).
* Per-modality steps (ours): the RGB world model takes `rgb_steps` / `rgb_batch_size` where set
  (`modality_recipe`); the cpu preset pretrains touch for 4800 steps of 4 clips and RGB for 1200 of 8.
* Collapse watch (vjepa2#56, #74): every `log_every` steps the teacher targets' mean per-dimension std
  and effective rank (Roy & Vetterli 2007) are logged; below `collapse_std` / `collapse_rank` after
  `collapse_after` steps the run stops with `CollapseError`.
* Checkpoints (atomic) hold model, optimizer, EMA teacher, sampler RNG and torch RNG state; resuming
  reproduces the uninterrupted run's losses exactly, and a checkpoint of another recipe is refused
  (`check_resumable`). `split.json` stores episode paths relative to the run folder.

CLI: `python -m dtlib pretrain-world-model --preset P --data DIR --out DIR [--modality tactile|rgb]`; it then
fits the frozen-token forecaster of `dtlib.train.latent_forecast` (`--skip-forecaster` to leave it out).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from dtlib.core.config import Preset, WorldModelConfig
from dtlib.core.io import save_atomic
from dtlib.data.clips import MODALITIES, ClipSampler, Streams, clips_to_float
from dtlib.models.masks import sample_mask
from dtlib.models.world_model import (
    CHECKPOINT,
    ENCODER,
    RGB_OVERRIDES,
    CollapseError,
    WorldModel,
    build,
    embedding_stats,
    encoder_kwargs,
    load_checkpoint,
    model_from_state,
)
from dtlib.train.checkpoint import as_stored, changed_fields
from dtlib.train.schedules import adamw, warmup_cosine


def check_collapse(stats: dict[str, float], step: int, wm: WorldModelConfig) -> None:
    """Raise `CollapseError` with a clear message when the teacher's embeddings have collapsed."""
    if step < wm.collapse_after:
        return
    if stats["std"] < wm.collapse_std or stats["eff_rank"] < wm.collapse_rank:
        raise CollapseError(
            f"representation collapse at step {step}: teacher per-dimension std {stats['std']:.2e} "
            f"(threshold collapse_std={wm.collapse_std}), effective rank {stats['eff_rank']:.2f} "
            f"(threshold collapse_rank={wm.collapse_rank}). Try a lower lr, ema_start closer to 1, "
            f"norm_targets=True or spatial_mask=True (vjepa2#56, #74).")



def ema_momentum(step: int, wm: WorldModelConfig) -> float:
    """Linear from ema_start (step 0) to ema_end (last step)."""
    frac = min(step / max(wm.steps - 1, 1), 1.0)
    return wm.ema_start + (wm.ema_end - wm.ema_start) * frac



def learning_rate(step: int, wm: WorldModelConfig) -> float:
    """Pretraining's schedule: `warmup_cosine` over `warmup_steps` and `steps`."""
    return warmup_cosine(step, wm.lr, wm.warmup_steps, wm.steps)



def make_optimizer(model: WorldModel, wm: WorldModelConfig) -> torch.optim.Optimizer:
    return adamw([*model.student.parameters(), *model.predictor.parameters()], wm.lr, wm.weight_decay)



def _meta(model: WorldModel, preset: Preset) -> dict:
    return {"modality": model.modality, "encoder_kwargs": model.encoder_kwargs, "preset": preset.name,
            "world_model": asdict(preset.world_model)}



def _run_steps(fields: dict, modality: str) -> dict:
    """The steps and batch size a `modality` run takes from WorldModelConfig `fields`: RGB takes
    `rgb_steps` / `rgb_batch_size` where they are set (non-zero)."""
    if modality != "rgb":
        return {"steps": fields["steps"], "batch_size": fields["batch_size"]}
    return {"steps": fields["rgb_steps"] or fields["steps"],
            "batch_size": fields["rgb_batch_size"] or fields["batch_size"]}



def modality_recipe(wm: WorldModelConfig, modality: str) -> WorldModelConfig:
    """`wm` as the `modality`'s run uses it (`_run_steps`)."""
    return replace(wm, **_run_steps(asdict(wm), modality))



def _run_recipe(stored: dict, modality: str) -> dict:
    """A stored `WorldModelConfig` dict as the `modality`'s run used it (`_run_steps`), without the RGB
    override fields; a checkpoint from before those fields existed had none (RGB used the shared ones)."""
    d = {"rgb_steps": 0, "rgb_batch_size": 0, **stored}
    d.update(_run_steps(d, modality))
    return {k: v for k, v in d.items() if k not in RGB_OVERRIDES}



def check_resumable(ck: dict, preset: Preset, modality: str, path: Path) -> None:
    """Raise ValueError when checkpoint `ck` (at `path`) was trained with another recipe than `preset`'s.

    The recipes compared are the ones the run of that modality uses (`modality_recipe`). Only the step
    count may differ (extending a finished run is allowed); anything else would silently mix recipes.
    """
    saved = {**_run_recipe(as_stored(ck["meta"]["world_model"]), ck["meta"]["modality"]),
             "modality": ck["meta"]["modality"]}
    now = {**_run_recipe(as_stored(asdict(preset.world_model)), modality), "modality": modality}
    fields = changed_fields(saved, now, ignore=("steps",))
    if fields:
        raise ValueError(f"checkpoint {path} was trained with another world-model recipe ({fields}); "
                         f"delete that folder or pass --fresh to start over")



def export_encoder(model: WorldModel, path: Path) -> Path:
    """Write the teacher ViT's state dict (what `dtlib.models` loads as `tactile_weights`) atomically."""
    save_atomic(model.teacher.state_dict(), Path(path))
    return Path(path)



def snapshot_steps(wm: WorldModelConfig) -> list[int]:
    """Steps (0 = initialisation … steps) at which snapshots for the heatmaps are written."""
    return sorted({int(round(v)) for v in np.linspace(0, wm.steps, max(wm.snapshots, 2))})



def pretrain(model: WorldModel, sampler: ClipSampler, preset: Preset, out: Path,
             stop_at: int | None = None, resume: bool = True, progress: bool = True,
             checkpoint_every: int | None = None, extra_meta: dict | None = None) -> list[dict]:
    """Train `model` for `preset.world_model.steps` steps (or until `stop_at`); return the log history.

    Writes `out/checkpoint.pt` (every `checkpoint_every` steps and at the end),
    `out/snapshot_SSSSSS.pt` at `snapshot_steps` and, when done, `out/encoder.pt` (the teacher ViT's
    state dict: `ModelConfig.tactile_weights` of Stage 2). With `resume`, continues from `out/checkpoint.pt`.
    """
    from tqdm.auto import tqdm

    wm = modality_recipe(preset.world_model, model.modality)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    opt = make_optimizer(model, wm)
    history: list[dict] = []
    step = 0
    ck_path = out / CHECKPOINT
    if resume and ck_path.is_file():
        ck = load_checkpoint(ck_path)
        check_resumable(ck, preset, model.modality, ck_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sampler.load_state_dict(ck["sampler"])
        torch.set_rng_state(ck["torch_rng"])
        step, history = ck["step"], ck["history"]
    end = wm.steps if stop_at is None else min(stop_at, wm.steps)
    every = checkpoint_every or max(wm.steps // 10, 1)
    snaps = snapshot_steps(wm)
    meta = {**_meta(model, preset), **(extra_meta or {})}

    def save(kind: str) -> None:
        state = {"model": model.state_dict(), "step": step, "meta": meta, "history": history}
        if kind == "snapshot":
            save_atomic(state, out / f"snapshot_{step:06d}.pt")
        else:
            save_atomic({**state, "optimizer": opt.state_dict(), "sampler": sampler.state_dict(),
                         "torch_rng": torch.get_rng_state()}, ck_path)

    if step == 0 and 0 in snaps:
        save("snapshot")
    model.train()
    wall0 = history[-1]["wall_s"] if history else 0.0  # cumulative over resumed runs
    bar = tqdm(total=end, initial=step, desc=f"JEPA {model.modality}", disable=not progress)
    t0 = time.perf_counter()
    while step < end:
        clips = clips_to_float(sampler.sample(wm.batch_size))
        mask = sample_mask(wm.clip_len, model.grid_hw, wm.horizon_max, sampler.generator,
                           wm.spatial_mask, wm.spatial_mask_scale)
        for g in opt.param_groups:
            g["lr"] = learning_rate(step, wm)
        loss, z = model.loss(clips, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if wm.grad_clip > 0:
            params = [p for g in opt.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, wm.grad_clip, foreach=True)
        opt.step()
        model.update_teacher(ema_momentum(step, wm))
        step += 1
        entry = {"step": step, "loss": float(loss.detach()), "horizon": mask.horizon,
                 "wall_s": wall0 + time.perf_counter() - t0}
        if step % wm.log_every == 0 or step == end:
            entry.update(embedding_stats(z))
        history.append(entry)
        bar.update(1)
        bar.set_postfix(loss=f"{entry['loss']:.4f}")
        if step in snaps:
            save("snapshot")
        if step % every == 0 or step == end:
            save("checkpoint")
        if "std" in entry:
            try:
                check_collapse(entry, step, wm)
            except CollapseError:
                save("checkpoint")
                bar.close()
                raise
    bar.close()
    if step == wm.steps:
        export_encoder(model, out / ENCODER)
    return history



def pretrain_from_dataset(preset: Preset, data: Path, out: Path, modality: str = "tactile",
                          progress: bool = True, stop_at: int | None = None) -> dict:
    """Load streams of `modality` from the episode files of `data`, pretrain, return a summary.

    `data` is a folder of episodes or a manifest ``.txt`` (e.g. the hybrid dataset's ``hybrid.txt``,
    MuJoCo + PyBullet at the paper's 80 : 20; `dtlib.data.clips.episode_files`). The episode split
    (train / held-out for probes and forecasting) is seeded and stored in `out/split.json`; a checkpoint
    in `out` trained on another split is refused. The summary holds `history`, `wall_s`, `clips_per_s`,
    `checkpoint`, `model`, `split` and, when it trained, the `train_streams` it loaded.
    """
    from dtlib.data.clips import episode_files, load_streams, pick_episodes, split_episodes

    wm = modality_recipe(preset.world_model, modality)
    files = pick_episodes(episode_files(data), wm.train_episodes)
    train, held = split_episodes(len(files), wm.holdout_fraction, wm.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # paths relative to `out`, so that moving the data root (with its world-model folders) keeps it valid
    split = {"files": [os.path.relpath(Path(f).resolve(), out.resolve()) for f in files], "train": train,
             "holdout": held}
    ck = out / CHECKPOINT
    state = load_checkpoint(ck) if ck.is_file() else None
    if state is not None:  # refuse another recipe, or other episodes, before reading the data
        check_resumable(state, preset, modality, ck)
        old = out / "split.json"
        if old.is_file() and json.loads(old.read_text()) != split:
            raise ValueError(f"checkpoint {ck} was trained on another episode split ({old}) than {data} gives now; "
                             f"delete that folder or pass --fresh to start over")
    (out / "split.json").write_text(json.dumps(split, indent=1))
    if state is not None and state["step"] >= wm.steps:  # finished: no need to read the data
        model = model_from_state(state)
        if not (out / ENCODER).is_file():
            export_encoder(model, out / ENCODER)
        history = state["history"]
        return {"history": history, "wall_s": 0.0, "steps_run": 0, "train_wall_s": history[-1]["wall_s"],
                "clips_per_s": float("nan"), "checkpoint": str(ck), "model": model, "split": split}
    kw = encoder_kwargs(preset.model, wm, modality)
    streams = load_streams([files[i] for i in train], modality, kw["image_hw"], wm.clip_stride)
    summary = pretrain_streams(preset, streams, out, modality, progress=progress, stop_at=stop_at)
    summary["split"], summary["train_streams"] = split, streams
    return summary



def _read_split(out: Path) -> tuple[Path, dict, list[Path]]:
    path = Path(out) / "split.json"
    if not path.is_file():
        raise ValueError(f"{path} does not exist: run pretrain_from_dataset for {out} first")
    split = json.loads(path.read_text())
    return path, split, [Path(out) / f for f in split["files"]]  # relative to `out` (absolute stay absolute)



def _engine_positions(out: Path, engine: str) -> dict[str, list[int]]:
    """Per side of the split ("train", "holdout"), the positions of its episodes whose `engine` attribute
    is `engine`; ValueError when a side has none."""
    from dtlib.data.episode import open_episode

    path, split, files = _read_split(out)

    def of_engine(i: int) -> bool:
        with open_episode(files[i]) as ep:
            return ep.attrs.get("engine") == engine

    pos = {k: [j for j, i in enumerate(split[k]) if of_engine(i)] for k in ("train", "holdout")}
    if not pos["train"] or not pos["holdout"]:
        raise ValueError(f"engine={engine!r}: {path} holds no {engine} episodes on both sides of the split")
    return pos



def split_streams(preset: Preset, out: Path, modality: str, engine: str | None = None) -> tuple[Streams, Streams]:
    """(train, held-out) streams of the episode split stored in `out/split.json` by a pretraining run;
    with `engine` ("mujoco" / "pybullet"), only that engine's episodes (their `engine` attribute)."""
    from dtlib.data.clips import load_streams

    _, split, files = _read_split(out)
    if engine is not None:
        pos = _engine_positions(out, engine)
        split = {k: [split[k][j] for j in pos[k]] for k in ("train", "holdout")}
    kw = encoder_kwargs(preset.model, preset.world_model, modality)
    load = lambda ids: load_streams([files[i] for i in ids], modality, kw["image_hw"],  # noqa: E731
                                    preset.world_model.clip_stride)
    return load(split["train"]), load(split["holdout"])



def engine_streams(streams: tuple[Streams, Streams], out: Path, engine: str) -> tuple[Streams, Streams]:
    """The `engine` episodes of already loaded `split_streams(preset, out, modality)` (no second read):
    the same streams `split_streams(..., engine=engine)` loads."""
    pos = _engine_positions(out, engine)
    return streams[0].select(pos["train"]), streams[1].select(pos["holdout"])



def pretrain_streams(preset: Preset, streams: Streams, out: Path, modality: str = "tactile",
                     progress: bool = True, stop_at: int | None = None) -> dict:
    """Pretrain on already loaded streams (see `pretrain_from_dataset`)."""
    wm = modality_recipe(preset.world_model, modality)
    model = build(preset, modality)
    if model.input_reference != "none":  # standardise the difference input on (a subset of) the training frames
        every = max(1, streams.num_frames // 2000)
        model.standardise_inputs(np.concatenate([f[::every] for f in streams.frames]))
    sampler = ClipSampler(streams.frames, wm.clip_len, wm.seed)
    ck = Path(out) / CHECKPOINT
    start = load_checkpoint(ck)["step"] if ck.is_file() else 0
    t0 = time.perf_counter()
    history = pretrain(model, sampler, preset, out, stop_at=stop_at, progress=progress)
    wall = time.perf_counter() - t0
    done = len(history) - start
    return {"history": history, "wall_s": wall, "steps_run": done,
            "train_wall_s": history[-1]["wall_s"] if history else 0.0,
            "clips_per_s": done * wm.batch_size / wall if done else float("nan"),
            "checkpoint": str(ck), "model": model.eval()}



def _cmd_pretrain(args: argparse.Namespace) -> int:
    from dtlib.core.config import get_preset
    from dtlib.core.paths import data_dir

    preset = get_preset(args.preset)
    if args.steps is not None:
        preset = replace(preset, world_model=replace(preset.world_model, steps=args.steps, rgb_steps=args.steps))
    data = Path(args.data) if args.data else data_dir(args.preset)
    out = Path(args.out) if args.out else data_dir(args.preset) / f"world_model_{args.modality}"
    if args.fresh and (out / CHECKPOINT).is_file():
        (out / CHECKPOINT).unlink()
    try:
        summary = pretrain_from_dataset(preset, data, out, args.modality, progress=True)
    except CollapseError as err:
        print(f"stopped: {err}")
        return 2
    h = summary["history"]
    print(f"final loss: {h[-1]['loss']:.5f}" if h else "nothing to do")
    print(f"checkpoint: {summary['checkpoint']}")
    print(f"wall_s: {summary['wall_s']:.1f}")
    if h and not args.skip_forecaster:  # the frozen-token forecaster of notebook 05 (`dtlib.train.latent_forecast`)
        from dtlib.train.latent_forecast import FORECASTER, fit_latent_forecaster

        train = summary.get("train_streams")  # the streams pretraining read; a finished run reads them now
        if train is None:
            train = split_streams(preset, out, args.modality)[0]
        fit_latent_forecaster(summary["model"], train, preset, out)
        print(f"latent forecaster: {out / FORECASTER}")
    return 0



def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain-world-model", help="V-JEPA-style pretraining of the tactile / RGB world model")
    p.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"])
    p.add_argument("--data", default=None,
                   help="episode folder or manifest .txt (default data/<preset>/: every episode, both engines)")
    p.add_argument("--out", default=None, help="output folder (default data/<preset>/world_model_<modality>)")
    p.add_argument("--modality", default="tactile", choices=list(MODALITIES))
    p.add_argument("--steps", type=int, default=None, help="override the preset's step count (either modality)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out")
    p.add_argument("--skip-forecaster", action="store_true",
                   help="do not fit the frozen-token latent forecaster (dtlib.train.latent_forecast) afterwards")
    p.set_defaults(func=_cmd_pretrain)

"""The world model W_φ: V-JEPA-style masked latent forecasting on tactile (or RGB) clips (§3.1.3, App. D).

```
 clip (B, T, 3, H, W) ──► teacher ViT (EMA of student, no grad) ──► z_teacher (B, T·n, D) ──┐ targets at M
        │                                                                                     │
        └─ mask: last N frames hidden (N ~ U{1..N_max}), optional spatial block tube          ▼
           context frames ──► student ViT ──► (B, |C|, D) ──► predictor (narrow, width d_p):  L = mean_{t∈M}
                                                 linear D→d_p, + mask tokens at M, + 3-D      ‖z_teacher(t) − ẑ(t)‖²
                                                 sin-cos (time, row, col), blocks, d_p→D ──► ẑ (B, |M|, D)
```

* Teacher / student: the same `dtlib.vit.ViT`. With `encoder_scope="frame"` (default) each frame's
  patches attend only among themselves, so the encoder is exactly the per-image map
  z_τ = W_φ(I_τ) of Eq. (latent_encoder) that Stage 2 loads frozen; the temporal structure lives in the
  predictor, whose tokens are spatio-temporal (patch + frame position). `encoder_scope="clip"` lets the
  encoder attend across frames too (with a temporal sin-cos embedding), as V-JEPA does.
* Teacher: θ̄ ← m θ̄ + (1 − m) θ with m rising linearly from `ema_start` to `ema_end` (App. D.1).
* Difference input (`input_reference="no_contact"`, tactile only; our choice, cpu and smoke presets):
  student and teacher see the frame minus the simulated sensor's no-contact frame (`no_contact_frame`),
  standardised per channel on the training frames (`standardise_inputs`), i.e. the GelSight difference
  image. Reference and gain are ViT buffers, saved in `encoder.pt`. On raw frames the static gel and
  markers carry 99.5 % of the token variance and the loss barely touches contact.
* `mask_tokens="last_context"` (ours): each target's mask token also carries the student's token of the
  same patch in the last context frame, so the predictor can express "nothing changes" easily.
* `predictor_residual` (ours, off by default since the recipe study of notebook 05): the prediction
  is that last-context token plus the predictor's output. With `residual_source="student"` this pulls
  z(t) towards z(t+N) (a slow-feature objective that kept the encoder at its initialisation, CKA
  0.996); `"student_sg"` stops that gradient, `"teacher"` adds z̄(t) instead.
* Per-modality steps (ours): the RGB world model takes `rgb_steps` / `rgb_batch_size` where set
  (`modality_recipe`); the cpu preset pretrains touch for 4800 steps of 4 clips and RGB for 1200 of 8.
* Loss (App. D.2): squared L2 over masked indices only (averaged over them); V-JEPA's L1 and
  layer-normed targets are options (`loss`, `norm_targets`).
* Collapse watch (vjepa2#56, #74): every `log_every` steps the teacher targets' mean per-dimension std
  and effective rank (Roy & Vetterli 2007) are logged; below `collapse_std` / `collapse_rank` after
  `collapse_after` steps the run stops with `CollapseError`.
* Checkpoints (atomic) hold model, optimizer, EMA teacher, sampler RNG and torch RNG state; resuming
  reproduces the uninterrupted run's losses exactly, and a checkpoint of another recipe is refused
  (`check_resumable`). `split.json` stores episode paths relative to the run folder.

CLI: `python -m dtlib pretrain-world-model --preset P --data DIR --out DIR [--modality tactile|rgb]`; it then
fits the frozen-token forecaster of `dtlib.latent_forecast` (`--skip-forecaster` to leave it out).
Frozen-encoder contract: `WorldModel.encode(tactile_images) -> patch tokens (B, n, D)` and
`load_encoder(checkpoint)`; a finished run also writes `encoder.pt`, the teacher ViT's state dict, which
`dtlib.models` loads through `ModelConfig.tactile_weights` (same tokens as `encode` in "frame" scope).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dtlib.config import ModelConfig, Preset, WorldModelConfig
from dtlib.jepa_data import MODALITIES, ClipSampler, Streams, clips_to_float
from dtlib.jepa_masks import ClipMask, sample_mask
from dtlib.vit import Block, ViT, sincos_1d, sincos_2d, to_input

ENCODER_SCOPES = ("frame", "clip")
RESIDUAL_SOURCES = ("student", "student_sg", "teacher")
MASK_TOKENS = ("learned", "last_context")
INPUT_REFERENCES = ("none", "no_contact")
RGB_OVERRIDES = ("rgb_steps", "rgb_batch_size")  # WorldModelConfig fields that only the RGB run reads
LOSSES = ("l2", "l1")
CHECKPOINT = "checkpoint.pt"
ENCODER = "encoder.pt"  # the frozen W_φ: teacher ViT state dict, loadable by `dtlib.vit.ViT.load_state_dict`


class CollapseError(RuntimeError):
    """The teacher's embeddings collapsed (constant or low-rank); training stopped."""


def sincos_3d(dim: int, clip_len: int, grid_hw: tuple[int, int]) -> torch.Tensor:
    """(T·gh·gw, dim) fixed embedding: a quarter of the channels for time, the rest for (row, col)."""
    dim_t = 4 * (dim // 16) if dim >= 16 else 2
    if (dim - dim_t) % 4 or dim_t % 2:
        raise ValueError(f"predictor_dim must be a multiple of 4 (≥ 16 preferred), got {dim}")
    n = grid_hw[0] * grid_hw[1]
    temporal = sincos_1d(dim_t, torch.arange(clip_len)).repeat_interleave(n, dim=0)
    spatial = sincos_2d(dim - dim_t, grid_hw).repeat(clip_len, 1)
    return torch.cat([temporal, spatial], dim=1)


class Predictor(nn.Module):
    """Narrow transformer: context tokens + mask tokens (with positions) → teacher-space predictions."""

    def __init__(self, dim: int, pred_dim: int, depth: int, heads: int, clip_len: int,
                 grid_hw: tuple[int, int]):
        super().__init__()
        if pred_dim % heads:
            raise ValueError(f"predictor_dim must be a multiple of predictor_heads, got {pred_dim}, {heads}")
        self.embed = nn.Linear(dim, pred_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, pred_dim))
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        self.register_buffer("pos", sincos_3d(pred_dim, clip_len, grid_hw), persistent=False)
        self.blocks = nn.ModuleList(Block(pred_dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(pred_dim)
        self.out = nn.Linear(pred_dim, dim)

    def forward(self, context: torch.Tensor, context_index: torch.Tensor, target_index: torch.Tensor,
                skip: torch.Tensor | None = None, seed: torch.Tensor | None = None) -> torch.Tensor:
        """context (B, |C|, D) at flat indices `context_index` → predictions (B, |M|, D) at `target_index`.

        `skip` (B, |M|, D), when given, is added to the output (residual forecasting: see `WorldModel`);
        `seed` (B, |M|, D), when given, is embedded and added to the mask tokens (`mask_tokens="last_context"`).
        """
        b = context.shape[0]
        x = self.embed(context) + self.pos[context_index]
        m = self.mask_token.expand(b, len(target_index), -1) + self.pos[target_index]
        if seed is not None:
            m = m + self.embed(seed)
        x = torch.cat([x, m], dim=1)
        for block in self.blocks:
            x = block(x)
        out = self.out(self.norm(x[:, context.shape[1]:]))
        return out if skip is None else out + skip


class WorldModel(nn.Module):
    """Student + EMA teacher + predictor over clips of one modality ("tactile" or "rgb")."""

    def __init__(self, encoder_kwargs: dict, wm: WorldModelConfig, modality: str = "tactile"):
        super().__init__()
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        if wm.encoder_scope not in ENCODER_SCOPES:
            raise ValueError(f"encoder_scope must be one of {ENCODER_SCOPES}, got {wm.encoder_scope!r}")
        if wm.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {wm.loss!r}")
        if wm.residual_source not in RESIDUAL_SOURCES:
            raise ValueError(f"residual_source must be one of {RESIDUAL_SOURCES}, got {wm.residual_source!r}")
        if wm.mask_tokens not in MASK_TOKENS:
            raise ValueError(f"mask_tokens must be one of {MASK_TOKENS}, got {wm.mask_tokens!r}")
        if wm.input_reference not in INPUT_REFERENCES:
            raise ValueError(f"input_reference must be one of {INPUT_REFERENCES}, got {wm.input_reference!r}")
        self.modality = modality
        self.encoder_kwargs = dict(encoder_kwargs)
        self.scope = wm.encoder_scope
        self.clip_len = wm.clip_len
        self.loss_kind = wm.loss
        self.norm_targets = wm.norm_targets
        self.residual = wm.predictor_residual
        self.residual_source = wm.residual_source
        self.mask_tokens = wm.mask_tokens
        self.input_reference = wm.input_reference if modality == "tactile" else "none"  # RGB: plain frames
        self.student = ViT(**encoder_kwargs)
        self.teacher = copy.deepcopy(self.student)
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.grid_hw = self.student.grid_hw
        self.image_hw = self.student.image_hw
        self.dim = self.student.dim
        self.predictor = Predictor(self.dim, wm.predictor_dim, wm.predictor_depth, wm.predictor_heads,
                                   wm.clip_len, self.grid_hw)
        self.register_buffer("time_pos", sincos_1d(self.dim, torch.arange(wm.clip_len)), persistent=False)

    # ----- encoders -------------------------------------------------------------------------------
    def encode_clip(self, vit: ViT, clips: torch.Tensor, frames: list[int],
                    keep: torch.Tensor | None = None) -> torch.Tensor:
        """Tokens of `frames` of `clips` (B, T, 3, H, W), patches `keep` only → (B, len(frames)·n_keep, D)."""
        b = clips.shape[0]
        x = vit.embed(clips[:, frames].reshape(-1, *clips.shape[2:]))
        if keep is not None:
            x = x[:, keep]
        n = x.shape[1]
        if self.scope == "frame":
            y = vit.run_blocks(x)
        else:
            x = x.reshape(b, len(frames), n, -1) + self.time_pos[frames][None, :, None]
            y = vit.run_blocks(x.reshape(b, len(frames) * n, -1))
        return y.reshape(b, len(frames) * n, -1)

    @torch.no_grad()
    def encode(self, tactile_images: torch.Tensor) -> torch.Tensor:
        """Frozen W_φ: images → teacher patch tokens (B, n, D).

        Float input is (B, 3, H, W) in [0, 1] at `image_hw`; uint8 input is (..., h, w, 3) (episode
        frames) and is resized (`dtlib.vit.to_input`). In "clip" scope a lone image sits at time 0.
        """
        x = tactile_images
        if isinstance(x, np.ndarray) or x.dtype == torch.uint8:
            x = to_input(x, self.image_hw)
        self.teacher.check_images(x, "tactile_images")
        return self.encode_clip(self.teacher, x[:, None], [0])

    @torch.no_grad()
    def targets(self, clips: torch.Tensor, frames: list[int] | None = None) -> torch.Tensor:
        """Teacher latents of the tokens of `frames` (default: the full clip) → (B, F·n, D).

        The teacher always sees the complete, unmasked clip (App. D.1); in "frame" scope frames are
        encoded independently, so only the requested ones are computed. Layer-normed if configured.
        """
        if self.scope == "clip" or frames is None:
            frames_all = list(range(clips.shape[1]))
            z = self.encode_clip(self.teacher, clips, frames_all)
            if frames is not None:
                n = self.grid_hw[0] * self.grid_hw[1]
                z = z.reshape(z.shape[0], len(frames_all), n, -1)[:, frames].reshape(z.shape[0], -1, z.shape[-1])
        else:
            z = self.encode_clip(self.teacher, clips, list(frames))
        return F.layer_norm(z, z.shape[-1:]) if self.norm_targets else z

    def predict(self, clips: torch.Tensor, mask: ClipMask) -> torch.Tensor:
        """Student + predictor: ẑ (B, |M|, D) at `mask.target_index()` from the visible tokens."""
        keep = mask.keep_patches
        ctx = self.encode_clip(self.student, clips, mask.context_frames, None if bool(keep.all()) else keep)
        tgt = mask.target_index()
        last = None
        if self.mask_tokens == "last_context" or (self.residual and self.residual_source != "teacher"):
            # the student's token of each target's patch in the last context frame (zero where hidden)
            n_keep = int(keep.sum())
            tokens = ctx[:, -n_keep:]  # the last context frame's visible patches, in patch order
            slot = torch.full((mask.num_patches,), -1, dtype=torch.long)
            slot[keep] = torch.arange(n_keep)
            src = slot[tgt % mask.num_patches]
            last = torch.where((src >= 0)[None, :, None], tokens[:, src.clamp_min(0)], torch.zeros(()))
        skip = None
        if self.residual and self.residual_source == "teacher":  # ẑ(t+k, p) = z̄(t, p) + predictor
            now = self.targets(clips, [mask.context_frames[-1]])  # (B, n, D), no gradient
            skip = now[:, tgt % mask.num_patches]
        elif self.residual:  # ẑ(t+k, p) = z_student(t, p) + predictor: starts from "nothing changes"
            skip = last.detach() if self.residual_source == "student_sg" else last
        seed = last if self.mask_tokens == "last_context" else None
        return self.predictor(ctx, mask.context_index(), tgt, skip, seed)

    def loss(self, clips: torch.Tensor, mask: ClipMask) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss over masked indices, the teacher latents computed) for float clips (B, T, 3, H, W)."""
        if clips.ndim != 5 or clips.shape[1] != self.clip_len:
            raise ValueError(f"clips must be (B, {self.clip_len}, 3, H, W), got {tuple(clips.shape)}")
        tgt = mask.target_index()
        n = mask.num_patches
        if self.scope == "frame":  # per-frame teacher: only the frames holding targets are needed
            frames = sorted({int(i) // n for i in tgt})
            z = self.targets(clips, frames)
            where = {f: j for j, f in enumerate(frames)}
            target = z[:, torch.tensor([where[int(i) // n] * n + int(i) % n for i in tgt])]
        else:
            z = self.targets(clips)
            target = z[:, tgt]
        pred = self.predict(clips, mask)
        if self.loss_kind == "l2":
            value = (pred - target).pow(2).sum(-1).mean()
        else:
            value = (pred - target).abs().mean()
        return value, z

    def set_input_reference(self, image: torch.Tensor | None, scale: torch.Tensor | float = 1.0) -> None:
        """The fixed image (1, 3, H, W) in [0, 1] that student and teacher subtract from every input, and the
        per-channel gain applied after it (`dtlib.vit.ViT.set_input_reference`)."""
        self.student.set_input_reference(image, scale)
        self.teacher.set_input_reference(image, scale)

    def standardise_inputs(self, frames: np.ndarray) -> torch.Tensor:
        """Set the per-channel gain so that the difference input 2·(x − reference) of `frames` (uint8
        (M, H, W, 3), training frames) has unit standard deviation; returns the gain (3,)."""
        x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
        diff = x * 2.0 - 1.0 - self.student.input_reference
        std = diff.transpose(0, 1).reshape(3, -1).std(dim=1)
        if not bool((std > 1e-6).all()):
            raise ValueError("frames show no difference from the reference image: cannot standardise")
        gain = 1.0 / std
        self.student.set_input_scale(gain)
        self.teacher.set_input_scale(gain)
        return gain

    @torch.no_grad()
    def update_teacher(self, momentum: float) -> None:
        """θ̄ ← m θ̄ + (1 − m) θ (buffers copied)."""
        t = list(self.teacher.parameters())
        s = list(self.student.parameters())
        torch._foreach_mul_(t, momentum)
        torch._foreach_add_(t, s, alpha=1.0 - momentum)


def encoder_kwargs(model: ModelConfig, wm: WorldModelConfig, modality: str) -> dict:
    """ViT sizes: the tactile ViT of `ModelConfig`; the RGB one at `wm.rgb_image_hw`, same width/depth."""
    kw = dict(image_hw=tuple(model.tactile_image_hw), patch=model.tactile_patch, dim=model.tactile_dim,
              depth=model.tactile_depth, heads=model.tactile_heads)
    if modality == "rgb":
        kw["image_hw"] = tuple(wm.rgb_image_hw)
    return kw


def no_contact_frame(preset: Preset, image_hw: tuple[int, int]) -> torch.Tensor:
    """The simulated sensors' no-contact frame (`dtlib.rollout.tactile_rgb` of a zero indentation at the
    dataset's tactile size, resized like the training streams) as float (1, 3, H, W) in [0, 1]."""
    from dtlib.jepa_data import resize_frames
    from dtlib.rollout import tactile_rgb

    h, w = preset.sim.tactile_hw
    frame, _ = tactile_rgb(np.zeros((1, 1, h, w)), np.zeros((1, 1, h, w, 2)))
    small = resize_frames(frame[:, 0], tuple(image_hw))[0]
    return torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255.0


def build(preset: Preset, modality: str = "tactile", seed: int | None = None) -> WorldModel:
    """A freshly initialised world model for `preset` (seeded); with `input_reference="no_contact"` its
    encoders subtract `no_contact_frame` (the GelSight difference image)."""
    torch.manual_seed(preset.world_model.seed if seed is None else seed)
    model = WorldModel(encoder_kwargs(preset.model, preset.world_model, modality), preset.world_model, modality)
    if model.input_reference == "no_contact":
        model.set_input_reference(no_contact_frame(preset, model.image_hw))
    return model


# ----- collapse watch -------------------------------------------------------------------------------
def embedding_stats(z: torch.Tensor) -> dict[str, float]:
    """Mean per-dimension std and effective rank (exp entropy of normalised singular values) of (…, D)."""
    x = z.reshape(-1, z.shape[-1]).double()
    std = x.std(dim=0, unbiased=False)
    xc = x - x.mean(0)
    eig = torch.linalg.eigvalsh(xc.T @ xc / max(len(x), 1)).clamp_min(0)
    s = eig.sqrt()
    if float(s.sum()) <= 0:
        return {"std": float(std.mean()), "eff_rank": 0.0}
    p = s / s.sum()
    entropy = -(p[p > 0] * p[p > 0].log()).sum()
    return {"std": float(std.mean()), "eff_rank": float(entropy.exp())}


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


# ----- schedules, checkpoints -----------------------------------------------------------------------
def ema_momentum(step: int, wm: WorldModelConfig) -> float:
    """Linear from ema_start (step 0) to ema_end (last step)."""
    frac = min(step / max(wm.steps - 1, 1), 1.0)
    return wm.ema_start + (wm.ema_end - wm.ema_start) * frac


def warmup_cosine(step: int, lr: float, warmup: int, steps: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 10 % of `lr` at `steps`."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = (step - warmup) / max(steps - warmup, 1)
    return lr * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0))))


def learning_rate(step: int, wm: WorldModelConfig) -> float:
    """Pretraining's schedule: `warmup_cosine` over `warmup_steps` and `steps`."""
    return warmup_cosine(step, wm.lr, wm.warmup_steps, wm.steps)


def adamw(params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only (biases, norms, embeddings of ndim < 2 undecayed)."""
    params = [p for p in params if p.requires_grad]
    return torch.optim.AdamW([{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
                              {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=lr)


def make_optimizer(model: WorldModel, wm: WorldModelConfig) -> torch.optim.Optimizer:
    return adamw([*model.student.parameters(), *model.predictor.parameters()], wm.lr, wm.weight_decay)


def save_atomic(obj: dict, path: Path) -> None:
    """torch.save to a temporary file beside `path`, then rename (never a half-written checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _meta(model: WorldModel, preset: Preset) -> dict:
    return {"modality": model.modality, "encoder_kwargs": model.encoder_kwargs, "preset": preset.name,
            "world_model": asdict(preset.world_model)}


def as_stored(d: dict) -> dict:
    """A config dict as a checkpoint holds it after a JSON round trip (tuples become lists)."""
    return json.loads(json.dumps(d))


def config_from_stored(d: dict) -> WorldModelConfig:
    """The `WorldModelConfig` of a stored dict (lists back to tuples)."""
    return WorldModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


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
    diff = sorted(k for k in set(saved) | set(now) if k != "steps" and saved.get(k) != now.get(k))
    if diff:
        fields = ", ".join(f"{k}: {saved.get(k)!r} → {now.get(k)!r}" for k in diff)
        raise ValueError(f"checkpoint {path} was trained with another world-model recipe ({fields}); "
                         f"delete that folder or pass --fresh to start over")


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    return torch.load(path, map_location="cpu", weights_only=False)


def model_from_checkpoint(path: Path) -> WorldModel:
    """Rebuild the world model saved in a checkpoint or snapshot."""
    return model_from_state(load_checkpoint(path))


def model_from_state(ck: dict) -> WorldModel:
    """Rebuild the world model of an already loaded checkpoint or snapshot (`load_checkpoint`)."""
    model = WorldModel(ck["meta"]["encoder_kwargs"], config_from_stored(ck["meta"]["world_model"]),
                       ck["meta"]["modality"])
    model.load_state_dict(ck["model"])
    return model.eval()


def load_encoder(path: Path) -> WorldModel:
    """The frozen W_φ for Stage 2: eval mode, no gradients; call `.encode(images)`."""
    model = model_from_checkpoint(path)
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def export_encoder(model: WorldModel, path: Path) -> Path:
    """Write the teacher ViT's state dict (what `dtlib.models` loads as `tactile_weights`) atomically."""
    save_atomic(model.teacher.state_dict(), Path(path))
    return Path(path)


# ----- training -------------------------------------------------------------------------------------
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
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], wm.grad_clip)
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
    MuJoCo + PyBullet at the paper's 80 : 20; `dtlib.jepa_data.episode_files`). The episode split
    (train / held-out for probes and forecasting) is seeded and stored in `out/split.json`; a checkpoint
    in `out` trained on another split is refused. The summary holds `history`, `wall_s`, `clips_per_s`,
    `checkpoint`, `model`, `split` and, when it trained, the `train_streams` it loaded.
    """
    from dtlib.jepa_data import episode_files, load_streams, pick_episodes, split_episodes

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
    from dtlib.episode import open_episode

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
    from dtlib.jepa_data import load_streams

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
    from dtlib.config import get_preset
    from dtlib.paths import data_dir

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
    if h and not args.skip_forecaster:  # the frozen-token forecaster of notebook 05 (`dtlib.latent_forecast`)
        from dtlib.latent_forecast import FORECASTER, fit_latent_forecaster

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
                   help="do not fit the frozen-token latent forecaster (dtlib.latent_forecast) afterwards")
    p.set_defaults(func=_cmd_pretrain)

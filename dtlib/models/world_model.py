"""The world model W_φ: V-JEPA-style masked latent forecasting on tactile (or RGB) clips (§3.1.3, App. D).

```
 clip (B, T, 3, H, W) ──► teacher ViT (EMA of student, no grad) ──► z_teacher (B, T·n, D) ──┐ targets at M
        │                                                                                     │
        └─ mask: last N frames hidden (N ~ U{1..N_max}), optional spatial block tube          ▼
           context frames ──► student ViT ──► (B, |C|, D) ──► predictor (narrow, width d_p):  L = mean_{t∈M}
                                                 linear D→d_p, + mask tokens at M, + 3-D      ‖z_teacher(t) − ẑ(t)‖²
                                                 sin-cos (time, row, col), blocks, d_p→D ──► ẑ (B, |M|, D)
```

* Teacher / student: the same `dtlib.models.vit.ViT`. With `encoder_scope="frame"` (default) each frame's
  patches attend only among themselves, so the encoder is exactly the per-image map
  z_τ = W_φ(I_τ) of Eq. (latent_encoder) that Stage 2 loads frozen; the temporal structure lives in the
  predictor, whose tokens are spatio-temporal (patch + frame position). `encoder_scope="clip"` lets the
  encoder attend across frames too (with a temporal sin-cos embedding), as V-JEPA does.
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
* Loss (App. D.2): squared L2 over masked indices only (averaged over them); V-JEPA's L1 and
  layer-normed targets are options (`loss`, `norm_targets`).

Training, checkpoints and the command line live in `dtlib.train.world_model`.
Frozen-encoder contract: `WorldModel.encode(tactile_images) -> patch tokens (B, n, D)` and
`load_encoder(checkpoint)`; a finished run also writes `encoder.pt`, the teacher ViT's state dict, which
`dtlib.models` loads through `ModelConfig.tactile_weights` (same tokens as `encode` in "frame" scope).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dtlib.core.config import ModelConfig, Preset, WorldModelConfig
from dtlib.data.clips import MODALITIES
from dtlib.models.masks import ClipMask
from dtlib.models.vit import Block, ViT, sincos_1d, sincos_2d, to_input

ENCODER_SCOPES = ("frame", "clip")
RESIDUAL_SOURCES = ("student", "student_sg", "teacher")
MASK_TOKENS = ("learned", "last_context")
INPUT_REFERENCES = ("none", "no_contact")
RGB_OVERRIDES = ("rgb_steps", "rgb_batch_size")  # WorldModelConfig fields that only the RGB run reads
LOSSES = ("l2", "l1")
CHECKPOINT = "checkpoint.pt"
ENCODER = "encoder.pt"  # the frozen W_φ: teacher ViT state dict, loadable by `dtlib.models.vit.ViT.load_state_dict`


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
        frames) and is resized (`dtlib.models.vit.to_input`). In "clip" scope a lone image sits at time 0.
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
        per-channel gain applied after it (`dtlib.models.vit.ViT.set_input_reference`)."""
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
    """The simulated sensors' no-contact frame (`dtlib.sim.rollout.tactile_rgb` of a zero indentation at the
    dataset's tactile size, resized like the training streams) as float (1, 3, H, W) in [0, 1]."""
    from dtlib.data.clips import resize_frames
    from dtlib.sim.observer import tactile_rgb

    h, w = preset.sim.tactile_hw
    frame = tactile_rgb(np.zeros((1, 2, h, w)), np.zeros((1, 2, h, w, 2)))  # the observer renders both gels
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


@torch.no_grad()
def encode_frames(model: WorldModel, frames: np.ndarray, batch: int = 64) -> torch.Tensor:
    """Teacher tokens of uint8 frames (M, H, W, 3) at the model's input size → (M, n, D)."""
    out = []
    for i in range(0, len(frames), batch):
        x = torch.from_numpy(np.ascontiguousarray(frames[i:i + batch])).permute(0, 3, 1, 2).float() / 255
        out.append(model.encode(x))
    return torch.cat(out) if out else torch.zeros(0, model.student.num_patches, model.dim)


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


# ----- checkpoints ----------------------------------------------------------------------------------

def config_from_stored(d: dict) -> WorldModelConfig:
    """The `WorldModelConfig` of a stored dict (lists back to tuples)."""
    return WorldModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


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




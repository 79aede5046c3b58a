"""A small Vision Transformer over image patches: images (B, C, H, W) in [0, 1] → patch tokens (B, N, D).

The tactile encoder of §3.1 (the paper's ViT-L: D = 1024, 24 blocks, 16 heads at 224² with patch 16,
App. B) and the world model's student / teacher (§3.1.3, App. D) share this module. It follows
Dosovitskiy et al. (2021): a strided convolution cuts the image into non-overlapping `patch`×`patch`
patches, each becomes a D-dimensional token, a 2-D positional embedding is added, and `depth`
pre-norm transformer blocks (multi-head self-attention + GELU MLP) refine the tokens. There is no
class token: every consumer of this project (HSA's in-box pooling, the world model's masked
prediction) wants patch tokens.

The grid need not be square: (96, 128) with patch 16 is a 6×8 grid, tokens in row-major order
(`grid_hw`). Positional embeddings are fixed 2-D sin-cos (MAE / V-JEPA convention, default) or
learned. `embed` and `run_blocks` expose the two halves so that the world model can concatenate
several frames' tokens (plus a temporal embedding, `sincos_1d`) before the blocks.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

POS_EMBEDS = ("sincos", "learned")


def sincos_1d(dim: int, positions: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """Fixed sin-cos embedding (Vaswani et al. 2017) of `positions` (L,) → (L, dim); dim even."""
    if dim <= 0 or dim % 2:
        raise ValueError(f"dim must be a positive even integer, got {dim}")
    pos = torch.as_tensor(positions, dtype=torch.float64).reshape(-1)
    omega = 1.0 / 10000 ** (torch.arange(dim // 2, dtype=torch.float64) / (dim / 2))
    angle = pos[:, None] * omega[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).float()


def sincos_2d(dim: int, grid_hw: tuple[int, int]) -> torch.Tensor:
    """Fixed 2-D sin-cos embedding of a (gh, gw) grid in row-major order → (gh·gw, dim); dim % 4 == 0.

    Half the channels encode the row index, half the column index (MAE's construction).
    """
    if dim <= 0 or dim % 4:
        raise ValueError(f"dim must be a positive multiple of 4 for the 2-D sin-cos embedding, got {dim}")
    gh, gw = grid_hw
    rows = torch.arange(gh).repeat_interleave(gw)
    cols = torch.arange(gw).repeat(gh)
    return torch.cat([sincos_1d(dim // 2, rows), sincos_1d(dim // 2, cols)], dim=1)


class Attention(nn.Module):
    """Multi-head self-attention via `F.scaled_dot_product_attention`."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    """Pre-norm transformer block: x + MSA(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        hidden = int(round(dim * mlp_ratio))
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ViT(nn.Module):
    """Patch-token ViT. `forward(images)` → (B, N, D); with `return_layers`, also per-block outputs.

    Args:
        image_hw: (H, W) of the input images; each must be divisible by `patch`.
        patch: patch side in pixels.
        dim: token width D (divisible by `heads`; by 4 for the sin-cos embedding).
        depth: number of transformer blocks.
        heads: attention heads.
        mlp_ratio: MLP hidden width / D.
        in_chans: image channels C.
        pos_embed: "sincos" (fixed) or "learned".
        dropout: dropout inside the blocks.
    """

    def __init__(self, image_hw: tuple[int, int], patch: int, dim: int, depth: int, heads: int,
                 mlp_ratio: float = 4.0, in_chans: int = 3, pos_embed: str = "sincos",
                 dropout: float = 0.0):
        super().__init__()
        h, w = (int(v) for v in image_hw)
        if patch <= 0 or h <= 0 or w <= 0 or h % patch or w % patch:
            raise ValueError(f"image_hw must be positive multiples of patch={patch}, got {tuple(image_hw)}")
        if dim <= 0 or heads <= 0 or dim % heads:
            raise ValueError(f"dim must be a positive multiple of heads, got dim={dim}, heads={heads}")
        if depth < 0:
            raise ValueError(f"depth must be ≥ 0, got {depth}")
        if pos_embed not in POS_EMBEDS:
            raise ValueError(f"pos_embed must be one of {POS_EMBEDS}, got {pos_embed!r}")
        if pos_embed == "sincos" and dim % 4:
            raise ValueError(f"dim must be a multiple of 4 for pos_embed='sincos', got {dim}")
        self.image_hw = (h, w)
        self.patch = patch
        self.dim = dim
        self.in_chans = in_chans
        self.grid_hw = (h // patch, w // patch)
        self.num_patches = self.grid_hw[0] * self.grid_hw[1]
        self.patch_embed = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch)
        if pos_embed == "sincos":
            self.register_buffer("pos_embed", sincos_2d(dim, self.grid_hw)[None], persistent=False)
        else:
            self.pos_embed = nn.Parameter(torch.randn(1, self.num_patches, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        # a fixed image subtracted from every input in the [-1, 1] space (zero: none); saved with the weights
        self.register_buffer("input_reference", torch.zeros(1, in_chans, h, w))
        self.register_buffer("input_scale", torch.ones(1, in_chans, 1, 1))  # per-channel gain after it
        self.apply(_init_weights)

    def set_input_reference(self, image: torch.Tensor | None, scale: torch.Tensor | float = 1.0) -> None:
        """Subtract `image` (C, H, W) or (1, C, H, W) in [0, 1] from every input and multiply by `scale`
        (scalar or one per channel): the patches then see 2·(x − image)·scale.

        This is the GelSight "difference image" (frame minus the no-contact frame), standardised, that the
        tactile world model can train on; None restores plain inputs. Reference and scale are part of the
        state dict, so a loaded encoder preprocesses exactly as it was trained.
        """
        self.set_input_scale(scale)
        if image is None:
            self.input_reference.zero_()
            return
        ref = torch.as_tensor(image, dtype=torch.float32)
        if ref.numel() != self.input_reference.numel():
            raise ValueError(f"image must be ({self.in_chans}, {self.image_hw[0]}, {self.image_hw[1]}) in [0, 1], "
                             f"got {tuple(ref.shape)}")
        self.input_reference.copy_(ref.reshape(self.input_reference.shape) * 2.0 - 1.0)

    def set_input_scale(self, scale: torch.Tensor | float) -> None:
        """The per-channel gain applied after subtracting the input reference (scalar or one per channel)."""
        gain = torch.as_tensor(scale, dtype=torch.float32).reshape(-1)
        if gain.numel() not in (1, self.in_chans) or not bool(torch.isfinite(gain).all() and (gain > 0).all()):
            raise ValueError(f"scale must be a positive number or {self.in_chans} of them, got {scale!r}")
        self.input_scale.copy_(gain.reshape(1, -1, 1, 1).expand_as(self.input_scale))

    def check_images(self, images: torch.Tensor, name: str = "images") -> None:
        """Raise ValueError unless `images` is a float (B, C, H, W) batch of this ViT's size."""
        want = (self.in_chans, *self.image_hw)
        if not isinstance(images, torch.Tensor) or images.ndim != 4 or tuple(images.shape[1:]) != want:
            got = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"{name} must be a float tensor of shape (B, {want[0]}, {want[1]}, {want[2]}), "
                             f"got {got}")
        if not images.is_floating_point():
            raise ValueError(f"{name} must be float in [0, 1], got dtype {images.dtype}")

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        """Patch tokens with the spatial positional embedding, before any block: (B, N, D)."""
        self.check_images(images)
        x = self.patch_embed((images * 2.0 - 1.0 - self.input_reference) * self.input_scale)  # [0, 1] → [-1, 1]
        return x.flatten(2).transpose(1, 2) + self.pos_embed

    def run_blocks(self, tokens: torch.Tensor, return_layers: bool | Sequence[int] = False):
        """Run the blocks and the final LayerNorm on any token sequence (B, L, D).

        `return_layers`: False → tokens only; True → (tokens, [output of every block]);
        a sequence of 1-based block indices → (tokens, [those blocks' outputs]).
        """
        if tokens.ndim != 3 or tokens.shape[-1] != self.dim:
            raise ValueError(f"tokens must have shape (B, L, {self.dim}), got {tuple(tokens.shape)}")
        wanted = _wanted_layers(return_layers, len(self.blocks))
        layers = []
        x = tokens
        for i, block in enumerate(self.blocks, start=1):
            x = block(x)
            if i in wanted:
                layers.append(x)
        x = self.norm(x)
        return (x, layers) if return_layers is not False else x

    def forward(self, images: torch.Tensor, return_layers: bool | Sequence[int] = False):
        """Images (B, C, H, W) float in [0, 1] → patch tokens (B, N, D) (see `run_blocks`)."""
        return self.run_blocks(self.embed(images), return_layers)


def _wanted_layers(return_layers: bool | Sequence[int], depth: int) -> set[int]:
    if return_layers is False:
        return set()
    if return_layers is True:
        return set(range(1, depth + 1))
    wanted = {int(i) for i in return_layers}
    bad = [i for i in wanted if not 1 <= i <= depth]
    if bad:
        raise ValueError(f"return_layers must hold block indices in 1..{depth}, got {sorted(bad)}")
    return wanted


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Conv2d):
        nn.init.xavier_uniform_(m.weight.view(m.weight.shape[0], -1))
        nn.init.zeros_(m.bias)


def from_config(model_cfg, **overrides) -> ViT:
    """The tactile ViT of a `dtlib.core.config.ModelConfig` (tactile_image_hw / _patch / _dim / _depth / _heads).

    Keyword overrides (e.g. `pos_embed="learned"`, `in_chans=1`) go to `ViT`.
    """
    kwargs = dict(image_hw=tuple(model_cfg.tactile_image_hw), patch=model_cfg.tactile_patch,
                  dim=model_cfg.tactile_dim, depth=model_cfg.tactile_depth, heads=model_cfg.tactile_heads)
    kwargs.update(overrides)
    return ViT(**kwargs)


def to_input(images, image_hw: tuple[int, int]) -> torch.Tensor:
    """uint8 images (..., h, w, 3) (numpy or torch) → float (B, 3, H, W) in [0, 1], resized bilinearly.

    Leading dims are flattened into B. This is how episode frames (`obs/tactile_rgb`) meet `ViT`.
    """
    x = torch.as_tensor(images)
    if x.ndim < 3 or x.shape[-1] != 3:
        raise ValueError(f"images must have shape (..., h, w, 3), got {tuple(x.shape)}")
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2)
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    if tuple(x.shape[-2:]) != tuple(image_hw):
        x = F.interpolate(x, size=tuple(image_hw), mode="bilinear", align_corners=False, antialias=True)
    return x.contiguous()


def parameter_count(model: nn.Module) -> int:
    """Number of parameters of `model`."""
    return sum(p.numel() for p in model.parameters())


__all__ = ["ViT", "Block", "Attention", "from_config", "sincos_1d", "sincos_2d", "to_input",
           "parameter_count", "POS_EMBEDS"]

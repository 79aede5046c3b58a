"""Batch dictionaries the models read, keyed like the episode files (docs/CONTRACTS.md, docs/ARCHITECTURE.md §5).

A sample is one control step t of an episode. Observation keys keep the HDF5 paths; the policy
sees raw images or the frozen encoders' cached tokens (`dtlib.models.token_cache`), chosen per
modality by which key is present (the tactile ViT is always frozen; RGB only when `rgb_frozen`):

| key | shape | meaning |
|---|---|---|
| `obs/tpv_rgb`, `obs/wrist_rgb` | (B, H, W, 3) uint8 | camera images at t (image path) |
| `obs/tactile_rgb` | (B, S, h, w, 3) uint8 | tactile images at t (image path) |
| `tokens/tpv_rgb`, `tokens/wrist_rgb` | (B, G, C) | frozen ResNet features (cached path) |
| `tokens/tactile_rgb` | (B, S, N, D) | frozen ViT patch tokens (cached path) |
| `obs/joint_pos` | (B, 6) | joint angles, rad (normalised by the data pipeline) |
| `obs/gripper` | (B,) | gripper opening |
| `lang_emb` | (B, L) | frozen instruction embedding (`LanguageEncoder.embed`) … |
| `instruction` | list of B str | … or the instructions themselves (embedded once, then cached) |
| `obs/box_wrist`, `obs/box_tpv` | (B, S, 5) | sensor boxes ``u0 v0 u1 v1 visibility`` (HSA) |
| `action` | (B, chunk, 7) | expert action chunk a_t … a_{t+H−1} (training) |
| `action_is_pad` | (B, chunk) bool | True where the chunk ran past the episode end |
| `future/tactile_rgb` / `tokens/future_tactile_rgb` | like the t versions | frame t+N for L_W (Stage 2) |
| `future/is_pad` | (B,) bool | optional: t+N ran past the episode end (masked out of L_W) |
| `tokens/rgb_world`, `tokens/future_rgb_world` | (B, 2, D) | RGB world-model latents at t / t+N (rgb, both) |
| `cvae_noise` | (B, latent) | optional: the CVAE's N(0, I) draw while training (else drawn by the model) |

These are the keys of `dtlib.data.dataset.EpisodeDataset` (plus the cached-token keys). A model without
touch (`ModelConfig.tactile = False`) neither requires nor reads the tactile keys.

`check_batch` raises a ValueError naming the first missing, mis-shaped or non-finite key.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

CAMERAS = ("tpv_rgb", "wrist_rgb")


def _check(batch: Mapping, key: str, shape: tuple, batch_size: int | None) -> torch.Tensor:
    if key not in batch:
        raise ValueError(f"batch is missing key {key!r} (expected shape {shape})")
    x = batch[key]
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x)
        except (TypeError, ValueError) as err:
            raise ValueError(f"batch[{key!r}] must be an array of shape {shape}, got {type(x).__name__}") from err
    want = tuple(batch_size if s == "B" else s for s in shape)
    ok = x.ndim == len(want) and all(w is None or w == "B" or g == w for g, w in zip(x.shape, want, strict=False))
    if not ok:
        raise ValueError(f"batch[{key!r}] must have shape {shape}, got {tuple(x.shape)}")
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"batch[{key!r}] holds non-finite values")
    return x


def batch_size_of(batch: Mapping) -> int:
    for key in ("obs/joint_pos", "lang_emb"):
        if key in batch:
            return int(torch.as_tensor(batch[key]).shape[0])
    raise ValueError("batch is missing key 'obs/joint_pos' (expected shape (B, 6))")


def rgb_cached(batch: Mapping) -> bool:
    """True when the batch carries cached RGB trunk features instead of camera images."""
    return "tokens/tpv_rgb" in batch


def tactile_cached(batch: Mapping) -> bool:
    """True when the batch carries cached tactile-ViT patch tokens instead of tactile images."""
    return "tokens/tactile_rgb" in batch


def check_batch(batch: Mapping, cfg, *, rgb_channels: int, rgb_tokens: int, tactile_tokens: int,
                sensors: int = 2, lang_dim: int = 384, actions: bool = False, boxes: bool = False,
                future: bool = False, tactile: bool = True) -> int:
    """Validate `batch` against the model config; returns B. Raises ValueError naming the key.

    `tactile=False` (a model without touch): the tactile keys are not checked."""
    if not isinstance(batch, Mapping):
        raise ValueError(f"batch must be a dict of arrays keyed like the episode files, got {type(batch).__name__}")
    B = batch_size_of(batch)
    _check(batch, "obs/joint_pos", ("B", 6), B)
    _check(batch, "obs/gripper", ("B",), B)
    if "lang_emb" in batch or "instruction" not in batch:
        _check(batch, "lang_emb", ("B", lang_dim), B)
    else:
        texts = batch["instruction"]
        if isinstance(texts, str) or len(texts) != B or not all(isinstance(t, str) for t in texts):
            raise ValueError(f"batch['instruction'] must be a list of {B} strings")
    D = cfg.tactile_dim
    for cam in CAMERAS:
        if rgb_cached(batch):
            _check(batch, f"tokens/{cam}", ("B", rgb_tokens, rgb_channels), B)
        else:
            _check(batch, f"obs/{cam}", ("B", None, None, 3), B)
    if not tactile:
        pass
    elif tactile_cached(batch):
        _check(batch, "tokens/tactile_rgb", ("B", sensors, tactile_tokens, D), B)
        if future:
            _check(batch, "tokens/future_tactile_rgb", ("B", sensors, tactile_tokens, D), B)
    else:
        _check(batch, "obs/tactile_rgb", ("B", sensors, None, None, 3), B)
        if future:
            _check(batch, "future/tactile_rgb", ("B", sensors, None, None, 3), B)
    if actions:
        _check(batch, "action", ("B", cfg.chunk, cfg.action_dim), B)
        _check(batch, "action_is_pad", ("B", cfg.chunk), B)
    if boxes:
        for key in ("obs/box_wrist", "obs/box_tpv"):
            _check(batch, key, ("B", sensors, 5), B)
    return B


def proprio(batch: Mapping) -> torch.Tensor:
    """Joint angles + gripper opening (B, 7) float32."""
    q = torch.as_tensor(batch["obs/joint_pos"]).float()
    g = torch.as_tensor(batch["obs/gripper"]).float().reshape(-1, 1)
    return torch.cat([q, g], dim=1)


CLOCK_KEY = "t"  # (B,) int: the control step since the episode began (EpisodeDataset's "t"; the policy's counter)


def clock(batch: Mapping) -> torch.Tensor:
    """The control step since the episode began (B,) float32; ValueError naming the key when absent or negative."""
    if CLOCK_KEY not in batch:
        raise ValueError(f"batch has no {CLOCK_KEY!r}: a model with ModelConfig.clock reads the control step since "
                         "the episode began")
    t = torch.as_tensor(batch[CLOCK_KEY]).reshape(-1)
    if t.is_floating_point() or (t < 0).any():
        raise ValueError(f"batch[{CLOCK_KEY!r}] must hold control steps (integers ≥ 0), got {t.tolist()[:4]}")
    return t.float()


IN_HAND_KEY = "privileged/in_hand_offset"  # (B, 3): along m, across m, tilt rad (the oracle row only)
IN_HAND_SCALE = (200.0, 200.0, 20.0)  # → about unit size: 5 mm along / across, 0.05 rad tilt


def in_hand(batch: Mapping) -> torch.Tensor:
    """The privileged in-hand offset (B, 3) scaled by `IN_HAND_SCALE`; ValueError naming the key when absent."""
    if IN_HAND_KEY not in batch:
        raise ValueError(f"batch has no {IN_HAND_KEY!r}: the oracle reads the privileged in-hand offset")
    x = torch.as_tensor(batch[IN_HAND_KEY]).float()
    if x.dim() != 2 or x.shape[1] != 3 or not torch.isfinite(x).all():
        raise ValueError(f"batch[{IN_HAND_KEY!r}] must be finite with shape (B, 3), got {tuple(x.shape)}")
    return x * torch.tensor(IN_HAND_SCALE)


FIT_KEY = "privileged/object_pose"  # (B, 2, 7): held object, fixture (m, wxyz; base frame; the fit oracle only)
FIT_SCALE = (10.0, 300.0)  # coarse (10 cm → 1) and fine (tanh, about linear within ±3 mm) scales of the fit offset


def fit_offset(batch: Mapping) -> torch.Tensor:
    """The privileged fit offset, fixture origin − held object origin in the base frame, as (B, 6) features:
    the offset at the coarse scale and its tanh at the fine one (`FIT_SCALE`), so that the last millimetres are
    as visible to a linear layer as the transport's decimetres. ValueError naming the key when absent."""
    if FIT_KEY not in batch:
        raise ValueError(f"batch has no {FIT_KEY!r}: the fit oracle reads the privileged object poses")
    x = torch.as_tensor(batch[FIT_KEY]).float()
    if x.dim() != 3 or x.shape[1:] != (2, 7) or not torch.isfinite(x).all():
        raise ValueError(f"batch[{FIT_KEY!r}] must be finite with shape (B, 2, 7), got {tuple(x.shape)}")
    d = x[:, 1, :3] - x[:, 0, :3]
    return torch.cat([d * FIT_SCALE[0], torch.tanh(d * FIT_SCALE[1])], dim=1)


def concat_batches(rows: list[Mapping]) -> dict:
    """Batches of the same keys joined along the batch dimension (tensors concatenated, ``instruction`` lists
    chained): B one-observation batches → one batch of B."""
    if not rows:
        raise ValueError("observations must hold at least one observation")
    return {k: [s for r in rows for s in r[k]] if k == "instruction" else torch.cat([r[k] for r in rows])
            for k in rows[0]}

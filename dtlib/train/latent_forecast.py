"""Latent forecaster on the frozen world model: ẑ(t+k) = z̄(t) + Δ(z̄(context)) (§3.1.3, App. D; V-JEPA 2-AC).

Pretraining's predictor (`dtlib.models.world_model.Predictor` inside `WorldModel`) exists to shape the encoder:
it reads the *student's* tokens of the context frames and chases a teacher that moves with every EMA
step. Once W_φ is frozen, the question "is the future predictable from the latents?" is asked of a
predictor trained on the frozen tokens themselves. That is V-JEPA 2's second phase (V-JEPA 2-AC:
freeze the encoder, train a predictor on its tokens with teacher forcing); ours has no action input,
so it measures what the latent dynamics alone allow. The paper's own forecaster F_η (Stage 2, §3.2,
`dtlib.models`) is its action-conditioned, pooled sibling inside the policy.

```
 clip (B, T, 3, H, W) ─► frozen teacher ─► z̄ (B, T, n, D)
 context frames 0..T−k−1 ─► Predictor (same narrow transformer as pretraining; mask tokens seeded with
                            z̄(t) of their patch) ─► Δ (B, k·n, D), output layer zero-initialised
 ẑ(t+j, p) = z̄(t, p) + Δ(t+j, p)          L = mean over hidden tokens of ‖ẑ − z̄(t+j)‖²
```

Because the output layer starts at zero, the untrained forecaster *is* the "nothing changes" baseline
z(t) exactly; training on the training episodes moves it away only where that lowers the error, and
`dtlib.eval.world_model.forecast_curve(..., forecaster=...)` measures on held-out episodes whether it did.
Teacher tokens of the training streams are computed once and cached, so a step costs only the
predictor. The fitted forecaster is written atomically to `latent_forecaster.pt` beside the world
model's checkpoint; a file of another recipe (encoder weights, world-model recipe or
`LatentForecastConfig`) is refit rather than reused.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn

from dtlib.core.config import LatentForecastConfig, Preset, WorldModelConfig
from dtlib.core.io import save_atomic
from dtlib.data.clips import Streams
from dtlib.models.masks import future_mask
from dtlib.models.world_model import Predictor, WorldModel, config_from_stored, encode_frames
from dtlib.train.checkpoint import as_stored
from dtlib.train.schedules import adamw, warmup_cosine

FORECASTER = "latent_forecaster.pt"


class LatentForecaster(nn.Module):
    """Frozen-token forecaster over clips of `clip_len` frames of a (gh, gw) grid of D-wide tokens."""

    def __init__(self, dim: int, grid_hw: tuple[int, int], wm: WorldModelConfig):
        super().__init__()
        self.dim, self.grid_hw, self.clip_len, self.horizon_max = dim, tuple(grid_hw), wm.clip_len, wm.horizon_max
        self.predictor = Predictor(dim, wm.predictor_dim, wm.predictor_depth, wm.predictor_heads, wm.clip_len,
                                   self.grid_hw)
        nn.init.zeros_(self.predictor.out.weight)  # Δ = 0 at initialisation: exactly "nothing changes"
        nn.init.zeros_(self.predictor.out.bias)

    def forward(self, tokens: torch.Tensor, horizon: int) -> torch.Tensor:
        """Teacher tokens of a clip (B, T, n, D) → ẑ of its last `horizon` frames (B, horizon·n, D).

        Only the first T − horizon frames of `tokens` are read.
        """
        b, t, n, d = tokens.shape
        if (t, n, d) != (self.clip_len, self.grid_hw[0] * self.grid_hw[1], self.dim):
            raise ValueError(f"tokens must be (B, {self.clip_len}, {self.grid_hw[0] * self.grid_hw[1]}, {self.dim}),"
                             f" got {tuple(tokens.shape)}")
        mask = future_mask(t, self.grid_hw, horizon)  # raises on a horizon outside 1..T−1
        context = tokens[:, : t - horizon].reshape(b, -1, d)
        target = mask.target_index()
        now = tokens[:, t - horizon - 1][:, target % n]  # z̄(t) of each target's patch
        return self.predictor(context, mask.context_index(), target, skip=now, seed=now)


@torch.no_grad()
def stream_tokens(model: WorldModel, streams: Streams, batch: int = 64) -> list[torch.Tensor]:
    """Frozen teacher tokens of every frame of every stream: a list of (T_i, n, D) float32."""
    model.eval()
    return [encode_frames(model, f, batch) for f in streams.frames]


def fit(tokens: list[torch.Tensor], grid_hw: tuple[int, int], wm: WorldModelConfig, cfg: LatentForecastConfig,
        progress: bool = True) -> tuple[LatentForecaster, list[dict]]:
    """Train a `LatentForecaster` on cached token streams (T_i, n, D) of a `grid_hw` patch grid; returns it
    (eval mode) and the loss history."""
    from tqdm.auto import tqdm

    if cfg.steps < 0 or cfg.batch_size < 1:
        raise ValueError(f"steps must be ≥ 0 and batch_size ≥ 1, got {cfg.steps}, {cfg.batch_size}")
    starts = [(i, s) for i, z in enumerate(tokens) for s in range(len(z) - wm.clip_len + 1)]
    if not starts:
        raise ValueError(f"tokens: no stream holds a clip of clip_len={wm.clip_len} frames")
    n, d = tokens[starts[0][0]].shape[1:]
    if n != grid_hw[0] * grid_hw[1]:
        raise ValueError(f"tokens hold {n} patches per frame, grid_hw={tuple(grid_hw)} has {grid_hw[0] * grid_hw[1]}")
    torch.manual_seed(cfg.seed)
    net = LatentForecaster(d, grid_hw, wm)
    opt = adamw(net.parameters(), cfg.lr, cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    history = []
    net.train()
    for step in tqdm(range(cfg.steps), desc="latent forecaster", disable=not progress):
        pick = torch.randint(0, len(starts), (cfg.batch_size,), generator=gen).tolist()
        clip = torch.stack([tokens[starts[j][0]][starts[j][1]:starts[j][1] + wm.clip_len] for j in pick])
        horizon = int(torch.randint(1, wm.horizon_max + 1, (1,), generator=gen))
        true = clip[:, wm.clip_len - horizon:].reshape(cfg.batch_size, -1, d)
        loss = (net(clip, horizon) - true).pow(2).sum(-1).mean()
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(step, cfg.lr, max(1, cfg.steps // 20), cfg.steps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        history.append({"step": step + 1, "loss": loss.item(), "horizon": horizon})
    return net.eval(), history


def encoder_digest(model: WorldModel) -> str:
    """SHA-256 of the frozen teacher's weights and buffers: which encoder a forecaster was fitted on."""
    h = hashlib.sha256()
    for name, t in sorted(model.teacher.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def _recipe(model: WorldModel, preset: Preset) -> dict:
    return {"modality": model.modality, "world_model": as_stored(asdict(preset.world_model)),
            "latent_forecast": as_stored(asdict(preset.latent_forecast)), "encoder": encoder_digest(model)}


def load_forecaster(path: Path) -> LatentForecaster:
    """Rebuild a fitted forecaster from `latent_forecaster.pt`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"forecaster file {path} does not exist: run fit_latent_forecaster first")
    return _from_state(torch.load(path, map_location="cpu", weights_only=False))


def _from_state(ck: dict) -> LatentForecaster:
    net = LatentForecaster(ck["dim"], tuple(ck["grid_hw"]), config_from_stored(ck["recipe"]["world_model"]))
    net.load_state_dict(ck["state"])
    return net.eval()


def fit_latent_forecaster(model: WorldModel, train: Streams, preset: Preset, out: Path,
                          progress: bool = True) -> tuple[LatentForecaster, list[dict]]:
    """Fit (or load, when `out/latent_forecaster.pt` holds the same recipe) the forecaster of a frozen run.

    `model` is the finished world model and `train` its training streams (`split_streams(...)[0]`). The
    file is reused only for the same encoder weights (`encoder_digest`), world-model recipe and
    `LatentForecastConfig`; anything else (a longer or repeated pretraining included) refits it.
    """
    path = Path(out) / FORECASTER
    recipe = _recipe(model, preset)
    if path.is_file():
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if ck.get("recipe") == recipe:
            return _from_state(ck), ck["history"]
    tokens = stream_tokens(model, train)
    net, history = fit(tokens, model.grid_hw, preset.world_model, preset.latent_forecast, progress=progress)
    save_atomic({"state": net.state_dict(), "dim": model.dim, "grid_hw": list(model.grid_hw), "recipe": recipe,
                 "history": history}, path)
    return net, history

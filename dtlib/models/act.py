"""The policy π_θ: Action Chunking with Transformers (ACT) with a CVAE (§3, App. B; Zhao et al. 2023).

```
 training only                      every control step                        per pass (×1 or ×2)
 ┌──────────────────────┐  z   ┌──────────────────────────────────────┐  H_align  ┌────────────────────┐
 │ CVAE encoder          │────►│ transformer encoder over              │──────────►│ action expert:      │
 │ [CLS, proprio, a_t:H] │ μ,σ │ [z, proprio, language, RGB tokens     │   + ONE   │ decoder, learned    │─► â (H×7)
 └──────────────────────┘     │  (TPV, wrist), tactile tokens (L, R)] │  dream    │ queries, LAST layer │
                               └──────────────┬───────────────────────┘  token    └────────────────────┘
                                              └─ tap: layer `hsa_layer` tokens → L_HSA   (H_null / H_dream)
```

The latent z is sampled from N(μ, σ²) while training and set to 0 at inference (the prior mean); a batch may
carry the standard-normal draw itself (`cvae_noise`, (B, latent)), so that a trainer owns that randomness
(resumable runs, one global batch split over several processes).
With `ModelConfig.tactile = False` (the vision-only ACT baseline) the tactile tokens are left out of the
sequence, tactile inputs are neither required nor read, and the unused tactile adapter / projection are frozen.
RGB tokens carry fixed 2-D sin-cos positions of ACT's width-wise concatenation of the two cameras;
latent, proprio, language and tactile tokens carry learned positions (App. B). With `ModelConfig.clock` the proprio
token also gets a linear map of the sin-cos code of the control step since the episode began (``batch["t"]``; not in
the paper: docs/TRAINING.md §30). The action expert is
a real `dec_layers`-deep decoder whose LAST layer feeds the action head — the original ACT returned
the first layer's output (tonyzhaozh/act#25, docs/ARCHITECTURE.md §4). Its cross-attention memory is the encoder
output plus one dream token, so Think–Dream–Act re-runs only this decoder (`dtlib.models.tda`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn

from dtlib.models import batch as B_
from dtlib.models.encoders import (
    FULL_FRAME,
    LanguageEncoder,
    ProprioEncoder,
    RGBEncoder,
    TactileEncoder,
    check_crop,
    images_to_float,
    lang_dim,
)
from dtlib.models.vit import ViT, sincos_1d, sincos_2d

SENSORS = 2  # ("left", "right"), dtlib.core.kinematics.SENSOR_SIDES
DREAM_TARGETS = ("tactile", "rgb", "both")  # `ModelConfig.dream_target`: what the forecaster dreams (§4.3)


def check_dream_target(target: object) -> str:
    """`target` when it is one of `DREAM_TARGETS`, else ValueError naming the field."""
    if target not in DREAM_TARGETS:
        raise ValueError(f"dream_target must be one of {DREAM_TARGETS}, got {target!r}")
    return str(target)


PROPRIO_TOKEN = 1  # the proprio token's place in the encoder's sequence (CVAE latent, proprio, language, RGB, touch)


def check_fit_aux(weight: float) -> float:
    """`ModelConfig.fit_aux_weight`, or a ValueError naming it unless it is a finite number ≥ 0."""
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight < 0:
        raise ValueError(f"fit_aux_weight must be a finite number ≥ 0 (0: no fit head), got {weight!r}")
    return float(weight)


@dataclass
class Encoded:
    """What one control step's encoder pass produces (reused by both decoder passes)."""

    memory: torch.Tensor  # (B, L, d) encoder output H_align
    tap_tpv: torch.Tensor  # (B, G, d) TPV tokens at layer hsa_layer
    tap_wrist: torch.Tensor  # (B, G, d) wrist tokens at layer hsa_layer
    tap_tactile: torch.Tensor  # (B, S, d) tactile tokens at layer hsa_layer ((B, 0, d) without touch)
    z_tau: torch.Tensor  # (B, z_dim) frozen world-model latent z(t) of `ModelConfig.dream_target`: the mean patch
    # token per tactile sensor (0 without touch), per camera of the RGB world model, or both concatenated
    mu: torch.Tensor | None  # (B, latent) CVAE mean (None at inference)
    logvar: torch.Tensor | None  # (B, latent) CVAE log-variance


def _encoder_layer(cfg) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(cfg.hidden_dim, cfg.heads, cfg.ff_dim, cfg.dropout, activation="gelu",
                                      batch_first=True, norm_first=True)


class ObservationInputs(nn.Module):
    """The observation side every learned policy shares (§3, App. B): the frozen RGB trunks with their trainable
    standardisation + 1×1 projections, the tactile encoder (frozen W_φ + adapters + pooling), the frozen language
    encoder and the batch checks. ACT builds on it; the external baselines (`dtlib.models.diffusion`,
    `dtlib.models.flow`) use the same inputs, so a comparison isolates the action head."""

    def __init__(self, cfg, vit: ViT | None = None):
        super().__init__()
        if not isinstance(cfg.tactile, bool):
            raise ValueError(f"tactile must be True or False (feed the tactile streams), got {cfg.tactile!r}")
        self.cfg = cfg
        d = cfg.hidden_dim
        crops = {"wrist_rgb": check_crop(cfg.wrist_crop, "wrist_crop")}  # the TPV stays whole: HSA's boxes live on it
        self.rgb = nn.ModuleDict({cam: RGBEncoder(d, cfg.rgb_image_hw, cfg.rgb_layers, cfg.rgb_frozen,
                                                  cfg.rgb_weights, seed=i, crop=crops.get(cam, FULL_FRAME))
                                  for i, cam in enumerate(B_.CAMERAS)})
        self.tactile = TactileEncoder(cfg, SENSORS, vit)
        self.lang_dim = lang_dim(cfg)
        self.grid_hw = self.rgb["tpv_rgb"].grid_hw
        self._language: LanguageEncoder | None = None
        self.rgb_world: ViT | None = None  # the frozen RGB world model when ACT dreams RGB latents (`ACTPolicy`)

    # ------------------------------------------------------------------ inputs
    @property
    def rgb_channels(self) -> int:
        return self.rgb["tpv_rgb"].channels

    @property
    def num_rgb_tokens(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]

    def language(self) -> LanguageEncoder:
        """The frozen instruction encoder of this config (loaded on first use)."""
        if self._language is None:
            from dtlib.core.paths import data_root
            from dtlib.sim.tasks import all_variants

            self._language = LanguageEncoder(self.cfg.lang_encoder, self.cfg.clip_text_path,
                                             data_root() / "cache" / "lang",
                                             known=tuple(v.instruction for v in all_variants()))
        return self._language

    def lang_embedding(self, batch: Mapping) -> torch.Tensor:
        """`lang_emb` (B, L) if given, else the cached embedding of each `instruction`."""
        if "lang_emb" in batch:
            return torch.as_tensor(batch["lang_emb"]).float()
        return self.language().embed(list(batch["instruction"]))

    def check(self, batch: Mapping, *, actions: bool = False, boxes: bool = False, future: bool = False) -> int:
        return B_.check_batch(batch, self.cfg, rgb_channels=self.rgb_channels, rgb_tokens=self.num_rgb_tokens,
                              tactile_tokens=self.tactile.vit.num_patches, sensors=SENSORS,
                              lang_dim=self.lang_dim, actions=actions, boxes=boxes, future=future,
                              tactile=self.cfg.tactile)

    def frozen_features(self, batch: Mapping) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """RGB trunk features [(B, G, C)] × 2 and tactile patch tokens (B, S, N, D), cached or computed
        (None without touch, `tactile=False`)."""
        if B_.rgb_cached(batch):
            if not self.cfg.rgb_frozen:
                raise ValueError("tokens/tpv_rgb: cached RGB features need rgb_frozen=True (the trunk trains)")
            rgb = [torch.as_tensor(batch[f"tokens/{cam}"]).float() for cam in B_.CAMERAS]
        else:
            rgb = [self.rgb[cam].features(batch[f"obs/{cam}"], f"obs/{cam}") for cam in B_.CAMERAS]
        if not self.cfg.tactile:
            tac = None
        elif B_.tactile_cached(batch):
            tac = torch.as_tensor(batch["tokens/tactile_rgb"]).float()
        else:
            tac = self.tactile.patch_tokens(batch["obs/tactile_rgb"])
        return rgb, tac

    def future_latent(self, batch: Mapping) -> torch.Tensor:
        """Stop-gradient target z(t+N) of `dream_target` (B, z_dim): the mean-pooled frozen W_φ tokens of frame
        t+N per sensor, the RGB world model's per camera (`rgb_latent`), or both concatenated."""
        parts = []
        with torch.no_grad():
            if self.dream_target != "rgb":
                if B_.tactile_cached(batch):
                    tok = torch.as_tensor(batch["tokens/future_tactile_rgb"]).float()
                else:
                    tok = self.tactile.patch_tokens(batch["future/tactile_rgb"], "future/tactile_rgb")
                parts.append(tok.mean(2).flatten(1))
            if self.dream_target != "tactile":
                parts.append(self.rgb_latent(batch, future=True))
        return torch.cat(parts, 1)

    @property
    def dream_target(self) -> str:
        return getattr(self.cfg, "dream_target", "tactile")

    def rgb_latent(self, batch: Mapping, future: bool = False) -> torch.Tensor:
        """The RGB world model's latent (B, 2·D_rgb): its mean patch token of the TPV and the wrist frame at t (or
        t+N, `future`, which only the token cache carries: ``tokens/future_rgb_world``)."""
        if self.rgb_world is None:
            raise ValueError("this model has no RGB world model: it was built with dream_target='tactile'")
        key = "tokens/future_rgb_world" if future else "tokens/rgb_world"
        if key in batch:
            z = torch.as_tensor(batch[key]).float()
            want = (z.shape[0], len(B_.CAMERAS), self.rgb_world.dim)
            if tuple(z.shape) != want:
                raise ValueError(f"batch[{key!r}] must have shape (B, {want[1]}, {want[2]}), got {tuple(z.shape)}")
            return z.flatten(1)
        if future or B_.rgb_cached(batch):
            raise ValueError(f"batch is missing {key!r}: with dream_target={self.dream_target!r} a cached batch (and "
                             "L_W's frame t+N always) needs the RGB world model's latents from the token cache "
                             "(`dtlib.models.token_cache`)")
        return self.rgb_world_latents([batch[f"obs/{cam}"] for cam in B_.CAMERAS]).flatten(1)

    @torch.no_grad()
    def rgb_world_latents(self, frames: list) -> torch.Tensor:
        """Mean patch tokens of the frozen RGB world model over (B, H, W, 3) frames per camera → (B, 2, D_rgb)."""
        vit = self.rgb_world
        return torch.stack([vit(images_to_float(x, vit.image_hw, f"obs/{cam}")).mean(1)
                            for cam, x in zip(B_.CAMERAS, frames, strict=True)], dim=1)


class ACTPolicy(ObservationInputs):
    """ACT over cached or raw observations; see the module docstring for the token layout."""

    def __init__(self, cfg, vit: ViT | None = None, rgb_world: ViT | None = None):
        if not 1 <= cfg.hsa_layer <= cfg.enc_layers:
            raise ValueError(f"hsa_layer must be in 1..enc_layers={cfg.enc_layers}, got {cfg.hsa_layer}")
        if cfg.hidden_dim % 4:
            raise ValueError(f"hidden_dim must be a multiple of 4 (2-D sin-cos positions), got {cfg.hidden_dim}")
        super().__init__(cfg, vit)
        d = cfg.hidden_dim
        gh, gw = self.grid_hw
        self.tactile_proj = nn.Linear(cfg.tactile_dim, d)
        self.lang_proj = nn.Linear(self.lang_dim, d)
        self.proprio = ProprioEncoder(cfg.proprio_dim, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        target = check_dream_target(getattr(cfg, "dream_target", "tactile"))
        if (target == "tactile") != (rgb_world is None):
            raise ValueError(f"dream_target={target!r} " + ("needs the frozen RGB world model's ViT (rgb_world)"
                                                             if rgb_world is None else "takes no rgb_world"))
        self.rgb_world = rgb_world.requires_grad_(False).eval() if rgb_world is not None else None
        z_rgb = len(B_.CAMERAS) * rgb_world.dim if rgb_world is not None else 0
        self.z_dim = {"tactile": SENSORS * cfg.tactile_dim, "rgb": z_rgb,
                      "both": SENSORS * cfg.tactile_dim + z_rgb}[target]
        self.dream_proj = nn.Linear(self.z_dim, d)
        self.null_dream = nn.Parameter(torch.zeros(self.z_dim), requires_grad=bool(cfg.learned_null))
        # learned positions: latent, proprio, language, tactile L, tactile R; then the dream token
        self.extra_pos = nn.Parameter(torch.randn(3 + SENSORS, d) * 0.02)
        self.dream_pos = nn.Parameter(torch.randn(1, d) * 0.02)
        rgb_pos = sincos_2d(d, (gh, 2 * gw)).reshape(gh, 2 * gw, d)  # cameras side by side (ACT)
        self.register_buffer("rgb_pos", torch.cat([rgb_pos[:, :gw].reshape(-1, d), rgb_pos[:, gw:].reshape(-1, d)]),
                             persistent=False)
        # CVAE encoder over [CLS, proprio, action chunk]
        self.cvae_cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.cvae_action = nn.Linear(cfg.action_dim, d)
        self.cvae_proprio = nn.Linear(cfg.proprio_dim, d)
        self.register_buffer("cvae_pos", sincos_1d(d, torch.arange(cfg.chunk + 2)), persistent=False)
        self.cvae = nn.ModuleList(_encoder_layer(cfg) for _ in range(cfg.cvae_layers))
        self.cvae_head = nn.Linear(d, 2 * cfg.latent_dim)
        # transformer encoder and action expert
        self.encoder = nn.ModuleList(_encoder_layer(cfg) for _ in range(cfg.enc_layers))
        self.encoder_norm = nn.LayerNorm(d)
        self.queries = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.decoder = nn.ModuleList(
            nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, activation="gelu",
                                       batch_first=True, norm_first=True) for _ in range(cfg.dec_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        # the oracle row: the privileged in-hand offset (along, across, tilt) joins the proprio token
        self.in_hand = nn.Linear(3, d) if getattr(cfg, "oracle_in_hand", False) else None
        # the perception-oracle diagnostic: the privileged fit offset joins it too (perfect vision)
        self.fit = nn.Linear(6, d) if getattr(cfg, "oracle_fit", False) else None
        # the clock: a fixed sin-cos code of the control step through a linear layer, into the proprio token too
        self.clock = nn.Linear(d, d) if getattr(cfg, "clock", False) else None
        # the fit auxiliary: a linear read-out of the privileged fit offset from the proprio token's output (training)
        self.fit_head = nn.Linear(d, 6) if check_fit_aux(getattr(cfg, "fit_aux_weight", 0.0)) > 0 else None
        if not cfg.tactile:  # no touch: the tactile heads and projection never see an input
            self.tactile.heads.requires_grad_(False)
            self.tactile_proj.requires_grad_(False)

    # ------------------------------------------------------------------ passes
    def cvae_encode(self, proprio: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor):
        """(μ, log σ²) of the CVAE posterior over the latent, from [CLS, proprio, action chunk]."""
        b = actions.shape[0]
        x = torch.cat([self.cvae_cls.expand(b, -1, -1), self.cvae_proprio(proprio)[:, None],
                       self.cvae_action(actions)], dim=1) + self.cvae_pos
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=x.device), is_pad.bool()], dim=1)
        for layer in self.cvae:
            x = layer(x, src_key_padding_mask=pad)
        mu, logvar = self.cvae_head(x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def encode(self, batch: Mapping, *, with_actions: bool | None = None) -> Encoded:
        """One encoder pass. With actions (training) the latent comes from the CVAE, else it is 0."""
        if with_actions is None:
            with_actions = "action" in batch
        b = self.check(batch, actions=with_actions)
        cfg = self.cfg
        rgb_feat, tac_tokens = self.frozen_features(batch)
        prop = B_.proprio(batch)
        mu = logvar = None
        if with_actions:
            mu, logvar = self.cvae_encode(prop, torch.as_tensor(batch["action"]).float(),
                                          torch.as_tensor(batch["action_is_pad"]))
            latent = mu + self._noise(batch, mu) * (0.5 * logvar).exp() if self.training else mu
        else:
            latent = torch.zeros(b, cfg.latent_dim, device=prop.device)
        rgb = torch.cat([self.rgb[cam].tokens(f) for cam, f in zip(B_.CAMERAS, rgb_feat, strict=True)], 1)
        prop_token = self.proprio(prop)
        if self.in_hand is not None:
            prop_token = prop_token + self.in_hand(B_.in_hand(batch).to(prop.device))
        if self.fit is not None:
            prop_token = prop_token + self.fit(B_.fit_offset(batch).to(prop.device))
        if self.clock is not None:
            prop_token = prop_token + self.clock(sincos_1d(prop_token.shape[1], B_.clock(batch)).to(prop.device))
        head = torch.stack([self.latent_proj(latent), prop_token,
                            self.lang_proj(self.lang_embedding(batch).to(prop.device))], dim=1)
        parts = [head + self.extra_pos[:3], rgb + self.rgb_pos]
        if cfg.tactile:
            parts.append(self.tactile_proj(self.tactile.pooled(tac_tokens)) + self.extra_pos[3:])
        x = torch.cat(parts, dim=1)
        g = self.num_rgb_tokens
        tap = None
        for i, layer in enumerate(self.encoder, start=1):
            x = layer(x)
            if i == cfg.hsa_layer:
                tap = x
        memory = self.encoder_norm(x)
        z_tac = (tac_tokens.mean(2).flatten(1) if cfg.tactile
                 else torch.zeros(b, SENSORS * cfg.tactile_dim, device=x.device))
        z_tau = z_tac if self.dream_target == "tactile" else self.rgb_latent(batch)
        if self.dream_target == "both":
            z_tau = torch.cat([z_tac, z_tau], 1)
        return Encoded(memory=memory, tap_tpv=tap[:, 3:3 + g], tap_wrist=tap[:, 3 + g:3 + 2 * g],
                       tap_tactile=tap[:, 3 + 2 * g:], z_tau=z_tau, mu=mu, logvar=logvar)

    def fit_prediction(self, enc: Encoded) -> torch.Tensor:
        """(B, 6): the fit head's read-out of the privileged fit offset (`dtlib.models.batch.fit_offset`'s features)
        from the proprio token's encoder output; ValueError when the model has no head (`fit_aux_weight` 0)."""
        if self.fit_head is None:
            raise ValueError("this model has no fit head: build it with ModelConfig.fit_aux_weight > 0")
        return self.fit_head(enc.memory[:, PROPRIO_TOKEN])

    @staticmethod
    def _noise(batch: Mapping, mu: torch.Tensor) -> torch.Tensor:
        """The CVAE's standard-normal draw: `cvae_noise` of the batch when given, else fresh."""
        if "cvae_noise" not in batch:
            return torch.randn_like(mu)
        eps = torch.as_tensor(batch["cvae_noise"]).to(mu)
        if eps.shape != mu.shape:
            raise ValueError(f"batch['cvae_noise'] must have shape (B, latent_dim) = {tuple(mu.shape)}, "
                             f"got {tuple(eps.shape)}")
        return eps

    def decode(self, memory: torch.Tensor, dream: torch.Tensor) -> torch.Tensor:
        """Action expert: learned queries attend to [memory, dream token] → actions (B, chunk, 7)."""
        b = memory.shape[0]
        token = (self.dream_proj(dream) + self.dream_pos)[:, None]
        mem = torch.cat([memory, token], dim=1)
        x = self.queries.expand(b, -1, -1)
        for layer in self.decoder:
            x = layer(x, mem)
        return self.action_head(self.decoder_norm(x))  # the LAST layer's output (not act#25's first)

    def null(self, b: int) -> torch.Tensor:
        """H_null for a batch: zeros, or the learned token when `learned_null`."""
        return self.null_dream.expand(b, -1)

    def forward(self, batch: Mapping) -> tuple[torch.Tensor, Encoded]:
        """Single-pass ACT (Stage 1): actions decoded with the null dream."""
        enc = self.encode(batch)
        return self.decode(enc.memory, self.null(enc.memory.shape[0])), enc

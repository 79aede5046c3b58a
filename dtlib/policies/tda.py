"""The study's five learned policies over Think–Dream–Act (§3–3.2, Alg. 1, App. B "Inference", Table main_results).

| variant | streams | Stage 1 loss | Stage 2 (Alg. 1) | a query at deployment |
|---|---|---|---|---|
| `act` | TPV + wrist RGB, proprioception, language | L_action (+ β_KL KL) | — | one decoder pass |
| `act_tactile` | + the two tactile token streams | L_action | — | one pass with H_null |
| `hsa_only` | + the two tactile token streams | L_action + λ_HSA L_HSA | — | one pass with H_null |
| `dream_only` | + the two tactile streams | L_action | + λ_W L_W, dream-conditioned action | draft → dream → final |
| `full` | + the two tactile streams | L_action + λ_HSA L_HSA | + λ_W L_W (and λ_HSA L_HSA) | draft → dream → final |

(L_action always carries the CVAE's β_KL·KL.)

`hsa_only` is exactly `full`'s Stage 1 and `act_tactile` is exactly `dream_only`'s Stage 1 (`STAGE1_TWINS`), so a
trainer (`dtlib.train.policy`) may start either Stage 2 from its twin's Stage-1 folder. A Stage-1 checkpoint
of `dream_only` / `full` acts in one pass (its decoder never saw a dream); Stage-2 checkpoints run
Think–Dream–Act at every policy query. `act` is built with `ModelConfig.tactile = False`: no tactile token
enters its sequence (`dtlib.models.act`), and its tactile inputs are never read.

```
 observer dict ──► Normalizer.observation ──► batch of 1 (raw uint8 images: the frozen encoders embed them,
 (dtlib.sim.observer)                            the same features the token cache stored for training)
      ──► ThinkDreamAct.act (eval, no_grad, latent 0) ──► chunk (H, 7) ──► Normalizer.action (units)
      ──► "chunk": a queue of the first n_action_steps actions │ "ensemble": TemporalEnsembler ──► action (7,)
```

A checkpoint folder (`save`, written at once by `dtlib.core.io.atomic_folder`) holds

| file | content |
|---|---|
| `policy.json` | registry name (= variant), `TDAPolicyConfig`, stage, preset, data digest, model / train configs |
| `model.safetensors` | every weight but the frozen trunks (RGB ResNets: rebuilt from seeds / `rgb_weights`) and W_φ |
|  | (the RGB world model's frozen ViT is in it where `dream_target` is "rgb" or "both") |
| `world_model.safetensors` | the frozen tactile ViT W_φ (the world model's `encoder.pt`), for the variants with touch |
| `processor.safetensors`, `processor.json` | the `Normalizer` (dataset statistics) |

`load(folder, preset=...)` refuses a folder of another variant (when called on a variant's class) or another
preset, naming what differs; `dtlib.policies.registry.load_policy` reads any of them by its registry name.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from dtlib.core.config import BaselineConfig, ModelConfig, TrainConfig, get_preset
from dtlib.core.io import atomic_folder
from dtlib.data.dataset import FIT_PHASE_KEY, to_command
from dtlib.models import losses
from dtlib.models.batch import CAMERAS, CLOCK_KEY, concat_batches, fit_offset
from dtlib.models.ensembling import TemporalEnsembler
from dtlib.models.tda import ThinkDreamAct
from dtlib.models.vit import ViT, from_config
from dtlib.policies.base import ACTION_DIM, Policy, PolicyConfig, check_action
from dtlib.policies.processor import Normalizer
from dtlib.policies.registry import read_policy_json, write_policy_json

VARIANTS = ("act", "act_tactile", "hsa_only", "dream_only", "full")
BASELINES = ("diffusion", "flow")  # the external baselines' action heads (dtlib.policies.baseline), trained alike
ORACLES = ("oracle",)  # ACT + the privileged in-hand offset: what perfect touch could give (dtlib.policies.oracle)
TRAINABLE = (*VARIANTS, *BASELINES, *ORACLES)  # what `dtlib.train.policy` trains
NO_TOUCH = ("act", *BASELINES, *ORACLES)  # built with ModelConfig.tactile = False
HSA_VARIANTS = ("hsa_only", "full")  # Stage 1 (and 2) add λ_HSA L_HSA
DREAM_VARIANTS = ("dream_only", "full")  # have a Stage 2
STAGE1_TWINS = {  # variants whose Stage 1 is the same run
    "act": ("act",), "act_tactile": ("act_tactile", "dream_only"), "dream_only": ("dream_only", "act_tactile"),
    "hsa_only": ("hsa_only", "full"), "full": ("full", "hsa_only")}
WEIGHTS = "model.safetensors"
WORLD_MODEL = "world_model.safetensors"
TERMS = ("loss", "l1", "kl", "hsa", "world", "fit")  # what compute_loss may return (hsa / world where the stage has
# them, fit with ModelConfig.fit_aux_weight > 0)
DEPLOYMENT_FIELDS = ("inference", "n_action_steps", "temporal_k", "ensemble_order",
                     "think_only")  # what `load(..., **overrides)` may change


def fit_phase_weights(batch: Mapping[str, Any], train_cfg: TrainConfig) -> torch.Tensor | None:
    """The (B, H) weights of L_action's chunk entries when `TrainConfig.fit_phase_weight` ≠ 1: that weight on the
    entries in the fit phase (``batch["action_in_fit"]``, `dtlib.data.phase`), 1 elsewhere; None at 1."""
    w = train_cfg.fit_phase_weight
    if w == 1.0:
        return None
    if not (math.isfinite(w) and w > 0):
        raise ValueError(f"fit_phase_weight must be a finite number > 0, got {w!r}")
    if FIT_PHASE_KEY not in batch:
        raise ValueError(f"fit_phase_weight {w} needs the batch's {FIT_PHASE_KEY!r} (EpisodeDataset(fit_phase_mm=...))")
    inside = torch.as_tensor(batch[FIT_PHASE_KEY]).bool()
    return 1.0 + (w - 1.0) * inside.float()


def stages(variant: str) -> tuple[int, ...]:
    """The training stages of `variant`: (1,) or (1, 2)."""
    check_variant(variant)
    return (1, 2) if variant in DREAM_VARIANTS else (1,)


def check_variant(variant: str) -> str:
    """`variant`, or a ValueError listing the valid ones."""
    if variant not in TRAINABLE:
        raise ValueError(f"variant must be one of {TRAINABLE}, got {variant!r}")
    return variant


def variant_class(variant: str) -> type[TDAPolicy]:
    """The policy class of a trainable `variant` (the baselines' modules are imported on first use)."""
    if check_variant(variant) in VARIANT_CLASSES:
        return VARIANT_CLASSES[variant]
    from dtlib.policies.registry import policy_class

    return policy_class(variant)


@dataclass(frozen=True)
class TDAPolicyConfig(PolicyConfig):
    """One of the study's five policies and how it acts (App. B "Inference"; LeRobot's ACT options)."""

    variant: Literal["act", "act_tactile", "hsa_only", "dream_only", "full", "diffusion", "flow",
                     "oracle"] = "full"  # which study row (table above; the baselines; the oracle)
    inference: Literal["chunk", "ensemble"] = "ensemble"  # execute a chunk's actions, or temporal ensembling (App. B)
    n_action_steps: int = 0  # actions executed per chunk in "chunk" mode (0: the whole chunk); 0 or 1 for "ensemble"
    temporal_k: float | None = None  # ensembling decay λ of w ∝ exp(−λ·age); None: the preset's ModelConfig.temporal_k
    ensemble_order: Literal["age", "act"] = "age"  # weight by age (paper) or by arrival (ACT's code)
    think_only: bool = False  # act on the THINK pass alone (the draft) even after Stage 2: what the dream adds at
    # inference (docs/TRAINING.md §42)

    def __post_init__(self) -> None:
        super().__post_init__()
        get_preset(self.preset)  # ValueError naming the valid presets
        if isinstance(self.n_action_steps, bool) or not isinstance(self.n_action_steps, int) or self.n_action_steps < 0:
            raise ValueError(f"n_action_steps must be an integer ≥ 0 (0: the whole chunk), got {self.n_action_steps!r}")
        if self.inference == "ensemble" and self.n_action_steps > 1:
            raise ValueError(f"n_action_steps must be 0 or 1 with inference='ensemble' (ensembling queries the model "
                             f"at every step), got {self.n_action_steps}")
        if self.temporal_k is not None and not (isinstance(self.temporal_k, (int, float))
                                                and math.isfinite(self.temporal_k) and self.temporal_k >= 0):
            raise ValueError(f"temporal_k must be a finite decay ≥ 0 or None, got {self.temporal_k!r}")


def _config_from(cls: type, data: Mapping[str, Any], where: str):
    """A frozen config dataclass from a stored dict (lists back to tuples); unknown fields are named."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} fields {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def rgb_world_vit(path: str | Path | None, model_cfg: ModelConfig, preset: str) -> ViT:
    """The frozen RGB world model of a `dream_target` other than "tactile": the ViT that
    `pretrain-world-model --modality rgb` trains (the tactile ViT's width and depth at
    `WorldModelConfig.rgb_image_hw`), with the weights of its ``encoder.pt`` (seeded when `path` is None: a checkpoint's
    stored weights replace them); ValueError naming the file when it is missing or of another size."""
    from dtlib.models.world_model import encoder_kwargs

    vit = ViT(**encoder_kwargs(model_cfg, get_preset(preset).world_model, "rgb"))
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"RGB world model encoder {path} does not exist")
        try:
            vit.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        except (RuntimeError, OSError, ValueError) as err:
            raise ValueError(f"RGB world model encoder {path} does not fit preset {preset!r}'s RGB world model "
                             f"(image {vit.image_hw}, width {vit.dim}): {err}") from err
    return vit.requires_grad_(False).eval()


def world_model_vit(path: str | Path, model_cfg: ModelConfig) -> ViT:
    """The frozen W_φ: the tactile ViT of `model_cfg` with the weights of a world model's ``encoder.pt`` (or of a
    policy folder's ``world_model.safetensors``); ValueError naming the file when it is missing or of another size."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"world model encoder {path} does not exist")
    vit = from_config(model_cfg)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        vit.load_state_dict(state)
    except (RuntimeError, OSError, ValueError) as err:
        raise ValueError(f"world model encoder {path} does not fit this preset's tactile ViT (tactile_dim="
                         f"{model_cfg.tactile_dim}, depth {model_cfg.tactile_depth}, image {model_cfg.tactile_image_hw}"
                         f", patch {model_cfg.tactile_patch}): {err}") from err
    return vit.requires_grad_(False).eval()


class TDAPolicy(Policy):
    """A `ThinkDreamAct` model behind the policy contract; one of `VARIANTS` (module docstring).

    Build one with `make_policy(variant, preset, **config_fields)` or `TDAPolicy.build(preset, variant=...)`;
    `model_cfg` / `train_cfg` replace the preset's (`tactile` is set from the variant), `world_model` is the
    frozen W_φ (default: the seeded tactile ViT), `normalizer` the dataset statistics `select_action` needs.
    """

    name: ClassVar[str] = ""  # set by the variant classes below

    def __init__(self, config: TDAPolicyConfig, *, model_cfg: ModelConfig | None = None,
                 train_cfg: TrainConfig | None = None, box_image_hw: tuple[int, int] | None = None,
                 world_model: ViT | None = None, normalizer: Normalizer | None = None, stage: int = 1,
                 baseline_cfg: BaselineConfig | None = None, world_model_rgb: ViT | None = None):
        if not isinstance(config, TDAPolicyConfig):
            raise ValueError(f"config must be a TDAPolicyConfig, got {type(config).__name__}")
        if self.name and config.variant != self.name:
            raise ValueError(f"config.variant must be {self.name!r} for {type(self).__name__}, got {config.variant!r}")
        preset = get_preset(config.preset)
        self.config = config
        self.variant = config.variant
        self.name = config.variant  # the registry name (instances of the base class too)
        self.model_cfg = replace(model_cfg or preset.model, tactile=config.variant not in NO_TOUCH,
                                 oracle_in_hand=config.variant in ORACLES)
        if self.model_cfg.oracle_fit and config.variant not in ORACLES:
            raise ValueError(f"model_cfg.oracle_fit needs a privileged variant ({', '.join(ORACLES)}): "
                             f"{config.variant!r} cannot read the object poses at deployment")
        target = getattr(self.model_cfg, "dream_target", "tactile")
        if target != "tactile" and config.variant in NO_TOUCH:
            raise ValueError(f"model_cfg.dream_target={target!r} is for the variants that dream: {config.variant!r} "
                             "has no touch and no Stage 2")
        if self.model_cfg.clock and config.variant in BASELINES:
            raise ValueError(f"model_cfg.clock is read by the ACT-family models only: {config.variant!r} has no "
                             "proprio token to add it to")
        if self.model_cfg.fit_aux_weight and config.variant in BASELINES:
            raise ValueError(f"model_cfg.fit_aux_weight is for the ACT-family models only: {config.variant!r} has no "
                             "proprio token for the fit head to read")
        self.baseline_cfg = baseline_cfg or preset.baselines
        self.train_cfg = train_cfg or preset.train
        self.box_image_hw = tuple(int(v) for v in (box_image_hw or preset.sim.image_hw))
        if config.n_action_steps > self.model_cfg.chunk:
            raise ValueError(f"n_action_steps must be ≤ the chunk length {self.model_cfg.chunk}, "
                             f"got {config.n_action_steps}")
        if world_model_rgb is None and getattr(self.model_cfg, "dream_target", "tactile") != "tactile":
            world_model_rgb = rgb_world_vit(None, self.model_cfg, config.preset)  # seeded; trained or loaded weights
        self.world_model_rgb = world_model_rgb
        self.model = self.build_model(world_model)
        self.normalizer = normalizer
        self.provenance: dict[str, Any] = {}  # data digest, world-model digest, steps … (written into policy.json)
        self.set_stage(stage)
        k = self.model_cfg.temporal_k if config.temporal_k is None else config.temporal_k
        self.ensembler = TemporalEnsembler(k, self.model_cfg.chunk, ACTION_DIM, config.ensemble_order)
        self.queue: collections.deque[np.ndarray] = collections.deque()
        self.steps = 0  # control steps observed since `reset`: the clock `ModelConfig.clock` reads

    def build_model(self, world_model: ViT | None) -> torch.nn.Module:
        """The trainable model (`self.model`): Think–Dream–Act here; the baselines build their own heads."""
        return ThinkDreamAct(self.model_cfg, world_model, self.world_model_rgb)

    # ------------------------------------------------------------------ what the variant does
    @property
    def touch(self) -> bool:
        """Whether the tactile streams are fed (all variants but `act`)."""
        return self.model_cfg.tactile

    @property
    def uses_hsa(self) -> bool:
        return self.variant in HSA_VARIANTS

    @property
    def dreams(self) -> bool:
        """Think–Dream–Act at every query: the dreaming variants after a Stage 2 that trained the dream
        (`TrainConfig.stage2_dream`), unless deployed `think_only`."""
        return (self.variant in DREAM_VARIANTS and self.stage == 2 and self.train_cfg.stage2_dream
                and not self.config.think_only)

    @property
    def n_action_steps(self) -> int:
        if self.config.inference == "ensemble":
            return 1
        return self.config.n_action_steps or self.model_cfg.chunk

    def set_stage(self, stage: int) -> None:
        """Train (and save) as `stage`: F_η trains only in Stage 2; a learned H_null only in Stage 1 (in Stage 2 it
        feeds the stop-gradient draft alone)."""
        if stage not in stages(self.variant):
            raise ValueError(f"stage must be one of {stages(self.variant)} for variant {self.variant!r}, got {stage!r}")
        self.stage = stage
        if stage == 1 and not hasattr(self.model, "forecaster"):  # a baseline: no F_η, no H_null
            return
        self.model.forecaster.requires_grad_(stage == 2 and self.train_cfg.stage2_dream)
        self.model.policy.null_dream.requires_grad_(bool(self.model_cfg.learned_null) and stage == 1)

    # ------------------------------------------------------------------ construction and checkpoints
    @classmethod
    def build(cls, preset: str, **overrides: Any) -> TDAPolicy:
        variant = overrides.pop("variant", cls.name or "full")
        if cls.name and variant != cls.name:
            raise ValueError(f"variant must be {cls.name!r} for {cls.__name__}, got {variant!r}")
        klass = variant_class(variant)
        kw = {k: overrides.pop(k) for k in ("model_cfg", "train_cfg", "box_image_hw", "world_model", "normalizer",
                                            "stage", "baseline_cfg", "world_model_rgb") if k in overrides}
        return klass(TDAPolicyConfig(preset=preset, variant=variant, **overrides), **kw)

    def frozen_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes not stored in `model.safetensors` (frozen, rebuilt or stored apart)."""
        out = ["policy.tactile.vit."]
        if self.model_cfg.rgb_frozen and not self.model_cfg.rgb_weights:  # seeded: rebuilt from the config
            out += [f"policy.rgb.{cam}.trunk." for cam in CAMERAS]  # (a weights file's trunk is stored, so a
            # checkpoint does not depend on that file being where it was at training time)
        return tuple(out)

    def weights(self) -> dict[str, torch.Tensor]:
        """The stored weights (`model.safetensors`): the state dict without `frozen_prefixes`."""
        skip = self.frozen_prefixes()
        return {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items() if not k.startswith(skip)}

    def policy_json(self) -> dict[str, Any]:
        return {"stage": self.stage, "preset": self.config.preset, "data_digest": self.provenance.get("data_digest"),
                "model": asdict(self.model_cfg), "train": asdict(self.train_cfg),
                "baselines": asdict(self.baseline_cfg),
                "box_image_hw": list(self.box_image_hw), "provenance": self.provenance}

    def write_into(self, folder: str | Path) -> Path:
        """Write the checkpoint files into an existing (temporary) folder; `save` makes it atomic."""
        from safetensors.torch import save_file

        folder = Path(folder)
        if self.normalizer is None:
            raise ValueError(f"policy {self.name!r} has no Normalizer: it cannot be saved before it has dataset "
                             "statistics (train it, or pass normalizer=...)")
        write_policy_json(folder, self.name, self.config.to_json(), self.policy_json())
        save_file(self.weights(), str(folder / WEIGHTS), metadata={"format": "pt"})
        if self.touch:
            vit = {k: v.detach().cpu().contiguous() for k, v in self.model.world_model.state_dict().items()}
            save_file(vit, str(folder / WORLD_MODEL), metadata={"format": "pt"})
        self.normalizer.save(folder)
        return folder

    def save(self, folder: str | Path) -> Path:
        with atomic_folder(folder) as tmp:
            self.write_into(tmp)
        return Path(folder)

    @classmethod
    def load(cls, folder: str | Path, preset: str | None = None, as_variant: str | None = None,
             **overrides: Any) -> TDAPolicy:
        """The policy saved in `folder`; ValueError when it holds another variant than this class's or was trained
        on another preset than `preset` (when given), naming both.

        `overrides`: deployment fields of `TDAPolicyConfig` (`inference`, `n_action_steps`, `temporal_k`,
        `ensemble_order`, `think_only`) to act differently from how it was saved. `as_variant`: load a Stage-1
        checkpoint as its twin (`STAGE1_TWINS`: `hsa_only` as `full`, `act_tactile` as `dream_only`), the start of
        Stage 2.
        """
        from safetensors.torch import load_file

        folder = Path(folder)
        data = read_policy_json(folder)
        where = f"{folder / 'policy.json'}"
        variant = data["policy"]
        if variant not in TRAINABLE:
            raise ValueError(f"{folder} holds policy {variant!r}, not one of the trainable policies {TRAINABLE}")
        if as_variant is not None and (as_variant not in STAGE1_TWINS[variant] or int(data.get("stage", 0)) != 1):
            raise ValueError(f"{folder} holds variant {variant!r} (stage {data.get('stage')}); only a Stage-1 "
                             f"checkpoint of one of {STAGE1_TWINS.get(as_variant, ())} loads as {as_variant!r}")
        target = as_variant or variant
        if cls.name and target != cls.name:
            raise ValueError(f"{folder} holds variant {variant!r}, not {cls.name!r}")
        if preset is not None and data.get("preset") != preset:
            raise ValueError(f"{folder} was trained on preset {data.get('preset')!r}, not {preset!r}")
        for key in ("model", "train", "stage", "box_image_hw"):
            if key not in data:
                raise ValueError(f"{where} has no {key!r}: it was not written by TDAPolicy.save")
        bad = sorted(set(overrides) - set(DEPLOYMENT_FIELDS))
        if bad:
            raise ValueError(f"overrides must be deployment fields {DEPLOYMENT_FIELDS}, got {bad}")
        config = replace(TDAPolicyConfig.from_json(data["config"], where=where), variant=target, **overrides)
        model_cfg = _config_from(ModelConfig, data["model"], where)
        train_cfg = _config_from(TrainConfig, data["train"], where)
        baseline_cfg = _config_from(BaselineConfig, data["baselines"], where) if "baselines" in data else None
        vit = world_model_vit(folder / WORLD_MODEL, model_cfg) if model_cfg.tactile else None
        # a trunk from a weights file is in model.safetensors: build it seeded, then load the stored weights
        policy = variant_class(target)(config, model_cfg=replace(model_cfg, rgb_weights=""), train_cfg=train_cfg,
                                       world_model=vit, box_image_hw=tuple(data["box_image_hw"]),
                                       normalizer=Normalizer.load(folder), stage=int(data["stage"]),
                                       baseline_cfg=baseline_cfg)
        policy.model_cfg = replace(policy.model_cfg, rgb_weights=model_cfg.rgb_weights)
        if not (folder / WEIGHTS).is_file():
            raise ValueError(f"policy folder {folder} has no {WEIGHTS}")
        state = load_file(str(folder / WEIGHTS))
        missing, unexpected = policy.model.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith(policy.frozen_prefixes())]
        if missing or unexpected:
            raise ValueError(f"{folder / WEIGHTS} does not match the model of {where}: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")
        policy.provenance = dict(data.get("provenance") or {})
        return policy

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: Mapping[str, Any], *, module: torch.nn.Module | None = None,
                     scale: Mapping[str, float] | None = None) -> dict[str, torch.Tensor]:
        """The current stage's loss terms: ``loss`` (the total), ``l1``, ``kl``, ``hsa`` (HSA variants), ``world``
        (Stage 2). `module`: the model to run (a `DistributedDataParallel` wrapper of `self.model`); `scale`: a
        factor per term that makes this process's term its share of a global batch split over processes
        (``{"l1": n_valid_here · world / n_valid_all, ...}``, `dtlib.train.policy`)."""
        model = self.model if module is None else module
        stage = self.stage
        if stage == 2 and not self.train_cfg.stage2_dream:  # the budget control: Stage 1's loss, Stage 2's schedule
            stage = 1
        self.model.policy.check(batch, actions=True, boxes=self.uses_hsa, future=stage == 2)
        out = model(batch, stage)
        enc = out.encoded
        s = dict(scale or {})
        terms = {"l1": losses.action_l1(out.actions, torch.as_tensor(batch["action"]).float(),
                                        torch.as_tensor(batch["action_is_pad"]),
                                        self.train_cfg.first_action_weight, fit_phase_weights(batch, self.train_cfg))
                 * s.get("l1", 1.0),
                 "kl": losses.kl_divergence(enc.mu, enc.logvar) * s.get("kl", 1.0)}
        tc = self.train_cfg
        hsa = torch.zeros((), device=terms["l1"].device)
        if self.uses_hsa:
            hsa = terms["hsa"] = self.model.hsa_terms(batch, enc, self.box_image_hw)["hsa"] * s.get("hsa", 1.0)
        if stage == 1:
            total = losses.stage1_loss(terms["l1"], terms["kl"], hsa, tc, self.model_cfg.kl_weight)
        else:
            valid = ~torch.as_tensor(batch["future/is_pad"]).bool() if "future/is_pad" in batch else None
            terms["world"] = losses.world_model_loss(out.dream, out.target, valid) * s.get("world", 1.0)
            total = losses.stage2_loss(terms["l1"], terms["kl"], hsa, terms["world"], tc, self.model_cfg.kl_weight)
        if self.model_cfg.fit_aux_weight > 0:  # the fit auxiliary (TRAINING §38): privileged labels, training only
            terms["fit"] = losses.fit_aux_loss(self.model.policy.fit_prediction(enc), fit_offset(batch))
            total = total + self.model_cfg.fit_aux_weight * terms["fit"]
        return {"loss": total, **terms}

    # ------------------------------------------------------------------ deployment
    def reset(self, context: Any | None = None) -> None:
        """New episode: empty the chunk queue and the ensembler, restart the clock (the privileged `context` is not
        read)."""
        self.queue.clear()
        self.ensembler.reset()
        self.steps = 0

    def observation_batch(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The observer's dict (one step, raw) → the model's batch of one (proprioception normalised)."""
        if self.normalizer is None:
            raise ValueError(f"policy {self.name!r} has no Normalizer: load a trained checkpoint or pass "
                             "normalizer=...")
        keys = [f"obs/{cam}" for cam in CAMERAS] + (["obs/tactile_rgb"] if self.touch else [])
        missing = [k for k in (*keys, "obs/joint_pos", "obs/gripper", "instruction") if k not in obs]
        if missing:
            raise ValueError(f"obs is missing {missing} (the observer returns images only with rendering on)")
        norm = self.normalizer.observation(obs)
        device = next(self.model.parameters()).device
        batch: dict[str, Any] = {k: torch.from_numpy(np.ascontiguousarray(obs[k]))[None].to(device) for k in keys}
        for key, shape in (("obs/joint_pos", (1, -1)), ("obs/gripper", (1,))):
            batch[key] = torch.as_tensor(np.asarray(norm[key], np.float32)).reshape(shape).to(device)
        if not isinstance(obs["instruction"], str):
            raise ValueError(f"obs['instruction'] must be a string, got {type(obs['instruction']).__name__}")
        batch["instruction"] = [obs["instruction"]]
        if self.model_cfg.clock:  # a stored step's own index (offline), else the policy's clock
            t = int(obs[CLOCK_KEY]) if CLOCK_KEY in obs else self.steps
            batch[CLOCK_KEY] = torch.tensor([t], dtype=torch.int64, device=device)
        return batch

    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The action chunk (H, 7) in dataset units for one observation (eval mode, no gradient, latent 0)."""
        return self.predict_chunks([obs])[0]

    def observations_batch(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """B observer dicts → one batch, each row exactly as `observation_batch` builds it."""
        return concat_batches([self.observation_batch(o) for o in observations])

    def chunks_of_batch(self, batch: Mapping[str, Any], dream: bool | None = None) -> np.ndarray:
        """The action chunks (B, H, 7) in dataset units of a batch: eval mode, no gradient, CVAE latent 0,
        Think–Dream–Act for the variants that dream, one pass with H_null otherwise (`dream=False`: the THINK
        pass alone, the draft, whatever the variant)."""
        self.model.eval()
        with torch.no_grad():
            chunks = self.model.act(batch, dream=self.dreams if dream is None else dream)
        return np.asarray(self.normalizer.action(chunks.double().cpu().numpy()), np.float64)

    def predict_chunks(self, observations: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """The action chunks (B, H, 7) in dataset units of B observations in one model pass (batched evaluation);
        each row is `predict_chunk` of its observation up to float rounding."""
        return self.chunks_of_batch(self.observations_batch(observations))

    def needs_chunk(self) -> bool:
        """Whether this control step's action needs a model query: every step when ensembling, else when the
        chunk queue is empty."""
        return self.config.inference == "ensemble" or not self.queue

    def act_on_chunk(self, chunk: np.ndarray | None, obs: Mapping[str, Any] | None = None) -> np.ndarray:
        """This step's action from a freshly predicted `chunk` (when `needs_chunk`), else (None) from the queue.

        A chunk holds the model's action targets (`ModelConfig.action_targets`); with ``"absolute"`` ones the
        step's observation `obs` is needed to turn the target into the Δ-pose from the flange pose measured now
        (`dtlib.data.dataset.to_command`)."""
        if chunk is not None:
            if self.config.inference == "ensemble":
                return self.command(self.ensembler.step(chunk), obs)
            self.queue.extend(chunk[: self.n_action_steps])
        if not self.queue:
            raise ValueError(f"policy {self.name!r}: act_on_chunk(None) with an empty queue (call needs_chunk first)")
        return self.command(self.queue.popleft(), obs)

    def command(self, target: np.ndarray, obs: Mapping[str, Any] | None) -> np.ndarray:
        """The twin's action (7,) for one predicted target (module docstring of `dtlib.data.dataset`)."""
        mode = self.model_cfg.action_targets
        if mode == "delta":
            return check_action(target, self.name)
        if obs is None or "obs/ee_pose" not in obs:
            raise ValueError(f"policy {self.name!r} predicts {mode} action targets: act_on_chunk needs the step's "
                             "observation with 'obs/ee_pose' to turn them into a Δ-pose")
        return check_action(to_command(target, obs["obs/ee_pose"], mode), self.name)

    def predict_chunks_for(self, forks: Sequence[TDAPolicy], observations: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """The chunks (B, H, 7) of `forks` (forks of this policy) for their `observations`, in one pass. Each row is
        built by its own fork (`observation_batch`), so what a fork keeps per episode (the oracle's privileged
        context, the baselines' t−1) enters its row."""
        return self.chunks_of_batch(self.forks_batch(forks, observations))

    @staticmethod
    def forks_batch(forks: Sequence[TDAPolicy], observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """One batch of each fork's `observation_batch` of its observation."""
        return concat_batches([f.observation_batch(o) for f, o in zip(forks, observations, strict=True)])

    def observe(self, obs: Mapping[str, Any]) -> None:
        """Called with every control step's observation after its action (a model with memory keeps it); the
        clock advances."""
        self.steps += 1

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        action = self.act_on_chunk(self.predict_chunk(obs) if self.needs_chunk() else None, obs)
        self.observe(obs)
        return action

    def fork(self) -> TDAPolicy:
        """The same policy (shared model, normaliser and config) with its own chunk queue and ensembler."""
        twin = copy.copy(self)
        twin.queue = collections.deque()
        twin.steps = 0
        twin.ensembler = copy.deepcopy(self.ensembler)
        twin.ensembler.reset()
        return twin


class ActPolicy(TDAPolicy):
    """ACT (Zhao et al. 2023): TPV + wrist RGB, proprioception and language; no touch."""

    name: ClassVar[str] = "act"


class ActTactilePolicy(TDAPolicy):
    """ACT + the two tactile token streams; no HSA, no dream (`dream_only`'s Stage 1)."""

    name: ClassVar[str] = "act_tactile"


class HsaOnlyPolicy(TDAPolicy):
    """Stage 1 with L_action + λ_HSA L_HSA, H_null at inference (`full`'s Stage 1)."""

    name: ClassVar[str] = "hsa_only"


class DreamOnlyPolicy(TDAPolicy):
    """Stage 1 without L_HSA, then Stage 2: Think–Dream–Act without spatial alignment."""

    name: ClassVar[str] = "dream_only"


class FullPolicy(TDAPolicy):
    """DreamTacVLA: Stage 1 with HSA, then Stage 2 (Think–Dream–Act)."""

    name: ClassVar[str] = "full"


VARIANT_CLASSES: dict[str, type[TDAPolicy]] = {c.name: c for c in (ActPolicy, ActTactilePolicy, HsaOnlyPolicy,
                                                                   DreamOnlyPolicy, FullPolicy)}

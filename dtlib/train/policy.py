"""Training the study's policies: Stage 1 and Stage 2 of Alg. 1 (§3.1–3.2, App. B), resumable, on one or N processes.

```
 Stage 1 (every variant)                                 Stage 2 (dream_only, full)
 episodes ─► EpisodeDataset (train / val episodes, split_indices) ─► frozen-encoder tokens (TokenCache, built once)
          ─► TDAPolicy.compute_loss: L_action + β_KL KL           load the Stage-1 `best` weights (its own run, or
                                     (+ λ_HSA L_HSA: hsa_only,     --init RUN of the twin: hsa_only → full,
                                      full)                        act_tactile → dream_only) and the frozen W_φ;
          ─► AdamW (policy lr, encoder lr), warm-up + cosine,     + λ_W L_W of F_η; the action loss is the
             gradient clipping                                     dream-conditioned final's; the draft is sg(·)
```

* Frozen encoders: the RGB trunks and the tactile ViT W_φ (the world model's `encoder.pt`, `dtlib.train.world_model`)
  run once per frame into `dtlib.models.token_cache`; a step trains the projections, adapters, transformer and
  (Stage 2) F_η. Variants with touch use W_φ in both stages (it is the tactile encoder, §3.1.3: "throughout all
  subsequent training stages W_φ remains frozen"). `act` never reads touch and needs no world model; when one
  is there it is loaded all the same, so that every variant shares one token cache (its tactile tokens unused).
* Optimiser (`dtlib.train.schedules`): AdamW, `TrainConfig.lr` for the policy, `TrainConfig.lr_encoder` for the
  trainable encoder parts (`policy.rgb.*` projections, `policy.tactile.*` adapters and pooling); linear warm-up
  over `TrainerOptions.warmup_fraction` of the stage, cosine to 10 %; gradient-norm clipping. Stage 2 fine-tunes
  the Stage-1 weights at `STAGE2_FINETUNE` (10 %) of those rates, where Stage 1's cosine ended, and trains what
  is new at `lr`: F_η and the dream token's projection. That projection starts at zero: Stage 1 fed it only
  H_null = 0, so its weight was still its random initialisation, and the first dream then entered the decoder as
  a large random token. Zeroed, a_final = a_draft at Stage 2's first step, and the dream enters only as fast as
  it helps (ControlNet's zero-initialised layers do the same). On the cpu preset the random projection at the
  full rate cost `dream_only` 0.19 of held-out ℓ1 within 80 steps (1.81 against its Stage-1 weights' 1.62 on
  the same samples), the zeroed one at 10 % cost 0.02 (docs/TRAINING.md).
* Precision: `TrainConfig.precision` "bf16" runs each step's forward pass under bfloat16 autocast
  (`dtlib.train.precision`: weights, gradients and AdamW state stay float32); validation is float32 either way.
  "auto" (the cpu preset's) is resolved to "bf16" or "fp32" by the device before the recipe is recorded.
* Validation: every `val_every` steps (and at the end) the total loss of a fixed, seeded subset of held-out
  episodes' samples in eval mode; the lowest gives `best/`, every validation rewrites `last/`. Both stages score
  the same subset. It used to be drawn per stage, and the Stage-1 weights of `act_tactile` scored 1.30 on Stage
  1's subset and 1.62 on Stage 2's: a difference of samples, which we had read as Stage 2 "making things worse".
* Run folder: ``RUN/stage<k>/{log.csv, best/, last/}``; `best` and `last` are policy folders
  (`dtlib.policies.tda`, `load_policy`), `last` also holds ``trainer.pt`` (optimiser, sampler position, step,
  history, recipe). `log.csv` has a row per step (``split=train``) and per validation (``split=val``) with every
  loss term; a tqdm bar shows them.
* Resumable and exact: the sampler position, the optimiser and the weights are checkpointed; the randomness of
  step k (CVAE draw, dropout) is a pure function of (seed, stage, k), so a killed run resumes from `last/` and
  reproduces the uninterrupted losses exactly. A checkpoint of another recipe (`recipe`: data digest, world
  model, every config field except the step count) is refused with the differing fields named
  (`dtlib.train.checkpoint.changed_fields`); extending a finished stage with more steps is allowed.
* Scale-out: under ``torchrun --nproc_per_node N -m dtlib train ...`` the ranks join one process group (gloo
  on CPU, nccl with CUDA); the global batch of step k is the same for any N (seeded epoch permutations, like
  `DistributedSampler`), rank r trains on its slice of batch / N samples, and DDP all-reduces the gradients.
  Each rank's ℓ1 and L_W are rescaled by its share of the valid (non-padded) rows, so the N-process run
  follows the 1-process run of the same global batch up to float rounding — except where a loss couples the
  samples of a batch (HSA's in-batch negatives are per rank) or dropout is on (masks are drawn per rank).

CLI: ``python -m dtlib train --variant V --preset P --data MANIFEST --out RUN [--stage 1|2] [--steps N]
[--fresh] [--init RUN] [--world-model DIR] [--dream-target T --world-model-rgb DIR] [--precision bf16]
[--val-every K]``. `ensure_policies(preset)` runs those commands for the
variants still missing (``data/<preset>/policies/<variant>``, the hybrid dataset, the tactile world model), and
`initial_policy` rebuilds a run's Stage-1 starting point.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from dtlib.core.config import Preset, TrainConfig, gel_model, get_preset
from dtlib.core.host import host_info
from dtlib.core.io import atomic_folder, write_text_atomic
from dtlib.data.dataset import EpisodeDataset
from dtlib.data.phase import FIT_PHASE_MM
from dtlib.models.batch import CAMERAS, FIT_KEY, IN_HAND_KEY
from dtlib.models.diffusion import as_previous
from dtlib.models.encoders import FULL_FRAME, feature_stats, torch_threads
from dtlib.models.token_cache import TokenCache, build_token_cache, cache_dir_for
from dtlib.models.world_model import ENCODER
from dtlib.policies.processor import Normalizer
from dtlib.policies.registry import read_policy_json
from dtlib.policies.tda import (
    BASELINES,
    NO_TOUCH,
    ORACLES,
    STAGE1_TWINS,
    TERMS,
    TRAINABLE,
    VARIANTS,
    WEIGHTS,
    TDAPolicy,
    TDAPolicyConfig,
    check_variant,
    file_digest,
    rgb_world_vit,
    stages,
    variant_class,
    world_model_vit,
)
from dtlib.train.checkpoint import as_stored, changed_fields
from dtlib.train.precision import autocast, check_precision, resolve_precision
from dtlib.train.schedules import adamw, warmup_cosine

TRAINER_STATE = "trainer.pt"
SNAPSHOTS = "snapshots"  # <stage folder>/snapshots/step_<k>: policy folders every `TrainerOptions.snapshot_every`
LOG = "log.csv"
LOG_COLUMNS = ("step", "split", "lr", *TERMS, "grad_norm", "wall_s")
ENCODER_PREFIXES = ("policy.rgb.", "policy.tactile.")  # trainable parts of E_ψ: lr_encoder
STAGE2_NEW = ("forecaster.", "policy.dream_proj.")  # new in Stage 2 (F_η, the dream's projection): the full rate
STAGE2_FINETUNE = 0.1  # Stage 2 fine-tunes the Stage-1 weights at this share of their rates: Stage 1's cosine floor


class NonFiniteLossError(FloatingPointError):
    """A training loss became NaN or infinite; the run stopped before the optimiser step."""


@dataclass(frozen=True)
class TrainerOptions:
    """How a stage is run beyond `TrainConfig` (ours; LeRobot's ACT defaults where it has them)."""

    warmup_fraction: float = 0.05  # linear warm-up over this fraction of a stage's steps, then cosine to 10 %
    grad_clip: float = 10.0  # gradient-norm clip (LeRobot's ACT default); 0 = off
    val_fraction: float = 0.1  # episodes per task held out for validation (`split_indices`)
    val_every: int = 0  # steps between validations and `last` checkpoints; 0 = a tenth of the stage's steps
    val_batches: int = 8  # batches of `batch_size` held-out samples per validation (a fixed, seeded subset)
    snapshot_every: int = 0  # steps between policy snapshots ``<stage>/snapshots/step_<k>`` (success vs steps); 0 = off

    def __post_init__(self) -> None:
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ValueError(f"warmup_fraction must lie in [0, 1), got {self.warmup_fraction}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise ValueError(f"grad_clip must be a finite norm ≥ 0 (0: off), got {self.grad_clip}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
        if self.snapshot_every < 0:
            raise ValueError(f"snapshot_every must be ≥ 0 (0: off), got {self.snapshot_every}")
        if self.val_every < 0 or self.val_batches < 1:
            raise ValueError(f"val_every must be ≥ 0 and val_batches ≥ 1, got {self.val_every}, {self.val_batches}")


# ---------------------------------------------------------------------------------------------- inputs
def trainer_split(files: Sequence[Path], preset: Preset, val_fraction: float = TrainerOptions.val_fraction
                  ) -> dict[str, list[Path]]:
    """The trainer's ``train`` / ``val`` episode files of `files` (`EpisodeDataset`'s split, as `train_policy`
    draws it), for work that must hold out exactly the policies' validation episodes."""
    return {s: [Path(f) for f in EpisodeDataset(files, preset, split=s, val_fraction=val_fraction,
                                                images=False).files] for s in ("train", "val")}


def data_digest(files: Sequence[str | os.PathLike]) -> str:
    """SHA-256 over the sorted episode files (engine/task/name) and their sizes: which episodes a run saw."""
    h = hashlib.sha256()
    rows = sorted((Path(f).parent.parent.name, Path(f).parent.name, Path(f).name, Path(f).stat().st_size)
                  for f in files)
    for row in rows:
        h.update("\t".join(map(str, row)).encode() + b"\n")
    return h.hexdigest()


def check_episodes(files: Sequence[Path], preset: Preset, data: Any) -> str:
    """Refuse episodes of another preset (or schema version: `open_episode` names the file and the version) and a
    mix of gel models; return the episodes' gel model (`dtlib.core.config.GEL_MODELS`), which the policy records
    and is evaluated with (`dtlib.eval.closed_loop.deployed_preset`)."""
    from dtlib.data.episode import open_episode

    gels: dict[str, Path] = {}
    for f in files:
        with open_episode(f) as ep:
            got = ep.attrs.get("preset")
            gels.setdefault(gel_model(ep.attrs), f)
        if got != preset.name:
            raise ValueError(f"data {data} holds episodes of preset {got!r} (first: {f}), not {preset.name!r}: "
                             f"make them with `python -m dtlib generate --preset {preset.name} ...`")
    if len(gels) > 1:
        raise ValueError(f"data {data} mixes episodes of the gel models {sorted(gels)} (e.g. "
                         f"{', '.join(f'{g}: {f}' for g, f in sorted(gels.items()))}): train on one")
    return next(iter(gels), "kinematic")


def world_model_file(world_model: str | os.PathLike | None, preset: Preset, data: Any) -> Path:
    """The `encoder.pt` of a world-model run folder (default ``data/<preset>/world_model_tactile``) or file;
    ValueError naming the command that makes it when it is missing."""
    from dtlib.core.paths import data_dir

    folder = Path(world_model) if world_model is not None else data_dir(preset.name) / "world_model_tactile"
    path = folder if folder.suffix == ".pt" else folder / ENCODER
    if not path.is_file():
        out = path.parent
        raise ValueError(f"no tactile world model at {path}: the variants with touch use its frozen encoder W_φ; "
                         f"make it with `python -m dtlib pretrain-world-model --preset {preset.name} --data {data} "
                         f"--out {out}` (or pass --world-model DIR)")
    return path


def world_model_rgb_file(world_model_rgb: str | os.PathLike | None, preset: Preset, data: Any) -> Path:
    """The `encoder.pt` of an RGB world-model run folder (default ``data/<preset>/world_model_rgb``) or file, which
    a `dream_target` of "rgb" or "both" dreams; ValueError naming the command that makes it when it is missing."""
    from dtlib.core.paths import data_dir

    folder = Path(world_model_rgb) if world_model_rgb is not None else data_dir(preset.name) / "world_model_rgb"
    path = folder if folder.suffix == ".pt" else folder / ENCODER
    if not path.is_file():
        raise ValueError(f"no RGB world model at {path}: dream_target={preset.model.dream_target!r} dreams its "
                         f"latents; make it with `python -m dtlib pretrain-world-model --preset {preset.name} --data "
                         f"{data} --out {path.parent} --modality rgb` (or pass --world-model-rgb DIR)")
    return path


def resolve_init(init: str | os.PathLike) -> Path:
    """The Stage-1 policy folder of `init`: a policy folder itself, or a run folder's ``stage1/best``."""
    init = Path(init)
    for cand in (init, init / "stage1" / "best"):
        if (cand / "policy.json").is_file():
            return cand
    raise ValueError(f"init {init} is neither a policy folder nor a run folder with stage1/best/policy.json")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# fields added after runs were recorded, with the value those runs had: recorded only when they differ from it, so
# that the earlier runs still resume
LATER_MODEL_FIELDS = {"oracle_fit": False, "wrist_crop": FULL_FRAME, "dream_target": "tactile", "clock": False,
                      "fit_aux_weight": 0.0}
LATER_TRAIN_FIELDS = {"first_action_weight": 1.0, "precision": "fp32", "fit_phase_weight": 1.0, "stage2_dream": True}
STAGE2_ONLY = ("train.stage2_dream",)  # training fields Stage 1 never reads: a Stage-1 init may differ in them


def without_defaults(config: dict, later: dict) -> dict:
    """`config` without the fields of `later` (name → default) that hold their default: a recipe recorded before
    those fields existed still matches."""
    return {k: v for k, v in config.items() if k not in later or v != later[k]}


def _model_recipe(preset: Preset, variant: str) -> dict:
    """The model config a variant trains with. `oracle_in_hand` is recorded for the oracle only, so that the runs of
    every other variant recorded before the field existed still resume (it is False for them); likewise the
    `LATER_MODEL_FIELDS` only when they differ from their defaults."""
    model = asdict(replace(preset.model, tactile=variant not in NO_TOUCH, oracle_in_hand=variant in ORACLES))
    if variant not in ORACLES:
        del model["oracle_in_hand"]
    return without_defaults(model, LATER_MODEL_FIELDS)


def _train_recipe(preset: Preset) -> dict:
    """The training config as recorded; the `LATER_TRAIN_FIELDS` only when they differ from their defaults."""
    return without_defaults(asdict(preset.train), LATER_TRAIN_FIELDS)


def recipe(variant: str, preset: Preset, stage: int, steps: int, options: TrainerOptions, digest: str,
           world_digest: str | None, init_digest: str | None = None, world_rgb_digest: str | None = None) -> dict:
    """Everything a resumed run must share with the run that wrote its checkpoint (flat, JSON-compatible):
    variant, stage, preset, data digest, W_φ's digest (variants with touch), the Stage-1 weights' digest
    (Stage 2), the policy, model, training and trainer configs. Computed before any model is built."""
    config = TDAPolicyConfig(preset=preset.name, variant=variant)
    return as_stored(_flat({"variant": variant, "stage": stage, "steps": steps, "preset": preset.name,
                            "data_digest": digest,
                            "world_model_digest": world_digest if variant not in NO_TOUCH else None,
                            "init_digest": init_digest, "policy": config.to_json(),
                            **({"world_model_rgb_digest": world_rgb_digest} if world_rgb_digest else {}),
                            **({"rgb_weights_digest": file_digest(preset.model.rgb_weights)} if preset.model.rgb_weights
                               else {}),
                            "model": _model_recipe(preset, variant),
                            **({"baselines": asdict(preset.baselines)} if variant in BASELINES else {}),
                            "train": _train_recipe(preset),
                            "trainer": {k: v for k, v in asdict(options).items() if k != "snapshot_every"},
                            "box_image_hw": list(preset.sim.image_hw),
                            **({"stage2_finetune": STAGE2_FINETUNE, "stage2_dream_proj": "zero"} if stage == 2
                               else {})}))


# ---------------------------------------------------------------------------------------------- sampling
class GlobalBatchSampler:
    """Global batches of sample indices from seeded epoch permutations (`DistributedSampler`'s scheme, resumable).

    The global batch of step k does not depend on the number of processes; rank r of N takes the slice
    ``[r·B/N, (r+1)·B/N)``. `position` (samples drawn so far) is the whole state.
    """

    def __init__(self, n: int, batch_size: int, seed: int):
        if n < 1:
            raise ValueError("the training split holds no samples")
        self.n, self.batch_size, self.seed, self.position = int(n), int(batch_size), int(seed), 0
        self._perm: tuple[int, np.ndarray] | None = None

    def permutation(self, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != epoch:
            self._perm = (epoch, np.random.default_rng([self.seed, epoch]).permutation(self.n))
        return self._perm[1]

    def next(self) -> np.ndarray:
        out = []
        while len(out) < self.batch_size:
            epoch, offset = divmod(self.position, self.n)
            take = min(self.batch_size - len(out), self.n - offset)
            out.extend(self.permutation(epoch)[offset:offset + take].tolist())
            self.position += take
        return np.asarray(out, dtype=np.int64)


def step_seed(seed: int, stage: int, step: int, rank: int = 0) -> int:
    """The torch seed of one step on one rank (dropout): a pure function, so resumed runs repeat it."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{stage}/{step}/{rank}".encode()).digest()[:8], "little") >> 1


def cvae_noise(seed: int, stage: int, step: int, batch_size: int, latent: int) -> torch.Tensor:
    """The CVAE's N(0, I) draws of one global batch (B, latent), the same for any number of processes."""
    g = torch.Generator().manual_seed(step_seed(seed, stage, step, rank=-1))
    return torch.randn(batch_size, latent, generator=g)


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def set_rgb_feature_stats(policy: TDAPolicy, cache: TokenCache, files: Sequence[Path]) -> None:
    """Each camera's feature standardisation (`dtlib.models.encoders.feature_stats`) from the cached features of
    the training episodes `files`: a pass over the cache, no image is read."""
    for cam in CAMERAS:
        mean, std = feature_stats([cache.episode(f, cam) for f in files])
        policy.model.policy.rgb[cam].set_feature_stats(mean, std)


def _history(policy: TDAPolicy) -> int:
    return int(getattr(policy, "history_steps", 0))


def make_batch(dataset: EpisodeDataset, cache: TokenCache, indices: np.ndarray, dream_horizon: int,
               history: int = 0) -> dict:
    """Samples `indices` of `dataset`, collated, with the cached frozen tokens in place of the images; with
    `history` = 1 also step t−1's observation under ``prev/`` (Diffusion Policy's two observation steps)."""
    batch = cache.attach(default_collate([dataset[int(i)] for i in indices]), dataset.files, dream_horizon)
    if history:
        prev = cache.attach(default_collate([dataset[int(i)] for i in dataset.previous(indices, history)]),
                            dataset.files)
        batch.update(as_previous(prev))
    return batch


# ---------------------------------------------------------------------------------------------- optimiser
def make_optimizer(policy: TDAPolicy, train, finetune: float = 1.0) -> torch.optim.Optimizer:
    """AdamW over the trainable parameters: `lr_encoder` for E_ψ's trainable parts, `lr` for the rest, both times
    `finetune` (Stage 2: `STAGE2_FINETUNE`), and `lr` for what Stage 2 adds (`STAGE2_NEW`: F_η and the dream's
    projection, which Stage 1 never fed a non-zero input)."""
    if not (isinstance(finetune, (int, float)) and 0.0 < finetune <= 1.0):
        raise ValueError(f"finetune must be a share of the learning rates in (0, 1], got {finetune!r}")
    named = [(n, p) for n, p in policy.model.named_parameters() if p.requires_grad]
    enc = [p for n, p in named if n.startswith(ENCODER_PREFIXES)]
    new = [p for n, p in named if n.startswith(STAGE2_NEW)]
    rest = [p for n, p in named if not n.startswith((*ENCODER_PREFIXES, *STAGE2_NEW))]
    opt = adamw(rest, train.lr * finetune, train.weight_decay)
    for params, lr in ((enc, train.lr_encoder * finetune), (new, train.lr)):
        if params:
            for group in adamw(params, lr, train.weight_decay).param_groups:
                opt.add_param_group(group)
    for group in opt.param_groups:
        group["peak_lr"] = group["lr"]
    return opt


# ---------------------------------------------------------------------------------------------- the run
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def on(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.on:
            torch.distributed.barrier()


def _dist(device: str | None) -> _Dist:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        if torch.distributed.get_backend() == "nccl":
            local = int(os.environ.get("LOCAL_RANK", rank % max(torch.cuda.device_count(), 1)))
            torch.cuda.set_device(local)
            return _Dist(rank, world, torch.device("cuda", local))
        return _Dist(rank, world, torch.device(device or "cpu"))
    return _Dist(0, 1, torch.device(device or "cpu"))


class _Log:
    """`log.csv` of a stage: a row per step and per validation (rank 0 only)."""

    def __init__(self, path: Path, history: list[dict], enabled: bool):
        self.path, self.enabled = path, enabled
        if enabled:  # rewritten from the checkpoint's history: rows of steps after it are dropped
            buf = io.StringIO()
            writer = csv.DictWriter(buf, LOG_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(history)
            write_text_atomic(path, buf.getvalue())

    def append(self, row: dict) -> None:
        if self.enabled:
            with open(self.path, "a", newline="") as fh:
                csv.DictWriter(fh, LOG_COLUMNS, extrasaction="ignore").writerow(row)


def _terms_row(values: torch.Tensor, names: list[str]) -> dict:
    return {k: float(v) for k, v in zip(names, values.tolist(), strict=True)}


def _validate(policy: TDAPolicy, dataset: EpisodeDataset, cache: TokenCache, indices: np.ndarray,
              batch_size: int, device: torch.device) -> dict[str, float]:
    """Mean loss terms over the validation samples (eval mode: no dropout, CVAE latent = μ; float32 whatever
    `TrainConfig.precision`, so that runs of either precision compare and pick `best` alike)."""
    sums: dict[str, float] = {}
    policy.model.eval()
    try:
        with torch.no_grad():
            for i in range(0, len(indices), batch_size):
                chunk = indices[i:i + batch_size]
                batch = _to(make_batch(dataset, cache, chunk, policy.model_cfg.dream_horizon, _history(policy)), device)
                for k, v in policy.compute_loss(batch).items():
                    sums[k] = sums.get(k, 0.0) + float(v) * len(chunk)
    finally:
        policy.model.train()
    return {k: v / len(indices) for k, v in sums.items()}


def _stage1_policy(variant: str, preset: Preset, world_path: Path | None,
                   world_rgb_path: Path | None = None) -> TDAPolicy:
    """A fresh Stage-1 policy, seeded by `TrainConfig.seed`, with W_φ from `world_path` (when given) and the RGB
    world model from `world_rgb_path` (a `dream_target` other than "tactile")."""
    vit = world_model_vit(world_path, preset.model) if world_path is not None else None
    extra = ({"world_model_rgb": rgb_world_vit(world_rgb_path, preset.model, preset.name)}
             if world_rgb_path is not None else {})
    torch.manual_seed(preset.train.seed)
    return variant_class(variant).build(preset.name, model_cfg=preset.model, train_cfg=preset.train,
                                        box_image_hw=preset.sim.image_hw, world_model=vit,
                                        baseline_cfg=preset.baselines, **extra)


def stage2_start(init: str | os.PathLike, variant: str, train_cfg: TrainConfig | None = None) -> TDAPolicy:
    """Stage 2's starting point: the Stage-1 policy folder `init` as `variant` in Stage 2, with the dream token's
    projection zeroed (Stage 1 fed it only H_null = 0, so its weight was still random: module docstring). Its
    final action then equals its draft until Stage 2 trains the projection. `train_cfg`: Stage 2's training
    config (`check_init` has made sure it differs from the Stage-1 one only in `STAGE2_ONLY` fields)."""
    policy = TDAPolicy.load(init, as_variant=variant)
    if train_cfg is not None:
        policy.train_cfg = train_cfg
    policy.set_stage(2)
    with torch.no_grad():
        policy.model.policy.dream_proj.weight.zero_()
    return policy


def check_init(variant: str, init: Path, want: dict) -> None:
    """Refuse a Stage-1 folder `init` that is not the Stage 1 `variant` would run itself (recipe `want`), naming
    what differs: another variant than its twins, another stage, data, world model or config."""
    data = read_policy_json(init)
    if data["policy"] not in STAGE1_TWINS[variant]:
        raise ValueError(f"init {init} holds variant {data['policy']!r}; Stage 2 of {variant!r} starts from the "
                         f"Stage 1 of one of {STAGE1_TWINS[variant]}")
    if data.get("stage") != 1:
        raise ValueError(f"init {init} is a Stage-{data.get('stage')} checkpoint; Stage 2 starts from a Stage-1 one")
    have = (data.get("provenance") or {}).get("recipe")
    if have is None:
        raise ValueError(f"init {init} has no training recipe in policy.json: it was not written by train_policy")
    diff = changed_fields(have, want, ignore=("variant", "policy.variant", "steps", *STAGE2_ONLY))
    if diff:
        raise ValueError(f"init {init} was trained with another Stage-1 recipe than {variant!r} would use ({diff})")


def _run_stage(variant: str, preset: Preset, files: list[Path], digest: str, out: Path, stage: int, steps: int,
               world_path: Path | None, init: Path | None, options: TrainerOptions, fresh: bool,
               cache_root: Path | None, progress: bool, dist: _Dist, world_rgb_path: Path | None = None,
               gel: str = "kinematic") -> dict:
    from tqdm.auto import tqdm

    tc = preset.train
    if tc.batch_size % dist.world:
        raise ValueError(f"batch_size {tc.batch_size} must be divisible by the number of processes {dist.world}")
    if steps < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps}")
    world_digest = file_digest(world_path) if world_path is not None else None
    rgb_digest = file_digest(world_rgb_path) if world_rgb_path is not None else None
    init_digest = None
    if stage == 2:
        check_init(variant, init, recipe(variant, preset, 1, 0, options, digest, world_digest,
                                         world_rgb_digest=rgb_digest))
        init_digest = file_digest(init / WEIGHTS)
    now = recipe(variant, preset, stage, steps, options, digest, world_digest, init_digest, rgb_digest)

    # resume (or start over) before building anything
    last, best = out / "last", out / "best"
    if fresh and dist.rank == 0 and out.exists():
        shutil.rmtree(out)
    dist.barrier()
    state = None
    if (last / TRAINER_STATE).is_file():
        state = torch.load(last / TRAINER_STATE, map_location="cpu", weights_only=False)
        diff = changed_fields(state["recipe"], now, ignore=("steps",))
        if diff:
            raise ValueError(f"checkpoint {last} was trained with another recipe ({diff}); delete {out} or pass "
                             f"--fresh to start over")
        if state["step"] >= steps and (best / WEIGHTS).is_file():  # finished: nothing to read or build
            return {"stage": stage, "steps": state["step"], "history": state["history"], "best": best, "last": last,
                    "best_val": state["best_val"], "samples_per_s": float("nan"), "policy": TDAPolicy.load(best)}
    if stage == 1:
        policy = _stage1_policy(variant, preset, world_path, world_rgb_path)
    else:  # the Stage-1 weights, statistics and W_φ, as this variant
        policy = stage2_start(init, variant, preset.train)

    # data: train / val episodes, statistics (Stage 2: the Stage-1 ones), frozen tokens
    stats = policy.normalizer.stats if policy.normalizer is not None else None
    extra = (IN_HAND_KEY,) if variant in ORACLES else ()  # the oracle reads the privileged in-hand offset
    if policy.model_cfg.oracle_fit or policy.model_cfg.fit_aux_weight > 0:  # … and, as the perception oracle or
        extra = (*extra, FIT_KEY)  # the fit auxiliary's labels (TRAINING §38), the object poses
    phase = FIT_PHASE_MM if tc.fit_phase_weight != 1.0 else None  # L_action weighs the fit phase's entries
    train_ds = EpisodeDataset(files, preset, split="train", val_fraction=options.val_fraction, stats=stats,
                              images=False, extra_keys=extra, fit_phase_mm=phase)  # the token cache: no frames
    val_ds = EpisodeDataset(files, preset, split="val", val_fraction=options.val_fraction, stats=train_ds.stats,
                            images=False, extra_keys=extra, fit_phase_mm=phase)
    if policy.normalizer is None:
        policy.normalizer = Normalizer(train_ds.stats)
    encoders = policy.model.policy
    if dist.rank == 0:
        folder = build_token_cache(files, encoders, cache_root, progress=progress)
    dist.barrier()
    cache = TokenCache(folder if dist.rank == 0 else cache_dir_for(files, encoders, cache_root))
    if stage == 1 and policy.model_cfg.rgb_feature_norm:  # Stage 2 keeps the Stage-1 statistics (in the weights)
        set_rgb_feature_stats(policy, cache, train_ds.files)
    rng = np.random.default_rng([tc.seed, 1, 1])  # the same held-out samples in both stages: comparable losses
    n_val = min(len(val_ds), options.val_batches * tc.batch_size)
    val_idx = np.sort(rng.choice(len(val_ds), n_val, replace=False)) if n_val else np.zeros(0, np.int64)

    policy.model.to(dist.device)
    opt = make_optimizer(policy, tc, STAGE2_FINETUNE if stage == 2 else 1.0)
    sampler = GlobalBatchSampler(len(train_ds), tc.batch_size, tc.seed + 1000 * stage)
    step, history, best_val = 0, [], math.inf
    if state is not None:
        from safetensors.torch import load_file

        policy.model.load_state_dict(load_file(str(last / WEIGHTS)), strict=False)
        opt.load_state_dict(state["optimizer"])
        sampler.position, step, best_val = state["position"], state["step"], state["best_val"]
        history = state["history"]
    policy.provenance = {"data_digest": digest, "world_model_digest": world_digest, "recipe": now, "stage": stage,
                         "gel": gel,  # the episodes' gel model: the closed loop renders touch with it
                         "host": host_info()}  # not part of the recipe: another machine may resume the run
    model = policy.model
    module = model
    if dist.on:
        ids = [dist.device.index] if dist.device.type == "cuda" else None
        module = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
    params = [p for g in opt.param_groups for p in g["params"]]
    warmup = max(1, round(options.warmup_fraction * steps))
    val_every = options.val_every or max(1, steps // 10)
    log = _Log(out / LOG, history, dist.rank == 0)
    wall0 = history[-1]["wall_s"] if history else 0.0
    b_local = tc.batch_size // dist.world

    def save(kind: str) -> None:
        policy.provenance.update(step=step, best_val=best_val)
        with atomic_folder(out / kind) as tmp:
            policy.write_into(tmp)
            if kind == "last":
                torch.save({"recipe": now, "step": step, "position": sampler.position, "history": history,
                            "best_val": best_val, "optimizer": opt.state_dict()}, tmp / TRAINER_STATE)

    model.train()
    bar = tqdm(total=steps, initial=min(step, steps), desc=f"{variant} stage {stage}",
               disable=not progress or dist.rank != 0)
    t0 = time.perf_counter()
    samples = 0
    try:
        while step < steps:
            for g in opt.param_groups:
                g["lr"] = warmup_cosine(step, g["peak_lr"], warmup, steps)
            idx = sampler.next()
            mine = idx[dist.rank * b_local:(dist.rank + 1) * b_local]
            batch = make_batch(train_ds, cache, mine, policy.model_cfg.dream_horizon, _history(policy))
            batch["cvae_noise"] = cvae_noise(tc.seed, stage, step, tc.batch_size,
                                             policy.model_cfg.latent_dim)[dist.rank * b_local:(dist.rank + 1) * b_local]
            batch = _to(batch, dist.device)
            scale = None
            if dist.on:  # this rank's share of the global batch's valid rows (exact global ℓ1 and L_W)
                counts = torch.stack([(~batch["action_is_pad"]).sum(), (~batch["future/is_pad"]).sum()]).double()
                total = counts.clone()
                torch.distributed.all_reduce(total)
                share = (counts * dist.world / total.clamp_min(1)).tolist()
                scale = {"l1": share[0], "world": share[1]}
            torch.manual_seed(step_seed(tc.seed, stage, step, dist.rank))
            with autocast(tc.precision, dist.device):  # "bf16": mixed precision (dtlib.train.precision)
                terms = policy.compute_loss(batch, module=module, scale=scale)
            names = list(terms)
            values = torch.stack([terms[k].detach().double() for k in names])
            if dist.on:
                torch.distributed.all_reduce(values)
                values /= dist.world
            if not bool(torch.isfinite(values).all()):
                where = sorted({(str(train_ds.files[e]), t) for e, t in zip(batch["episode"].tolist(),
                                                                             batch["t"].tolist(), strict=True)})
                raise NonFiniteLossError(f"non-finite loss at step {step + 1} of {variant} stage {stage}: "
                                         f"{_terms_row(values, names)}; the batch (this process's samples) came from "
                                         f"episodes (file, t) {where}")
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            norm = torch.nn.utils.clip_grad_norm_(params, options.grad_clip if options.grad_clip > 0 else math.inf,
                                                  foreach=True)  # one kernel per dtype: 5 ms a step, 15 looped
            if not bool(torch.isfinite(norm)):
                raise NonFiniteLossError(f"non-finite gradient norm at step {step + 1} of {variant} stage {stage} "
                                         f"(loss {_terms_row(values, names)}); the weights were not updated")
            opt.step()
            step += 1
            samples += tc.batch_size
            row = {"step": step, "split": "train", "lr": opt.param_groups[0]["lr"], **_terms_row(values, names),
                   "grad_norm": float(norm), "wall_s": wall0 + time.perf_counter() - t0}
            history.append(row)
            log.append(row)
            bar.update(1)
            bar.set_postfix({k: f"{row[k]:.3f}" for k in names})
            if options.snapshot_every and step % options.snapshot_every == 0 and dist.rank == 0:
                with atomic_folder(out / SNAPSHOTS / f"step_{step:06d}") as tmp:  # what closed loop can evaluate
                    policy.provenance.update(step=step, best_val=best_val)
                    policy.write_into(tmp)
            if step % val_every == 0 or step == steps:
                if dist.rank == 0:
                    if len(val_idx):
                        val = _validate(policy, val_ds, cache, val_idx, tc.batch_size, dist.device)
                        vrow = {"step": step, "split": "val", "lr": row["lr"], **val, "wall_s": row["wall_s"]}
                        history.append(vrow)
                        log.append(vrow)
                        if val["loss"] < best_val:
                            best_val = val["loss"]
                            save("best")
                    save("last")
                dist.barrier()
    finally:
        bar.close()
    if dist.rank == 0 and (not len(val_idx) or not (best / WEIGHTS).is_file()):  # no held-out episodes: best = last
        save("best")
    dist.barrier()
    wall = time.perf_counter() - t0
    return {"stage": stage, "steps": step, "history": history, "best": best, "last": last, "best_val": best_val,
            "samples_per_s": samples / wall if samples else float("nan"), "policy": policy}


def train_policy(variant: str, preset: Preset | str, data: str | os.PathLike, out: str | os.PathLike, *,
                 stage: int | None = None, steps: int | None = None, world_model: str | os.PathLike | None = None,
                 init: str | os.PathLike | None = None, fresh: bool = False, options: TrainerOptions | None = None,
                 cache_root: str | os.PathLike | None = None, progress: bool = True, threads: int | None = None,
                 device: str | None = None, world_model_rgb: str | os.PathLike | None = None) -> dict:
    """Train `variant` on the episodes of `data` (a folder, or a manifest ``.txt``) into the run folder `out`.

    `stage`: 1 or 2 (default: every stage of the variant; with `init`, Stage 2 only); `steps`: the steps of each
    stage run (default `TrainConfig.stage1_steps` / `stage2_steps`); `world_model`: the world-model run folder
    (or its ``encoder.pt``; default ``data/<preset>/world_model_tactile``), needed by the variants with touch;
    `world_model_rgb`: the RGB world model's run folder (default ``data/<preset>/world_model_rgb``), read only when
    `ModelConfig.dream_target` is "rgb" or "both"; `init`: Stage 2 starts from this run's (or policy folder's)
    Stage 1 instead of ``out/stage1/best``;
    `fresh`: delete the stages' folders first; `cache_root`: where the token cache lives (default
    ``data/cache/tokens``); `threads`: torch CPU threads. Returns ``{"stage<k>": summary, "policy": best folder}``.
    Run inside an initialised `torch.distributed` process group, it trains data-parallel (module docstring).
    """
    from dtlib.data.clips import episode_files

    check_variant(variant)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or one of the preset names, got {preset!r}")
    check_precision(preset.train.precision)
    todo = stages(variant)
    if stage is not None:
        if stage not in todo:
            raise ValueError(f"stage must be one of {todo} for variant {variant!r}, got {stage!r}")
        todo = (stage,)
    if init is not None:
        if 2 not in todo:
            raise ValueError(f"init gives a Stage-1 checkpoint to start Stage 2 from; variant {variant!r} "
                             f"stage {todo} has no Stage 2")
        todo = (2,)
    options = options or TrainerOptions()
    files = episode_files(Path(data))
    gel = check_episodes(files, preset, data)
    try:
        world_path = world_model_file(world_model, preset, data)
    except ValueError:
        if variant not in NO_TOUCH:
            raise
        world_path = None  # act never reads touch: W_φ only lets it share the other variants' token cache
    world_rgb_path = (world_model_rgb_file(world_model_rgb, preset, data)
                      if preset.model.dream_target != "tactile" else None)
    digest = data_digest(files)
    out = Path(out)
    dist = _dist(device)
    # "auto" resolved before the recipe is recorded: the checkpoint names what it trained in (dtlib.train.precision)
    preset = replace(preset, train=replace(preset.train, precision=resolve_precision(preset.train.precision,
                                                                                      dist.device)))
    result: dict[str, Any] = {}
    with torch_threads(threads):
        for s in todo:
            n = steps if steps is not None else (preset.train.stage1_steps if s == 1 else preset.train.stage2_steps)
            start = None
            if s == 2:
                start = resolve_init(init) if init is not None else out / "stage1" / "best"
                if not (start / "policy.json").is_file():
                    raise ValueError(f"Stage 2 of {variant!r} starts from a Stage-1 checkpoint and {start} has none: "
                                     f"run `python -m dtlib train --variant {variant} --stage 1 ...` first, or pass "
                                     f"--init RUN of one of {STAGE1_TWINS[variant]}")
            summary = _run_stage(variant, preset, files, digest, out / f"stage{s}", s, n, world_path, start,
                                 options, fresh, Path(cache_root) if cache_root else None, progress, dist,
                                 world_rgb_path, gel)
            result[f"stage{s}"] = summary
            result["policy"] = summary["best"]
    return result


def initial_policy(variant: str, preset: Preset | str, world_model: str | os.PathLike | None = None) -> TDAPolicy:
    """The Stage-1 policy of `variant` exactly as `train_policy` initialises it (seeded by `TrainConfig.seed`), with
    W_φ from `world_model` (a world-model run folder or its ``encoder.pt``; default
    ``data/<preset>/world_model_tactile``; `act` needs none): the "before" of a Stage-1 run (notebook 06)."""
    check_variant(variant)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or one of the preset names, got {preset!r}")
    try:
        world_path = world_model_file(world_model, preset, f"data/{preset.name}/hybrid.txt")
    except ValueError:
        if variant not in NO_TOUCH:
            raise
        world_path = None
    return _stage1_policy(variant, preset, world_path)


def policy_runs(preset: Preset | str) -> Path:
    """Where `ensure_policies` keeps the run folders: ``data/<preset>/policies/`` (one folder per variant)."""
    from dtlib.core.paths import data_dir

    name = preset.name if isinstance(preset, Preset) else get_preset(preset).name
    return data_dir(name) / "policies"


STAGE2_INIT = {"dream_only": "act_tactile", "full": "hsa_only"}  # whose Stage-1 run each Stage 2 starts from


def ensure_world_model(preset: Preset | str, data: str | os.PathLike, *, progress: bool = False,
                       modality: str = "tactile") -> Path:
    """``data/<preset>/world_model_<modality>``, pretrained on `data` (`pretrain_from_dataset`) when it has no
    ``encoder.pt``: the frozen W_φ the variants with touch read ("tactile"), or the RGB world model whose latents
    a `dream_target` of "rgb" / "both" dreams ("rgb"; notebook 05 pretrains both)."""
    from dtlib.core.paths import data_dir
    from dtlib.data.clips import MODALITIES
    from dtlib.train.world_model import pretrain_from_dataset

    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
    preset = get_preset(preset) if isinstance(preset, str) else preset
    world = data_dir(preset.name) / f"world_model_{modality}"
    if not (world / ENCODER).is_file():
        pretrain_from_dataset(preset, data, world, modality, progress=progress)
    return world


def ensure_policies(preset: Preset | str, variants: Sequence[str] = VARIANTS, *, progress: bool = False,
                    threads: int | None = None) -> dict[str, Path]:
    """The run folder of each of `variants`, training whatever is missing exactly as the CLI would:

    ``python -m dtlib train --variant V --preset P --data data/P/hybrid.txt --out data/P/policies/V``
    (+ ``--init data/P/policies/act_tactile`` for dream_only, ``--init data/P/policies/hsa_only`` for full), on the
    hybrid dataset (`dtlib.data.hybrid.ensure_hybrid`, built when missing) with the world model
    ``data/P/world_model_tactile`` (pretrained by `dtlib.train.world_model.pretrain_from_dataset` when it has no
    ``encoder.pt``). Finished runs are skipped and interrupted ones resumed (`train_policy`); the Stage-1 twin of a
    requested dream_only / full is trained too. Returns ``{variant: run folder}`` in the order of `variants`.
    """
    from dtlib.data.hybrid import ensure_hybrid

    if isinstance(variants, str) or not variants:
        raise ValueError(f"variants must be a non-empty list of {TRAINABLE}, got {variants!r}")
    for v in variants:
        if v not in TRAINABLE:
            raise ValueError(f"variants must be drawn from {TRAINABLE}, got {v!r}")
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(preset, Preset):
        raise ValueError(f"preset must be a Preset or one of the preset names, got {preset!r}")
    data = ensure_hybrid(preset).with_suffix(".txt")
    world = ensure_world_model(preset, data, progress=progress)
    return train_variants(preset, variants, data, world, policy_runs(preset), progress=progress, threads=threads)


def train_variants(preset: Preset, variants: Sequence[str], data: str | os.PathLike, world_model: str | os.PathLike,
                   runs: str | os.PathLike, *, progress: bool = False, threads: int | None = None,
                   on_done: Callable[[str, dict], None] | None = None) -> dict[str, Path]:
    """Train (or resume, or skip when finished) each of `variants` into ``runs/<variant>`` on `data` with the world
    model `world_model`, in `TRAINABLE` order, the Stage-1 twin of a dream_only / full first (`STAGE2_INIT`): what
    `ensure_policies` runs, for any data root (bench/train_variants.py times it). `on_done(variant, result)` is
    called after each `train_policy`. Returns ``{variant: run folder}`` in the order of `variants`."""
    runs = Path(runs)
    needed = set(variants) | {STAGE2_INIT[v] for v in variants if v in STAGE2_INIT}
    for v in (v for v in TRAINABLE if v in needed):
        init = runs / STAGE2_INIT[v] if v in STAGE2_INIT else None
        result = train_policy(v, preset, data, runs / v, init=init, world_model=world_model, progress=progress,
                              threads=threads)
        if on_done is not None:
            on_done(v, result)
    return {v: runs / v for v in variants}


# ---------------------------------------------------------------------------------------------- CLI
def _init_distributed() -> bool:
    """Join the torchrun process group (gloo on CPU, nccl with CUDA) when WORLD_SIZE > 1; True if joined."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or torch.distributed.is_initialized():
        return False
    torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return True


def _cmd_train(args: argparse.Namespace) -> int:
    import sys

    joined = _init_distributed()
    try:
        preset = get_preset(args.preset)
        if args.dream_target is not None:
            from dtlib.models.act import check_dream_target

            preset = replace(preset, model=replace(preset.model, dream_target=check_dream_target(args.dream_target)))
        if args.precision is not None:
            preset = replace(preset, train=replace(preset.train, precision=check_precision(args.precision)))
        result = train_policy(args.variant, preset, args.data, args.out, stage=args.stage, steps=args.steps,
                              world_model=args.world_model, init=args.init, fresh=args.fresh,
                              world_model_rgb=args.world_model_rgb,
                              cache_root=args.cache, threads=args.threads,
                              options=TrainerOptions(val_every=args.val_every, val_batches=args.val_batches))
    except ValueError as err:
        print(f"python -m dtlib train: error: {err}", file=sys.stderr)
        return 2
    finally:
        if joined:
            torch.distributed.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        for key in ("stage1", "stage2"):
            if key in result:
                s = result[key]
                print(f"{key}: {s['steps']} steps, best val loss {s['best_val']:.4f}, best {s['best']}")
        print(f"policy: {result['policy']}")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a policy variant (Stage 1 / Stage 2 of Alg. 1); torchrun for several "
                                     "processes")
    p.add_argument("--variant", required=True, help="act, act_tactile, hsa_only, dream_only or full")
    p.add_argument("--preset", default="cpu", help="smoke / cpu / paper")
    p.add_argument("--data", required=True, help="episode folder or manifest .txt (e.g. data/cpu/hybrid.txt)")
    p.add_argument("--out", required=True, help="run folder (stage1/, stage2/ with best/, last/, log.csv)")
    p.add_argument("--stage", type=int, default=None, help="1 or 2 (default: every stage of the variant)")
    p.add_argument("--steps", type=int, default=None, help="steps of each stage run (default: the preset's)")
    p.add_argument("--fresh", action="store_true", help="delete the stages' folders and start over")
    p.add_argument("--init", default=None, help="Stage 2 from this run's Stage 1 (hsa_only → full, "
                                                 "act_tactile → dream_only)")
    p.add_argument("--world-model", default=None, help="world-model run folder (default data/<preset>/"
                                                       "world_model_tactile)")
    p.add_argument("--dream-target", default=None, choices=("tactile", "rgb", "both"),
                   help="what F_η dreams (default: the preset's ModelConfig.dream_target, tactile)")
    p.add_argument("--world-model-rgb", default=None, help="RGB world-model run folder, for --dream-target rgb / both "
                                                           "(default data/<preset>/world_model_rgb)")
    p.add_argument("--precision", default=None, choices=("fp32", "bf16", "auto"),
                   help="the training step's forward pass (default: the preset's TrainConfig.precision; auto: bf16 "
                        "where the device has it natively, else fp32)")
    p.add_argument("--cache", default=None, help="token-cache root (default data/cache/tokens)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--val-every", type=int, default=TrainerOptions.val_every,
                   help="steps between validations and `last` checkpoints (0: a tenth of the steps)")
    p.add_argument("--val-batches", type=int, default=TrainerOptions.val_batches,
                   help="batches of held-out samples per validation")
    p.set_defaults(func=_cmd_train)

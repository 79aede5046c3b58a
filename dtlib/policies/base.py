"""The policy contract every controller of the study follows (§3.2, Alg. 1; after LeRobot's policy API).

```
            ┌────────── deployment (closed loop, dtlib.eval.closed_loop) ──────────┐
 Observer ──► obs dict ──► Policy.select_action(obs) ──► action (7,) unnormalised ──► twin
                            │  normalise (processor) → model → chunk queue / ensembling → unnormalise
            └──────────────────────────────────────────────────────────────────────┘
 EpisodeDataset batch ──► Policy.compute_loss(batch) ──► {"loss": total, "l1": …, "kl": …, …}   (training)
```

* `reset(context)` starts an episode: it empties the action queue and the temporal ensembler. `context`
  (`dtlib.sim.observer.EpisodeContext`) is the privileged handle of the episode; only the expert reads it.
* `select_action(obs)` takes the observer's dict for this control step (keys of `dtlib.sim.observer`) and
  returns the 7-D action in the dataset's units: the flange Δ-pose in the base frame (m, rad) and the
  gripper's target opening (m). A policy owns its chunk queue and its temporal ensembling.
* `compute_loss(batch)` returns named loss terms of a training batch; ``"loss"`` is the one to minimise.
* `save(folder)` writes the checkpoint folder `load_policy` reads (`dtlib.policies.registry`): the
  config as JSON, the weights as safetensors and the normalisation processor beside them, so weights and
  statistics cannot be separated.

Each policy has a frozen config dataclass (a subclass of `PolicyConfig`) whose choices are validated in
`__post_init__`; `dtlib.policies.registry.make_policy(name, preset, **overrides)` builds one.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

ACTION_DIM = 7  # dx dy dz rx ry rz (flange Δ-pose, base frame) + gripper target opening


def check_choice(config: object, field: str) -> None:
    """Raise ValueError when `config.field` is not one of its `Literal[...]` annotation's values."""
    hints = typing.get_type_hints(type(config))
    allowed = typing.get_args(hints[field])
    value = getattr(config, field)
    if value not in allowed:
        raise ValueError(f"{type(config).__name__}.{field} must be one of {allowed}, got {value!r}")


@dataclass(frozen=True)
class PolicyConfig:
    """Fields every policy config has; subclasses add their own and validate them in `__post_init__`."""

    preset: str = "cpu"  # the preset whose data and sizes the policy is built for

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if typing.get_origin(typing.get_type_hints(type(self))[f.name]) is typing.Literal:
                check_choice(self, f.name)

    def to_json(self) -> dict[str, Any]:
        """The config as JSON-compatible fields (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = "config") -> PolicyConfig:
        """Rebuild from `to_json` output; unknown or missing fields are named in the error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{where}: unknown {cls.__name__} fields {unknown}")
        hints = typing.get_type_hints(cls)
        kw = {k: tuple(v) if isinstance(v, list) and "tuple" in str(hints[k]) else v for k, v in data.items()}
        return cls(**kw)


class Policy(abc.ABC):
    """A controller of the twin: the contract of the module docstring."""

    name: ClassVar[str]  # registry name, e.g. "expert", "act", "full"
    config: PolicyConfig

    @classmethod
    @abc.abstractmethod
    def build(cls, preset: str, **overrides: Any) -> Policy:
        """A fresh policy for `preset` with config fields `overrides` (`dtlib.policies.registry.make_policy`)."""

    @classmethod
    @abc.abstractmethod
    def load(cls, folder: str | Path) -> Policy:
        """The policy `save` wrote into `folder` (`dtlib.policies.registry.load_policy`)."""

    @abc.abstractmethod
    def reset(self, context: Any | None = None) -> None:
        """Start a new episode (empty the chunk queue and the ensembler)."""

    @abc.abstractmethod
    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The (7,) float32 action for this control step, unnormalised."""

    def fork(self) -> Policy:
        """A policy for one more episode run side by side with this one (`dtlib.eval.closed_loop.run_trials`): the
        same config and weights, its own per-episode state. The default is a deep copy; a learned policy shares its
        weights instead (`dtlib.policies.tda.TDAPolicy.fork`)."""
        return copy.deepcopy(self)

    @abc.abstractmethod
    def compute_loss(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Named loss terms of a training batch; ``"loss"`` is the total."""

    @abc.abstractmethod
    def save(self, folder: str | Path) -> Path:
        """Write the checkpoint folder (config, weights, processor) atomically."""


def check_action(action: Any, policy: str) -> np.ndarray:
    """`action` as a finite float32 (7,) array, else ValueError naming the policy."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"policy {policy!r} returned an action of shape {a.shape}; expected ({ACTION_DIM},)")
    if not np.isfinite(a).all():
        raise ValueError(f"policy {policy!r} returned a non-finite action {a.tolist()}")
    return a

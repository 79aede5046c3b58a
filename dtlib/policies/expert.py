"""The privileged expert as a `Policy`: the upper-bound row of the results tables (App. A.2).

`dtlib.sim.expert.Expert` plans minimum-jerk segments from the twin's true poses (the held object in
the hand, the fixture) and corrects the in-hand offset that touch would reveal. Wrapped here it speaks the
policy contract: `reset(context)` reads the episode's privileged `EpisodeContext` (no other policy does)
and `select_action(obs)` returns the 7-D action the dataset records, ``action_from(T_cmd, T_flange,
opening)``. When its plan ends it holds the last command and sets `episode_done`, which ends the
closed-loop trial where data generation ends the demonstration. Rolled out through
`dtlib.eval.closed_loop` it checks the evaluation harness: it must succeed on the seeds where data
generation succeeded.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dtlib.core.io import atomic_folder
from dtlib.policies.base import Policy, PolicyConfig
from dtlib.policies.registry import read_policy_json, write_policy_json
from dtlib.sim.expert import Expert, action_from, fixture_offset
from dtlib.sim.observer import EpisodeContext


@dataclass(frozen=True)
class ExpertConfig(PolicyConfig):
    """The scripted expert's options."""

    in_hand_aware: bool = True  # correct the in-hand offset from the true object pose (False: the blind expert)
    fixture_sigma_mm: float = 0.0  # σ of the per-episode error of its fixture-position estimate (0: exact)
    search: bool = False  # insert by contact search around the estimate (dtlib.sim.expert.Expert._contact_search)
    touch: bool = False  # with search: follow the centre of pressure (dtlib.sim.expert.Expert._touch_search)
    sweep: bool = False  # with touch: sweep an axis the centre of pressure leaves blank (dtlib.sim.expert.sweep_offset)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.fixture_sigma_mm >= 0.0 and np.isfinite(self.fixture_sigma_mm)):
            raise ValueError(f"fixture_sigma_mm must be a finite number >= 0, got {self.fixture_sigma_mm!r}")


class ExpertPolicy(Policy):
    """`dtlib.sim.expert.Expert` behind the policy contract (module docstring)."""

    name: ClassVar[str] = "expert"

    def __init__(self, config: ExpertConfig):
        if not isinstance(config, ExpertConfig):
            raise ValueError(f"config must be an ExpertConfig, got {type(config).__name__}")
        self.config = config
        self.expert: Expert | None = None
        self._plan: Iterator[tuple[np.ndarray, float]] | None = None
        self._context: EpisodeContext | None = None
        self._last: tuple[np.ndarray, float] | None = None
        self.episode_done = False

    @classmethod
    def build(cls, preset: str, **overrides: Any) -> ExpertPolicy:
        return cls(ExpertConfig(preset=preset, **overrides))

    @classmethod
    def load(cls, folder: str | Path) -> ExpertPolicy:
        data = read_policy_json(folder)
        return cls(ExpertConfig.from_json(data["config"], where=f"{folder}/policy.json"))

    def reset(self, context: Any | None = None) -> None:
        if not isinstance(context, EpisodeContext):
            raise ValueError("the expert is privileged: reset(context) needs the episode's "
                             f"dtlib.sim.observer.EpisodeContext, got {type(context).__name__}")
        self._context = context
        self.expert = Expert(context.backend, context.spec, context.preset.sim.control_hz,
                             in_hand_aware=self.config.in_hand_aware,
                             fixture_offset=fixture_offset(context.seed, self.config.fixture_sigma_mm),
                             search=self.config.search, touch=self.config.touch, sweep=self.config.sweep)
        self._plan = self.expert.plan()
        self._last = None
        self.episode_done = False

    @property
    def phase(self) -> str:
        """The expert's current phase (approach, insert, …), for failure causes and figures."""
        return "" if self.expert is None else self.expert.phase

    def command(self) -> tuple[np.ndarray, float]:
        """The next (flange target, gripper opening) of the plan; the last one again once the plan has ended."""
        if self._plan is None:
            raise ValueError("call reset(context) before select_action")
        try:
            self._last = next(self._plan)
        except StopIteration:
            self.episode_done = True
            if self._last is None:
                raise ValueError("the expert's plan is empty") from None
        return self._last

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        T_cmd, opening = self.command()
        return action_from(T_cmd, self._context.backend.flange_pose(), opening)

    def compute_loss(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        raise TypeError("the privileged expert is scripted: it has no loss to train")

    def save(self, folder: str | Path) -> Path:
        with atomic_folder(folder) as tmp:
            write_policy_json(tmp, self.name, self.config.to_json())
        return Path(folder)

"""DART-style noise injection while collecting demonstrations (Laskey et al., CoRL 2017; issue 15, item 7).

A policy trained on the expert's exact paths never sees a state off them, so the small lateral errors it makes
in closed loop compound: the first learned policies moved half-way to the fixture and then descended, because at
that phase of every demonstration the expert had already arrived (docs/TRAINING.md). DART executes a perturbed
command while recording the expert's clean one: the twin is driven to ``T_cmd`` shifted by δ_t, and the next
step's label ``action_from(T_cmd, T_flange)`` — measured from where the perturbed arm really is — carries the
correction back onto the expert's plan. The demonstrations then contain recoveries, and nothing about the task
changes (the same scene, fits, success test and expert).

δ_t is an Ornstein–Uhlenbeck process in base x and y, stationary σ = `SimConfig.dart_sigma_mm` and correlation
time `SimConfig.dart_tau_s`, seeded by the episode seed alone. It acts only in free space (`DART_PHASES`: the
expert's lift, transport and approach); in contact (insertion, pressing, release) the executed command is the
expert's own, so the fit itself is demonstrated exactly.
"""

from __future__ import annotations

import math

import numpy as np

DART_PHASES = ("lift", "transport", "approach")  # expert phases in which the executed command is perturbed
DART_SALT = 11  # mixed with the episode seed for the noise stream


class DartNoise:
    """The per-episode perturbation δ_t (m, base x and y) of the executed flange command."""

    def __init__(self, seed: int, sigma_mm: float, tau_s: float, control_hz: float):
        if not (math.isfinite(sigma_mm) and sigma_mm >= 0):
            raise ValueError(f"dart_sigma_mm must be a finite number >= 0, got {sigma_mm!r}")
        if not (math.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"dart_tau_s must be a finite number > 0, got {tau_s!r}")
        self.sigma = sigma_mm / 1000.0
        self.rho = math.exp(-1.0 / (control_hz * tau_s))
        self.rng = np.random.default_rng([int(seed), DART_SALT])
        self.delta = np.zeros(2)

    @property
    def on(self) -> bool:
        return self.sigma > 0

    def step(self) -> np.ndarray:
        """Advance one control step; returns δ_t (2,)."""
        if self.on:
            self.delta = self.rho * self.delta + self.sigma * math.sqrt(1 - self.rho**2) * self.rng.standard_normal(2)
        return self.delta

    def executed(self, T_cmd: np.ndarray, phase: str) -> np.ndarray:
        """The command the twin executes at this step: `T_cmd` shifted by δ_t in free-space phases."""
        delta = self.step()
        if not self.on or phase not in DART_PHASES:
            return T_cmd
        T = np.array(T_cmd, dtype=float, copy=True)
        T[:2, 3] += delta
        return T

"""Sensor realism knobs for the "real" twin (docs/ARCHITECTURE.md §4: the PyBullet twin plays the real robot).

A real GelSight differs from its calibration in ways that no optical model of the gel captures:

- read noise: per pixel and channel, Gaussian, every frame;
- background drift: the illumination wanders slowly — a per-channel offset and a linear ramp across the
  image that follow a stationary AR(1) process, one step per rendered frame;
- blur: the camera's defocus, a Gaussian of fixed σ;
- gel wear: markers that have come off (a fixed random subset) and a worn patch of the reflective coating
  where the image loses half its contrast. Wear is a property of the gel, drawn from `wear_seed`, the same in
  every frame; noise and drift are drawn from the generator passed to the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorNoise:
    """Imperfections of a physical sensor; all zero = a perfect sensor."""

    read_std: float = 2.0  # std of the per-pixel read noise, 0–255 intensity units
    drift_std: float = 3.0  # stationary std of the illumination drift, 0–255 units
    drift_rho: float = 0.98  # per-frame correlation of the drift's AR(1) process, in [0, 1)
    blur_sigma_px: float = 0.6  # σ of the optical defocus blur in pixels (0 = none)
    marker_loss: float = 0.05  # fraction of markers that have come off the gel
    wear_strength: float = 0.5  # contrast lost at the centre of the worn patch (0 = no patch, 1 = flat)
    wear_radius_mm: float = 3.0  # σ of the worn patch
    wear_seed: int = 0  # seed of the gel's wear (which markers are lost, where the patch is)

    def validate(self) -> None:
        """Raise ValueError naming the field that is out of range."""
        for name in ("read_std", "drift_std", "blur_sigma_px", "wear_radius_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"noise.{name}: expected a finite value ≥ 0, got {v!r}")
        if not 0.0 <= self.drift_rho < 1.0:
            raise ValueError(f"noise.drift_rho: expected in [0, 1), got {self.drift_rho!r}")
        for name in ("marker_loss", "wear_strength"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"noise.{name}: expected in [0, 1], got {v!r}")


def wear_pattern(noise: SensorNoise, n_markers: int, hw: tuple[int, int],
                 px_mm: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(keep (n_markers,) bool, wear (h, w) float32 in [0, 1]) of the gel, drawn from `noise.wear_seed`."""
    rng = np.random.default_rng(noise.wear_seed)
    keep = rng.random(n_markers) >= noise.marker_loss
    h, w = hw
    cy, cx = rng.uniform(0.2, 0.8) * h, rng.uniform(0.2, 0.8) * w
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((yy - cy) * px_mm[0]) ** 2 + ((xx - cx) * px_mm[1]) ** 2
    if noise.wear_radius_mm > 0 and noise.wear_strength > 0:
        wear = noise.wear_strength * np.exp(-0.5 * r2 / noise.wear_radius_mm**2)
    else:
        wear = np.zeros(hw)
    return keep, wear.astype(np.float32)


def drift_step(state: np.ndarray | None, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """Next (3, 3) drift state (per channel: offset, x-ramp, y-ramp, in 0–1 units) of the AR(1) process."""
    std = noise.drift_std / 255.0
    if state is None:
        return (std * rng.standard_normal((3, 3))).astype(np.float32)
    rho = noise.drift_rho
    return (rho * state + np.sqrt(1 - rho**2) * std * rng.standard_normal((3, 3))).astype(np.float32)


def drift_field(state: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) float32 additive illumination drift of a state; ramps span ±1 across the image."""
    h, w = hw
    x = np.linspace(-1, 1, w, dtype=np.float32)[None, :, None]
    y = np.linspace(-1, 1, h, dtype=np.float32)[:, None, None]
    return state[:, 0] + x * state[:, 1] + y * state[:, 2]

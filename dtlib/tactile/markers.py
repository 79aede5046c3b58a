"""Marker dots on the gel and their motion under shear, twist and dilation (FOTS-style, Zhao et al. 2023).

The gel carries a regular grid of dark dots. A contact drags the gel surface with it: inside the contact the
markers follow the object's tangential displacement (the `shear` field), and the surrounding gel follows with a
Gaussian-weighted share of it,

    d_shear(p) = (G_σ * (c·s))(p) / max((G_σ * c)(p), ½),      c = contact mask, s = shear (px),

which equals `s` inside a large uniform contact, is continuous at the contact edge and decays like a Gaussian
outside. Pressing also pushes the gel outward (dilation): d_dil = −κ σ ∇(G_σ * indentation_px). A marker is
drawn where the rest texture, sampled at p − d(p), is dark.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dtlib.tactile.calibration import gaussian_blur


@dataclass(frozen=True)
class MarkerConfig:
    """The dot grid printed on the gel and how the gel around a contact moves."""

    cols: int = 9  # markers across the image width
    rows: int = 7  # markers down the image height
    radius_mm: float = 0.3  # dot radius
    darkness: float = 0.8  # fraction of the light a dot absorbs at its centre (0–1)
    sigma_mm: float = 1.0  # σ of the Gaussian that spreads the contact's shear (and dilation) over the gel
    dilation: float = 0.3  # κ: outward marker motion per unit indentation (dimensionless)

    def validate(self) -> None:
        """Raise ValueError naming the field that is out of range."""
        if self.cols < 1 or self.rows < 1:
            raise ValueError(f"markers.cols/rows: expected ≥ 1, got {self.cols}×{self.rows}")
        if not self.radius_mm > 0 or not self.sigma_mm > 0:
            raise ValueError("markers.radius_mm and markers.sigma_mm: expected > 0")
        if not 0.0 <= self.darkness <= 1.0:
            raise ValueError(f"markers.darkness: expected in [0, 1], got {self.darkness}")


def marker_centers(cfg: MarkerConfig, hw: tuple[int, int]) -> np.ndarray:
    """(rows·cols, 2) rest positions (x, y) in pixels of an (h, w) image, row-major."""
    h, w = hw
    xs = (np.arange(cfg.cols) + 0.5) * w / cfg.cols
    ys = (np.arange(cfg.rows) + 0.5) * h / cfg.rows
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def marker_texture(cfg: MarkerConfig, hw: tuple[int, int], px_mm: tuple[float, float],
                   keep: np.ndarray | None = None) -> np.ndarray:
    """(h, w) float32 rest coverage in [0, 1] (antialiased discs); `keep` (rows·cols bool) drops lost markers."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sx, sy = w / cfg.cols, h / cfg.rows
    j = np.clip(np.floor(xx / sx), 0, cfg.cols - 1)
    i = np.clip(np.floor(yy / sy), 0, cfg.rows - 1)
    dx = (xx - (j + 0.5) * sx) * px_mm[1]
    dy = (yy - (i + 0.5) * sy) * px_mm[0]
    dist_px = np.hypot(dx, dy) / min(px_mm)  # distance in pixels of the finer axis
    r_px = cfg.radius_mm / min(px_mm)
    alpha = np.clip(r_px + 0.5 - dist_px, 0.0, 1.0)
    if keep is not None:
        alpha = alpha * keep[(i * cfg.cols + j).astype(np.intp)]
    return alpha.astype(np.float32)


def marker_displacement(indentation: np.ndarray, shear_px: np.ndarray | None, cfg: MarkerConfig,
                        sigma_px: tuple[float, float], px_mm: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(dx, dy) in pixels of the gel surface over a crop, from its indentation (mm) and shear (px, (h, w, 2))."""
    h, w = indentation.shape
    f = 1  # the field is smooth on the scale σ: compute it on a crop downsampled f× and upsample the result
    while f < 4 and min(sigma_px) / (2 * f) >= 3.0 and min(h, w) >= 16 * f:
        f *= 2
    contact = (indentation > 0).astype(np.float32)
    stack = np.empty((h, w, 4), np.float32)  # one smoothing pass for all four fields
    stack[..., 0] = contact
    stack[..., 3] = indentation
    if shear_px is not None:  # channel by channel: numpy is slow broadcasting over a last axis of 2
        np.multiply(shear_px[..., 0], contact, out=stack[..., 1])
        np.multiply(shear_px[..., 1], contact, out=stack[..., 2])
    else:
        stack[..., 1:3] = 0.0
    if f > 1:
        stack = cv2.resize(stack, (round(w / f), round(h / f)), interpolation=cv2.INTER_AREA)
    sm = gaussian_blur(stack, (sigma_px[0] / f, sigma_px[1] / f))
    denom = np.maximum(sm[..., 0], np.float32(0.5))
    d = np.empty(sm.shape[:2] + (2,), np.float32)
    d[..., 0] = sm[..., 1] / denom
    d[..., 1] = sm[..., 2] / denom
    if cfg.dilation > 0:
        gy, gx = np.gradient(sm[..., 3])
        k = np.float32(cfg.dilation * np.sqrt(sigma_px[0] * sigma_px[1]) / min(px_mm) / f)
        d[..., 0] -= k * gx
        d[..., 1] -= k * gy
    if f > 1:
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    dx, dy = d[..., 0], d[..., 1]
    return dx, dy


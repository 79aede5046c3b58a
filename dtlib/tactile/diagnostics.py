"""Looking inside the optical model: the pipeline's intermediate maps and the agreement measure used
against the Taxim reference (notebook 03, tests/test_tactile.py, bench/tactile_render.py)."""

from __future__ import annotations

import cv2
import numpy as np

from dtlib.tactile.markers import marker_displacement
from dtlib.tactile.optics import TactileRenderer


def pipeline_stages(renderer: TactileRenderer, indentation_mm: np.ndarray,
                    shear: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every step for one (h, w) map: indentation, deformed gel (mm), slope θ and φ (rad), shading without
    markers (uint8), the final image (uint8) and the marker displacement (dx, dy) in pixels (h, w, 2)."""
    h, w = renderer.hw
    full = (0, h, 0, w)
    ind = np.asarray(indentation_mm, np.float32)
    surface = renderer.deform(ind, full) if ind.max() > 0 else renderer.gel.copy()
    theta, phi = renderer.slopes(surface)
    cfg = renderer.marker_config
    sigma_px = (cfg.sigma_mm / renderer.px_mm[1], cfg.sigma_mm / renderer.px_mm[0])
    shear_px = None if shear is None else np.asarray(shear, np.float32) / np.array(
        [renderer.px_mm[1], renderer.px_mm[0]], np.float32)
    dx, dy = marker_displacement(ind, shear_px, cfg, sigma_px, renderer.px_mm)
    return {
        "indentation": ind, "deformed": surface, "theta": theta, "phi": phi,
        "shading": renderer.render_frames(ind, markers=False)[0],
        "image": renderer.render_frames(ind, shear, markers=True)[0],
        "displacement": np.stack([dx, dy], -1),
    }


def agreement(ours: np.ndarray, ref: np.ndarray, ours0: np.ndarray, ref0: np.ndarray,
              indentation_mm: np.ndarray, grow_px: int = 5) -> tuple[float, float]:
    """(mean |ours − ref| over the whole image in 0–255 units, Pearson correlation of the change from each
    renderer's own no-contact frame over the contact region grown by `grow_px`)."""
    k = 2 * grow_px + 1
    region = cv2.dilate((np.asarray(indentation_mm) > 0).astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    a = (ours.astype(float) - ours0)[region].ravel()
    b = (ref.astype(float) - ref0)[region].ravel()
    return float(np.abs(ours.astype(float) - ref).mean()), float(np.corrcoef(a, b)[0, 1])

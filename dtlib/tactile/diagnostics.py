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


# The six contact shapes of the agreement target (issue: sphere, cylinder, box, hex prism, USB plug, gear
# teeth), pressed 0.8 mm deep, off-centre and turned, at the target's 240 × 320.
REFERENCE_HW = (240, 320)
REFERENCE_SHAPES = {
    "sphere": dict(radius=4.0),
    "cylinder": dict(radius=5.0),
    "box": dict(size=(8.0, 6.0)),
    "hex_prism": dict(across_flats=8.0),
    "usb_plug": dict(),
    "gear_teeth": dict(module=0.5, teeth=20),
}


def reference_case(name: str, hw: tuple[int, int] = REFERENCE_HW) -> np.ndarray:
    """The indentation map (mm) of one agreement shape."""
    from dtlib.shapes import indentation_map

    if name not in REFERENCE_SHAPES:
        raise ValueError(f"name must be one of {sorted(REFERENCE_SHAPES)}, got {name!r}")
    return indentation_map(name, hw, 0.8, center_mm=(1.5, -1.0), angle_rad=0.4, **REFERENCE_SHAPES[name])


def compare_with_reference(reference, name: str, hw: tuple[int, int] = REFERENCE_HW) -> dict:
    """Ours vs `reference` (e.g. `dtlib.tactile.reference_renderer()`) on one shape, shadows off, no markers.

    Returns ``{"shape", "mad", "correlation", "ours", "reference"}`` (images uint8 (h, w, 3)).
    """
    from dtlib.tactile import get_renderer, render_rgb

    ind = reference_case(name, hw)
    ours, ref = render_rgb(ind, markers=False), reference(ind)
    mad, corr = agreement(ours, ref, get_renderer(hw).background(markers=False),
                          reference(np.zeros(hw, np.float32)), ind)
    return {"shape": name, "mad": mad, "correlation": corr, "ours": ours, "reference": ref}

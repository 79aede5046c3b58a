"""Looking inside the optical model: the pipeline's intermediate maps and the agreement measures used
against the Taxim reference (notebook 03, tests/test_tactile.py, bench/tactile_render.py).

Two measures with shadows: `compare_with_reference(..., shadow=True)` (whole images: the issue's MAD and
contact-region correlation, against `reference_renderer(with_shadow=True)`), and `compare_darkening` (the
shadows alone: our blurred darkening against the reference's shadowed image minus the same image rendered
with an empty shadow table, which isolates the shadow model from the reference's extra whole-image blur).
"""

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
    from dtlib.tactile.shapes import indentation_map

    if name not in REFERENCE_SHAPES:
        raise ValueError(f"name must be one of {sorted(REFERENCE_SHAPES)}, got {name!r}")
    return indentation_map(name, hw, 0.8, center_mm=(1.5, -1.0), angle_rad=0.4, **REFERENCE_SHAPES[name])


def compare_with_reference(reference, name: str, hw: tuple[int, int] = REFERENCE_HW, shadow: bool = False) -> dict:
    """Ours vs `reference` (e.g. `dtlib.tactile.reference_renderer()`) on one shape, no markers; `shadow`: ours
    with shadows, against a reference made with `with_shadow=True` (checked when it says).

    Returns ``{"shape", "mad", "correlation", "ours", "reference"}`` (images uint8 (h, w, 3)).
    """
    from dtlib.tactile import get_renderer, render_rgb

    if getattr(reference, "with_shadow", bool(shadow)) != bool(shadow):
        raise ValueError(f"reference: made with with_shadow={reference.with_shadow}, compared with shadow={shadow}")
    ind = reference_case(name, hw)
    ours, ref = render_rgb(ind, markers=False, shadow=bool(shadow)), reference(ind)
    mad, corr = agreement(ours, ref, get_renderer(hw).background(markers=False),
                          reference(np.zeros(hw, np.float32)), ind)
    return {"shape": name, "mad": mad, "correlation": corr, "ours": ours, "reference": ref}


def darkening_map(renderer: TactileRenderer, indentation_mm: np.ndarray) -> np.ndarray:
    """Our shadows alone: the blurred darkening (h, w, 3) float32 in 0–255 units (≤ 0) that `shadow=True` adds
    before the clip (steps 6–8 of `optics.py`)."""
    ind = np.asarray(indentation_mm, np.float32)
    out = np.zeros(renderer.hw + (3,), np.float32)
    box = renderer.crop(ind, shadow=True)
    if box is not None:
        r0, r1, c0, c1 = box
        out[r0:r1, c0:c1] = renderer.shadow_darkening(renderer.shadow_surface(ind, box), ind, box)[0] * 255.0
    return out


def reference_darkening(calib: str = "gelsight_mini"):
    """The reference's shadows alone as indentation (mm) → (h, w, 3) float32 in 0–255 units: its shadowed image
    minus the one it renders with an empty shadow table (same blurs, nothing cast). Needs the jax extra."""
    from dtlib.tactile import _reference_sim, reference_height_map

    sim, empty = _reference_sim(calib), _reference_sim(calib, empty_shadow_table=True)

    def darkening(indentation_mm: np.ndarray) -> np.ndarray:
        hm = reference_height_map(indentation_mm, calib)
        return ((np.asarray(sim.render(hm, with_shadow=True), np.float32)
                 - np.asarray(empty.render(hm, with_shadow=True), np.float32)) * 255.0)

    return darkening


def compare_darkening(reference_dark, name: str, hw: tuple[int, int] = REFERENCE_HW,
                      renderer: TactileRenderer | None = None, threshold: float = 0.5) -> dict:
    """Our shadows vs the reference's (`reference_darkening()`) on one agreement shape: ``{"shape", "mad",
    "correlation", "ours", "reference"}`` with the mean |difference| over the image (0–255), the correlation
    over the pixels that either darkens by more than `threshold`, and both darkening maps."""
    from dtlib.tactile import get_renderer

    ind = reference_case(name, hw)
    ours = darkening_map(renderer if renderer is not None else get_renderer(hw), ind)
    ref = reference_dark(ind)
    region = (ours < -threshold) | (ref < -threshold)
    corr = float(np.corrcoef(ours[region], ref[region])[0, 1]) if region.sum() > 1 else float("nan")
    return {"shape": name, "mad": float(np.abs(ours - ref).mean()), "correlation": corr, "ours": ours,
            "reference": ref}


def shadow_panel(names, hw: tuple[int, int] = REFERENCE_HW, reference=None, reference_dark=None):
    """Notebook 03's shadow figure: per shape, ours with shadows off, on, the reference with shadows (when
    `reference`, a `reference_renderer(with_shadow=True)`, is given) and the darkening each adds (sum of RGB,
    0–255; the reference's from `reference_darkening()`). Returns (matplotlib figure, rows of figures: pixels
    darkened by ≥ 5 levels, and with the reference its image MAD / correlation and the darkening's)."""
    import matplotlib.pyplot as plt

    from dtlib.tactile import render_rgb

    names = list(names)
    cols = ["ours, shadow off", "ours, shadow on", "ours: darkening"]
    if reference is not None:
        cols += ["taxim, with_shadow", "taxim: darkening"]
    fig, ax = plt.subplots(len(names), len(cols), figsize=(3.3 * len(cols), 2.7 * len(names)), squeeze=False)
    rows = []
    for i, name in enumerate(names):
        ind = reference_case(name, hw)
        off, on = render_rgb(ind, markers=False), render_rgb(ind, markers=False, shadow=True)
        dark = (on.astype(int) - off).sum(-1)
        row = {"shape": name, "ours: px darker by ≥ 5 (RGB sum)": int((dark <= -5).sum())}
        panels = [off, on, dark]
        if reference is not None:
            res = compare_with_reference(reference, name, hw, shadow=True)
            row.update({"MAD vs taxim [0–255]": round(res["mad"], 3), "correlation": round(res["correlation"], 4)})
            if reference_dark is not None:
                d = compare_darkening(reference_dark, name, hw)
                row.update({"darkening MAD": round(d["mad"], 4), "darkening correlation": round(d["correlation"], 4),
                            "taxim: px darker by ≥ 5 (RGB sum)": int((d["reference"].sum(-1) <= -5).sum())})
                panels += [res["reference"], d["reference"].sum(-1)]
            else:
                panels += [res["reference"], np.zeros(hw)]
        for j, (img, title) in enumerate(zip(panels, cols, strict=True)):
            is_dark = img.ndim == 2
            ax[i, j].imshow(-img if is_dark else img, cmap="magma" if is_dark else None, vmin=0 if is_dark else None,
                            vmax=60 if is_dark else None)
            ax[i, j].set_title(f"{name}: {title}", fontsize=8)
            ax[i, j].axis("off")
        rows.append(row)
    fig.tight_layout()
    return fig, rows

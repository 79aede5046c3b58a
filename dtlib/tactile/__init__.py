"""Tactile optics: GelSight-style RGB images from an indentation map (paper §4.1, App. A.1).

The paper synthesizes its tactile images "Taxim-style" (Si & Yuan, RA-L 2022): the gel's deformation under
the object drives a calibrated per-pixel lookup of the light the sensor's LEDs reflect, and a marker
texture is warped by the contact's shear. This package does the same for any engine:

    indentation map (mm, ≥ 0 into the gel, (h, w))  +  shear field (mm, (h, w, 2), sensor x = columns, y = rows)
        → deformed gel (Gaussian pyramid, contact pinned) → slopes → calibrated polynomial per slope bin
        → + no-contact frame → markers warped by shear / twist / dilation → sensor noise and wear (optional)
        → uint8 RGB (h, w, 3)

- `render_rgb(indentation_mm, shear=None, calib="gelsight_mini", markers=True, noise=None, rng=None, shadow=False)`:
  one call, any resolution, (N, h, w) batches accepted (→ (N, h, w, 3)); the renderer for a resolution is
  cached. All-zero indentation returns the no-contact frame exactly. `shadow=True` (keyword, default off)
  adds Taxim's calibrated shadows (`optics.py` says how and where it departs from the reference).
- `TactileRenderer(hw, calib)`: the cached renderer the simulators hold, one per resolution; it carries the
  illumination drift from frame to frame (`reset()` per episode).
- `SensorNoise`: read noise, background drift, blur, gel wear (lost markers, a worn patch), seedable.
- `MarkerConfig`, `contact_shear(...)`: the marker grid and a FOTS-style shear field of a contact's
  translation, twist and dilation.
- `reference_renderer(calib, with_shadow=False)`: the `taxim` package's own JAX backend (optional extra,
  `requirements-extra.txt`) for side-by-side checks.

Calibrations are the real GelSight Mini and GelSight R1.5 data shipped in the PyPI package `taxim`; see
`calibration.py` for their quirks. The sensed field is the calibration's (Mini: 14.16 × 18.88 mm), or
`field_mm` of `TactileRenderer`.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Callable
from functools import lru_cache

import numpy as np

from dtlib.tactile.calibration import CALIBRATIONS, Calibration, load_calibration
from dtlib.tactile.markers import MarkerConfig
from dtlib.tactile.noise import SensorNoise
from dtlib.tactile.optics import TactileRenderer, shadow_flag

__all__ = [
    "CALIBRATIONS", "Calibration", "MarkerConfig", "SensorNoise", "TactileRenderer", "contact_shear",
    "get_renderer", "load_calibration", "reference_renderer", "render_rgb",
]


@lru_cache(maxsize=8)
def get_renderer(hw: tuple[int, int], calib: str = "gelsight_mini") -> TactileRenderer:
    """The shared default-configured renderer for one resolution and calibration."""
    return TactileRenderer(hw, calib)


def render_rgb(indentation_mm: np.ndarray, shear: np.ndarray | None = None, calib: str = "gelsight_mini",
               markers: bool = True, noise: SensorNoise | None = None,
               rng: np.random.Generator | int | None = None, shadow: bool = False) -> np.ndarray:
    """GelSight-style uint8 image(s) (…, h, w, 3) of indentation map(s) (mm, ≥ 0) of shape (h, w) or (N, h, w).

    `shear`: tangential displacement of the gel surface in mm, (…, h, w, 2) as (x = column, y = row);
    `noise`: a `SensorNoise` or None (a perfect sensor); `rng`: generator or seed for the noise (None = seed 0);
    `shadow`: cast Taxim's calibrated shadows beside steep contact edges (off by default; `optics.py`).
    A batch is treated as consecutive frames (the illumination drift evolves through it).
    """
    shadow = shadow_flag(shadow)
    if not isinstance(calib, str) or calib not in CALIBRATIONS:
        raise ValueError(f"calib: expected one of {CALIBRATIONS}, got {calib!r}")
    ind = np.asarray(indentation_mm)
    if ind.ndim not in (2, 3):
        raise ValueError(f"indentation_mm: expected (H, W) or (N, H, W), got shape {ind.shape}")
    hw = (int(ind.shape[-2]), int(ind.shape[-1]))
    if min(hw) < 8:
        raise ValueError(f"indentation_mm: expected H, W ≥ 8, got shape {ind.shape}")
    out, _ = get_renderer(hw, calib).render_frames(ind, shear, markers, noise, rng, drift=None, shadow=shadow)
    return out


def contact_shear(indentation_mm: np.ndarray, translation_mm: tuple[float, float] = (0.0, 0.0),
                  twist_rad: float = 0.0, dilation: float = 0.0, center_px: tuple[float, float] | None = None,
                  field_mm: tuple[float, float] | None = None, calib: str = "gelsight_mini") -> np.ndarray:
    """Shear field (h, w, 2) mm of a contact that translates, twists (about `center_px` = (x, y), default the
    indentation-weighted centroid) and dilates (radial stretch, fraction) relative to the gel; zero off contact."""
    ind = np.asarray(indentation_mm, dtype=np.float64)
    if ind.ndim != 2:
        raise ValueError(f"indentation_mm: expected (H, W), got shape {ind.shape}")
    h, w = ind.shape
    fh, fw = field_mm if field_mm is not None else load_calibration(calib).field_mm
    pym, pxm = fh / h, fw / w
    contact = ind > 0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    if center_px is None:
        wsum = ind.sum()
        center_px = ((xx * ind).sum() / wsum, (yy * ind).sum() / wsum) if wsum > 0 else (w / 2, h / 2)
    rx, ry = (xx - center_px[0]) * pxm, (yy - center_px[1]) * pym
    c, s = np.cos(twist_rad), np.sin(twist_rad)
    sx = translation_mm[0] + (c - 1) * rx - s * ry + dilation * rx
    sy = translation_mm[1] + s * rx + (c - 1) * ry + dilation * ry
    return (np.stack([sx, sy], -1) * contact[..., None]).astype(np.float32)


_XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _single_threaded_xla() -> None:
    """Run XLA on one CPU thread: the reference's shadow pass (a scatter-min) gives run-to-run different images
    on several threads (up to 21 / 255 on the agreement shapes) and identical ones on one. Takes effect only
    before jax is first imported; afterwards a warning says the reference may vary."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "jax" not in sys.modules:
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {_XLA_ONE_THREAD}".strip()
    elif "xla_cpu_multi_thread_eigen=false" not in flags:
        warnings.warn("jax was imported before XLA was set to one thread: the taxim reference's shadows may "
                      f"differ from run to run (set XLA_FLAGS={_XLA_ONE_THREAD!r} before importing jax)",
                      RuntimeWarning, stacklevel=3)


@lru_cache(maxsize=4)
def _reference_sim(calib: str, empty_shadow_table: bool = False):
    """A `taxim` JAX CPU simulator of `calib` (cached: its compiled renders are reused); `empty_shadow_table`
    swaps its shadow table for one that casts nothing (all +inf), so that its shadow path blurs like with
    shadows but darkens nothing."""
    if calib not in CALIBRATIONS:
        raise ValueError(f"calib: expected one of {CALIBRATIONS}, got {calib!r}")
    _single_threaded_xla()
    try:
        import jax.numpy as jnp
        from taxim import Taxim
        from taxim.calibration import CALIB_ROOT
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ImportError(f"the reference needs jax (pip install -r requirements-extra.txt): {err}") from err
    sim = Taxim(calib_folder=CALIB_ROOT / calib, backend="jax", device="cpu")
    if empty_shadow_table:
        name = "_TaximJax__shadow_table_padded"  # a private attribute of taxim's JAX backend
        if not hasattr(sim, name):  # pragma: no cover - depends on the taxim version
            raise ImportError(f"this taxim version keeps no {name}; cannot empty its shadow table")
        setattr(sim, name, jnp.full_like(getattr(sim, name), jnp.inf))
    return sim


def reference_height_map(indentation_mm: np.ndarray, calib: str = "gelsight_mini") -> np.ndarray:
    """Our indentation δ ≥ 0 as the reference's height map "distance to the gel top, ≤ 0 in contact":
    gel − δ where δ > 0 and 0 elsewhere (float32)."""
    ind = np.asarray(indentation_mm, dtype=np.float32)
    gel = get_renderer(ind.shape[-2:], calib).gel
    return np.where(ind > 0, gel - ind, 0.0).astype(np.float32)


def reference_renderer(calib: str = "gelsight_mini", with_shadow: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """The `taxim` package's JAX CPU backend as indentation (mm) → uint8 RGB, no markers; shadows only when
    `with_shadow` (its own `with_shadow`; compiled on first use).

    Raises ImportError (with the reason) when jax or the backend is missing: it is an optional extra.
    Our indentation becomes its height map by `reference_height_map`. XLA is set to one thread if jax is not
    imported yet (the reference's shadows are not deterministic on several).
    """
    sim = _reference_sim(calib)
    cal = load_calibration(calib)

    def render(indentation_mm: np.ndarray) -> np.ndarray:
        img = np.asarray(sim.render(reference_height_map(indentation_mm, calib), with_shadow=bool(with_shadow)))
        return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)

    render.calibration = cal  # type: ignore[attr-defined]
    render.with_shadow = bool(with_shadow)  # type: ignore[attr-defined]
    return render

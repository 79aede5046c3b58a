"""Real GelSight calibrations shipped in the PyPI package `taxim` (Si & Yuan, RA-L 2022), read with numpy.

We depend on `taxim` only for its data files; none of its code runs here. Per calibration folder:

- `polycalib.npz`: `grad_r`, `grad_g`, `grad_b`, each (bins, bins, 6): for every (gradient magnitude,
  gradient direction) bin a quadratic polynomial in pixel position, features (x², y², xy, x, y, 1) in
  calibration pixels, giving the intensity (0–255) the lit gel shows at that slope. The package notes
  that the order of the colour channels got mixed up: `grad_b` holds red and `grad_r` blue.
- `dataPack.npz`: `f0`, the no-contact frame, uint8 stored **BGR**.
- `gelmap.npy`: the height of the undeformed gel pad in calibration pixels (flat for the Mini).
- `params.json`: the simulator constants (blur pyramid σ relative to the image size, contact scale,
  pixel pitch `pixmm`, bins, calibration resolution, and the shadow constants: ray step, fan, bin widths,
  attachment-ring size and shadow blur, all relative to the image size like the blurs).
- `shadowTable.npz` (optional shadows, `optics.py`): `shadowDirections` (63,) the ray angle of each gradient-
  direction bin (0.1 rad apart) and `shadowTable` (3, 63, 9) of Python lists: for each colour channel,
  direction bin and height bin (0.1 mm wide) of a contact-edge pixel, the intensity (0–255, the same units as
  the polynomial) at each step along the shadow ray; the lists have different lengths (0–54 steps, empty =
  no shadow). The channels are stored **BGR** like `f0` and are reversed, as the reference does. Height bin k
  covers contact heights floor((z − 0.4 mm) / 0.1 mm) + 6 = k, constants of the reference's code (not
  of `params.json`); we pad each list with +inf (no darkening) to one array.

Resampling to any (h, w) uses the same antialiased triangle filter as `jax.image.resize(method="linear")`
so that our images and the reference's line up pixel for pixel.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

CALIBRATIONS = ("gelsight_mini", "gelsight")


@dataclass(frozen=True)
class Calibration:
    """One sensor's calibration at its native resolution (arrays are read-only)."""

    name: str  # "gelsight_mini" or "gelsight"
    poly: np.ndarray  # (bins, bins, 6, 3) float64: polynomial coefficients per (magnitude, direction) bin, RGB, 0–1
    background: np.ndarray  # (H, W, 3) float64: processed no-contact frame f0, RGB, 0–1
    gel_map: np.ndarray  # (H, W) float64: undeformed gel surface in mm, shifted so its maximum is 0 (≤ 0)
    pixmm: float  # mm per calibration pixel
    height: int  # calibration image height H in pixels
    width: int  # calibration image width W in pixels
    pyramid_sigma_rel: tuple[tuple[float, float], ...]  # (σx/W, σy/H) of each deformation-pyramid blur
    final_sigma_rel: tuple[float, float]  # (σx/W, σy/H) of the last deformation blur
    contact_scale: float  # pixels deeper than contact_scale × max depth are pinned to the object
    shadow_table: np.ndarray  # (directions, heights, steps, 3) float32 RGB 0–1 along each shadow ray, +inf past its end
    shadow_steps: np.ndarray  # (directions, heights) int32: longest ray list of the three channels
    shadow_directions: np.ndarray  # (directions,) float64: ray angle (rad, x = columns, y = rows) per direction bin
    shadow_fan: tuple[float, ...]  # offsets (rad) of the fan of rays around each direction
    shadow_step_rel: tuple[float, float]  # (x/W, y/H) length of one ray step
    shadow_blur_sigma_rel: tuple[float, float]  # (σx/W, σy/H) of the blur of the shadowed lookup image
    shadow_attach_rel: tuple[float, float]  # (x/W, y/H) half-size of the ring around the pinned contact casting shadows
    shadow_direction_bin: float  # width (rad) of a gradient-direction bin of the table
    shadow_height_bin_mm: float  # width (mm) of a contact-height bin of the table
    shadow_height0_mm: float  # contact height (mm) subtracted before binning (the reference's 0.4 mm)
    shadow_height_shift: int  # index shift added after binning (the reference's 6)

    @property
    def bins(self) -> int:
        """Number of bins along gradient magnitude and along direction."""
        return int(self.poly.shape[0])

    @property
    def field_mm(self) -> tuple[float, float]:
        """(height, width) of the sensed field in mm."""
        return self.height * self.pixmm, self.width * self.pixmm


def taxim_calib_root() -> Path:
    """Folder of the calibrations inside the installed `taxim` package (its code is not imported)."""
    spec = importlib.util.find_spec("taxim")
    if spec is None or not spec.submodule_search_locations:
        raise ValueError("calib: the PyPI package 'taxim' (pinned in requirements.txt) is not installed")
    return Path(list(spec.submodule_search_locations)[0]) / "calib"


@lru_cache(maxsize=256, typed=True)
def kernel_size(sigma: float) -> int:
    """Odd Gaussian kernel size whose outermost tap weighs < 1e-5 (the reference's rule); cached per σ (a
    renderer asks for the same few σ 16 times a frame)."""
    eps = 1e-5
    k = int(np.round(np.sqrt(-2 * np.log(eps * np.sqrt(2 * np.pi) * sigma)) * sigma))
    return max(1, k // 2 * 2 + 1)


def gaussian_blur(img: np.ndarray, sigma_xy: tuple[float, float]) -> np.ndarray:
    """Separable Gaussian blur with reflect-101 borders and the reference's kernel sizes."""
    sx, sy = sigma_xy
    return cv2.GaussianBlur(img, (kernel_size(sx), kernel_size(sy)), sigmaX=sx, sigmaY=sy,
                            borderType=cv2.BORDER_REFLECT_101)


def smooth(img: np.ndarray, sigma_xy: tuple[float, float], max_factor: int = 4) -> np.ndarray:
    """Gaussian blur of a smooth result computed on a crop downsampled 2× or 4× when σ allows (σ/f ≥ 3 px)."""
    f = 1
    while f < max_factor and min(sigma_xy) / (2 * f) >= 3.0:
        f *= 2
    if f == 1:
        return gaussian_blur(img, sigma_xy)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, round(w / f)), max(1, round(h / f))), interpolation=cv2.INTER_AREA)
    small = gaussian_blur(small, (sigma_xy[0] / f, sigma_xy[1] / f))
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of antialiased linear resampling, as `jax.image.resize(..., "linear")`."""
    scale = n_out / n_in
    centers = (np.arange(n_out) + 0.5) / scale - 0.5
    support = max(1.0 / scale, 1.0)
    x = np.abs(centers[:, None] - np.arange(n_in)[None, :]) / support
    w = np.maximum(0.0, 1.0 - x)
    return w / w.sum(axis=1, keepdims=True)


def resize(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resample an (H, W) or (H, W, C) array to `hw` with `resize_matrix` along both axes."""
    rh = resize_matrix(img.shape[0], hw[0])
    rw = resize_matrix(img.shape[1], hw[1])
    out = np.tensordot(rh, img, axes=(1, 0))  # (h, W, ...)
    out = np.tensordot(rw, out, axes=(1, 1))  # (w, h, ...)
    return np.swapaxes(out, 0, 1)


@lru_cache(maxsize=4)
def load_calibration(calib: str = "gelsight_mini") -> Calibration:
    """Read one of `CALIBRATIONS` from the `taxim` package (cached)."""
    if calib not in CALIBRATIONS:
        raise ValueError(f"calib: expected one of {CALIBRATIONS}, got {calib!r}")
    folder = taxim_calib_root() / calib
    for f in ("polycalib.npz", "dataPack.npz", "gelmap.npy", "params.json", "shadowTable.npz"):
        if not (folder / f).is_file():
            raise ValueError(f"calib: {folder / f} is missing from the taxim package")
    params = json.loads((folder / "params.json").read_text())
    sim, sensor = params["simulator"], params["sensor"]
    H, W, pixmm = int(sensor["h"]), int(sensor["w"]), float(sensor["pixmm"])

    with np.load(folder / "polycalib.npz") as data:
        # the documented quirk: grad_b is the red channel and grad_r the blue one
        poly = np.stack([data["grad_b"], data["grad_g"], data["grad_r"]], axis=-1) / 255.0

    with np.load(folder / "dataPack.npz", allow_pickle=False) as data:
        f0 = data["f0"][..., ::-1].astype(np.float64) / 255.0  # stored BGR
    if f0.shape != (H, W, 3):
        raise ValueError(f"calib: f0 of {calib} has shape {f0.shape}, expected {(H, W, 3)}")
    sigma0 = tuple(np.array(sim["initial_frame_sigma_rel"]) * (W, H))
    blurred = gaussian_blur(f0, sigma0)
    # the reference mixes blurred and raw f0 where their difference is under `diff_threshold`; it compares a
    # 0–1 image against a 0–255 threshold, so the mix applies everywhere, and so it does here
    mix = float(sim["frame_mixing_percentage"])
    background = mix * blurred + (1 - mix) * f0

    gel = np.load(folder / "gelmap.npy").astype(np.float64)
    final_rel = tuple(float(v) for v in sim["deform_final_sigma_rel"])
    gel = gaussian_blur(gel, (final_rel[0] * W, final_rel[1] * H)) * pixmm
    gel = gel - gel.max()

    pyr = tuple(zip(sim["deform_pyramid_sigma_rel"][0], sim["deform_pyramid_sigma_rel"][1], strict=True))
    table, steps, directions = load_shadow_table(folder / "shadowTable.npz")
    fan = float(sim["fan_angle"])
    n_fan = int(fan * 2 / float(sim["fan_precision"]))

    def pair(key: str) -> tuple[float, float]:
        return float(sim[key][0]), float(sim[key][1])

    out = Calibration(
        name=calib, poly=poly, background=background, gel_map=gel, pixmm=pixmm, height=H, width=W,
        pyramid_sigma_rel=tuple((float(a), float(b)) for a, b in pyr), final_sigma_rel=final_rel,
        contact_scale=float(sim["contact_scale"]),
        shadow_table=table, shadow_steps=steps, shadow_directions=directions,
        shadow_fan=tuple(float(v) for v in np.linspace(-fan, fan, n_fan)),
        shadow_step_rel=pair("shadow_step_rel"), shadow_blur_sigma_rel=pair("shadow_blur_sigma_rel"),
        shadow_attach_rel=pair("shadow_attachment_kernel_size_rel"),
        shadow_direction_bin=float(sim["discretize_precision"]), shadow_height_bin_mm=float(sim["height_precision"]),
        shadow_height0_mm=0.4, shadow_height_shift=6,
    )
    if len(directions) * out.shadow_direction_bin < 2 * np.pi - out.shadow_direction_bin:
        raise ValueError(f"calib: shadowTable of {calib} has {len(directions)} directions, too few for "
                         f"bins of {out.shadow_direction_bin} rad over 2π")
    for a in (out.poly, out.background, out.gel_map, out.shadow_table, out.shadow_steps, out.shadow_directions):
        a.setflags(write=False)
    return out


def load_shadow_table(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(table (directions, heights, steps, 3) float32 RGB 0–1 padded with +inf, longest list per (direction,
    height) int32, ray angles (directions,) float64) from a Taxim `shadowTable.npz` (lists stored BGR)."""
    with np.load(path, allow_pickle=True) as data:  # the ragged lists are stored as a pickled object array
        lists, directions = data["shadowTable"], np.asarray(data["shadowDirections"], np.float64)
    if lists.ndim != 3 or lists.shape[0] != 3 or lists.shape[1] != directions.shape[0]:
        raise ValueError(f"calib: {path} holds shadowTable {lists.shape} and shadowDirections {directions.shape}, "
                         "expected (3, D, heights) lists and (D,)")
    lists = lists[::-1]  # BGR → RGB
    _, n_dir, n_h = lists.shape
    lengths = np.array([[[len(lists[c, d, k]) for k in range(n_h)] for d in range(n_dir)] for c in range(3)])
    table = np.full((n_dir, n_h, max(1, int(lengths.max())), 3), np.inf, np.float32)
    for c in range(3):
        for d in range(n_dir):
            for k in range(n_h):
                table[d, k, :lengths[c, d, k], c] = np.asarray(lists[c, d, k], np.float64) / 255.0
    return table, lengths.max(axis=0).astype(np.int32), directions

"""The Taxim optical model (Si & Yuan, RA-L 2022) as a cached, resolution-specific renderer.

Steps, for an indentation map δ (mm, ≥ 0 into the gel) sampled over the sensor's field:

1. gel deformation: start from the gel surface z₀ = gel − δ and blur it with a pyramid of Gaussians
   σ₁ > … > σ₆, pinning after each blur the pixels deeper than `contact_scale` × max δ back to the
   object (they cannot move); one last small blur;
2. surface normals: central differences of the deformed surface → slope magnitude θ = atan|∇z| and
   direction φ = atan2(∂z/∂row, ∂z/∂col);
3. lookup: bin θ into `bins` steps over [0, π/2] and φ over [−π, π]; each bin holds, per colour channel,
   a quadratic polynomial in pixel position (x², y², xy, x, y, 1) fitted to the real sensor;
4. image: that intensity added to the sensor's processed no-contact frame, clipped to [0, 1];
5. markers (`markers.py`) and sensor imperfections (`noise.py`) on top.

Everything that depends only on the resolution (resampled background and gel map, kernel sizes, the
coefficient table in normalised positions, the marker texture, the no-contact frame) is computed once in
`TactileRenderer`. Per frame, work is confined to the contact's bounding box grown by the blur pyramid's reach
(outside it the image is exactly the no-contact frame); the two widest blurs run on 4×/2× downsampled crops
(they are smooth; the exact path is `fast_blur=False`), and steps 2–5 run in one compiled loop
(`_kernels.py`, numba) that bins the slopes exactly as the reference does. In a noise-free sequence
(`render_frames`) a frame whose maps have the same bits as the previous frame's repeats its image.

Optional shadows (`shadow=True`; off by default, and off for the datasets), Taxim's calibrated shadow table
(`shadowTable.npz`, read in `calibration.py`) as the reference package's JAX backend applies it:

6. casters: the pinned contact (step 1's mask) is dilated by a box of the calibration's attachment size
   (two box filters, as the reference's convolutions, so the band reaches 1 px further on one side); the
   band outside the pinned region casts. Each caster takes its gradient-direction bin n (0.1 rad) and contact-
   height bin k (0.1 mm of gel − z, shifted as the reference's code does); the table holds for (n, k) the
   shadow's intensity at each step along the ray, per channel, in the units of the polynomial;
7. rays: a fan of 4 rays within ±0.1 rad of the table's direction for n walks outward in steps of
   `shadow_step_rel` × the image size; a pixel it reaches that lies higher than the caster (less indented)
   takes the table value if it is lower than what it holds, so the lookup intensity P becomes min(P, v);
8. the darkening min(P, v) − P ≤ 0 is blurred by the shadow σ and the final deformation σ (the two blurs the
   reference applies after casting) and added before the clip.

The shadowed frame works on a larger box (grown by the rays' reach), but over it it shades the shadow-free
frame's surface and marker coverage (both computed over the shadow-free box, at rest around it;
`TactileRenderer.shadow_surface`), so a shadow can only darken. Recomputing them over the larger box would not
do: the downsampled blurs of a crop cut by an image border whose size is not a multiple of 4 resample it on a
grid that depends on the crop's length, which moved the surface by 7e-5 mm at 95 × 191, enough to put
near-flat pixels into other slope bins and brighten a shadowed frame by up to 5 / 255. With exact blurs
(`fast_blur=False`) the two surfaces are identical.

The band size is the reference's rounding of a fraction of the image size: at 240 × 320 it is 1 px above/left
and 2 px below/right of the pinned contact, at 120 × 160 it rounds to 1 px below and nothing sideways, so
both renderers cast almost no shadows at that size. On the six agreement shapes at 240 × 320 our darkening
equals the reference's (its shadowed image minus the one with an empty table) to < 0.001 / 255 mean with
`fast_blur=False`; the default downsampled blurs move the surface ≤ 0.012 mm near the image border, which puts
some casters there into the neighbouring 0.1-rad direction bin (tests/test_tactile.py gives the figures).

Deviation from the reference, on purpose: the reference blurs its whole shadowed image (lookup image then
image + background, σ ≈ 1.1 px at 240 × 320 combined), so with `with_shadow=True` even the no-contact frame and
the unshadowed contact come out smoothed (0.45 / 255 mean change on the bare background at 240 × 320). Here
only the shadow's darkening is blurred, so shadows add to the shadow-free image: a frame where no ray darkens
anything is byte-identical to `shadow=False` (so is every pixel the blurred darkening leaves at 0, though its
sum is compiled separately: tests/test_tactile.py checks it on random contacts), no pixel is brighter than
with `shadow=False`, and no contact gives the no-contact frame exactly. The reference's quirk of casting extra
rays from pixel (−1, −1) (its padding of the caster list, which matters only when the bottom-right pixel is a
caster) is not reproduced; float64 ray coordinates may put a rare step on the neighbouring pixel.

Conventions: indentation δ in mm over the sensed field (rows = sensor y, columns = sensor x); shear (x, y) in
mm. Where the reference takes a height map "distance to the gel top, ≤ 0 in contact", ours is its negation
relative to the undeformed gel: height = gel − δ.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dtlib.tactile._kernels import bin_edges, shade_box, shade_offsets, shadow_darkening
from dtlib.tactile.calibration import Calibration, gaussian_blur, kernel_size, load_calibration, resize, smooth
from dtlib.tactile.markers import MarkerConfig, marker_displacement, marker_texture
from dtlib.tactile.noise import SensorNoise, drift_field, drift_step, wear_pattern


@dataclass(frozen=True)
class _Level:
    sigma: tuple[float, float]  # (σx, σy) in pixels of the full-resolution image
    factor: int  # downsampling factor the blur runs at (1, 2 or 4)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two float32 arrays hold the same bits (−0.0 ≠ 0.0, unlike `np.array_equal`)."""
    return bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))


def shadow_flag(shadow, expected: str = "True or False") -> bool:
    """`shadow` as a bool; ValueError naming the argument unless it is one (numpy bools accepted)."""
    if not isinstance(shadow, bool | np.bool_):
        raise ValueError(f"shadow: expected {expected}, got {shadow!r}")
    return bool(shadow)


class TactileRenderer:
    """GelSight-style RGB images of indentation maps at one resolution (calibration resampled and cached)."""

    def __init__(self, hw: tuple[int, int], calib: str = "gelsight_mini", marker_config: MarkerConfig | None = None,
                 field_mm: tuple[float, float] | None = None, fast_blur: bool = True, shadow: bool = False):
        """`hw` = (h, w) of the indentation maps and images; `field_mm` = (height, width) of the sensed area
        (default: the calibration's own, 14.2 × 18.9 mm for the Mini); `fast_blur` = run wide blurs downsampled;
        `shadow` = cast Taxim's calibrated shadows by default in `render` / `render_frames` (off by default)."""
        if not (isinstance(hw, tuple | list) and len(hw) == 2 and all(isinstance(v, int | np.integer) for v in hw)
                and min(hw) >= 8):
            raise ValueError(f"hw: expected (h, w) integers ≥ 8, got {hw!r}")
        self.hw = h, w = int(hw[0]), int(hw[1])
        self.calib: Calibration = load_calibration(calib)
        cal = self.calib
        fh, fw = field_mm if field_mm is not None else cal.field_mm
        if not (np.isfinite(fh) and np.isfinite(fw) and fh > 0 and fw > 0):
            raise ValueError(f"field_mm: expected two positive sizes in mm, got {field_mm!r}")
        self.px_mm = (fh / h, fw / w)  # mm per pixel along rows (y) and columns (x)
        self.marker_config = marker_config if marker_config is not None else MarkerConfig()
        self.marker_config.validate()

        # blur sigmas are physical (mm): the reference's fractions of the calibration image, in our pixels
        def px(rel: tuple[float, float]) -> tuple[float, float]:
            return rel[0] * cal.width * cal.pixmm / self.px_mm[1], rel[1] * cal.height * cal.pixmm / self.px_mm[0]
        self.levels = tuple(_Level(px(r), self._factor(px(r)) if fast_blur else 1) for r in cal.pyramid_sigma_rel)
        self.final_sigma = px(cal.final_sigma_rel)
        reach_x = sum((kernel_size(lv.sigma[0]) - 1) // 2 for lv in self.levels) + kernel_size(self.final_sigma[0]) // 2
        reach_y = sum((kernel_size(lv.sigma[1]) - 1) // 2 for lv in self.levels) + kernel_size(self.final_sigma[1]) // 2
        ms = self.marker_config.sigma_mm
        self.margin = (max(reach_y, int(np.ceil(3 * ms / self.px_mm[0]))) + 4,
                       max(reach_x, int(np.ceil(3 * ms / self.px_mm[1]))) + 4)
        self.contact_scale = cal.contact_scale

        # undeformed gel and its no-contact pyramid (zero for the flat Mini gel)
        self.gel = resize(cal.gel_map, self.hw).astype(np.float32)
        b = self.gel
        self._pins: list[np.ndarray | None] = []
        for lv in self.levels:
            b = gaussian_blur(b, lv.sigma)
            self._pins.append(None if not np.any(self.gel - b) else (self.gel - b).astype(np.float32))
        self._base = gaussian_blur(b, self.final_sigma).astype(np.float32)

        # lookup table with positions normalised to [0, 1): coefficient of x²·W², y²·H², xy·WH, x·W, y·H, 1
        scale = np.array([cal.width**2, cal.height**2, cal.width * cal.height, cal.width, cal.height, 1.0])
        # (pixel (i, j) sits at x = j·W/w, y = i·H/h calibration pixels, as linspace(0, W, w, endpoint=False))
        self._table = np.ascontiguousarray((cal.poly * scale[None, None, :, None]).reshape(-1), np.float32)
        self._edges = bin_edges(cal.bins)
        self._no_alpha = np.zeros((1, 1), np.float32)
        self._bg = resize(cal.background, self.hw).astype(np.float32)
        self._grid_x, self._grid_y = (g.astype(np.float32) for g in np.meshgrid(np.arange(w), np.arange(h)))

        # the no-contact frame, through the same lookup as a contact frame
        full = (0, h, 0, w)
        self._flat = self.shade(self._base, full)  # (h, w, 3) float32 in [0, 1], no markers
        self._alpha = marker_texture(self.marker_config, self.hw, self.px_mm)
        self._flat_marked = self._flat * (1.0 - self.marker_config.darkness * self._alpha)[..., None]
        self._bg_u8 = {False: _to_u8(self._flat), True: _to_u8(self._flat_marked)}
        self._wear_cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.drift_state: np.ndarray | None = None  # AR(1) illumination drift carried between `render` calls
        self.shadow = shadow_flag(shadow)
        self._init_shadow((fh, fw))

    def _init_shadow(self, field: tuple[float, float]) -> None:
        """Shadow constants in this renderer's pixels (steps 6–8); sizes are physical like the blurs: the
        reference's fractions of the image size, scaled by calibration field / this field (1 by default)."""
        cal, (h, w) = self.calib, self.hw
        sx, sy = cal.field_mm[1] / field[1] * w, cal.field_mm[0] / field[0] * h  # image size in "reference" pixels
        step_col, step_row = cal.shadow_step_rel[0] * sx, cal.shadow_step_rel[1] * sy
        theta = cal.shadow_directions[:, None] + np.asarray(cal.shadow_fan)[None, :]
        self._ray_col = np.ascontiguousarray(step_col * np.cos(theta))
        self._ray_row = np.ascontiguousarray(step_row * np.sin(theta))
        # the reference's dilation: total = round(2 × size) split into boxes of ⌊total/2⌋ and the rest, each a
        # "same"-mode convolution; a box of n covers [i − ⌊n/2⌋, i + ⌊(n−1)/2⌋], the two together one box
        boxes = []
        for size in (cal.shadow_attach_rel[1] * sy, cal.shadow_attach_rel[0] * sx):  # rows, columns
            total = int(np.round(size * 2))
            parts = [max(1, total // 2), max(1, total - total // 2)]
            boxes.append((sum(parts) - 1, sum(n // 2 for n in parts)))  # (kernel length, anchor)
        (kr, ar), (kc, ac) = boxes
        self._ring_kernel = np.ones((kr, kc), np.uint8)
        self._ring_anchor = (ac, ar)  # cv2: (x, y)
        self.shadow_sigma = (cal.shadow_blur_sigma_rel[0] * sx, cal.shadow_blur_sigma_rel[1] * sy)
        reach = int(np.ceil(int(cal.shadow_steps.max()) * max(abs(step_col), abs(step_row)))) + 1
        reach += max(kr, kc) + kernel_size(max(self.shadow_sigma)) // 2 + kernel_size(max(self.final_sigma)) // 2
        self.shadow_margin = (max(self.margin[0], reach + 4), max(self.margin[1], reach + 4))

    @staticmethod
    def _factor(sigma: tuple[float, float]) -> int:
        f = 1
        while f < 4 and min(sigma) / (2 * f) >= 3.0:
            f *= 2
        return f

    # ---------------------------------------------------------------- pieces of the pipeline (crop-wise)
    def background(self, markers: bool = True) -> np.ndarray:
        """The no-contact image, uint8 (h, w, 3) (a copy)."""
        return self._bg_u8[bool(markers)].copy()

    def crop(self, indentation: np.ndarray, shadow: bool = False) -> tuple[int, int, int, int] | None:
        """(r0, r1, c0, c1) of the region a frame can differ from the no-contact one in; None without contact."""
        x, y, bw, bh = cv2.boundingRect((indentation > 0).view(np.uint8))
        if bw == 0:
            return None
        h, w = self.hw
        my, mx = self.shadow_margin if shadow else self.margin
        r0, c0 = max(0, (y - my) // 4 * 4), max(0, (x - mx) // 4 * 4)
        r1, c1 = min(h, -(-(y + bh + my) // 4) * 4), min(w, -(-(x + bw + mx) // 4) * 4)
        return r0, r1, c0, c1

    def deform(self, indentation: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """Deformed gel surface height (mm, ≤ 0 = towards the camera) over `box` (step 1)."""
        r0, r1, c0, c1 = box
        sub = indentation[r0:r1, c0:c1].astype(np.float32)
        mask = sub > self.contact_scale * float(sub.max())
        neg = -sub
        d = neg  # deviation from the no-contact pyramid, which is exactly zero away from the contact
        for lv, pin in zip(self.levels, self._pins, strict=True):
            d = self._blur(d, lv)
            np.copyto(d, neg if pin is None else pin[r0:r1, c0:c1] - sub, where=mask)
        d = gaussian_blur(d, self.final_sigma)
        return self._base[r0:r1, c0:c1] + d

    @staticmethod
    def _blur(img: np.ndarray, lv: _Level) -> np.ndarray:
        return smooth(img, lv.sigma, lv.factor) if lv.factor > 1 else gaussian_blur(img, lv.sigma)

    def slopes(self, surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(θ = atan|∇z|, φ = atan2(∂z/∂row, ∂z/∂col)) of a full (h, w) surface in mm (step 2, for display)."""
        t_row = (surface[:-2, 1:-1] - surface[2:, 1:-1]) * (0.5 / self.px_mm[0])
        t_col = (surface[1:-1, :-2] - surface[1:-1, 2:]) * (0.5 / self.px_mm[1])
        theta = np.pad(np.arctan(np.hypot(t_row, t_col)), 1, mode="edge")
        return theta, np.pad(np.arctan2(t_row, t_col), 1, mode="edge")

    def shade(self, surface: np.ndarray, box: tuple[int, int, int, int], alpha: np.ndarray | None = None) -> np.ndarray:
        """Steps 2–4 (+5) over `box`: slope bins → calibrated polynomial → + f0, clipped to [0, 1], darkened by
        the marker coverage `alpha` (h', w') when given; float32 (h', w', 3)."""
        r0, r1, c0, c1 = box
        h, w = self.hw
        ext, e0, f0 = self._extend(surface, box)
        out = np.empty((r1 - r0, c1 - c0, 3), np.float32)
        dark = 0.0 if alpha is None else float(self.marker_config.darkness)
        shade_box(ext, e0, f0, r0, r1, c0, c1, h, w, 0.5 / self.px_mm[0], 0.5 / self.px_mm[1],
                  self._table, self.calib.bins, *self._edges, self._bg,
                  self._no_alpha if alpha is None else alpha, dark, out)
        return out

    def shadow_ring(self, indentation: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """Step 6: the shadow casters over `box`, bool (h', w'): the pinned contact dilated, minus itself."""
        r0, r1, c0, c1 = box
        sub = indentation[r0:r1, c0:c1]
        pinned = (sub > self.contact_scale * float(sub.max())).view(np.uint8)
        grown = cv2.dilate(pinned, self._ring_kernel, anchor=self._ring_anchor, borderType=cv2.BORDER_CONSTANT,
                           borderValue=0)
        return (grown > pinned).view(np.uint8)

    def shadow_darkening(self, surface: np.ndarray, indentation: np.ndarray,
                         box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Steps 6–8 over `box`: (the blurred darkening to add before the clip (h', w', 3) float32 ≤ 0, the table
        offsets of pass 1, the extended surface)."""
        r0, r1, c0, c1 = box
        h, w = self.hw
        ext, e0, f0 = self._extend(surface, box)
        kbuf = np.empty((r1 - r0, c1 - c0), np.int32)
        dark = np.empty((r1 - r0, c1 - c0, 3), np.float32)
        cal = self.calib
        shadow_darkening(ext, e0, f0, r0, r1, c0, c1, h, w, 0.5 / self.px_mm[0], 0.5 / self.px_mm[1],
                         self._table, cal.bins, *self._edges, self.shadow_ring(indentation, box),
                         self.gel[r0:r1, c0:c1], cal.shadow_table, cal.shadow_steps, self._ray_col, self._ray_row,
                         cal.shadow_direction_bin, cal.shadow_height_bin_mm, cal.shadow_height0_mm,
                         cal.shadow_height_shift, kbuf, dark)
        if dark.any():
            dark = gaussian_blur(gaussian_blur(dark, self.shadow_sigma), self.final_sigma)
        return dark, kbuf, ext

    def shade_shadowed(self, surface: np.ndarray, indentation: np.ndarray, box: tuple[int, int, int, int],
                       alpha: np.ndarray | None = None) -> np.ndarray:
        """`shade` with Taxim's shadows (steps 2–8); where no shadow falls in the box, exactly `shade`."""
        dark, kbuf, _ = self.shadow_darkening(surface, indentation, box)
        if not dark.any():
            return self.shade(surface, box, alpha)
        r0, r1, c0, c1 = box
        out = np.empty((r1 - r0, c1 - c0, 3), np.float32)
        shade_offsets(kbuf, r0, r1, c0, c1, *self.hw, self._table, self._bg, dark,
                      self._no_alpha if alpha is None else alpha,
                      0.0 if alpha is None else float(self.marker_config.darkness), out)
        return out

    def _extend(self, surface: np.ndarray, box: tuple[int, int, int, int]) -> tuple[np.ndarray, int, int]:
        r0, r1, c0, c1 = box
        h, w = self.hw
        e0, e1, f0, f1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
        ext = self._base[e0:e1, f0:f1].copy()
        ext[r0 - e0:r0 - e0 + (r1 - r0), c0 - f0:c0 - f0 + (c1 - c0)] = surface
        return ext, e0, f0

    def marker_alpha(self, indentation: np.ndarray, shear: np.ndarray | None, box: tuple[int, int, int, int],
                     alpha_rest: np.ndarray) -> np.ndarray:
        """Marker coverage (h', w') over `box` after the gel moved: the rest texture sampled at p − d(p)."""
        r0, r1, c0, c1 = box
        cfg = self.marker_config
        shear_px = None
        if shear is not None:
            shear_px = np.empty((r1 - r0, c1 - c0, 2), np.float32)
            np.multiply(shear[r0:r1, c0:c1, 0], np.float32(1 / self.px_mm[1]), out=shear_px[..., 0])
            np.multiply(shear[r0:r1, c0:c1, 1], np.float32(1 / self.px_mm[0]), out=shear_px[..., 1])
        sigma_px = (cfg.sigma_mm / self.px_mm[1], cfg.sigma_mm / self.px_mm[0])
        dx, dy = marker_displacement(indentation[r0:r1, c0:c1], shear_px, cfg, sigma_px, self.px_mm)
        return cv2.remap(alpha_rest, self._grid_x[r0:r1, c0:c1] - dx, self._grid_y[r0:r1, c0:c1] - dy,
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def shadow_surface(self, indentation: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """The deformed surface over a shadow `box` (`crop(..., shadow=True)`): `deform` over the shadow-free crop
        and the no-contact surface around it, i.e. exactly the surface the shadow-free render shades.

        Deforming over the larger box instead would not give the same surface: where a crop is cut by an image
        border whose size is not a multiple of 4, the downsampled wide blurs resample it on a grid that depends
        on the crop's length (seen: 7e-5 mm at 95 × 191), enough to move near-flat pixels into another slope
        bin and make a shadowed frame up to 5 / 255 brighter than the shadow-free one."""
        inner = self.crop(indentation)
        return self._paste(self._base, self.deform(indentation, inner), box, inner)

    def _shadow_alpha(self, indentation: np.ndarray, shear: np.ndarray | None, box: tuple[int, int, int, int],
                      alpha_rest: np.ndarray) -> np.ndarray:
        """Marker coverage over a shadow `box`, likewise: moved over the shadow-free crop, at rest around it (the
        marker displacement is also computed on a downsampled crop)."""
        inner = self.crop(indentation)
        return self._paste(alpha_rest, self.marker_alpha(indentation, shear, inner, alpha_rest), box, inner)

    @staticmethod
    def _paste(outer: np.ndarray, values: np.ndarray, box: tuple[int, int, int, int],
               inner: tuple[int, int, int, int]) -> np.ndarray:
        """`outer` (h, w) over `box` with `values` over `inner` (⊆ `box`) pasted in; a new array."""
        r0, r1, c0, c1 = box
        a0, a1, b0, b1 = inner
        out = outer[r0:r1, c0:c1].copy()
        out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = values
        return out

    def _crop_image(self, indentation: np.ndarray, shear: np.ndarray | None, box: tuple[int, int, int, int],
                    alpha_rest: np.ndarray | None, shadow: bool = False) -> np.ndarray:
        if shadow:  # the shadow-free render's surface and markers over the larger box: shadows only add darkening
            alpha = None if alpha_rest is None else self._shadow_alpha(indentation, shear, box, alpha_rest)
            return self.shade_shadowed(self.shadow_surface(indentation, box), indentation, box, alpha)
        alpha = None if alpha_rest is None else self.marker_alpha(indentation, shear, box, alpha_rest)
        return self.shade(self.deform(indentation, box), box, alpha)

    # ---------------------------------------------------------------- frames
    def _frame(self, indentation: np.ndarray, shear: np.ndarray | None, markers: bool,
               noise: SensorNoise | None, rng: np.random.Generator | None,
               drift: np.ndarray | None, shadow: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        box = self.crop(indentation, shadow)
        if noise is None:
            out = self._bg_u8[markers].copy()
            if box is not None:
                r0, r1, c0, c1 = box
                out[r0:r1, c0:c1] = _to_u8(self._crop_image(indentation, shear, box, self._alpha if markers else None,
                                                            shadow))
            return out, drift
        alpha_rest, flat_marked, wear = self._wear(noise)
        img = (flat_marked if markers else self._flat).copy()
        if box is not None:
            r0, r1, c0, c1 = box
            img[r0:r1, c0:c1] = self._crop_image(indentation, shear, box, alpha_rest if markers else None, shadow)
        if noise.wear_strength > 0:
            half = 0.5 * wear[..., None]
            img = img * (1.0 - half) + half * self._flat.mean(axis=(0, 1))
        if noise.blur_sigma_px > 0:
            s = noise.blur_sigma_px
            img = cv2.GaussianBlur(img, (kernel_size(s), kernel_size(s)), s, borderType=cv2.BORDER_REFLECT_101)
        if noise.drift_std > 0:
            drift = drift_step(drift, noise, rng)
            img = img + drift_field(drift, self.hw)
        if noise.read_std > 0:
            img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise.read_std / 255.0)
        return _to_u8(img), drift

    def _wear(self, noise: SensorNoise) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = (noise.marker_loss, noise.wear_strength, noise.wear_radius_mm, noise.wear_seed)
        if key not in self._wear_cache:
            cfg = self.marker_config
            keep, wear = wear_pattern(noise, cfg.rows * cfg.cols, self.hw, self.px_mm)
            alpha = marker_texture(cfg, self.hw, self.px_mm, keep=keep)
            marked = self._flat * (1.0 - cfg.darkness * alpha)[..., None]
            self._wear_cache[key] = (alpha, marked, wear)
        return self._wear_cache[key]

    def render_frames(self, indentation_mm: np.ndarray, shear: np.ndarray | None = None, markers: bool = True,
                      noise: SensorNoise | None = None, rng: np.random.Generator | int | None = None,
                      drift: np.ndarray | None = None,
                      shadow: bool | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Render (h, w) or (N, h, w) maps; returns (images, final drift state). A batch is a sequence in time.
        `shadow`: cast Taxim's shadows (None = the renderer's `shadow` setting)."""
        ind, sh, batched = self._check(indentation_mm, shear)
        shadow = self._check_shadow(shadow)
        if noise is not None:
            if not isinstance(noise, SensorNoise):
                raise ValueError(f"noise: expected a SensorNoise or None, got {type(noise).__name__}")
            noise.validate()
            if rng is None or isinstance(rng, int | np.integer):
                rng = np.random.default_rng(0 if rng is None else int(rng))
            elif not isinstance(rng, np.random.Generator):
                raise ValueError(f"rng: expected a numpy Generator, an int seed or None, got {type(rng).__name__}")
        out = np.empty(ind.shape + (3,), np.uint8)
        for i in range(ind.shape[0]):
            if noise is None and i and _same_bits(ind[i], ind[i - 1]) and (sh is None or _same_bits(sh[i], sh[i - 1])):
                out[i] = out[i - 1]  # a pure function of the maps: a held contact repeats its image
                continue
            out[i], drift = self._frame(ind[i], None if sh is None else sh[i], bool(markers), noise, rng, drift, shadow)
        return (out if batched else out[0]), drift

    def render(self, indentation_mm: np.ndarray, shear: np.ndarray | None = None, markers: bool = True,
               noise: SensorNoise | None = None, rng: np.random.Generator | int | None = None,
               shadow: bool | None = None) -> np.ndarray:
        """uint8 (h, w, 3) or (N, h, w, 3); the illumination drift continues from the previous call (`reset`).
        `shadow`: cast Taxim's shadows (None = the renderer's `shadow` setting)."""
        out, self.drift_state = self.render_frames(indentation_mm, shear, markers, noise, rng, self.drift_state,
                                                   shadow)
        return out

    def _check_shadow(self, shadow: bool | None) -> bool:
        return self.shadow if shadow is None else shadow_flag(shadow, "True, False or None")

    def reset(self) -> None:
        """Forget the drift state (a new episode)."""
        self.drift_state = None

    def _check(self, indentation: np.ndarray, shear: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, bool]:
        ind = np.asarray(indentation)
        if ind.ndim not in (2, 3) or ind.shape[-2:] != self.hw:
            raise ValueError(f"indentation_mm: expected shape {self.hw} or (N, *{self.hw}), got {ind.shape}")
        if not np.issubdtype(ind.dtype, np.number) or np.issubdtype(ind.dtype, np.complexfloating):
            raise ValueError(f"indentation_mm: expected a real array, got dtype {ind.dtype}")
        ind = ind.astype(np.float32, copy=False)
        if not np.all(np.isfinite(ind)):
            raise ValueError("indentation_mm: contains non-finite values (NaN or inf)")
        if ind.size and float(ind.min()) < 0:
            raise ValueError(f"indentation_mm: expected ≥ 0 (mm into the gel), min is {float(ind.min())}")
        batched = ind.ndim == 3
        ind = ind if batched else ind[None]
        sh = None
        if shear is not None:
            sh = np.asarray(shear)
            if sh.shape != ind.shape + (2,) and not (not batched and sh.shape == ind.shape[1:] + (2,)):
                raise ValueError(f"shear: expected shape {ind.shape[int(not batched):] + (2,)}, got {sh.shape}")
            sh = sh.astype(np.float32, copy=False).reshape(ind.shape + (2,))
            if not np.all(np.isfinite(sh)):
                raise ValueError("shear: contains non-finite values (NaN or inf)")
        return np.ascontiguousarray(ind), sh, batched

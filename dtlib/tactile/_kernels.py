"""Per-pixel loops of the optical model, compiled with numba (steps 2–4 of `optics.py`, fused in one pass).

numpy would need (n, 6, 3) temporaries for the per-pixel polynomial and is ~10× slower on them; the loop
below reads each pixel's surface neighbours, bins its slope as the reference does (floor of atan|∇z| and
of atan2 + π over the bin width), gathers the bin's 18 coefficients and evaluates the polynomial, with no
temporaries. The bins come from a cheap arctangent (error < 0.005 rad) corrected against the exact bin
edges (tan of the magnitude edges, unit vectors of the direction edges), so no libm call is needed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def bin_edges(nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tan of the magnitude-bin edges, cos and sin of the direction-bin edges), each (nb + 1,)."""
    k = np.arange(nb + 1, dtype=np.float64)
    theta = np.minimum(k * (0.5 * np.pi / (nb - 1)), 0.5 * np.pi)
    tan = np.where(theta < 0.5 * np.pi, np.tan(theta), np.inf)
    beta = k * (2 * np.pi / (nb - 1)) - np.pi
    return tan, np.cos(beta), np.sin(beta)


@njit(cache=True, inline="always")
def _atan01(r: float) -> float:  # pragma: no cover - compiled
    return r * (0.7853981633974483 + 0.273 * (1.0 - r))


@njit(cache=True, inline="always")
def _bin_offsets(ext: np.ndarray, e0: int, f0: int, r0: int, r1: int, c0: int, c1: int, h: int, w: int,
                 k_row: float, k_col: float, nb: int, tan_edge: np.ndarray, cos_edge: np.ndarray,
                 sin_edge: np.ndarray, kbuf: np.ndarray) -> None:  # pragma: no cover - compiled
    """Pass 1: each pixel's offset into the coefficient table, the slope bins exactly as the reference's."""
    s_mag = (nb - 1) / (0.5 * math.pi)
    s_dir = (nb - 1) / (2.0 * math.pi)
    k_flat = min(int(math.pi * s_dir), nb - 1) * 18
    for i in range(r0, r1):
        ci = min(max(i, 1), h - 2)
        for j in range(c0, c1):
            cj = min(max(j, 1), w - 2)
            t_row = (ext[ci - 1 - e0, cj - f0] - ext[ci + 1 - e0, cj - f0]) * k_row
            t_col = (ext[ci - e0, cj - 1 - f0] - ext[ci - e0, cj + 1 - f0]) * k_col
            m = math.sqrt(t_row * t_row + t_col * t_col)
            if m == 0.0:  # flat gel: bin (0, φ = 0)
                k = k_flat
            else:
                # branch-free: approximate arctangent, then one step against the exact bin edges
                r = min(m, 1.0 / m)
                a0 = _atan01(r)
                a = a0 if m <= 1.0 else 0.5 * math.pi - a0
                im = min(int(a * s_mag), nb - 1)
                im -= int(im > 0 and m < tan_edge[im])
                im += int(im < nb - 1 and m >= tan_edge[im + 1])
                ax, ay = abs(t_col), abs(t_row)
                if ax == 0.0 or ay == 0.0 or ax == ay:  # exactly on a bin edge: round as the reference does
                    idr = min(int((math.atan2(t_row, t_col) + math.pi) * s_dir), nb - 1)
                else:
                    a0 = _atan01(min(ax, ay) / max(ax, ay))
                    a = 0.5 * math.pi - a0 if ay > ax else a0
                    a = math.pi - a if t_col < 0.0 else a
                    a = -a if t_row < 0.0 else a
                    idr = min(max(int((a + math.pi) * s_dir), 0), nb - 1)
                    idr -= int(idr > 0 and cos_edge[idr] * t_row - sin_edge[idr] * t_col < 0.0)
                    idr += int(idr < nb - 1 and cos_edge[idr + 1] * t_row - sin_edge[idr + 1] * t_col >= 0.0)
                k = (im * nb + idr) * 18
            kbuf[i - r0, j - c0] = k


@njit(cache=True, nogil=True, fastmath={"contract", "arcp", "nsz", "reassoc"})
def shade_box(ext: np.ndarray, e0: int, f0: int, r0: int, r1: int, c0: int, c1: int, h: int, w: int,
              k_row: float, k_col: float, table: np.ndarray, nb: int, tan_edge: np.ndarray,
              cos_edge: np.ndarray, sin_edge: np.ndarray, bg: np.ndarray, alpha: np.ndarray, dark: float,
              out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Write clip(f0 + P_bin(x, y), 0, 1) · (1 − dark · alpha) for image pixels [r0:r1, c0:c1] into `out`
    (r1-r0, c1-c0, 3); `alpha` is the crop's marker coverage (read only when dark > 0).

    `ext` holds the deformed surface (mm) over rows [e0, …) and columns [f0, …), one pixel beyond the box
    where the image allows; slopes at the image border repeat their inner neighbour's (the reference pads
    its gradient maps by edge values). `table` is (nb·nb·18,): 6 monomials × 3 channels per bin, positions
    normalised to [0, 1).
    """
    kbuf = np.empty((r1 - r0, c1 - c0), np.int32)  # pass 1: each pixel's table offset
    _bin_offsets(ext, e0, f0, r0, r1, c0, c1, h, w, k_row, k_col, nb, tan_edge, cos_edge, sin_edge, kbuf)
    for i in range(r0, r1):  # pass 2: gather and evaluate (no branches, so the loads overlap)
        y = i / h
        yy = y * y
        for j in range(c0, c1):
            x = j / w
            xx = x * x
            xy = x * y
            k = kbuf[i - r0, j - c0]
            shade = 1.0 - dark * alpha[i - r0, j - c0] if dark > 0.0 else 1.0
            for c in range(3):
                v = (table[k + c] * xx + table[k + 3 + c] * yy + table[k + 6 + c] * xy
                     + table[k + 9 + c] * x + table[k + 12 + c] * y + table[k + 15 + c] + bg[i, j, c])
                out[i - r0, j - c0, c] = min(max(v, 0.0), 1.0) * shade


@njit(cache=True, nogil=True, fastmath={"contract", "arcp", "nsz", "reassoc"})
def shadow_darkening(ext: np.ndarray, e0: int, f0: int, r0: int, r1: int, c0: int, c1: int, h: int, w: int,
                     k_row: float, k_col: float, table: np.ndarray, nb: int, tan_edge: np.ndarray,
                     cos_edge: np.ndarray, sin_edge: np.ndarray, ring: np.ndarray, gel: np.ndarray,
                     shadow_table: np.ndarray, shadow_steps: np.ndarray, ray_col: np.ndarray, ray_row: np.ndarray,
                     dir_bin: float, height_bin: float, height0: float, height_shift: int,
                     kbuf: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Taxim's shadow casting over the box [r0:r1, c0:c1]: fills `kbuf` (r1-r0, c1-c0) with the table offsets of
    pass 1 and `out` (r1-r0, c1-c0, 3) with the darkening min(0, v − P_bin) ≤ 0 of the lookup image, where v is
    the lowest shadow-table value of the rays that reach the pixel (0 where none does).

    Each pixel of `ring` (the crop's shadow-casting band around the pinned contact) takes its gradient-direction
    bin n = ⌊(φ + π) / dir_bin⌋ and contact-height bin k = ⌊(gel − z − height0) / height_bin⌋ + height_shift
    (no shadow outside the table), then walks the fan of rays `ray_col[n, f]`, `ray_row[n, f]` (one step, in
    pixels): step s lands on pixel (⌊i + (s+1)·ray_row⌋, ⌊j + (s+1)·ray_col⌋) truncated toward zero, and
    where that pixel is inside the image and the caster is deeper (z lower) than it, the table's value
    `shadow_table[n, k, s]` is a candidate for that pixel's minimum. Rays leaving the box are cut off (the
    caller's margin keeps them inside).
    """
    _bin_offsets(ext, e0, f0, r0, r1, c0, c1, h, w, k_row, k_col, nb, tan_edge, cos_edge, sin_edge, kbuf)
    hb, wb = r1 - r0, c1 - c0
    vmin = np.full((hb, wb, 3), np.inf, np.float32)
    n_dir, n_h = shadow_steps.shape
    n_fan = ray_col.shape[1]
    for i in range(r0, r1):
        ci = min(max(i, 1), h - 2)
        for j in range(c0, c1):
            if not ring[i - r0, j - c0]:
                continue
            cj = min(max(j, 1), w - 2)
            t_row = (ext[ci - 1 - e0, cj - f0] - ext[ci + 1 - e0, cj - f0]) * k_row
            t_col = (ext[ci - e0, cj - 1 - f0] - ext[ci - e0, cj + 1 - f0]) * k_col
            phi = math.atan2(t_row, t_col) if t_row != 0.0 or t_col != 0.0 else 0.0
            n = min(max(int(math.floor((phi + math.pi) / dir_bin)), 0), n_dir - 1)
            z = ext[i - e0, j - f0]
            k = int(math.floor((gel[i - r0, j - c0] - z - height0) / height_bin)) + height_shift
            if k < 0 or k >= n_h:
                continue
            steps = shadow_steps[n, k]
            for f in range(n_fan):
                dc, dr = ray_col[n, f], ray_row[n, f]
                for s in range(steps):
                    x = int(j + (s + 1) * dc)  # int(): truncation toward zero, as the reference's cast
                    y = int(i + (s + 1) * dr)
                    if x < 0 or x >= w or y < 0 or y >= h or x < c0 or x >= c1 or y < r0 or y >= r1:
                        continue
                    if not z < ext[y - e0, x - f0]:
                        continue
                    for c in range(3):
                        v = shadow_table[n, k, s, c]
                        if v < vmin[y - r0, x - c0, c]:
                            vmin[y - r0, x - c0, c] = v
    for i in range(r0, r1):
        y = i / h
        yy = y * y
        for j in range(c0, c1):
            x = j / w
            xx = x * x
            xy = x * y
            kk = kbuf[i - r0, j - c0]
            for c in range(3):
                v = vmin[i - r0, j - c0, c]
                d = 0.0
                if v < np.inf:
                    p = (table[kk + c] * xx + table[kk + 3 + c] * yy + table[kk + 6 + c] * xy
                         + table[kk + 9 + c] * x + table[kk + 12 + c] * y + table[kk + 15 + c])
                    d = min(v - p, 0.0)
                out[i - r0, j - c0, c] = d


@njit(cache=True, nogil=True, fastmath={"contract", "arcp", "nsz", "reassoc"})
def shade_offsets(kbuf: np.ndarray, r0: int, r1: int, c0: int, c1: int, h: int, w: int, table: np.ndarray,
                  bg: np.ndarray, extra: np.ndarray, alpha: np.ndarray, dark: float,
                  out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Pass 2 of `shade_box` from precomputed table offsets, with `extra` (r1-r0, c1-c0, 3) added before the clip:
    clip(f0 + P_bin(x, y) + extra, 0, 1) · (1 − dark · alpha).

    Kept apart from `shade_box`'s own pass 2 on purpose: folding the two into one loop with an "is there
    an extra term" branch measured 6.8 vs 4.8 ms a shadowed 240×320 frame (`bench/tactile_render.py`)."""
    for i in range(r0, r1):
        y = i / h
        yy = y * y
        for j in range(c0, c1):
            x = j / w
            xx = x * x
            xy = x * y
            k = kbuf[i - r0, j - c0]
            shade = 1.0 - dark * alpha[i - r0, j - c0] if dark > 0.0 else 1.0
            for c in range(3):
                v = (table[k + c] * xx + table[k + 3 + c] * yy + table[k + 6 + c] * xy
                     + table[k + 9 + c] * x + table[k + 12 + c] * y + table[k + 15 + c] + bg[i, j, c]
                     + extra[i - r0, j - c0, c])
                out[i - r0, j - c0, c] = min(max(v, 0.0), 1.0) * shade

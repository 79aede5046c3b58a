"""dtlib.tactile and dtlib.tactile.shapes: against a plain re-implementation of Taxim, the taxim package's own JAX
backend (optional extra), and properties that hold whatever the calibration (background exactness, depth
monotonicity, marker motion along the shear, seeds, input shapes, bad input)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dtlib.tactile import (
    MarkerConfig,
    SensorNoise,
    TactileRenderer,
    contact_shear,
    get_renderer,
    load_calibration,
    reference_renderer,
    render_rgb,
)
from dtlib.tactile.calibration import kernel_size, resize, resize_matrix
from dtlib.tactile.diagnostics import REFERENCE_SHAPES, compare_with_reference, pipeline_stages
from dtlib.tactile.shapes import PRIMITIVES, TASK_OBJECTS, indentation_map

HW = (120, 160)
QUIET = SensorNoise(read_std=0.0, drift_std=0.0, blur_sigma_px=0.0, marker_loss=0.0, wear_strength=0.0)



def plain_lookup(hm: np.ndarray, cal) -> np.ndarray:
    """Plain-numpy Taxim lookup of a height map (pixels, (h, w)): slope bins → per-bin polynomial (no background)."""
    h, w = hm.shape
    dzdx = (hm[2:, 1:-1] - hm[:-2, 1:-1]) / 2 * h / cal.height
    dzdy = (hm[1:-1, 2:] - hm[1:-1, :-2]) / 2 * w / cal.width
    mag = np.pad(np.arctan(np.hypot(dzdx, dzdy)), 1, mode="edge")
    ang = np.pad(np.where(np.hypot(dzdx, dzdy) > 0, np.arctan2(dzdx, dzdy), 0.0), 1, mode="edge")
    nb = cal.bins
    im = np.floor(mag / (0.5 * np.pi / (nb - 1))).astype(int)
    idr = np.floor((ang + np.pi) / (2 * np.pi / (nb - 1))).astype(int)
    yy, xx = np.meshgrid(np.linspace(0, cal.height, h, endpoint=False),
                         np.linspace(0, cal.width, w, endpoint=False), indexing="ij")
    feats = np.stack([xx * xx, yy * yy, xx * yy, xx, yy, np.ones_like(xx)], -1)
    return np.einsum("hwk,hwkc->hwc", feats, cal.poly[im, idr])


def plain_taxim(ind: np.ndarray, calib: str = "gelsight_mini") -> np.ndarray:
    """The Taxim pipeline written out full-frame in float64 numpy from the calibration files (no crop, no
    downsampled blur, no compiled loop): our independent reference when jax is not installed."""
    cal = load_calibration(calib)
    h, w = ind.shape
    gel = resize(cal.gel_map, (h, w))
    joined = gel - ind

    def blur(img, rel):
        sx, sy = rel[0] * w, rel[1] * h
        return cv2.GaussianBlur(img, (kernel_size(sx), kernel_size(sy)), sx, sigmaY=sy,
                                borderType=cv2.BORDER_REFLECT_101)

    mask = ind > cal.contact_scale * ind.max()
    z = joined.copy()
    for rel in cal.pyramid_sigma_rel:
        z = blur(z, rel)
        z[mask] = joined[mask]
    z = blur(z, cal.final_sigma_rel) / cal.pixmm
    hm = -z
    img = plain_lookup(hm, cal) + resize(cal.background, (h, w))
    return np.clip(np.clip(img, 0, 1) * 255 + 0.5, 0, 255).astype(np.uint8)


def sphere(hw=HW, depth=1.0, radius=4.0, center=(0.0, 0.0)):
    return indentation_map("sphere", hw, depth, center_mm=center, radius=radius)


# ------------------------------------------------------------------------------------------ calibration
def test_resize_matrix_rows_sum_to_one_and_halving_is_the_1331_filter():
    m = resize_matrix(8, 4)
    assert np.allclose(m.sum(1), 1)
    assert np.allclose(m[1, 1:5], np.array([1, 3, 3, 1]) / 8)
    assert np.allclose(resize(np.full((480, 640, 3), 0.3), (60, 80)), 0.3)


def test_calibration_channel_quirks_are_undone():
    cal = load_calibration("gelsight_mini")
    from dtlib.tactile.calibration import taxim_calib_root

    root = taxim_calib_root() / "gelsight_mini"
    with np.load(root / "polycalib.npz") as d:
        assert np.allclose(cal.poly[..., 0], d["grad_b"] / 255) and np.allclose(cal.poly[..., 2], d["grad_r"] / 255)
    with np.load(root / "dataPack.npz") as d:
        f0 = d["f0"].astype(float) / 255
    # the processed background is f0 (stored BGR) reversed to RGB, lightly smoothed
    assert np.abs(cal.background - f0[..., ::-1]).mean() < 0.02
    assert np.abs(cal.background - f0).mean() > 2 * np.abs(cal.background - f0[..., ::-1]).mean()
    assert cal.gel_map.max() == 0 and cal.gel_map.min() >= -1e-9  # the Mini's gel is flat


def test_unknown_calibration_is_refused():
    with pytest.raises(ValueError, match="calib"):
        render_rgb(np.zeros(HW), calib="digit")
    with pytest.raises(ValueError, match="calib"):
        TactileRenderer(HW, calib="nope")


# ------------------------------------------------------------------------------------------ optics
@pytest.mark.parametrize("markers", [False, True])
def test_zero_indentation_returns_the_background_exactly(markers):
    r = get_renderer(HW)
    out = render_rgb(np.zeros(HW), markers=markers)
    assert out.dtype == np.uint8 and out.shape == HW + (3,)
    assert np.array_equal(out, r.background(markers=markers))
    # shear without contact moves nothing
    assert np.array_equal(render_rgb(np.zeros(HW), shear=np.ones(HW + (2,)), markers=markers), out)


def test_background_is_f0_plus_the_flat_slope_polynomial():
    cal = load_calibration("gelsight_mini")
    h, w = HW
    yy, xx = np.meshgrid(np.arange(h) * cal.height / h, np.arange(w) * cal.width / w, indexing="ij")
    feats = np.stack([xx * xx, yy * yy, xx * yy, xx, yy, np.ones_like(xx)], -1)
    flat_bin = int(np.floor(np.pi / (2 * np.pi / (cal.bins - 1))))
    expect = np.clip(resize(cal.background, HW) + feats @ cal.poly[0, flat_bin], 0, 1) * 255
    assert np.abs(get_renderer(HW).background(markers=False) - expect).max() <= 0.51


@pytest.mark.parametrize("name", ["sphere", "box", "usb_plug", "gear_teeth"])
def test_agrees_with_plain_full_frame_taxim(name):
    ind = indentation_map(name, HW, 0.8, center_mm=(3.0, -2.0))
    ref = plain_taxim(ind).astype(int)
    err = np.abs(TactileRenderer(HW, fast_blur=False).render(ind, markers=False).astype(int) - ref)
    # float32 vs float64: a slope on a bin edge may land in the neighbouring bin, nothing more
    assert err.mean() < 0.05 and (err > 2).mean() < 0.002, (err.mean(), (err > 2).mean())
    fast = np.abs(render_rgb(ind, markers=False).astype(int) - ref)
    assert fast.mean() < 0.5, fast.mean()


def test_contact_at_the_image_corner_matches_full_frame():
    ind = sphere(depth=0.8, center=(-9.0, -6.8))  # lowest point near the top-left corner
    ref = plain_taxim(ind).astype(int)
    err = np.abs(TactileRenderer(HW, fast_blur=False).render(ind, markers=False).astype(int) - ref)
    assert err.mean() < 0.05 and (err > 2).mean() < 0.002, (err.mean(), (err > 2).mean())


def test_curved_gel_calibration_renders():
    out0 = render_rgb(np.zeros(HW), calib="gelsight", markers=False)
    out = render_rgb(sphere(), calib="gelsight", markers=False)
    assert out.shape == HW + (3,) and np.abs(out.astype(int) - out0).mean() > 1
    assert np.abs(out.astype(int) - plain_taxim(sphere(), "gelsight")).mean() < 1.0


def test_response_grows_with_depth():
    bg = get_renderer(HW).background(markers=False).astype(int)
    changes, areas = [], []
    for d in (0.1, 0.3, 0.6, 1.0, 1.5):
        diff = np.abs(render_rgb(sphere(depth=d), markers=False).astype(int) - bg).sum(-1)
        changes.append(diff.sum())
        areas.append((diff > 6).sum())
    assert np.all(np.diff(changes) > 0), changes
    assert np.all(np.diff(areas) > 0), areas


def test_batch_is_the_stack_of_frames():
    maps = np.stack([sphere(depth=d) for d in (0.0, 0.5, 1.0)])
    shear = np.stack([contact_shear(m, (0.2, 0.0)) for m in maps])
    batch = render_rgb(maps, shear=shear)
    assert batch.shape == (3,) + HW + (3,)
    for i in range(3):
        assert np.array_equal(batch[i], render_rgb(maps[i], shear=shear[i]))


def test_pipeline_stages_end_in_the_rendered_image():
    ind, r = sphere(), get_renderer(HW)
    st_ = pipeline_stages(r, ind, contact_shear(ind, (0.2, 0.0)))
    assert np.array_equal(st_["shading"], render_rgb(ind, markers=False))
    assert np.array_equal(st_["image"], render_rgb(ind, shear=contact_shear(ind, (0.2, 0.0))))
    assert st_["deformed"].min() < -0.9 and st_["theta"].max() > 0.1 and st_["displacement"][..., 0].max() > 1


def test_any_resolution_and_field():
    for hw in ((60, 80), (97, 131), (240, 320)):
        out = render_rgb(indentation_map("hex_prism", hw, 0.6))
        assert out.shape == hw + (3,)
    r = TactileRenderer((96, 128), field_mm=(18.0, 24.0))
    assert r.render(indentation_map("sphere", (96, 128), 0.8, field_mm=(18.0, 24.0))).shape == (96, 128, 3)


# ------------------------------------------------------------------------------------------ markers
def marker_shift(img: np.ndarray, still: np.ndarray, plain: np.ndarray, ind: np.ndarray) -> np.ndarray:
    """Mean (dx, dy) px of the dark-dot centroids of the markers resting well inside the contact."""
    from dtlib.tactile.markers import marker_centers

    cfg = MarkerConfig()
    half = int(min(ind.shape[1] / cfg.cols, ind.shape[0] / cfg.rows) / 2)
    inner = cv2.erode((ind > 0).astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    yy, xx = np.mgrid[-half:half, -half:half]
    shifts = []
    for x, y in marker_centers(cfg, ind.shape).astype(int):
        if not inner[y, x]:
            continue
        win = (slice(y - half, y + half), slice(x - half, x + half))
        c = []
        for im in (still, img):
            dark = np.clip(1 - (im[win].astype(float) + 1) / (plain[win].astype(float) + 1), 0, 1).mean(-1)
            c.append(np.array([(dark * xx).sum(), (dark * yy).sum()]) / dark.sum())
        shifts.append(c[1] - c[0])
    assert len(shifts) >= 4
    return np.mean(shifts, axis=0)


@pytest.mark.parametrize("t", [(0.3, 0.0), (-0.3, 0.0), (0.0, 0.3), (0.0, -0.3), (0.2, -0.2)])
def test_markers_move_along_the_shear(t):
    hw = (240, 320)
    ind = indentation_map("box", hw, 0.6, size=(9.0, 7.0))
    shift = marker_shift(render_rgb(ind, shear=contact_shear(ind, t)), render_rgb(ind),
                         render_rgb(ind, markers=False), ind)
    px = np.array(t) / get_renderer(hw).px_mm[::-1]
    assert np.dot(shift, px) > 0.8 * np.dot(px, px), (shift, px)  # inside the contact markers follow it
    assert abs(np.cross(shift, px)) < 0.2 * np.dot(px, px), (shift, px)  # and not sideways


def test_twist_rotates_markers_and_pressing_dilates_them():
    hw = (240, 320)
    ind = indentation_map("box", hw, 0.6, size=(9.0, 9.0))
    cfg = MarkerConfig(dilation=0.0)
    r = TactileRenderer(hw, marker_config=cfg)
    s = contact_shear(ind, twist_rad=0.15)
    from dtlib.tactile.markers import marker_displacement

    dx, dy = marker_displacement(ind, s / 0.059, cfg, (17.0, 17.0), r.px_mm)
    yy, xx = np.mgrid[0:hw[0], 0:hw[1]] - np.array([hw[0] / 2, hw[1] / 2])[:, None, None]
    inside = ind > 0
    assert ((xx * dy - yy * dx)[inside]).mean() > 0  # counter-clockwise in (x right, y down) = positive twist
    dx, dy = marker_displacement(ind, None, MarkerConfig(dilation=0.5), (17.0, 17.0), r.px_mm)
    ring = (np.hypot(xx, yy) > 90) & (np.hypot(xx, yy) < 110)
    assert ((xx * dx + yy * dy)[ring]).mean() > 0  # outward


# ------------------------------------------------------------------------------------------ noise, wear
def test_noise_is_seeded_and_only_when_asked():
    ind = sphere()
    a = render_rgb(ind, noise=SensorNoise(), rng=np.random.default_rng(7))
    b = render_rgb(ind, noise=SensorNoise(), rng=np.random.default_rng(7))
    c = render_rgb(ind, noise=SensorNoise(), rng=np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(render_rgb(ind, noise=SensorNoise(), rng=3), render_rgb(ind, noise=SensorNoise(), rng=3))
    clean = render_rgb(ind)
    assert 0.5 < np.abs(a.astype(int) - clean).mean() < 10


def test_quiet_noise_is_the_clean_image_and_full_marker_loss_removes_markers():
    ind = sphere()
    assert np.array_equal(render_rgb(ind, noise=QUIET), render_rgb(ind))
    gone = render_rgb(np.zeros(HW), noise=QUIET.__class__(**{**QUIET.__dict__, "marker_loss": 1.0}))
    assert np.array_equal(gone, get_renderer(HW).background(markers=False))


def test_worn_patch_lowers_contrast_where_it_is():
    n = SensorNoise(read_std=0, drift_std=0, blur_sigma_px=0, marker_loss=0, wear_strength=1.0, wear_seed=1)
    r = get_renderer(HW)
    _, wear = r._wear(n)[1:]
    worn = render_rgb(np.zeros(HW), markers=False, noise=n).astype(float)
    clean = r.background(markers=False).astype(float)
    spot, far = wear > 0.8, wear < 0.05
    assert worn[spot].std(0).mean() < clean[spot].std(0).mean()
    assert np.abs(worn[far] - clean[far]).max() <= 3


def test_drift_is_slow_and_resettable():
    n = SensorNoise(read_std=0, drift_std=4.0, drift_rho=0.99, blur_sigma_px=0, marker_loss=0, wear_strength=0)
    r = TactileRenderer(HW)
    rng = np.random.default_rng(0)
    means = np.array([r.render(np.zeros(HW), noise=n, rng=rng).mean() for _ in range(200)])
    steps = np.abs(np.diff(means)).mean()
    assert steps < 0.4 * means.std() and 0.3 < means.std() < 12, (steps, means.std())
    r.reset()
    assert r.drift_state is None


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("bad, match", [
    (-np.ones(HW), "indentation_mm"),
    (np.full(HW, np.nan), "indentation_mm"),
    (np.full(HW, np.inf), "indentation_mm"),
    (np.zeros(160), "indentation_mm"),
    (np.zeros((1, 2) + HW), "indentation_mm"),
    (np.zeros((4, 4)), "indentation_mm"),
])
def test_bad_indentation_is_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        render_rgb(bad)


def test_bad_shear_noise_rng_are_refused():
    with pytest.raises(ValueError, match="shear"):
        render_rgb(np.zeros(HW), shear=np.zeros(HW))
    with pytest.raises(ValueError, match="shear"):
        render_rgb(sphere(), shear=np.full(HW + (2,), np.nan))
    with pytest.raises(ValueError, match="noise"):
        render_rgb(np.zeros(HW), noise="loud")
    with pytest.raises(ValueError, match="noise.read_std"):
        render_rgb(np.zeros(HW), noise=SensorNoise(read_std=-1))
    with pytest.raises(ValueError, match="rng"):
        render_rgb(np.zeros(HW), noise=SensorNoise(), rng="seed")
    with pytest.raises(ValueError, match="indentation_mm"):
        get_renderer(HW).render(np.zeros((60, 80)))
    with pytest.raises(ValueError, match="hw"):
        TactileRenderer((4, 4))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(h=st.integers(8, 48), w=st.integers(8, 48), n=st.integers(0, 3), depth=st.floats(0.0, 2.0),
       cx=st.floats(-8, 8), cy=st.floats(-6, 6), seed=st.integers(0, 2**16))
def test_property_any_shape_gives_uint8_rgb_of_that_shape(h, w, n, depth, cx, cy, seed):
    ind = indentation_map("sphere", (h, w), depth, center_mm=(cx, cy), radius=3.0)
    maps = np.stack([ind] * n) if n else ind
    out = render_rgb(maps, noise=SensorNoise() if seed % 2 else None, rng=seed)
    assert out.dtype == np.uint8 and out.shape == maps.shape + (3,)
    if depth == 0 and seed % 2 == 0:
        assert np.array_equal(out if n == 0 else out[0], get_renderer((h, w)).background())


# ------------------------------------------------------------------------------------------ shapes
@pytest.mark.parametrize("name", sorted(TASK_OBJECTS) + sorted(PRIMITIVES))
def test_shapes_are_valid_indentation_maps(name):
    ind = indentation_map(name, HW, 0.7)
    assert ind.dtype == np.float32 and ind.shape == HW
    assert np.all(np.isfinite(ind)) and ind.min() >= 0
    assert 0.6 < ind.max() <= 0.7 + 1e-6 and 0 < (ind > 0).mean() < 1


def test_nine_task_objects_over_four_tasks():
    assert len(TASK_OBJECTS) == 9
    assert {o.task for o in TASK_OBJECTS.values()} == {"peg_in_hole", "usb_insert", "gear_assembly",
                                                       "tool_stabilization"}
    with pytest.raises(ValueError, match="shape"):
        indentation_map("teapot", HW)
    with pytest.raises(ValueError, match="depth_mm"):
        indentation_map("sphere", HW, -1.0)


# ------------------------------------------------------------------------------------------ the reference
@pytest.fixture(scope="module")
def reference():
    try:
        return reference_renderer("gelsight_mini")
    except ImportError as err:
        pytest.skip(f"the taxim JAX reference is not installed (optional extra, requirements-extra.txt): {err}")


@pytest.mark.parametrize("name", list(REFERENCE_SHAPES))
def test_agrees_with_the_taxim_reference(reference, name):
    result = compare_with_reference(reference, name)
    mad, corr = result["mad"], result["correlation"]
    print(f"{name}: MAD {mad:.3f}, correlation {corr:.4f}")
    assert mad <= 4.0 and corr >= 0.95


# ------------------------------------------------------------------------------------------ shadows
SHW = (240, 320)  # shadows need this size: at 120 × 160 the reference's caster band rounds to almost nothing


def plain_shadow_darkening(ind: np.ndarray, calib: str = "gelsight_mini") -> np.ndarray:
    """Taxim's shadow pass written out full-frame in float64 numpy (deformation as `plain_taxim`, caster band
    by explicit shifts, all rays at once with np.minimum.at): the darkening (h, w, 3) in 0–1 units added
    before the clip, for `TactileRenderer(..., fast_blur=False)`."""
    cal = load_calibration(calib)
    h, w = ind.shape
    gel = resize(cal.gel_map, (h, w))
    joined = gel - ind

    def blur(img, s):
        return cv2.GaussianBlur(img, (kernel_size(s[0]), kernel_size(s[1])), s[0], sigmaY=s[1],
                                borderType=cv2.BORDER_REFLECT_101)

    mask = ind > cal.contact_scale * ind.max()
    z = joined.copy()
    for rel in cal.pyramid_sigma_rel:
        z = blur(z, (rel[0] * w, rel[1] * h))
        z[mask] = joined[mask]
    z = blur(z, (cal.final_sigma_rel[0] * w, cal.final_sigma_rel[1] * h))
    # caster band: two "same"-mode box convolutions per axis (a box of n covers i - n//2 … i + (n-1)//2)
    grown = mask.copy()
    for axis, (size, n_px) in enumerate(((cal.shadow_attach_rel[1], h), (cal.shadow_attach_rel[0], w))):
        total = int(np.round(size * n_px * 2))
        for n in (max(1, total // 2), max(1, total - total // 2)):
            acc = np.zeros_like(grown)
            for off in range(-(n // 2), (n - 1) // 2 + 1):
                acc |= np.roll(grown, -off, axis=axis) & _inside(n_px, off, axis, grown.shape)
            grown = acc
    ys, xs = np.nonzero(grown & ~mask)
    t_row = np.pad((z[:-2, 1:-1] - z[2:, 1:-1]) / 2 * h / cal.height / cal.pixmm, 1, mode="edge")
    t_col = np.pad((z[1:-1, :-2] - z[1:-1, 2:]) / 2 * w / cal.width / cal.pixmm, 1, mode="edge")
    phi = np.where(np.hypot(t_row, t_col) > 0, np.arctan2(t_row, t_col), 0.0)
    n_dir = np.floor((phi[ys, xs] + np.pi) / cal.shadow_direction_bin).astype(int)
    k = np.floor(((gel - z)[ys, xs] - cal.shadow_height0_mm) / cal.shadow_height_bin_mm).astype(int) + 6
    keep = (k >= 0) & (k < cal.shadow_table.shape[1])
    ys, xs, n_dir, k = ys[keep], xs[keep], n_dir[keep], k[keep]
    steps = np.arange(1, cal.shadow_table.shape[2] + 1)
    theta = cal.shadow_directions[n_dir][:, None] + np.asarray(cal.shadow_fan)[None, :]  # (P, F)
    cx = (xs[:, None, None] + cal.shadow_step_rel[0] * w * steps * np.cos(theta)[..., None]).astype(int)
    cy = (ys[:, None, None] + cal.shadow_step_rel[1] * h * steps * np.sin(theta)[..., None]).astype(int)
    ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    cxc, cyc = np.clip(cx, 0, w - 1), np.clip(cy, 0, h - 1)
    ok &= z[ys, xs][:, None, None] < z[cyc, cxc]
    vals = cal.shadow_table[n_dir, k]  # (P, S, 3), +inf past each list
    vmin = np.full((h, w, 3), np.inf)
    p, f, s = np.nonzero(ok)
    for c in range(3):
        np.minimum.at(vmin[..., c], (cyc[p, f, s], cxc[p, f, s]), vals[p, s, c])
    # the lookup intensity P (no background) at each pixel, as plain_taxim
    hm = -z / cal.pixmm
    lookup = plain_lookup(hm, cal)
    dark = np.where(np.isfinite(vmin), np.minimum(vmin - lookup, 0.0), 0.0)
    dark = blur(dark, (cal.shadow_blur_sigma_rel[0] * w, cal.shadow_blur_sigma_rel[1] * h))
    return blur(dark, (cal.final_sigma_rel[0] * w, cal.final_sigma_rel[1] * h))


def _inside(n_px: int, off: int, axis: int, shape: tuple[int, int]) -> np.ndarray:
    """Where np.roll by -off along `axis` did not wrap around (zero padding)."""
    idx = np.arange(n_px) + off
    ok = (idx >= 0) & (idx < n_px)
    return ok[:, None] if axis == 0 else ok[None, :]


def edge_contact(hw=SHW, depth=0.05, contact_left=True, edge_col=200):
    """A flat-topped contact over one side of a vertical edge (a plate pressed `depth` mm)."""
    cols = np.arange(hw[1])[None, :]
    side = cols < edge_col if contact_left else cols >= edge_col
    return np.broadcast_to(np.where(side, depth, 0.0), hw).astype(np.float32).copy()


def test_shadows_are_off_by_default_and_settable_per_call():
    ind = indentation_map("box", SHW, 0.8, size=(8.0, 6.0), center_mm=(1.5, -1.0), angle_rad=0.4)
    plain, shadowed = render_rgb(ind), render_rgb(ind, shadow=True)
    assert np.array_equal(render_rgb(ind, shadow=False), plain) and not np.array_equal(shadowed, plain)
    r = TactileRenderer(SHW, shadow=True)
    assert TactileRenderer(SHW).shadow is False and r.shadow is True
    assert np.array_equal(r.render(ind), shadowed) and np.array_equal(r.render(ind, shadow=False), plain)
    batch = render_rgb(np.stack([ind, np.zeros(SHW, np.float32)]), shadow=True)
    assert np.array_equal(batch[0], shadowed) and np.array_equal(batch[1], get_renderer(SHW).background())


def test_shadows_match_a_plain_full_frame_shadow_pass():
    r = TactileRenderer(SHW, fast_blur=False)
    for name in ("box", "sphere", "usb_plug"):
        ind = indentation_map(name, SHW, 0.8, center_mm=(1.5, -1.0), angle_rad=0.4)
        from dtlib.tactile.diagnostics import darkening_map

        ours, ref = darkening_map(r, ind) / 255.0, plain_shadow_darkening(ind)
        assert ref.min() < -0.05, name  # the case casts a real shadow
        err = np.abs(ours - ref)
        # float32 vs float64: a caster on a bin edge may pick the neighbouring direction or height bin
        assert err.mean() < 1e-5 and (err > 0.01).mean() < 0.001, (name, err.mean(), (err > 0.01).mean())


def test_shadow_darkens_beside_a_tall_contact_edge():
    ind = indentation_map("box", SHW, 0.8, size=(8.0, 6.0), center_mm=(1.5, -1.0), angle_rad=0.4)
    for markers in (False, True):
        change = render_rgb(ind, markers=markers, shadow=True).astype(int) - render_rgb(ind, markers=markers)
        assert change.max() <= 0  # shadows only darken
        diff = change.sum(-1)
        dark = diff <= -15
        assert dark.sum() > 300, dark.sum()
        r = get_renderer(SHW)
        k = 2 * max(r.shadow_margin) + 1
        near = cv2.dilate((ind > 0).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        pinned = ind > r.contact_scale * ind.max()
        assert not np.any(dark & ~near)  # beside the contact, within the rays' reach
        assert (dark & ~pinned).sum() > 0.9 * dark.sum()  # on the gel around the contact, not on it
        far = ~cv2.dilate(near.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert np.array_equal(diff[far], np.zeros(far.sum(), int))


@pytest.mark.parametrize("markers", [False, True])
def test_shadow_without_contact_is_the_background_exactly(markers):
    for hw in (HW, SHW):
        assert np.array_equal(render_rgb(np.zeros(hw), markers=markers, shadow=True),
                              get_renderer(hw).background(markers=markers))
    assert np.array_equal(render_rgb(np.zeros(HW), markers=markers, shadow=True, noise=QUIET),
                          get_renderer(HW).background(markers=markers))


def test_shadow_is_identical_where_the_table_casts_nothing():
    # a shallow plate whose only edge faces +x: every caster's gradient-direction bin (φ = π) holds no
    # shadow in the Mini table below 0.6 mm (checked against the reference in the jax test below)
    cal = load_calibration("gelsight_mini")
    assert cal.shadow_steps[-1, :8].max() == 0
    for depth in (0.02, 0.05, 0.3):
        ind = edge_contact(depth=depth)
        for markers in (False, True):
            assert np.array_equal(render_rgb(ind, markers=markers, shadow=True), render_rgb(ind, markers=markers))
    # the mirrored plate does cast: the table is what decides, not the depth
    assert not np.array_equal(render_rgb(edge_contact(depth=0.05, contact_left=False), shadow=True),
                              render_rgb(edge_contact(depth=0.05, contact_left=False)))


def test_shadow_calibration_is_read_from_the_taxim_files():
    from dtlib.tactile.calibration import taxim_calib_root

    for calib in ("gelsight_mini", "gelsight"):
        cal = load_calibration(calib)
        with np.load(taxim_calib_root() / calib / "shadowTable.npz", allow_pickle=True) as d:
            lists, directions = d["shadowTable"], d["shadowDirections"]
        assert np.array_equal(cal.shadow_directions, directions)
        n_dir, n_h, n_s, _ = cal.shadow_table.shape
        assert (n_dir, n_h) == lists.shape[1:] and cal.shadow_fan == pytest.approx((-0.1, -0.1 / 3, 0.1 / 3, 0.1))
        for d_, k in ((45, 2), (10, 5), (0, 0)):
            for c in range(3):  # stored BGR: our channel c is the file's 2 − c
                v = np.asarray(lists[2 - c, d_, k], float) / 255
                assert np.allclose(cal.shadow_table[d_, k, :len(v), c], v, atol=1e-6)
                assert np.all(np.isinf(cal.shadow_table[d_, k, len(v):, c]))
            assert cal.shadow_steps[d_, k] == max(len(lists[c, d_, k]) for c in range(3))


def test_bad_shadow_argument_is_refused_and_bad_input_still_is():
    with pytest.raises(ValueError, match="shadow"):
        render_rgb(np.zeros(HW), shadow="yes")
    with pytest.raises(ValueError, match="shadow"):
        TactileRenderer(HW, shadow=1)
    with pytest.raises(ValueError, match="shadow"):
        get_renderer(HW).render(np.zeros(HW), shadow="on")
    for bad in (-np.ones(HW), np.full(HW, np.nan), np.zeros(160), np.zeros((4, 4))):
        with pytest.raises(ValueError, match="indentation_mm"):
            render_rgb(bad, shadow=True)
    with pytest.raises(ValueError, match="calib"):
        render_rgb(np.zeros(HW), calib="digit", shadow=True)
    with pytest.raises(ValueError, match="shear"):
        render_rgb(sphere(), shear=np.zeros(HW), shadow=True)


def test_curved_gel_calibration_casts_shadows_too():
    ind = indentation_map("box", SHW, 0.8, size=(8.0, 6.0), center_mm=(1.5, -1.0), angle_rad=0.4)
    out = render_rgb(ind, calib="gelsight", markers=False, shadow=True).astype(int)
    assert (out - render_rgb(ind, calib="gelsight", markers=False)).sum(-1).min() < -15
    assert np.array_equal(render_rgb(np.zeros(SHW), calib="gelsight", shadow=True),
                          get_renderer(SHW, "gelsight").background())


@pytest.fixture(scope="module")
def reference_shadow():
    try:
        from dtlib.tactile.diagnostics import reference_darkening

        return reference_renderer("gelsight_mini", with_shadow=True), reference_darkening("gelsight_mini")
    except ImportError as err:
        pytest.skip(f"the taxim JAX reference is not installed (optional extra, requirements-extra.txt): {err}")


@pytest.mark.parametrize("name", list(REFERENCE_SHAPES))
def test_agrees_with_the_taxim_reference_with_shadows(reference_shadow, name):
    from dtlib.tactile.diagnostics import compare_darkening

    ref, ref_dark = reference_shadow
    result = compare_with_reference(ref, name, shadow=True)
    mad, corr = result["mad"], result["correlation"]
    dark = compare_darkening(ref_dark, name)
    exact = compare_darkening(ref_dark, name, renderer=TactileRenderer(SHW, fast_blur=False))
    print(f"{name}: MAD {mad:.3f}, correlation {corr:.4f}; shadows alone: MAD {dark['mad']:.4f}, correlation "
          f"{dark['correlation']:.4f} (exact blurs: {exact['mad']:.4f}, {exact['correlation']:.4f})")
    assert mad <= 4.0 and corr >= 0.95
    assert dark["reference"].min() < -10  # the reference casts a real shadow here
    # the fast (downsampled) wide blurs move the surface ≤ 0.012 mm near the image border, enough to put a
    # caster into the neighbouring 0.1-rad direction bin; with exact blurs the shadows are the reference's
    assert dark["mad"] <= 0.1 and dark["correlation"] >= 0.85
    assert exact["mad"] <= 0.01 and exact["correlation"] >= 0.999


def test_the_reference_casts_where_ours_does(reference_shadow):
    from dtlib.tactile.diagnostics import darkening_map

    ref, ref_dark = reference_shadow
    r = get_renderer(SHW)
    for depth in (0.02, 0.05, 0.3):  # the plate whose edge faces +x: nothing cast, by either
        ind = edge_contact(depth=depth)
        assert np.abs(ref_dark(ind)).max() < 1e-3 and not darkening_map(r, ind).any()
    ind = indentation_map("sphere", SHW, 0.02, radius=4.0)  # a barely touching sphere: both cast the same
    a, b = darkening_map(r, ind), ref_dark(ind)
    assert b.min() < -20 and np.abs(a - b).max() < 1.0
    z = np.zeros(SHW, np.float32)
    assert np.array_equal(ref(z), ref(z))  # deterministic (XLA on one thread)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(h=st.integers(24, 240), w=st.integers(24, 320), depth=st.floats(0.0, 2.0), cx=st.floats(-8, 8),
       cy=st.floats(-6, 6), name=st.sampled_from(["box", "sphere", "gear_teeth"]))
@example(h=95, w=191, depth=1.0, cx=0.0, cy=2.0, name="gear_teeth")  # was 5/255 brighter (CI, once)
def test_property_shadows_only_darken_and_vanish_without_contact(h, w, depth, cx, cy, name):
    from dtlib.tactile.diagnostics import darkening_map

    ind = indentation_map(name, (h, w), depth, center_mm=(cx, cy))
    # The shadowed render works on a larger box than the shadow-free one but shades the shadow-free surface and
    # marker coverage over it, and adds a darkening ≤ 0 before the (monotone) clip and marker factor, so it is
    # never brighter, and byte-identical wherever that darkening is 0 (that sum is compiled apart from the
    # shadow-free one's, but rounds the same: checked here). The example above broke this while the
    # shadowed path re-deformed the gel over its larger box: the downsampled wide blurs of a crop cut by an
    # image border that is not a multiple of 4 (95 rows) depend on the crop's length; the surface moved by
    # 7e-5 mm and near-flat pixels took other slope bins (the marker displacement is downsampled the same way).
    no_shadow = (darkening_map(get_renderer((h, w)), ind) == 0).all(-1)
    for markers in (False, True):
        plain, shadowed = render_rgb(ind, markers=markers), render_rgb(ind, markers=markers, shadow=True)
        assert shadowed.dtype == np.uint8 and shadowed.shape == (h, w, 3)
        assert (shadowed.astype(int) - plain).max() <= 0, markers
        assert np.array_equal(shadowed[no_shadow], plain[no_shadow]), markers
    if depth == 0:
        assert np.array_equal(render_rgb(ind, shadow=True), get_renderer((h, w)).background())


def test_the_shadowed_surface_is_the_shadow_free_one():
    # the shadowed path shades the surface deformed over the shadow-free box (no contact around it): with exact
    # blurs that is also the deformation over its whole larger box (the downsampled ones differ by 7e-5 mm here)
    ind = indentation_map("gear_teeth", (95, 191), 1.0, center_mm=(0.0, 2.0))
    for fast in (False, True):
        r = TactileRenderer((95, 191), fast_blur=fast)
        box, inner = r.crop(ind, shadow=True), r.crop(ind)
        assert box[0] < inner[0] and box[1] == inner[1] == 95  # a larger box, cut by the image border
        surface = r.shadow_surface(ind, box)
        a0, a1, b0, b1 = (v - o for v, o in zip(inner, (box[0], box[0], box[2], box[2]), strict=True))
        assert np.array_equal(surface[a0:a1, b0:b1], r.deform(ind, inner))
        if not fast:
            assert np.array_equal(surface, r.deform(ind, box))


def test_shadows_with_another_field():
    hw, field = (192, 256), (18.0, 24.0)
    ind = indentation_map("box", hw, 0.8, size=(8.0, 6.0), angle_rad=0.4, field_mm=field)
    r = TactileRenderer(hw, field_mm=field)
    out = r.render(ind, markers=False, shadow=True).astype(int)
    assert out.shape == hw + (3,) and (out - r.render(ind, markers=False)).sum(-1).min() < -15

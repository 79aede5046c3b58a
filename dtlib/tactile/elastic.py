"""The gel's elastic shear under the load it carries: what a held object's contact forces do to the surface.

The twins' shear field is kinematic (`dtlib.sim.mujoco_twin`): the gel surface moves with the object's material
points since contact began, so it records slip and turning in the grasp, and nothing while the grasp holds. A
real elastomer also deforms under a load it holds without slipping. Taxim's marker model (Si & Yuan, RA-L 2022,
§III-C) superposes the gel's FEM response to the contact's shear load; GelSight's incipient-slip and torque
sensing rest on the same effect. When the fixture's face blocks an inserted object beside the fit, the
reaction pushes it up against the pads and twists it about their normal by an amount that depends on which side
of the fit it rests (docs/TRAINING.md §32): the signal a touch-guided correction needs.

This module gives that deformation in closed form, for a thin layer on a rigid backing (a Winkler layer: each
point's tangential traction is carried by the gel column under it, displacement = traction × thickness /
shear modulus). The tangential traction is spread in proportion to the local indentation (pressure ∝
indentation for such a layer), so a tangential force ``F`` and a torque ``M`` about the gel's normal through
the pressure centroid ``c`` give

    τ(p) = δ(p) · ( F / Σδ dA  +  M · ẑ × (p − c) / Σδ |p − c|² dA ),      u(p) = τ(p) · h / G,

which carries exactly ``F`` and ``M`` (the sums are over the contact, δ the indentation). ``h`` is the gel's
thickness (`GEL_THICKNESS`), ``G`` its shear modulus (`GEL_SHEAR_MODULUS`).

The normal half (`elastic_indentation`, docs/TRAINING.md §34): the same layer under the load pressing into it, with
normal stiffness ``k = E / h`` per area (``E = 3G``, an incompressible gel). The twins' indentation is geometric: the
overlap of a nearly rigid grasp, which does not change when the object is pushed across the pads or tilted between
them. The elastic part adds, over the imprint A (centroid ``c``), the uniform sinking of a net push across the
grasp and the tilt of an in-plane moment,

    Δδ(p) = ΔP / (k |A|)  +  g · (p − c),      k J g = m_c,   J = Σ_A (p − c)(p − c)ᵀ dA,

where ``ΔP`` is the pad's pressing load minus the mean of both pads' (the squeeze the grasp holds is common to
both; what differs is the lateral push) and ``m_c`` the load's first moment about ``c``. ``k Σ_A Δδ dA = ΔP`` and
``k Σ_A Δδ (p − c) dA = m_c`` exactly, before the result is clipped to the gel's ``[0, h]``.
"""

from __future__ import annotations

import numpy as np

from dtlib.core.kinematics import GEL_THICKNESS

GEL_SHEAR_MODULUS = 1.0e5  # Pa: silicone gels of optical tactile sensors have E ≈ 0.1–0.6 MPa, G = E / 3
GEL_YOUNG_MODULUS = 3.0 * GEL_SHEAR_MODULUS  # Pa: E = 2 G (1 + ν) with ν = 0.5 (incompressible)


def _maps(indentation_mm: np.ndarray, grid_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indentation (h, w) and the pixel grid (h, w, ≥ 2) as float64, their shapes checked."""
    ind = np.asarray(indentation_mm, np.float64)
    grid = np.asarray(grid_m, np.float64)
    if ind.ndim != 2 or grid.shape[:2] != ind.shape or grid.shape[-1] < 2:
        raise ValueError(f"indentation_mm must be (h, w) and grid_m (h, w, ≥2), got {ind.shape} and {grid.shape}")
    return ind, grid


def _pixel_area(grid: np.ndarray) -> float:
    """m² of one pixel of a regular grid (h, w, ≥ 2); 1 for a grid one pixel wide or high."""
    if min(grid.shape[:2]) < 2:
        return 1.0
    return abs((grid[0, 1, 0] - grid[0, 0, 0]) * (grid[1, 0, 1] - grid[0, 0, 1]))


def _in_sensor(forces: np.ndarray, points: np.ndarray, T_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point forces (n, 3) N and their points (n, 3) m, base frame, in the frame of a gel posed at `T_sensor`."""
    f = np.asarray(forces, np.float64).reshape(-1, 3)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    R, o = np.asarray(T_sensor)[:3, :3], np.asarray(T_sensor)[:3, 3]
    return f @ R, (p - o) @ R


def elastic_shear(indentation_mm: np.ndarray, grid_m: np.ndarray, force_n: np.ndarray, torque_nm: float,
                  thickness_m: float = GEL_THICKNESS, modulus_pa: float = GEL_SHEAR_MODULUS) -> np.ndarray:
    """Shear (h, w, 2), mm in sensor x and y, of a gel carrying the tangential force `force_n` (2,) N and the
    torque `torque_nm` N·m about its normal through the sensor's origin (`wrench_in_sensor`; module docstring);
    zero outside the contact (indentation > 0). `grid_m` (h, w, ≥ 2) holds each pixel's sensor-frame x and y in
    metres."""
    ind, grid = _maps(indentation_mm, grid_m)
    force = np.asarray(force_n, np.float64)
    if force.shape != (2,) or not np.isfinite(force).all() or not np.isfinite(torque_nm):
        raise ValueError(f"force_n must be 2 finite numbers and torque_nm finite, got {force_n!r}, {torque_nm!r}")
    if not (thickness_m > 0 and modulus_pa > 0):
        raise ValueError(f"thickness_m and modulus_pa must be > 0, got {thickness_m}, {modulus_pa}")
    out = np.zeros(ind.shape + (2,), np.float32)
    total = ind.sum()
    if total <= 0:
        return out
    xy = grid[..., :2]
    area = _pixel_area(grid)
    centre = (ind[..., None] * xy).sum((0, 1)) / total
    r = xy - centre
    torque_nm = float(torque_nm) - (centre[0] * force[1] - centre[1] * force[0])  # about the pressure centroid
    polar = (ind * (r**2).sum(-1)).sum() * area
    traction = force / (total * area) * ind[..., None]
    if polar > 0:
        traction = traction + torque_nm / polar * ind[..., None] * np.stack([-r[..., 1], r[..., 0]], -1)
    out[:] = traction * (thickness_m / modulus_pa) * 1000.0
    return out


def wrench_in_sensor(forces: np.ndarray, points: np.ndarray, T_sensor: np.ndarray) -> tuple[np.ndarray, float]:
    """The tangential force (2,) N and the torque (N·m) about the normal through the sensor's origin that point
    forces `forces` (n, 3) N, base frame, applied at `points` (n, 3) m, exert on a gel whose pose is `T_sensor`
    (4, 4; z = its outward normal)."""
    f_s, p_s = _in_sensor(forces, points, T_sensor)
    torque = float((p_s[:, 0] * f_s[:, 1] - p_s[:, 1] * f_s[:, 0]).sum())
    return f_s[:, :2].sum(0), torque


def gel_elastic_shear(indentation_mm: np.ndarray, loads, sensors: np.ndarray, grid_m: np.ndarray) -> np.ndarray:
    """The elastic shear (K, h, w, 2) mm, rounded to 1 µm like the twins' kinematic field, of K gels with
    indentation maps (K, h, w), the `loads` each carries (K pairs of forces (n, 3) N and their points (n, 3) m,
    base frame: a twin's `pad_loads`) and their poses `sensors` (K, 4, 4); zero on a gel without contact."""
    ind = np.asarray(indentation_mm)
    out = np.zeros(ind.shape + (2,), np.float32)
    for k, (forces, points) in enumerate(loads):
        if len(forces) and ind[k].any():
            f_t, m_n = wrench_in_sensor(forces, points, sensors[k])
            out[k] = np.round(elastic_shear(ind[k], grid_m, f_t, m_n), 3)
    return out


def pressing_load(forces: np.ndarray, points: np.ndarray, T_sensor: np.ndarray) -> tuple[float, np.ndarray]:
    """The load (N, > 0 pressing into the gel) that point forces `forces` (n, 3) N, base frame, at `points` (n, 3) m
    exert along a gel's normal (pose `T_sensor`, z = its outward normal), and its first moment (2,) N·m about the
    sensor's origin, in sensor x and y (``Σ P_i (x_i, y_i)``)."""
    f_s, p_s = _in_sensor(forces, points, T_sensor)
    press = -f_s[:, 2]  # a force on the gel against its outward normal presses into it
    return float(press.sum()), (press[:, None] * p_s[:, :2]).sum(0)


def elastic_indentation(indentation_mm: np.ndarray, grid_m: np.ndarray, load_n: float, moment_nm: np.ndarray,
                        reference_n: float = 0.0, thickness_m: float = GEL_THICKNESS,
                        modulus_pa: float = GEL_YOUNG_MODULUS) -> np.ndarray:
    """The indentation (h, w) mm of a gel whose geometric imprint is `indentation_mm`, with the normal response
    (module docstring) to the load `load_n` N pressing into it, of first moment `moment_nm` (2,) N·m about the
    sensor's origin (`pressing_load`), beyond `reference_n` N (the grasp's share: ΔP = load − reference); clipped
    to [0, thickness], unchanged outside the imprint and without contact. `grid_m` (h, w, ≥ 2): each pixel's
    sensor-frame x and y in metres."""
    ind, grid = _maps(indentation_mm, grid_m)
    moment = np.asarray(moment_nm, np.float64)
    if moment.shape != (2,) or not np.isfinite(moment).all() or not (np.isfinite(load_n) and np.isfinite(reference_n)):
        raise ValueError(f"moment_nm must be 2 finite numbers, load_n and reference_n finite, got {moment_nm!r}, "
                         f"{load_n!r}, {reference_n!r}")
    if not (thickness_m > 0 and modulus_pa > 0):
        raise ValueError(f"thickness_m and modulus_pa must be > 0, got {thickness_m}, {modulus_pa}")
    inside = ind > 0
    n = int(inside.sum())
    if n == 0:
        return ind.astype(np.float32)
    k = modulus_pa / thickness_m  # Pa per metre of indentation
    area = _pixel_area(grid)
    xy = grid[..., :2][inside]
    centre = xy.mean(0)
    r = xy - centre  # (n, 2) about the imprint's centroid c
    m_c = moment - float(load_n) * centre  # the load's first moment about c
    J = r.T @ r * area
    g = np.linalg.lstsq(k * J, m_c, rcond=None)[0]  # minimum norm: an imprint that is a line tilts along it only
    delta = ((float(load_n) - float(reference_n)) / (k * n * area) + r @ g) * 1000.0  # mm
    out = ind.copy()
    out[inside] = np.clip(ind[inside] + delta, 0.0, thickness_m * 1000.0)
    return out.astype(np.float32)


def gel_elastic_indentation(indentation_mm: np.ndarray, loads, sensors: np.ndarray, grid_m: np.ndarray) -> np.ndarray:
    """`elastic_indentation` of K gels (K, h, w) mm under the `loads` each carries (K pairs of forces (n, 3) N and
    points (n, 3) m, base frame: a twin's `pad_loads`), their poses `sensors` (K, 4, 4): each gel's ΔP is its
    pressing load minus the mean of the gels' (the grasp squeezes all alike; a push across it does not)."""
    ind = np.asarray(indentation_mm, np.float32)
    pressed = [pressing_load(f, p, sensors[k]) if len(f) else (0.0, np.zeros(2)) for k, (f, p) in enumerate(loads)]
    reference = float(np.mean([load for load, _ in pressed])) if pressed else 0.0
    out = ind.copy()
    for k, (load, moment) in enumerate(pressed):
        if ind[k].any():
            out[k] = elastic_indentation(ind[k], grid_m, load, moment, reference)
    return out

"""dtlib.tactile.elastic, the normal half: the added indentation carries exactly the pad's extra pressing load and
its first moment (a property over random imprints), the load is read in the sensor frame (scipy's Rotation as the
reference), and in the MuJoCo twin a push across the grasp deepens the imprint on the pad it is pushed into and
lightens the other's (the contact forces are MuJoCo's)."""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dtlib.core import kinematics as kin
from dtlib.tactile.elastic import GEL_YOUNG_MODULUS, elastic_indentation, gel_elastic_indentation, pressing_load

S = 0.0002  # m per pixel of the test grids


def _grid(h: int, w: int) -> np.ndarray:
    gx, gy = np.meshgrid((np.arange(w) + 0.5 - w / 2) * S, (np.arange(h) + 0.5 - h / 2) * S)
    return np.stack([gx, gy], -1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), load=st.floats(0, 2), ref=st.floats(0, 2), mx=st.floats(-0.002, 0.002),
       my=st.floats(-0.002, 0.002))
def test_the_added_indentation_carries_exactly_the_extra_load_and_its_moment(seed, load, ref, mx, my):
    rng = np.random.default_rng(seed)
    h, w = 30, 40
    grid = _grid(h, w)
    ind = np.zeros((h, w))
    r0, c0 = rng.integers(0, 15), rng.integers(0, 20)
    ind[r0:r0 + 12, c0:c0 + 15] = 1.0 + rng.random((12, 15))  # deep enough that nothing is clipped at 0
    moment = np.array([mx, my])
    out = elastic_indentation(ind, grid, load, moment, ref, thickness_m=1.0, modulus_pa=1e5 * GEL_YOUNG_MODULUS)
    k = 1e5 * GEL_YOUNG_MODULUS / 1.0  # stiff and thick: sub-millimetre changes, never clipped
    added = (out.astype(np.float64) - ind) / 1000.0  # m
    inside = ind > 0
    assert not added[~inside].any()
    pressure = k * added[inside] * S * S  # N per pixel
    assert pressure.sum() == pytest.approx(load - ref, abs=1e-3 + 1e-4 * abs(load - ref))
    xy = grid[inside]
    c = xy.mean(0)
    np.testing.assert_allclose((pressure[:, None] * (xy - c)).sum(0), moment - load * c, atol=2e-5)


def test_no_contact_or_no_load_changes_nothing_and_the_gel_bounds_hold():
    grid = _grid(6, 8)
    assert not elastic_indentation(np.zeros((6, 8)), grid, 5.0, np.array([0.01, 0.0]), 0.0).any()
    ind = np.zeros((6, 8))
    ind[1:5, 2:7] = 0.5
    np.testing.assert_array_equal(elastic_indentation(ind, grid, 0.0, np.zeros(2), 0.0), ind.astype(np.float32))
    deep = elastic_indentation(ind, grid, 1e4, np.zeros(2), 0.0)  # far more load than 4 mm of gel can carry
    assert deep.max() == pytest.approx(1000 * kin.GEL_THICKNESS) and not deep[ind == 0].any()
    assert elastic_indentation(ind, grid, -1e4, np.zeros(2), 0.0).max() == 0.0  # lifted off: no imprint left


def test_bad_input_is_named():
    grid = _grid(4, 5)
    with pytest.raises(ValueError, match="grid_m"):
        elastic_indentation(np.zeros((4, 5)), grid[:3], 0.0, np.zeros(2))
    with pytest.raises(ValueError, match="moment_nm"):
        elastic_indentation(np.ones((4, 5)), grid, 1.0, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="thickness_m"):
        elastic_indentation(np.ones((4, 5)), grid, 1.0, np.zeros(2), thickness_m=0.0)


def test_the_pressing_load_is_read_in_the_sensor_frame():
    rng = np.random.default_rng(5)
    R = Rotation.from_euler("zyx", [-0.3, 1.1, 0.4])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.as_matrix(), [0.2, 0.4, -0.1]
    f, p = rng.normal(size=(6, 3)), rng.normal(scale=0.01, size=(6, 3)) + T[:3, 3]
    load, moment = pressing_load(f, p, T)
    f_s, r_s = R.inv().apply(f), R.inv().apply(p - T[:3, 3])
    assert load == pytest.approx(-f_s[:, 2].sum())
    np.testing.assert_allclose(moment, (-f_s[:, 2:3] * r_s[:, :2]).sum(0), atol=1e-12)


def test_the_grasps_common_squeeze_sinks_no_gel():
    """Both pads pressed alike: ΔP = 0 on each, so only the moments act (here none: forces at the centroid)."""
    grid = _grid(10, 10)
    ind = np.zeros((2, 10, 10), np.float32)
    ind[:, 3:7, 3:7] = 0.4
    sensors = np.stack([np.eye(4), np.eye(4)])
    loads = [(np.array([[0.0, 0.0, -3.0]]), np.array([[0.0, 0.0, 0.0]])) for _ in range(2)]
    np.testing.assert_allclose(gel_elastic_indentation(ind, loads, sensors, grid), ind, atol=1e-6)
    loads[0] = (np.array([[0.0, 0.0, -3.02]]), np.array([[0.0, 0.0, 0.0]]))  # 0.02 N more on pad 0: ±0.01 N
    out = gel_elastic_indentation(ind, loads, sensors, grid)
    k = GEL_YOUNG_MODULUS / kin.GEL_THICKNESS
    np.testing.assert_allclose(out[0][ind[0] > 0] - 0.4, 1000 * 0.01 / (k * 16 * S * S), rtol=1e-3)
    np.testing.assert_allclose(out[1][ind[1] > 0] - 0.4, -1000 * 0.01 / (k * 16 * S * S), rtol=1e-3)


def test_a_push_across_the_grasp_deepens_the_pad_it_is_pushed_into():
    from dtlib.core.config import get_preset
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import sample_episode

    be = get_backend("mujoco", get_preset("smoke"))
    spec = sample_episode("peg_in_hole", 0)
    be.reset(spec)
    try:
        q = be.joint_pos()
        for t in range(10):
            be.step(q, 0.0, t)
        e = be.model_for(spec.variant)
        m, d = e["model"], e["data"]
        body = e["bodies"][spec.variant.held.name]["body"]
        into_pad0 = -be.sensor_poses()[0][:3, 2]  # against gel 0's outward normal
        d.xfrc_applied[body, :3] = 3.0 * into_pad0
        mujoco.mj_forward(m, d)  # the contact forces solved with the push acting (test_elastic_shear's caveat)
        geometric = be.render_indentation()
        be.elastic_normal = True
        elastic = be.render_indentation()
        assert (geometric > 0).any(axis=(1, 2)).all()  # both pads hold the peg
        change = [(elastic[k] - geometric[k])[geometric[k] > 0].mean() for k in range(2)]
        assert change[0] > 0.005 > -0.005 > change[1]  # mm: pad 0 sinks, pad 1 eases
    finally:
        be.elastic_normal = False
        d.xfrc_applied[:] = 0.0


def test_the_gel_model_is_a_recorded_preset_field_the_backend_follows():
    """`with_gel` names the two SimConfig fields; every backend call takes them from the preset, and a real rollout
    records them in the episode's attributes (checked on resume, `test_generate`)."""
    from dtlib.core.config import GEL_FIELDS, GEL_MODELS, gel_model, get_preset, recorded_sim, with_gel
    from dtlib.sim.rollout import get_backend, run_expert_episode

    for name, flags in GEL_MODELS.items():
        preset = with_gel("smoke", name)
        assert (preset.sim.gel_elastic_shear, preset.sim.gel_elastic_normal) == flags
        assert gel_model(preset.sim) == gel_model(recorded_sim(vars(preset.sim), GEL_FIELDS)) == name
    assert gel_model(recorded_sim({}, GEL_FIELDS)) == "kinematic"  # a file older than the fields
    with pytest.raises(ValueError, match=r"gel model must be one of \('kinematic', 'shear', 'normal', "
                                         r"'shear\+normal'\), got 'soft'"):
        with_gel("smoke", "soft")
    both = with_gel("smoke", "shear+normal")
    be = get_backend("mujoco", both)
    try:
        assert be.elastic_shear and be.elastic_normal
        assert get_backend("mujoco", get_preset("smoke")) is be and not (be.elastic_shear or be.elastic_normal)
        _, meta = run_expert_episode("peg_in_hole", 0, with_gel("smoke", "normal"), render=False)
        assert (meta["gel_elastic_shear"], meta["gel_elastic_normal"]) == (False, True)
    finally:
        be.elastic_shear = be.elastic_normal = False

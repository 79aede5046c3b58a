"""dtlib.tactile.elastic: the gel's shear under its load carries exactly the load's force and torque (a property
over random contacts), the wrench is read in the sensor frame (scipy's Rotation as the reference), and in the
MuJoCo twin the loads the pads carry balance an upward push on the held object (Newton, not our code)."""

import dataclasses

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dtlib.core import kinematics as kin
from dtlib.tactile.elastic import GEL_SHEAR_MODULUS, elastic_shear, wrench_in_sensor


def _grid(h: int, w: int, s: float = 0.0002) -> np.ndarray:
    gx, gy = np.meshgrid((np.arange(w) + 0.5 - w / 2) * s, (np.arange(h) + 0.5 - h / 2) * s)
    return np.stack([gx, gy], -1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), fx=st.floats(-5, 5), fy=st.floats(-5, 5), m=st.floats(-0.01, 0.01))
def test_the_shear_carries_exactly_the_force_and_the_torque(seed, fx, fy, m):
    rng = np.random.default_rng(seed)
    h, w = 30, 40
    grid = _grid(h, w)
    ind = np.zeros((h, w))
    r0, c0 = rng.integers(0, 15), rng.integers(0, 20)
    ind[r0:r0 + 12, c0:c0 + 15] = rng.random((12, 15)) * 0.8  # an irregular, off-centre imprint
    u = elastic_shear(ind, grid, np.array([fx, fy]), m).astype(np.float64) / 1000.0  # m
    traction = u * GEL_SHEAR_MODULUS / kin.GEL_THICKNESS
    area = 0.0002**2
    np.testing.assert_allclose(traction.sum((0, 1)) * area, [fx, fy], atol=2e-4 + 1e-4 * abs(fx) + 1e-4 * abs(fy))
    torque = (grid[..., 0] * traction[..., 1] - grid[..., 1] * traction[..., 0]).sum() * area  # about the origin
    assert torque == pytest.approx(m, abs=2e-6 + 1e-4 * abs(m))
    assert not u[ind == 0].any()  # nothing outside the contact


def test_no_contact_gives_no_shear_and_bad_input_is_named():
    grid = _grid(4, 5)
    assert not elastic_shear(np.zeros((4, 5)), grid, np.array([1.0, 0.0]), 0.01).any()
    with pytest.raises(ValueError, match="grid_m"):
        elastic_shear(np.zeros((4, 5)), grid[:3], np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="force_n"):
        elastic_shear(np.ones((4, 5)), grid, np.array([np.nan, 0.0]), 0.0)


def test_the_wrench_is_read_in_the_sensor_frame():
    rng = np.random.default_rng(3)
    R = Rotation.from_euler("zyx", [0.7, -0.4, 2.1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.as_matrix(), [0.3, -0.1, 0.5]
    f, p = rng.normal(size=(5, 3)), rng.normal(scale=0.01, size=(5, 3)) + T[:3, 3]
    f_t, m = wrench_in_sensor(f, p, T)
    f_s, r_s = R.inv().apply(f), R.inv().apply(p - T[:3, 3])
    np.testing.assert_allclose(f_t, f_s[:, :2].sum(0), atol=1e-12)
    assert m == pytest.approx(np.cross(r_s, f_s)[:, 2].sum(), abs=1e-12)


def _pushed(engine: str, P: float):
    """A `engine` backend whose held peg has been pushed up by `P` N for 40 control steps while the arm holds still."""
    from dtlib.core.config import get_preset
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import Push, sample_episode

    be = get_backend(engine, get_preset("smoke"))
    spec = sample_episode("peg_in_hole", 0)
    spec = dataclasses.replace(spec, pushes=(Push(spec.variant.held.name, 0, 1000, (0.0, 0.0, P)),))
    be.reset(spec)
    q = be.joint_pos()
    for t in range(40):
        be.step(q, 0.0, t)
    return be, spec


def test_the_pads_carry_an_upward_push_on_the_held_object():
    """The held object is pushed up by P while the arm holds still: the pads' loads sum to the push plus its
    weight (the object is static), and the elastic shear then runs the same way on both gels, along the push."""
    P = 2.0
    be, spec = _pushed("mujoco", P)
    try:
        e = be.model_for(spec.variant)
        m, d = e["model"], e["data"]
        body = e["bodies"][spec.variant.held.name]["body"]
        d.xfrc_applied[body, :3] = (0.0, 0.0, P)  # `step` clears it before its last mj_forward: the loads now
        mujoco.mj_forward(m, d)  # are solved with the push acting
        total = sum(f.sum(0) for f, _ in be.pad_loads())
        np.testing.assert_allclose(total, [0.0, 0.0, P - 9.81 * float(m.body_subtreemass[body])], atol=0.05)
        depth = be.render_indentation()
        be.elastic_shear = False
        kinematic = be.shear_field(depth)
        be.elastic_shear = True
        shear = be.shear_field(depth) - kinematic  # the elastic part alone (same state, same reference)
        sensors = be.sensor_poses()
        for k in range(2):
            mean = shear[k][depth[k] > 0].mean(0)  # mm, sensor x, y
            up = sensors[k][:3, :3].T @ np.array([0.0, 0.0, 1.0])  # world up in this sensor's frame
            assert mean @ up[:2] > 0.05 and abs(up[2]) < 0.2  # the gel surface is dragged up with the object
        d.xfrc_applied[:] = 0.0
    finally:
        be.elastic_shear = False


def test_the_pybullet_pads_carry_an_upward_push_on_the_held_object():
    """The same balance in the PyBullet twin, whose contact forces are solved inside each step (with the push)."""
    P = 2.0
    be, spec = _pushed("pybullet", P)
    try:
        total = sum(f.sum(0) for f, _ in be.pad_loads())
        mass = be._p.getDynamicsInfo(be.bodies[spec.variant.held.name], -1, physicsClientId=be._sim)[0]
        np.testing.assert_allclose(total, [0.0, 0.0, P - 9.81 * mass], atol=0.1)
        depth = be.render_indentation()
        kinematic = be.shear_field(depth)
        be.elastic_shear = True
        shear = be.shear_field(depth) - kinematic
        sensors = be.sensor_poses()
        along = 0.0  # PyBullet's solver may hand most of the friction to one pad: the pads' sum runs up
        for k in range(2):
            up = sensors[k][:3, :3].T @ np.array([0.0, 0.0, 1.0])
            assert abs(up[2]) < 0.2
            along += shear[k][depth[k] > 0].mean(0) @ up[:2]
        assert along > 0.05
    finally:
        be.elastic_shear = False

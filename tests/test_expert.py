"""The expert: minimum-jerk segments, rotation maps, DLS IK against the DH model, whole episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core import kinematics as kin
from dtlib.core.config import get_preset
from dtlib.core.se3 import exp_rot, rotvec, transform
from dtlib.sim.expert import (
    N_WAYPOINTS,
    action_from,
    min_jerk,
    min_jerk_waypoints,
    resample,
    solve_ik,
    target_from_action,
)
from dtlib.sim.rollout import get_backend, run_expert_episode
from dtlib.sim.tasks import TASKS, sample_episode, tilt_of

vectors = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


def test_min_jerk_profile():
    tau = np.linspace(0, 1, 1001)
    s = min_jerk(tau)
    ds = np.gradient(s, tau)
    assert s[0] == 0 and s[-1] == 1 and s[500] == pytest.approx(0.5)
    assert abs(ds[0]) < 1e-2 and abs(ds[-1]) < 1e-2 and (np.diff(s) >= 0).all()
    assert ds.max() == pytest.approx(1.875, abs=1e-3)  # peak speed of the quintic


@settings(max_examples=60, deadline=None)
@given(v=vectors)
def test_rotvec_inverts_exp(v):
    if np.linalg.norm(v) >= math.pi - 1e-3:
        v = v / np.linalg.norm(v) * (math.pi - 1e-3)
    R = exp_rot(v)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotvec(R), v, atol=1e-7)


def test_waypoints_and_resampling():
    A = transform(np.eye(3), (0.4, -0.3, 0.3))
    B = transform(exp_rot(np.array([0.0, 0.3, 0.5])), (0.5, -0.2, 0.1))
    wps = min_jerk_waypoints(A, B)
    assert len(wps) == N_WAYPOINTS
    np.testing.assert_allclose(wps[0], A, atol=1e-12)
    np.testing.assert_allclose(wps[-1], B, atol=1e-12)
    steps = resample(wps, 30)
    assert len(steps) == 30
    np.testing.assert_allclose(steps[-1], B, atol=1e-12)
    gaps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip([A] + steps[:-1], steps, strict=True)]
    assert gaps[0] < gaps[15] and gaps[-1] < gaps[15]  # slow start, fast middle, slow end


@settings(max_examples=40, deadline=None)
@given(dp=vectors, dr=vectors, opening=st.floats(0, 0.08))
def test_actions_round_trip(dp, dr, opening):
    T = transform(exp_rot(np.array([0.1, -0.2, 0.3])), (0.4, -0.3, 0.3))
    target = transform(exp_rot(dr * 0.3) @ T[:3, :3], T[:3, 3] + dp * 0.01)
    a = action_from(target, T, opening)
    back, g = target_from_action(a, T)
    np.testing.assert_allclose(back, target, atol=1e-5)
    assert g == pytest.approx(opening, abs=1e-6)
    with pytest.raises(ValueError, match="action"):
        target_from_action(np.zeros(6), T)


@pytest.fixture(scope="module")
def backend():
    be = get_backend("mujoco", get_preset("smoke"))
    be.reset(sample_episode("peg_in_hole", 0))
    return be


def test_ik_reaches_poses_of_the_dh_model(backend):
    rng = np.random.default_rng(0)
    for _ in range(20):
        q_true = kin.NOVA2_HOME + rng.uniform(-0.3, 0.3, 6)
        target = kin.forward_kinematics(q_true)
        q, ok, (pe, re) = solve_ik(backend, target, kin.NOVA2_HOME)
        assert ok and pe < 1e-5 and re < 1e-5
        np.testing.assert_allclose(kin.forward_kinematics(q), target, atol=1e-5)  # independent FK


def test_ik_reports_an_unreachable_target(backend):
    far = transform(np.diag([1.0, -1.0, -1.0]), (2.0, 0.0, 0.3))
    _, ok, (pe, _) = solve_ik(backend, far, kin.NOVA2_HOME)
    assert not ok and pe > 0.002


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds(task):
    _, meta = run_expert_episode(task, 3, "smoke", render=False)
    assert meta["success"], meta["failure_reason"]
    assert 60 <= meta["steps"] <= 160


def test_pushes_topple_an_unsupported_pen():
    """Without the cube on its top the pen does not survive the episode's pushes: the task is real."""
    be = get_backend("mujoco", get_preset("smoke"))
    be.render_enabled = False
    spec = sample_episode("tool_stabilization", 2)
    be.reset(spec)
    q = be.joint_pos()
    for t in range(130):
        be.step(q, 0.0, t)
    be.render_enabled = True
    assert tilt_of(be.object_pose("pen")) > spec.variant.insert_depth


def test_same_seed_gives_identical_arrays():
    a, meta_a = run_expert_episode("usb_insert", 4, "smoke")
    b, meta_b = run_expert_episode("usb_insert", 4, "smoke")
    assert meta_a["success"] and a is not None
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].tobytes() == b[k].tobytes(), k
    assert a["obs/tactile_depth"].max() > 0.3  # the plug is pressed into both gels
    assert (a["obs/box_wrist"][:, :, 4] > 0).all()  # both sensors are in the wrist view throughout


def test_a_relocalising_expert_corrects_its_far_estimate_during_the_approach():
    """With a 6 mm error far away and an exact re-localisation 30 mm above the fit, the expert ends the transport
    off the axis by its far error and the approach's recorded actions carry it back (what a policy can imitate);
    the episode still succeeds. The exact preset's expert gets no estimate at all."""
    from dataclasses import replace

    from dtlib.sim.expert import fixture_offset
    from dtlib.sim.rollout import expert_estimate

    smoke = get_preset("smoke")
    assert expert_estimate(smoke, 3) == {}
    preset = replace(smoke, sim=replace(smoke.sim, expert_far_sigma_mm=6.0, expert_near_sigma_mm=0.0,
                                        expert_search=True))
    seed = 5
    far = fixture_offset(seed, 6.0)
    est = expert_estimate(preset, seed)
    assert np.allclose(est["fixture_offset"], far) and not est["approach_offset"].any() and est["search"]
    arrays, meta = run_expert_episode("peg_in_hole", seed, preset)
    assert meta["success"], meta["failure_reason"]
    pose = arrays["privileged/object_pose"].astype(float)
    rel = pose[:, 0, :3] - pose[:, 1, :3]  # held − fixture, m
    arrive = int(np.flatnonzero(rel[:, 2] < 0.0305)[0])  # the transport's end: 30 mm above the fit
    assert np.linalg.norm(rel[arrive, :2] - far) < 0.0015 < np.linalg.norm(far)
    assert np.linalg.norm(rel[-1, :2]) < 0.001  # inserted on the true axis
    assert meta["expert_far_sigma_mm"] == 6.0 and meta["expert_search"] is True
    _, exact = run_expert_episode("peg_in_hole", seed, smoke, render=False)
    assert exact["expert_far_sigma_mm"] == 0.0
    with pytest.raises(ValueError, match="sigma_mm must be a finite number"):
        fixture_offset(0, -1.0)


def test_the_centre_of_pressure_is_the_force_weighted_mean_of_the_contacts():
    from dtlib.sim.tasks import SUPPORT_MIN_N, pressure_centre

    contacts = [(1.0, (0.0, 0.0, 0.0)), (3.0, (0.004, -0.002, 0.0))]
    np.testing.assert_allclose(pressure_centre(contacts), [0.003, -0.0015, 0.0])
    assert pressure_centre([]) is None and pressure_centre([(SUPPORT_MIN_N, (0.0, 0.0, 0.0))]) is None


@pytest.mark.parametrize("task, toward", [("peg_in_hole", -1.0), ("gear_assembly", 1.0)])
def test_touch_points_away_from_the_centre_of_pressure_on_a_hole_and_towards_it_on_a_shaft(task, toward, monkeypatch):
    """A face carries the object where it does not overlap the hole; a shaft's top carries it where the shaft is."""
    from dtlib.core.se3 import inv
    from dtlib.sim.expert import TOUCH_DEAD, Expert
    from dtlib.sim.rollout import get_backend
    from dtlib.sim.tasks import sample_episode

    backend = get_backend("mujoco", get_preset("smoke"))
    spec = sample_episode(task, 2)
    backend.reset(spec)
    expert = Expert(backend, spec, search=True, touch=True, fixture_offset=(0.0015, -0.001))
    rel = inv(expert.fixture_pose()) @ backend.object_pose(spec.variant.held.name)
    T_fix = expert.fixture_pose()
    for cop_xy, expected in (((0.004, -0.003), (1, -1)), ((-0.002, 0.5 * TOUCH_DEAD), (-1, 0))):
        at = T_fix @ np.r_[rel[:2, 3] + np.asarray(cop_xy), 0.0, 1.0]  # the CoP, relative to the object's axis
        monkeypatch.setattr(backend, "support_centre", lambda at=at: at[:3])  # the shared backend: restored after
        np.testing.assert_array_equal(expert.touch_direction(rel), toward * np.asarray(expected, float))
    monkeypatch.setattr(backend, "support_centre", lambda: None)
    assert expert.touch_direction(rel) is None
    with pytest.raises(ValueError, match="needs search=True"):
        Expert(backend, spec, touch=True)


def test_the_touch_guided_search_finds_a_fit_the_spiral_misses():
    """Peg, seed 9: re-localised 2.6 / 1.3 mm off the hole, the touch-guided search inserts it within the smoke
    preset's 180 steps; the spiral, from the same estimate, does not."""
    from dataclasses import replace

    smoke = get_preset("smoke")
    touch = replace(smoke, sim=replace(smoke.sim, expert_far_sigma_mm=2.0, expert_near_sigma_mm=2.0,
                                       expert_search=True, expert_touch=True))
    _, meta = run_expert_episode("peg_in_hole", 9, touch, render=False)
    assert meta["success"], meta["failure_reason"]
    assert meta["expert_touch"] is True
    _, spiral = run_expert_episode("peg_in_hole", 9, replace(touch, sim=replace(touch.sim, expert_touch=False)),
                                   render=False)
    assert not spiral["success"] and spiral["expert_touch"] is False


@pytest.mark.parametrize("engine", ["mujoco", "pybullet"])
def test_the_centre_of_pressure_points_to_the_true_fit_in_both_twins(engine, monkeypatch):
    """Peg, seed 3, re-localised 2.2 / 2.6 mm off: at the steps of the touch search, each lateral axis's direction from
    the centre of pressure (`SimBackend.support_centre`) is the true one wherever the object is over 0.5 mm off it."""
    from dataclasses import replace

    from dtlib.core.se3 import inv
    from dtlib.sim import expert as X

    seen = []
    direction = X.Expert.touch_direction

    def spy(self, rel):
        s = direction(self, rel)
        true = (inv(self.b.object_pose(self.v.fixture.name)) @ self.b.object_pose(self.v.held.name))[:2, 3]
        if s is not None and self.phase == "search":
            seen.append((s, -true))  # the fit lies opposite the object's offset from the true axis
        return s

    monkeypatch.setattr(X.Expert, "touch_direction", spy)
    smoke = get_preset("smoke")
    touch = replace(smoke, sim=replace(smoke.sim, expert_far_sigma_mm=2.0, expert_near_sigma_mm=2.0,
                                       expert_search=True, expert_touch=True))
    _, meta = run_expert_episode("peg_in_hole", 3, touch, engine=engine, render=False)
    assert meta["success"], meta["failure_reason"]
    s, fit = (np.array(v) for v in zip(*seen, strict=True))
    judged = (np.abs(fit) > 0.0005) & (s != 0)
    assert judged.sum() >= 20
    assert (np.sign(fit) == s)[judged].mean() >= 0.9


@settings(max_examples=40, deadline=None)
@given(travel=st.floats(0.0, 0.2))
def test_the_touch_sweep_stays_within_its_growing_reach(travel):
    from dtlib.sim.expert import SEARCH_RADIUS, SWEEP_REACH, sweep_offset

    r = SWEEP_REACH
    assert sweep_offset(0.0) == 0.0 and sweep_offset(r) == pytest.approx(r)
    assert sweep_offset(r + 3 * r) == pytest.approx(-2 * r) and sweep_offset(r + 3 * r + 5 * r) == pytest.approx(3 * r)
    legs = np.cumsum([r * (2 * k - 1) for k in range(1, 7)])  # while uncapped, leg k ends at (−1)^(k+1) k·r
    k = int(np.searchsorted(legs, travel)) + 1  # the leg `travel` lies on
    pos = sweep_offset(travel)
    assert abs(pos) <= min(k * r, SEARCH_RADIUS) + 1e-12
    h = 1e-4  # unit speed along the legs: a step of h moves h, unless it turns (legs are ≥ 1 mm: not both ways)
    ahead = abs(sweep_offset(travel + h) - pos)
    behind = abs(pos - sweep_offset(travel - h)) if travel >= h else ahead
    assert ahead <= h + 1e-12 and max(ahead, behind) == pytest.approx(h, abs=1e-9)
    with pytest.raises(ValueError, match="travel must be"):
        sweep_offset(-1e-3)


@pytest.mark.parametrize("sweep", [False, True])
def test_the_touch_sweep_moves_the_axis_touch_leaves_blank(sweep, monkeypatch):
    """Blocked on the face with touch pointing +x and saying nothing about y: x follows touch at TOUCH_SPEED,
    y holds (touch search) or sweeps about where it was (`sweep`)."""
    from dtlib.sim.expert import SWEEP_SPEED, TOUCH_SPEED, Expert, sweep_offset

    backend = get_backend("mujoco", get_preset("smoke"))
    spec = sample_episode("usb_insert", 3)
    backend.reset(spec)
    expert = Expert(backend, spec, search=True, touch=True, sweep=sweep)
    monkeypatch.setattr(expert, "touch_direction", lambda rel: np.array([1.0, 0.0]))
    offsets, goal = [], expert.obj_goal
    monkeypatch.setattr(expert, "obj_goal", lambda z, offset: (offsets.append(np.array(offset)), goal(z, offset))[1])
    plan = expert._touch_search(-0.01)
    for _ in range(40):  # the physics does not move: the object stays blocked where it is
        next(plan)
    got = np.array(offsets)
    np.testing.assert_allclose(got[:, 0], TOUCH_SPEED / expert.hz * np.arange(1, 41), atol=1e-12)
    want = [sweep_offset(i * SWEEP_SPEED / expert.hz) for i in range(1, 41)] if sweep else np.zeros(40)
    np.testing.assert_allclose(got[:, 1], want, atol=1e-12)
    with pytest.raises(ValueError, match="needs touch=True"):
        Expert(backend, spec, search=True, sweep=True)

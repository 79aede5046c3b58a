"""Task definitions: nine objects, fits with the stated clearances, randomization, success tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.core.camera import tpv_camera
from dtlib.core.se3 import transform
from dtlib.sim.tasks import (
    SUCCESS_WINDOW,
    TASKS,
    all_variants,
    grasp_transform,
    in_hand_offset,
    occluder_pose,
    sample_episode,
    step_ok,
    success_window,
    variants,
)


def test_nine_objects_over_four_tasks():
    vs = all_variants()
    assert len(vs) == 9
    assert {v.task for v in vs} == set(TASKS)
    assert len({(v.task, v.name) for v in vs}) == 9
    assert len(variants("peg_in_hole")) >= 3 and len(variants("gear_assembly")) == 2
    for v in vs:
        assert v.instruction and v.held.free
        assert v.grip_width <= 0.08


def _inner_faces(shapes):
    """Distance from the fixture axis to each wall's inner face (walls = boxes), in the xy plane."""
    out = []
    for s in shapes:
        if s.kind != "box":
            continue
        w, x, y, z = s.quat
        yaw = 2 * math.atan2(z, w)
        c = np.array(s.pos[:2])
        d = np.linalg.norm(c)
        if d < 1e-9:
            continue
        radial = np.array([math.cos(yaw), math.sin(yaw)])
        # half extent of the box along the direction from the axis to its centre
        u = c / d
        ext = abs(u @ radial) * s.size[0] + abs(u @ np.array([-radial[1], radial[0]])) * s.size[1]
        out.append(d - ext)
    return np.array(out)


@pytest.mark.parametrize("variant", [v for v in all_variants() if v.task != "tool_stabilization"],
                         ids=lambda v: f"{v.task}-{v.name}")
def test_fits_have_sub_millimetre_clearance(variant):
    assert 0 < variant.clearance <= 0.001
    if variant.task == "usb_insert":
        assert variant.clearance < 0.001
    held = variant.held.shapes[0]
    if variant.task == "gear_assembly":  # the gear's bore (its own ring) vs the shaft radius
        bore = _inner_faces(variant.held.shapes).min()
        shaft = variant.fixture.shapes[0].size[0]
        assert bore - shaft == pytest.approx(variant.clearance / 2, abs=1e-9)
        return
    walls = [s for s in variant.fixture.shapes if s.pos[2] < 0 and s.size[2] < 0.02]
    gap = _inner_faces(walls)
    if held.kind == "cylinder":
        assert gap.min() - held.size[0] == pytest.approx(variant.clearance / 2, abs=1e-9)
    else:
        assert gap.min() - min(held.size[0], held.size[1]) == pytest.approx(variant.clearance / 2, abs=1e-9)


def test_sampling_is_a_pure_function_of_the_seed():
    for task in TASKS:
        a, b, c = sample_episode(task, 5), sample_episode(task, 5), sample_episode(task, 6)
        assert a == b and a != c
        assert abs(a.in_hand[0]) <= 0.003 and abs(a.in_hand[1]) <= 0.003 and abs(a.in_hand[2]) <= math.radians(6)
        assert 0.6 <= a.object_friction <= 1.0 and len(a.pushes) >= 1


def test_variants_are_balanced_over_seeds():
    names = [sample_episode("peg_in_hole", s).variant.name for s in range(30)]
    assert {n: names.count(n) for n in set(names)} == {"round": 10, "square": 10, "rect": 10}


@pytest.mark.parametrize("task, seed, match", [("nope", 0, "task"), ("peg_in_hole", -1, "seed"),
                                               ("peg_in_hole", 1.5, "seed"), ("usb_insert", True, "seed")])
def test_bad_arguments_are_rejected(task, seed, match):
    with pytest.raises(ValueError, match=match):
        sample_episode(task, seed)


@settings(max_examples=50, deadline=None)
@given(along=st.floats(-0.004, 0.004), across=st.floats(-0.004, 0.004), tilt=st.floats(-0.2, 0.2),
       index=st.integers(0, 8))
def test_in_hand_offset_inverts_the_grasp(along, across, tilt, index):
    v = all_variants()[index]
    got = in_hand_offset(v, grasp_transform(v, (along, across, tilt)))
    np.testing.assert_allclose(got, [along, across, tilt], atol=1e-12)


def test_insertion_success_needs_depth_alignment_and_time():
    spec = sample_episode("peg_in_hole", 0)
    fix = transform(None, (0.45, -0.3, 0.033))
    deep = fix @ transform(None, (0.0, 0.0, -0.016))
    shallow = fix @ transform(None, (0.0, 0.0, -0.010))
    beside = fix @ transform(None, (0.003, 0.0, -0.016))
    assert step_ok(spec, deep, fix) and not step_ok(spec, shallow, fix) and not step_ok(spec, beside, fix)
    window = SUCCESS_WINDOW["peg_in_hole"]
    assert success_window("peg_in_hole", [False] * 5 + [True] * window)
    assert not success_window("peg_in_hole", [True] * window + [False])
    assert not success_window("peg_in_hole", [True] * (window - 1))


def test_stabilization_success_needs_upright_and_support():
    spec = sample_episode("tool_stabilization", 0)
    upright = transform(None, spec.fixture_pos)
    c, s = math.cos(0.1), math.sin(0.1)
    tilted = transform(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), spec.fixture_pos)
    assert step_ok(spec, np.eye(4), upright, support=1.0)
    assert not step_ok(spec, np.eye(4), upright, support=0.0)
    assert not step_ok(spec, np.eye(4), tilted, support=1.0)


def test_occluder_hides_the_hole_in_the_tpv():
    cam = tpv_camera(128, 72)
    for seed in range(5):
        spec = sample_episode("peg_in_hole", seed)
        occ = occluder_pose(spec)[:3, 3]
        target = np.array(spec.fixture_pos) + np.array([-0.006, 0.0, 0.0])
        (uv_occ, _), (uv_hole, _) = cam.project(occ), cam.project(target)
        np.testing.assert_allclose(uv_occ, uv_hole, atol=0.05)
        assert 0.3 < occ[2] < 1.1

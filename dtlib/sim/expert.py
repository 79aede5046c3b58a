"""The privileged expert: task-space minimum-jerk segments, DLS IK, compliant contact phases (App. A.2).

The paper's expert is cuRobo with "32 waypoints (minimum-jerk)", collision checking of robot,
objects and table, "IK tolerance 2 mm position / 2° rotation", actions "6D EE delta pose + gripper"
resampled at 30 Hz. Ours, engine-agnostic (it talks to a `dtlib.sim.tasks.SimBackend`):

- `min_jerk_waypoints(A, B)`: 32 poses along ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` (position lerp, rotation
  slerp); `resample` turns them into one flange target per control step.
- `solve_ik`: damped least squares ``Δq = Jᵀ(JJᵀ + λ²I)⁻¹ e`` on the backend's Jacobian (MuJoCo's
  `mj_jacSite`), iterated to convergence; a solution is accepted when within 2 mm / 2°.
- Collision awareness: a transport segment whose swept held object would pass lower than the
  fixture's top plus a margin inside the fixture's footprint gets a via point at a safe height.
- `Expert.plan()`: a generator of ``(T_base_flange_target, gripper_opening_target)`` per control
  step. It is privileged: it re-reads the true object poses and the in-hand pose at every phase
  (and every step in contact phases), so it compensates the random grasp, slip and pushes.
  Insertion: transport above the fit, descend, insert with a lateral servo and a compliant search
  (back off and spiral when the depth stalls), release, retreat. Stabilization: orient the cube so
  one vertex is lowest, put it on the pen's top, press with a force servo, keep the pen's top over
  its base while pushes act.

Actions (`action_from`): ``[p* − p, log(R* Rᵀ), opening*]`` in the base frame, where ``p, R`` is the
measured flange pose at the step and ``p*, R*`` the commanded target.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.se3 import exp_rot, interpolate_pose, inv, pose_error, rot_z, transform
from dtlib.sim.tasks import EpisodeSpec, SimBackend, TaskVariant, grasp_transform

N_WAYPOINTS = 32  # minimum-jerk waypoints per segment (App. A table)
IK_POS_TOL = 0.002  # m (App. A table)
IK_ROT_TOL = math.radians(2.0)  # rad (App. A table)
SEARCH_SECONDS = 5.5  # s the contact search may take before the release
SEARCH_DESCENT = 0.012  # m/s of descent on the estimated axis
SEARCH_PITCH = 0.0004  # m between turns of the search spiral (≈ the radial clearance of the peg fits)
SEARCH_SPEED = 0.02  # m/s along the spiral (faster drags the object out of the grasp: seen at 0.04)
SEARCH_RADIUS = 0.006  # m, the spiral's largest radius (3σ of a 2 mm estimate)
SEARCH_INSIDE = 0.0012  # m below the fixture's face at which the object counts as in the fit
SEARCH_PRESS = 0.0006  # m the object is commanded below the face while it sweeps (a light press)
TOUCH_SPEED = 0.004  # m/s: each axis's first lateral speed towards the fit when touch gives its direction
TOUCH_DEAD = 0.0005  # m: a centre of pressure closer than this to the object's axis (per axis) gives no direction
TOUCH_NUDGE = 0.0001  # m per control step away from a wall contact once in the fit
SWEEP_REACH = 0.001  # m the touch sweep's reach grows by each leg (`sweep_offset`; TRAINING §38 screened 0.3–1 mm)
SWEEP_SPEED = 0.008  # m/s along the touch sweep (screened 2–8 mm/s)
TOUCH_RETREAT_S = 1.0  # s of the retreat after the touch search's release (0.4 s tilted released gears: TRAINING §30)


def spiral_advance(theta: float, hz: float) -> float:
    """The search spiral's angle one control step later: `SEARCH_SPEED` along the Archimedean spiral
    r = `SEARCH_PITCH` θ / 2π (at least one pitch of radius, so the start does not spin in place)."""
    r = SEARCH_PITCH * theta / (2 * math.pi)
    return theta + SEARCH_SPEED / hz / max(r, SEARCH_PITCH)


def spiral_offset(theta: float) -> np.ndarray:
    """The spiral's point (m, x and y about its centre) at angle `theta`, its radius capped at `SEARCH_RADIUS`."""
    r = min(SEARCH_PITCH * theta / (2 * math.pi), SEARCH_RADIUS)
    return r * np.array([math.cos(theta), math.sin(theta)])


def sweep_offset(travel: float) -> float:
    """The touch sweep's position (m, about its anchor) after `travel` m along the legs +r, −2r, +3r, … of reach
    growing by r = `SWEEP_REACH`, capped at `SEARCH_RADIUS`: a one-axis search that passes every point within the
    reach reached so far."""
    if not (travel >= 0 and math.isfinite(travel)):
        raise ValueError(f"travel must be a finite number >= 0 (m), got {travel!r}")
    pos, k = 0.0, 1
    while True:
        target = (-1.0) ** (k + 1) * min(k * SWEEP_REACH, SEARCH_RADIUS)
        leg = abs(target - pos)
        if travel <= leg:
            return pos + math.copysign(travel, target - pos)
        travel, pos, k = travel - leg, target, k + 1


def solve_ik(backend: SimBackend, T_target: np.ndarray, q0: np.ndarray, iters: int = 40,
             damping: float = 0.02) -> tuple[np.ndarray, bool, tuple[float, float]]:
    """Damped-least-squares IK from `q0`; returns (q, within 2 mm / 2°, (position error m, angle rad))."""
    q = np.array(q0, dtype=float)
    lam2 = damping**2
    err = np.zeros(6)
    for _ in range(iters):
        T, J = backend.jacobian(q)
        err = pose_error(T_target, T)
        if np.linalg.norm(err[:3]) < 1e-6 and np.linalg.norm(err[3:]) < 1e-5:
            break
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), err)
        step = float(np.abs(dq).max())
        if step > 0.3:
            dq *= 0.3 / step
        q = q + dq
    T, _ = backend.jacobian(q)
    err = pose_error(T_target, T)
    pe, re = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
    return q, bool(pe <= IK_POS_TOL and re <= IK_ROT_TOL), (pe, re)


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` on τ ∈ [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def min_jerk_waypoints(A: np.ndarray, B: np.ndarray, n: int = N_WAYPOINTS) -> list[np.ndarray]:
    """`n` poses from A to B along the minimum-jerk profile (equally spaced in time)."""
    return [interpolate_pose(A, B, float(s)) for s in min_jerk(np.linspace(0.0, 1.0, n))]


def resample(waypoints: list[np.ndarray], steps: int) -> list[np.ndarray]:
    """One pose per control step (steps ≥ 1) from waypoints equally spaced in time; ends at the last."""
    if steps < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps}")
    out = []
    n = len(waypoints) - 1
    for i in range(1, steps + 1):
        x = i / steps * n
        k = min(int(x), n - 1)
        out.append(interpolate_pose(waypoints[k], waypoints[k + 1], x - k))
    return out


def action_from(T_target: np.ndarray, T_measured: np.ndarray, opening: float) -> np.ndarray:
    """The 7-D action: flange Δ-pose (base frame) + gripper target opening."""
    return np.r_[pose_error(T_target, T_measured), opening].astype(np.float32)


def target_from_action(action: np.ndarray, T_measured: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse of `action_from`: the flange target and gripper opening an action commands."""
    a = np.asarray(action, dtype=float)
    if a.shape != (7,) or not np.isfinite(a).all():
        raise ValueError(f"action must be 7 finite numbers (dx dy dz rx ry rz opening), got {a}")
    R = exp_rot(a[3:6]) @ T_measured[:3, :3]
    return transform(R, T_measured[:3, 3] + a[:3]), float(a[6])


def fixture_top_margin(variant: TaskVariant) -> float:
    """Height (m) of the fixture's highest point above its origin (0 for holes/ports/shafts)."""
    tops = [s.pos[2] + (s.size[2] if s.kind == "box" else s.size[1]) for s in variant.fixture.shapes]
    return max(tops)


def fixture_offset(seed: int, sigma_mm: float, salt: int = 7) -> np.ndarray:
    """A per-episode error (m, base x and y) of the expert's fixture estimate: N(0, σ²) per axis, drawn from the
    episode seed and `salt` alone (the same seed gives the same error in either engine)."""
    if not (math.isfinite(sigma_mm) and sigma_mm >= 0):
        raise ValueError(f"sigma_mm must be a finite number >= 0, got {sigma_mm!r}")
    return np.random.default_rng([int(seed), int(salt)]).normal(0.0, sigma_mm / 1000.0, 2)


APPROACH_SALT = 8  # salt of the re-localised (near) estimate's error, independent of the far one (salt 7)


class Expert:
    """Privileged scripted expert for one episode (see module docstring)."""

    def __init__(self, backend: SimBackend, spec: EpisodeSpec, control_hz: float = 30.0,
                 in_hand_aware: bool = True, fixture_offset: tuple[float, float] = (0.0, 0.0),
                 search: bool = False, approach_offset: tuple[float, float] | None = None, touch: bool = False,
                 sweep: bool = False):
        """`in_hand_aware=False` gives a *blind* expert that assumes the nominal grasp (no in-hand
        offset): what a policy without touch would do if it only knew where the object should be.
        `fixture_offset` (m, base x and y) is the error of the expert's estimate of the fixture's position
        (0: the true pose); insertion plans and servos act on the estimate (`fixture_pose`).
        `approach_offset` (m): the estimate's error after re-localising the fit at the start of the approach,
        30 mm above it (a close view of the hole next to the object: a wrist camera's error rather than a far
        view's); None keeps `fixture_offset` throughout. `touch` (with `search`): the search follows the direction
        the support's centre of pressure gives (`_touch_search`) instead of sweeping the spiral; `sweep` (with
        `touch`): an axis the centre of pressure gives no direction on sweeps (`sweep_offset`) while the other one
        follows it (TRAINING §38: it did worse on the USB plugs than the touch search alone)."""
        self.fixture_offset = np.asarray(fixture_offset, dtype=float)
        if self.fixture_offset.shape != (2,) or not np.isfinite(self.fixture_offset).all():
            raise ValueError(f"fixture_offset must be two finite numbers (m), got {fixture_offset!r}")
        self.approach_offset = None if approach_offset is None else np.asarray(approach_offset, dtype=float)
        if self.approach_offset is not None and (self.approach_offset.shape != (2,)
                                                 or not np.isfinite(self.approach_offset).all()):
            raise ValueError(f"approach_offset must be None or two finite numbers (m), got {approach_offset!r}")
        self.b, self.spec, self.v = backend, spec, spec.variant
        self.hz = control_hz
        self.in_hand_aware = in_hand_aware
        self.search = bool(search)  # insert by contact search around the estimate (`_contact_search`)
        self.touch = bool(touch)  # … guided by the centre of pressure (`_touch_search`)
        if self.touch and not self.search:
            raise ValueError("touch=True guides the contact search: it needs search=True")
        self.sweep = bool(sweep)  # … sweeping an axis the centre of pressure leaves blank
        if self.sweep and not self.touch:
            raise ValueError("sweep=True extends the touch search: it needs touch=True")
        self.T_cmd = backend.flange_pose()
        self.opening = 0.0
        self.failure: str | None = None
        self.phase = "start"

    # ---------------------------------------------------------------- helpers
    def steps(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.hz)))

    def T_flange_obj(self) -> np.ndarray:
        """The held object in the flange frame: measured (privileged) or, blind, the nominal grasp."""
        if not self.in_hand_aware:
            return grasp_transform(self.v, (0.0, 0.0, 0.0))
        return inv(self.b.flange_pose()) @ self.b.object_pose(self.v.held.name)

    def fixture_pose(self) -> np.ndarray:
        """The expert's estimate of ``T_base_fixture``: the true pose moved by `fixture_offset`."""
        T = self.b.object_pose(self.v.fixture.name)
        if self.fixture_offset.any():
            T = T.copy()
            T[:2, 3] += self.fixture_offset
        return T

    def _segment(self, T_goal: np.ndarray, seconds: float, phase: str) -> Iterator[tuple[np.ndarray, float]]:
        self.phase = phase
        for T in resample(min_jerk_waypoints(self.T_cmd, T_goal), self.steps(seconds)):
            self.T_cmd = T
            yield T, self.opening

    def _hold(self, seconds: float, phase: str) -> Iterator[tuple[np.ndarray, float]]:
        self.phase = phase
        for _ in range(self.steps(seconds)):
            yield self.T_cmd, self.opening

    def aligned_yaw(self, T_obj: np.ndarray, T_fix: np.ndarray) -> np.ndarray:
        """Rotation (about z) of the fixture frame the held object should take, nearest to its yaw."""
        sym = self.v.yaw_symmetry
        yaw_obj = math.atan2(T_obj[1, 0], T_obj[0, 0])
        yaw_fix = math.atan2(T_fix[1, 0], T_fix[0, 0])
        if sym <= 0:
            return rot_z(yaw_obj - yaw_fix)
        k = round((yaw_obj - yaw_fix) / sym)
        return rot_z(k * sym)

    def obj_goal(self, height: float, offset_xy=(0.0, 0.0)) -> np.ndarray:
        """Desired held-object pose: upright on the fit's axis, `height` above the fixture origin."""
        T_fix = self.fixture_pose()
        T_obj = self.b.object_pose(self.v.held.name)
        R = T_fix[:3, :3] @ self.aligned_yaw(T_obj, T_fix)
        p = T_fix[:3, 3] + T_fix[:3, :3] @ np.array([offset_xy[0], offset_xy[1], height])
        return transform(R, p)

    def flange_for(self, T_obj_goal: np.ndarray) -> np.ndarray:
        return T_obj_goal @ inv(self.T_flange_obj())

    def _safe_via(self, T_goal: np.ndarray) -> np.ndarray | None:
        """A via pose at a safe height when the straight path would sweep the object into the fixture."""
        T_fix = self.fixture_pose()
        top = T_fix[2, 3] + fixture_top_margin(self.v) + 0.02
        T_fo = self.T_flange_obj()
        for s in np.linspace(0, 1, 12):
            T = interpolate_pose(self.T_cmd, T_goal, float(s))
            tip = (T @ T_fo)[:3, 3]
            if np.hypot(*(tip[:2] - T_fix[:2, 3])) < 0.06 and tip[2] < top and s < 0.9:
                via = T_goal.copy()
                via[2, 3] = max(T_goal[2, 3], self.T_cmd[2, 3], top + 0.05)
                return via
        return None

    # ---------------------------------------------------------------- plans
    def plan(self) -> Iterator[tuple[np.ndarray, float]]:
        """Per control step: (flange target, gripper opening target)."""
        yield from self._hold(0.1, "settle")
        if self.v.task == "tool_stabilization":
            yield from self._stabilize()
        else:
            yield from self._insert()

    def _insert(self) -> Iterator[tuple[np.ndarray, float]]:
        v = self.v
        goal = self.flange_for(self.obj_goal(0.03))
        via = self._safe_via(goal)
        if via is not None:
            yield from self._segment(via, 0.5, "lift")
        yield from self._segment(goal, 1.0, "transport")
        if self.approach_offset is not None:  # re-localise the fit from close by; the approach corrects to it
            self.fixture_offset = self.approach_offset
        yield from self._segment(self.flange_for(self.obj_goal(0.003)), 0.5, "approach")
        # insertion: descend along the axis, servoing the object's true position onto the axis
        self.phase = "insert"
        target_depth = -(v.insert_depth + 0.003)
        if self.search:
            yield from (self._touch_search if self.touch else self._contact_search)(target_depth)
            yield from self._release_and_retreat(TOUCH_RETREAT_S if self.touch else 0.4)
            return
        z_cmd, correction = 0.003, np.zeros(2)
        best, stall, spiral = 0.003, 0, 0
        speed = 0.012 / self.hz
        for _ in range(self.steps(2.5)):
            T_fix = self.fixture_pose()
            rel = inv(T_fix) @ self.b.object_pose(v.held.name)
            z_obj, err = rel[2, 3], -rel[:2, 3]
            if z_obj <= target_depth + 0.0005:
                break
            correction += 0.5 * err
            if z_obj < best - 0.0002:
                best, stall = z_obj, 0
            else:
                stall += 1
            offset = correction.copy()
            if stall > 6:  # compliant search: back off a little and spiral around the axis
                spiral += 1
                z_cmd = max(z_cmd, z_obj + 0.001)
                r, a = min(0.0002 * spiral, 0.0015), 2.4 * spiral
                offset = offset + r * np.array([math.cos(a), math.sin(a)])
                stall = 3
            z_cmd = max(min(z_cmd - speed, z_obj - 0.0005), z_obj - 0.003, target_depth)
            self.T_cmd = self.flange_for(self.obj_goal(z_cmd, offset))
            yield self.T_cmd, self.opening
        yield from self._release_and_retreat()

    def _release_and_retreat(self, retreat_s: float = 0.4) -> Iterator[tuple[np.ndarray, float]]:
        self.opening = min(self.v.grip_width + 0.012, kin.GRIPPER_MAX_OPENING)
        yield from self._hold(0.3, "release")
        up = self.T_cmd.copy()
        up[2, 3] += 0.04
        yield from self._segment(up, retreat_s, "retreat")

    def _contact_search(self, target_depth: float) -> Iterator[tuple[np.ndarray, float]]:
        """Find the fit by contact from an inexact estimate (`fixture_offset`): descend on the estimated axis;
        while the fixture's face blocks the object (touch: the object stops sinking although commanded lower),
        press lightly (`SEARCH_PRESS`, fixed at first contact) and sweep an outward spiral around the estimate;
        once the object sinks below the face it is in the fit: stop correcting sideways (the walls guide it) and
        push it home.

        Lateral information comes from the estimate alone; contact and the object's height below the face are
        what touch and proprioception reveal. The grasp is taken as touch measured it before contact, so a
        slide in the grasp is not chased. Measured (`python -m dtlib expert-study --search`): it recovers part
        of what an inexact estimate costs, and most remaining failures drop the object (the sweep drags it
        out of the grasp)."""
        v = self.v
        z_cmd, theta = 0.003, 0.0
        speed = SEARCH_DESCENT / self.hz
        inside = False
        hold_xy = np.zeros(2)
        z_floor = None  # lowest object height commanded while blocked: a fixed press, not one that ratchets down
        T_fo = self.T_flange_obj()  # the grasp as touch measured it before contact: not chased while sliding
        for _ in range(self.steps(SEARCH_SECONDS)):
            T_true = self.b.object_pose(v.fixture.name)
            z_obj = float((inv(T_true) @ self.b.object_pose(v.held.name))[2, 3])  # tip height above the face
            if z_obj <= target_depth + 0.0005:
                break
            rel = inv(self.fixture_pose()) @ self.b.object_pose(v.held.name)
            if not inside and z_obj < -SEARCH_INSIDE:
                inside, hold_xy = True, rel[:2, 3].copy()
                self.phase = "insert"
            if inside:  # in the fit: centre on where the object entered and let the walls guide it
                offset = hold_xy
            else:
                blocked = z_obj > -SEARCH_INSIDE and z_cmd < z_obj - 0.5 * SEARCH_PRESS
                if blocked:  # on the face: advance along the spiral
                    self.phase = "search"
                    if z_floor is None:
                        z_floor = z_obj - SEARCH_PRESS
                    theta = spiral_advance(theta, self.hz)
                offset = spiral_offset(theta)
            press = SEARCH_PRESS if not inside else 0.002
            z_cmd = max(min(z_cmd - speed, z_obj - 0.0002), z_obj - press, target_depth)
            if z_floor is not None and not inside:  # the object slid up in the grasp: do not chase it down
                z_cmd = max(z_cmd, z_floor)
            self.T_cmd = self.obj_goal(z_cmd, offset) @ inv(T_fo)
            yield self.T_cmd, self.opening

    def touch_direction(self, rel: np.ndarray) -> np.ndarray | None:
        """Where the fit lies from the object, per lateral axis of the estimated fixture frame (−1, 0 or +1), read
        from the centre of pressure (CoP) of the support (`SimBackend.support_centre`); None without support.

        On a hole the face carries the object only where it does not overlap the hole, so the fit lies away
        from the CoP; on a shaft its top carries the object where the fit is, so it lies towards it. Within
        `TOUCH_DEAD` of the object's axis an axis gives no direction. `rel`: the object in the estimated fixture
        frame (only the estimate is read: the CoP is relative to the object, the frame's error cancels)."""
        c = self.b.support_centre()
        if c is None:
            return None
        toward = 1.0 if self.v.task == "gear_assembly" else -1.0
        cop = (inv(self.fixture_pose()) @ np.append(c, 1.0))[:2] - rel[:2, 3]
        return toward * np.sign(np.where(np.abs(cop) > TOUCH_DEAD, cop, 0.0))

    def _touch_search(self, target_depth: float) -> Iterator[tuple[np.ndarray, float]]:
        """Find the fit by touch from an inexact estimate: descend on the estimated axis; while the face blocks
        the object, move each lateral axis the way `touch_direction` says at `TOUCH_SPEED`, halving that axis's
        step whenever its direction flips; where touch gives no direction (the object overlaps no part of the
        fit) sweep the spiral around the point where it was lost. Once the object sinks below the face, follow it
        sideways, nudged away from a wall it touches, and push it home; release once it is deep enough and free of
        the walls. The grasp is read as touch measures it at each step (a tilt in the grasp is corrected).

        The CoP is read from the twin's contacts, standing in for what the tactile images show of it (the tilt
        and shear it causes, TRAINING §26). Measured against the spiral in TRAINING §30."""
        v = self.v
        z_cmd, speed = 0.003, SEARCH_DESCENT / self.hz
        inside, offset, centre, theta = False, np.zeros(2), np.zeros(2), 0.0
        step, last = np.full(2, TOUCH_SPEED / self.hz), np.zeros(2)
        anchor, travel = np.zeros(2), np.zeros(2)  # the sweep's centre and distance per axis (`sweep`)
        for _ in range(self.steps(SEARCH_SECONDS)):
            T_obj = self.b.object_pose(v.held.name)
            z_obj = float((inv(self.b.object_pose(v.fixture.name)) @ T_obj)[2, 3])  # touch + proprioception
            rel = inv(self.fixture_pose()) @ T_obj
            s = self.touch_direction(rel)
            if z_obj <= target_depth + 0.0005 and s is None:
                break  # deep enough and free of the walls: release
            if not inside and z_obj < -SEARCH_INSIDE:
                inside, self.phase = True, "insert"
            if inside:
                offset = rel[:2, 3] + (TOUCH_NUDGE * s if s is not None else 0.0)
            elif z_obj > -SEARCH_INSIDE and z_cmd < z_obj - 0.5 * SEARCH_PRESS and s is not None:
                self.phase = "search"
                if not s.any():  # no overlap with the fit: spiral out around where the direction was lost
                    if theta == 0.0:
                        centre = offset.copy()
                    theta = spiral_advance(theta, self.hz)
                    offset = centre + spiral_offset(theta)
                else:
                    theta = 0.0
                    step = np.where(s * last < 0, np.maximum(step * 0.5, 0.00005), step)
                    last = np.where(s != 0, s, last)
                    offset = offset + s * step
                    if self.sweep:  # an axis with no direction sweeps about where it last had one
                        anchor = np.where(s != 0, offset, anchor)
                        travel = np.where(s != 0, 0.0, travel + SWEEP_SPEED / self.hz)
                        offset = np.where(s != 0, offset, anchor + [sweep_offset(d) for d in travel])
            press, sp = (0.002, 2 * speed) if inside else (SEARCH_PRESS, speed)
            z_cmd = max(min(z_cmd - sp, z_obj - 0.0002), z_obj - press, target_depth)
            self.T_cmd = self.obj_goal(z_cmd, offset) @ inv(self.T_flange_obj())
            yield self.T_cmd, self.opening

    def vertex_in_flange(self) -> np.ndarray:
        """The cube vertex used for support, in the flange frame (the one at flange −x +y +z)."""
        T_fo = self.T_flange_obj()
        h = self.v.held.shapes[0].size[0]
        corners = np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
        pts = corners @ T_fo[:3, :3].T + T_fo[:3, 3]
        score = pts @ np.array([-1.0, 1.0, 1.0])
        return pts[int(np.argmax(score))]

    def _stabilize(self) -> Iterator[tuple[np.ndarray, float]]:
        pen_len = 2 * self.v.fixture.shapes[0].size[1]
        d_f = np.array([-0.8, 0.15, 1.0])  # flange axis turned straight down: the vertex is lowest
        d_f /= np.linalg.norm(d_f)
        R0 = self.T_cmd[:3, :3]
        u = R0 @ d_f  # current direction of the chosen "down" axis
        target = np.array([0.0, 0.0, -1.0])
        axis = np.cross(u, target)
        angle = math.atan2(np.linalg.norm(axis), float(u @ target))
        R_goal = exp_rot(axis / max(np.linalg.norm(axis), 1e-12) * angle) @ R0

        def flange_at(vertex_goal: np.ndarray) -> np.ndarray:
            return transform(R_goal, vertex_goal - R_goal @ self.vertex_in_flange())

        def pen_top() -> np.ndarray:
            return (self.b.object_pose(self.v.fixture.name) @ np.array([0, 0, pen_len, 1.0]))[:3]

        yield from self._segment(flange_at(pen_top() + np.array([0, 0, 0.03])), 1.0, "transport")
        yield from self._segment(flange_at(pen_top() + np.array([0, 0, 0.004])), 0.5, "approach")
        self.phase = "press"
        force_goal, gain = 1.0, 0.00002
        vz = pen_top()[2] + 0.004
        vxy = pen_top()[:2].copy()
        total = self.steps(4.6) - self.steps(1.6)
        for _ in range(total):
            f = self.b.support_force()
            if f <= 0.05:
                vz -= 0.0008
            else:
                vz += float(np.clip(gain * (f - force_goal), -0.0003, 0.0003))
            T_pen = self.b.object_pose(self.v.fixture.name)
            base_xy, top = T_pen[:2, 3], pen_top()
            vxy = vxy + 0.3 * (base_xy - top[:2])
            self.T_cmd = flange_at(np.r_[vxy, vz])
            self.phase = "stabilize" if f > 0.05 else "press"
            yield self.T_cmd, self.opening

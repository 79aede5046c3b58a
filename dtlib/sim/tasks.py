"""The four contact-rich tasks and their nine objects, engine-agnostic (§4.1, App. A).

Everything a simulator twin needs to build and judge a task, and nothing engine-specific:

- geometry: each object is a set of primitive `Shape`s (boxes, cylinders) in its own frame, so the
  MuJoCo twin (`dtlib.sim.mjcf`) and a PyBullet twin build the same bodies; holes, slots and gear bores
  are polygonal rings of boxes;
- randomization (`sample_episode`): fixture pose, start pose of the flange, frictions, the in-hand
  grasp (offset along the finger, across it, tilt about the closing axis) and disturbances (pushes);
- success tests (`success_window`): geometric criteria that must hold over a final window of steps
  (App. A.4: "insertion depth, alignment error, sustained stability");
- the language instruction of each task;
- `SimBackend`, the small interface an engine implements for `dtlib.sim.expert` and `dtlib.sim.rollout`.

Task objects (nine variants): peg-in-hole with a round, square and rectangular peg (diametral
clearance 0.8 mm); a USB-A or USB-C plug into its port (0.4 mm); gear onto a shaft, small and large
(0.8 mm);
tool stabilization with a gripped cube supporting a thin pen of two sizes, pressed on the pen's top
with one cube vertex while random pushes act on the pen. Every episode starts with the held object
already grasped at a random in-hand pose (as in insertion benchmarks), so the in-hand state is
only visible in the tactile imprint: at preset resolution it is a fraction of a pixel in the TPV.

Frames: an object's frame has z along its axis (up when placed); a held object's origin is at its
insertion end (peg tip, plug tip, gear bottom face; cube centre), a fixture's at the top centre of
its hole / the top of its shaft base. The grasp is ``T_flange_obj = Tr(c, 0, SENSOR_Z + a) · Ry(θ) ·
Rx(π) · Tr(0, 0, −g)`` with ``a`` along the finger (flange z), ``c`` across it (flange x), ``θ`` the
tilt about the closing axis (flange y) and ``g`` the object's grasp height above its origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.se3 import inv, quat_z, rot_x, rot_y, rot_z, transform

TASKS = ("peg_in_hole", "usb_insert", "gear_assembly", "tool_stabilization")
FIXTURE_CENTRE = (0.45, -0.33)  # m, nominal fixture position on the table (inside the TPV image)
GREY, METAL, WOOD = (0.55, 0.57, 0.6, 1.0), (0.78, 0.78, 0.8, 1.0), (0.55, 0.4, 0.25, 1.0)


@dataclass(frozen=True)
class Shape:
    """A primitive in its object's frame (MuJoCo size conventions)."""

    kind: str  # "box" (half extents x y z) or "cylinder" (radius, half length along z)
    size: tuple[float, ...]  # m
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, centre in the object frame
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # wxyz, orientation in the object frame
    rgba: tuple[float, float, float, float] = GREY  # colour
    collide: bool = True  # takes part in contacts


@dataclass(frozen=True)
class ObjectSpec:
    """A rigid task object: free (held / pushed) or a fixture posed at reset."""

    name: str  # unique body name
    shapes: tuple[Shape, ...]  # its primitives
    mass: float = 0.05  # kg (free objects)
    free: bool = True  # free body (True) or fixture (False)
    friction: float = 1.0  # nominal sliding friction (randomized per episode)
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, centre of mass in the object frame
    inertia: tuple[float, float, float] = (1e-5, 1e-5, 1e-5)  # kg m², principal moments


@dataclass(frozen=True)
class TaskVariant:
    """One of the nine object variants of a task."""

    task: str  # task name (TASKS)
    name: str  # variant name, e.g. "round"
    held: ObjectSpec  # the grasped object
    fixture: ObjectSpec  # the hole / port / shaft / pen (the pen is free)
    grip_width: float  # m, the held object's width between the pads (along flange y)
    grasp_height: float  # m, g: grasp centre above the held object's origin
    along_nominal: float  # m, mean grasp offset along the finger (flange z)
    clearance: float  # m, diametral clearance of the fit (0 for tool stabilization)
    insert_depth: float  # m, depth the success test requires (tilt bound in rad for stabilization)
    instruction: str  # language instruction
    yaw_symmetry: float  # rad, rotational symmetry of the fit about z (0: round, any yaw fits)
    fixture_z: float  # m, height of the fixture origin above the table


@dataclass(frozen=True)
class Push:
    """A disturbance: a constant force on an object for a few control steps."""

    body: str  # object receiving the force
    start: int  # first control step
    steps: int  # duration, control steps
    force: tuple[float, float, float]  # N, base frame


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything random about one episode, drawn from its seed (`sample_episode`)."""

    variant: TaskVariant  # task and objects
    seed: int  # the attempt's seed
    fixture_pos: tuple[float, float, float]  # m, fixture origin (pen: its base centre) in the base frame
    fixture_yaw: float  # rad, fixture rotation about z
    start_flange: tuple[float, float, float]  # m, flange start position (tool down)
    start_yaw: float  # rad, flange start rotation about the base z (relative to the fit)
    in_hand: tuple[float, float, float]  # (along m, across m, tilt rad) grasp offset
    object_friction: float  # sliding friction of the task objects
    pad_friction: float  # sliding friction of the gel pads (grasp)
    pushes: tuple[Push, ...] = field(default_factory=tuple)  # disturbances
    pen_tilt: tuple[float, float] = (0.0, 0.0)  # rad, initial pen tilt about x and y (stabilization)


# ------------------------------------------------------------------------------------------------
# geometry


def box_inertia(mass: float, half: tuple[float, float, float]) -> tuple[float, float, float]:
    """Principal moments of a solid box of half extents `half`."""
    x, y, z = (2 * h for h in half)
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def ring_shapes(inner: float, outer: float, z0: float, z1: float, n: int, rgba=GREY,
                phase: float = 0.0) -> tuple[Shape, ...]:
    """A polygonal ring of `n` boxes: inner apothem `inner`, outer radius ≥ `outer`, from z0 to z1."""
    half_r = (outer - inner) / 2
    half_t = outer * math.tan(math.pi / n) + 1e-4
    shapes = []
    for k in range(n):
        a = phase + 2 * math.pi * k / n
        r = inner + half_r
        shapes.append(Shape("box", (half_r, half_t, (z1 - z0) / 2), (r * math.cos(a), r * math.sin(a), (z0 + z1) / 2),
                            quat_z(a), rgba))
    return tuple(shapes)


def slot_shapes(hx: float, hy: float, wall: float, z0: float, z1: float, rgba=GREY) -> tuple[Shape, ...]:
    """Four walls around a rectangular opening of half size (hx, hy), from z0 to z1."""
    hz, zc = (z1 - z0) / 2, (z0 + z1) / 2
    return (
        Shape("box", (hx + 2 * wall, wall, hz), (0.0, hy + wall, zc), rgba=rgba),
        Shape("box", (hx + 2 * wall, wall, hz), (0.0, -hy - wall, zc), rgba=rgba),
        Shape("box", (wall, hy, hz), (hx + wall, 0.0, zc), rgba=rgba),
        Shape("box", (wall, hy, hz), (-hx - wall, 0.0, zc), rgba=rgba),
    )


def _peg(name: str, section: str, clearance: float) -> TaskVariant:
    length, depth = 0.060, 0.025
    color = (0.85, 0.45, 0.15, 1.0)
    if section == "round":
        r = 0.006
        held = (Shape("cylinder", (r, length / 2), (0, 0, length / 2), rgba=color),)
        walls = ring_shapes(r + clearance / 2, r + 0.02, -depth, 0.0, 16)
        width, sym, hx = 2 * r, 0.0, r
    else:
        hx, hy = (0.006, 0.006) if section == "square" else (0.008, 0.0045)
        held = (Shape("box", (hx, hy, length / 2), (0, 0, length / 2), rgba=color),)
        walls = slot_shapes(hx + clearance / 2, hy + clearance / 2, 0.012, -depth, 0.0)
        width, sym = 2 * hy, (math.pi / 2 if section == "square" else math.pi)
    base = Shape("box", (0.04, 0.04, 0.004), (0, 0, -depth - 0.004), rgba=WOOD)
    fixture = ObjectSpec("hole", walls + (base,), free=False)
    mass = 0.03
    obj = ObjectSpec("peg", held, mass=mass, com=(0, 0, length / 2),
                     inertia=box_inertia(mass, (hx, width / 2, length / 2)))
    return TaskVariant("peg_in_hole", section, obj, fixture, width, 0.050, 0.0, clearance, 0.015,
                       f"insert the {section} peg into the hole", sym, depth + 0.008)


def _usb(kind: str) -> TaskVariant:
    """USB-A (12 × 4.5 mm tip) or USB-C (8.3 × 2.5 mm tip) plug and its port, 0.4 mm clearance."""
    tip_h, handle_h = 0.012, 0.024
    tx, ty, hx, hy = (0.006, 0.00225, 0.008, 0.0045) if kind == "usb_a" else (0.00415, 0.00125, 0.006, 0.0035)
    tip = Shape("box", (tx, ty, tip_h / 2), (0, 0, tip_h / 2), rgba=METAL)
    handle = Shape("box", (hx, hy, handle_h / 2), (0, 0, tip_h + handle_h / 2), rgba=(0.1, 0.1, 0.12, 1.0))
    mass = 0.012
    held = ObjectSpec("plug", (tip, handle), mass=mass, com=(0, 0, tip_h + handle_h / 2),
                      inertia=box_inertia(mass, (hx, hy, (tip_h + handle_h) / 2)))
    c = 0.0004
    walls = slot_shapes(tx + c / 2, ty + c / 2, 0.008, -0.014, 0.0, rgba=METAL)
    base = Shape("box", (0.03, 0.03, 0.004), (0, 0, -0.014 - 0.004), rgba=(0.2, 0.35, 0.2, 1.0))
    fixture = ObjectSpec("port", walls + (base,), free=False)
    label = "USB-A" if kind == "usb_a" else "USB-C"
    return TaskVariant("usb_insert", kind, held, fixture, 2 * hy, 0.032, 0.0, c, 0.008,
                       f"plug the {label} connector into the port", math.pi, 0.014 + 0.008)


def _gear(name: str, bore: float, outer: float) -> TaskVariant:
    c, thick = 0.0008, 0.010
    n = 16
    teeth = ring_shapes(bore + c / 2, outer, 0.0, thick, n, rgba=(0.3, 0.45, 0.75, 1.0))
    mass = 0.04 if name == "small" else 0.08
    held = ObjectSpec("gear", teeth, mass=mass, com=(0, 0, thick / 2),
                      inertia=box_inertia(mass, (outer, outer, thick / 2)))
    shaft_h = 0.040
    shaft = Shape("cylinder", (bore, shaft_h / 2), (0, 0, -shaft_h / 2), rgba=METAL)  # origin: shaft top
    collar = Shape("cylinder", (bore + 0.006, 0.002), (0, 0, -shaft_h + 0.002), rgba=METAL)
    plate = Shape("box", (0.045, 0.045, 0.004), (0, 0, -shaft_h - 0.004), rgba=WOOD)
    fixture = ObjectSpec("shaft", (shaft, collar, plate), free=False)
    width = 2 * outer  # across the flats facing the pads
    return TaskVariant("gear_assembly", name, held, fixture, width, thick / 2, 0.004, c, 0.025,
                       f"put the {name} gear onto the shaft", 0.0, shaft_h + 0.008)


def _stab(name: str, radius: float, length: float) -> TaskVariant:
    h = 0.0125
    mass = 0.05
    cube = ObjectSpec("cube", (Shape("box", (h, h, h), rgba=(0.8, 0.2, 0.2, 1.0)),), mass=mass,
                      inertia=box_inertia(mass, (h, h, h)))
    pen_mass = 2700 * math.pi * radius**2 * length
    pen = ObjectSpec("pen", (Shape("cylinder", (radius, length / 2), (0, 0, length / 2), rgba=(0.2, 0.3, 0.8, 1.0)),),
                     mass=pen_mass, com=(0, 0, length / 2),
                     inertia=box_inertia(pen_mass, (radius, radius, length / 2)))
    return TaskVariant("tool_stabilization", name, cube, pen, 2 * h, 0.0, 0.008, 0.0, math.radians(4.0),
                       "hold the pen upright by pressing a cube corner on its top", 2 * math.pi, 0.0)


def variants(task: str) -> tuple[TaskVariant, ...]:
    """The object variants of `task` (nine in all over the four tasks)."""
    check_task(task)
    if task == "peg_in_hole":
        return tuple(_peg(s, s, 0.0008) for s in ("round", "square", "rect"))
    if task == "usb_insert":
        return (_usb("usb_a"), _usb("usb_c"))
    if task == "gear_assembly":
        return (_gear("small", 0.005, 0.020), _gear("large", 0.007, 0.027))
    return (_stab("pen_thin", 0.004, 0.10), _stab("pen_long", 0.005, 0.13))


def all_variants() -> tuple[TaskVariant, ...]:
    """All nine variants, task by task."""
    return tuple(v for t in TASKS for v in variants(t))


def check_task(task: str) -> str:
    """`task` if it is one of `TASKS`, else ValueError."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    return task


# ------------------------------------------------------------------------------------------------
# poses (the rigid-transform helpers are `dtlib.core.se3`'s; the names imported from it stay importable
# from here, as dtlib.sim.rollout and dtlib.eval.closed_loop take `inv` from this module)


TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # flange rotation with the tool axis pointing down (base −z)


def grasp_transform(variant: TaskVariant, in_hand: tuple[float, float, float]) -> np.ndarray:
    """``T_flange_obj`` of the held object for an in-hand offset (along, across, tilt)."""
    along, across, tilt = in_hand
    return (transform(rot_y(tilt), (across, 0.0, kin.SENSOR_Z + variant.along_nominal + along))
            @ transform(rot_x(math.pi)) @ transform(None, (0.0, 0.0, -variant.grasp_height)))


def in_hand_offset(variant: TaskVariant, T_flange_obj: np.ndarray) -> np.ndarray:
    """(along m, across m, tilt rad) of a measured ``T_flange_obj`` (inverse of `grasp_transform`)."""
    centre = T_flange_obj @ np.array([0.0, 0.0, variant.grasp_height, 1.0])
    axis = T_flange_obj[:3, 2]
    tilt = math.atan2(-axis[0], -axis[2])
    return np.array([centre[2] - kin.SENSOR_Z - variant.along_nominal, centre[0], tilt])


# ------------------------------------------------------------------------------------------------
# randomization


def sample_episode(task: str, seed: int) -> EpisodeSpec:
    """Draw the random quantities of one attempt from `seed` (a pure function of it)."""
    check_task(task)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), TASKS.index(task)])
    vs = variants(task)
    variant = vs[int(seed) % len(vs)]  # balanced over the variants
    fx, fy = FIXTURE_CENTRE
    pos = (fx + rng.uniform(-0.04, 0.04), fy + rng.uniform(-0.04, 0.04), variant.fixture_z)
    yaw = float(rng.uniform(-0.35, 0.35))
    start = (0.42 + rng.uniform(-0.03, 0.03), -0.30 + rng.uniform(-0.03, 0.03), 0.30 + rng.uniform(-0.02, 0.02))
    in_hand = (float(rng.uniform(-0.003, 0.003)), float(rng.uniform(-0.003, 0.003)),
               float(rng.uniform(-math.radians(6), math.radians(6))))
    pushes: list[Push] = []
    pen_tilt = (0.0, 0.0)
    if task == "tool_stabilization":
        pen_tilt = (float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-0.01, 0.01)))
        for k in range(3):
            a = rng.uniform(0, 2 * math.pi)
            mag = rng.uniform(0.15, 0.4)
            pushes.append(Push("pen", int(60 + 18 * k + rng.integers(0, 6)), int(rng.integers(3, 6)),
                               (mag * math.cos(a), mag * math.sin(a), 0.0)))
    else:
        a = rng.uniform(0, 2 * math.pi)
        mag = rng.uniform(0.3, 1.0)
        pushes.append(Push(variant.held.name, int(rng.integers(12, 30)), int(rng.integers(2, 5)),
                           (mag * math.cos(a), mag * math.sin(a), 0.0)))
    return EpisodeSpec(
        variant=variant, seed=int(seed), fixture_pos=pos, fixture_yaw=yaw, start_flange=start,
        start_yaw=float(rng.uniform(-0.3, 0.3)), in_hand=in_hand,
        object_friction=float(rng.uniform(0.6, 1.0)), pad_friction=float(rng.uniform(1.0, 1.4)),
        pushes=tuple(pushes), pen_tilt=pen_tilt,
    )


def fixture_transform(spec: EpisodeSpec) -> np.ndarray:
    """``T_base_fixture`` (the pen: its initial pose, base centre, tilted by `spec.pen_tilt`)."""
    R = rot_z(spec.fixture_yaw)
    if spec.variant.task == "tool_stabilization":
        R = rot_x(spec.pen_tilt[0]) @ rot_y(spec.pen_tilt[1])
    return transform(R, spec.fixture_pos)


def occluder_pose(spec: EpisodeSpec, camera_pos=(0.70, -0.49, 1.14), height: float = 0.70) -> np.ndarray:
    """Pose of the TPV-only occluder: on the camera ray to the fixture, hiding its −x half."""
    cam = np.asarray(camera_pos, dtype=float)
    target = np.asarray(spec.fixture_pos, dtype=float) + np.array([-0.006, 0.0, 0.0])
    s = (height - target[2]) / (cam[2] - target[2])
    p = target + s * (cam - target)
    return transform(None, p)


# ------------------------------------------------------------------------------------------------
# success tests


def tilt_of(T: np.ndarray) -> float:
    """Angle (rad) between an object's z axis and the base z axis."""
    return float(math.acos(np.clip(T[2, 2], -1.0, 1.0)))


def step_ok(spec: EpisodeSpec, T_held: np.ndarray, T_fix: np.ndarray, support: float = 0.0) -> bool:
    """Whether the geometric success criterion holds at one step.

    Insertion tasks: the held object's origin is at least `insert_depth` below the fixture's top,
    within the clearance plus 1 mm of the axis, tilted less than 5°. Stabilization: the pen's tilt is
    within `insert_depth` (the tilt bound) and the cube presses on it (`support` > 0 N).
    """
    v = spec.variant
    if v.task == "tool_stabilization":
        return tilt_of(T_fix) <= v.insert_depth and support > 0.0
    rel = inv(T_fix) @ T_held
    lateral = float(np.hypot(rel[0, 3], rel[1, 3]))
    return bool(rel[2, 3] <= -v.insert_depth and lateral <= v.clearance / 2 + 0.001 and tilt_of(rel) <= math.radians(5))


SUPPORT_MIN_N = 0.05  # N of support under which `SimBackend.support_centre` gives no centre of pressure


def pressure_centre(contacts) -> np.ndarray | None:
    """Force-weighted mean position (3,) of ``(normal force N, position (3,))`` contacts; None under `SUPPORT_MIN_N`."""
    total = sum(f for f, _ in contacts)
    if total <= SUPPORT_MIN_N:
        return None
    return sum(f * np.asarray(p, float) for f, p in contacts) / total


SUCCESS_WINDOW = {"peg_in_hole": 10, "usb_insert": 10, "gear_assembly": 10, "tool_stabilization": 30}
# control steps over which `step_ok` must hold at the end of an episode (stabilization: one second)


def success_window(task: str, oks: list[bool]) -> bool:
    """The temporal part of the test: the task's last `SUCCESS_WINDOW` steps all pass `step_ok`."""
    window = SUCCESS_WINDOW[check_task(task)]
    return len(oks) >= window and all(oks[-window:])


# ------------------------------------------------------------------------------------------------
# the engine interface


class SimBackend(Protocol):
    """What `dtlib.sim.expert` and `dtlib.sim.rollout` need from a simulator twin (MuJoCo, PyBullet)."""

    engine: str  # "mujoco" or "pybullet"
    physics_dt: float  # s, the engine's timestep

    def reset(self, spec: EpisodeSpec) -> None:
        """Build/reset the scene for `spec`; the held object is grasped and settled."""

    def joint_pos(self) -> np.ndarray:
        """Arm joint positions (6,), rad."""

    def flange_pose(self) -> np.ndarray:
        """Measured ``T_base_flange`` (4, 4)."""

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_base_flange, J)`` at joints `q`: J is (6, 6), rows (linear; angular) in the base frame."""

    def gripper_opening(self) -> float:
        """Opening between the gel surfaces, m."""

    def sensor_poses(self) -> np.ndarray:
        """Measured ``T_base_sensor`` of the (left, right) gels, (2, 4, 4)."""

    def object_pose(self, name: str) -> np.ndarray:
        """``T_base_obj`` (4, 4) of a task object."""

    def support_force(self) -> float:
        """Normal force (N) between the held object and the fixture (used by the stabilization expert)."""

    def support_centre(self) -> np.ndarray | None:
        """Force-weighted centre (base frame, m) of the contacts between the held object and the fixture, None
        under `SUPPORT_MIN_N` of support (the touch-guided search of `dtlib.sim.expert`)."""

    def step(self, q_target: np.ndarray, opening_target: float, step_index: int) -> None:
        """Advance one control step (1 / control_hz) towards joint and gripper targets, applying pushes."""

    def observe(self) -> dict[str, np.ndarray]:
        """Per-step observations: tpv_rgb (H, W, 3) uint8, wrist_rgb, tactile_depth (2, h, w) mm,
        tactile_shear (2, h, w, 2) mm, contact_force (2,) N; images only when rendering is on."""


def observe_twin(backend) -> dict[str, np.ndarray]:
    """`SimBackend.observe` shared by both twins, from their rendering primitives.

    `backend` provides `render_enabled`, `render_rgb() -> (tpv, wrist)`, `render_indentation() -> (2, h, w)`,
    `shear_field(depth) -> (2, h, w, 2)` and `pad_forces() -> (2,)`.
    """
    obs: dict[str, np.ndarray] = {}
    if backend.render_enabled:
        obs["tpv_rgb"], obs["wrist_rgb"] = backend.render_rgb()
        depth = backend.render_indentation()
        obs["tactile_depth"] = depth
        obs["tactile_shear"] = backend.shear_field(depth)
    obs["contact_force"] = backend.pad_forces().astype(np.float32)
    return obs

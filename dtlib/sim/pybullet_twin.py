"""The PyBullet twin — the "real robot" of this reproduction (docs/ARCHITECTURE.md §4; §4.1, App. A).

The paper trains on 80 % simulated and 20 % real demonstrations. We have no robot, so a second,
independent engine plays "real": another contact solver (Bullet's sequential-impulse LCP instead of
MuJoCo's convex soft contacts), another renderer (TinyRenderer, a CPU rasterizer) and noisier, worn
tactile sensors (`dtlib.tactile.noise.SensorNoise` on). `PybulletBackend` implements
`dtlib.sim.tasks.SimBackend` from the same task definitions as the MuJoCo twin: the same four tasks and
nine objects (`dtlib.sim.tasks`), the same robot (`dtlib.sim.urdf.robot_urdf` from `NOVA2_DH`), the same
cameras (`dtlib.core.camera` intrinsics and extrinsics) and the same expert (`dtlib.sim.expert`).

Physics: DIRECT mode only; timestep `pybullet_dt` (default 1/240 s, 8 steps per 30 Hz control step,
as the MuJoCo twin); arm joints position-controlled towards targets interpolated linearly over the
substeps; fingers position-controlled with the MuJoCo twin's force limit (the grip force) and geared
together (a ``JOINT_GEAR`` constraint: without it both force-limited fingers are neutral in the closing
direction and the held object drifts sideways with the arm's accelerations). Grasps follow docs/ARCHITECTURE.md §9:
high lateral friction (the episode's pad friction, ≥ 1) and ``frictionAnchor`` on the finger and pad
links, plus torsional (spinning) friction — a peg's line contact on a pad otherwise holds no torque
and a 1 N push swings it about the closing axis. URDF cylinders are loaded as true cylinders
(``URDF_USE_IMPLICIT_CYLINDER``): PyBullet's default convex-hull cylinders carry a collision margin
that jams the 0.4 mm fits of the gear and round peg. The scene is rebuilt at every `reset`
(``resetSimulation``) so an episode never depends on the previous one: the same seed gives the same
bytes.

Cameras: TinyRenderer RGB with the OpenGL projection matrix built from the pinhole K
(`projection_matrix`) and the view matrix from ``T_base_cam`` (OpenCV axes → OpenGL axes), so a
base-frame point lands on the pixel `dtlib.core.camera.Camera.project` predicts (tested). The TPV-only
occluder is moved out of the scene for the wrist render.

Indentation (mm, ≥ 0), the same definition, units and pixel frame as the MuJoCo twin
(`dtlib.sim.mujoco_twin`): pixel (i, j) of a ``h × w`` map is the sensor-frame point
``x = (j + ½ − w/2)·s``, ``y = (i + ½ − h/2)·s``, ``s = GEL_FIELD[0]/h``, and the map holds
``clip(−z_object, 0, GEL_THICKNESS)`` where ``z_object`` is the first object surface along the
sensor normal. TinyRenderer has no orthographic projection and no per-body visibility, so the maps
are rendered in a second PyBullet world holding only the table and the task objects (poses copied
from the physics world every step), by a depth camera `TACTILE_CAM_DIST` behind the gel with a
narrow field of view: the rays are parallel to within 0.01 mm over the gel's 4 mm. The shear field
is the MuJoCo twin's kinematic stick model (`shear_field`).
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.camera import Camera, tpv_camera, wrist_camera
from dtlib.core.se3 import inv, mat_to_quat_xyzw, quat_xyzw_to_mat, rot_z, transform
from dtlib.sim import urdf
from dtlib.sim.mjcf import GEL_RECESS, TACTILE_CAM_BACK
from dtlib.sim.tasks import (
    TOOL_DOWN,
    EpisodeSpec,
    fixture_transform,
    grasp_transform,
    observe_twin,
    occluder_pose,
    pressure_centre,
)
from dtlib.tactile.elastic import gel_elastic_indentation, gel_elastic_shear

SETTLE_TIME = 0.25  # s of physics after placing the grasped object (as the MuJoCo twin)
TACTILE_CAM_DIST = 2.0  # m, distance of the tactile depth camera behind the gel surface (near-parallel rays)
ARM_FORCE = 2000.0  # N m, torque limit of each arm joint's position motor
ARM_GAIN = 0.8  # PyBullet position gain of the arm motors (per-step fraction of the error corrected)
ARM_VELOCITY_GAIN = 1.0  # PyBullet velocity gain of the arm motors (feed-forward of the interpolated targets)
FINGER_FORCE = 10.0  # N, force limit of each finger (the MuJoCo twin's finger_force)
FINGER_GAIN = 0.05  # PyBullet position gain of the finger motors
PAD_SPINNING_FRICTION = 0.006  # m, torsional friction of the pads (MuJoCo's condim 6: line contacts hold torque)
SOLVER_ITERATIONS = 80  # Bullet solver iterations per step
ZNEAR, ZFAR = 0.01, 5.0  # m, clipping planes of the RGB cameras


def real_sensor_noise() -> tuple:
    """The "real" sensors' noise and wear: `SensorNoise` defaults, a different worn gel on each finger."""
    from dtlib.tactile import SensorNoise

    return tuple(SensorNoise(wear_seed=k) for k in range(len(kin.SENSOR_SIDES)))


def projection_matrix(K: np.ndarray, width: int, height: int, near: float = ZNEAR, far: float = ZFAR) -> list[float]:
    """OpenGL projection (column-major 16 floats) of a pinhole `K` for PyBullet's TinyRenderer.

    TinyRenderer samples column ``j`` at screen x = j, i.e. NDC ``x = 2j/W − 1``, and row ``i`` (from
    the top) at NDC ``y = 1 − 2(i + 1)/H`` (measured: a half-pixel shift against the OpenGL centre
    convention). With this matrix the centre of pixel ``(u, v)`` is OpenCV's ``u = fx X/Z + cx``,
    ``v = fy Y/Z + cy``, as `dtlib.core.camera.Camera.project` (tested).
    """
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.array([
        [2 * fx / width, -2 * s / width, 1 - 2 * cx / width, 0.0],
        [0.0, 2 * fy / height, 2 * (cy + 1) / height - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])
    return P.T.ravel().tolist()


def view_matrix(T_base_cam_cv: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major) of a camera pose given in OpenCV axes (+z forward, +y down)."""
    T_gl = T_base_cam_cv.copy()
    T_gl[:3, :3] = T_base_cam_cv[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    return inv(T_gl).T.ravel().tolist()


def linear_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z-depth from an OpenGL depth buffer in [0, 1]."""
    return far * near / (far - (far - near) * buffer)


class PybulletBackend:
    """PyBullet twin of the four tasks (see module docstring)."""

    engine = "pybullet"

    def __init__(self, image_hw: tuple[int, int] = (72, 128), tactile_hw: tuple[int, int] = (120, 160),
                 control_hz: float = 30.0, physics_dt: float = 1 / 240, render: bool = True):
        import pybullet

        self._p = pybullet
        for name, hw in (("image_hw", image_hw), ("tactile_hw", tactile_hw)):
            if len(hw) != 2 or not all(isinstance(x, int) and x > 0 for x in hw):
                raise ValueError(f"{name} must be (H, W) positive integers, got {hw!r}")
        if control_hz <= 0 or physics_dt <= 0:
            raise ValueError(f"control_hz and physics_dt must be positive, got {control_hz}, {physics_dt}")
        self.image_hw, self.tactile_hw = tuple(image_hw), tuple(tactile_hw)
        self.control_hz, self.physics_dt = float(control_hz), float(physics_dt)
        self.substeps = max(1, int(round(1.0 / (self.control_hz * self.physics_dt))))
        self.render_enabled = render
        self.elastic_shear = False  # add the gel's elastic response to its load (`dtlib.tactile.elastic`; the MuJoCo
        # twin's attribute of the same name)
        self.elastic_normal = False  # the gel's normal response to its load in the indentation maps
        # (`dtlib.tactile.elastic.gel_elastic_indentation`, docs/TRAINING.md §34); both set by `get_backend`
        self.tactile_noise = real_sensor_noise()  # read by dtlib.sim.rollout.tactile_rgb (one per finger)
        self.spec: EpisodeSpec | None = None
        self._sim = pybullet.connect(pybullet.DIRECT)
        self._tac = pybullet.connect(pybullet.DIRECT)  # tactile world: table + task objects only
        self._dir = Path(tempfile.mkdtemp(prefix="dtlib_urdf_"))
        atexit.register(shutil.rmtree, self._dir, True)  # the generated URDF files live as long as the process
        self._files: dict[str, str] = {}
        H, W = self.image_hw
        self._tpv = tpv_camera(W, H)
        self._proj = projection_matrix(self._tpv.K, W, H)
        h, w = self.tactile_hw
        self._px = kin.GEL_FIELD[0] / h  # m per tactile pixel
        D = TACTILE_CAM_DIST
        K_tac = np.array([[D / self._px, 0, (w - 1) / 2], [0, D / self._px, (h - 1) / 2], [0, 0, 1]])
        self._tac_near, self._tac_far = D - TACTILE_CAM_BACK, D + 0.005
        self._tac_proj = projection_matrix(K_tac, w, h, self._tac_near, self._tac_far)
        xs = (np.arange(w) + 0.5 - w / 2) * self._px
        ys = (np.arange(h) + 0.5 - h / 2) * self._px
        gx, gy = np.meshgrid(xs, ys)
        self._grid = np.stack([gx, gy, np.zeros_like(gx), np.ones_like(gx)], -1)  # (h, w, 4) sensor frame

    # -------------------------------------------------------------------------------- building
    def _file(self, key: str, text: str) -> str:
        if key not in self._files:
            path = self._dir / f"{key}.urdf"
            path.write_text(text)
            self._files[key] = str(path)
        return self._files[key]

    def _load(self, client: int, key: str, text: str, T: np.ndarray, fixed: bool) -> int:
        p = self._p
        return p.loadURDF(self._file(key, text), basePosition=T[:3, 3].tolist(),
                          baseOrientation=mat_to_quat_xyzw(T[:3, :3]).tolist(),
                          useFixedBase=fixed, flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER,
                          physicsClientId=client)

    def _build(self, spec: EpisodeSpec) -> None:
        p, c = self._p, self._sim
        v = spec.variant
        for client in (self._sim, self._tac):
            p.resetSimulation(physicsClientId=client)
        p.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSolverIterations=SOLVER_ITERATIONS,
                                    deterministicOverlappingPairs=1, numSubSteps=0, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        table = urdf.box_urdf("table", (3.0, 3.0, 0.01), (0.62, 0.55, 0.45, 1.0), pos=(0, 0, -0.01))
        self.robot = self._load(c, "robot", urdf.robot_urdf(), np.eye(4), True)
        self.table = self._load(c, "table", table, np.eye(4), True)
        self.occluder = self._load(c, "occluder", urdf.box_urdf("occluder", (0.01, 0.05, 0.004),
                                                                 (0.15, 0.15, 0.15, 1.0), collide=False),
                                   occluder_pose(spec), True)
        self.joints = {p.getJointInfo(self.robot, j, physicsClientId=c)[1].decode(): j
                       for j in range(p.getNumJoints(self.robot, physicsClientId=c))}
        self.arm = [self.joints[f"q{i}"] for i in range(6)]
        self.fingers = [self.joints[f"finger_{s}"] for s in kin.SENSOR_SIDES]
        self.pads = [self.joints[f"pad_{s}"] for s in kin.SENSOR_SIDES]
        self.gels = [self.joints[f"gel_{s}"] for s in kin.SENSOR_SIDES]
        self.flange = self.joints["flange"]
        self.bodies, self.tac_bodies, self.com = {}, {}, {}
        for obj in (v.held, v.fixture):
            key = f"{v.task}_{v.name}_{obj.name}"
            text = urdf.object_urdf(obj)
            self.bodies[obj.name] = self._load(c, key, text, np.eye(4), not obj.free)
            self.tac_bodies[obj.name] = self._load(self._tac, key, text, np.eye(4), True)
            self.com[obj.name] = transform(None, obj.com)
            p.changeDynamics(self.bodies[obj.name], -1, lateralFriction=spec.object_friction, physicsClientId=c)
        self.tac_table = self._load(self._tac, "table", table, np.eye(4), True)
        for link in self.fingers + self.pads:
            p.changeDynamics(self.robot, link, lateralFriction=spec.pad_friction, frictionAnchor=1,
                             spinningFriction=PAD_SPINNING_FRICTION, physicsClientId=c)
        # a parallel gripper's fingers are geared together (both joint values equal, half the opening)
        gear = p.createConstraint(self.robot, self.fingers[0], self.robot, self.fingers[1], p.JOINT_GEAR, [0, 1, 0],
                                  [0, 0, 0], [0, 0, 0], physicsClientId=c)
        p.changeConstraint(gear, gearRatio=-1, erp=0.2, maxForce=200, physicsClientId=c)
        for j in range(p.getNumJoints(self.robot, physicsClientId=c)):  # no default velocity motors
            p.setJointMotorControl2(self.robot, j, p.VELOCITY_CONTROL, force=0, physicsClientId=c)

    # -------------------------------------------------------------------------------- SimBackend
    def reset(self, spec: EpisodeSpec) -> None:
        """Rebuild the scene for `spec`, place the held object in the closed gripper and let it settle."""
        from dtlib.sim.expert import solve_ik

        p, c = self._p, self._sim
        self.spec = spec
        self._build(spec)
        v = spec.variant
        self._place(v.fixture.name, fixture_transform(spec))
        T_start = transform(rot_z(spec.fixture_yaw + spec.start_yaw) @ TOOL_DOWN, spec.start_flange)
        q, ok, _ = solve_ik(self, T_start, kin.NOVA2_HOME)
        if not ok:
            raise RuntimeError(f"start pose of seed {spec.seed} is unreachable")
        half = v.grip_width / 2 - GEL_RECESS + 0.0002
        self.set_joints(q, 2 * half)
        self._place(v.held.name, kin.forward_kinematics(q) @ grasp_transform(v, spec.in_hand))
        self._q_cmd = np.array(q, dtype=float)
        self._drive(self._q_cmd, 0.0)
        for _ in range(int(round(SETTLE_TIME / self.physics_dt))):
            p.stepSimulation(physicsClientId=c)
        self._shear_ref: list[np.ndarray | None] = [None, None]
        self._init_shear = True

    def set_joints(self, q: np.ndarray, opening: float) -> None:
        """Teleport the arm to `q` and the fingers to `opening` (zero velocities)."""
        p, c = self._p, self._sim
        for j, qi in zip(self.arm, q, strict=True):
            p.resetJointState(self.robot, j, float(qi), 0.0, physicsClientId=c)
        for j in self.fingers:
            p.resetJointState(self.robot, j, float(opening) / 2, 0.0, physicsClientId=c)

    def _place(self, name: str, T_obj: np.ndarray) -> None:
        T = T_obj @ self.com[name]
        self._p.resetBasePositionAndOrientation(self.bodies[name], T[:3, 3].tolist(),
                                                mat_to_quat_xyzw(T[:3, :3]).tolist(), physicsClientId=self._sim)
        self._p.resetBaseVelocity(self.bodies[name], [0, 0, 0], [0, 0, 0], physicsClientId=self._sim)

    def _drive(self, q: np.ndarray, opening: float, qd: np.ndarray | None = None) -> None:
        p, c = self._p, self._sim
        qd = np.zeros(6) if qd is None else qd
        p.setJointMotorControlArray(self.robot, self.arm, p.POSITION_CONTROL, targetPositions=list(map(float, q)),
                                    targetVelocities=list(map(float, qd)), forces=[ARM_FORCE] * 6,
                                    positionGains=[ARM_GAIN] * 6, velocityGains=[ARM_VELOCITY_GAIN] * 6,
                                    physicsClientId=c)
        p.setJointMotorControlArray(self.robot, self.fingers, p.POSITION_CONTROL, targetPositions=[opening / 2] * 2,
                                    forces=[FINGER_FORCE] * 2, positionGains=[FINGER_GAIN] * 2, physicsClientId=c)

    def link_pose(self, link: int) -> np.ndarray:
        """``T_base_link`` of a robot link's URDF frame."""
        s = self._p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self._sim)
        return transform(quat_xyzw_to_mat(s[5]), s[4])

    def joint_pos(self) -> np.ndarray:
        states = self._p.getJointStates(self.robot, self.arm, physicsClientId=self._sim)
        return np.array([s[0] for s in states])

    def flange_pose(self) -> np.ndarray:
        return self.link_pose(self.flange)

    def sensor_poses(self) -> np.ndarray:
        """``T_base_sensor`` of both gel frames, (2, 4, 4)."""
        return np.stack([self.link_pose(g) for g in self.gels])

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and geometric Jacobian at `q` from the DH chain the URDF is built from."""
        frames = kin.link_poses(np.asarray(q, dtype=float))
        T_e = frames[5]
        J = np.zeros((6, 6))
        for i in range(6):
            T_prev = np.eye(4) if i == 0 else frames[i - 1]
            z, o = T_prev[:3, 2], T_prev[:3, 3]
            J[:3, i], J[3:, i] = np.cross(z, T_e[:3, 3] - o), z
        return T_e, J

    def gripper_opening(self) -> float:
        states = self._p.getJointStates(self.robot, self.fingers, physicsClientId=self._sim)
        return float(sum(s[0] for s in states))

    def object_pose(self, name: str) -> np.ndarray:
        if name not in self.bodies:
            raise ValueError(f"object must be one of {sorted(self.bodies)}, got {name!r}")
        pos, orn = self._p.getBasePositionAndOrientation(self.bodies[name], physicsClientId=self._sim)
        return transform(quat_xyzw_to_mat(orn), pos) @ inv(self.com[name])

    def pad_forces(self) -> np.ndarray:
        """Normal force (N) on each gel pad from anything it touches, (2,)."""
        p, c = self._p, self._sim
        out = []
        for link in self.pads:
            pts = p.getContactPoints(bodyA=self.robot, linkIndexA=link, physicsClientId=c)
            out.append(sum(pt[9] for pt in pts if pt[2] != self.robot))
        return np.array(out, dtype=float)

    def pad_loads(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per pad: the forces (n, 3) N, base frame, that the held object's contacts exert on it, and their points
        (n, 3) m (PyBullet's normal on B points towards A; the friction forces act on A along their directions)."""
        p, c = self._p, self._sim
        out = []
        for link in self.pads:
            pts = p.getContactPoints(bodyA=self.robot, bodyB=self.bodies[self.spec.variant.held.name],
                                     linkIndexA=link, physicsClientId=c)
            forces = [pt[9] * np.asarray(pt[7]) + pt[10] * np.asarray(pt[11]) + pt[12] * np.asarray(pt[13])
                      for pt in pts]
            out.append((np.reshape(forces, (-1, 3)), np.reshape([pt[5] for pt in pts], (-1, 3))))
        return out

    def _support_contacts(self) -> list[tuple[float, tuple[float, float, float]]]:
        """(normal force N, point on the fixture) of each contact between the held object and the fixture."""
        v = self.spec.variant
        pts = self._p.getContactPoints(bodyA=self.bodies[v.held.name], bodyB=self.bodies[v.fixture.name],
                                       physicsClientId=self._sim)
        return [(float(pt[9]), pt[6]) for pt in pts]

    def support_force(self) -> float:
        return float(sum(f for f, _ in self._support_contacts()))

    def support_centre(self) -> np.ndarray | None:
        return pressure_centre(self._support_contacts())

    def step(self, q_target: np.ndarray, opening_target: float, step_index: int) -> None:
        p, c = self._p, self._sim
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (6,) or not np.isfinite(q_target).all():
            raise ValueError(f"q_target must be 6 finite joint angles, got {q_target}")
        opening = float(np.clip(opening_target, 0.0, kin.GRIPPER_MAX_OPENING))
        pushes = [push for push in self.spec.pushes if push.start <= step_index < push.start + push.steps]
        q0 = self._q_cmd
        qd = (q_target - q0) * self.control_hz
        for k in range(1, self.substeps + 1):
            self._drive(q0 + (q_target - q0) * (k / self.substeps), opening, qd)
            for push in pushes:  # external forces last one step in Bullet: re-apply each substep
                body = self.bodies[push.body]
                com = p.getBasePositionAndOrientation(body, physicsClientId=c)[0]
                p.applyExternalForce(body, -1, list(push.force), com, p.WORLD_FRAME, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
        self._q_cmd = q_target.copy()

    # -------------------------------------------------------------------------------- observations
    def _image(self, client: int, w: int, h: int, view: list[float], proj: list[float]):
        p = self._p
        _, _, rgb, depth, _ = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                                               flags=p.ER_NO_SEGMENTATION_MASK, lightDirection=[0.3, -0.2, 1.0],
                                               physicsClientId=client)
        return np.asarray(rgb, dtype=np.uint8).reshape(h, w, 4)[..., :3], np.asarray(depth).reshape(h, w)

    def render_camera(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and metric z-depth (H, W) m of `camera` in the physics world."""
        rgb, buf = self._image(self._sim, camera.width, camera.height, view_matrix(camera.T_base_cam),
                               projection_matrix(camera.K, camera.width, camera.height))
        return rgb, linear_depth(buf, ZNEAR, ZFAR)

    def render_rgb(self) -> tuple[np.ndarray, np.ndarray]:
        """TPV and wrist RGB, each (H, W, 3) uint8 (the occluder is hidden from the wrist view)."""
        p, c = self._p, self._sim
        H, W = self.image_hw
        tpv, _ = self._image(c, W, H, view_matrix(self._tpv.T_base_cam), self._proj)
        occ = p.getBasePositionAndOrientation(self.occluder, physicsClientId=c)
        p.resetBasePositionAndOrientation(self.occluder, [0, 0, -5], occ[1], physicsClientId=c)
        wrist_cam = wrist_camera(self.flange_pose(), W, H)
        wrist, _ = self._image(c, W, H, view_matrix(wrist_cam.T_base_cam), self._proj)
        p.resetBasePositionAndOrientation(self.occluder, occ[0], occ[1], physicsClientId=c)
        return tpv, wrist

    def render_indentation(self) -> np.ndarray:
        """Indentation maps of both pads, (2, h, w) float32, mm (see module docstring)."""
        p = self._p
        for name, body in self.tac_bodies.items():
            pos, orn = p.getBasePositionAndOrientation(self.bodies[name], physicsClientId=self._sim)
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self._tac)
        h, w = self.tactile_hw
        maps = []
        for T_s in self.sensor_poses():
            T_cam = T_s.copy()  # OpenCV axes = sensor axes: x along the finger, y across, z out of the gel
            T_cam[:3, 3] = T_s[:3, 3] - T_s[:3, 2] * TACTILE_CAM_DIST
            _, buf = self._image(self._tac, w, h, view_matrix(T_cam), self._tac_proj)
            dist = linear_depth(buf, self._tac_near, self._tac_far)
            maps.append(np.clip(TACTILE_CAM_DIST - dist, 0.0, kin.GEL_THICKNESS) * 1000.0)
        ind = np.stack(maps).astype(np.float32)
        if self.elastic_normal:
            ind = gel_elastic_indentation(ind, self.pad_loads(), self.sensor_poses(), self._grid)
        return ind

    def shear_field(self, indentation: np.ndarray) -> np.ndarray:
        """Shear of both gels, (2, h, w, 2) float32, mm: the MuJoCo twin's stick model (dtlib.sim.mujoco_twin)."""
        held = self.object_pose(self.spec.variant.held.name)
        sensors = self.sensor_poses()
        out = np.zeros(indentation.shape + (2,), dtype=np.float32)
        for k in range(2):
            contact = indentation[k] > 0
            T_s_o = inv(sensors[k]) @ held
            if not contact.any():
                self._shear_ref[k] = None
                continue
            if self._shear_ref[k] is None or self._init_shear:
                self._shear_ref[k] = T_s_o
            M = self._shear_ref[k] @ inv(T_s_o)
            p0 = self._grid @ M.T
            disp = (self._grid[..., :2] - p0[..., :2]) * 1000.0
            out[k][contact] = disp[contact]
        if self.elastic_shear:
            out += gel_elastic_shear(indentation, self.pad_loads(), sensors, self._grid)
        self._init_shear = False
        return out

    def observe(self) -> dict[str, np.ndarray]:
        return observe_twin(self)

    def close(self) -> None:
        """Disconnect both PyBullet worlds and remove the generated URDF files."""
        for client in (self._sim, self._tac):
            try:
                self._p.disconnect(physicsClientId=client)
            except Exception:  # noqa: BLE001 — already disconnected
                pass
        shutil.rmtree(self._dir, ignore_errors=True)

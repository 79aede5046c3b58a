"""The MuJoCo digital twin: `MujocoBackend` implements `dtlib.sim.tasks.SimBackend` (§4.1, App. A).

One compiled model per task variant (built by `dtlib.sim.mjcf.build_mjcf` from the engine-agnostic
`dtlib.sim.tasks` objects) with its renderers, cached for the life of the backend.

Stepping: the paper's reference is physics 1/60 s with 2 substeps at 30 Hz control. Tight-tolerance
contact (0.4–0.8 mm clearances, a friction grasp) needs a finer MuJoCo timestep: the default
`MjcfOptions.timestep` is 1/240 s, i.e. 8 MuJoCo steps per 30 Hz control step (recorded in every
episode's ``physics_dt`` attribute). The arm's joint targets are interpolated linearly over the
substeps of a control step; pushes (`dtlib.sim.tasks.Push`) are applied as constant external forces.

Observations (`observe`): TPV and wrist RGB (``mujoco.Renderer``, EGL, cheap visual quality),
per-finger indentation maps from an orthographic depth render looking out of each pad (only scene
and object geom groups visible, so the pad and fingers never occlude), the shear field, and the
normal force on each pad.

Indentation (mm, ≥ 0): ``clip(TACTILE_CAM_BACK − depth, 0, GEL_THICKNESS)`` — the object's depth
below the undeformed gel surface. Pixel (i, j) of a ``h × w`` map is the sensor-frame point
``x = (j + ½ − w/2)·s``, ``y = (i + ½ − h/2)·s`` with ``s = GEL_FIELD[0] / h`` (x along the finger
towards the tip, y across it).

Shear (mm, sensor x, y): the gel sticks to the object where they touch, so the gel surface at a
contact pixel has moved with the object's material point since contact began:
``shear(p) = p − T_s_o(t₀) · T_s_o(t)⁻¹ · p`` (tangential part), zero outside the contact.
The reference ``t₀`` is the start of the episode (after the grasp settled) or the first step of a
new contact. Values are rounded to 1 µm (far below the gel's resolution), which makes them compress;
they are evaluated over the contact's bounding box only (the same values as over the whole grid).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from dtlib.core import egl
from dtlib.core import kinematics as kin
from dtlib.core.se3 import mat_to_quat, pose7, rot_z, transform
from dtlib.sim import mjcf
from dtlib.sim.tasks import (
    TOOL_DOWN,
    EpisodeSpec,
    TaskVariant,
    fixture_transform,
    grasp_transform,
    observe_twin,
    occluder_pose,
    pressure_centre,
)
from dtlib.tactile.elastic import gel_elastic_indentation, gel_elastic_shear

egl.preload()  # before any GL context: see dtlib.core.egl

SETTLE_TIME = 0.25  # s of physics after placing the grasped object, before the first observation


class FrameRenderer:
    """Offscreen renders of one model: both RGB views side by side, both pad depth views side by side.

    One GL context, one scene; each pair of views is drawn into two viewports of the framebuffer and
    read back with a single ``mjr_readPixels`` (cheaper than two `mujoco.Renderer` calls).
    """

    def __init__(self, model, rgb_hw: tuple[int, int], tac_hw: tuple[int, int], cams: tuple[int, int, int, int],
                 opts: tuple) -> None:
        import mujoco
        from mujoco.rendering.classic import gl_context

        self._mj, self.model = mujoco, model
        (self.H, self.W), (self.h, self.w) = rgb_hw, tac_hw
        width, height = 2 * max(self.W, self.w), max(self.H, self.h)
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"the model's offscreen buffer must be at least {width} × {height}")
        self.gl = gl_context.GLContext(width, height)
        self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cams, self.opts = cams, opts
        self._rgb = np.empty((self.H, 2 * self.W, 3), dtype=np.uint8)
        self._depth = np.empty((self.h, 2 * self.w), dtype=np.float32)
        extent = model.stat.extent
        self.znear, self.zfar = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def _draw(self, data, cam: int, opt, x0: int, w: int, h: int) -> None:
        mj = self._mj
        self.cam.fixedcamid = cam
        mj.mjv_updateScene(self.model, data, opt, None, self.cam, mj.mjtCatBit.mjCAT_ALL.value, self.scene)
        mj.mjr_render(mj.MjrRect(x0, 0, w, h), self.scene, self.con)

    def rgb(self, data) -> tuple[np.ndarray, np.ndarray]:
        """TPV and wrist images, (H, W, 3) uint8 each, top row first."""
        self.gl.make_current()
        self._draw(data, self.cams[0], self.opts[0], 0, self.W, self.H)
        self._draw(data, self.cams[1], self.opts[1], self.W, self.W, self.H)
        self._mj.mjr_readPixels(self._rgb, None, self._mj.MjrRect(0, 0, 2 * self.W, self.H), self.con)
        img = self._rgb[::-1]
        return img[:, : self.W].copy(), img[:, self.W:].copy()

    def depth(self, data) -> np.ndarray:
        """Distance along each pad camera's axis, (2, h, w) float32 metres (orthographic: linear)."""
        self.gl.make_current()
        self._draw(data, self.cams[2], self.opts[2], 0, self.w, self.h)
        self._draw(data, self.cams[3], self.opts[2], self.w, self.w, self.h)
        self._mj.mjr_readPixels(None, self._depth, self._mj.MjrRect(0, 0, 2 * self.w, self.h), self.con)
        d = self._depth[::-1]
        metres = np.float32(self.zfar) - d * np.float32(self.zfar - self.znear)
        return np.stack([metres[:, : self.w], metres[:, self.w:]])

    def close(self) -> None:
        self.gl.make_current()
        self.con.free()
        self.gl.free()


class MujocoBackend:
    """MuJoCo twin of the four tasks (see module docstring)."""

    engine = "mujoco"

    def __init__(self, image_hw: tuple[int, int] = (72, 128), tactile_hw: tuple[int, int] = (120, 160),
                 control_hz: float = 30.0, options: mjcf.MjcfOptions | None = None, render: bool = True):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mj = mujoco
        self.image_hw = tuple(image_hw)
        self.tactile_hw = tuple(tactile_hw)
        self.options = options or mjcf.MjcfOptions()
        self.physics_dt = float(self.options.timestep)
        if control_hz <= 0:
            raise ValueError(f"control_hz must be positive, got {control_hz}")
        self.control_hz = float(control_hz)
        self.substeps = max(1, int(round(1.0 / (self.control_hz * self.physics_dt))))
        self.render_enabled = render
        self.elastic_shear = False  # add the gel's elastic response to its load (`dtlib.tactile.elastic`,
        # docs/TRAINING.md §32); `get_backend` sets it from `SimConfig.gel_elastic_shear`
        self.elastic_normal = False  # the gel's normal response to its load in the indentation maps
        # (`dtlib.tactile.elastic.gel_elastic_indentation`, §34); set from `SimConfig.gel_elastic_normal`
        self._cache: dict[tuple[str, str], dict] = {}
        self.spec: EpisodeSpec | None = None
        h, w = self.tactile_hw
        s = kin.GEL_FIELD[0] / h
        xs = (np.arange(w) + 0.5 - w / 2) * s
        ys = (np.arange(h) + 0.5 - h / 2) * s
        gx, gy = np.meshgrid(xs, ys)
        self._grid = np.stack([gx, gy, np.zeros_like(gx), np.ones_like(gx)], -1)  # (h, w, 4) sensor frame

    # -------------------------------------------------------------------------------- building
    def model_for(self, variant: TaskVariant) -> dict:
        """The compiled model, data and renderers of `variant` (built once)."""
        key = (variant.task, variant.name)
        if key in self._cache:
            return self._cache[key]
        mj = self._mj
        xml = mjcf.build_mjcf((variant.held, variant.fixture), self.image_hw, self.tactile_hw, self.options)
        model = mj.MjModel.from_xml_string(xml)
        entry = {"model": model, "data": mj.MjData(model), "scratch": mj.MjData(model), "variant": variant}
        name = lambda kind, n: mj.mj_name2id(model, kind, n)  # noqa: E731
        entry["flange_site"] = name(mj.mjtObj.mjOBJ_SITE, "flange")
        entry["gel_sites"] = [name(mj.mjtObj.mjOBJ_SITE, f"gel_{s}") for s in kin.SENSOR_SIDES]
        entry["pad_geoms"] = [name(mj.mjtObj.mjOBJ_GEOM, f"pad_{s}") for s in kin.SENSOR_SIDES]
        entry["finger_geoms"] = [name(mj.mjtObj.mjOBJ_GEOM, f"finger_{s}") for s in kin.SENSOR_SIDES]
        entry["finger_qpos"] = [model.jnt_qposadr[name(mj.mjtObj.mjOBJ_JOINT, f"finger_{s}")] for s in kin.SENSOR_SIDES]
        bodies = {}
        for obj in (variant.held, variant.fixture):
            bid = name(mj.mjtObj.mjOBJ_BODY, obj.name)
            geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]
            entry_obj = {"body": bid, "geoms": geoms, "free": obj.free}
            if obj.free:
                jid = model.body_jntadr[bid]
                entry_obj["qpos"], entry_obj["dof"] = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
            else:
                entry_obj["mocap"] = model.body_mocapid[bid]
            bodies[obj.name] = entry_obj
        entry["bodies"] = bodies
        entry["occluder"] = model.body_mocapid[name(mj.mjtObj.mjOBJ_BODY, "occluder")]
        opt_tpv, opt_wrist, opt_tac = mj.MjvOption(), mj.MjvOption(), mj.MjvOption()
        for opt, groups in ((opt_tpv, (0, 1, 2, 5)), (opt_wrist, (0, 1, 2)), (opt_tac, (0, 2))):
            opt.geomgroup[:] = [1 if g in groups else 0 for g in range(6)]
            opt.sitegroup[:] = 0
        cams = tuple(name(mj.mjtObj.mjOBJ_CAMERA, c) for c in ("tpv", "wrist", "tac_left", "tac_right"))
        entry["renderer"] = FrameRenderer(model, self.image_hw, self.tactile_hw, cams, (opt_tpv, opt_wrist, opt_tac))
        self._cache[key] = entry
        return entry

    # -------------------------------------------------------------------------------- SimBackend
    def reset(self, spec: EpisodeSpec) -> None:
        """Pose the scene for `spec`, place the held object in the closed gripper and let it settle."""
        from dtlib.sim.expert import solve_ik

        mj = self._mj
        e = self.model_for(spec.variant)
        self.spec, self._e = spec, e
        m, d = e["model"], e["data"]
        mj.mj_resetData(m, d)
        v = spec.variant
        for obj in (v.held, v.fixture):
            m.geom_friction[e["bodies"][obj.name]["geoms"], 0] = spec.object_friction
        m.geom_friction[e["pad_geoms"], 0] = spec.pad_friction
        m.geom_friction[e["finger_geoms"], 0] = spec.pad_friction
        T_fix = fixture_transform(spec)
        self._place(v.fixture.name, T_fix)
        d.mocap_pos[e["occluder"]] = occluder_pose(spec)[:3, 3]
        yaw = spec.fixture_yaw + spec.start_yaw
        T_start = transform(rot_z(yaw) @ TOOL_DOWN, spec.start_flange)
        q, ok, _ = solve_ik(self, T_start, kin.NOVA2_HOME)
        if not ok:
            raise RuntimeError(f"start pose of seed {spec.seed} is unreachable")
        d.qpos[:6] = q
        d.ctrl[:6] = q
        half = v.grip_width / 2 - mjcf.GEL_RECESS + 0.0002
        for adr in e["finger_qpos"]:
            d.qpos[adr] = half
        d.ctrl[6:8] = 0.0
        self._place(v.held.name, kin.forward_kinematics(q) @ grasp_transform(v, spec.in_hand))
        mj.mj_forward(m, d)
        for _ in range(int(round(SETTLE_TIME / self.physics_dt))):
            mj.mj_step(m, d)
        mj.mj_forward(m, d)
        self._q_cmd = d.qpos[:6].copy()
        self._shear_ref: list[np.ndarray | None] = [None, None]
        self._contact_prev = [False, False]
        self._init_shear = True

    def _place(self, name: str, T: np.ndarray) -> None:
        e, d = self._e, self._e["data"]
        b = e["bodies"][name]
        if b["free"]:
            d.qpos[b["qpos"]:b["qpos"] + 7] = pose7(T, dtype=float)
            d.qvel[b["dof"]:b["dof"] + 6] = 0.0
        else:
            d.mocap_pos[b["mocap"]] = T[:3, 3]
            d.mocap_quat[b["mocap"]] = mat_to_quat(T[:3, :3])

    def joint_pos(self) -> np.ndarray:
        return self._e["data"].qpos[:6].copy()

    def _site_pose(self, d, sid: int) -> np.ndarray:
        return transform(d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid])

    def flange_pose(self) -> np.ndarray:
        return self._site_pose(self._e["data"], self._e["flange_site"])

    def sensor_poses(self) -> np.ndarray:
        """``T_base_sensor`` of both gel sites, (2, 4, 4)."""
        d = self._e["data"]
        return np.stack([self._site_pose(d, s) for s in self._e["gel_sites"]])

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mj, e = self._mj, self._e if self.spec is not None else None
        if e is None:
            raise RuntimeError("reset the backend before asking for a Jacobian")
        m, s = e["model"], e["scratch"]
        s.qpos[:6] = q
        mj.mj_kinematics(m, s)
        mj.mj_comPos(m, s)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mj.mj_jacSite(m, s, jacp, jacr, e["flange_site"])
        return self._site_pose(s, e["flange_site"]), np.vstack([jacp[:, :6], jacr[:, :6]])

    def gripper_opening(self) -> float:
        d = self._e["data"]
        return float(sum(d.qpos[a] for a in self._e["finger_qpos"]))

    def object_pose(self, name: str) -> np.ndarray:
        e, d = self._e, self._e["data"]
        if name not in e["bodies"]:
            raise ValueError(f"object must be one of {sorted(e['bodies'])}, got {name!r}")
        bid = e["bodies"][name]["body"]
        return transform(d.xmat[bid].reshape(3, 3), d.xpos[bid])

    def _contacts(self, geoms_a: set[int], geoms_b: set[int]):
        """Yield ``(contact, a_is_geom1, f6)`` of each contact between a geom of `geoms_a` and one of `geoms_b`:
        f6 is `mj_contactForce`'s force and torque in the contact frame, the force on geom2 from geom1."""
        mj, e = self._mj, self._e
        m, d = e["model"], e["data"]
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 in geoms_a and c.geom2 in geoms_b) or (c.geom2 in geoms_a and c.geom1 in geoms_b):
                f6 = np.zeros(6)
                mj.mj_contactForce(m, d, i, f6)
                yield c, c.geom1 in geoms_a, f6

    def contacts_between(self, geoms_a: set[int], geoms_b: set[int]) -> list[tuple[float, np.ndarray]]:
        """(normal force N, position in the base frame m) of each contact between a geom of `geoms_a` and one of
        `geoms_b`."""
        return [(abs(float(f6[0])), np.array(c.pos)) for c, _, f6 in self._contacts(geoms_a, geoms_b)]

    def _contact_normal_sum(self, geoms_a: set[int], geoms_b: set[int]) -> float:
        return sum(f for f, _ in self.contacts_between(geoms_a, geoms_b))

    def pad_forces(self) -> np.ndarray:
        """Normal force (N) on each gel pad from anything it touches, (2,)."""
        e = self._e
        others = set(range(e["model"].ngeom))
        return np.array([self._contact_normal_sum({g}, others - {g}) for g in e["pad_geoms"]])

    def _support_contacts(self) -> list[tuple[float, np.ndarray]]:
        """The contacts between the held object and the fixture (`contacts_between`)."""
        e, v = self._e, self.spec.variant
        held, fixture = e["bodies"][v.held.name]["geoms"], e["bodies"][v.fixture.name]["geoms"]
        return self.contacts_between(set(held), set(fixture))

    def support_force(self) -> float:
        return sum(f for f, _ in self._support_contacts())

    def support_centre(self) -> np.ndarray | None:
        return pressure_centre(self._support_contacts())

    def step(self, q_target: np.ndarray, opening_target: float, step_index: int) -> None:
        mj, e = self._mj, self._e
        m, d = e["model"], e["data"]
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (6,) or not np.isfinite(q_target).all():
            raise ValueError(f"q_target must be 6 finite joint angles, got {q_target}")
        opening = float(np.clip(opening_target, 0.0, kin.GRIPPER_MAX_OPENING))
        d.xfrc_applied[:] = 0.0
        for push in self.spec.pushes:
            if push.start <= step_index < push.start + push.steps:
                d.xfrc_applied[e["bodies"][push.body]["body"], :3] = push.force
        d.ctrl[6:8] = opening / 2
        q0 = self._q_cmd
        for k in range(1, self.substeps + 1):
            d.ctrl[:6] = q0 + (q_target - q0) * (k / self.substeps)
            mj.mj_step(m, d)
        self._q_cmd = q_target.copy()
        d.xfrc_applied[:] = 0.0
        mj.mj_forward(m, d)  # derived quantities (poses, cameras, contacts) of the state after the step

    # -------------------------------------------------------------------------------- observations
    def render_rgb(self) -> tuple[np.ndarray, np.ndarray]:
        """TPV and wrist RGB, each (H, W, 3) uint8."""
        return self._e["renderer"].rgb(self._e["data"])

    def render_indentation(self) -> np.ndarray:
        """Indentation maps of both pads, (2, h, w) float32, mm."""
        depth = self._e["renderer"].depth(self._e["data"])
        ind = np.minimum(np.maximum(np.float32(mjcf.TACTILE_CAM_BACK) - depth, 0.0), np.float32(kin.GEL_THICKNESS))
        ind = remove_spikes(ind * np.float32(1000.0))
        if self.elastic_normal:
            ind = gel_elastic_indentation(ind, self.pad_loads(), self.sensor_poses(), self._grid)
        return ind

    def pad_loads(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per pad: the forces (n, 3) N, base frame, that the held object's contacts exert on it, and their points
        (n, 3) m (`_contacts`)."""
        held = set(self._e["bodies"][self.spec.variant.held.name]["geoms"])
        out = []
        for g in self._e["pad_geoms"]:
            found = [((-1.0 if pad_first else 1.0) * (c.frame.reshape(3, 3).T @ f6[:3]), np.array(c.pos))
                     for c, pad_first, f6 in self._contacts({g}, held)]
            out.append((np.reshape([f for f, _ in found], (-1, 3)), np.reshape([p for _, p in found], (-1, 3))))
        return out

    def shear_field(self, indentation: np.ndarray) -> np.ndarray:
        """Shear of both gels, (2, h, w, 2) float32, mm (see module docstring).

        On the gel plane (z = 0) the displacement ``p − M p`` with ``M = T_s_o(t₀) · T_s_o(t)⁻¹`` is an
        affine function of the pixel's (x, y), evaluated on the grid directly.
        """
        held = self.object_pose(self.spec.variant.held.name)
        sensors = self.sensor_poses()
        out = np.zeros(indentation.shape + (2,), dtype=np.float32)
        for k in range(2):
            contact = indentation[k] > 0
            x0, y0, bw, bh = cv2.boundingRect(contact.view(np.uint8))  # the field is zero outside the contact
            if bw == 0:
                self._shear_ref[k] = None
                continue
            T_s_o = np.linalg.inv(sensors[k]) @ held
            if self._shear_ref[k] is None or self._init_shear:
                self._shear_ref[k] = T_s_o
            M = self._shear_ref[k] @ np.linalg.inv(T_s_o)
            A = (np.eye(2) - M[:2, :2]) * 1000.0
            b = -M[:2, 3] * 1000.0
            rows, cols = slice(y0, y0 + bh), slice(x0, x0 + bw)
            gx, gy, inside = self._grid[rows, cols, 0], self._grid[rows, cols, 1], contact[rows, cols]
            for c in range(2):
                field = A[c, 0] * gx + A[c, 1] * gy + b[c]
                out[k, rows, cols, c] = np.where(inside, np.round(field, 3), 0.0)
        if self.elastic_shear:
            out += gel_elastic_shear(indentation, self.pad_loads(), sensors, self._grid)
        self._init_shear = False
        return out

    def observe(self) -> dict[str, np.ndarray]:
        return observe_twin(self)

    def close(self) -> None:
        """Free the renderers (GL contexts)."""
        for e in self._cache.values():
            e["renderer"].close()
        self._cache.clear()


SPIKE_MM = 0.3  # a pixel deeper than all 8 neighbours by more than this is a rasterization spike
_RING = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.uint8)  # the 8 neighbours, not the pixel itself


def remove_spikes(maps: np.ndarray, threshold: float = SPIKE_MM) -> np.ndarray:
    """Clamp single-pixel spikes of indentation maps ``(..., h, w)`` to their deepest neighbour.

    At the silhouette of a contact the depth render occasionally puts one pixel at the full gel
    depth (overlapping box corners, edge-on faces). Real imprints are smooth at 0.15 mm pixels, so a
    pixel deeper than all of its 8 neighbours by more than `threshold` mm is clamped to their maximum.
    """
    maps = np.asarray(maps)
    h, w = maps.shape[-2:]
    if maps.dtype == np.float32 and maps.size:  # the 8-neighbour maximum as a morphological dilation (exact)
        flat = np.ascontiguousarray(maps).reshape(-1, h, w)
        neigh = np.stack([cv2.dilate(m, _RING, borderType=cv2.BORDER_REPLICATE) for m in flat]).reshape(maps.shape)
    else:
        p = np.pad(maps, [(0, 0)] * (maps.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
        neigh = np.max(np.stack([p[..., 1 + di:1 + di + h, 1 + dj:1 + dj + w]
                                 for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]), axis=0)
    return np.where(maps > neigh + threshold, neigh, maps).astype(maps.dtype, copy=False)


def twin_vs_dh(n: int = 200, seed: int = 0) -> dict[str, float]:
    """Worst disagreement of MuJoCo's flange and gel-site poses with `dtlib.core.kinematics` over `n` random
    joint vectors and openings (m for positions, rotation-matrix entries for orientations)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf())
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    fingers = [model.joint(f"finger_{s}").qposadr[0] for s in kin.SENSOR_SIDES]
    sites = [model.site(n).id for n in ("flange", "gel_left", "gel_right")]
    worst_p = worst_r = 0.0
    for _ in range(n):
        q, opening = rng.uniform(-np.pi, np.pi, 6), rng.uniform(0, kin.GRIPPER_MAX_OPENING)
        data.qpos[:6] = q
        data.qpos[fingers] = opening / 2
        mujoco.mj_kinematics(model, data)
        refs = [kin.forward_kinematics(q)] + [kin.sensor_pose(q, s, opening) for s in kin.SENSOR_SIDES]
        for sid, ref in zip(sites, refs, strict=True):
            worst_p = max(worst_p, float(np.abs(data.site_xpos[sid] - ref[:3, 3]).max()))
            worst_r = max(worst_r, float(np.abs(data.site_xmat[sid].reshape(3, 3) - ref[:3, :3]).max()))
    return {"max_position_error_m": worst_p, "max_rotation_error": worst_r}

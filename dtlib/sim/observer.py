"""The per-step observer: a twin's state at control step t → exactly what a policy sees (§3, App. A.2–A.4).

Data generation (`dtlib.sim.rollout`) and closed-loop evaluation (`dtlib.eval.closed_loop`) both call
`Observer.observe()` once per control step, so a policy is deployed on the same pixels it was trained on:

| key | shape | meaning |
|---|---|---|
| `obs/tpv_rgb`, `obs/wrist_rgb` | (H, W, 3) uint8 | third-person and wrist renders |
| `obs/tactile_rgb` | (2, h, w, 3) uint8 | GelSight-style images of the (left, right) gels, rendered now |
| `obs/tactile_depth` | (2, h, w) float32 | indentation maps, mm (what the optics render from) |
| `obs/tactile_shear` | (2, h, w, 2) float32 | shear fields, mm |
| `obs/box_wrist`, `obs/box_tpv` | (2, 5) float32 | sensor boxes ``u0 v0 u1 v1 visibility`` in each image (App. C.2) |
| `obs/joint_pos` | (6,) float32 | arm joint angles, rad |
| `obs/ee_pose` | (7,) float32 | flange pose: xyz (m) + quaternion (w, x, y, z) |
| `obs/gripper` | () float32 | opening between the gels, m |
| `obs/sensor_pose` | (2, 4, 4) float32 | measured gel poses in the base frame |
| `instruction` | str | the episode's language instruction |

Keys are the HDF5 paths of the episode files (`dtlib.data.episode.SCHEMA`). With rendering off only the
proprioception, sensor poses and the instruction are returned; with ``Observer(..., tactile=False)`` everything
but `obs/tactile_rgb` (the dataset generator renders a whole episode's images at its end with `tactile_rgb`,
which gives the same bytes, and only for the episodes it keeps).

Tactile images are rendered at each step by `dtlib.tactile.TactileRenderer` over our gel field, with
markers. The PyBullet "real" twin carries worn, noisy sensors (`backend.tactile_noise`, one `SensorNoise`
per finger): their illumination drift continues from step to step and their read noise comes from one
generator per finger seeded by ``(episode seed, finger)``, so an episode rendered step by step has the same
bytes as the same maps rendered as one sequence (`tactile_rgb`; stored maps are float16, so they
re-render to the same images only up to that rounding).

`EpisodeContext` is the privileged handle of one episode (its spec and the twin). Only the privileged
expert (`dtlib.policies.expert`) reads it; learned policies see the observation alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dtlib.core.camera import WRIST_T_EE_CAM, Box, sensor_boxes, tpv_camera
from dtlib.core.config import Preset
from dtlib.core.kinematics import GEL_FIELD, sensor_surface_points
from dtlib.core.se3 import pose7
from dtlib.sim.tasks import EpisodeSpec
from dtlib.tactile import TactileRenderer

BOX_MARGIN_640 = 8.0  # px of box margin at 640 px image width (App. C.2: 5–15 px), scaled with the width
_RENDERERS: dict[tuple[int, int], TactileRenderer] = {}


def tactile_renderer(hw: tuple[int, int]) -> TactileRenderer:
    """The process-wide renderer of `hw` tactile images over our gel field (18 × 24 mm), built once."""
    hw = (int(hw[0]), int(hw[1]))
    if hw not in _RENDERERS:
        _RENDERERS[hw] = TactileRenderer(hw, field_mm=tuple(1000.0 * x for x in GEL_FIELD))
    return _RENDERERS[hw]


def tactile_rgb(depth_mm: np.ndarray, shear_mm: np.ndarray, noise: tuple | None = None,
                seed: int = 0) -> np.ndarray:
    """Tactile RGB (T, K, h, w, 3) of a whole sequence of (T, K, h, w) maps (K fingers, 2 on the robot), as the
    observer renders it step by step: markers on; `noise` (one `SensorNoise` per finger, the "real" twin) with
    one generator per finger seeded by ``(seed, finger)`` and the drift continuing through the sequence."""
    depth_mm, shear_mm = np.asarray(depth_mm), np.asarray(shear_mm)
    if depth_mm.ndim != 4 or shear_mm.shape != depth_mm.shape + (2,):
        raise ValueError(f"depth_mm must be (T, K, h, w) and shear_mm (T, K, h, w, 2), got {depth_mm.shape} "
                         f"and {shear_mm.shape}")
    if noise is not None and len(noise) != depth_mm.shape[1]:
        raise ValueError(f"noise must hold one SensorNoise per finger ({depth_mm.shape[1]}), got {len(noise)}")
    renderer = tactile_renderer(depth_mm.shape[-2:])
    out = np.empty(depth_mm.shape + (3,), dtype=np.uint8)
    for k in range(depth_mm.shape[1]):
        rng = None if noise is None else np.random.default_rng([int(seed), k])
        out[:, k], _ = renderer.render_frames(depth_mm[:, k], shear_mm[:, k], markers=True,
                                              noise=None if noise is None else noise[k], rng=rng)
    return out


@dataclass
class EpisodeContext:
    """The privileged side of one episode: what only the expert may read."""

    spec: EpisodeSpec  # the sampled episode (variant, in-hand grasp, fixture pose, pushes)
    backend: Any  # the twin (`dtlib.sim.tasks.SimBackend`), for the expert's true poses
    preset: Preset  # sizes and control rate
    seed: int  # the episode seed


def _box_array(box: Box | None) -> np.ndarray:
    """``u0 v0 u1 v1 visibility`` of one gel in one image (zeros when it is out of view)."""
    return np.zeros(5, dtype=np.float32) if box is None else box.as_array()


class Observer:
    """Turns a twin's state into the policy's observation, one control step at a time (module docstring)."""

    def __init__(self, backend: Any, preset: Preset, tactile: bool = True):
        """`tactile=False`: leave `obs/tactile_rgb` out of `observe()` (rendered later, `tactile_rgb`)."""
        self.backend = backend
        self.preset = preset
        self.tactile = bool(tactile)
        H, W = preset.sim.image_hw
        self.tpv = tpv_camera(W, H)
        self.points = sensor_surface_points()
        self.renderer = tactile_renderer(preset.sim.tactile_hw)
        self.noise = getattr(backend, "tactile_noise", None)
        self.instruction = ""
        self._rngs: list[np.random.Generator | None] = [None, None]
        self._drift: list[np.ndarray | None] = [None, None]

    def reset(self, spec: EpisodeSpec, seed: int) -> None:
        """Start an episode: a fresh drift state and read-noise generator per finger, the instruction."""
        self.instruction = spec.variant.instruction
        self._rngs = [None, None] if self.noise is None else [np.random.default_rng([int(seed), k]) for k in range(2)]
        self._drift = [None, None]

    def render_tactile(self, depth: np.ndarray, shear: np.ndarray) -> np.ndarray:
        """(2, h, w, 3) tactile images of this step's maps, continuing each finger's drift and noise."""
        out = np.empty(depth.shape + (3,), dtype=np.uint8)
        for k in range(2):
            noise = None if self.noise is None else self.noise[k]
            out[k], self._drift[k] = self.renderer.render_frames(depth[k], shear[k], markers=True, noise=noise,
                                                                 rng=self._rngs[k], drift=self._drift[k])
        return out

    def observe(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(observation, raw): the policy's observation now (module docstring) and the twin's raw
        `observe()` dict (adds ``contact_force``, privileged)."""
        backend = self.backend
        raw = backend.observe()
        T_flange = backend.flange_pose()
        sensors = backend.sensor_poses()
        obs: dict[str, Any] = {
            "obs/joint_pos": backend.joint_pos().astype(np.float32),
            "obs/ee_pose": pose7(T_flange),
            "obs/gripper": np.float32(max(backend.gripper_opening(), 0.0)),
            "obs/sensor_pose": sensors.astype(np.float32),
            "instruction": self.instruction,
        }
        if "tpv_rgb" in raw:
            obs["obs/tpv_rgb"], obs["obs/wrist_rgb"] = raw["tpv_rgb"], raw["wrist_rgb"]
            obs["obs/tactile_depth"] = raw["tactile_depth"].astype(np.float32)
            obs["obs/tactile_shear"] = raw["tactile_shear"].astype(np.float32)
            if self.tactile:
                obs["obs/tactile_rgb"] = self.render_tactile(obs["obs/tactile_depth"], obs["obs/tactile_shear"])
            wrist = self.tpv.with_pose(T_flange @ WRIST_T_EE_CAM)  # same size as the TPV: one margin
            boxes = sensor_boxes([wrist, self.tpv], sensors, self.points, margin=BOX_MARGIN_640 * wrist.width / 640)
            obs["obs/box_wrist"], obs["obs/box_tpv"] = (np.stack([_box_array(b) for b in row]) for row in boxes)
        return obs, raw

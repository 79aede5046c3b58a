"""The scene-inspection server: one episode in viser, layer by layer, step by step.

Layers (each a checkbox in the GUI):

- **scene** — every visual geom of the MuJoCo model (robot, gripper, table, task objects) posed
  from the episode's `obs/joint_pos`, `obs/gripper` and `privileged/object_pose` (`mjscene`).
- **cameras** — the TPV and wrist frusta (`dtlib.core.camera`, App. C.2) with the step's RGB frame on
  them; **sensor boxes** draws the episode's `obs/box_tpv` / `obs/box_wrist` (u0 v0 u1 v1, drawn
  when visibility > 0) on those frames (left sensor orange, right purple), as HSA selects tokens.
- **tactile** — both tactile images (`obs/tactile_rgb`) at the fingertips, in the sensor frame
  (columns along sensor +x, rows along +y), set back behind each finger and magnified.
- **frames** — the flange and the two sensor frames (`obs/sensor_pose`, App. C.1), x/y/z = r/g/b.
- **action path** — the chunk ``action[t : t + H]`` integrated from the flange pose at t
  (`chunks.integrate_chunk`, green) beside the recorded flange path over the same steps (grey);
  both are drawn at the fingertips (`TOOL_TIP` along the flange z), since the flange is inside the palm.
- **TDA draft / final** — Think–Dream–Act's two chunks at step t (`chunks.TDAChunks`, §3.2): draft
  in amber, final in blue, both from the same flange pose (drawn at the fingertips); the GUI prints
  how far their end points are apart.

A timeline slider and play/pause walk the steps at `control_hz` × speed. The server binds to
127.0.0.1 unless told otherwise; `ViewerHandle.url` is the address to open, `.stop()` ends it.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtlib.core import kinematics as kin
from dtlib.core.camera import tpv_camera, wrist_camera
from dtlib.core.se3 import mat_to_quat, pose7_to_matrix
from dtlib.viewer.chunks import TDAChunks, integrate_chunk, polyline_segments
from dtlib.viewer.mjscene import MujocoLayer
from dtlib.viewer.standin import scene_model_for

SIDE_RGB = {"left": (255, 140, 0), "right": (150, 60, 200)}  # sensor-box colours per side
PATH_RGB = {"action": (30, 170, 60), "recorded": (120, 120, 120), "draft": (240, 170, 0), "final": (30, 110, 230)}
LAYERS = ("scene", "cameras", "sensor boxes", "tactile", "frames", "action path", "TDA draft / final")
IMAGE_UPSCALE_TO = 256  # px, camera frames are enlarged (nearest) to at least this width before drawing boxes
TACTILE_MAGNIFY = 2.5  # tactile images are drawn this many times the gel field's size
TACTILE_SETBACK = 0.03  # m, tactile image placed this far behind the gel surface (outside the finger)
TOOL_TIP = kin.GRIPPER_PALM_LENGTH + kin.GRIPPER_FINGER_LENGTH  # m along the flange z: paths are drawn here


def tool_points(poses: np.ndarray) -> np.ndarray:
    """Fingertip point ``p + TOOL_TIP · z`` of flange poses ``(N, 4, 4)`` → ``(N, 3)`` (the flange itself
    sits inside the palm, where a path would be hidden)."""
    poses = np.asarray(poses, dtype=float)
    return poses[:, :3, 3] + TOOL_TIP * poses[:, :3, 2]


@dataclass
class ViewerEpisode:
    """An episode as the viewer needs it: arrays keyed by HDF5 path and scalar attributes."""

    arrays: dict[str, np.ndarray]  # HDF5 path → array (docs/CONTRACTS.md)
    attrs: dict[str, Any]  # task, instruction, success, ...
    path: Path | None = None  # file it was read from, if any

    @property
    def steps(self) -> int:
        return int(self.arrays["action"].shape[0])


def load_episode(source: Any) -> ViewerEpisode:
    """An episode from a file path, a `dtlib.data.episode.Episode`, or ``(arrays, attrs)`` (validated).

    A bad file raises ValueError naming it.
    """
    from dtlib.data import episode as ep

    if isinstance(source, ViewerEpisode):
        return source
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.suffix != ".h5":
            raise ValueError(f"episode file {path} must be an HDF5 episode '*.h5' (docs/CONTRACTS.md)")
        e = ep.read_episode(path)  # ValueError naming the file and the field
        return ViewerEpisode(dict(e.arrays), dict(e.attrs), e.path)
    if isinstance(source, ep.Episode):
        return ViewerEpisode(dict(source.arrays), dict(source.attrs), source.path)
    if isinstance(source, tuple) and len(source) == 2 and isinstance(source[0], Mapping):
        arrays, attrs = source
        attrs = {k: v for k, v in dict(attrs).items() if k in ep.ATTRS or isinstance(v, (str, int, float, bool))}
        arrays, attrs, _ = ep.validate_episode(arrays, attrs)
        return ViewerEpisode(arrays, attrs)
    raise ValueError(f"episode must be a '*.h5' path, a dtlib.data.episode.Episode or (arrays, attrs), "
                     f"got {type(source).__name__}")


def _index(edge: float, scale: int, size: int) -> int:
    return int(np.clip(round((edge + 0.5) * scale), 0, size))


def draw_boxes(image: np.ndarray, boxes: np.ndarray, scale: int = 1, width: int = 2) -> np.ndarray:
    """A copy of `image` enlarged `scale`× (nearest) with each visible box ``(2, 5)`` outlined per side."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be an (H, W, 3) RGB array, got shape {img.shape}")
    out = np.repeat(np.repeat(img, scale, 0), scale, 1).copy()
    H, W = out.shape[:2]
    for side, box in zip(kin.SENSOR_SIDES, np.asarray(boxes, dtype=float), strict=True):
        u0, v0, u1, v1, vis = box
        if vis <= 0:
            continue
        # pixel-edge coordinates [-0.5, W-0.5] → enlarged pixel indices
        c0, c1 = _index(u0, scale, W), _index(u1, scale, W) - 1
        r0, r1 = _index(v0, scale, H), _index(v1, scale, H) - 1
        if c1 < c0 or r1 < r0:
            continue
        colour = SIDE_RGB[side]
        out[r0 : r0 + width, c0 : c1 + 1] = colour
        out[max(r1 - width + 1, 0) : r1 + 1, c0 : c1 + 1] = colour
        out[r0 : r1 + 1, c0 : c0 + width] = colour
        out[r0 : r1 + 1, max(c1 - width + 1, 0) : c1 + 1] = colour
    return out


def _pose_kwargs(T: np.ndarray) -> dict[str, np.ndarray]:
    return {"position": np.asarray(T[:3, 3], dtype=float), "wxyz": mat_to_quat(T[:3, :3])}


@dataclass
class ViewerHandle:
    """A running viewer: its address, the current step, its scene handles, and `stop()`."""

    server: Any  # viser.ViserServer
    episode: ViewerEpisode  # what it shows
    url: str  # http address to open
    layers: dict[str, Any] = field(default_factory=dict)  # layer name → GUI checkbox
    nodes: dict[str, Any] = field(default_factory=dict)  # scene node name → viser handle
    gui: dict[str, Any] = field(default_factory=dict)  # GUI element name → viser handle
    _stop: threading.Event = field(default_factory=threading.Event)
    _threads: list[threading.Thread] = field(default_factory=list)
    _show: Any = None

    @property
    def step(self) -> int:
        return int(self.gui["step"].value)

    def set_step(self, t: int) -> None:
        """Show step `t` (0 ≤ t < T)."""
        if not isinstance(t, (int, np.integer)) or not 0 <= t < self.episode.steps:
            raise ValueError(f"t must be an integer step in [0, {self.episode.steps - 1}], got {t!r}")
        self.gui["step"].value = int(t)

    def stop(self) -> None:
        """Stop playback and the server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> ViewerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_viewer(
    episode: Any,
    port: int = 8080,
    host: str = "127.0.0.1",
    tda: TDAChunks | None = None,
    chunk: int | None = None,
    verbose: bool = True,
) -> ViewerHandle:
    """Serve `episode` (see `load_episode`) on `host`:`port` and return its handle.

    `tda` adds the Think–Dream–Act layer; `chunk` is the action-chunk length H drawn (default the
    episode preset's `model.chunk`). viser moves to the next free port if `port` is taken.
    """
    import viser

    from dtlib.core.config import get_preset

    ep = load_episode(episode)
    T = ep.steps
    if tda is not None and tda.steps != T:
        raise ValueError(f"tda must cover the episode's {T} steps, got {tda.steps}")
    if chunk is None:
        chunk = get_preset(ep.attrs.get("preset", "cpu")).model.chunk
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer ≥ 1, got {chunk!r}")
    if not isinstance(port, int) or not 0 < port < 65536:
        raise ValueError(f"port must be an integer in 1..65535, got {port!r}")
    scene_model, why_standin = scene_model_for(ep.arrays, ep.attrs)

    server = viser.ViserServer(host=host, port=port, label="dtlib scene", verbose=False)
    handle = ViewerHandle(server, ep, f"http://{host}:{server.get_port()}")
    try:
        _build(handle, scene_model, tda, chunk, why_standin)
    except BaseException:
        server.stop()
        raise
    if verbose:
        print(f"dtlib viewer: open {handle.url}  ({ep.attrs.get('task')}, {T} steps)", flush=True)
    return handle


def _build(handle: ViewerHandle, scene_model, tda: TDAChunks | None, chunk: int, why_standin: str | None) -> None:
    server, ep, a = handle.server, handle.episode, handle.episode.arrays
    T = ep.steps
    H, W = a["obs/tpv_rgb"].shape[1:3]
    scale = max(1, math.ceil(IMAGE_UPSCALE_TO / W))
    scene = server.scene
    scene.set_up_direction("+z")
    server.initial_camera.position = (1.1, 0.25, 0.8)
    server.initial_camera.look_at = (0.22, -0.24, 0.14)
    nodes = handle.nodes

    mj = MujocoLayer(server, scene_model.model, root="/scene", groups=scene_model.groups)
    tpv = tpv_camera(int(W), int(H))
    fov = 2 * math.atan2(H / 2, tpv.K[1, 1])
    frustum = dict(fov=fov, aspect=W / H, format="jpeg", jpeg_quality=90, color=(40, 40, 40))
    nodes["tpv"] = scene.add_camera_frustum("/cameras/tpv", scale=0.15, thickness=0.004, **frustum,
                                            **_pose_kwargs(tpv.T_base_cam))
    nodes["wrist"] = scene.add_camera_frustum("/cameras/wrist", scale=0.06, thickness=0.002, **frustum)
    nodes["base_frame"] = scene.add_frame("/frames/base", axes_length=0.1, axes_radius=0.004)
    nodes["flange"] = scene.add_frame("/frames/flange", axes_length=0.05, axes_radius=0.002)
    gh, gw = kin.GEL_FIELD
    for side in kin.SENSOR_SIDES:
        nodes[f"sensor_{side}"] = scene.add_frame(f"/frames/sensor_{side}", axes_length=0.03, axes_radius=0.0015)
        nodes[f"tactile_{side}"] = scene.add_image(
            f"/tactile/{side}", a["obs/tactile_rgb"][0, 0], render_width=gw * TACTILE_MAGNIFY,
            render_height=gh * TACTILE_MAGNIFY, format="jpeg", cast_shadow=False, receive_shadow=False)
    def draw_path(name: str, points: np.ndarray, visible: bool) -> None:
        # re-added each step: the client keeps a line node's first buffer size, so updating `points`
        # in place with another segment count is not drawn (seen with viser 1.1.1)
        nodes[f"path_{name}"] = scene.add_line_segments(
            f"/paths/{name}", polyline_segments(points).astype(np.float32), PATH_RGB[name], thickness=0.003,
            visible=visible)

    nodes["path_action_end"] = scene.add_frame("/paths/action_end", axes_length=0.025, axes_radius=0.0012)

    gui = handle.gui
    attrs = ep.attrs
    success = attrs.get("success")
    info = [f"**Task:** {attrs.get('task')}", f"**Instruction:** {attrs.get('instruction')}",
            f"**Success:** {'yes' if success else 'no' if success is not None else '?'}",
            f"engine {attrs.get('engine')} · seed {attrs.get('seed')} · preset {attrs.get('preset')} · "
            f"variant {attrs.get('variant')} · {T} steps at {attrs.get('control_hz')} Hz"]
    if attrs.get("synthetic"):
        info.append("*synthetic episode (dtlib.viewer.standin), not a simulator rollout*")
    info.append(f"model: {scene_model.source}" + (f" ({why_standin})" if why_standin else "")
                + (f" · {len(mj.skipped)} geoms skipped" if mj.skipped else ""))
    if ep.path is not None:
        info.append(f"file: `{ep.path}`")
    gui["info"] = server.gui.add_markdown("  \n".join(info))
    with server.gui.add_folder("Timeline"):
        gui["step"] = server.gui.add_slider("step", min=0, max=max(T - 1, 1), step=1, initial_value=0,
                                            disabled=T < 2)
        gui["play"] = server.gui.add_button("Play")
        gui["speed"] = server.gui.add_slider("speed ×", min=0.25, max=4.0, step=0.25, initial_value=1.0)
        gui["chunk"] = server.gui.add_slider("chunk H", min=1, max=max(chunk, 2 * chunk), step=1, initial_value=chunk)
        gui["readout"] = server.gui.add_markdown("")
    with server.gui.add_folder("Layers"):
        for name in LAYERS:
            if name.startswith("TDA") and tda is None:
                continue
            handle.layers[name] = server.gui.add_checkbox(name, initial_value=True)
    with server.gui.add_folder("Images", expand_by_default=False):
        gui["img_tpv"] = server.gui.add_image(a["obs/tpv_rgb"][0], label="TPV", format="jpeg")
        gui["img_wrist"] = server.gui.add_image(a["obs/wrist_rgb"][0], label="wrist", format="jpeg")
        gui["img_tactile"] = server.gui.add_image(np.concatenate(list(a["obs/tactile_rgb"][0]), 1),
                                                  label="tactile left | right", format="jpeg")

    lock = threading.Lock()
    ee = a["obs/ee_pose"].astype(float)

    def on(name: str) -> bool:
        return name not in handle.layers or bool(handle.layers[name].value)

    def show(t: int) -> None:
        with lock, server.atomic():
            t = int(np.clip(t, 0, T - 1))
            opening = float(np.clip(a["obs/gripper"][t], 0.0, kin.GRIPPER_MAX_OPENING))
            scene_model.set_state(a["obs/joint_pos"][t], opening, a["privileged/object_pose"][t])
            mj.update(scene_model.data)
            mj.set_visible(on("scene"))
            T_ee = pose7_to_matrix(ee[t])
            nodes["flange"].position, nodes["flange"].wxyz = T_ee[:3, 3], mat_to_quat(T_ee[:3, :3])
            wrist = wrist_camera(T_ee, int(W), int(H))
            nodes["wrist"].position = wrist.T_base_cam[:3, 3]
            nodes["wrist"].wxyz = mat_to_quat(wrist.T_base_cam[:3, :3])
            boxes = on("sensor boxes")
            tpv_img = draw_boxes(a["obs/tpv_rgb"][t], a["obs/box_tpv"][t] if boxes else np.zeros((2, 5)), scale)
            wrist_img = draw_boxes(a["obs/wrist_rgb"][t], a["obs/box_wrist"][t] if boxes else np.zeros((2, 5)), scale)
            nodes["tpv"].image, nodes["wrist"].image = tpv_img, wrist_img
            gui["img_tpv"].image, gui["img_wrist"].image = tpv_img, wrist_img
            gui["img_tactile"].image = np.concatenate(list(a["obs/tactile_rgb"][t]), 1)
            for cam_node in ("tpv", "wrist"):
                nodes[cam_node].visible = on("cameras")
            for i, side in enumerate(kin.SENSOR_SIDES):
                S = a["obs/sensor_pose"][t, i].astype(float)
                nodes[f"sensor_{side}"].position, nodes[f"sensor_{side}"].wxyz = S[:3, 3], mat_to_quat(S[:3, :3])
                img = nodes[f"tactile_{side}"]
                img.image = a["obs/tactile_rgb"][t, i]
                img.position = S[:3, 3] - TACTILE_SETBACK * S[:3, 2]
                img.wxyz = mat_to_quat(S[:3, :3])
                img.visible = on("tactile")
            for name in ("base_frame", "flange", "sensor_left", "sensor_right"):
                nodes[name].visible = on("frames")
            H_ = int(gui["chunk"].value)
            path = integrate_chunk(T_ee, a["action"][t : t + H_])
            draw_path("action", tool_points(path), on("action path"))
            recorded = np.stack([pose7_to_matrix(e) for e in ee[t : t + H_ + 1]])
            draw_path("recorded", tool_points(recorded), on("action path"))
            nodes["path_action_end"].position = tool_points(path[-1:])[0]
            nodes["path_action_end"].wxyz = mat_to_quat(path[-1, :3, :3])
            nodes["path_action_end"].visible = on("action path")
            readout = [f"step {t} / {T - 1} · t = {t / float(ep.attrs.get('control_hz', 30.0)):.2f} s · "
                       f"gripper {1000 * opening:.1f} mm"]
            if tda is not None:
                ends = []
                for name, chunks in (("draft", tda.draft), ("final", tda.final)):
                    p = integrate_chunk(T_ee, chunks[t])
                    draw_path(name, tool_points(p), on("TDA draft / final"))
                    ends.append(tool_points(p[-1:])[0])
                readout.append(f"TDA: final − draft end point {1000 * np.linalg.norm(ends[1] - ends[0]):.1f} mm")
            gui["readout"].content = "  \n".join(readout)

    handle._show = show
    gui["step"].on_update(lambda _: show(int(gui["step"].value)))
    gui["chunk"].on_update(lambda _: show(int(gui["step"].value)))
    for box in handle.layers.values():
        box.on_update(lambda _: show(int(gui["step"].value)))
    playing = threading.Event()

    @gui["play"].on_click
    def _(_: Any) -> None:
        if playing.is_set():
            playing.clear()
            gui["play"].label = "Play"
        else:
            playing.set()
            gui["play"].label = "Pause"

    def player() -> None:
        hz = float(ep.attrs.get("control_hz", 30.0))
        while not handle._stop.is_set():
            if playing.is_set() and T > 1:
                gui["step"].value = (int(gui["step"].value) + 1) % T
                handle._stop.wait(1.0 / (hz * float(gui["speed"].value)))
            else:
                handle._stop.wait(0.05)

    show(0)
    thread = threading.Thread(target=player, name="dtlib-viewer-player", daemon=True)
    thread.start()
    handle._threads.append(thread)


def free_port(host: str = "127.0.0.1") -> int:
    """A port that is free on `host` right now (the OS picks it)."""
    import socket

    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def camera_url(url: str, position: tuple[float, float, float], look_at: tuple[float, float, float]) -> str:
    """`url` with viser's initial-camera parameters (world coordinates, m): a fixed view for figures."""
    fmt = lambda v: ",".join(f"{float(x):.4f}" for x in v)  # noqa: E731
    return f"{url}/?initialCameraPosition={fmt(position)}&initialCameraLookAt={fmt(look_at)}"


def demo_episode(preset, task: str = "peg_in_hole", seed: int = 0) -> tuple[tuple[dict, dict], str]:
    """An episode to show: the MuJoCo expert's rollout of `task`, from the first of seeds `seed` … `seed` + 9
    on which it succeeds (`dtlib.viewer.standin.synthetic_episode` is the physics-free alternative).

    Returns ``((arrays, attrs), what)`` with `what` naming the seed.
    """
    from dtlib.sim.rollout import run_expert_episode

    for attempt in range(seed, seed + 10):
        arrays, meta = run_expert_episode(task, attempt, preset, engine="mujoco")
        if arrays is not None:
            return (arrays, meta), f"expert rollout, seed {attempt}"
    raise RuntimeError(f"the expert failed on {task} for seeds {seed}..{seed + 9}")


def serve_forever(handle: ViewerHandle, seconds: float | None = None) -> None:
    """Block until Ctrl-C (or `seconds`), then stop the server."""
    t0 = time.monotonic()
    try:
        while seconds is None or time.monotonic() - t0 < seconds:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        handle.stop()

# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 09 — Interactive 3-D scene inspection (viser)
#
# DreamTacVLA's inputs are geometry before they are tokens: the TPV and wrist images, the two
# fingertip tactile images, and the sensor boxes that tie them together in Hierarchical Spatial
# Alignment (§3.1.1, App. C.2). This notebook starts `dtlib.viewer` — a [viser](https://viser.studio)
# web scene served from Python — on one episode and photographs it through headless Chromium.
# Outside a notebook the same viewer is `python -m dtlib view --task peg_in_hole --seed 0`
# (or `--episode FILE`); it binds to 127.0.0.1 and prints the address to open.
#
# The server runs inside this kernel; every cell below that talks to it is wrapped so the server
# is stopped even when a cell fails, and the browser steps carry timeouts.

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import matplotlib.pyplot as plt
import numpy as np

from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.viewer import (
    camera_url,
    demo_episode,
    find_chromium,
    free_port,
    load_episode,
    screenshot,
    start_viewer,
    synthetic_tda,
)

preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
(arrays, attrs), what = demo_episode(preset, "peg_in_hole", seed=0)
episode = load_episode((arrays, attrs))
print(f"episode: {what}; {episode.steps} steps, task {attrs['task']}, variant {attrs['variant']}, "
      f"success {attrs['success']}")

# %% [markdown]
# ## The layers
#
# Each layer is a checkbox in the viewer's *Layers* panel.
#
# - **scene** — every visual geom of the simulator's own MuJoCo model (`dtlib.sim.mujoco_twin`; the
#   converter `dtlib.viewer.mjscene` turns boxes, spheres, capsules, cylinders, ellipsoids, planes
#   and meshes into viser meshes and poses them from `MjData.geom_xpos / geom_xmat`). A step is
#   posed from the episode alone: `obs/joint_pos`, `obs/gripper`, `privileged/object_pose`.
# - **cameras** — the TPV frustum (fixed, the corrected paper extrinsic) and the wrist frustum (on the
#   flange), each showing that step's RGB frame. Projection is $u \sim K\,{}^{c}T_{b}\,X_b$ (App. C.2).
# - **sensor boxes** — the episode's `obs/box_tpv` and `obs/box_wrist` (u0 v0 u1 v1, drawn where the
#   visibility α > 0) outlined on those frames: left sensor orange, right purple. These boxes select
#   the image tokens that HSA aligns with the tactile tokens.
# - **tactile** — both tactile images at the fingertips, in their sensor frame
#   $T^{b}_{s} = T^{b}_{ee}\,T^{ee}_{s}$ (App. C.1), set back behind each finger and magnified.
# - **frames** — base, flange and the two sensor frames (x, y, z = red, green, blue).
# - **action path** — the policy acts in chunks of $H$ Δ-pose actions. Applied to the flange pose
#   $(R, p)$, an action $(\Delta p, \omega, g)$ gives $p' = p + \Delta p$, $R' = \exp([\omega]_\times) R$
#   (base frame). The green path chains $a_t \ldots a_{t+H-1}$ from the flange pose at $t$; the grey
#   path is where the flange actually went over the same steps.
# - **TDA draft / final** — Think–Dream–Act (§3.2) emits a *draft* chunk, dreams the tactile future
#   with the world model, and emits a *final* chunk: amber and blue paths from the same flange pose,
#   with their end-point gap in the timeline panel. No policy is trained yet, so here both chunks are
#   stand-ins (`synthetic_tda`: final = the recorded actions, draft = final plus a smooth drift);
#   a later issue feeds the trained policy's chunks into the same layer.

# %%
H = preset.model.chunk
tda = synthetic_tda(arrays["action"], H, seed=0)
viewer = start_viewer(episode, port=free_port(), tda=tda, chunk=H)
ee = arrays["obs/ee_pose"].astype(float)
step = int(np.argmax(np.linalg.norm(ee[H:, :3] - ee[:-H, :3], axis=1)))  # where the chunk moves most
viewer.set_step(step)
print(viewer.gui["readout"].content)

# %% [markdown]
# ## Screenshots through headless Chromium
#
# viser's client is WebGL; without a GPU Chromium renders it in software (SwiftShader). The first
# shot is the whole scene with the GUI (task, instruction, success, timeline, layers); for the
# second the camera layer is switched off (its frustum would hide the fingers) and the browser looks
# at the fingertips from close by, GUI hidden, so the paths are readable.

# %%
shots = {}
size = (900, 560) if PRESET == "smoke" else (1200, 760)
try:
    if find_chromium() is None:
        print("no Chromium on this machine: no screenshots (install Debian's `chromium`)")
    else:
        kw = dict(wait_s=1.0, size=size, wait_text=attrs["task"], timeout_s=60)
        shots["scene"] = screenshot(viewer.url, FIG / "09_scene.png", **kw)
        viewer.layers["cameras"].value = False
        p = ee[step, :3]
        close = camera_url(viewer.url, position=p + (0.16, -0.16, 0.0), look_at=p - (0.0, 0.0, 0.12))
        shots["paths"] = screenshot(close, FIG / "09_action_paths.png", hide_gui=True, **kw)
finally:
    viewer.stop()
for name, s in shots.items():
    print(f"{name}: {s.path.name}, {s.seconds:.1f} s, task shown in GUI: {attrs['task'] in s.page_text}")

# %%
if shots:
    fig, axes = plt.subplots(1, len(shots), figsize=(7 * len(shots), 4.6))
    for ax, (name, s) in zip(list(fig.axes), shots.items(), strict=True):
        ax.imshow(s.image)
        ax.set_title({"scene": "the scene with its GUI", "paths": f"step {step}: action chunk (green), "
                      "recorded path (grey), TDA draft (amber) / final (blue)"}[name], fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    plt.show()

# %% [markdown]
# How far does chaining a chunk's actions land from where the flange really was $H$ steps later?

# %%
from dtlib.core.se3 import pose7_to_matrix  # noqa: E402
from dtlib.viewer.chunks import integrate_chunk  # noqa: E402

gap_mm = np.array([1000 * np.linalg.norm(integrate_chunk(pose7_to_matrix(ee[t]), arrays["action"][t:t + H])[-1, :3, 3]
                                         - ee[t + H, :3]) for t in range(episode.steps - H)])
print(f"chunk end vs recorded flange at t+H (H = {H}): median {np.median(gap_mm):.1f} mm, "
      f"max {gap_mm.max():.1f} mm over {len(gap_mm)} steps; tactile optics: {attrs.get('tactile_optics', 'n/a')}")

# %% [markdown]
# ## What to look for
#
# - The wrist frustum's sensor boxes sit on the two gel pads in the wrist image, and the TPV boxes
#   on the fingertips in the TPV image: the kinematics, cameras and episode agree (notebook 01
#   checks the same numbers against MuJoCo and OpenCV).
# - The green chunk path starts at the flange. The expert's recorded action is the Δ from the
#   *measured* flange to the *commanded* target, so chaining a chunk assumes each target was reached
#   in one control step; the gap printed above measures how far that assumption carries.
# - The tactile images are whatever the rollout stored: `tactile optics` above says whether they
#   came from `dtlib.tactile` or the rollout's placeholder (a flat grey gel shaded by indentation).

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
# # 01 — Calibration and DH kinematics
#
# DreamTacVLA's Hierarchical Spatial Alignment (§3.1.1, App. C) needs to know *where the tactile
# sensor is* in every camera image. That is pure geometry: the robot's forward kinematics gives the
# fingertip pose, the camera calibration projects it. This notebook builds and checks that geometry:
#
# 1. the Dobot Nova 2 DH table and forward kinematics (App. C.1),
# 2. the fingertip sensor mounts, `T_base_sensor = T_base_ee · T_ee_sensor`,
# 3. the third-person (TPV) and wrist cameras, `u ~ K · ᶜT_b · X_b` (App. C.2),
# 4. sensor boxes and the tokens they select (App. C.3),
# 5. the three places where the paper contradicts itself, and how we resolve them.

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from dtlib.core import camera as cam
from dtlib.core import kinematics as kin
from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.eval.verify import fk_vs_mujoco, projection_vs_opencv
from dtlib.figures import calibration as plots

preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
H, W = preset.sim.image_hw
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## 1. The DH table
#
# Standard (distal) DH: link *i* transforms frame *i−1* into frame *i* by
# $A_i = R_z(\theta_i)\,T_z(d_i)\,T_x(a_i)\,R_x(\alpha_i)$, and the flange pose is
# $T^{b}_{ee}(q) = A_1 \cdots A_6$ with $\theta_i = q_i + \text{offset}_i$.

# %%
dh = pd.DataFrame(kin.NOVA2_DH, columns=["θ offset [rad]", "d [m]", "a [m]", "α [rad]"],
                  index=[f"joint {i + 1}" for i in range(6)])
dh

# %% [markdown]
# Our forward kinematics is checked against an **independent** evaluation: MuJoCo's `mj_kinematics`
# on a chain built directly from the same table (and in the tests, at random joint vectors).

# %%
n_check = 50 if PRESET == "smoke" else 2000
agreement = fk_vs_mujoco(n=n_check, seed=0)
agreement["projection_max_px_vs_cv2"] = projection_vs_opencv(n=n_check, seed=0)
agreement["projection_max_px_vs_cv2_distorted"] = projection_vs_opencv(
    n=n_check, seed=0, dist=np.array([-0.1, 0.02, 0.001, 0.002, -0.003]))
pd.Series(agreement, name=f"worst error over {n_check} random samples")

# %% [markdown]
# ## 2. The arm at several configurations, with its frames and fingertip sensors
#
# The gripper is ours (the paper gives none): a parallel jaw whose gel pads face each other across the
# flange's y axis. Each sensor frame has +z along the gel's outward normal and +x along the finger.

# %%
configs = {
    "home (tool down)": kin.NOVA2_HOME,
    "zero": np.zeros(6),
    "reach left": kin.NOVA2_HOME + np.array([0.6, 0.2, -0.3, 0.1, 0.0, 0.0]),
    "wrist turned": kin.NOVA2_HOME + np.array([-0.3, -0.1, 0.2, -0.4, 0.5, 0.8]),
}
fig = plt.figure(figsize=(14, 4))
for k, (name, q) in enumerate(configs.items()):
    ax = fig.add_subplot(1, len(configs), k + 1, projection="3d")
    plots.draw_arm(ax, q, opening=0.04)
    plots.set_equal_3d(ax, plots.arm_points(q))
    ax.set_title(name, fontsize=9)
fig.tight_layout()
fig.savefig(FIG / "01_arm_configurations.png", dpi=120)

# %% [markdown]
# ## 3. The cameras
#
# **Intrinsics.** The paper's `K = [[647, 0, 653], [0, 644, 364], [0, 0, 1]]` belongs to a 1280×720
# RealSense D405, yet its hyperparameter table feeds 640×480 images. `Camera.scaled` rescales K to the
# rendered size about pixel edges, $f' = f s$, $c' = (c + ½) s − ½$; 640×480 needs an anisotropic
# scale (the aspect ratio changes), so our presets render 16:9 frames (cpu: 128×72) and keep square
# pixels. The paper preset keeps the table's 640×480 and its anisotropic K.

# %%
full = cam.Camera(cam.PAPER_K, cam.TPV_T_BASE_CAM, 1280, 720)
pd.DataFrame(
    {f"{w}×{h}": full.scaled(w, h).K[[0, 1, 0, 1], [0, 1, 2, 2]] for w, h in [(1280, 720), (640, 480), (W, H)]},
    index=["fx", "fy", "cx", "cy"],
)

# %% [markdown]
# **Extrinsics.** The printed $T_c^b$ has rotation diag(1, −1, 1): determinant −1, a reflection. No
# physical camera has that pose, and `Camera` refuses it:

# %%
print("det of the printed rotation:", np.linalg.det(cam.PAPER_T_C_B[:3, :3]))
try:
    cam.Camera(cam.PAPER_K, cam.PAPER_T_C_B, 1280, 720)
except ValueError as err:
    print("ValueError:", err)

# %% [markdown]
# We keep the printed position (0.70, −0.49, 1.14) m and take the nearest proper rotation that looks
# down at the table, diag(1, −1, −1): the camera's +z (optical axis) points down, its +x along the
# base x. Both sign flips of a single axis are equally near in the Frobenius sense; only flipping z
# makes a camera that sees the table. The wrist camera sits on the flange behind the palm, pitched
# 30° towards the fingertips.

# %%
q = kin.NOVA2_HOME
tpv = cam.tpv_camera(W, H)
wrist = cam.wrist_camera(kin.forward_kinematics(q), W, H)
fig = plt.figure(figsize=(6, 6))
ax = fig.add_subplot(projection="3d")
plots.draw_arm(ax, q, opening=0.04, frames=False)
plots.draw_frustum(ax, tpv, 1.14, "tab:blue", "TPV")
plots.draw_frustum(ax, wrist, 0.2, "tab:green", "wrist")
pts = np.vstack([plots.arm_points(q), plots.frustum_corners(tpv, 1.14), tpv.T_base_cam[:3, 3]])
plots.set_equal_3d(ax, pts)
ax.set_title("TPV and wrist camera frusta (TPV cut at the table plane)")
fig.savefig(FIG / "01_camera_frusta.png", dpi=120)

# %% [markdown]
# ## 4. Sensor boxes and the tokens they select
#
# App. C.2: sample points on each gel surface are projected, their min/max plus a margin gives the box,
# clipped to the image; the box is dropped when the sensor is fully out of view or behind the camera.
# The visibility weight α(t) (fraction of sample points in view) scales the TPV term of HSA.
#
# App. C.3 gives two token-selection rules: patch centres inside the box (**center**) and the
# floor-index interval of patches the box touches (**overlap**). A box smaller than a patch selects no
# centre; we then fall back to the overlap rule, so a visible sensor never selects zero tokens (and
# mean-pooling never divides by zero). The grid below is a ResNet-18 layer-3 grid (stride 16).

# %%
grid = (max(H // 16, 1), max(W // 16, 1))
fig, axes = plt.subplots(2, 2, figsize=(10, 6))
rows = []
for r, rule in enumerate(["center", "overlap"]):
    for c, (name, camera) in enumerate([("TPV", tpv), ("wrist", wrist)]):
        boxes = plots.draw_sensor_view(axes[r, c], camera, q, 0.04, grid, rule=rule)
        axes[r, c].set_title(f"{name} {W}×{H}, rule={rule}", fontsize=9)
        for side, box in boxes.items():
            n = cam.box_to_patch_mask(box, grid, (H, W), rule).sum()
            rows.append(dict(camera=name, rule=rule, side=side, tokens=int(n),
                             visibility=None if box is None else round(box.visibility, 2)))
fig.tight_layout()
fig.savefig(FIG / "01_sensor_boxes_and_tokens.png", dpi=120)
pd.DataFrame(rows)

# %% [markdown]
# At the cpu preset's resolution the fingertips are a few pixels wide in the TPV view: the **center**
# rule often selects nothing there and falls back to **overlap**. This is one reason touch is worth
# having: the TPV camera alone cannot resolve the fingertip.
#
# ## 5. Patch size: 14 or 16?
#
# The text says "ViT-L/14 at 224, patch size 16, grid 16×16" but divides pixel coordinates by 14. With
# 224² inputs, patch 14 gives a 16×16 grid and patch 16 gives 14×14; both cannot hold. We implement the
# mapping for any patch size (`box_to_patch_mask` takes the grid) and default to **patch 16 → 14×14**
# (the paper preset's `tactile_patch`); the figure shows the same box on both grids.

# %%
fig, axes = plt.subplots(1, 2, figsize=(8, 4))
box = cam.Box(u0=60.0, v0=90.0, u1=118.0, v1=131.0, visibility=1.0)
for ax, patch in zip(axes, [14, 16], strict=True):
    g = 224 // patch
    mask = cam.box_to_patch_mask(box, (g, g), (224, 224), "center")
    ax.imshow(mask, extent=(-0.5, 223.5, 223.5, -0.5), cmap="Blues", vmin=0, vmax=1.5)
    ax.add_patch(plt.Rectangle((box.u0, box.v0), box.u1 - box.u0, box.v1 - box.v0, fill=False, ec="r"))
    ax.set_title(f"patch {patch}: grid {g}×{g}, {mask.sum()} tokens", fontsize=9)
fig.savefig(FIG / "01_patch_size_14_vs_16.png", dpi=120)

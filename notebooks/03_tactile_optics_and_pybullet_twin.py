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
# # 03 — Tactile optics and the PyBullet twin
#
# The paper renders its GelSight images "Taxim-style" (§4.1, App. A.1): light transport through a
# deformed gel plus a warped marker texture. Part 1 builds and checks that renderer (`dtlib.tactile`), which
# both simulated twins call once per frame on each finger's indentation map; Part 2 (added by the PyBullet
# issue) uses it for the "real" twin.

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.tactile import SensorNoise, contact_shear, get_renderer, load_calibration, reference_renderer, render_rgb
from dtlib.tactile.diagnostics import (
    REFERENCE_SHAPES,
    compare_with_reference,
    pipeline_stages,
    reference_darkening,
    shadow_panel,
)
from dtlib.tactile.shapes import TASK_OBJECTS, indentation_map

preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
HW = preset.sim.tactile_hw  # the resolution the simulators render at
renderer = get_renderer(HW)
print(f"preset {PRESET}: tactile images {HW[0]}×{HW[1]}, field {renderer.px_mm[0] * HW[0]:.2f} × "
      f"{renderer.px_mm[1] * HW[1]:.2f} mm, {renderer.px_mm[1] * 1e3:.0f} µm per pixel")

# %% [markdown]
# # Part 1 — tactile optics
#
# ## 1.1 The calibration
#
# We use the real GelSight Mini calibration shipped in the PyPI package `taxim` (read with numpy; its code is
# not used): the no-contact frame $f_0$ (stored BGR), the gel's height map (flat for the Mini) and, for each of
# 125 × 125 bins of surface slope — magnitude $\theta=\arctan|\nabla z| \in [0, \pi/2]$ and direction
# $\varphi = \operatorname{atan2}(\partial_y z, \partial_x z)$ — a quadratic polynomial in pixel position per
# colour channel,
#
# $$I_c(x, y) = f_{0,c}(x, y) + \sum_k a^{(c)}_{k}[\theta, \varphi]\; m_k(x, y), \qquad
#   m = (x^2, y^2, xy, x, y, 1).$$
#
# The package notes that its red and blue polynomial channels are swapped; `load_calibration` undoes both quirks.

# %%
cal = load_calibration("gelsight_mini")
fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
ax[0].imshow(cal.background)
ax[0].set_title("f0 (processed, RGB), 480×640")
ax[1].imshow(renderer.background(markers=False))
ax[1].set_title(f"no-contact frame at {HW[0]}×{HW[1]}")
ax[2].plot(np.degrees(np.linspace(0, 90, cal.bins)), cal.poly[:, 31, 5, :] * 255)
ax[2].set(xlabel="slope θ [deg] (direction bin 31)", ylabel="constant term [0–255]", title="one row of the table")
for a in ax[:2]:
    a.axis("off")
fig.tight_layout()
fig.savefig(FIG / "03_calibration.png", dpi=110)

# %% [markdown]
# ## 1.2 The pipeline, step by step
#
# 1. **Height map → gel.** Taxim approximates the elastomer by blurring the surface $z_0 = \text{gel} - \delta$
#    with a pyramid of six Gaussians (σ from 0.9 mm down to 0.03 mm), pinning after each blur the pixels deeper than
#    0.4 × max δ back to the object, and one last 0.06 mm blur.
# 2. **Gradients** by central differences → θ, φ.
# 3. **Lookup** of each pixel's bin, polynomial in its position.
# 4. **Image** = that plus $f_0$, clipped.
# 5. **Markers**: a 7 × 9 dot grid, sampled at $p - d(p)$ where $d$ is the gel's tangential displacement:
#    the contact's shear spread FOTS-style by a Gaussian, $d = G_σ*(c\,s) / \max(G_σ*c, ½)$, plus an outward
#    dilation $-κσ\nabla(G_σ*δ)$.

# %%
ind = indentation_map("sphere", HW, 1.0, radius=4.0)
shear = contact_shear(ind, translation_mm=(0.25, 0.0))
st = pipeline_stages(renderer, ind, shear)
panels = [("indentation δ [mm]", st["indentation"], "viridis"), ("deformed gel z [mm]", st["deformed"], "viridis"),
          ("slope θ [rad]", st["theta"], "magma"), ("direction φ [rad]", st["phi"], "twilight"),
          ("lookup + f0", st["shading"], None), ("+ markers (shear 0.25 mm →)", st["image"], None)]
fig, ax = plt.subplots(1, 6, figsize=(19, 2.8))
for a, (title, img, cmap) in zip(ax, panels, strict=True):
    im = a.imshow(img, cmap=cmap)
    a.set_title(title, fontsize=9)
    a.axis("off")
    if cmap:
        fig.colorbar(im, ax=a, fraction=0.035)
fig.tight_layout()
fig.savefig(FIG / "03_pipeline.png", dpi=110)
print(f"max indentation {ind.max():.2f} mm → deepest deformed gel {-st['deformed'].min():.2f} mm, "
      f"steepest slope {np.degrees(st['theta'].max()):.0f}°")

# %% [markdown]
# ## 1.3 The nine task objects pressed into the gel
#
# `dtlib.tactile.shapes` holds the height maps the tests, notebooks and simulators share: three pegs held across their
# side (round = a lying cylinder, square = a flat face, hex = a 120° ridge), the USB-A shell with its latch windows,
# the tooth tips of two gears, and the tool-stabilization cube on a face, an edge and a vertex.

# %%
names = list(TASK_OBJECTS)
maps = np.stack([indentation_map(n, HW, angle_rad=0.35) for n in names])
images = render_rgb(maps, shear=None)
fig, ax = plt.subplots(2, 9, figsize=(20, 3.6))
for i, n in enumerate(names):
    ax[0, i].imshow(maps[i], cmap="viridis")
    ax[0, i].set_title(f"{n}\n{TASK_OBJECTS[n].task}", fontsize=8)
    ax[1, i].imshow(images[i])
for a in ax.ravel():
    a.axis("off")
fig.tight_layout()
fig.savefig(FIG / "03_gallery.png", dpi=110)
pd.DataFrame({"object": names, "task": [TASK_OBJECTS[n].task for n in names],
              "depth [mm]": maps.max(axis=(1, 2)).round(2),
              "contact area [mm²]": ((maps > 0).sum(axis=(1, 2)) * np.prod(renderer.px_mm)).round(1)})

# %% [markdown]
# ## 1.4 Slip is visible as marker motion
#
# The same square-peg contact held still, slipping 0.3 mm along x, and twisting by 8°. The arrows are the
# gel displacement the markers follow (×3 for visibility): inside the contact they move with the object,
# outside they are dragged by a Gaussian-weighted share.

# %%
ind = indentation_map("box", HW, 0.6, size=(9.0, 7.0))
cases = {"still": contact_shear(ind), "slip 0.3 mm →": contact_shear(ind, (0.3, 0.0)),
         "twist 8°": contact_shear(ind, twist_rad=np.radians(8))}
fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
step = max(HW[0] // 15, 1)
yy, xx = np.mgrid[0:HW[0]:step, 0:HW[1]:step]
for a, (title, s) in zip(ax, cases.items(), strict=True):
    stg = pipeline_stages(renderer, ind, s)
    d = stg["displacement"][::step, ::step]
    a.imshow(stg["image"])
    a.quiver(xx, yy, 3 * d[..., 0], 3 * d[..., 1], color="w", angles="xy", scale_units="xy", scale=1, width=0.004)
    a.set_title(f"{title}: mean |d| in contact {np.hypot(*stg['displacement'][ind > 0].T).mean():.1f} px")
    a.axis("off")
fig.tight_layout()
fig.savefig(FIG / "03_slip.png", dpi=110)

# %% [markdown]
# ## 1.5 Sensor realism knobs (the "real" twin)
#
# `SensorNoise` adds what a physical sensor has and a calibration lacks: read noise (per pixel, every frame),
# illumination drift (an AR(1) random walk of per-channel offset and ramps, one step per frame), defocus blur,
# and gel wear (a seeded fraction of lost markers and a worn patch of coating that loses half its contrast).
# Each is seedable; with `noise=None` nothing is added and an untouched gel returns the no-contact frame exactly.

# %%
ind = indentation_map("hex_peg", HW, angle_rad=0.3)
quiet = dict(read_std=0.0, drift_std=0.0, blur_sigma_px=0.0, marker_loss=0.0, wear_strength=0.0)
knobs = {"clean": None,
         "read noise σ=6": SensorNoise(**{**quiet, "read_std": 6.0}),
         "drift σ=12": SensorNoise(**{**quiet, "drift_std": 12.0}),
         "blur σ=1.5 px": SensorNoise(**{**quiet, "blur_sigma_px": 1.5}),
         "wear: 30 % markers lost, patch": SensorNoise(**{**quiet, "marker_loss": 0.3, "wear_strength": 0.8,
                                                             "wear_seed": 3}),
         "default SensorNoise()": SensorNoise()}
fig, ax = plt.subplots(1, len(knobs), figsize=(20, 2.9))
for a, (title, n) in zip(ax, knobs.items(), strict=True):
    img = render_rgb(ind, noise=n, rng=np.random.default_rng(1))
    a.imshow(img)
    a.set_title(f"{title}\nMAD vs clean {np.abs(img.astype(int) - render_rgb(ind)).mean():.1f}", fontsize=9)
    a.axis("off")
fig.tight_layout()
fig.savefig(FIG / "03_noise.png", dpi=110)

# %% [markdown]
# ## 1.6 Ours vs the reference implementation
#
# The `taxim` package's own JAX backend (an optional extra: `pip install -r requirements-extra.txt`) renders the
# same six contacts with shadows off; markers are off on our side too. We report the mean absolute difference
# over the image (0–255) and the correlation of the change from each renderer's own no-contact frame over the
# contact region (grown by 5 px). Targets: MAD ≤ 4, correlation ≥ 0.95. Note that the reference's "no-contact"
# frame is not quite flat: its FFT blur of the flat gel map leaves slopes of ~10⁻⁶ whose *direction* picks
# arbitrary bins, a ±1–2 level texture we do not reproduce; it accounts for most of the MAD.

# %%
REF_HW = (240, 320)  # the size the agreement targets are set at
reference = None
if PRESET == "smoke":
    print("smoke preset: the side-by-side with the reference is skipped to stay fast (JAX start-up and compilation "
          "take ~10 s); tests/test_tactile.py and the cpu preset run it")
else:
    try:
        reference = reference_renderer("gelsight_mini")
    except ImportError as err:
        print(f"The Taxim reference is not available here, so no side-by-side comparison: {err}")
if reference is not None:
    rows = []
    fig, ax = plt.subplots(3, len(REFERENCE_SHAPES), figsize=(18, 6.6))
    for i, name in enumerate(REFERENCE_SHAPES):
        r = compare_with_reference(reference, name, REF_HW)
        rows.append({"shape": name, "MAD [0–255]": round(r["mad"], 3), "correlation": round(r["correlation"], 4)})
        diff = np.abs(r["ours"].astype(int) - r["reference"]).sum(-1)
        for r_, img, t in ((0, r["ours"], "ours"), (1, r["reference"], "taxim (JAX)"),
                           (2, diff, "|ours − ref| (sum of RGB)")):
            ax[r_, i].imshow(img, cmap="magma" if r_ == 2 else None, vmin=0 if r_ == 2 else None,
                             vmax=30 if r_ == 2 else None)
            ax[r_, i].set_title(f"{name}: {t}", fontsize=8)
            ax[r_, i].axis("off")
    fig.tight_layout()
    fig.savefig(FIG / "03_reference.png", dpi=110)
    table = pd.DataFrame(rows)
    table.to_csv(FIG / "03_reference_agreement.csv", index=False)
    print(table.to_string(index=False))

# %% [markdown]
# ## 1.7 Optional shadows (off by default)
#
# Taxim also calibrates the dark band a steep contact edge throws on the gel beside it (`shadowTable.npz`).
# Every pixel of a thin band around the pinned contact casts a fan of 4 rays outward, along the table's
# direction for its gradient-direction bin $n$ (0.1 rad); at step $s$ a ray reaches pixel $q$, and where $q$ is
# less indented than the caster its lookup intensity becomes $P(q) \leftarrow \min(P(q),\, v_{n,k,s})$, with
# $k$ the caster's contact-height bin (0.1 mm). We add the blurred darkening,
# $I = \mathrm{clip}\big(f_0 + P + G * (\min(P, v) - P)\big)$, so a frame without shadow is unchanged; the
# reference instead blurs its whole shadowed image (a ~1 px blur of the background and contact too), which is
# the main part of the MAD below. The "darkening" columns isolate the shadows: the reference's is its
# shadowed image minus the same render with an empty shadow table. Shadows stay off for the datasets; at
# 120 × 160 the reference's caster band rounds to almost nothing, so it (and we) cast almost no shadow there.

# %%
shadow_ref = shadow_dark = None
if reference is not None:
    shadow_ref, shadow_dark = reference_renderer("gelsight_mini", with_shadow=True), reference_darkening()
fig, rows = shadow_panel(("box", "usb_plug"), REF_HW, shadow_ref, shadow_dark)
fig.savefig(FIG / "03_shadows.png", dpi=110)
print(pd.DataFrame(rows).to_string(index=False))

# %% [markdown]
# Speed is measured by `bench/tactile_render.py` (one core, ours vs the reference in one run); the README quotes
# its output.

# %% [markdown]
# # Part 2 — the PyBullet twin
#
# The paper trains on 80 % simulated and 20 % real demonstrations per task and evaluates on hardware (§4.1).
# We have no robot, so a second, independent simulator plays "real" (ARCHITECTURE §4): **PyBullet**, with another
# contact solver (Bullet's sequential-impulse LCP instead of MuJoCo's convex soft contacts), another renderer
# (TinyRenderer, a CPU rasterizer) and *noisy, worn* tactile sensors — the optics of Part 1 with
# `SensorNoise()` on: read noise, illumination drift, blur, lost markers and a worn patch, a different worn gel
# on each finger. Transfer MuJoCo → PyBullet is our measurable stand-in for the sim-to-real gap.
#
# What is shared, so that the gap is the engines' and not ours: the four tasks and nine objects come from the
# same engine-agnostic definitions (`dtlib.sim.tasks`: geometry, randomization, success tests, instructions);
# the robot is a URDF generated in code from the same DH table (`dtlib.sim.urdf`; PyBullet's link poses equal
# `dtlib.core.kinematics` to 10⁻⁷ m, tested); the cameras use the same $K$ and extrinsics (the OpenGL projection
# matrix is built from $K$ so that a base-frame point lands on the pixel $u \sim K\,{}^cT_b X_b$ predicts,
# tested to 0.6 px); the indentation maps have the same units, pixel frame and definition
# $\delta(i,j) = \mathrm{clip}(-z_\text{object}, 0, 4\,\text{mm})$; and the privileged expert (`dtlib.sim.expert`)
# is the same code talking to `dtlib.sim.pybullet_twin.PybulletBackend` through the `SimBackend` interface.
# Grasps follow docs/ARCHITECTURE.md §9: high lateral friction, `frictionAnchor` and torsional friction on the pads, and
# the two fingers geared together like a real parallel gripper.
#
# Both datasets are generated with the same base seed, so they hold the *same episode seeds*: the same
# fixture pose, start pose, in-hand grasp, frictions and pushes in both engines.

# %%
from dtlib.core.paths import data_dir
from dtlib.data import hybrid
from dtlib.data.episode import read_episode
from dtlib.data.generate import ATTEMPTS_CSV, read_attempts
from dtlib.eval import cross_engine as ce
from dtlib.sim.tasks import TASKS

manifest_path = hybrid.ensure_hybrid(PRESET)  # both engines' datasets (generated when missing) + the manifest
DATA = data_dir(PRESET)
MAX_PAIRS = 2 if PRESET == "smoke" else 10
print(f"MuJoCo ('sim') and PyBullet ('real') episodes under {DATA}; manifest {manifest_path.name}")

# %% [markdown]
# ## 2.1 The two twins, same seed
#
# One insertion and the stabilization task, each at the step its held object first meets the fixture: top row
# MuJoCo, bottom row PyBullet — TPV, wrist, both tactile images and the left indentation map. The renderers
# differ (TinyRenderer's flat shading and white background beyond the table), the contact solvers give
# slightly different imprints, and the "real" tactile images carry the drift, blur and wear of Part 1.

# %%
twin_pairs = {}
for task in TASKS:
    f_sim, f_real = ce.paired_files(DATA, DATA, task, max_pairs=1)[0]
    twin_pairs[task] = (read_episode(f_sim), read_episode(f_real))
for task in ("peg_in_hole", "tool_stabilization"):
    sim_ep, real_ep = twin_pairs[task]
    onset = ce.contact_onset(sim_ep.arrays, sim_ep.attrs) or 0
    ce.plot_twins(sim_ep.arrays, real_ep.arrays, onset + 3,
                  title=f"{task} seed {sim_ep.attrs['seed']} ({sim_ep.attrs['variant']}), step {onset + 3}",
                  path=FIG / f"03_pybullet_twins_{task}.png")
    plt.show()

# %% [markdown]
# ## 2.2 The expert in PyBullet
#
# The same expert, unchanged, drives the PyBullet twin. Success per task from the generator's `attempts.csv`
# (every attempt of this preset's datasets; the target for the "real" twin is ≥ 90 %). The larger measurement
# (50 seeds per task and engine, no rendering) is `bench/generate.py --engine both`, quoted in the README.

# %%
attempts = pd.DataFrame([a.__dict__ for a in read_attempts(DATA / ATTEMPTS_CSV)])
success = attempts.groupby(["engine", "task"])["success"].agg(["sum", "count"])
success["rate"] = success["sum"] / success["count"]
print(success.to_string())

# %% [markdown]
# ## 2.3 The gap between the engines
#
# For every seed present in both datasets (`dtlib.eval.cross_engine.pair_gap`): the flange trajectories (RMS over
# the common steps, and before the first contact with the fixture — until then both engines follow the same
# plan), the contact onset (the step the held object meets the fixture), the contact depth (peak indentation,
# contact area, pad force), and the tactile images: the mean absolute per-pixel difference (0–255) between the
# engines, split into the part the "real" sensor's noise and wear alone cause (PyBullet's maps rendered clean
# vs as stored) and the part the physics causes (MuJoCo vs PyBullet, both rendered clean).

# %%
gap_rows = ce.gap_table(DATA, DATA, TASKS, max_pairs=MAX_PAIRS)
gap = pd.DataFrame(ce.summarize(gap_rows))
ce.write_csv(gap_rows, FIG / "03_pybullet_gap.csv")
cols = ["task", "pairs", "steps_mujoco", "steps_pybullet", "ee_rmse_precontact_mm", "ee_rmse_mm", "onset_diff_steps",
        "peak_depth_mm_mujoco", "peak_depth_mm_pybullet", "contact_area_mujoco", "contact_area_pybullet",
        "depth_mad_mm", "tactile_rgb_mad_clean", "tactile_rgb_mad_noise_only", "tactile_rgb_mad"]
print(gap[cols].round(3).to_string(index=False))

# %% [markdown]
# The touch probe of notebook 02 (`dtlib.eval.touch_probe`: ridge regression from 11 imprint moments per finger — or
# from the wrist image's pixels — to the in-hand offset) trained on one engine's episodes and tested on the
# other's, beside its held-out error within the test engine and the error of predicting the mean. A probe
# that transfers is a first sign that a policy trained mostly in MuJoCo can read PyBullet's gels.

# %%
probe_rows = ce.transfer_probe(DATA, DATA, TASKS, max_episodes=40)
ce.write_csv(probe_rows, FIG / "03_pybullet_probe_transfer.csv")
probe = pd.DataFrame(probe_rows)
print(probe.pivot_table(index=["task", "target"], columns=["source", "train"],
                        values=["rmse", "rmse_in_domain"]).round(2).to_string())
ce.plot_gap({t: (p[0].arrays, p[1].arrays) for t, p in twin_pairs.items()}, ce.summarize(gap_rows), probe_rows,
            path=FIG / "03_pybullet_gap.png")
plt.show()

# %%
s = gap.set_index("task")
for task in TASKS:
    r = s.loc[task]
    print(f"{task}: flange {r.ee_rmse_precontact_mm:.2f} mm RMS apart before contact, {r.ee_rmse_mm:.1f} mm over "
          f"the episode; onset {r.onset_diff_steps:+.1f} steps (PyBullet − MuJoCo); peak indentation "
          f"{r.peak_depth_mm_mujoco:.2f} vs {r.peak_depth_mm_pybullet:.2f} mm; tactile RGB differs by "
          f"{r.tactile_rgb_mad:.1f}/255 per pixel, {r.tactile_rgb_mad_noise_only:.1f} of it from sensor noise alone")

# %% [markdown]
# How to read these numbers. Before the first contact both engines execute the same plan, and the flanges
# differ only by the arms' position servos (Bullet's velocity motors vs MuJoCo's PD actuators). After contact
# the engines' contacts decide when the expert's insertion phase ends; PyBullet tends to reach the depth sooner,
# so release and retreat come earlier and the RMS over the whole episode measures that shift in time more than
# a different path. The imprint itself (peak depth, contact area) differs by task: the two contact solvers let
# the rigid pad stand-in sink into the object by different amounts. In the tactile images a large share of the
# per-pixel difference is the "real" sensor's noise and wear alone — the part a policy must learn to ignore.
# The probe table says whether what the imprint encodes about the in-hand pose survives the change of engine;
# where the transfer error is far above the in-domain error, a policy trained on MuJoCo alone would misread the
# PyBullet gels, which is what the 20 % "real" share of the hybrid dataset is for.

# %% [markdown]
# ## 2.4 The hybrid dataset
#
# `dtlib.data.hybrid.build_manifest` selects, per task, the largest set with 80 % MuJoCo and 20 % PyBullet episodes
# the folders hold (first episodes in generation order, so smaller sets nest in larger ones). It reads every
# file's attributes first and refuses to mix different schema versions, presets or tactile resolutions, naming
# the files. The manifest is JSON; a sibling `.txt` lists the files for `dtlib.data.dataset.EpisodeDataset`. The paper's
# data-composition figure, for our data:

# %%
manifest = hybrid.load_manifest(manifest_path)
hybrid.plot_composition(manifest, FIG / "03_pybullet_composition.png")
plt.show()
print({t: c for t, c in manifest["counts"].items()})

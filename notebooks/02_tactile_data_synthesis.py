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
# # 02 — Tactile data synthesis: the MuJoCo twin, four tasks, the expert, the dataset
#
# The paper collects 1000 expert demonstrations per task in IsaacSim with a cuRobo expert and
# Taxim-style tactile images (§4.1, App. A). Its simulation table: physics 1/60 s, 2 solver
# substeps, 30 Hz control, at most 300 steps, TPV RGB + wrist RGB + two tactile sensors; its expert:
# privileged, collision-aware, minimum-jerk trajectories of 32 waypoints, IK tolerance 2 mm / 2°,
# actions = 6-D end-effector Δ-pose + gripper; only successful episodes are kept, and an episode with
# any modality missing at any step is dropped.
#
# We do the same on a CPU, in MuJoCo:
#
# 1. the digital twin — a model generated from the Nova 2 DH table, a parallel-jaw gripper with two
#    gel pads, the TPV and wrist cameras with the paper's intrinsics (`dtlib.sim.mjcf`, `dtlib.sim.mujoco_twin`);
# 2. four tasks with nine object variants, randomized poses, frictions, pushes and — what makes touch
#    worth having — a random in-hand grasp (`dtlib.sim.tasks`);
# 3. the privileged expert (`dtlib.sim.expert`) and the rollout that records every modality
#    (`dtlib.sim.rollout`), generated into HDF5 episodes by `dtlib.data.generate`;
# 4. the "touch matters" probe: how well the indentation maps vs the cameras reveal the in-hand pose
#    (`dtlib.eval.touch_probe`).

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import mujoco
import numpy as np
import pandas as pd

from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.data.episode import list_episodes, read_episode
from dtlib.data.generate import ATTEMPTS_CSV, ensure_dataset, read_attempts
from dtlib.eval.touch_probe import dataset_statistics, probe_dataset
from dtlib.figures import sim as sim_figures
from dtlib.sim import mjcf
from dtlib.sim.mujoco_twin import twin_vs_dh
from dtlib.sim.rollout import run_expert_episode
from dtlib.sim.tasks import TASKS, all_variants

preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
sim = preset.sim

# %% [markdown]
# ## 1. The twin
#
# The arm is six bodies, each with a hinge about its own z axis, the next one placed at the standard-DH
# transform $R_z(\theta_{\text{off}})\,T_z(d)\,T_x(a)\,R_x(\alpha)$ of the table — so MuJoCo's joint
# angles *are* the paper's $q$. Each finger slides along the flange's y axis and carries a gel site at
# exactly `dtlib.core.kinematics.sensor_pose(q, side, opening)`. MuJoCo's own poses are compared with our DH
# kinematics at random joint vectors and openings:

# %%
model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf(image_hw=sim.image_hw, tactile_hw=sim.tactile_hw))
agreement = twin_vs_dh(n=200)
pd.Series({"bodies": model.nbody, "geoms": model.ngeom, "cameras": model.ncam, "actuators": model.nu,
           "MuJoCo timestep [s]": model.opt.timestep, "control period [s]": 1 / sim.control_hz,
           **agreement})

# %% [markdown]
# **Where we differ from the paper's table.** The paper's physics step is 1/60 s with 2 substeps
# (1/120 s). With MuJoCo's soft contacts, a friction grasp and fits of 0.4–0.8 mm, 1/120 s is not
# stable here (the expert fails most episodes: the arm's position servo and the grasp contacts ring);
# the twin runs at `SimConfig.mujoco_dt` = 1/240 s, 8 MuJoCo steps per 30 Hz control step, recorded in
# every episode's `physics_dt`. Grasp creep, a known MuJoCo issue (docs/ARCHITECTURE.md §9), is held off with
# elliptic friction cones, `impratio = 10` and noslip iterations; `tests/test_sim_mujoco.py` checks that
# the peg moves less than 0.5 mm in the hand through a whole insertion.
#
# **Tactile sensing.** Each pad's collision box sits 1 mm behind the undeformed gel surface (a rigid
# stand-in for the compliant gel). An orthographic depth camera looks out of each pad and sees only the
# scene and the objects; the indentation is the object's depth below the gel surface, in mm. The shear
# field is the tangential displacement of the object's material points since the contact began
# (the gel sticks to the object). `dtlib.tactile` turns both into GelSight-style images.
#
# ## 2. Four tasks, nine objects
#
# Every episode starts with the object already grasped, at a random offset along the finger, across it
# and tilted about the closing axis (±3 mm, ±3 mm, ±6°). The expert is privileged: it reads the true
# in-hand pose and compensates. A policy will have to read it from touch.

# %%
pd.DataFrame([{"task": v.task, "variant": v.name, "clearance [mm]": 1000 * v.clearance,
               "grip width [mm]": 1000 * v.grip_width, "success test": (
                   f"tilt ≤ {np.degrees(v.insert_depth):.0f}° while pressed, last 30 steps"
                   if v.task == "tool_stabilization" else f"≥ {1000 * v.insert_depth:.0f} mm deep, last 10 steps"),
               "instruction": v.instruction} for v in all_variants()])

# %% [markdown]
# ## 3. The dataset
#
# `ensure_dataset` runs `python -m dtlib generate` for this preset when the episodes are missing
# (`preset.sim.episodes_per_task` successful episodes per task; every attempt is logged in
# `attempts.csv`, so the expert's success rate is read off the log).

# %%
engine_dir = ensure_dataset(PRESET)
attempts = pd.DataFrame([a.__dict__ for a in read_attempts(engine_dir.parent / ATTEMPTS_CSV)])
attempts = attempts[(attempts["preset"] == PRESET) & (attempts["engine"] == "mujoco")]
success = attempts.groupby("task").agg(attempts=("success", "size"), successes=("success", "sum"))
success["expert success"] = success["successes"] / success["attempts"]
success

# %%
episodes = {t: list_episodes(engine_dir / t) for t in TASKS}
samples = {t: read_episode(episodes[t][0]) for t in TASKS}
frames = {t: sim_figures.contact_frame(samples[t].arrays) for t in TASKS}
fig = sim_figures.task_suite_figure([(f"{t}\n{samples[t].attrs['variant']}", samples[t].arrays, frames[t])
                                     for t in TASKS])
fig.savefig(FIG / "02_task_suite.png", dpi=130)

# %% [markdown]
# ### Keyframes, and a failure
#
# Two expert episodes, and one of the *blind* expert — the same expert, but it assumes the nominal
# grasp instead of reading the true in-hand pose, which is what a controller without touch knows.
# With sub-millimetre clearances a few millimetres of unseen in-hand offset are enough to jam.

# %%
blind = None
for seed in range(8):
    arrays, meta = run_expert_episode("peg_in_hole", seed, preset, in_hand_aware=False, keep_failed=True)
    if not meta["success"] and arrays is not None:
        blind = (f"blind expert, seed {seed}:\n{meta['failure_reason'][:40]}", arrays)
        break
rows = [(f"{t} (expert)", samples[t].arrays) for t in ("peg_in_hole", "gear_assembly")]
fig = sim_figures.keyframes_figure(rows + ([blind] if blind else []), n=6)
fig.savefig(FIG / "02_keyframes.png", dpi=130)
print("blind expert failure found:", blind is not None)

# %% [markdown]
# ### Three scales and the projected sensor boxes
#
# HSA (§3.1.1, App. C.2) aligns the tactile tokens with the image tokens inside each sensor's
# projected box: global (TPV), local (wrist), micro (tactile). The boxes are stored per step
# (`obs/box_tpv`, `obs/box_wrist`) from the measured sensor poses via `dtlib.core.camera.sensor_box`.

# %%
t = frames["usb_insert"]
fig = sim_figures.three_scale_figure(samples["usb_insert"].arrays, t)
fig.savefig(FIG / "02_three_scales.png", dpi=130)

# %% [markdown]
# ## 4. Does touch matter? The in-hand probe
#
# A ridge regression predicts the in-hand offset (along the finger, across it, tilt) from one
# observation, on held-out episodes: from 11 geometric moments of each indentation map (`tactile`),
# from the maps' pixels (`tactile_pixels`), and from the raw wrist / TPV pixels at the preset
# resolution. The target of the issue: the tactile error at most a third of the task's clearance,
# and clearly below the camera errors. The mean baseline is what a sensor that sees nothing achieves.
#
# Caveat on the cameras: the expert turns and shifts the flange to put a misgrasped object upright on
# the fit's axis, so after the first steps the wrist camera's view of the table moves with the in-hand
# offset — a camera can "see" the grasp through the arm's posture, not through the object. The second
# table repeats the probe on the first 3 steps of each episode only, before the expert has moved.

# %%
probe = pd.DataFrame(probe_dataset(engine_dir, TASKS, max_episodes=40, stride=8))
start = pd.DataFrame(probe_dataset(engine_dir, TASKS, max_episodes=40, stride=1, first_steps=3))
pd.concat([probe, start]).to_csv(FIG / "02_touch_probe.csv", index=False)
fig = sim_figures.probe_figure(probe)
fig.savefig(FIG / "02_touch_probe.png", dpi=130)
probe.pivot_table(index=["task", "target"], columns="source", values="rmse").round(3)

# %%
start.pivot_table(index=["task", "target"], columns="source", values="rmse").round(3)

# %%
probe[probe["source"] == "tactile"][["task", "target", "rmse", "rmse_mean_baseline", "clearance_mm",
                                     "tactile_within_third", "episodes"]].round(3)

# %% [markdown]
# ## 5. Dataset statistics

# %%
pd.DataFrame(dataset_statistics(engine_dir, TASKS)).round(2)

"""dtlib: the support library of the DreamTacVLA reproduction.

One concept per module (DESIGN §1, §5), in pipeline order:

Geometry (App. C.1–C.3)
- `config`        presets smoke / cpu / paper (DESIGN §3, App. A–B tables)
- `paths`         where data, figures and build outputs live
- `kinematics`    Dobot Nova 2 standard-DH forward kinematics and the fingertip sensor mounts
- `camera`        pinhole cameras, projection, sensor boxes and patch masks
- `verify`        agreement with MuJoCo's kinematics and OpenCV's projection
- `egl`           headless OpenGL hygiene (load triton before Mesa llvmpipe)
- `plots`         calibration drawings (arm, frames, frusta, boxes, tokens)

Data synthesis (§4.1, App. A)
- `tasks`         the four tasks and nine objects, engine-agnostic, and the `SimBackend` interface
- `mjcf`, `sim_mujoco`     the MuJoCo digital twin
- `urdf`, `sim_pybullet`   the PyBullet twin that plays the "real robot"
- `expert`        the privileged expert (minimum-jerk segments, DLS IK, compliant contact phases)
- `rollout`       expert + twin + observations → one episode's arrays
- `tactile`       GelSight-style optics after Taxim, markers, noise and wear (package)
- `shapes`        indentation maps of the task objects
- `episode`       HDF5 episode files: schema, atomic writer, validating reader
- `generate`      parallel, resumable, deterministic dataset generation (`python -m dtlib generate`)
- `hybrid`        the 80 % sim / 20 % "real" manifest (`python -m dtlib hybrid`)
- `cross_engine`  the MuJoCo → PyBullet gap
- `probes`        the "touch matters" probe (in-hand pose from touch vs cameras)
- `sim_figures`   figures of notebook 02
- `data`          the torch Dataset of (observation, action chunk, future tactile frame, boxes)

Learning (§3, App. B–D)
- `vit`           the patch-token ViT shared by the tactile encoder and the world model
- `models`        encoders, ACT CVAE policy, Think–Dream–Act, temporal ensembling, token cache (package)
- `losses`        InfoNCE / HSA, masked ℓ1, KL, L_W, stage totals
- `world_model`, `jepa_data`, `jepa_masks`, `jepa_eval`, `jepa_plots`   V-JEPA-style world model W_φ

Tools
- `notebooks`     jupytext pairing and papermill execution of the numbered notebooks
- `viewer`        3-D scene inspection in viser, with a headless-Chromium screenshot helper (package)
"""

__version__ = "0.1.0"

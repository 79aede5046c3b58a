"""dtlib: the support library of the DreamTacVLA reproduction.

One subpackage per pipeline stage, in the order data flows (docs/ARCHITECTURE.md §1, §2; the contracts
between them are §5 and docs/CONTRACTS.md). A module imports only from its own stage or the ones above it
in this list (import-linter's layers contract in pyproject.toml, `make lint`).

- `core`       presets smoke / cpu / paper (`config`, §3, App. A–B tables), `paths`, Nova 2 DH `kinematics`,
               pinhole `camera`s with sensor boxes and token masks, `se3`, `egl` hygiene, atomic `io`
- `tactile`    GelSight-style optics after Taxim: calibrations, markers, noise and wear, object `shapes`
- `sim`        the four tasks (`tasks`), the MuJoCo twin (`mjcf`, `mujoco_twin`), the PyBullet "real" twin
               (`urdf`, `pybullet_twin`), the privileged `expert`, the per-step `observer`, `rollout`
- `data`       HDF5 `episode` files, dataset `generate`-ion, the 80 / 20 `hybrid` manifest, the policy
               `dataset`, world-model `clips`
- `models`     `vit`, `encoders`, the ACT policy (`act`), Think–Dream–Act (`tda`), `ensembling`, `losses`,
               world-model `masks` and `world_model` W_φ, the frozen-encoder `token_cache`, `batch` dicts
- `policies`   the `Policy` contract (`base`), normalisation (`processor`), the `registry`, the `expert` and
               the Think–Dream–Act variants (`tda`) as policies
- `train`      optimiser `schedules`, `checkpoint` rules, world-model pretraining (`world_model`), the
               frozen-token `latent_forecast`-er, the HSA-only run of notebook 04 (`hsa_alignment`), Stage 1 /
               Stage 2 of the policies (`policy`)
- `eval`       `metrics` (R², ridge, pooling, bootstrap), `verify`, the `touch_probe`, the `cross_engine` gap,
               `attentive_probe`, `finetune_probe`, world-model probes and forecasts (`world_model`),
               `perception_probe`, `closed_loop` trials
- `figures`    matplotlib figures of notebooks 01 (`calibration`), 02 (`sim`) and 05 (`world_model`)
- `viewer`     3-D scene inspection in viser, with a headless-Chromium screenshot helper
- `notebooks`  jupytext pairing and papermill execution of the numbered notebooks
- `cli`        `python -m dtlib <command>`: each command is registered by the module that does the work
"""

__version__ = "0.1.0"

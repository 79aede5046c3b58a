"""dtlib: the support library of the DreamTacVLA reproduction.

One concept per module (DESIGN §1, §5):

- `config`      presets smoke / cpu / paper (DESIGN §3, App. A–B tables)
- `paths`       where data, figures and build outputs live
- `kinematics`  Dobot Nova 2 standard-DH forward kinematics and the fingertip sensor mounts (App. C.1)
- `camera`      pinhole cameras, projection, sensor boxes and patch masks (App. C.2–C.3)
- `notebooks`   jupytext pairing and papermill execution of the numbered notebooks

Further modules (simulation, tactile optics, data, models, losses, world model, viewer) are listed
in the README as they land.
"""

__version__ = "0.1.0"

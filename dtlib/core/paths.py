"""Where things live: the repository root, generated data, figures and build outputs.

The `cpu` and `paper` presets write figures to `figures/` (committed, shown by the README);
`smoke` writes to `build/figures-smoke/` so the tests never overwrite the committed figures.
Data always goes under `data/<preset>/` (gitignored).
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
BUILD = ROOT / "build"


def data_root() -> Path:
    """Root of generated data; `DTLIB_DATA` overrides `data/`."""
    return Path(os.environ.get("DTLIB_DATA", ROOT / "data"))


def data_dir(preset: str) -> Path:
    """Folder holding one preset's datasets and checkpoints (created on demand)."""
    path = data_root() / preset
    path.mkdir(parents=True, exist_ok=True)
    return path


def figures_dir(preset: str) -> Path:
    """Folder a notebook writes its figures to for `preset` (created on demand)."""
    path = BUILD / "figures-smoke" if preset == "smoke" else ROOT / "figures"
    path.mkdir(parents=True, exist_ok=True)
    return path

"""The layers of `dtlib` (docs/ARCHITECTURE.md §1), checked by import-linter's `lint-imports`."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dtlib.core.paths import ROOT

LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(cwd)}
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory) -> Path:
    """A copy of the package and its pyproject, to break on purpose."""
    if not LINT.exists():
        pytest.fail(f"{LINT} is missing: import-linter is a pinned requirement (make setup)")
    root = tmp_path_factory.mktemp("layers")
    shutil.copytree(ROOT / "dtlib", root / "dtlib", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


def test_repository_keeps_its_contracts():
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 kept, 0 broken" in out.stdout


@pytest.mark.parametrize("module, backward", [
    ("dtlib/core/camera.py", "from dtlib.sim import tasks  # noqa"),  # core may not see the simulator
    ("dtlib/models/act.py", "from dtlib.train import schedules  # noqa"),  # models may not see training
    ("dtlib/eval/metrics.py", "from dtlib.eval import world_model  # noqa"),  # a cycle inside eval
])
def test_one_backward_import_breaks_them(tree_copy, module, backward):
    path = tree_copy / module
    original = path.read_text()
    try:
        path.write_text(original + "\n" + backward + "\n")
        out = _lint(tree_copy)
    finally:
        path.write_text(original)
    assert out.returncode != 0
    assert "BROKEN" in out.stdout

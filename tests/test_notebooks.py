"""Every numbered notebook: its pair is in sync, committed without outputs, and it runs on smoke."""

import pytest

from dtlib.core.paths import BUILD
from dtlib.notebooks import list_notebooks, pair_problems, run_notebook

NOTEBOOKS = list_notebooks()


def test_there_are_notebooks():
    assert NOTEBOOKS, "no numbered notebooks found"


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_pair_in_sync(py):
    assert pair_problems(py) == []


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_runs_on_smoke(py):
    out = run_notebook(py, "smoke", BUILD / "executed-smoke")
    assert out.is_file()

"""`python -m dtlib reproduce` (dtlib.notebooks.reproduce): content-keyed stages, the log CSV, streaming."""

import csv
from pathlib import Path

import pytest

import dtlib.core.paths as paths
import dtlib.notebooks as nb


@pytest.fixture
def fake(tmp_path, monkeypatch):
    books = tmp_path / "notebooks"
    books.mkdir()
    for name in ("01_a.py", "02_b.py", "03_c.py"):
        (books / name).write_text(f"# %%\nPRESET = 'cpu'\nprint('{name}')\n")
    ran = []

    def run(py, preset, out_dir=None, env=None, parameters=None, log_output=False):
        ran.append((Path(py).name, log_output))
        out = tmp_path / "build" / f"executed-{preset}" / Path(py).with_suffix(".ipynb").name
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("{}")
        if "boom" in Path(py).read_text():
            raise RuntimeError("cell failed")
        return out

    monkeypatch.setattr(nb, "list_notebooks", lambda folder=books: sorted(books.glob("[0-9][0-9]_*.py")))
    monkeypatch.setattr(nb, "run_notebook", run)
    monkeypatch.setattr(nb, "BUILD", tmp_path / "build")
    monkeypatch.setattr(paths, "figures_dir", lambda preset: tmp_path / "figures")
    (tmp_path / "figures").mkdir()
    return {"books": books, "ran": ran, "log": tmp_path / "figures" / "reproduce.csv"}


def read(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_unchanged_stages_are_skipped_and_an_edited_one_reruns_alone(fake):
    rows = nb.reproduce("cpu")
    assert [r["status"] for r in rows] == ["ran"] * 3 and all(lo for _, lo in fake["ran"])  # streamed
    fake["ran"].clear()
    assert [r["status"] for r in nb.reproduce("cpu")] == ["skipped"] * 3 and fake["ran"] == []
    (fake["books"] / "02_b.py").write_text("# %%\nPRESET = 'cpu'\nprint('edited')\n")
    assert [r["status"] for r in nb.reproduce("cpu")] == ["skipped", "ran", "skipped"]
    assert [n for n, _ in fake["ran"]] == ["02_b.py"]
    assert [r["status"] for r in nb.reproduce("cpu", force=True)] == ["ran"] * 3
    log = read(fake["log"])
    assert len(log) == 12 and set(log[0]) == set(nb.REPRODUCE_LOG_COLUMNS)
    assert all(float(r["wall_s"]) >= 0 for r in log) and {r["preset"] for r in log} == {"cpu"}


def test_a_failed_stage_is_logged_and_runs_again_next_time(fake):
    (fake["books"] / "02_b.py").write_text("# %%\nPRESET = 'cpu'\nboom\n")
    with pytest.raises(RuntimeError, match="cell failed"):
        nb.reproduce("cpu")
    assert [r["status"] for r in read(fake["log"])] == ["ran", "failed"]
    (fake["books"] / "02_b.py").write_text("# %%\nPRESET = 'cpu'\nfixed\n")
    assert [r["status"] for r in nb.reproduce("cpu")] == ["skipped", "ran", "ran"]
    with pytest.raises(ValueError, match="matches no notebook"):
        nb.reproduce("cpu", only=["42"])


def test_the_key_covers_the_notebook_the_preset_and_the_library(fake):
    py = fake["books"] / "01_a.py"
    assert nb.stage_key(py, "cpu") == nb.stage_key(py, "cpu") != nb.stage_key(py, "smoke")
    before = nb.stage_key(py, "cpu")
    py.write_text(py.read_text() + "\n")
    assert nb.stage_key(py, "cpu") != before


def test_a_long_stage_prints_a_heartbeat_until_it_ends():
    import threading

    said, beat = [], threading.Event()

    def out(msg):
        said.append(msg)
        beat.set()

    with nb.heartbeat("05_jepa_pretraining", every=0.01, out=out):
        assert beat.wait(10.0)  # the body outlives a beat (no timing is measured: we wait for the line)
    n = len(said)
    assert said[0].startswith("  … 05_jepa_pretraining: still running, ") and said[0].endswith(" min")
    threading.Event().wait(0.05)
    assert len(said) == n  # nothing after the body ended
    with pytest.raises(ValueError, match="every must be a positive number"):
        with nb.heartbeat("x", every=0):
            pass

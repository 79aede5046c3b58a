"""Hybrid dataset manifests: the ratio per task, nesting, refusal to mix schema versions, the loader, the figure."""

from __future__ import annotations

import json

import h5py
import pytest
from conftest import fake_episode
from hypothesis import given, settings
from hypothesis import strategies as st

from dtlib.data import hybrid
from dtlib.data.episode import write_episode
from dtlib.data.generate import episode_name


def _make(root, engine, task, n, start=0):
    folder = root / engine / task
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + n):
        arrays, attrs = fake_episode(T=2, seed=i, task=task, engine=engine)
        write_episode(folder / episode_name(task, 0, i), arrays, attrs)
    return folder


@pytest.fixture()
def folders(tmp_path):
    sim, real = tmp_path / "sim", tmp_path / "real"
    _make(sim, "mujoco", "peg_in_hole", 8)
    _make(real, "pybullet", "peg_in_hole", 3)
    _make(sim, "mujoco", "usb_insert", 3)
    _make(real, "pybullet", "usb_insert", 5)
    return sim, real


def test_default_ratio_is_80_20_per_task_and_loader_reads_it(folders, tmp_path):
    sim, real = folders
    out = tmp_path / "m" / "hybrid.json"
    m = hybrid.build_manifest(sim, real, out, tasks=("peg_in_hole", "usb_insert"))
    assert m["counts"]["peg_in_hole"] == {"mujoco": 8, "pybullet": 2}  # all 8 sim, and 2 of the 3 real
    assert m["counts"]["usb_insert"] == {"mujoco": 3, "pybullet": 1}  # limited by the 3 sim episodes
    assert json.loads(out.read_text()) == m
    files = hybrid.manifest_files(out)
    assert len(files) == 14 and all(f.is_file() for f in files)
    assert [f.name for f in files[:8]] == [episode_name("peg_in_hole", 0, i) for i in range(8)]
    assert [f.name for f in files[8:10]] == [episode_name("peg_in_hole", 0, i) for i in range(2)]  # first in order
    from dtlib.data.dataset import resolve_files

    assert [p.resolve() for p in resolve_files(out.with_suffix(".txt"))] == files


def test_per_task_count_and_refusal_when_too_few(folders, tmp_path):
    sim, real = folders
    m = hybrid.build_manifest(sim, real, tmp_path / "a.json", per_task=5, tasks=("peg_in_hole",))
    assert m["counts"]["peg_in_hole"] == {"mujoco": 4, "pybullet": 1}
    with pytest.raises(ValueError, match="per_task=20"):
        hybrid.build_manifest(sim, real, tmp_path / "b.json", per_task=20, tasks=("peg_in_hole",))


@settings(max_examples=200, deadline=None)
@given(n_sim=st.integers(0, 60), n_real=st.integers(0, 60), frac=st.floats(0.0, 1.0))
def test_split_counts_respects_availability_and_ratio(n_sim, n_real, frac):
    s, r = hybrid.split_counts(n_sim, n_real, frac)
    assert 0 <= s <= n_sim and 0 <= r <= n_real
    if s + r:
        assert s == round(frac * (s + r))
        bigger = s + r + 1  # maximal: one more episode would break the ratio or the availability
        assert round(frac * bigger) > n_sim or bigger - round(frac * bigger) > n_real


def test_mismatched_schema_versions_are_refused_naming_the_files(folders, tmp_path):
    sim, real = folders
    bad = sorted((real / "pybullet" / "usb_insert").glob("*.h5"))[0]
    with h5py.File(bad, "a") as f:
        f.attrs["schema_version"] = 3
    with pytest.raises(ValueError, match="schema versions") as err:
        hybrid.build_manifest(sim, real, tmp_path / "m.json", tasks=("peg_in_hole", "usb_insert"))
    assert bad.name in str(err.value)
    assert not (tmp_path / "m.json").exists()


def test_engine_attribute_must_match_its_folder(tmp_path):
    sim, real = tmp_path / "sim", tmp_path / "real"
    _make(sim, "mujoco", "peg_in_hole", 2)
    folder = real / "pybullet" / "peg_in_hole"
    folder.mkdir(parents=True)
    arrays, attrs = fake_episode(T=4, task="peg_in_hole", engine="mujoco")
    write_episode(folder / episode_name("peg_in_hole", 0, 0), arrays, attrs)
    with pytest.raises(ValueError, match="has engine 'mujoco'"):
        hybrid.build_manifest(sim, real, tmp_path / "m.json", tasks=("peg_in_hole",))


def test_bad_arguments(folders, tmp_path):
    sim, real = folders
    with pytest.raises(ValueError, match="sim_fraction"):
        hybrid.split_counts(3, 3, 1.5)
    with pytest.raises(ValueError, match=r"\.json"):
        hybrid.build_manifest(sim, real, tmp_path / "m.txt")
    with pytest.raises(ValueError, match="does not exist"):
        hybrid.build_manifest(tmp_path / "nope", real, tmp_path / "m.json")
    with pytest.raises(ValueError, match="no episodes of task 'gear_assembly'"):
        hybrid.build_manifest(sim, real, tmp_path / "m.json", tasks=("gear_assembly",))
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="junk.json"):
        hybrid.load_manifest(tmp_path / "junk.json")


def test_composition_figure_stacks_sim_and_real(folders, tmp_path):
    sim, real = folders
    m = hybrid.build_manifest(sim, real, tmp_path / "m.json", tasks=("peg_in_hole", "usb_insert"))
    fig = hybrid.plot_composition(m, tmp_path / "fig.png")
    ax = fig.axes[0]
    heights = [round(p.get_height()) for p in ax.patches]
    assert heights == [8, 3, 2, 1]  # sim bars, then the real bars stacked on them
    assert (tmp_path / "fig.png").stat().st_size > 1000


def test_cli(folders, tmp_path, capsys):
    from dtlib.__main__ import main

    sim, real = folders
    assert main(["hybrid", "--sim", str(sim), "--real", str(real), "--per-task", "4", "--task", "peg_in_hole",
                 "usb_insert", "--out", str(tmp_path / "h.json")]) == 0
    assert "usb_insert: 3 mujoco + 1 pybullet" in capsys.readouterr().out
    assert hybrid.load_manifest(tmp_path / "h.json")["counts"]["peg_in_hole"] == {"mujoco": 3, "pybullet": 1}

"""dtlib.core.io: a failed write leaves the previous file and no temporary file, a successful one replaces
it, the parent folder is created, and each writer's format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dtlib.core import io


class Boom(RuntimeError):
    pass


def _leftovers(folder):
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name or ".old" in p.name)


def _half_then_raise(tmp):
    tmp.write_bytes(b"half a file")
    raise Boom("killed mid-write")


WRITERS = {
    "write_atomic": lambda path: io.write_atomic(path, lambda tmp: tmp.write_bytes(b"new")),
    "write_text_atomic": lambda path: io.write_text_atomic(path, "new"),
    "write_json_atomic": lambda path: io.write_json_atomic(path, {"new": 1}),
    "save_atomic": lambda path: io.save_atomic({"new": torch.ones(2)}, path),
}


@pytest.mark.parametrize("name", WRITERS)
def test_successful_write_replaces_the_file_and_creates_the_folder(tmp_path, name):
    path = tmp_path / "a" / "b" / "file.out"
    assert not path.parent.exists()
    assert WRITERS[name](path) == path
    first = path.read_bytes()
    path.write_bytes(b"old")
    WRITERS[name](path)
    assert path.read_bytes() == first
    assert _leftovers(tmp_path) == []


def test_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "file.json"
    io.write_json_atomic(path, {"old": 1})
    before = path.read_bytes()
    with pytest.raises(Boom):
        io.write_atomic(path, _half_then_raise)
    with pytest.raises(Boom), io.atomic_path(path) as tmp:
        _half_then_raise(tmp)
    with pytest.raises(TypeError):
        io.write_json_atomic(path, {"not json": object()})
    with pytest.raises(Exception):  # noqa: B017 - whatever torch raises for an object it cannot pickle
        io.save_atomic({"lambda": lambda: 0}, path)
    assert path.read_bytes() == before
    assert _leftovers(tmp_path) == []


def test_failed_first_write_leaves_nothing(tmp_path):
    path = tmp_path / "new" / "file.bin"
    with pytest.raises(Boom):
        io.write_atomic(path, _half_then_raise)
    assert not path.exists() and _leftovers(tmp_path) == []


def test_temporary_name_is_hidden_beside_the_target_with_the_suffix(tmp_path):
    path = tmp_path / "tokens.npy"
    with io.atomic_path(path, suffix=".npy") as tmp:
        assert tmp.parent == path.parent and tmp.name.startswith(".tokens.npy.tmp") and tmp.name.endswith(".npy")
        assert not path.exists()
        np.save(tmp, np.arange(3))  # numpy keeps a name that already ends in .npy
    np.testing.assert_array_equal(np.load(path), np.arange(3))
    assert _leftovers(tmp_path) == []


def test_text_and_json_formats(tmp_path):
    io.write_text_atomic(tmp_path / "t.txt", "é\nz")
    assert (tmp_path / "t.txt").read_bytes() == "é\nz".encode()
    io.write_json_atomic(tmp_path / "j.json", {"a": [1, 2]})
    assert (tmp_path / "j.json").read_text() == json.dumps({"a": [1, 2]}, indent=2) + "\n"
    io.write_json_atomic(tmp_path / "k.json", {"a": 1}, indent=None)
    assert (tmp_path / "k.json").read_text() == '{"a": 1}\n'
    io.save_atomic({"x": torch.arange(3)}, tmp_path / "c.pt")
    assert torch.equal(torch.load(tmp_path / "c.pt")["x"], torch.arange(3))


def test_atomic_folder_replaces_the_folder_as_a_whole(tmp_path):
    folder = tmp_path / "ckpt"
    with io.atomic_folder(folder) as tmp:
        (tmp / "config.json").write_text("1")
        (tmp / "weights.bin").write_bytes(b"w1")
        assert not folder.exists()
    with io.atomic_folder(folder) as tmp:
        (tmp / "config.json").write_text("2")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json"]  # the old weights went with the old folder
    assert (folder / "config.json").read_text() == "2"
    with pytest.raises(Boom), io.atomic_folder(folder) as tmp:
        (tmp / "config.json").write_text("3")
        raise Boom("killed mid-write")
    assert (folder / "config.json").read_text() == "2"
    assert _leftovers(tmp_path) == []

"""The numbered notebooks: jupytext pairing and papermill execution.

Each `notebooks/NN_name.py` (jupytext `py:percent`) is the source; `NN_name.ipynb` is generated
from it without outputs. The first code cell is tagged `parameters` and holds `PRESET = "cpu"`
(papermill's convention); `run_notebook(..., preset="smoke")` injects the smoke preset, and
`run_notebook(..., env={"DTLIB_DATA": folder})` gives the kernel a data root of its own (the notebook tests do).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from dtlib.core.paths import BUILD, NOTEBOOKS, ROOT


def list_notebooks(folder: Path = NOTEBOOKS) -> list[Path]:
    """The numbered py:percent sources in execution order."""
    return sorted(folder.glob("[0-9][0-9]_*.py"))


def _read_py(py_path: Path):
    import jupytext

    nb = jupytext.read(py_path, fmt="py:percent")
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["jupytext"] = {"formats": "ipynb,py:percent"}
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{i:03d}"  # deterministic ids: re-syncing an unchanged notebook changes nothing
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
    return nb


def sync_notebook(py_path: Path) -> Path:
    """Write the `.ipynb` twin of `py_path` (no outputs) and return its path."""
    import nbformat

    py_path = Path(py_path)
    if py_path.suffix != ".py" or not py_path.is_file():
        raise ValueError(f"py_path must be an existing jupytext .py file, got {py_path}")
    out = py_path.with_suffix(".ipynb")
    nbformat.write(_read_py(py_path), out)
    return out


def pair_problems(py_path: Path) -> list[str]:
    """Reasons the pair `py_path` / `.ipynb` is out of sync or not committable (empty if fine)."""
    import nbformat

    py_path = Path(py_path)
    ipynb = py_path.with_suffix(".ipynb")
    if not ipynb.is_file():
        return [f"{ipynb.name} is missing (run `make sync`)"]
    problems = []
    want = _read_py(py_path)
    have = nbformat.read(ipynb, as_version=4)
    if [(c.cell_type, c.source) for c in want.cells] != [(c.cell_type, c.source) for c in have.cells]:
        problems.append(f"{ipynb.name} differs from {py_path.name} (run `make sync`)")
    for cell in have.cells:
        if cell.cell_type == "code" and (cell.get("outputs") or cell.get("execution_count")):
            problems.append(f"{ipynb.name} is committed with outputs")
            break
    code = [c for c in have.cells if c.cell_type == "code"]
    if not code or "parameters" not in code[0].metadata.get("tags", []):
        problems.append(f"{ipynb.name}: the first code cell must be tagged 'parameters'")
    elif 'PRESET = "cpu"' not in code[0].source:
        problems.append(f'{ipynb.name}: the parameters cell must hold PRESET = "cpu"')
    return problems


@contextmanager
def _environment(env: Mapping[str, str]) -> Iterator[None]:
    """`os.environ` with `env` set, restored afterwards: the kernel papermill starts inherits it."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_notebook(py_path: Path, preset: str, out_dir: Path | None = None,
                 env: Mapping[str, str] | None = None, parameters: Mapping[str, object] | None = None,
                 log_output: bool = False) -> Path:
    """Execute one notebook top to bottom with papermill on `preset`; return the executed copy.

    `env`: environment variables set for the notebook's kernel only (e.g. ``{"DTLIB_DATA": folder}``, a data root
    of its own); the caller's environment is restored when the run ends. `parameters`: other names of the
    notebook's `parameters` cell to set (e.g. notebook 07's trial counts). `log_output`: stream every cell's output
    to the ``papermill`` logger and show a progress bar of the cells while it runs.
    """
    import papermill

    py_path = Path(py_path)
    ipynb = py_path.with_suffix(".ipynb")
    if not ipynb.is_file():
        raise ValueError(f"notebook {ipynb} does not exist (run `make sync`)")
    env = dict(env or {})
    if not all(isinstance(k, str) and k and isinstance(v, str) for k, v in env.items()):
        raise ValueError(f"env must map variable names to string values, got {env!r}")
    out_dir = Path(out_dir or BUILD / f"executed-{preset}")
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / ipynb.name
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
    )
    with _environment(env):
        papermill.execute_notebook(
            str(ipynb), str(out), parameters={**dict(parameters or {}), "PRESET": preset}, kernel_name="python3",
            cwd=str(py_path.parent), progress_bar=bool(log_output), log_output=bool(log_output),
        )
    return out


def _cmd_sync(args: argparse.Namespace) -> int:
    for py in list_notebooks():
        print("synced", sync_notebook(py).relative_to(ROOT))
    return 0


def stage_key(py_path: Path, preset: str) -> str:
    """The content key of one `reproduce` stage: SHA-256 over the notebook's source, the preset and every dtlib
    source file. Unchanged inputs: the stage is skipped (the data it built is content-keyed by the library)."""
    h = hashlib.sha256(f"{preset}\n".encode())
    h.update(Path(py_path).read_bytes())
    for f in sorted((ROOT / "dtlib").rglob("*.py")):
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


REPRODUCE_LOG_COLUMNS = ("notebook", "preset", "key", "status", "started", "wall_s")
HEARTBEAT_S = 60.0  # seconds between `reproduce`'s "still running" lines


@contextmanager
def heartbeat(label: str, every: float = HEARTBEAT_S, out=None):
    """While the body runs, print ``"  … <label>: still running, <m> min"`` every `every` seconds from a thread (a
    long cell — pretraining, training — prints nothing of its own through papermill; `out`: the print function)."""
    if not (isinstance(every, (int, float)) and every > 0):
        raise ValueError(f"every must be a positive number of seconds, got {every!r}")
    out = out or (lambda msg: print(msg, flush=True))
    stop, t0 = threading.Event(), time.time()

    def beat() -> None:
        while not stop.wait(every):
            out(f"  … {label}: still running, {(time.time() - t0) / 60:.1f} min")

    thread = threading.Thread(target=beat, name="reproduce-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _append_log(path: Path, row: dict) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, REPRODUCE_LOG_COLUMNS)
        if new:
            w.writeheader()
        w.writerow(row)


def reproduce(preset: str, only: Sequence[str] = (), force: bool = False, log_output: bool = True) -> list[dict]:
    """Run the numbered notebooks in order on `preset`, skipping those whose `stage_key` matches their last
    successful run (`force`: run all). Each stage streams its cells' output and a progress bar of its cells
    (papermill's ``log_output`` / ``progress_bar``), and appends a row (notebook, key, status, wall seconds) to
    ``figures/<preset>/reproduce.csv`` (``figures/reproduce.csv`` for cpu). Returns the rows of this call."""
    from dtlib.core.io import write_json_atomic
    from dtlib.core.paths import figures_dir

    notebooks = [p for p in list_notebooks() if not only or p.name[:2] in only]
    if not notebooks:
        raise ValueError(f"only {list(only)} matches no notebook in {NOTEBOOKS}")
    state_path = BUILD / f"reproduce-{preset}.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    log = figures_dir(preset) / "reproduce.csv"
    rows = []
    for py in notebooks:
        key = stage_key(py, preset)
        row = {"notebook": py.name, "preset": preset, "key": key, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        executed = BUILD / f"executed-{preset}" / py.with_suffix(".ipynb").name
        if not force and state.get(py.name) == key and executed.is_file():
            print(f"skipping {py.name}: unchanged since its last run (key {key})", flush=True)
            row.update(status="skipped", wall_s=0.0)
        else:
            print(f"running {py.name} on preset {preset} ...", flush=True)
            t0 = time.time()
            try:
                with heartbeat(py.stem):
                    run_notebook(py, preset, log_output=log_output)
            except BaseException:
                row.update(status="failed", wall_s=round(time.time() - t0, 1))
                _append_log(log, row)
                raise
            row.update(status="ran", wall_s=round(time.time() - t0, 1))
            state[py.name] = key
            write_json_atomic(state_path, state)
            print(f"  done in {row['wall_s']:.1f} s", flush=True)
        _append_log(log, row)
        rows.append(row)
    return rows


def _cmd_reproduce(args: argparse.Namespace) -> int:
    import logging

    if not args.quiet:  # papermill logs each cell's output at INFO: show it, so long stages can be followed
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        logging.getLogger("papermill").setLevel(logging.INFO)
    try:
        rows = reproduce(args.preset, args.only, force=args.force, log_output=not args.quiet)
    except ValueError as err:
        raise SystemExit(str(err)) from err
    ran = [r for r in rows if r["status"] == "ran"]
    print(f"{len(ran)} notebooks ran, {len(rows) - len(ran)} skipped, {sum(r['wall_s'] for r in rows) / 60:.1f} min")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sync-notebooks", help="regenerate notebooks/*.ipynb from their .py pairs")
    p.set_defaults(func=_cmd_sync)
    p = sub.add_parser("reproduce", help="run every notebook top to bottom on a preset")
    p.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"])
    p.add_argument("--only", nargs="*", default=[], help="notebook numbers, e.g. 01 02")
    p.add_argument("--force", action="store_true", help="run every stage even when its inputs are unchanged")
    p.add_argument("--quiet", action="store_true", help="do not stream the notebooks' output")
    p.set_defaults(func=_cmd_reproduce)

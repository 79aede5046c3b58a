"""The throughput figures of `bench/` as data (issue 18: results generated, not typed).

Every bench script prints ``name: value`` lines; `record` also writes them to ``figures/throughput.csv`` (one row
per bench and metric, with the date, the core count and the 1-minute load average of the run, since the two cores
of this machine are often shared), replacing that bench's earlier rows. `dtlib.eval.readme`'s ``throughput``
block renders the README's table from that file, so the README's speeds are the last bench run's.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from dtlib.core.io import write_text_atomic

COLUMNS = ("bench", "metric", "value", "date", "cores", "load_1min")
FILE = "throughput.csv"


def record(bench: str, metrics: Mapping[str, float], figures: str | os.PathLike = "figures") -> Path:
    """Write `metrics` of `bench` (a script's stem, e.g. ``"generate"``) into ``figures/throughput.csv``."""
    if not bench or "," in bench:
        raise ValueError(f"bench must be a non-empty name without commas, got {bench!r}")
    bad = {k: v for k, v in metrics.items() if not isinstance(v, (int, float)) or "," in k}
    if bad:
        raise ValueError(f"metrics of bench {bench!r} must map comma-free names to numbers, got {bad}")
    path = Path(figures) / FILE
    old = read(path) if path.is_file() else pd.DataFrame(columns=list(COLUMNS))
    new = pd.DataFrame({"bench": bench, "metric": list(metrics), "value": [float(v) for v in metrics.values()],
                        "date": _dt.date.today().isoformat(), "cores": os.cpu_count(),
                        "load_1min": round(os.getloadavg()[0], 2)})
    keep = old[old["bench"] != bench]
    table = pd.concat([keep, new], ignore_index=True) if len(keep) else new
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(path, table.sort_values(["bench", "metric"]).to_csv(index=False))


def read(path: str | os.PathLike) -> pd.DataFrame:
    """``throughput.csv`` as a frame, or a ValueError naming the file and the expected columns."""
    df = pd.read_csv(path)
    if tuple(df.columns) != COLUMNS:
        raise ValueError(f"{path}: expected columns {COLUMNS}, got {tuple(df.columns)}")
    return df


class Report:
    """A bench's figures: ``report(name, value)`` prints ``name: value`` and keeps it; `save` records them."""

    def __init__(self, bench: str, figures: str | os.PathLike = "figures") -> None:
        self.bench, self.figures, self.metrics = bench, figures, {}

    def __call__(self, name: str, value: float, digits: int = 3) -> None:
        print(f"{name}: {value:.{digits}f}" if isinstance(value, float) else f"{name}: {value}", flush=True)
        self.metrics[name] = value

    def save(self) -> Path | None:
        """Record what was reported (nothing when nothing was); prints where."""
        if not self.metrics:
            return None
        path = record(self.bench, self.metrics, self.figures)
        print(f"recorded {len(self.metrics)} figures of bench/{self.bench}.py in {path}")
        return path

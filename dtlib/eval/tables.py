"""The paper's two results tables from closed-loop results CSVs (Table isaacsim_results, Table main_results; §4.2).

MuJoCo plays the paper's simulator and the PyBullet twin its real robot. `success_table` turns
`dtlib.eval.evaluate.summarise` rows into one table per engine:

* rows: policies in the paper's order (`ROW_ORDER`, others after them), each with its inference mode;
* columns: the four tasks and ``average`` (pooled over the tasks' trials, the rate the paper averages);
* cells: ``rate % [Wilson 95 % low–high] n``. The trial count is in every cell: a rate without it is not a
  result.

`paired_table` compares rows on the SAME seeds (`dtlib.eval.stats.mcnemar_exact`, pooled over the tasks). Its
verdict says "A beats B" only where the exact test's p < α, and "no evidence" otherwise. `plot_success_bars` draws the
per-task rates with their intervals; `plot_failures` draws the failure causes (`dtlib.eval.closed_loop.FAILURES`)
of each row.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from dtlib.eval.closed_loop import FAILURES
from dtlib.eval.stats import mcnemar_exact
from dtlib.sim.tasks import TASKS

ROW_ORDER = ("expert", "oracle", "act", "act_tactile", "diffusion", "flow", "hsa_only", "dream_only", "full")
# "diffusion": Diffusion Policy; "flow": π0-style (flow head, no VLM) (dtlib.policies.diffusion, dtlib.policies.flow)
AVERAGE = "average"


def _label(policy: str, inference: str) -> str:
    return policy if inference == "scripted" else f"{policy} ({inference})"


def _with_rows(df: pd.DataFrame) -> pd.DataFrame:
    """A copy of `df` with a ``row`` column: its policy and inference as the tables name them."""
    out = df.copy()
    out["row"] = [_label(p, i) for p, i in zip(out.policy, out.inference, strict=True)]
    return out


def _sort_key(label: str) -> tuple[int, str]:
    name = label.split(" (")[0]
    return (ROW_ORDER.index(name) if name in ROW_ORDER else len(ROW_ORDER), label)


def _check_summary(summary: pd.DataFrame) -> None:
    need = {"engine", "policy", "inference", "task", "successes", "trials", "rate", "ci_low", "ci_high"}
    if not isinstance(summary, pd.DataFrame) or not need <= set(summary.columns):
        raise ValueError(f"summary must be dtlib.eval.evaluate.summarise's table (columns {sorted(need)})")


def success_table(summary: pd.DataFrame, engine: str) -> pd.DataFrame:
    """One engine's table: a row per (policy, inference), a column per task and ``average``, cells
    ``"rate % [low–high] n"`` (empty where a row has no trial of that task)."""
    _check_summary(summary)
    sub = summary[summary.engine == engine]
    if sub.empty:
        raise ValueError(f"summary holds no trial on engine {engine!r} (engines: {sorted(set(summary.engine))})")
    cells: dict[str, dict[str, str]] = {}
    for r in sub.itertuples():
        col = AVERAGE if r.task == "all" else r.task
        cells.setdefault(_label(r.policy, r.inference), {})[col] = (
            f"{100 * r.rate:.0f} % [{100 * r.ci_low:.0f}–{100 * r.ci_high:.0f}] {r.trials}")
    cols = [t for t in TASKS if any(t in c for c in cells.values())] + [AVERAGE]
    rows = sorted(cells, key=_sort_key)
    return pd.DataFrame([[cells[r].get(c, "") for c in cols] for r in rows], index=pd.Index(rows, name="policy"),
                        columns=cols)


def paired_table(results: pd.DataFrame, engine: str, pairs: Sequence[tuple[str, str]],
                 alpha: float = 0.05) -> pd.DataFrame:
    """Exact McNemar tests of row A against row B on the seeds both ran on `engine` (pooled over tasks). Rows are
    named like `success_table`'s (``"full (chunk)"``; ``"expert"``)."""
    need = {"engine", "policy", "inference", "task", "seed", "success"}
    if not isinstance(results, pd.DataFrame) or not need <= set(results.columns):
        raise ValueError(f"results must be the rows of a results CSV (columns {sorted(need)})")
    sub = _with_rows(results[results.engine == engine])
    out = []
    for a, b in pairs:
        for name in (a, b):
            if name not in set(sub.row):
                raise ValueError(f"pairs name {name!r}, which has no trial on {engine!r} "
                                 f"(rows: {sorted(set(sub.row))})")
        wide = sub[sub.row.isin([a, b])].pivot_table(index=["task", "seed"], columns="row", values="success",
                                                     aggfunc="first").dropna()
        if wide.empty:
            raise ValueError(f"{a!r} and {b!r} share no seed on {engine!r}: a paired test needs the same seeds")
        test = mcnemar_exact(wide[a].astype(bool).to_numpy(), wide[b].astype(bool).to_numpy())
        verdict = (f"{a} beats {b}" if test.pvalue < alpha and test.a_only > test.b_only else
                   f"{b} beats {a}" if test.pvalue < alpha else "no evidence of a difference")
        out.append({"engine": engine, "a": a, "b": b, "n_paired": len(wide), "a_successes": int(wide[a].sum()),
                    "b_successes": int(wide[b].sum()), "a_only": test.a_only, "b_only": test.b_only,
                    "p_value": test.pvalue, "verdict": verdict})
    return pd.DataFrame(out)


def plot_success_bars(summary: pd.DataFrame, engine: str):
    """Per task (and pooled), a bar per row with its Wilson 95 % interval."""
    import matplotlib.pyplot as plt

    _check_summary(summary)
    sub = _with_rows(summary[summary.engine == engine])
    if sub.empty:
        raise ValueError(f"summary holds no trial on engine {engine!r}")
    rows = sorted(set(sub.row), key=_sort_key)
    tasks = [t for t in TASKS if t in set(sub.task)] + ["all"]
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(1.6 * len(tasks) + 2.5, 3.6))
    for k, row in enumerate(rows):
        r = sub[sub.row == row].set_index("task").reindex(tasks)
        x = np.arange(len(tasks)) + (k - (len(rows) - 1) / 2) * width
        err = np.vstack([r.rate - r.ci_low, r.ci_high - r.rate]) * 100
        ax.bar(x, r.rate * 100, width, yerr=err, capsize=2, label=row, color=f"C{k}")
    ax.set_xticks(np.arange(len(tasks)), [t.replace("_", " ") if t != "all" else "pooled" for t in tasks], fontsize=8)
    ax.set(ylabel="success % (Wilson 95 %)", ylim=(0, 105), title=f"{engine}: closed-loop success")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig


def plot_failures(summary: pd.DataFrame, engine: str):
    """Stacked bars: the pooled trials of each row split into successes and each failure cause."""
    import matplotlib.pyplot as plt

    _check_summary(summary)
    sub = _with_rows(summary[(summary.engine == engine) & (summary.task == "all")])
    if sub.empty:
        raise ValueError(f"summary holds no trial on engine {engine!r}")
    sub = sub.set_index("row").loc[sorted(sub.row, key=_sort_key)]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(sub) + 1.2))
    left = np.zeros(len(sub))
    for k, part in enumerate(("successes", *FAILURES)):
        if part not in sub:
            continue
        share = sub[part].to_numpy(float) / sub.trials.to_numpy(float)
        ax.barh(np.arange(len(sub)), share * 100, left=left, label=part, color="C2" if k == 0 else f"C{k + 2}")
        left += share * 100
    ax.set_yticks(np.arange(len(sub)), list(sub.index), fontsize=8)
    ax.invert_yaxis()
    ax.set(xlabel="% of trials", xlim=(0, 100), title=f"{engine}: outcome of every trial")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig

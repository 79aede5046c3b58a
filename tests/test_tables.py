"""dtlib.eval.tables: the results tables against hand counts, the paired test against scipy, bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binomtest

from dtlib.eval import evaluate as E
from dtlib.eval import tables as T


def rows():
    rng = np.random.default_rng(0)
    out = []
    for policy, inference, p in (("full", "chunk", 0.8), ("expert", "scripted", 0.95), ("act", "chunk", 0.3)):
        for task in ("peg_in_hole", "usb_insert"):
            for i in range(20):
                ok = bool(rng.random() < p)
                out.append({"engine": "mujoco", "task": task, "policy": policy, "checkpoint": "",
                            "inference": inference, "preset": "cpu", "base_seed": 0, "trial": i,
                            "seed": 1000 * (task == "usb_insert") + i,
                            "success": ok, "steps": 10, "failure": "" if ok else "timeout", "wall_s": 1.0})
    return pd.DataFrame(out)


def test_table_cells_are_the_counts_and_rows_follow_the_paper():
    df = rows()
    table = T.success_table(E.summarise(df), "mujoco")
    assert list(table.index) == ["expert", "act (chunk)", "full (chunk)"]
    assert list(table.columns) == ["peg_in_hole", "usb_insert", "average"]
    k = int(df[(df.policy == "act") & (df.task == "usb_insert")].success.sum())
    lo, hi = E.wilson(k, 20)
    assert table.loc["act (chunk)", "usb_insert"] == f"{100 * k / 20:.0f} % [{100 * lo:.0f}–{100 * hi:.0f}] 20"
    assert table.loc["full (chunk)", "average"].endswith(" 40")


def test_paired_verdicts_follow_the_exact_test():
    df = rows()
    got = T.paired_table(df, "mujoco", [("full (chunk)", "act (chunk)"), ("expert", "full (chunk)")]).set_index("a")
    a = df[df.policy == "full"].set_index(["task", "seed"]).success
    b = df[df.policy == "act"].set_index(["task", "seed"]).success.reindex(a.index)
    a_only, b_only = int((a & ~b).sum()), int((~a & b).sum())
    p = binomtest(a_only, a_only + b_only, 0.5).pvalue
    r = got.loc["full (chunk)"]
    assert (r.a_only, r.b_only, r.n_paired) == (a_only, b_only, 40) and r.p_value == pytest.approx(p)
    assert r.verdict == ("full (chunk) beats act (chunk)" if p < 0.05 and a_only > b_only else
                         "no evidence of a difference")
    with pytest.raises(ValueError, match="has no trial"):
        T.paired_table(df, "mujoco", [("full (chunk)", "pi0")])


def test_bad_input_and_the_figures():
    df = rows()
    summary = E.summarise(df)
    with pytest.raises(ValueError, match="no trial on engine"):
        T.success_table(summary, "pybullet")
    with pytest.raises(ValueError, match="summarise"):
        T.success_table(df[["engine"]], "mujoco")
    assert T.plot_success_bars(summary, "mujoco").axes and T.plot_failures(summary, "mujoco").axes

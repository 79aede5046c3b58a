"""Statistics of closed-loop success rates (§4.2–4.3, App. E; docs/ARCHITECTURE.md §10).

The paper reports success over 100 trials per task as mean ± std over 3 runs, with spreads as small as
±0.2 %. A rate over n Bernoulli trials cannot be that precise: its standard deviation is
√(p(1 − p)/n) (`binomial_floor`), about 2 points at p = 0.95 and n = 100. So every rate we report carries its
Wilson 95 % interval (`wilson`, from `scipy.stats.binomtest`), rates over tasks are pooled as successes over
trials (`pooled`), and two policies evaluated on the **same seeds** are compared with the exact McNemar test
(`mcnemar_exact`: a two-sided binomial test of the discordant pairs, the seeds where exactly one succeeded,
against 1/2). `beats(a, b)` says "A beats B" only when that test rejects at `alpha` and A won more of the
discordant pairs; otherwise the difference is not resolved by these trials.

A leaf of `dtlib.eval`: it imports no sibling, so every table (`evaluate`, `expert_study`) can use it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest


def _count(k: int, n: int) -> tuple[int, int]:
    """(k, n) as ints with 0 ≤ k ≤ n, n ≥ 1; ValueError naming them otherwise."""
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in (k, n)) or not 0 <= k <= n or n < 1:
        raise ValueError(f"k and n must be integers with 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}")
    return int(k), int(n)


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson interval (default 95 %) of `k` successes in `n` trials (`scipy.stats.binomtest(...).proportion_ci`)."""
    k, n = _count(k, n)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


@dataclass(frozen=True)
class Rate:
    """A success rate with its Wilson interval."""

    successes: int  # trials that succeeded
    trials: int  # trials run
    rate: float  # successes / trials
    ci_low: float  # Wilson 95 % lower bound
    ci_high: float  # Wilson 95 % upper bound


def rate(k: int, n: int) -> Rate:
    """`k` of `n` as a `Rate` (rate and Wilson 95 % interval)."""
    k, n = _count(k, n)
    return Rate(k, n, k / n, *wilson(k, n))


def pooled(successes: Sequence[int], trials: Sequence[int]) -> Rate:
    """The pooled rate of several groups (e.g. the four tasks): Σ successes / Σ trials, with its Wilson interval.

    Pooling counts every trial once, so a task with more trials weighs more; with equal trials per task it is the
    mean of the per-task rates."""
    ks, ns = list(successes), list(trials)
    if len(ks) != len(ns) or not ks:
        raise ValueError(f"successes and trials must be equally long and non-empty, got {len(ks)} and {len(ns)}")
    for k, n in zip(ks, ns, strict=True):
        _count(k, n)
    return rate(int(sum(ks)), int(sum(ns)))


def binomial_floor(p: float, n: int) -> float:
    """The standard deviation √(p(1 − p)/n) of a success rate over `n` trials at true rate `p`: the least spread
    that a run of n trials can show (the paper's ±0.2 % at n = 100 lies below it unless p is within 4·10⁻⁴ of 0
    or 1)."""
    if not (isinstance(p, (int, float, np.floating)) and 0.0 <= float(p) <= 1.0):
        raise ValueError(f"p must be a rate in [0, 1], got {p!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1 (trials), got {n!r}")
    return math.sqrt(float(p) * (1.0 - float(p)) / int(n))


@dataclass(frozen=True)
class McNemar:
    """The exact McNemar test of two policies on the same seeds."""

    a_only: int  # seeds where A succeeded and B failed
    b_only: int  # seeds where B succeeded and A failed
    both: int  # seeds where both succeeded
    neither: int  # seeds where both failed
    pvalue: float  # two-sided exact binomial p-value of a_only out of a_only + b_only against 1/2 (1 with none)

    @property
    def discordant(self) -> int:
        return self.a_only + self.b_only


def _outcomes(x: Sequence[bool] | np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim == 1 and a.size == 0:
        return a.astype(bool)
    if a.ndim != 1 or a.dtype.kind not in "bui" or (a.dtype.kind in "ui" and not np.isin(a, (0, 1)).all()):
        raise ValueError(f"{name} must be a 1-D sequence of booleans (one per seed), got {a.dtype} of shape {a.shape}")
    return a.astype(bool)


def mcnemar_exact(a_success: Sequence[bool] | np.ndarray, b_success: Sequence[bool] | np.ndarray) -> McNemar:
    """Exact McNemar test of paired outcomes: ``a_success[i]`` and ``b_success[i]`` are two policies' results on
    the same seed i. Only the discordant seeds carry information; under "equally good" each is A's with
    probability 1/2, so the p-value is `scipy.stats.binomtest(a_only, a_only + b_only, 0.5)` (two-sided)."""
    a, b = _outcomes(a_success, "a_success"), _outcomes(b_success, "b_success")
    if a.shape != b.shape or not len(a):
        raise ValueError(f"a_success and b_success must pair the same non-empty seeds, got {len(a)} and {len(b)}")
    a_only, b_only = int((a & ~b).sum()), int((~a & b).sum())
    both, neither = int((a & b).sum()), int((~a & ~b).sum())
    m = a_only + b_only
    p = 1.0 if m == 0 else float(binomtest(a_only, m, 0.5, alternative="two-sided").pvalue)
    return McNemar(a_only, b_only, both, neither, min(1.0, p))


def beats(a_success: Sequence[bool] | np.ndarray, b_success: Sequence[bool] | np.ndarray,
          alpha: float = 0.05) -> bool:
    """Whether A beats B on these paired seeds: the exact McNemar test rejects "equally good" at `alpha` and A won
    more discordant seeds. False means "not shown" (B may be better, or the trials cannot tell)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    test = mcnemar_exact(a_success, b_success)
    return test.pvalue < alpha and test.a_only > test.b_only

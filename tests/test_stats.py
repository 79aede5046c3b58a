"""dtlib.eval.stats against independent references: the Wilson interval's closed form, pooled counts by hand, the
exact McNemar p-value by brute-force enumeration of the discordant pairs' sign flips (and scipy directly), and the
binomial floor as the exact standard deviation of k/n summed over the binomial pmf."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from dtlib.eval.stats import Rate, beats, binomial_floor, mcnemar_exact, pooled, rate, wilson

Z95 = 1.959963984540054  # the 97.5 % normal quantile


def closed_form_wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k, n", [(0, 5), (7, 20), (50, 100), (95, 100), (100, 100), (1, 1)])
def test_wilson_matches_the_closed_form(k, n):
    assert wilson(k, n) == pytest.approx(closed_form_wilson(k, n), abs=1e-9)


def test_wilson_at_n50_is_about_13_points_near_one_half():
    lo, hi = wilson(25, 50)
    assert (hi - lo) / 2 == pytest.approx(0.13, abs=0.005)  # ARCHITECTURE §10


def test_expert_study_uses_the_same_wilson():
    from dtlib.eval import expert_study

    assert expert_study.wilson is wilson


def test_rate_and_pooled_count_every_trial_once():
    assert rate(3, 4) == Rate(3, 4, 0.75, *wilson(3, 4))
    p = pooled([3, 10, 0], [4, 20, 5])
    assert (p.successes, p.trials, p.rate) == (13, 29, 13 / 29)
    assert (p.ci_low, p.ci_high) == pytest.approx(closed_form_wilson(13, 29))
    equal = pooled([2, 4, 6], [10, 10, 10])
    assert equal.rate == pytest.approx(np.mean([0.2, 0.4, 0.6]))


@pytest.mark.parametrize("args, match", [((5, 4), "0 <= k <= n"), ((-1, 4), "0 <= k <= n"), ((0, 0), "n >= 1"),
                                         ((1.5, 4), "integers"), ((True, 4), "integers")])
def test_bad_counts_are_refused(args, match):
    with pytest.raises(ValueError, match=match):
        wilson(*args)
    with pytest.raises(ValueError, match=match):
        rate(*args)


def test_pooled_refuses_ragged_or_empty_input():
    with pytest.raises(ValueError, match="equally long and non-empty"):
        pooled([1, 2], [3])
    with pytest.raises(ValueError, match="equally long and non-empty"):
        pooled([], [])
    with pytest.raises(ValueError, match="0 <= k <= n"):
        pooled([4], [3])


def brute_force_mcnemar_p(a_only: int, b_only: int) -> float:
    """Two-sided exact p under H0 by enumerating every assignment of the discordant pairs to A or B (each 1/2):
    the probability of a split at most as likely as the observed one (scipy's two-sided rule)."""
    m = a_only + b_only
    if m == 0:
        return 1.0
    counts = [0] * (m + 1)
    for signs in itertools.product((0, 1), repeat=m):
        counts[sum(signs)] += 1
    observed = counts[a_only]
    return sum(c for c in counts if c <= observed * (1 + 1e-7)) / 2 ** m


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=24))
def test_mcnemar_matches_enumeration_and_scipy(pairs):
    a = [p[0] for p in pairs]
    b = [p[1] for p in pairs]
    test = mcnemar_exact(a, b)
    a_only = sum(x and not y for x, y in pairs)
    b_only = sum(y and not x for x, y in pairs)
    assert (test.a_only, test.b_only) == (a_only, b_only)
    assert test.both == sum(x and y for x, y in pairs) and test.neither == sum(not x and not y for x, y in pairs)
    assert test.discordant == a_only + b_only
    if a_only + b_only <= 14:
        assert test.pvalue == pytest.approx(brute_force_mcnemar_p(a_only, b_only), abs=1e-12)
    if a_only + b_only:
        assert test.pvalue == pytest.approx(binomtest(a_only, a_only + b_only, 0.5).pvalue)
    assert mcnemar_exact(b, a).pvalue == pytest.approx(test.pvalue)  # symmetric


def test_mcnemar_closed_form_examples():
    # 10 discordant pairs all won by A: p = 2 · 2⁻¹⁰
    a = [True] * 10 + [True] * 5 + [False] * 5
    b = [False] * 10 + [True] * 5 + [False] * 5
    test = mcnemar_exact(a, b)
    assert (test.a_only, test.b_only, test.both, test.neither) == (10, 0, 5, 5)
    assert test.pvalue == pytest.approx(2 / 2 ** 10)
    assert mcnemar_exact([True, False], [True, False]).pvalue == 1.0  # no discordant seed
    # 6 : 2 — p = 2 · (C(8,0) + C(8,1) + C(8,2)) / 2⁸ = 74 / 256
    a = [True] * 6 + [False] * 2
    b = [False] * 6 + [True] * 2
    assert mcnemar_exact(a, b).pvalue == pytest.approx(74 / 256)


def test_beats_only_when_the_test_says_so():
    a = [True] * 10 + [False] * 10
    b = [False] * 10 + [False] * 10
    assert beats(a, b) and not beats(b, a)  # 10 : 0, p ≈ 0.002
    six_two_a, six_two_b = [True] * 6 + [False] * 2, [False] * 6 + [True] * 2
    assert not beats(six_two_a, six_two_b)  # 75 % vs 25 % on these seeds, yet p = 0.29
    same = [True, False, True]
    assert not beats(same, same)
    assert beats(a, b, alpha=0.01) and not beats(a[:6] + a[10:14], b[:6] + b[10:14], alpha=0.01)  # 6 : 0, p 0.03
    with pytest.raises(ValueError, match="alpha must lie in"):
        beats(a, b, alpha=1.5)


def test_mcnemar_refuses_unpaired_or_non_boolean_input():
    with pytest.raises(ValueError, match="pair the same non-empty seeds"):
        mcnemar_exact([True, False], [True])
    with pytest.raises(ValueError, match="pair the same non-empty seeds"):
        mcnemar_exact([], [])
    with pytest.raises(ValueError, match="a_success must be a 1-D sequence of booleans"):
        mcnemar_exact([0.5, 1.0], [True, False])
    with pytest.raises(ValueError, match="b_success must be a 1-D sequence of booleans"):
        mcnemar_exact([1, 0], [2, 0])
    assert mcnemar_exact(np.array([1, 0]), np.array([0, 0])).a_only == 1  # 0 / 1 integers are outcomes


@pytest.mark.parametrize("p, n", [(0.5, 100), (0.95, 100), (0.9, 37), (0.0, 10), (1.0, 10)])
def test_binomial_floor_is_the_exact_std_of_a_rate(p, n):
    ks = np.arange(n + 1)
    pmf = np.array([math.comb(n, int(k)) * p ** k * (1 - p) ** (n - k) for k in ks])
    std = math.sqrt(float((pmf * (ks / n - p) ** 2).sum()))
    assert binomial_floor(p, n) == pytest.approx(std, abs=1e-12)


def test_the_papers_spread_is_below_the_floor():
    assert binomial_floor(0.95, 100) == pytest.approx(0.0218, abs=1e-4)  # ≈ ±2 points, the paper reports ±0.2
    assert binomial_floor(0.95, 100) > 0.002
    with pytest.raises(ValueError, match="p must be a rate in"):
        binomial_floor(1.2, 100)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        binomial_floor(0.5, 0)

"""The expert acting on an inexact fixture estimate, and the command lines of the two learnability probes."""

import pytest

from dtlib.cli import main
from dtlib.eval.expert_study import expert_study, wilson


def test_exact_estimate_reproduces_the_dataset_expert():
    table = expert_study([0.0], trials=2, tasks=["usb_insert"], preset="smoke", progress=False)
    row = table.iloc[0]
    assert (row.successes, row.trials, row.failures) == (2, 2, "")
    assert (row.ci_low, row.ci_high) == pytest.approx(wilson(2, 2))


def test_wilson_interval_matches_the_closed_form():
    k, n, z = 7, 20, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    assert wilson(k, n) == pytest.approx((centre - half, centre + half), abs=1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError, match="trials must be >= 1"):
        expert_study([0.0], trials=0, preset="smoke")
    with pytest.raises(ValueError, match="fixture_sigma_mm must be a finite number >= 0"):
        expert_study([-1.0], trials=1, preset="smoke", progress=False)
    with pytest.raises(SystemExit):
        main(["perception-probe"])  # --data is required

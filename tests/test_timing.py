"""Timing figures in constant memory (harness/timing.py) against numpy's exact percentiles."""

import math

import numpy as np
import pytest

from harness.timing import RESOLUTION, SuccessiveDifferences, TimingFigures


@pytest.mark.parametrize("scale", [2e-5, 1e-3, 0.5])
def test_quantiles_match_numpy_within_the_bin_resolution(scale):
    values = np.random.default_rng(7).lognormal(0.0, 1.0, 20_000) * scale * np.where(np.arange(20_000) % 3, 1, -1)
    figures = TimingFigures()
    for value in values:
        figures.add(float(value))
    exact = np.abs(values) * 1e3
    out = figures.figures()
    assert out["count"] == len(values) and out["max"] == pytest.approx(exact.max(), rel=1e-12)
    for key, q in (("p50", 50), ("p99", 99)):
        assert out[key] == pytest.approx(np.percentile(exact, q), rel=RESOLUTION)


def test_non_finite_values_are_left_out_and_an_empty_record_has_no_figures():
    figures = TimingFigures()
    assert figures.figures() is None
    for value in (math.nan, math.inf, -math.inf):
        figures.add(value)
    assert figures.figures() is None
    figures.add(-0.002)
    assert figures.figures() == {"p50": pytest.approx(2.0, rel=RESOLUTION), "p99": pytest.approx(2.0, rel=RESOLUTION),
                                 "max": pytest.approx(2.0), "count": 1}


def test_magnitudes_below_a_microsecond_count_as_zero_and_huge_ones_keep_their_max():
    figures = TimingFigures()
    for value in (0.0, 1e-9, 3e-7):
        figures.add(value)
    figures.add(1e6)  # beyond the last bin: counted there, its max exact
    out = figures.figures()
    assert out["p50"] == 0.0 and out["max"] == 1e9 and out["count"] == 4
    assert out["p99"] <= out["max"]



def test_successive_differences_count_each_step_from_the_one_before(rng):
    values = np.cumsum(rng.normal(0.0, 1e-3, 500))
    jitter = SuccessiveDifferences()
    for value in values:
        jitter.follow(float(value))
    steps = np.abs(np.diff(values)) * 1e3
    assert jitter.count == len(values) - 1  # the first value has nothing before it
    assert jitter.figures()["max"] == pytest.approx(steps.max(), rel=1e-12)
    assert jitter.figures()["p50"] == pytest.approx(np.median(steps), rel=2 * RESOLUTION)

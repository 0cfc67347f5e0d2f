"""AgeHistogram (the simulator's setpoint-age statistics in fixed memory): its percentiles are numpy's
inverted-CDF percentiles over the raw samples to half a bin, for a known distribution and for the
tick-quantised ages a lockstep run produces."""

from __future__ import annotations

import numpy as np

from simulator.runner import AgeHistogram


def test_percentiles_match_numpy_within_half_a_bin():
    rng = np.random.default_rng(3)
    ages_s = rng.exponential(0.008, 200_000)  # p50 = 8 ms ln 2 = 5.545 ms, p99 = 8 ms ln 100 = 36.84 ms
    h = AgeHistogram()
    for chunk in np.array_split(ages_s, 1000):
        h.add(chunk)
    s = h.summary_ms()
    assert s is not None and s["samples"] == ages_s.size
    for q in (50, 99):
        assert abs(s[f"p{q}"] - np.percentile(ages_s, q, method="inverted_cdf") * 1e3) <= 0.0051
    assert abs(s["p50"] - 8.0 * np.log(2)) < 0.1 and abs(s["p99"] - 8.0 * np.log(100)) < 0.6
    assert s["max"] == round(float(ages_s.max()) * 1e3, 2)


def test_quantised_ages_exactly_and_out_of_range_ones():
    h = AgeHistogram()
    assert h.summary_ms() is None
    ages_s = np.array([0.002, 0.002, 0.004, 0.020, 0.018, 0.006] * 50)  # whole 2-ms physics steps
    h.add(ages_s)
    s = h.summary_ms()
    assert s is not None
    assert (s["p50"], s["p99"]) == (4.0, 20.0) == tuple(np.percentile(ages_s * 1e3, [50, 99], method="inverted_cdf"))
    h.add(np.array([5.0, np.inf]))  # beyond the last bin (a drone that never sent one): counted there, max kept
    s = h.summary_ms()
    assert s is not None and s["samples"] == 302 and s["max"] == float("inf")
    assert s["p50"] == 6.0  # rank 151 of 302: the first 6-ms sample

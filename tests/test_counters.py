"""The loop's counters (hil.runtime.counters)."""

import numpy as np

from hil.runtime.counters import LatencyHistogram


def test_latency_histogram_quantiles_within_one_bin_of_the_exact_ones():
    # the loop's turnaround histogram (hil.runtime.counters): log bins of 10^(1/48) (~4.9 %), max exact;
    # the oracle is numpy's quantile of the same durations
    rng = np.random.default_rng(3)
    durations = np.exp(rng.normal(np.log(400e-6), 0.8, 20000))  # log-normal around 0.4 ms
    h = LatencyHistogram()
    for d in durations:
        h.add(float(d))
    assert h.count == durations.size and h.max_s == durations.max()
    step = 10 ** (1 / LatencyHistogram.BINS_PER_DECADE)
    for q in (0.5, 0.99):
        exact = float(np.quantile(durations, q))
        assert exact <= h.quantile_s(q) <= exact * step
    assert LatencyHistogram().quantile_s(0.5) is None

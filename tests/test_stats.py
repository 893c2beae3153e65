"""PES statistics against independent computations on synthetic records."""

import numpy as np
import pytest

from hil.algorithms.stats import (
    RevolutionAccumulator,
    harmonic_amplitudes,
    nonrepeatable,
    pes_stats,
    repeatable,
    three_sigma_pct,
)
from hil.core import ParameterError

N = 120
SECTOR = np.arange(N)


def _rro(a1: float, a3: float) -> np.ndarray:
    return a1 * np.cos(2 * np.pi * SECTOR / N) + a3 * np.sin(2 * np.pi * 3 * SECTOR / N + 0.7)


def test_split_recovers_known_rro_and_noise():
    rng = np.random.default_rng(1)
    a1, a3, sigma, m = 0.05, 0.02, 0.01, 50
    x = 0.003 + _rro(a1, a3) + sigma * rng.standard_normal((m, N))
    s = pes_stats(x)
    # the std over a whole period of a cos + b sin(3..) is sqrt((a^2 + b^2) / 2)
    rro_true = 300 * np.sqrt((a1**2 + a3**2) / 2)
    assert s["rro_3sigma_pct"] == pytest.approx(rro_true, rel=0.01)
    # pooled estimate with N (M - 1) = 5880 degrees of freedom: relative std of sigma ~ 0.9 %
    assert s["nrro_3sigma_pct"] == pytest.approx(300 * sigma, rel=0.03)
    # independent: mean over sectors of the per-sector sample variance (ddof=1)
    assert s["nrro_3sigma_pct"] == pytest.approx(300 * np.sqrt(np.var(x, axis=0, ddof=1).mean()), rel=1e-12)
    assert s["pes_3sigma_pct"] == pytest.approx(300 * np.std(x.ravel()), rel=1e-12)
    assert s["pes_3sigma_pct"] == pytest.approx(300 * np.sqrt((a1**2 + a3**2) / 2 + sigma**2), rel=0.01)
    assert s["max_abs_pes_pct"] == pytest.approx(100 * np.abs(x).max(), rel=1e-12)
    np.testing.assert_allclose(repeatable(x), x.sum(axis=0) / m, rtol=1e-12)
    np.testing.assert_allclose(nonrepeatable(x) + repeatable(x), x, atol=1e-15)
    assert three_sigma_pct(np.array([-1.0, 1.0])) == pytest.approx(300.0)


def test_finite_m_correction_is_unbiased():
    # RRO as large as NRRO/sqrt(M) matters: with M = 4 the uncorrected per-sector-mean variance
    # is about 2x the true RRO variance (sigma^2/M (N-1)/N added); the corrected one averages to it
    rng = np.random.default_rng(2)
    a, sigma, m, trials = 0.005 * np.sqrt(2), 0.01, 4, 300
    rro_var = a**2 / 2
    corrected, naive = [], []
    for _ in range(trials):
        x = a * np.cos(2 * np.pi * 5 * SECTOR / N) + sigma * rng.standard_normal((m, N))
        corrected.append((pes_stats(x)["rro_3sigma_pct"] / 300) ** 2)
        naive.append(np.var(x.mean(axis=0)))
    # per-trial std of var(mean) ~ sqrt(2/N) * 5e-5 = 6.5e-6; over 300 trials ~ 3.7e-7 (1.5 %)
    assert np.mean(corrected) == pytest.approx(rro_var, rel=0.06)
    assert np.mean(naive) > 1.8 * rro_var


def test_single_revolution_cannot_split():
    s = pes_stats(_rro(0.05, 0.0)[None, :])
    assert np.isnan(s["rro_3sigma_pct"]) and np.isnan(s["nrro_3sigma_pct"])
    assert s["pes_3sigma_pct"] == pytest.approx(300 * 0.05 / np.sqrt(2), rel=1e-12)
    with pytest.raises(ParameterError, match="pes_revs.shape"):
        pes_stats(np.zeros(N))


def test_harmonic_amplitudes_of_known_sinusoids():
    x = (0.01 + 0.04 * np.cos(2 * np.pi * SECTOR / N + 0.3) + 0.002 * np.sin(2 * np.pi * 17 * SECTOR / N)
         + 0.001 * np.cos(np.pi * SECTOR))  # harmonic N/2 (Nyquist), phase 0
    amp = harmonic_amplitudes(x, N // 2)
    expected = np.zeros(N // 2 + 1)
    expected[[0, 1, 17, N // 2]] = [1.0, 4.0, 0.2, 0.1]  # percent of track
    np.testing.assert_allclose(amp, expected, atol=1e-12)
    rng = np.random.default_rng(3)
    revs = x + 0.01 * rng.standard_normal((8, N))
    np.testing.assert_allclose(harmonic_amplitudes(revs, 20), harmonic_amplitudes(revs.mean(axis=0), 20))
    with pytest.raises(ParameterError, match="count"):
        harmonic_amplitudes(x, N // 2 + 1)


def test_accumulator_cuts_unaligned_blocks_into_revolutions():
    rng = np.random.default_rng(4)
    stream = rng.standard_normal(N * 10)
    acc = RevolutionAccumulator(N, window=3)
    out = []
    k = 37  # starts mid-revolution 0
    while k < stream.size:
        n = int(rng.integers(1, 300))
        out += acc.feed(k, stream[k:k + n])
        k += n
    assert [r for r, _ in out] == list(range(1, 10))
    for r, values in out:
        np.testing.assert_array_equal(values, stream[r * N:(r + 1) * N])
    assert acc.incomplete == 1  # the partial revolution 0
    np.testing.assert_array_equal(acc.window, stream[7 * N:].reshape(3, N))
    assert acc.stats() == {**pes_stats(stream[7 * N:].reshape(3, N)), "revolutions": 3}
    # only the revolutions from one on (a table held since revolution 8), and at least the latest one
    assert acc.stats(since=8) == {**pes_stats(stream[8 * N:].reshape(2, N)), "revolutions": 2}
    latest = acc.stats(since=12)
    assert latest["revolutions"] == 1
    assert latest["pes_3sigma_pct"] == pes_stats(stream[9 * N:].reshape(1, N))["pes_3sigma_pct"]
    acc.clear()
    assert acc.window.shape == (0, N)


def test_accumulator_gap_overlap_and_restart():
    stream = np.arange(N * 6, dtype=float)
    acc = RevolutionAccumulator(N)
    got = acc.feed(0, stream[:N + 50])  # rev 0 done
    got += acc.feed(N + 40, stream[N + 40:2 * N])  # overlap of 10 samples: skipped, rev 1 done
    got += acc.feed(2 * N + 10, stream[2 * N + 10:4 * N])  # gap: rev 2 lost, rev 3 done
    assert [r for r, _ in got] == [0, 1, 3]
    np.testing.assert_array_equal(got[1][1], stream[N:2 * N])
    assert acc.incomplete == 1
    restarted = acc.feed(0, stream[:N])  # counter restarted at 0: taken as a new stream
    assert [r for r, _ in restarted] == [0]

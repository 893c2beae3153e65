"""hil.algorithms.spectrum against emulated drives that know their truth, and synthetic records."""

from functools import cache

import numpy as np
import pytest
import scipy.signal

from firmware_sim.drive import EmulatedDrive
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.spectrum import (
    Line,
    baseline_statistics,
    blackman_harris,
    detect_lines,
    periods_from_hz,
    periods_from_lines,
    rro_changed,
    rro_harmonics,
)
from hil.algorithms.stats import pes_stats
from hil.core import ParameterError

SETTLE = {"shahsavari2014": 52}  # its RRO switches profile at revolution 50: record after the switch


@cache
def _run(name: str, seed: int, revs: int, repeatable: bool, periodic: bool) -> np.ndarray:
    p = load_preset(name)
    d = EmulatedDrive(p, seed=seed, repeatable=repeatable, periodic=periodic)
    d.run(SETTLE.get(name, 0) * p.sectors)
    return d.run(revs * p.sectors).reshape(revs, p.sectors)


def record(name: str, seed: int, revs: int, repeatable: bool = True, periodic: bool = True) -> np.ndarray:
    """``revs`` baseline revolutions (M, N) of a preset after its settling ones: the first ``revs`` of a
    256-revolution run (the drive is deterministic, so this is the run of ``revs``)."""
    return _run(name, seed, max(revs, 256), repeatable, periodic)[:revs]


def line_truth(name: str) -> list[tuple[float, float]]:
    """(frequency, PES amplitude) of each periodic line: ``|S(f)| a`` at the output, ``|R(f)| a`` at the input."""
    p = load_preset(name)
    m = DriveModel.from_preset(p)
    out = []
    for per in p.periodic:
        f = np.array([per.freq_hz])
        gain = m.sensitivity(f) if per.at == "output" else m.process_sensitivity(f)
        out.append((per.freq_hz, float(np.abs(gain[0]) * per.amplitude)))
    return out


@pytest.mark.parametrize("name", ["perez2008", "graham2006", "shahsavari2014"])
@pytest.mark.parametrize("revs", [64, 256])
def test_floor_estimate_within_5_percent_of_the_rro_free_run(name, revs):
    # Truth: the same noise with the RRO switched off. 3 std(floor) is the 3-sigma of the record without
    # repeatable content; removing the floor run's own per-sector mean as well (ddof=0) would take 1/M of
    # the NRRO variance with it (-0.8 % in 3-sigma at M=64), which ddof=1 restores. The estimate from
    # the RRO-laden PES is not bit-equal to the floor run's: the start transient of the RRO response and
    # the converter quantisation are not repeatable (measured differences below 1 %).
    for seed in (1, 2):
        b = baseline_statistics(record(name, seed, revs))
        floor = record(name, seed, revs, repeatable=False)
        assert b.floor_3sigma == pytest.approx(3 * np.std(floor), rel=0.02)
        assert b.floor_3sigma == pytest.approx(3 * np.std(floor - floor.mean(axis=0)) / np.sqrt(1 - 1 / revs),
                                               rel=0.02)


def test_statistics_agree_with_pes_stats_and_split_the_variance():
    x = record("perez2008", 1, 64)
    b = baseline_statistics(x)
    s = pes_stats(x)
    assert b.floor_3sigma * 100 == pytest.approx(s["nrro_3sigma_pct"])
    assert b.rro_3sigma * 100 == pytest.approx(s["rro_3sigma_pct"])
    assert b.pes_3sigma * 100 == pytest.approx(s["pes_3sigma_pct"])
    assert b.pes_3sigma ** 2 == pytest.approx(b.rro_3sigma ** 2 + b.floor_3sigma ** 2, rel=0.01)
    assert np.allclose(b.rro, x.mean(axis=0)) and b.sectors == 78 and b.revolutions == 64


def test_rro_3sigma_correction_removes_the_nrro_left_in_the_mean():
    rng = np.random.default_rng(5)
    n, m, sigma = 100, 4, 1.0
    rro = 0.5 * np.sin(2 * np.pi * 3 * np.arange(n) / n)
    stats = [baseline_statistics(rro + sigma * rng.standard_normal((m, n))) for _ in range(400)]
    raw2 = np.mean([(s.rro_3sigma_raw / 3) ** 2 for s in stats])
    corrected2 = np.mean([(s.rro_3sigma / 3) ** 2 for s in stats])
    assert raw2 == pytest.approx(np.var(rro) + (n - 1) / n * sigma ** 2 / m, rel=0.03)
    assert corrected2 == pytest.approx(np.var(rro), rel=0.06)


def test_harmonic_amplitude_and_stderr():
    rng = np.random.default_rng(2)
    n, m = 64, 200
    k = np.arange(n)
    x = 0.3 * np.cos(2 * np.pi * 5 * k / n + 1.0) + 0.1 * np.cos(np.pi * k) + rng.standard_normal((m, n))
    b = baseline_statistics(x)
    se = np.sqrt(4 / n / m)  # white noise of variance 1: a line of one revolution has E|2 X / n|^2 = 4 / n
    assert b.harmonic_amplitude[5] == pytest.approx(0.3, abs=4 * se)
    assert b.harmonic_amplitude[n // 2] == pytest.approx(0.1, abs=4 * se)
    assert np.median(b.harmonic_stderr[1:n // 2]) == pytest.approx(se, rel=0.05)
    assert rro_harmonics(b, false_alarms=0.1).tolist() == [5, 32]


def test_rro_harmonics_expects_false_alarms_false_harmonics_on_pure_noise():
    # Coloured noise (AR(1)), 420 sectors: 210 harmonics tested with the F(2, 2(M-1)) p-value
    rng = np.random.default_rng(3)
    n, m = 420, 32
    counts, fixed = [], []
    for _ in range(300):
        x = scipy.signal.lfilter([1.0], [1.0, -0.8], rng.standard_normal(m * n))
        b = baseline_statistics(x.reshape(m, n))
        counts.append(rro_harmonics(b).size)
        fixed.append(rro_harmonics(b, n_sigma=2.32).size)
    assert 0.8 < np.mean(counts) < 1.25  # false_alarms=1.0 by default; Poisson standard error 0.06
    assert np.mean(fixed) > np.mean(counts)  # 2.32 is the Gaussian-stderr threshold: t with M=32 is wider


@pytest.mark.parametrize("name", ["perez2008", "graham2006", "shahsavari2014"])
def test_rro_harmonics_of_drives(name):
    p = load_preset(name)
    first, last = p.rro.harmonics
    for seed in (1, 2):
        found = set(rro_harmonics(baseline_statistics(record(name, seed, 64))).tolist())
        assert len(found - set(range(first, last + 1))) <= 2  # harmonics outside the written-in range
        assert len(found & set(range(first, last + 1))) >= 0.9 * (last - first + 1)
        floor = baseline_statistics(record(name, seed, 64, repeatable=False))
        assert rro_harmonics(floor).size <= 3


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_perez_lines_detected_with_period_and_amplitude(seed):
    fs, n = 9360.0, 78
    b = baseline_statistics(record("perez2008", seed, 256))
    lines = detect_lines(record("perez2008", seed, 256), n, fs)
    for f0, amp in line_truth("perez2008"):
        hit = [ln for ln in lines if abs(ln.freq_hz - f0) < 1.0]
        if amp < 0.1 * b.floor_3sigma:  # 69.85 Hz: 0.0027 track, 6.5 % of the floor: may be missed
            assert len(hit) <= 1
        else:  # 406.96 Hz: 0.0067 track, 16 % of the floor: must be found
            assert len(hit) == 1
            assert hit[0].amplitude_track == pytest.approx(amp, rel=0.15)
        for ln in hit:
            assert ln.period_samples == pytest.approx(fs / f0, rel=0.002)
            assert ln.harmonic_of is None
    assert len(lines) == sum(abs(ln.freq_hz - f0) < 1.0 for ln in lines for f0, _ in line_truth("perez2008"))


def test_perez_long_baseline_gives_the_arc_periods():
    fs, n = 9360.0, 78
    lines = detect_lines(record("perez2008", 1, 1024), n, fs)
    truth = line_truth("perez2008")
    assert len(lines) == 2
    for ln, (f0, amp) in zip(lines, truth, strict=True):
        assert ln.period_samples == pytest.approx(fs / f0, rel=5e-4)
        assert ln.amplitude_track == pytest.approx(amp, rel=0.15)
    assert periods_from_lines(lines, n, fs) == [78, 134, 23]


@pytest.mark.parametrize("name,seeds", [("graham2006", (1, 2, 3, 4)), ("shahsavari2014", (1, 2))])
def test_no_false_lines_on_drives_without_periodics(name, seeds):
    p = load_preset(name)
    for seed in seeds:
        assert detect_lines(record(name, seed, 256), p.sectors, p.fs_hz) == []


def test_no_false_lines_on_perez_with_its_periodics_off():
    for seed in (1, 2):
        assert detect_lines(record("perez2008", seed, 256, periodic=False), 78, 9360.0) == []


@pytest.mark.parametrize("seed", range(6))
def test_synthetic_lines_at_ten_percent_of_the_floor(seed):
    # White noise sigma 1 with RRO; three lines at 10 % of the NRRO 3-sigma (a 2nd harmonic among them)
    # and one at 1.7 % (far below: may be reported or not).
    rng = np.random.default_rng(seed)
    n, m, fs = 100, 128, 10_000.0
    t = np.arange(n * m)
    rro = np.tile(0.5 * np.cos(2 * np.pi * 3 * np.arange(n) / n), m)
    a = 0.1 * 3 * np.sqrt(1 + 3 * 0.3 ** 2 / 2)  # 10 % of the NRRO 3-sigma, the lines included
    truth = [(133.9, a), (133.9 / 2, a), (41.7, 0.05), (23.0002, a)]
    x = rro + rng.standard_normal(t.size)
    for period, amp in truth:
        x += amp * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    assert baseline_statistics(x.reshape(m, n)).floor_3sigma == pytest.approx(a / 0.1, rel=0.05)
    lines = detect_lines(x, n, fs)
    strong = [ln for ln in lines if ln.amplitude_track > 0.2]
    assert len(strong) == 3
    for ln, (period, amp) in zip(strong, [truth[0], truth[1], truth[3]], strict=True):
        assert ln.period_samples == pytest.approx(period, rel=0.003)  # 40 seeds: at most 0.15 %, 0.05 % rms
        assert ln.amplitude_track == pytest.approx(amp, rel=0.25)  # 40 seeds: at most 16 %, 6 % rms
    assert len(lines) - len(strong) <= 1 and all(abs(ln.period_samples / 41.7 - 1) < 0.005 for ln in lines
                                                  if ln not in strong)
    assert strong[1].harmonic_of == lines.index(strong[0]) and strong[0].harmonic_of is None
    assert periods_from_lines(lines, n, fs) in ([100, 134, 23], [100, 134, 42, 23])


def test_periods_from_hz_and_lines_validate():
    assert periods_from_hz([69.8507, 406.9565, 4680.0], 9360.0) == [134, 23, 2]
    for bad in (4680.1, 0.0, -5.0, float("nan")):
        with pytest.raises(ParameterError, match=r"freqs_hz\[1\]") as err:
            periods_from_hz([100.0, bad], 9360.0)
        assert err.value.field == "freqs_hz[1]" and (err.value.value == bad or np.isnan(bad))
    with pytest.raises(ParameterError, match=r"lines\[0\].freq_hz=5000"):
        periods_from_lines([Line(5000.0, 1.872, 0.01, 20.0)], 78, 9360.0)
    # 240 Hz is the 2nd rotation harmonic (period 39 divides 78); 139.7 Hz is a harmonic line; 70 Hz twice
    lines = [Line(69.85, 134.0, 0.01, 20.0), Line(69.86, 133.98, 0.01, 20.0), Line(139.7, 67.0, 0.01, 20.0, 0),
             Line(240.0, 39.0, 0.01, 20.0)]
    assert periods_from_lines(lines, 78, 9360.0) == [78, 134]


def test_bad_records_are_named():
    with pytest.raises(ParameterError, match="pes.shape"):
        detect_lines(np.zeros(78 * 20 + 1), 78, 9360.0)
    with pytest.raises(ParameterError, match="revolutions"):
        detect_lines(np.zeros(78 * 8), 78, 9360.0)
    with pytest.raises(ParameterError, match="revs.shape"):
        baseline_statistics(np.zeros(78))
    with pytest.raises(ParameterError, match="revolutions"):
        baseline_statistics(np.zeros((1, 78)))
    with pytest.raises(ParameterError, match="false_alarms"):
        rro_harmonics(baseline_statistics(np.ones((4, 78))), false_alarms=0)


@pytest.mark.parametrize("name", ["perez2008", "graham2006", "shahsavari2014", "untuned-b"])
def test_rro_change_not_seen_in_a_steady_baseline(name):
    # 128 steady revolutions of each drive (lines and coloured NRRO on), seeds 1-4: the halves' means
    # differ by about their noise (measured ratios 0.44-1.61; threshold 3)
    for seed in (1, 2, 3, 4):
        assert rro_changed(record(name, seed, 128)) is None


def test_rro_change_seen_where_the_profile_switches():
    # shahsavari2014 switches its RRO profile at revolution 50: a 128-revolution record from revolution 0
    # holds both profiles (the floor from its spread would be inflated ~2.5 x)
    p = load_preset("shahsavari2014")
    revs = EmulatedDrive(p, seed=1).run(128 * p.sectors).reshape(128, p.sectors)
    ratio = rro_changed(revs)
    assert ratio is not None and ratio > 10
    # an independent synthetic check: white noise (sigma 1) with a step of 1 in every sector at revolution 40:
    # the halves' means differ by 1 - 24/64 = 0.625, D = 0.39 + E[D], E[D] = 2/64 = 0.031: ratio ~ 13.5
    rng = np.random.default_rng(5)
    x = rng.standard_normal((128, 100))
    assert rro_changed(x) is None
    x[40:] += 1.0
    assert rro_changed(x) == pytest.approx(13.5, rel=0.15)


@pytest.mark.parametrize("n", [0, 1, 2, 7, 1200, 4096 + 1])
def test_blackman_harris_is_scipys_periodic_window_to_the_bit(n):
    np.testing.assert_array_equal(blackman_harris(n), scipy.signal.windows.blackmanharris(n, sym=False))

"""Commissioning spectra of a baseline PES record: RRO/NRRO split, RRO harmonics, non-synchronous lines.

A baseline is ``revs``, an array ``(M, N)`` of ``M`` contiguous revolutions of ``N`` sectors in tracks,
recorded with the compensator injecting nothing (``revs.ravel()`` is the time series at ``fs``).
The record must be stationary: an RRO that changes within it (shahsavari2014 switches profile at
revolution 50) counts as NRRO (the floor of a record across that switch more than doubles).

- :func:`baseline_statistics`: repeatable part, NRRO floor, per-harmonic RRO and the noise of its mean.
- :func:`rro_harmonics`: the rotation harmonics whose RRO stands above the noise of the mean (what
  MFX-LMS adapts).
- :func:`detect_lines`: non-synchronous periodic lines of the PES with the RRO removed (what a
  multiple-period repetitive controller models), :func:`periods_from_lines` and :func:`periods_from_hz`
  turn them, or operator-given frequencies, into integer internal-model periods.

Pure numpy/scipy. The 3-sigma estimators are those of :func:`hil.algorithms.stats.pes_stats`, in tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage
import scipy.optimize
import scipy.stats

from hil.core import ParameterError

_GUARD_BINS = 5  # Blackman-Harris main lobe half-width (4 bins) + 1: peaks this close to a rotation harmonic are RRO


def blackman_harris(n: int) -> np.ndarray:
    """The periodic 4-term Blackman-Harris window: ``scipy.signal.windows.blackmanharris(n, sym=False)``, by its
    own operations (equal to the bit; ``scipy.signal`` is not imported for one window)."""
    if n <= 1:
        return np.ones(n)
    fac = np.linspace(-np.pi, np.pi, n + 1)
    w = np.zeros(n + 1)
    for k, a in enumerate((0.35875, 0.48829, 0.14128, 0.01168)):
        w += a * np.cos(k * fac)
    return w[:-1]


@dataclass(frozen=True, eq=False)
class Baseline:
    """Statistics of a baseline record (tracks; harmonic arrays indexed by ``k = 0 .. N // 2``).

    Attributes
    ----------
    rro : array (N,)
        Per-sector mean over the revolutions (the repeatable part).
    floor_3sigma : float
        NRRO 3-sigma, ``3 sqrt(mean_n var_m(x[m, n]))`` with ``ddof=1``: unbiased in variance for NRRO
        uncorrelated between revolutions at a sector.
    pes_3sigma : float
        ``3 std`` of all samples.
    rro_3sigma_raw : float
        ``3 std(rro)`` over sectors; the mean of ``M`` revolutions still holds ``1/M`` of the NRRO
        variance, so this over-states the RRO.
    rro_3sigma : float
        ``3 sqrt(max(0, var(rro) - (N - 1) / N * s2_nrro / M))``: the raw value with that bias removed.
    harmonic_amplitude : array (N // 2 + 1,)
        Amplitude of the RRO at harmonic ``k`` (``a cos(2 pi k n / N + phi)`` gives ``a``; entry 0 is
        ``|mean|``).
    harmonic_stderr : array (N // 2 + 1,)
        Standard error of that mean line, from the spread of each revolution's DFT line:
        ``sqrt(sum_m |X_m[k] - mean_m X_m[k]|^2 / ((M - 1) M))`` in the same amplitude scale.
    revolutions : int
        ``M``.
    """

    rro: np.ndarray
    floor_3sigma: float
    pes_3sigma: float
    rro_3sigma_raw: float
    rro_3sigma: float
    harmonic_amplitude: np.ndarray
    harmonic_stderr: np.ndarray
    revolutions: int

    @property
    def sectors(self) -> int:
        """``N``, samples per revolution."""
        return self.rro.size


@dataclass(frozen=True)
class Line:
    """A non-synchronous periodic line of the PES.

    Attributes
    ----------
    freq_hz : float
        Frequency, refined to far below a bin.
    period_samples : float
        ``fs / freq_hz`` (not an integer in general).
    amplitude_track : float
        Peak amplitude of the sinusoid in the PES [track].
    snr_db : float
        Peak power over the local noise floor of the spectrum.
    harmonic_of : int or None
        Index (in the returned list) of the fundamental line this one is an integer multiple of, else None.
    """

    freq_hz: float
    period_samples: float
    amplitude_track: float
    snr_db: float
    harmonic_of: int | None = None


def _revs(pes: np.ndarray, sectors: int, min_revolutions: int) -> np.ndarray:
    x = np.asarray(pes, dtype=float)
    if int(sectors) != sectors or sectors < 2:
        raise ParameterError("sectors", sectors, "an integer >= 2")
    if x.size % sectors or x.ndim > 2 or (x.ndim == 2 and x.shape[1] != sectors):
        raise ParameterError("pes.shape", x.shape, f"(M, {sectors}) or (M * {sectors},): whole revolutions")
    x = x.reshape(-1, int(sectors))
    if x.shape[0] < min_revolutions:
        raise ParameterError("revolutions", x.shape[0], f">= {min_revolutions}")
    if not np.all(np.isfinite(x)):
        raise ParameterError("pes", "non-finite values", "finite samples")
    return x


def line_scale(sectors: int) -> np.ndarray:
    """Factors turning ``rfft`` bins of one revolution into line amplitudes (``a cos(...)`` gives ``a``)."""
    scale = np.full(sectors // 2 + 1, 2.0 / sectors)
    scale[0] = 1.0 / sectors
    if sectors % 2 == 0:
        scale[-1] = 1.0 / sectors  # the Nyquist line is real: no mirrored half
    return scale


def baseline_statistics(revs: np.ndarray) -> Baseline:
    """RRO/NRRO split and per-harmonic RRO of a baseline record.

    Parameters
    ----------
    revs : array (M, N)
        ``M >= 2`` contiguous revolutions of ``N >= 2`` sectors [track].

    Returns
    -------
    Baseline
    """
    x = np.asarray(revs, dtype=float)
    if x.ndim != 2:
        raise ParameterError("revs.shape", x.shape, "(revolutions, sectors)")
    x = _revs(x, x.shape[1], 2)
    m, n = x.shape
    rro = x.mean(axis=0)
    s2_nrro = float(np.mean(x.var(axis=0, ddof=1)))
    s2_rro = float(np.var(rro))
    scale = line_scale(n)
    lines = np.fft.rfft(x, axis=1) * scale
    mean = lines.mean(axis=0)
    stderr = np.sqrt(np.sum(np.abs(lines - mean) ** 2, axis=0) / ((m - 1) * m))
    return Baseline(rro=rro, floor_3sigma=3.0 * np.sqrt(s2_nrro), pes_3sigma=3.0 * float(np.std(x)),
                    rro_3sigma_raw=3.0 * np.sqrt(s2_rro),
                    rro_3sigma=3.0 * np.sqrt(max(0.0, s2_rro - (n - 1) / n * s2_nrro / m)),
                    harmonic_amplitude=np.abs(mean), harmonic_stderr=stderr, revolutions=m)


#: the halves' mean RRO differ by this many times the power their noise explains: the RRO changed
RRO_CHANGE_RATIO = 3.0


def rro_changed(revs: np.ndarray) -> float | None:
    """Whether the repeatable PES changed within a baseline record: the ratio, or None if it did not.

    The mean revolution of the first and of the second half of ``revs`` (M, N) differ by
    ``D = mean_s (m_1 - m_2)^2``; with stationary RRO only the NRRO is left in it,
    ``E[D] = sigma^2 (1/M_1 + 1/M_2)`` with ``sigma^2`` the halves' pooled revolution-to-revolution
    variance. A change (a new RRO profile, a head switch, a thermal step) makes ``D`` many times
    that: above :data:`RRO_CHANGE_RATIO` the record is not one baseline (its spread would inflate the
    floor by the change's power; 1.9-2.5 x on drives whose RRO switched within the record). Ours.
    """
    x = np.asarray(revs, dtype=float)
    x = x[np.all(np.isfinite(x), axis=1)]
    h = x.shape[0] // 2
    if h < 2:
        return None
    a, b = x[:h], x[h:]
    pooled = (np.sum((a - a.mean(0)) ** 2) + np.sum((b - b.mean(0)) ** 2)) / (x.shape[1] * (x.shape[0] - 2))
    expected = pooled * (1 / a.shape[0] + 1 / b.shape[0])
    ratio = float(np.mean((a.mean(0) - b.mean(0)) ** 2) / max(expected, 1e-300))
    return ratio if ratio > RRO_CHANGE_RATIO else None


def rro_harmonics(baseline: Baseline, n_sigma: float | None = None, false_alarms: float = 1.0) -> np.ndarray:
    """Rotation harmonics ``k`` in ``1 .. N // 2`` whose RRO line stands above the noise of the mean.

    With NRRO only, line ``k`` of the mean is circular complex Gaussian, so
    ``T = amplitude^2 / stderr^2`` follows ``F(2, 2 (M - 1))`` (``F(1, M - 1)`` for the real Nyquist
    line). By default a harmonic is kept when its p-value is below ``false_alarms / (N // 2)``: with
    pure noise ``false_alarms`` harmonics are expected in all (``1.0``: about one of the 210 of a
    420-sector drive; the threshold is then ``amplitude > 2.32 stderr`` for ``M = 256``).

    Parameters
    ----------
    baseline : Baseline
        From :func:`baseline_statistics`.
    n_sigma : float, optional
        Fixed threshold instead: keep ``amplitude > n_sigma * stderr``.
    false_alarms : float
        Expected number of noise-only harmonics kept, ``0 < false_alarms < N // 2``.

    Returns
    -------
    array of int
        Harmonic indices, ascending.
    """
    n, m = baseline.sectors, baseline.revolutions
    k = np.arange(1, n // 2 + 1)
    amp, se = baseline.harmonic_amplitude[k], baseline.harmonic_stderr[k]
    if n_sigma is not None:
        if not n_sigma > 0:
            raise ParameterError("n_sigma", n_sigma, "> 0")
        return k[amp > n_sigma * se]
    if not 0 < false_alarms < k.size:
        raise ParameterError("false_alarms", false_alarms, f"0 < false_alarms < {k.size} (harmonics tested)")
    dof = np.where(2 * k == n, 1, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(amp > 0, amp**2 / se**2, 0.0)
    return k[scipy.stats.f.sf(t, dof, dof * (m - 1)) < false_alarms / k.size]


def detect_lines(pes: np.ndarray, sectors: int, fs_hz: float, false_alarms: float = 0.01,
                 floor_bins: int = 129) -> list[Line]:
    """Non-synchronous periodic lines of a PES record.

    The per-sector mean (the RRO) is removed, then the record is analysed whole under a 4-term
    Blackman-Harris window (side lobes -92 dB, main lobe +-4 bins). The local noise floor is the
    running median of the power spectrum over ``floor_bins`` bins (mirrored at the ends), divided by
    ``ln 2`` (a noise bin's power is exponential). A peak is the largest bin within +-4 bins, outside
    +-5 bins of every rotation harmonic ``k fs / N`` (those are RRO, already removed). Power over
    floor of a noise bin is taken as ``F(2, nu)``: the median of ``floor_bins / 2`` independent
    (ENBW 2 bins) exponentials varies like a chi-square mean with ``nu = floor_bins ln(2)^2`` degrees
    of freedom. A peak is a line when its p-value is below ``false_alarms / bins``, so that at most
    about ``false_alarms`` noise peaks are expected per record (the test is conservative: fewer are
    seen); the threshold is 12.4 dB for 20 000 samples. Its frequency is then the maximum of the
    windowed DTFT near the peak (a bounded scalar search: far below a bin, no interpolation bias) and
    the amplitude ``2 |X(f)| / sum(w)`` (coherent gain corrected). A line is the harmonic of an
    earlier (lower) fundamental when it lies within half a bin of an integer multiple of it.

    Parameters
    ----------
    pes : array (M, N) or (M * N,)
        ``M >= 16`` contiguous revolutions [track].
    sectors : int
        ``N``, samples per revolution.
    fs_hz : float
        Sample rate.
    false_alarms : float
        Expected number of noise peaks reported per record (> 0).
    floor_bins : int
        Width of the running median (odd, >= 9).

    Returns
    -------
    list of Line
        Ascending frequency.
    """
    x = _revs(pes, sectors, 16)
    if not fs_hz > 0:
        raise ParameterError("fs_hz", fs_hz, "> 0")
    if not false_alarms > 0:
        raise ParameterError("false_alarms", false_alarms, "> 0")
    if floor_bins < 9 or floor_bins % 2 == 0:
        raise ParameterError("floor_bins", floor_bins, "an odd integer >= 9")
    m = x.shape[0]
    e = (x - x.mean(axis=0)).ravel()
    w = blackman_harris(e.size)
    ew = e * w
    power = np.abs(np.fft.rfft(ew)) ** 2
    bins = np.arange(power.size)
    near = np.abs((bins + m // 2) % m - m // 2)  # distance in bins to the nearest rotation harmonic
    free = (near > _GUARD_BINS) & (bins < power.size - _GUARD_BINS)
    floor = np.interp(bins, bins[free], scipy.ndimage.median_filter(power[free], floor_bins, mode="mirror"))
    floor /= np.log(2.0)
    peak = power == scipy.ndimage.maximum_filter1d(power, 9)
    threshold = scipy.stats.f.isf(false_alarms / free.sum(), 2, floor_bins * np.log(2.0) ** 2)
    found = np.flatnonzero(free & peak & (power > floor * threshold))
    t = np.arange(e.size) / fs_hz
    df = fs_hz / e.size

    def gain(f: float) -> float:
        return abs(np.dot(ew, np.exp(-2j * np.pi * f * t)))

    lines: list[Line] = []
    for j in found:
        f = scipy.optimize.minimize_scalar(lambda f: -gain(f), bounds=((j - 1) * df, (j + 1) * df),
                                           method="bounded", options={"xatol": 1e-4 * df}).x
        fund = next((i for i, ln in enumerate(lines) if ln.harmonic_of is None and round(f / ln.freq_hz) >= 2
                     and abs(f - round(f / ln.freq_hz) * ln.freq_hz) <= df / 2), None)
        lines.append(Line(freq_hz=float(f), period_samples=float(fs_hz / f),
                          amplitude_track=float(2 * gain(f) / w.sum()),
                          snr_db=float(10 * np.log10(power[j] / floor[j])), harmonic_of=fund))
    return lines


def _period(field: str, f: float, fs_hz: float) -> int:
    if not 0 < f <= fs_hz / 2:
        raise ParameterError(field, f, f"0 < f <= fs / 2 = {fs_hz / 2:g} Hz (period >= 2 samples)")
    return round(fs_hz / f)


def periods_from_hz(freqs_hz: list[float] | np.ndarray, fs_hz: float) -> list[int]:
    """Integer internal-model periods ``round(fs / f)`` of operator-given frequencies.

    Parameters
    ----------
    freqs_hz : sequence of float
        Each ``0 < f <= fs / 2`` (a period of at least 2 samples).
    fs_hz : float
        Sample rate (> 0).

    Returns
    -------
    list of int
        One period per frequency, in order.
    """
    if not fs_hz > 0:
        raise ParameterError("fs_hz", fs_hz, "> 0")
    return [_period(f"freqs_hz[{i}]", float(f), fs_hz) for i, f in enumerate(np.atleast_1d(freqs_hz))]


def periods_from_lines(lines: list[Line], sectors: int, fs_hz: float) -> list[int]:
    """Internal-model periods for a repetitive controller: ``N`` first, then one per new fundamental.

    A fundamental (``harmonic_of is None``) gives ``round(fs / f)`` unless an earlier period is
    a multiple of it (then its internal model already holds that frequency: e.g. ``N`` holds every
    rotation harmonic). A line at 69.85 Hz with ``fs = 9360`` gives 134.

    Parameters
    ----------
    lines : list of Line
        From :func:`detect_lines` (or built by hand); each ``0 < freq_hz <= fs / 2``.
    sectors : int
        ``N``, samples per revolution (>= 2).
    fs_hz : float
        Sample rate (> 0).

    Returns
    -------
    list of int
    """
    if int(sectors) != sectors or sectors < 2:
        raise ParameterError("sectors", sectors, "an integer >= 2")
    if not fs_hz > 0:
        raise ParameterError("fs_hz", fs_hz, "> 0")
    periods = [int(sectors)]
    for i, ln in enumerate(lines):
        p = _period(f"lines[{i}].freq_hz", ln.freq_hz, fs_hz)
        if ln.harmonic_of is None and all(q % p for q in periods):
            periods.append(p)
    return periods

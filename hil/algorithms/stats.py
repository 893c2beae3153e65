"""PES statistics over whole revolutions: the one implementation used by telemetry, benches and reports.

PES records are arrays of shape ``(M, N)``: ``M`` revolutions of ``N`` sectors, in tracks.
Sample ``k`` of the drive's sample counter is sector ``k mod N`` of revolution ``k // N``.
Every printed figure is in percent of the track pitch; "3-sigma" is ``3 * std * 100``.

RRO/NRRO split with ``M`` revolutions (``x[m, n]``, per-sector mean ``r[n]``)::

    r[n]        = mean_m x[m, n]                                   # repeatable part
    e[m, n]     = x[m, n] - r[n]                                   # nonrepeatable part
    s2_nrro     = sum_mn e[m, n]^2 / (N (M - 1))                    # pooled, unbiased
    s2_rro      = max(0, var_n(r) - (N - 1) / N * s2_nrro / M)      # finite-M correction

``var_n`` is the population variance over sectors. The per-sector mean of ``M`` revolutions
still holds ``1/M`` of the NRRO variance, so ``var_n(r)`` over-states the RRO by
``(N - 1)/N * s2_nrro / M`` on average; the correction removes it (unbiased for the
population variance over sectors of the true RRO). Assumes the NRRO is uncorrelated between
revolutions at a given sector. With these estimators ``s2_rro + s2_nrro`` matches the
PES variance up to the order ``1/(N M)``.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from hil.core import ParameterError


def _revolutions(pes_revs: np.ndarray) -> np.ndarray:
    x = np.asarray(pes_revs, dtype=float)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 2:
        raise ParameterError("pes_revs.shape", x.shape, "(revolutions >= 1, sectors >= 2)")
    return x


def repeatable(pes_revs: np.ndarray) -> np.ndarray:
    """Repeatable part: the mean over revolutions of each sector, shape ``(N,)``."""
    return _revolutions(pes_revs).mean(axis=0)


def nonrepeatable(pes_revs: np.ndarray) -> np.ndarray:
    """Nonrepeatable part: each revolution minus the per-sector mean, shape ``(M, N)``."""
    x = _revolutions(pes_revs)
    return x - x.mean(axis=0)


def three_sigma_pct(x: np.ndarray) -> float:
    """``3 * std(x) * 100``: three standard deviations in percent of track (population std)."""
    return float(3.0 * np.std(np.asarray(x, dtype=float)) * 100.0)


def pes_stats(pes_revs: np.ndarray) -> dict[str, float]:
    """3-sigma of PES, RRO and NRRO and the largest ``|pes|``, all in percent of track.

    Parameters
    ----------
    pes_revs : array (M, N)
        ``M`` whole revolutions of ``N`` sectors, in tracks.

    Returns
    -------
    dict
        ``pes_3sigma_pct`` (all samples), ``rro_3sigma_pct`` and ``nrro_3sigma_pct`` (estimators
        in the module docstring; NaN when ``M == 1``, where they cannot be separated),
        ``max_abs_pes_pct``.
    """
    x = _revolutions(pes_revs)
    m, n = x.shape
    out = {"pes_3sigma_pct": three_sigma_pct(x), "rro_3sigma_pct": float("nan"),
           "nrro_3sigma_pct": float("nan"), "max_abs_pes_pct": float(np.max(np.abs(x)) * 100.0)}
    if m > 1:
        r = x.mean(axis=0)
        s2_nrro = float(np.sum((x - r) ** 2) / (n * (m - 1)))
        s2_rro = max(0.0, float(np.var(r)) - (n - 1) / n * s2_nrro / m)
        out["rro_3sigma_pct"] = 300.0 * np.sqrt(s2_rro)
        out["nrro_3sigma_pct"] = 300.0 * np.sqrt(s2_nrro)
    return out


def harmonic_amplitudes(pes_rev: np.ndarray, count: int) -> np.ndarray:
    """Amplitude of the rotation harmonics ``0 .. count`` of one revolution, in percent of track.

    Parameters
    ----------
    pes_rev : array (N,) or (M, N)
        One revolution, or several (their repeatable part is used).
    count : int
        Highest harmonic, ``1 <= count <= N // 2``.

    Returns
    -------
    array (count + 1,)
        Entry ``k`` is the amplitude of harmonic ``k`` (a sinusoid ``a cos(2 pi k n / N + phi)``
        gives ``100 a``); entry 0 is ``|mean|``.
    """
    x = np.asarray(pes_rev, dtype=float)
    if x.ndim == 2:
        x = repeatable(x)
    if x.ndim != 1 or x.size < 2:
        raise ParameterError("pes_rev.shape", x.shape, "(N,) or (M, N) with N >= 2")
    n = x.size
    if not 1 <= count <= n // 2:
        raise ParameterError("count", count, f"1 .. {n // 2} (sectors // 2)")
    amp = np.abs(np.fft.rfft(x)[: count + 1]) / n
    amp[1:] *= 2.0
    if n % 2 == 0 and count == n // 2:
        amp[-1] /= 2.0  # the Nyquist bin is real: no mirrored half
    return amp * 100.0


class RevolutionAccumulator:
    """Cut a stream of PES blocks into whole revolutions.

    Blocks of any size arrive with the sample index of their first value; revolution ``r``
    is samples ``[r N, (r + 1) N)``. A revolution is emitted once all its samples arrived
    contiguously; one that reaches its last sector with samples missing (a lost block, or the
    partial first one) is not emitted and is counted in :attr:`incomplete`. Samples already
    seen (overlap) are skipped; a block starting more than one revolution before the expected
    sample is taken as a restart of the drive's counter. The last ``window`` emitted
    revolutions are kept for RRO/NRRO splits.

    Parameters
    ----------
    sectors : int
        Samples per revolution ``N`` (>= 2).
    window : int
        Revolutions kept in :attr:`window` (>= 1).
    """

    def __init__(self, sectors: int, window: int = 16):
        if sectors < 2:
            raise ParameterError("sectors", sectors, ">= 2")
        if window < 1:
            raise ParameterError("window", window, ">= 1 revolutions")
        self.sectors = int(sectors)
        self._buf = np.zeros(self.sectors)
        self._window: deque[tuple[int, np.ndarray]] = deque(maxlen=int(window))  # (revolution, PES)
        self._next: int | None = None  # next expected sample index
        self._valid_from = 0  # first sample of the current contiguous run
        self.incomplete = 0

    def feed(self, first_sample: int, pes: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Add PES of samples ``[first_sample, first_sample + len(pes))``.

        Returns the revolutions completed by this block, as ``(revolution index, array (N,))``.
        """
        x = np.asarray(pes, dtype=float).ravel()
        k = int(first_sample)
        n = self.sectors
        if self._next is None or k > self._next or k < self._next - n:
            self._valid_from = k
        elif k < self._next:
            x, k = x[self._next - k:], self._next
        done = []
        i = 0
        while i < x.size:
            rev, s = divmod(k, n)
            c = min(n - s, x.size - i)
            self._buf[s:s + c] = x[i:i + c]
            i, k = i + c, k + c
            if s + c == n:
                if self._valid_from <= rev * n:
                    done.append((rev, self._buf.copy()))
                    self._window.append(done[-1])
                else:
                    self.incomplete += 1
        if x.size:
            self._next = k
        return done

    @property
    def window(self) -> np.ndarray:
        """The last emitted revolutions, oldest first, shape ``(M, N)`` with ``M <= window``."""
        return np.array([row for _, row in self._window]).reshape(-1, self.sectors)

    def stats(self, since: int | None = None, until: int | None = None) -> dict[str, float]:
        """:func:`pes_stats` of :attr:`window`, only its revolutions from ``since`` on and before ``until`` when
        given (the latest one at least), with ``revolutions``: how many it covers. Needs one emitted revolution."""
        rows = [row for rev, row in self._window if (since is None or rev >= since) and (until is None or rev < until)]
        rows = rows or [self._window[-1][1]]
        return {**pes_stats(np.array(rows)), "revolutions": len(rows)}

    def clear(self) -> None:
        """Forget the window (e.g. when the compensator changes); the stream position is kept."""
        self._window.clear()

"""The margin guard's arithmetic, compiled (numba): ``Q`` on a frequency grid, the loop with the plug-in, its margins.

One evaluation of an adapted ``Q`` (:class:`~.margins.MarginGuard`) covers a grid of about 30,000 points
and five models. In numpy it took 12 ms for ``Q`` (a 30,000 x 65 complex matrix times ``theta``) and about
1 ms per model: units that held a real-time loop's block past its deadline. Here ``Q`` is a cosine series
summed by Clenshaw's recurrence (no basis matrix), and each model's loop is a Moebius map of ``Q`` whose
margins are taken in one pass over any range of the grid, so an evaluation splits into short units.
See ``docs/arc.md`` ("Cost").
"""

from __future__ import annotations

import numba
import numpy as np

_BLOCK = 256  # grid points summed together (Clenshaw's state stays in L1)
_DEGREES = 180.0 / np.pi


@numba.njit(cache=True)
def q_series(theta: np.ndarray, two_cos: np.ndarray, e_jw: np.ndarray, out: np.ndarray) -> None:
    """``out = sum_i theta_i e^-jwi`` on a grid given as ``2 cos w`` and ``e^-jw`` (Clenshaw's recurrence).

    ``b_k = theta_k + 2 cos w b_(k+1) - b_(k+2)`` from the last tap down to 1, then
    ``Q = theta_0 + b_1 e^-jw - b_2`` (``e^-jw`` satisfies the same three-term recurrence as ``cos kw``).
    """
    taps, size = theta.size, two_cos.size
    b1, b2 = np.empty(_BLOCK), np.empty(_BLOCK)
    for first in range(0, size, _BLOCK):
        m = min(_BLOCK, size - first)
        b1[:m] = 0.0
        b2[:m] = 0.0
        c = two_cos[first:first + m]
        for k in range(taps - 1, 0, -1):
            t = theta[k]
            for i in range(m):
                b2[i] = t + c[i] * b1[i] - b2[i]  # b_k, over b_(k+2)
            b1, b2 = b2, b1
        t0 = theta[0] if taps else 0.0
        for i in range(m):
            out[first + i] = t0 + b1[i] * e_jw[first + i] - b2[i]


@numba.njit(cache=True)
def _between(q_from: np.ndarray, q_to: np.ndarray, step: float, i: int) -> tuple[float, float]:
    """Point ``i`` ``step`` of the way from ``q_from`` to ``q_to``, as (real, imaginary)."""
    return (q_from[i].real + step * (q_to[i].real - q_from[i].real),
            q_from[i].imag + step * (q_to[i].imag - q_from[i].imag))


@numba.njit(cache=True)
def blend(q_from: np.ndarray, q_to: np.ndarray, step: float, first: int, stop: int, out: np.ndarray) -> None:
    """``out[first:stop]``: ``step`` of the way from ``q_from`` to ``q_to`` (the ``Q`` :func:`margins_run` takes)."""
    for i in range(first, stop):
        re, im = _between(q_from, q_to, step, i)
        out[i] = complex(re, im)


#: a running margin evaluation (:func:`margins_run`): the margins so far; the last point's Re, Im, |L| - 1;
#: whether a non-finite point was seen; whether any point was
GAIN, PHASE, STABILITY, F_UNITY, F_180, RE, IM, MAG, BAD, SEEN = range(10)


def new_run() -> np.ndarray:
    """The state of a margin evaluation before its first grid point."""
    run = np.zeros(10)
    run[[GAIN, PHASE, STABILITY]] = np.inf
    run[[F_UNITY, F_180]] = np.nan
    return run


@numba.njit(cache=True)
def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else (0.0 if x == 0 else np.nan))


@numba.njit(cache=True, error_model="numpy")  # a division by zero gives inf or NaN (judged below), never raises
def margins_run(a: np.ndarray, b: np.ndarray, c: np.ndarray, q_from: np.ndarray, q_to: np.ndarray, step: float,
                freq_hz: np.ndarray, first: int, stop: int, run: np.ndarray) -> None:
    """Points ``first..stop-1`` of the loop ``L = (a + b Q) / (1 + c Q)`` into ``run``, ``Q`` the point
    ``step`` of the way from ``q_from`` to ``q_to`` (both empty: ``L = a``).

    A crossing between neighbours: ``Im L`` changes sign with ``Re L`` negative (gain margin
    ``-20 log10 |Re L|``), ``|L| - 1`` changes sign (phase margin ``180 + angle L``, wrapped to +-180),
    each interpolated linearly; the one closest to 0 dB (0 deg) counts, the first of equals. Runs over
    consecutive ranges give the margins of their union (the last point is carried).
    """
    plugged = q_from.size > 0
    gain, phase, stability = run[GAIN], run[PHASE], run[STABILITY]
    f_unity, f_180 = run[F_UNITY], run[F_180]
    pr, pi, pm = run[RE], run[IM], run[MAG]
    seen = run[SEEN] > 0
    for i in range(first, stop):
        if plugged:  # in reals: numba's complex division takes Smith's branches per point
            qr, qi = _between(q_from, q_to, step, i)
            dr = 1.0 + c[i].real * qr - c[i].imag * qi
            di = c[i].real * qi + c[i].imag * qr
            nr = a[i].real + b[i].real * qr - b[i].imag * qi
            ni = a[i].imag + b[i].real * qi + b[i].imag * qr
            inv = 1.0 / (dr * dr + di * di)
            re, im = (nr * dr + ni * di) * inv, (ni * dr - nr * di) * inv
        else:
            re, im = a[i].real, a[i].imag
        if not (np.isfinite(re) and np.isfinite(im)):
            run[BAD] = 1.0
        stability = min(stability, np.sqrt((1.0 + re) * (1.0 + re) + im * im))
        mag = np.sqrt(re * re + im * im) - 1.0
        if seen:
            if _sign(pi) != _sign(im) and pr + re < 0:
                s = pi / (pi - im)
                g = -20.0 * np.log10(abs(pr + s * (re - pr)))
                if abs(g) < abs(gain):
                    gain, f_180 = g, freq_hz[i - 1] + s * (freq_hz[i] - freq_hz[i - 1])
            if _sign(pm) != _sign(mag):
                t = pm / (pm - mag)
                if pr == 0.0 and pi == 0.0:  # L = 0 exactly: its angle is not defined (numpy's ratio gave NaN)
                    run[BAD] = 1.0
                turn = np.arctan2(pr * im - pi * re, pr * re + pi * im)  # angle(L / L_last), no division
                p = ((np.arctan2(pi, pr) + t * turn) * _DEGREES + 360.0) % 360.0 - 180.0
                if abs(p) < abs(phase):
                    phase, f_unity = p, freq_hz[i - 1] + t * (freq_hz[i] - freq_hz[i - 1])
        pr, pi, pm, seen = re, im, mag, True
    run[GAIN], run[PHASE], run[STABILITY], run[F_UNITY], run[F_180] = gain, phase, stability, f_unity, f_180
    run[RE], run[IM], run[MAG], run[SEEN] = pr, pi, pm, 1.0 if seen else 0.0


def _compile() -> None:
    """Each kernel compiled (or loaded from numba's cache) at import, never on an admission's first unit in a
    real-time loop (loading q_series there took 6 ms)."""
    one = np.ones(1, dtype=complex)
    q_series(np.ones(2), np.ones(1), one, one.copy())
    blend(one, one, 0.5, 0, 1, one.copy())
    margins_run(one, one, one, one, one, 0.5, np.ones(1), 0, 1, new_run())


_compile()

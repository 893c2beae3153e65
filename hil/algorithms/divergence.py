"""Divergence guards of MFX-LMS (ours, ``docs/mfxlms.md``): the growth of ``V_h`` and the phase test.

:class:`GrowthGuard`: the auxiliary-error power rising revolution after revolution; :class:`PhaseGuard`:
the observed per-revolution change of the PES harmonics opposing the model's prediction.
"""

from __future__ import annotations

from collections import deque

import numba
import numpy as np


class GrowthGuard:
    """The growth rule of the divergence guard: the auxiliary-error power ``V_h`` per revolution,
    averaged over ``smoothing`` revolutions, rising in each of ``revolutions`` revolutions to more
    than ``factor`` times its minimum since the guard was (re)started. A jump by more than ``jump``
    in one revolution is a change of the disturbance, not growth: the guard restarts.

    The average matters: one revolution's ``V_h`` at the noise floor scatters 0.4x-2x its mean, and
    its minimum with a chance rise tripped the rule (3 in 340 MFX-LMS starts of the soak).
    """

    def __init__(self, revolutions: int = 3, factor: float = 4.0, jump: float = 3.0, smoothing: int = 5):
        self.factor, self.jump = factor, jump
        self._recent: deque[float] = deque(maxlen=smoothing)  # V_h of the last revolutions
        self._means: deque[float] = deque(maxlen=revolutions + 1)
        self._min = np.inf

    def reset(self) -> None:
        self._recent.clear()
        self._means.clear()
        self._min = np.inf

    def update(self, power: float) -> float | None:
        """Account for one revolution's ``V_h`` while adapting; the growth ratio when the rule trips."""
        if self._recent and power > self.jump * self._recent[-1]:
            self.reset()
        self._recent.append(power)
        if len(self._recent) < self._recent.maxlen:
            return None
        mean = float(sum(self._recent) / len(self._recent))  # plain Python: numpy cost 20 us a revolution here
        m = self._means
        m.append(mean)
        self._min = min(self._min, mean)
        rising = len(m) == m.maxlen and all(m[i] < m[i + 1] for i in range(len(m) - 1))
        if rising and mean > self.factor * self._min:
            return mean / self._min
        return None


@numba.njit(cache=True)
def _window_sum(x: np.ndarray, half: int) -> np.ndarray:
    """Sum of ``x`` over the window ``i - half .. i + half`` of each ``i``, clipped at the ends."""
    out = np.empty(x.size)  # summed directly: a difference of running totals loses the small windows
    for i in range(x.size):  # of harmonics whose amplitudes span decades
        acc = 0.0
        for j in range(max(0, i - half), min(x.size, i + half + 1)):
            acc += x[j]
        out[i] = acc
    return out


@numba.njit(cache=True)
def _pooled_t(stats: np.ndarray, lam: float, pred: np.ndarray, obs: np.ndarray, half: int) -> np.ndarray:
    """Update the forgetting sums ``stats`` = ``[s, p, q, n]`` (rows; ``n`` in ``stats[3, 0]``) of the
    regression of ``obs`` on ``pred`` and return the pooled t-statistics (empty before two revolutions)."""
    h = pred.size
    for i in range(h):
        stats[0, i] = lam * stats[0, i] + np.conj(pred[i]) * obs[i]
        stats[1, i] = lam * stats[1, i] + (pred[i].real ** 2 + pred[i].imag ** 2)
        stats[2, i] = lam * stats[2, i] + (obs[i].real ** 2 + obs[i].imag ** 2)
    stats[3, 0] = lam * stats[3, 0] + 1.0
    n = stats[3, 0].real
    if n < 1.5:
        return np.empty(0)
    p, rss, s_re = np.empty(h), np.empty(h), np.empty(h)
    for i in range(h):
        s = stats[0, i]
        p[i] = max(stats[1, i].real, 1e-300)
        rss[i] = max(stats[2, i].real - (s.real ** 2 + s.imag ** 2) / p[i], 0.0) / (n - 1.0)
        s_re[i] = s.real
    noise = _window_sum(rss, half) / _window_sum(np.ones(h), half)
    return _window_sum(s_re, half) / np.sqrt(_window_sum(p * noise / 2, half) + 1e-300)


@numba.njit(cache=True)
def _phase_t(stats: np.ndarray, lam: float, pred: np.ndarray, lagged: np.ndarray, obs: np.ndarray,
             half: int) -> np.ndarray:
    """The larger of the two regressions' t-statistics per harmonic (lags 0 and 1; empty until both are)."""
    t_now, t_lag = _pooled_t(stats[0], lam, pred, obs, half), _pooled_t(stats[1], lam, lagged, obs, half)
    return np.maximum(t_now, t_lag) if t_now.size and t_lag.size else np.empty(0)


class PhaseGuard:
    """Observed vs predicted per-revolution change of the PES harmonics (complex amplitudes).

    Two regressions of the observed change ``dE(r)`` on the model's prediction
    ``-R_bar dU``: on this revolution's ``dU(r)`` and on the previous one's
    ``dU(r - 1)``. The first is biased towards a false alarm when the
    disturbance itself changes (the adaptation answers it within the
    revolution), the second when successive changes alternate (a fast RLS);
    a fault needs both significantly negative. The t-statistics pool the
    harmonics of a window of ``2 pool + 1`` (a model error is smooth in
    frequency), with the noise from the regressions' residuals.

    A window whose PES harmonics stand at their noise has nothing to diverge from: it alarms only where
    their power ``|E|^2`` exceeds ``excess`` times the noise's, ``|dE|^2 / 2`` (both forgotten as the
    statistics). Measured without it: on a random drive at 1.01 x its floor (floor 18 %, baseline 23 %,
    the commissioned R within 3 deg) both t-statistics of one window drifted from -1 to -3.2 over 40
    revolutions after convergence, and the guard froze a compensator that was not diverging.
    """

    def __init__(self, size: int, threshold: float, forgetting: float = 0.9, pool: int = 4, excess: float = 2.0):
        self.threshold, self.forgetting, self.pool, self.size, self.excess = threshold, forgetting, pool, size, excess
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._pred: np.ndarray | None = None
        self._stats = np.zeros((2, 4, self.size), dtype=complex)  # s, p, q, n for lags 0 and 1
        self._power = np.zeros((2, self.size))  # forgotten sums of |E|^2 and of |dE|^2 / 2 (the noise's)

    def update(self, e: np.ndarray, u: np.ndarray, r_bar: np.ndarray) -> tuple[int, float] | None:
        """Returns ``(index, cos)`` of a harmonic whose phase mismatch exceeds 90 deg, else None."""
        prev, self._prev = self._prev, (e, u)
        if prev is None:
            return None
        obs, pred = e - prev[0], -r_bar * (u - prev[1])
        power = self._power
        power *= self.forgetting
        power[0] += e.real ** 2 + e.imag ** 2
        power[1] += 0.5 * (obs.real ** 2 + obs.imag ** 2)
        lagged, self._pred = self._pred, pred
        if lagged is None:
            return None
        t = _phase_t(self._stats, self.forgetting, pred, lagged, obs, self.pool)
        if not t.size:
            return None
        above_noise = _window_sum(power[0], self.pool) > self.excess * _window_sum(power[1], self.pool)
        t = np.where(above_noise, t, np.inf)
        i = int(np.argmin(t))
        if t[i] < -self.threshold:  # the cos of the window's pooled regression (lag 0)
            s = self._stats[0, 0]
            pooled = complex(_window_sum(s.real, self.pool)[i], _window_sum(s.imag, self.pool)[i])
            return i, float(pooled.real / max(abs(pooled), 1e-300))
        return None

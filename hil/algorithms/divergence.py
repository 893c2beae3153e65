"""Divergence guards of MFX-LMS (ours, ``docs/mfxlms.md``): the growth of ``V_h`` and the phase test.

:class:`GrowthGuard`: the auxiliary-error power rising revolution after revolution; :class:`PhaseGuard`:
the observed per-revolution change of the PES harmonics opposing the model's prediction.
"""

from __future__ import annotations

from collections import deque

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
        mean = float(np.mean(self._recent))
        self._means.append(mean)
        self._min = min(self._min, mean)
        m = np.asarray(self._means)
        if m.size == self._means.maxlen and np.all(np.diff(m) > 0) and m[-1] > self.factor * self._min:
            return m[-1] / self._min
        return None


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
    """

    def __init__(self, size: int, threshold: float, forgetting: float = 0.9, pool: int = 4):
        self.threshold, self.forgetting = threshold, forgetting
        self._box = np.ones(2 * pool + 1)
        self._window = np.convolve(np.ones(size), self._box, "same")
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._pred: np.ndarray | None = None
        self._stats = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]  # s, p, q, n for lags 0 and 1

    def _t(self, stats: list, pred: np.ndarray, obs: np.ndarray) -> np.ndarray | None:
        lam = self.forgetting
        for j, x in enumerate((np.conj(pred) * obs, np.abs(pred) ** 2, np.abs(obs) ** 2, 1.0)):
            stats[j] = lam * stats[j] + x
        s, p, q, n = stats
        if n < 1.5:
            return None
        p = np.maximum(p, 1e-300)
        rss = np.maximum(q - np.abs(s) ** 2 / p, 0.0) / (n - 1.0)
        noise = np.convolve(rss, self._box, "same") / self._window
        return np.convolve(s.real, self._box, "same") / np.sqrt(
            np.convolve(p * noise / 2, self._box, "same") + 1e-300)

    def update(self, e: np.ndarray, u: np.ndarray, r_bar: np.ndarray) -> tuple[int, float] | None:
        """Returns ``(index, cos)`` of a harmonic whose phase mismatch exceeds 90 deg, else None."""
        prev, self._prev = self._prev, (e, u)
        if prev is None:
            return None
        obs, pred = e - prev[0], -r_bar * (u - prev[1])
        lagged, self._pred = self._pred, pred
        if lagged is None:
            return None
        t_now, t_lag = self._t(self._stats[0], pred, obs), self._t(self._stats[1], lagged, obs)
        if t_now is None or t_lag is None:
            return None
        t = np.maximum(t_now, t_lag)
        i = int(np.argmin(t))
        if t[i] < -self.threshold:
            s = self._stats[0][0][i]
            return i, float(s.real / max(abs(s), 1e-300))
        return None

"""Signal-processing pieces the methods share: block filters, a ring buffer, rounding to the wire's step.

- :class:`BlockStateSpace`: a SISO state space run on blocks (the drive's ``R`` and ``C`` in MFX-LMS,
  ``G_hat`` and ``G+^-1`` in ARC), exact to rounding;
- :class:`Ring`: one signal's history indexed by absolute sample;
- :func:`noise_shaped_quantise` (second order, vectorised; MFX-LMS, identification) and
  :class:`ShapedQuantiser` (any order, dithered; ARC): rounding to the DAC/REF step with the
  rounding noise moved where the drive's response is small.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import scipy.linalg

from hil.core import ParameterError

if TYPE_CHECKING:
    import control

    from .repetitive import Plant

ShapingState = tuple[float, float, float, float]
SHAPING_START: ShapingState = (0.0, 0.0, 0.0, 0.0)


def noise_shaped_quantise(values: np.ndarray, lsb: float, state: ShapingState) -> tuple[np.ndarray, ShapingState]:
    """Round ``values`` to multiples of ``lsb`` with second-order error feedback, ``q = u + (1 - q^-1)^2 eps``.

    ``eps`` is a rounding error (``|eps| <= lsb/2``, so ``|q - u| <= 2 lsb``): the
    quantisation noise is moved to high frequency. Vectorised: with ``S`` the
    double cumulative sum of ``u / lsb``, ``q / lsb`` is the second difference of
    ``round(S)`` (then ``eps = round(S) - S``), the same sequence as the recursion
    ``w = u - 2 eps_{k-1} + eps_{k-2}``, ``q = round(w)``. ``state`` (start:
    :data:`SHAPING_START`) carries the sums and the last two rounded values, offset
    by the last one; the updated state is returned for the next block.
    """
    s1, s2, q1, q2 = state
    c1 = s1 + np.cumsum(np.asarray(values, dtype=float) / lsb)
    c2 = s2 + np.cumsum(c1)
    rounded = np.concatenate([[q2, q1], np.rint(c2)])
    q = (rounded[2:] - 2.0 * rounded[1:-1] + rounded[:-2]) * lsb
    last = rounded[-1]
    return q, (float(c1[-1]) if c1.size else s1, float(c2[-1] - last) if c2.size else s2,
               0.0, float(rounded[-2] - last))


class BlockStateSpace:
    """A SISO discrete state space ``(A, B, C, D)`` run on blocks of samples, its state kept between them.

    A block of ``n`` is two products with precomputed block matrices, ``y = O x + T u`` and
    ``x <- A^n x + K_n u`` (``T`` the lower-triangular Toeplitz of the Markov parameters,
    ``K_n = [A^{n-1} B ... B]``), exact to rounding; they are built for ``max_block`` samples and
    rebuilt for a longer block.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray | float, max_block: int = 1):
        self._abcd = tuple(np.atleast_2d(np.asarray(m, dtype=float)) for m in (a, b, c, d))
        self.x = np.zeros(self._abcd[0].shape[0])
        self._build(max(1, int(max_block)))

    @classmethod
    def of(cls, system: control.StateSpace, max_block: int) -> BlockStateSpace:
        return cls(system.A, system.B, system.C, system.D, max_block)

    def _build(self, m: int) -> None:
        a, b, c, d = self._abcd
        powers = [np.eye(a.shape[0])]
        for _ in range(m):
            powers.append(a @ powers[-1])
        self._obs = np.vstack([c @ p for p in powers[:m]])
        markov = np.concatenate([[d[0, 0]], [(c @ p @ b)[0, 0] for p in powers[:m - 1]]])
        self._toeplitz = np.tril(scipy.linalg.toeplitz(markov))
        self._powers = np.array(powers)  # A^0 .. A^m
        self._ctrb = np.hstack([p @ b for p in powers[m - 1::-1]])  # [A^{m-1} b ... b]
        self.max_block = m

    def reset(self) -> None:
        self.x[:] = 0.0

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(O, T, [A^0 .. A^m], K_m, x)`` for a compiled core (which advances ``x`` in place)."""
        return self._obs, self._toeplitz, self._powers, self._ctrb, self.x

    def step(self, u: np.ndarray) -> np.ndarray:
        """Output for the input block ``u``, advancing the state."""
        n = len(u)
        if n > self.max_block:
            self._build(n)
        y = self._obs[:n] @ self.x + self._toeplitz[:n, :n] @ u
        self.x = self._powers[n] @ self.x + self._ctrb[:, self._ctrb.shape[1] - n:] @ u
        return y


class Ring:
    """Ring buffer of one signal, indexed by absolute sample; zeros before the first sample.

    Every value is stored twice (at ``i mod C`` and ``i mod C + C``) so any window of at most
    ``C`` samples is one contiguous slice.
    """

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.buf = np.zeros(2 * self.capacity)
        self.count = 0
        self._windows: dict[tuple[int, int], np.ndarray] = {}

    def reset(self) -> None:
        self.buf[:] = 0.0
        self.count = 0

    def push(self, values: np.ndarray) -> None:
        n, c = len(values), self.capacity
        p = self.count % c
        if p + n <= c:
            self.buf[p:p + n] = values
            self.buf[p + c:p + c + n] = values
        else:
            idx = (p + np.arange(n)) % c
            self.buf[idx] = values
            self.buf[idx + c] = values
        self.count += n

    def _span(self, first: int, stop: int) -> np.ndarray:
        """``x_first .. x_{stop-1}`` (all pushed, at most ``capacity`` old)."""
        if stop > self.count or first < self.count - self.capacity:
            raise RuntimeError("ring buffer read outside its history")  # a bug, not a user error
        p = first % self.capacity
        return self.buf[p:p + stop - first]

    def fir(self, taps: np.ndarray, lag: int, start: int, n: int) -> np.ndarray:
        """``y_s = sum_i taps[i] x_{s - lag - i}`` for ``s`` in ``[start, start + n)``."""
        return np.convolve(self._span(start - lag - taps.size + 1, start + n - lag), taps, mode="valid")

    def window(self, start: int, n: int, width: int) -> np.ndarray:
        """Rows ``[x_s, x_{s-1}, ..., x_{s-width+1}]`` for ``s`` in ``[start, start + n)`` (pushed)."""
        vals = self._span(start - width + 1, start + n)
        key = (n, width)
        if key not in self._windows:
            self._windows[key] = np.arange(n)[:, None] + np.arange(width - 1, -1, -1)[None, :]
        return vals[self._windows[key]]


def noise_shaping_filter(plant: Plant, order: int, points: int = 1 << 14) -> np.ndarray:
    """Monic FIR ``F = 1 + sum_i c_i z^-i`` of ``order`` minimising ``int |G_hat|^2 |F|^2`` (ours).

    The prediction-error filter of a process with spectrum ``|G_hat|^2`` (Levinson on its
    autocorrelation): the rounding noise ``F e`` of :class:`ShapedQuantiser` then reaches the PES
    through ``G_hat`` with the least variance an FIR of that order allows.
    """
    if int(order) != order or order < 0:
        raise ParameterError("order", order, "integer >= 0")
    f = (np.arange(points) + 0.5) * plant.fs_hz / (2 * points)
    weight = np.abs(plant.response(f)) ** 2
    th = 2 * np.pi * f / plant.fs_hz
    r = np.array([np.mean(weight * np.cos(k * th)) for k in range(int(order) + 1)])
    if order == 0:
        return np.ones(1)
    return np.concatenate([[1.0], scipy.linalg.solve_toeplitz(r[:-1], -r[1:])])


class ShapedQuantiser:
    """Rounding to multiples of ``lsb`` with dithered error feedback (ours; a noise-shaping quantiser).

    ``u_k = v_k + sum_i c_i e_{k-i}``, ``y_k = lsb round(u_k / lsb + d_k)``, ``e_k = y_k - u_k``,
    so ``y = v + F e`` with ``F = 1 + sum_i c_i z^-i`` (:func:`noise_shaping_filter`): the
    rounding noise goes where the drive's ``R`` is small. ``d_k`` is uniform dither of ±1/2 step
    (seeded; none when ``F = 1``): without it an input far below one step gives idle tones near
    ``(|v|/lsb) fs``, i.e. at low frequency. The perez2008 injections (tens of uA) are far below
    the wire's DAC step (244 uA): plain rounding loses them (white rounding noise would add 2.8 %
    of track 3-sigma through ``R``); orders 1, 2, 3 add 0.97, 0.41, 0.33 % (``(1 - z^-1)^2``:
    0.49 %). ``|y| <= limit`` (on the grid).
    """

    def __init__(self, lsb: float, shaping: np.ndarray, limit: float, seed: int = 0):
        if not (np.isfinite(lsb) and lsb > 0):
            raise ParameterError("dac_lsb", lsb, "> 0 (finite)")
        self.lsb, self.seed = float(lsb), int(seed)
        self.top = np.floor(limit / lsb) * lsb
        self.c = np.ascontiguousarray(np.asarray(shaping, dtype=float)[1:])
        self.past = np.zeros(len(self.c))  # e_{k-1}, ..., e_{k-n} (reset in place: a compiled caller keeps it)
        self.reset()

    def reset(self) -> None:
        self.past[:] = 0.0
        self.rng = np.random.default_rng(self.seed)

    def step(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if not self.c.size:
            return np.clip(self.lsb * np.round(v / self.lsb), -self.top, self.top)
        out = np.empty(v.size)
        _shaped_rounding(v, self.rng.random(v.size) - 0.5, self.c, self.past, self.lsb, self.top, out)
        return out


@numba.njit(cache=True)
def _shaped_rounding(v: np.ndarray, dither: np.ndarray, c: np.ndarray, past: np.ndarray, lsb: float, top: float,
                     out: np.ndarray) -> None:
    """:class:`ShapedQuantiser`'s recursion, sample by sample (``past`` carried in place)."""
    n = c.size
    bound = 2 * lsb
    for k in range(v.size):
        u = v[k]
        for i in range(n):
            u += c[i] * past[i]
        y = min(top, max(-top, lsb * np.rint(u / lsb + dither[k])))
        for i in range(n - 1, 0, -1):
            past[i] = past[i - 1]
        past[0] = min(bound, max(-bound, y - u))  # bounded even when clipped
        out[k] = y



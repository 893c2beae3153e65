"""ARC's PES block, compiled (numba): per chunk the estimator, ``K_o``, ``D``, the regressor, ``Q`` and the update.

The same computation as :class:`~.arc.ArcCompensator`'s reference path (:mod:`.repetitive_filters`: ring
buffers and block state spaces, a dozen numpy calls per chunk), phase by phase in the same order, with
every ring in one flat buffer indexed by absolute sample (all of them advance by the chunk together) and
each state space run sample by sample: equal to rounding. Each chunk's rows update the adaptive filter's
weights here (inverse QR-RLS with the margin penalty's pseudo-rows, or NLMS), and the estimate is bounded
after each update; taking ``theta`` from it once per block (directly or through the margin guard) stays in
:class:`~.arc.ArcCompensator`. See ``docs/arc.md`` ("Cost").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba
import numpy as np

from hil.model.rational import sos_state_space

from .adaptive_filters import _qrrls_rows
from .dsp import _shaped_rounding

if TYPE_CHECKING:
    from .dsp import ShapedQuantiser
    from .repetitive import Plant, RepetitiveDesign

_V, _VO, _DW, _PSI = 0, 1, 2, 3  # rings: the applied v, v_o, D w_hat, psi; then K_o's r_k, then D's x_k


class ArcSignals:
    """State and layout of the compiled signal path of one compensator (see the module doc)."""

    def __init__(self, design: RepetitiveDesign, plant: Plant, taps: int, max_chunk: int, limit: float,
                 quantiser: ShapedQuantiser | None):
        stages = design.stages
        c = max_chunk
        caps = [plant.delay + c, plant.delay + c, max(plant.delay, taps) + c, taps + c]
        caps += [s.history + c for s in stages]
        caps += [s.delay + s.q.size // 2 + c for s in stages]
        self.cap = 2 ** np.ceil(np.log2(caps)).astype(np.int64)  # powers of two: a slot is a mask
        self.off = np.concatenate([[0], np.cumsum(2 * self.cap)[:-1]]).astype(np.int64)
        self.mem = np.zeros(int(2 * self.cap.sum()))  # each value twice: any window is one contiguous run
        firs = [(f, lag) for s in stages for f, lag in ((s.t, s.t_lag), (s.a, s.a_lag), (s.q, s.q_lag))]
        self.taps = np.concatenate([f for f, _ in firs]).astype(float)
        self.tlen = np.array([f.size for f, _ in firs], dtype=np.int64)
        self.toff = np.concatenate([[0], np.cumsum(self.tlen)[:-1]]).astype(np.int64)
        self.tlag = np.array([lag for _, lag in firs], dtype=np.int64)
        self.plant = _flat_state_space(plant.sos())
        self.g_plus_inv = _flat_state_space(design.g_plus_inv)
        self.x_plant = np.zeros((3, self.plant[0].shape[0]))  # G_hat's state: estimator, desired, regressor
        self.x_gpi = np.zeros(self.g_plus_inv[0].shape[0])
        self.delay, self.ntaps, self.stages, self.limit = plant.delay, int(taps), len(stages), float(limit)
        self.quantiser = quantiser
        self.count = 0
        self.sums = np.zeros(4)  # a chunk's sum w_hat^2, psi^2, error^2; samples clipped
        self.phi, self.error = np.empty((c, taps)), np.empty(c)  # a chunk's regressor rows and errors
        self.counts = np.zeros(2, dtype=np.int64)  # a block's samples updated, samples clipped
        q = quantiser
        self._shaped = q is not None and q.c.size > 0
        self._layout = (self.mem, self.off, self.cap, self.taps, self.toff, self.tlen, self.tlag, *self.plant,
                        self.x_plant, *self.g_plus_inv, self.x_gpi, self.stages, self.delay, self.ntaps, self.limit,
                        q is not None, self._shaped, q.c if self._shaped else _EMPTY,
                        q.past if self._shaped else _EMPTY, q.lsb if q is not None else 1.0,
                        q.top if q is not None else 0.0, self.phi, self.error, self.sums, self.counts)
        self._compile()

    def _compile(self) -> None:
        """Compile (or load from numba's cache) now, on copies of the state: not on the first PES block, where
        a compilation of seconds would trip a real-time drive's watchdog."""
        one, w = np.zeros(1), np.zeros(self.ntaps)
        layout = tuple(x.copy() if isinstance(x, np.ndarray) else x for x in self._layout)
        adapt = Adaptation(QRRLS, w.copy(), np.eye(self.ntaps), penalty=np.zeros((1, self.ntaps)))
        _arc_block(one, 0, 1, w, np.zeros(1), np.zeros(1), np.zeros(3), *layout, *adapt.args)  # dither: one

    def reset(self) -> None:
        self.mem[:] = 0.0
        self.x_plant[:] = 0.0
        self.x_gpi[:] = 0.0
        self.count = 0

    def block(self, y: np.ndarray, theta: np.ndarray, max_chunk: int, adapt: Adaptation | None,
              powers: np.ndarray) -> tuple[np.ndarray, int, int]:
        """Injection ``v`` for the PES block ``y`` with ``Q = theta``, chunk after chunk of ``max_chunk``; with
        ``adapt`` also each chunk's regressor rows, error and update of the adaptive filter's weights (in place).
        ``powers`` (``w_hat``, ``psi``, error) are the per-chunk running means, updated in place.

        Returns ``(v, samples of the chunks updated, samples clipped)``.
        """
        n = y.size
        v = np.empty(n)
        dither = self.quantiser.rng.random(n) - 0.5 if self._shaped else _EMPTY
        _arc_block(np.ascontiguousarray(y, dtype=float), self.count, max_chunk,
                   np.ascontiguousarray(theta, dtype=float), dither, v, powers, *self._layout,
                   *(_NO_ADAPTATION if adapt is None else adapt).args)
        self.count += n
        return v, int(self.counts[0]), int(self.counts[1])


_NO_PENALTY = np.zeros((0, 1))
_EMPTY = np.zeros(0)
_NO_SPECTRUM = np.zeros(0, dtype=complex)


@dataclass(frozen=True)
class Adaptation:
    """What :meth:`ArcSignals.block` needs to update ``Q``'s adaptive filter: ``mode`` 0 frozen, 1 normalised
    LMS (``step_size``, ``eps``), 2 inverse QR-RLS (``upper``, ``forgetting``, ``scale``, and the margin
    penalty's pseudo-rows ``penalty`` with ``penalty_weight``, ``penalty_state`` = [next row, data rows
    since the last]); ``rows`` the last rows of each chunk it sees (0: all); after each update the weights
    are bounded (the coefficient ball ``q_bound``, then the bound (31): ``|t_o + t_q Theta| <= t_bound`` on
    the ``nfft`` grid, :meth:`~.arc.ArcCompensator._bounded`). ``weights``, ``upper`` and ``penalty_state``
    are the compensator's own, updated in place."""

    mode: int
    weights: np.ndarray
    upper: np.ndarray
    forgetting: float = 1.0
    scale: float = 1.0
    rows: int = 0
    step_size: float = 0.0
    eps: float = 1.0
    penalty: np.ndarray = field(default_factory=lambda: _NO_PENALTY)
    penalty_weight: float = 0.0
    penalty_state: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=np.int64))
    q_bound: float = np.inf
    t_o: np.ndarray = field(default_factory=lambda: _NO_SPECTRUM)
    t_q: np.ndarray = field(default_factory=lambda: _NO_SPECTRUM)
    t_bound: float = np.inf
    nfft: int = 0

    @functools.cached_property
    def args(self) -> tuple:
        """The kernel's arguments, in its order (made once: the compensator keeps this object per state)."""
        return (self.mode, self.weights, self.upper, self.forgetting, self.scale, self.rows, self.step_size,
                self.eps, self.penalty, self.penalty_weight, self.penalty_state, self.q_bound, self.t_o, self.t_q,
                self.t_bound, self.nfft)


FROZEN, NLMS, QRRLS = 0, 1, 2
PENALTY_ROWS = 5  # data rows of the inverse QR-RLS per pseudo-row of the margin penalty
_NO_ADAPTATION = Adaptation(-1, np.zeros(1), np.zeros((1, 1)))


def _flat_state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    a, b, c, d = sos_state_space(sos)
    return (np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(np.ravel(b), dtype=float),
            np.ascontiguousarray(np.ravel(c), dtype=float), float(np.ravel(d)[0]))


@numba.njit(cache=True)
def _slot(cap, ring, j):
    return j & (cap[ring] - 1)  # in [0, cap) for negative j too (two's complement)


@numba.njit(cache=True)
def _value(mem, off, cap, ring, j):
    return mem[off[ring] + _slot(cap, ring, j)]


@numba.njit(cache=True)
def _store(mem, off, cap, ring, j, value):
    p = off[ring] + _slot(cap, ring, j)
    mem[p] = value
    mem[p + cap[ring]] = value


@numba.njit(cache=True)
def _newest(off, cap, ring, s, m):
    """Position of ``x_s`` at the end of a contiguous run holding ``x_{s-m+1} .. x_s`` (each value stored twice)."""
    return off[ring] + _slot(cap, ring, s - m + 1) + m - 1


@numba.njit(cache=True)
def _backward_dot(mem, newest, coef, c0, m):
    """``sum_i coef[c0 + i] mem[newest - i]`` for ``i < m``."""
    acc = 0.0
    for i in range(m):
        acc += coef[c0 + i] * mem[newest - i]
    return acc


@numba.njit(cache=True)
def _fir(mem, off, cap, ring, taps, toff, tlen, tlag, f, s):
    """``sum_i taps_f[i] x_{s - lag_f - i}`` on ``ring`` (``Ring.fir`` for one sample)."""
    return _backward_dot(mem, _newest(off, cap, ring, s - tlag[f], tlen[f]), taps, toff[f], tlen[f])


@numba.njit(cache=True)
def _state_space(a, b, c, d, x, u):
    """One sample of ``y = C x + D u``, ``x <- A x + B u`` (``x`` in place, no allocation). ``A`` is the block
    lower-triangular cascade of :func:`~hil.model.rational.sos_state_space`, two states a section: sections
    are updated from the last up, each reading only its own states and those of the sections before it (the
    zeros above are skipped: the same sums)."""
    m = x.size
    y = d * u
    for i in range(m):
        y += c[i] * x[i]
    for i in range(m - 2, -1, -2):
        r0, r1 = b[i] * u, b[i + 1] * u
        for j in range(i + 2):
            r0 += a[i, j] * x[j]
            r1 += a[i + 1, j] * x[j]
        x[i], x[i + 1] = r0, r1
    return y


@numba.njit(cache=True)
def _arc_chunk(y, s0, mem, off, cap, taps, toff, tlen, tlag, pa, pb, pc, pd, xp, ga, gb, gc, gd, xg, stages,
               delay, ntaps, theta, weights, adapt, limit, quantise, shaped, qc, qpast, lsb, top, dither, v, phi,
               error, sums):
    n = y.size
    w_hat = np.empty(n)
    for t in range(n):  # the estimator, Fig. 3: w_hat = y - G_hat v (past v only: delay >= n)
        w_hat[t] = y[t] - _state_space(pa, pb, pc, pd, xp[0], _value(mem, off, cap, _V, s0 + t - delay))
    x = np.empty(n)  # K_o = kappa_o G+^-1, the recursion (18), stages in reverse
    for t in range(n):
        x[t] = _state_space(ga, gb, gc, gd, xg, w_hat[t])
    k_o = np.zeros(n)
    for k in range(stages - 1, -1, -1):
        ring = 4 + k
        for t in range(n):
            _store(mem, off, cap, ring, s0 + t, x[t] + _fir(mem, off, cap, ring, taps, toff, tlen, tlag, 3 * k,
                                                          s0 + t))
        for t in range(n):
            s = s0 + t
            k_o[t] += _fir(mem, off, cap, ring, taps, toff, tlen, tlag, 3 * k + 1, s)
            x[t] = _value(mem, off, cap, ring, s) - _fir(mem, off, cap, ring, taps, toff, tlen, tlag, 3 * k + 2, s)
    v_o = -k_o
    dw = w_hat.copy()  # D = prod_k (1 - q_k z^-P_k), eq. (13)
    for k in range(stages):
        ring = 4 + stages + k
        for t in range(n):
            _store(mem, off, cap, ring, s0 + t, dw[t])
        for t in range(n):
            dw[t] -= _fir(mem, off, cap, ring, taps, toff, tlen, tlag, 3 * k + 2, s0 + t)
    for t in range(n):
        _store(mem, off, cap, _DW, s0 + t, dw[t])
    clipped = 0
    for t in range(n):  # K(Q) = K_o + Q D, eq. (25)
        acc = v_o[t] - _backward_dot(mem, _newest(off, cap, _DW, s0 + t, ntaps), theta, 0, ntaps)  # a Ring.window row
        if not np.isfinite(acc) or abs(acc) > limit:
            clipped += 1
            acc = 0.0 if np.isnan(acc) else min(max(acc, -limit), limit)
        v[t] = acc
    if quantise:  # the value the drive applies: the estimator's input
        if shaped:
            raw = v.copy()
            _shaped_rounding(raw, dither, qc, qpast, lsb, top, v)
        else:
            for t in range(n):
                v[t] = min(max(lsb * np.rint(v[t] / lsb), -top), top)
    w2 = 0.0
    for t in range(n):
        _store(mem, off, cap, _V, s0 + t, v[t])
        w2 += w_hat[t] * w_hat[t]
    sums[0], sums[1], sums[2], sums[3] = w2, 0.0, 0.0, clipped
    if not adapt:
        return
    psi2 = 0.0
    e2 = 0.0
    for t in range(n):
        s = s0 + t
        desired = w_hat[t] + _state_space(pa, pb, pc, pd, xp[1], _value(mem, off, cap, _VO, s - delay))  # eq. (28)
        _store(mem, off, cap, _VO, s, v_o[t])
        psi = _state_space(pa, pb, pc, pd, xp[2], _value(mem, off, cap, _DW, s - delay))  # G_hat D w_hat
        _store(mem, off, cap, _PSI, s, psi)
        psi2 += psi * psi
        last = _newest(off, cap, _PSI, s, ntaps)
        acc = desired
        for i in range(ntaps):
            phi[t, i] = mem[last - i]
            acc -= phi[t, i] * weights[i]
        error[t] = acc
        e2 += acc * acc
    sums[1], sums[2] = psi2, e2


@numba.njit(cache=True)
def _arc_block(y, s0, max_chunk, theta, dither, v, powers, mem, off, cap, taps, toff, tlen, tlag, pa, pb, pc, pd,
               xp, ga, gb, gc, gd, xg, stages, delay, ntaps, limit, quantise, shaped, qc, qpast, lsb, top, phi,
               error, sums, counts, mode, weights, upper, forgetting, scale, rows, step_size, eps, penalty,
               penalty_weight, penalty_state, q_bound, t_o, t_q, t_bound, nfft):
    """The chunks of a block: each one's signal path (:func:`_arc_chunk`), running means and update (with the
    margin penalty's pseudo-row once ``PENALTY_ROWS`` data rows have passed, sized for them)."""
    adapt = mode >= 0
    counts[:] = 0
    dw = np.zeros(ntaps)
    for i in range(0, y.size, max_chunk):
        n = min(max_chunk, y.size - i)
        chunk_dither = dither[i:i + n] if shaped else dither
        _arc_chunk(y[i:i + n], s0 + i, mem, off, cap, taps, toff, tlen, tlag, pa, pb, pc, pd, xp, ga, gb, gc, gd,
                   xg, stages, delay, ntaps, theta, weights, adapt, limit, quantise, shaped, qc, qpast, lsb, top,
                   chunk_dither, v[i:i + n], phi, error, sums)
        counts[1] += int(sums[3])
        powers[0] += 0.01 * (sums[0] / n - powers[0])
        if not adapt:
            continue
        powers[1] += 0.01 * (sums[1] / n - powers[1])
        powers[2] += 0.01 * (sums[2] / n - powers[2])
        if mode == FROZEN or not np.all(np.isfinite(error[:n])):
            continue
        first = 0 if rows == 0 else max(0, n - rows)
        if mode == QRRLS:
            dw[:] = 0.0
            _qrrls_rows(upper, forgetting, phi[first:n], error[first:n], scale, dw)
            for k in range(ntaps):
                weights[k] += dw[k]
            penalty_state[1] += n - first
            if penalty.shape[0] and penalty_state[1] >= PENALTY_ROWS:
                j = penalty_state[0]
                penalty_state[0] = (j + 1) % penalty.shape[0]
                row = penalty[j:j + 1] * np.sqrt(penalty.shape[0] * penalty_state[1] * penalty_weight * powers[1])
                target = np.zeros(1)
                for k in range(ntaps):
                    target[0] -= row[0, k] * weights[k]
                dw[:] = 0.0
                _qrrls_rows(upper, forgetting, row, target, scale, dw)
                for k in range(ntaps):
                    weights[k] += dw[k]
                penalty_state[1] = 0
        else:  # normalised LMS, its block form: the rows' changes summed
            for r in range(first, n):
                norm = eps
                for k in range(ntaps):
                    norm += phi[r, k] * phi[r, k]
                g = step_size * error[r] / norm
                for k in range(ntaps):
                    weights[k] += g * phi[r, k]
        _bound(weights, q_bound, t_o, t_q, t_bound, nfft)
        counts[0] += n


@numba.njit(cache=True)
def _product(a, b):
    """``a b`` as (real, imaginary), without the C99 special cases of numba's complex product."""
    return a.real * b.real - a.imag * b.imag, a.real * b.imag + a.imag * b.real


@numba.njit(cache=True)
def _bound(w, q_bound, t_o, t_q, t_bound, nfft):
    """``ArcCompensator._bounded`` in place: into the coefficient ball, then scaled to the bound (31)."""
    if nfft == 0:
        return
    norm = np.sqrt(np.sum(w * w))
    if norm > q_bound:
        w *= q_bound / norm
    spectrum = np.fft.rfft(w, nfft)  # pocketfft compiled in (rocket-fft), as the reference's
    over = False  # |t_o + t_q Theta|^2 > t_bound^2 anywhere (real arithmetic: no complex abs or product)
    limit = t_bound * t_bound
    for i in range(t_o.size):
        br, bi = _product(t_q[i], spectrum[i])
        re, im = t_o[i].real + br, t_o[i].imag + bi
        if re * re + im * im > limit:
            over = True
            break
    if not over:
        return
    scale = 1.0
    for i in range(t_o.size):
        br, bi = _product(t_q[i], spectrum[i])
        ar, ai = t_o[i].real, t_o[i].imag
        c2 = br * br + bi * bi
        if c2 > 0:
            c1 = 2 * (ar * br + ai * bi)
            c0 = ar * ar + ai * ai - limit
            scale = min(scale, (-c1 + np.sqrt(c1 * c1 - 4 * c2 * c0)) / (2 * c2))
    if scale < 1.0:
        w *= scale * (1 - 1e-9)

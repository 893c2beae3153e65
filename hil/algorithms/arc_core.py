"""ARC's signal path for one chunk, compiled (numba): the estimator, ``K_o``, ``D``, the regressor and ``Q``.

The same computation as :class:`~.arc.ArcCompensator`'s reference path (:mod:`.repetitive_filters`: ring
buffers and block state spaces, a dozen numpy calls per chunk), phase by phase in the same order, with
every ring in one flat buffer indexed by absolute sample (all of them advance by the chunk together) and
each state space run sample by sample: equal to rounding. What changes ``theta`` (the inverse QR-RLS
update, the bounds, the margin guard) stays in :class:`~.arc.ArcCompensator`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

from hil.model.rational import sos_state_space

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
        self.cap = np.array(caps, dtype=np.int64)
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
        self.sums = np.zeros(4)  # sum w_hat^2, psi^2, error^2; samples clipped
        self._compile()

    def _compile(self) -> None:
        """Compile (or load from numba's cache) now, on copies of the state: not on the first PES block, where
        a compilation of seconds would trip a real-time drive's watchdog."""
        one, w, scratch = np.zeros(1), np.zeros(self.ntaps), np.zeros(0)
        _arc_chunk(one, 0, self.mem.copy(), self.off, self.cap, self.taps, self.toff, self.tlen, self.tlag,
                   *self.plant, self.x_plant.copy(), *self.g_plus_inv, self.x_gpi.copy(), self.stages, self.delay,
                   self.ntaps, w, w, True, self.limit, False, False, scratch, scratch, 1.0, 0.0, scratch, np.zeros(1),
                   np.zeros((1, self.ntaps)), np.zeros(1), np.zeros(4))

    def reset(self) -> None:
        self.mem[:] = 0.0
        self.x_plant[:] = 0.0
        self.x_gpi[:] = 0.0
        self.count = 0

    def chunk(self, y: np.ndarray, theta: np.ndarray, weights: np.ndarray | None, phi: np.ndarray,
              error: np.ndarray) -> np.ndarray:
        """Injection ``v`` for the PES chunk ``y`` with ``Q = theta``; with ``weights`` (adapting) also the
        regressor rows ``phi`` and the error against ``weights`` (filled in place). :attr:`sums` holds the
        chunk's sums of squares and its clipped count."""
        n = y.size
        q = self.quantiser
        shaped = q is not None and q.c.size > 0
        dither = q.rng.random(n) - 0.5 if shaped else np.zeros(0)
        v = np.empty(n)
        adapt = weights is not None
        _arc_chunk(np.ascontiguousarray(y, dtype=float), self.count, self.mem, self.off, self.cap, self.taps,
                   self.toff, self.tlen, self.tlag, *self.plant, self.x_plant, *self.g_plus_inv, self.x_gpi,
                   self.stages, self.delay, self.ntaps, np.ascontiguousarray(theta, dtype=float),
                   np.ascontiguousarray(weights if adapt else theta, dtype=float), adapt, self.limit,
                   q is not None, shaped, q.c if shaped else np.zeros(0), q.past if shaped else np.zeros(0),
                   q.lsb if q is not None else 1.0, q.top if q is not None else 0.0, dither, v, phi, error,
                   self.sums)
        self.count += n
        return v


def _flat_state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    a, b, c, d = sos_state_space(sos)
    return (np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(np.ravel(b), dtype=float),
            np.ascontiguousarray(np.ravel(c), dtype=float), float(np.ravel(d)[0]))


@numba.njit(cache=True)
def _slot(cap, ring, j):
    return (j % cap[ring] + cap[ring]) % cap[ring]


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
    """One sample of ``y = C x + D u``, ``x <- A x + B u`` (``x`` in place)."""
    m = x.size
    y = d * u
    for i in range(m):
        y += c[i] * x[i]
    nxt = np.empty(m)
    for i in range(m):
        acc = b[i] * u
        for j in range(m):
            acc += a[i, j] * x[j]
        nxt[i] = acc
    x[:] = nxt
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

"""Adaptive FIR weight updates: LMS, NLMS, RLS (eq. 20 of Shahsavari 2014) and inverse QR-RLS.

Convention: the a priori error is ``error = desired - weights @ regressor``;
``update`` applies the weight change and returns it.

A 2-D ``regressor`` (``B`` rows) with ``B`` errors, all formed with the current
weights, is a block: LMS and NLMS apply the summed (block LMS) change; the RLS
variants apply the rows one after the other, correcting each error for the
weight change made by the rows before it, which is exactly sample-by-sample RLS.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numba
import numpy as np

from hil.core import ParameterError

CORES = ("compiled", "numpy")


def _positive(field: str, value: float) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ParameterError(field, value, "> 0")
    return float(value)


def _forgetting(value: float) -> float:
    if not 0 < value <= 1:
        raise ParameterError("forgetting", value, "(0, 1]")
    return float(value)


class AdaptiveFilter(ABC):
    """Weights of an FIR (linear-in-parameters) filter and their update."""

    weights: np.ndarray

    def __init__(self, n: int):
        if int(n) != n or n < 1:
            raise ParameterError("n", n, "integer >= 1")
        self.weights = np.zeros(int(n))

    @abstractmethod
    def update(self, regressor: np.ndarray, error: float | np.ndarray,
               step_size: float | None = None) -> np.ndarray:
        """Apply and return the weight change for ``error = desired - weights @ regressor``."""

    def state(self) -> dict[str, Any]:
        """JSON-serialisable state (weights and any gain matrix)."""
        return {"weights": self.weights.tolist()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned."""
        w = np.asarray(state["weights"], dtype=float)
        if w.shape != self.weights.shape:
            raise ParameterError("weights", f"shape {w.shape}", f"shape {self.weights.shape}")
        self.weights = w.copy()


class Lms(AdaptiveFilter):
    """Least mean squares: ``dw = mu x e`` (block: ``mu X^T e``)."""

    def __init__(self, n: int, step_size: float):
        super().__init__(n)
        self.step_size = _positive("step_size", step_size)

    def update(self, regressor, error, step_size=None):
        mu = self.step_size if step_size is None else float(step_size)
        x, e = np.asarray(regressor, dtype=float), np.asarray(error, dtype=float)
        dw = mu * (x.T @ e if x.ndim == 2 else x * e)
        self.weights += dw
        return dw


class Nlms(Lms):
    """Normalised LMS: ``dw = mu x e / (eps + x^T x)`` (block: summed over the rows)."""

    def __init__(self, n: int, step_size: float, eps: float = 1e-12):
        super().__init__(n, step_size)
        self.eps = _positive("eps", eps)

    def update(self, regressor, error, step_size=None):
        x = np.asarray(regressor, dtype=float)
        norm = self.eps + np.einsum("...i,...i->...", x, x)
        return super().update(x, np.asarray(error, dtype=float) / norm, step_size)


class _SequentialRls(AdaptiveFilter):
    """Shared row loop of the RLS variants; subclasses give the gain and propagate P."""

    def __init__(self, n: int, forgetting: float, delta: float):
        super().__init__(n)
        self.forgetting = _forgetting(forgetting)
        self.delta = _positive("delta", delta)

    @abstractmethod
    def _gain(self, x: np.ndarray) -> np.ndarray:
        """Gain ``P x / (gamma + x^T P x)``; updates P to the next sample."""

    def update(self, regressor, error, step_size=None):
        x = np.atleast_2d(np.asarray(regressor, dtype=float))
        e = np.atleast_1d(np.asarray(error, dtype=float))
        scale = 1.0 if step_size is None else float(step_size)
        dw = np.zeros_like(self.weights)
        for xi, ei in zip(x, e, strict=True):
            dw += scale * self._gain(xi) * (ei - dw @ xi)  # a priori error with the current weights
        self.weights += dw
        return dw


class Rls(_SequentialRls):
    """Exponentially weighted RLS; P propagated by eq. (20), ``P_0 = delta I``.

    ``step_size`` (default 1) scales the weight change only.
    """

    def __init__(self, n: int, forgetting: float = 1.0, delta: float = 100.0):
        super().__init__(n, forgetting, delta)
        self.p = np.eye(self.weights.size) * self.delta

    def _gain(self, x):
        px = self.p @ x
        gain = px / (self.forgetting + x @ px)
        self.p -= np.outer(gain, px)  # eq. (20)
        self.p /= self.forgetting
        return gain

    def state(self):
        return super().state() | {"p": self.p.tolist()}

    def set_state(self, state):
        super().set_state(state)
        self.p = np.asarray(state["p"], dtype=float)


class InverseQrRls(_SequentialRls):
    """Inverse QR-RLS (Sayed, *Fundamentals of Adaptive Filtering*): propagates ``P^{1/2}``.

    The lower-triangular Cholesky factor ``L`` (``P = L L^T``) is updated by
    the orthogonal rotation of the pre-array to the post-array::

        [1  g^{-1/2} x^T L]          [T_0              0    ]
        [0  g^{-1/2} L    ]  Theta = [gain T_0    L_next    ]

    with ``g`` the forgetting factor and ``T_0^2 = 1 + x^T P x / g``. Theta is the
    sequence of Givens rotations of column 0 with columns ``n, n-1, ..., 1``,
    which keeps ``L_next`` lower triangular. Their products telescope, so the
    whole sequence is evaluated in closed form (vectorised, O(n^2)): with
    ``a = g^{-1/2} L^T x``, ``T_j^2 = 1 + sum_{l >= j} a_l^2`` and the reverse
    cumulative sums ``S_j = sum_{m >= j} a_m b_m`` of the columns ``b`` of
    ``g^{-1/2} L``, the new columns are
    ``T_{j+1}/T_j b_j - a_j/(T_j T_{j+1}) S_{j+1}`` and the gain is ``S_0 / T_0^2``.

    ``core``: ``"compiled"`` (:func:`_qrrls_rows`, numba: every row of a block in one call, on
    :attr:`upper` ``= L^T``) or ``"numpy"`` (the reference it is tested against, on ``L``; equal to
    rounding). :attr:`sqrt_p` is ``L`` for both.
    """

    def __init__(self, n: int, forgetting: float = 1.0, delta: float = 100.0, core: str = "compiled"):
        super().__init__(n, forgetting, delta)
        if core not in CORES:
            raise ParameterError("core", core, " | ".join(CORES))
        self.core = core
        self.sqrt_p = np.eye(self.weights.size) * np.sqrt(self.delta)
        if core == "compiled":  # compile (or load from numba's cache) now, not on the first PES block
            _qrrls_rows(self.upper.copy(), self.forgetting, np.zeros((1, n)), np.zeros(1), 1.0, np.zeros(n))

    @property
    def sqrt_p(self) -> np.ndarray:
        """``L``, lower triangular, ``P = L L^T``."""
        return self._lower if self.core == "numpy" else self.upper.T

    @sqrt_p.setter
    def sqrt_p(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=float)
        n = self.weights.size
        if value.shape != (n, n):
            raise ParameterError("sqrt_p", f"shape {value.shape}", f"lower triangular {n} x {n}")
        if np.any(np.triu(value, 1)):  # NaN counts: a diverged state is refused, not loaded
            raise ParameterError("sqrt_p", "non-zero entries above the diagonal", f"lower triangular {n} x {n}")
        if self.core == "numpy":
            self._lower = value.copy()
        else:
            self.upper = np.array(value.T, order="C")  # a copy: never another filter's memory

    def update(self, regressor, error, step_size=None):
        if self.core == "numpy":
            return super().update(regressor, error, step_size)
        x = np.ascontiguousarray(np.atleast_2d(np.asarray(regressor, dtype=float)))
        e = np.ascontiguousarray(np.atleast_1d(np.asarray(error, dtype=float)))
        if x.shape[0] != e.shape[0]:
            raise ParameterError("error", f"{e.shape[0]} values", f"one per regressor row ({x.shape[0]})")
        dw = np.zeros_like(self.weights)
        _qrrls_rows(self.upper, self.forgetting, x, e, 1.0 if step_size is None else float(step_size), dw)
        self.weights += dw
        return dw

    @property
    def p(self) -> np.ndarray:
        return self.sqrt_p @ self.sqrt_p.T

    def _gain(self, x):
        b = self._lower / np.sqrt(self.forgetting)
        a = x @ b
        t = np.sqrt(1.0 + np.concatenate([np.cumsum((a * a)[::-1])[::-1], [0.0]]))
        s = np.zeros((b.shape[0], b.shape[1] + 1))
        s[:, :-1] = np.cumsum((b * a)[:, ::-1], axis=1)[:, ::-1]
        self._lower = b * (t[1:] / t[:-1]) - s[:, 1:] * (a / (t[:-1] * t[1:]))
        return s[:, 0] / t[0] ** 2

    def state(self):
        return super().state() | {"sqrt_p": self.sqrt_p.tolist()}

    def set_state(self, state):
        super().set_state(state)
        self.sqrt_p = state["sqrt_p"]


@numba.njit(cache=True)
def _upper_times(upper: np.ndarray, x: np.ndarray, scale: float, a: np.ndarray) -> None:
    """``a = scale U x`` for upper-triangular ``U`` (``= scale x^T L``): rows are contiguous dot products
    (on slices: their loop index is provably in range, so the loops compile without index checks)."""
    for j in range(upper.shape[0]):
        row, xs = upper[j, j:], x[j:]
        acc = 0.0
        for k in range(row.size):
            acc += row[k] * xs[k]
        a[j] = acc * scale


@numba.njit(cache=True)
def _qrrls_rows(upper: np.ndarray, forgetting: float, x: np.ndarray, e: np.ndarray, scale: float,
                dw: np.ndarray) -> None:
    """:meth:`InverseQrRls._gain` and the row loop of the update, row after row, on ``U = L^T``: ``upper``
    and ``dw`` in place (``dw`` accumulates from its value on entry, as the reference's starts from zero).

    The reference's closed form column by column from the last: ``s`` holds each row's running sum
    ``S_{j+1}`` while column ``j`` is rotated, so the inner loops run over contiguous memory without a
    dependency between iterations; zeros above ``L``'s diagonal are skipped (they stay zero).
    """
    n = upper.shape[0]
    inv_root = 1.0 / np.sqrt(forgetting)
    a = np.empty(n)
    t = np.empty(n + 1)
    s = np.empty(n)
    for r in range(x.shape[0]):
        _upper_times(upper, x[r], inv_root, a)
        c = 0.0
        t[n] = 1.0
        for j in range(n - 1, -1, -1):
            c += a[j] * a[j]
            t[j] = np.sqrt(1.0 + c)
        prior = 0.0  # the a priori error with the weight change of the rows before
        for i in range(n):
            prior += dw[i] * x[r, i]
        step = scale * (e[r] - prior) / (t[0] * t[0])
        s[:] = 0.0
        for j in range(n - 1, -1, -1):
            ratio = t[j + 1] / t[j]
            coef = a[j] / (t[j] * t[j + 1])
            aj = a[j]
            row, sums = upper[j, j:], s[j:]
            for k in range(row.size):
                b = row[k] * inv_root
                row[k] = b * ratio - sums[k] * coef
                sums[k] += b * aj
        for i in range(n):
            dw[i] += step * s[i]

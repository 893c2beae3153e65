"""A discrete-time path model in pole-zero form: ``H(z) = gain z^-delay prod(1 - z_i z^-1) / prod(1 - p_i z^-1)``.

Pole-zero form, not polynomials: a drive's loop has poles clustered near ``z = 1`` and
lightly damped modes near Nyquist, where polynomial coefficients lose the roots.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg

from hil.core import ParameterError
from hil.model.response import FrequencyResponse

# python-control and scipy.signal are imported where used (3 s of imports): a service running ILC, and a
# reader of drive model files, never need them
if TYPE_CHECKING:
    import control


@dataclass(frozen=True, eq=False)
class RationalModel:
    """``H(z) = gain z^-delay prod(1 - z_i z^-1) / prod(1 - p_i z^-1)`` at sample rate ``fs_hz``.

    ``fit_error`` / ``validation_error``: RMS relative error ``|H_fit / H - 1|`` on the points
    fitted and on measured points not used in the fit (NaN for an exact model).
    """

    zeros: np.ndarray
    poles: np.ndarray
    gain: float
    delay: int
    fs_hz: float
    fit_error: float = float("nan")
    validation_error: float = float("nan")

    def __post_init__(self) -> None:
        object.__setattr__(self, "zeros", np.asarray(self.zeros, dtype=complex).ravel())
        object.__setattr__(self, "poles", np.asarray(self.poles, dtype=complex).ravel())
        if not (np.all(np.isfinite(self.zeros)) and np.all(np.isfinite(self.poles))):
            raise ParameterError("model.roots", "non-finite", "finite zeros and poles")
        if not (np.isfinite(self.gain) and self.gain != 0):
            raise ParameterError("model.gain", self.gain, "finite, non-zero")
        if int(self.delay) != self.delay or self.delay < 0:
            raise ParameterError("model.delay", self.delay, "integer >= 0 samples")
        if not self.fs_hz > 0:
            raise ParameterError("model.fs_hz", self.fs_hz, "> 0")
        object.__setattr__(self, "delay", int(self.delay))

    @property
    def order(self) -> int:
        return int(max(self.zeros.size, self.poles.size))

    @property
    def stable(self) -> bool:
        return bool(self.poles.size == 0 or np.max(np.abs(self.poles)) < 1.0)

    def response(self, freq_hz: Any) -> np.ndarray:
        """``H(e^{j 2 pi f / fs})``."""
        x = np.exp(-2j * np.pi * np.atleast_1d(np.asarray(freq_hz, dtype=float)) / self.fs_hz)[:, None]
        return (self.gain * np.prod(1 - self.zeros[None, :] * x, axis=1)
                / np.prod(1 - self.poles[None, :] * x, axis=1) * x[:, 0] ** self.delay)

    def sos(self) -> np.ndarray:
        """The rational part (no delay) as second-order sections."""
        n = max(self.zeros.size, self.poles.size, 1)
        z = np.concatenate([self.zeros, np.zeros(n - self.zeros.size)])
        p = np.concatenate([self.poles, np.zeros(n - self.poles.size)])
        import scipy.signal

        return scipy.signal.zpk2sos(z, p, self.gain)

    def state_space(self) -> control.StateSpace:
        """A discrete state space of ``H`` (sections in series, then the delay chain), well conditioned."""
        import control

        a, b, c, d = sos_state_space(self.sos())
        sys = control.ss(a, b, c, [[d]], 1.0 / self.fs_hz)
        if self.delay:
            sys = control.series(control.ss(control.tf([1.0], [1.0] + [0.0] * self.delay, 1.0 / self.fs_hz)), sys)
        return sys

    def to_dict(self) -> dict[str, Any]:
        return {"zeros_re": self.zeros.real.tolist(), "zeros_im": self.zeros.imag.tolist(),
                "poles_re": self.poles.real.tolist(), "poles_im": self.poles.imag.tolist(),
                "gain": float(self.gain), "delay": self.delay, "fs_hz": float(self.fs_hz),
                "fit_error": float(self.fit_error), "validation_error": float(self.validation_error)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RationalModel:
        try:
            return cls(np.asarray(d["zeros_re"], float) + 1j * np.asarray(d["zeros_im"], float),
                       np.asarray(d["poles_re"], float) + 1j * np.asarray(d["poles_im"], float),
                       float(d["gain"]), int(d["delay"]), float(d["fs_hz"]), float(d.get("fit_error", "nan")),
                       float(d.get("validation_error", "nan")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError("model", "mapping", f"a RationalModel.to_dict() mapping ({exc})") from exc


def sos_state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Cascade of second-order sections (transposed direct form II each) as one state space ``(A, B, C, D)``."""
    a, b, c, d = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0
    for b0, b1, b2, _, a1, a2 in np.asarray(sos, dtype=float):
        ai = np.array([[-a1, 1.0], [-a2, 0.0]])
        bi = np.array([[b1 - a1 * b0], [b2 - a2 * b0]])
        n = a.shape[0]
        a = np.block([[a, np.zeros((n, 2))], [bi @ c, ai]])  # series: this section after the others
        b = np.vstack([b, bi * d])
        c = np.hstack([b0 * c, np.array([[1.0, 0.0]])])
        d = b0 * d
    return a, b, c, d


def zpk_of_state_space(system: control.StateSpace) -> RationalModel:
    """Pole-zero form of a SISO discrete state space: poles its eigenvalues, zeros its finite
    transmission zeros (generalised eigenvalues), gain the first non-zero Markov parameter."""
    a, b = np.asarray(system.A, dtype=float), np.asarray(system.B, dtype=float)
    c, d = np.asarray(system.C, dtype=float), float(np.asarray(system.D).ravel()[0])
    n = a.shape[0]
    markov, x = [d], b
    for _ in range(n + 1):
        markov.append(float((c @ x)[0, 0]))
        x = a @ x
    markov = np.array(markov)
    rel = int(np.flatnonzero(np.abs(markov) > 1e-9 * np.max(np.abs(markov)))[0])
    big = np.block([[a, b], [c, np.atleast_2d(d)]])
    eye = np.zeros_like(big)
    eye[:n, :n] = np.eye(n)
    alpha, beta = scipy.linalg.eig(big, eye, right=False, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-300
    zeros = alpha[finite] / beta[finite]
    zeros = real_where_real(zeros[np.argsort(np.abs(zeros))][: n - rel])
    return RationalModel(zeros, real_where_real(np.linalg.eigvals(a)), markov[rel], rel, 1.0 / float(system.dt))


def real_where_real(roots: np.ndarray) -> np.ndarray:
    """Make nearly real roots real (numerical noise) so the polynomials are real."""
    roots = np.asarray(roots, dtype=complex).copy()
    small = np.abs(roots.imag) < 1e-9 * np.maximum(1.0, np.abs(roots))
    roots[small] = roots[small].real
    return roots


_SETTLED = 1e-6  # relative change of the weights 1 / |A_prev| at which the Sanathanan-Koerner iterations stop


def _lstsq_real(m: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Real solution of the complex least squares ``m c ~ rhs``, columns normalised for conditioning."""
    big = np.vstack([m.real, m.imag])
    norm = np.linalg.norm(big, axis=0)
    norm[norm == 0] = 1.0
    return scipy.linalg.lstsq(big / norm, np.concatenate([rhs.real, rhs.imag]), lapack_driver="gelsy",
                              check_finite=False)[0] / norm


def fit_rational(freq_hz: Any, values: Any, fs_hz: float, order: int, delay: int, weights: Any = None,
                 iterations: int = 30) -> RationalModel:
    """Fit ``H = z^-delay B(z^-1) / A(z^-1)`` to a measured response by Sanathanan-Koerner iterations.

    ``B = b_0 + ... + b_n z^-n`` and monic ``A`` have degree ``n = order``. Each iteration solves the
    linear least squares of the relative residual ``w (B / (H z^delay) - A) / A_prev``, which at
    convergence is ``w (H_fit / H - 1)`` (``w = |H|`` gives the absolute error ``B - H z^delay A``).
    Unstable poles are then reflected into the unit circle (``p -> 1 / conj(p)``) and ``B`` re-fitted
    with ``A`` fixed. On a grid spread over ``(0, fs/2)`` the powers ``z^-i`` are nearly orthogonal
    (a DFT), so the polynomial basis holds: the closed-loop ``R`` and ``S`` of the shipped presets
    (orders 12 to 38, poles up to ``|p| = 0.994``, zeros at ``z = 1``) are recovered at their own
    order from 117 to 750 points to ``3e-8`` or better, and to ``1e-4`` still at order 48 (measured).

    Parameters
    ----------
    freq_hz : frequencies in ``(0, fs/2]``
    values : complex ``H`` at ``freq_hz`` (non-zero)
    fs_hz : sample rate
    order : degree ``n >= 1`` of ``A`` and ``B``
    delay : relative degree in samples (1 for ``R = G / (1 + G C)`` of a ZOH plant, 0 for ``S``)
    weights : per point (e.g. ``1 / uncertainty``), default 1
    iterations : Sanathanan-Koerner iterations

    Returns
    -------
    RationalModel
        zeros the roots of ``B``, poles those of ``A``, gain ``b_0``; ``fit_error`` the
        weighted RMS relative error ``|H_fit / H - 1|`` over the points.
    """
    # C. K. Sanathanan and J. Koerner, "Transfer function synthesis as a ratio of two complex
    # polynomials", IEEE Trans. Automatic Control 8(1), 56-58 (1963).
    f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    h = np.atleast_1d(np.asarray(values, dtype=complex))
    w = np.ones(f.size) if weights is None else np.atleast_1d(np.asarray(weights, dtype=float))
    if int(order) != order or order < 1:
        raise ParameterError("order", order, "integer >= 1")
    if int(delay) != delay or delay < 0:
        raise ParameterError("delay", delay, "integer >= 0 samples")
    if f.ndim != 1 or h.shape != f.shape or w.shape != f.shape or 2 * f.size < 2 * order + 1:
        raise ParameterError("freq_hz", f.size, f"as many points as values and weights, and >= {order + 1}")
    if not fs_hz > 0 or np.any(f <= 0) or np.any(f > fs_hz / 2):
        raise ParameterError("freq_hz", (float(f.min()), float(f.max())), f"in (0, fs/2 = {fs_hz / 2}]")
    if not (np.all(np.isfinite(h)) and np.all(h != 0)):
        raise ParameterError("values", "non-finite or zero", "finite, non-zero")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0) and np.any(w > 0)):
        raise ParameterError("weights", "non-finite, negative or all zero", "finite, >= 0, not all zero")
    n = int(order)
    x = np.exp(-2j * np.pi * f / fs_hz)
    powers = x[:, None] ** np.arange(n + 1)[None, :]  # z^-i, i = 0..n
    scale = np.max(np.abs(h))
    g = h / scale / x ** int(delay)  # the rational part B / A, scaled
    a, rw = np.zeros(n), w
    for _ in range(iterations):
        a = _lstsq_real(np.hstack([powers / g[:, None], -powers[:, 1:]]) * rw[:, None], rw)[n + 1:]
        rw, previous = w / np.abs(1.0 + powers[:, 1:] @ a), rw
        if np.max(np.abs(rw - previous) / np.maximum(rw, 1e-300)) < _SETTLED:
            break
    poles = np.roots(np.concatenate([[1.0], a]))
    outside = np.abs(poles) >= 1.0
    poles[outside] = 1.0 / np.conj(poles[outside])
    poles = real_where_real(poles)
    den = powers @ np.real(np.poly(poles))
    b = _lstsq_real(powers * (w / (g * den))[:, None], w)
    model = RationalModel(real_where_real(np.roots(b)), poles, float(b[0] * scale), int(delay), float(fs_hz))
    return replace(model, fit_error=_weighted_rms(model.response(f) / h - 1, w))


def relative_error(model: RationalModel, response: FrequencyResponse) -> np.ndarray:
    """``|H_model / H - 1|`` at the points of ``response`` (its ``max`` the worst relative error)."""
    return np.abs(model.response(response.freq_hz) / response.values - 1)


def fit_path(fit: FrequencyResponse, validation: FrequencyResponse, delay: int, max_order: int | None = None,
             floor: float = 1e-3, tolerance: float = 0.05, slack: float = 1e-3,
             patience: int = 6, iterations: int = 30) -> RationalModel:
    """Fit a measured path with :func:`fit_rational`, its order chosen on points not used in the fit.

    Orders ``1, 2, ..`` are fitted on ``fit``; the chosen one is the lowest whose validation error
    (weighted RMS relative error on ``validation``) is within ``max(tolerance * best, slack)`` of the
    best. The scan stops at ``max_order`` or once ``patience`` orders in a row have not improved on
    the lower ones by more than that margin. Points are weighted by ``1 / max(relative_uncertainty, floor)``.

    Parameters
    ----------
    fit, validation : responses of the same path at the same sample rate (e.g. a broadband grid
        and the rotation harmonics)
    delay : relative degree (1 for ``R``, 0 for ``S``)
    max_order : default ``min(48, points // 3)`` of ``fit`` (untuned-b needs 30 for 2 %, 37 to be exact)
    floor : smallest relative uncertainty counted (exact responses have none)
    tolerance, slack : relative and absolute margins on the best validation error
    patience : orders without improvement before the scan stops
    iterations : Sanathanan-Koerner iterations per order

    Returns
    -------
    RationalModel
        with ``fit_error`` and ``validation_error`` set; a caller refuses it if ``validation_error``
        is large (a response that no low-order model explains).
    """
    if fit.fs_hz != validation.fs_hz or fit.channel is not validation.channel:
        raise ParameterError("validation", (validation.channel.name, validation.fs_hz),
                             f"the fit's path and sample rate ({fit.channel.name}, {fit.fs_hz})")
    max_order = min(48, fit.harmonics.size // 3) if max_order is None else max_order
    if int(max_order) != max_order or max_order < 1:
        raise ParameterError("max_order", max_order, "integer >= 1 (and points >= 3)")
    if int(patience) != patience or patience < 1:
        raise ParameterError("patience", patience, "integer >= 1")
    fit, validation = fit.lines(fit.estimated), validation.lines(validation.estimated)  # no estimate: no point
    weight = 1.0 / np.maximum(fit.relative_uncertainty, floor)
    v_weight = 1.0 / np.maximum(validation.relative_uncertainty, floor)
    models, errors = [], []
    for n in range(1, int(max_order) + 1):
        models.append(fit_rational(fit.freq_hz, fit.values, fit.fs_hz, n, delay, weight, iterations))
        errors.append(_weighted_rms(relative_error(models[-1], validation), v_weight))
        earlier = min(errors[:-patience], default=np.inf)
        if len(errors) > patience and min(errors[-patience:]) > earlier - max(tolerance * earlier, slack):
            break
    best = min(errors)
    chosen = next(i for i, e in enumerate(errors) if e <= best + max(tolerance * best, slack))
    return replace(models[chosen], validation_error=float(errors[chosen]))


def _weighted_rms(err: np.ndarray, w: np.ndarray) -> float:
    return float(np.sqrt(np.sum((w * np.abs(err)) ** 2) / np.sum(w ** 2)))

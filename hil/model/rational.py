"""A discrete-time path model in pole-zero form: ``H(z) = gain z^-delay prod(1 - z_i z^-1) / prod(1 - p_i z^-1)``.

Pole-zero form, not polynomials: a drive's loop has poles clustered near ``z = 1`` and
lightly damped modes near Nyquist, where polynomial coefficients lose the roots.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import scipy.linalg
import scipy.signal

from hil.core import ParameterError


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
        return scipy.signal.zpk2sos(z, p, self.gain)

    def state_space(self) -> control.StateSpace:
        """A discrete state space of ``H`` (sections in series, then the delay chain), well conditioned."""
        a, b, c, d = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0
        for b0, b1, b2, _, a1, a2 in self.sos():
            ai = np.array([[-a1, 1.0], [-a2, 0.0]])
            bi = np.array([[b1 - a1 * b0], [b2 - a2 * b0]])
            n = a.shape[0]
            a = np.block([[a, np.zeros((n, 2))], [bi @ c, ai]])
            b = np.vstack([b, bi * d])
            c = np.hstack([b0 * c, np.array([[1.0, 0.0]])])
            d = b0 * d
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

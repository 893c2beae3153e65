"""Multiple-period repetitive control: the synthesis of Pérez-Arancibia, Tsao & Gibson (2008).

``G_hat = -R z^-L`` is the map from the injection as computed to the PES (``y = w + G_hat v``).
Synthesis: the split ``G_hat = G+ G-`` (5), the internal model ``D = prod_k (1 - q_k z^-N_k)`` (13)
with zero-phase ``q_k`` (33), ``R_o`` (15) and ``kappa_o`` by the recursion (18),
``K_o = kappa_o G+^-1``, eq. (20) verified on a grid. Ours: learning weights ``W_k`` and gains set
from a ``learning_gain``, narrow ``q_k`` for non-synchronous periods, and multiples of a period where
the look-ahead makes it non-causal. The controller runs in its block structure
(:mod:`.repetitive_filters`); its analysis is in :mod:`.repetitive_analysis`.

The derivations, the choices and their measured reasons: ``docs/arc.md``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import control
import numpy as np
import scipy.signal

from hil.core import ParameterError
from hil.model.rational import fit_rational, zpk_of_state_space

#: default zero-phase low-pass q0 of eq. (33)
Q0_TAPS = (0.2, 0.6, 0.2)
#: default scale of eq. (33), keeps |q| < 1 at DC where G- has its zero
Q_SCALE = 1.0 - 1e-6
#: largest error of the identity (20) on the grid: the realised loop's sensitivity is the designed one to
#: within it (an unsolvable design errs by O(1)); untuned-c's 256, 30 and 11 samples gave 1.7e-6, which a
#: bound of 1e-6 refused
MAX_RESIDUAL = 1e-4
_GRID = 16384  # points on [0, pi] for condition (23), gamma and eq. (20)


# --------------------------------------------------------------------------- plant

@dataclass(frozen=True, eq=False)
class Plant:
    """``G_hat(z) = gain z^-delay prod(1 - z_i z^-1) / prod(1 - p_i z^-1)`` (stable).

    ``delay`` counts the look-ahead ``L`` plus the relative degree of ``R``.
    """

    zeros: np.ndarray
    poles: np.ndarray
    gain: float
    delay: int
    lookahead: int
    fs_hz: float

    def __post_init__(self) -> None:
        poles = np.asarray(self.poles, dtype=complex)
        if poles.size and np.max(np.abs(poles)) >= 1.0:
            raise ParameterError("plant.poles", float(np.max(np.abs(poles))),
                                 "|p| < 1 (G_hat must be stable: the drive's loop closes around it)")
        if not (np.isfinite(self.gain) and self.gain != 0.0):
            raise ParameterError("plant.gain", self.gain, "finite, non-zero")
        if self.lookahead < 0 or self.delay < self.lookahead + 1:
            raise ParameterError("plant.delay", self.delay, f">= lookahead + 1 = {self.lookahead + 1}")
        if not self.fs_hz > 0:
            raise ParameterError("plant.fs_hz", self.fs_hz, "> 0")
        object.__setattr__(self, "poles", poles)
        object.__setattr__(self, "zeros", np.asarray(self.zeros, dtype=complex))

    def theta(self, freq_hz: np.ndarray) -> np.ndarray:
        """Normalised frequency [rad/sample]."""
        return 2 * np.pi * np.asarray(freq_hz, dtype=float) / self.fs_hz

    def sos(self) -> np.ndarray:
        """``gain prod(1 - z_i z^-1) / prod(1 - p_i z^-1)`` (without the delay) as second-order sections."""
        return _zpk_sos(self.zeros, self.poles, self.gain)

    def response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``G_hat(e^jw)``."""
        th = np.atleast_1d(self.theta(freq_hz))
        return _zpk_response(self.zeros, self.poles, self.gain, th) * np.exp(-1j * th * self.delay)


def _zpk_response(zeros: np.ndarray, poles: np.ndarray, gain: float, theta: np.ndarray) -> np.ndarray:
    x = np.exp(-1j * theta)[:, None]
    return gain * np.prod(1 - zeros[None, :] * x, axis=1) / np.prod(1 - poles[None, :] * x, axis=1)


def _zpk_sos(zeros: np.ndarray, poles: np.ndarray, gain: float) -> np.ndarray:
    """``gain prod(1 - z_i z^-1)/prod(1 - p_i z^-1)``: pad with roots at the origin (same filter)."""
    n = max(len(zeros), len(poles), 1)
    z = np.concatenate([zeros, np.zeros(n - len(zeros))])
    p = np.concatenate([poles, np.zeros(n - len(poles))])
    return scipy.signal.zpk2sos(z, p, gain)


def plant_from_model(model, lookahead: int) -> Plant:
    """``G_hat = -R z^-L`` with ``R = G/(1 + G C)`` of a :class:`firmware_sim.model.DriveModel`
    (pole-zero form by :func:`hil.model.rational.zpk_of_state_space`)."""
    if int(lookahead) != lookahead or lookahead < 0:
        raise ParameterError("lookahead", lookahead, "integer >= 0 samples")
    r = zpk_of_state_space(control.feedback(model.plant, model.controller))
    return Plant(r.zeros, r.poles, -r.gain, int(lookahead) + r.delay, int(lookahead), float(model.fs_hz))


def plant_from_frequency_response(freq_hz: np.ndarray, values: np.ndarray, fs: float, order: int,
                                  lookahead: int, iterations: int = 30) -> Plant:
    """Fit ``G_hat = -R z^-L`` to a measured ``R(e^jw)`` at ``freq_hz``.

    ``R = z^-1 B(z^-1)/A(z^-1)`` (relative degree 1, ``A`` and ``B`` of degree ``order``) by
    :func:`hil.model.rational.fit_rational` (Sanathanan-Koerner iterations, unstable poles reflected),
    weighted by ``|R|``: the absolute error, which from the harmonics alone (none below ``fs/N``)
    places the zero of ``R`` at ``z = 1`` (the drive's integrator) better than the relative error.
    """
    if int(lookahead) != lookahead or lookahead < 0:
        raise ParameterError("lookahead", lookahead, "integer >= 0 samples")
    r = fit_rational(freq_hz, values, fs, order, 1, np.abs(np.asarray(values)), iterations)
    return Plant(r.zeros, r.poles, -r.gain, int(lookahead) + r.delay, int(lookahead), r.fs_hz)


# --------------------------------------------------------------------------- q filter

def q_filter(q0: Sequence[float] = Q0_TAPS, scale: float = Q_SCALE) -> np.ndarray:
    """Zero-phase low-pass of eq. (33): ``scale [2 p - p^2]`` with ``p = 2 q0 - q0^2``.

    Taps of ``z^h .. z^-h`` (odd length, symmetric); the default gives ``h = 4``.
    """
    q0 = np.asarray(q0, dtype=float)
    p = _centered_sum(2 * q0, -np.convolve(q0, q0))
    return scale * _centered_sum(2 * p, -np.convolve(p, p))


def hann_q0(half_span: int) -> np.ndarray:
    """Hann-window low-pass ``q0`` with unit DC gain, ``2 half_span + 1`` taps (our choice).

    ``q_filter(hann_q0(h))`` is a narrow zero-phase ``q`` of half-span ``4 h``: flat at low
    frequencies (``1 - q = (1 - q0)^4``), first null of ``q0`` at ``fs / (h + 1)``.
    """
    if int(half_span) != half_span or half_span < 1:
        raise ParameterError("half_span", half_span, "integer >= 1")
    w = np.hanning(2 * int(half_span) + 3)[1:-1]
    return w / w.sum()


def _centered_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(a.size, b.size)
    out = np.zeros(n)
    out[(n - a.size) // 2:(n + a.size) // 2] += a
    out[(n - b.size) // 2:(n + b.size) // 2] += b
    return out


def _check_q(q: np.ndarray, where: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if (q.ndim != 1 or q.size % 2 == 0 or not np.all(np.isfinite(q))
            or not np.allclose(q, q[::-1], rtol=0, atol=1e-12 * np.max(np.abs(q)))):
        raise ParameterError(where, q.tolist(), "finite symmetric (zero-phase) taps, odd length")
    return q


# --------------------------------------------------------------------------- synthesis

def _fir_response(taps: np.ndarray, lag: int, theta: np.ndarray) -> np.ndarray:
    """``sum_i taps[i] e^{-j theta (lag + i)}``."""
    x = np.exp(-1j * theta)
    return np.polyval(taps[::-1], x) * np.exp(-1j * theta * lag)


@dataclass(frozen=True, eq=False)
class Stage:
    """One period of the internal model, as FIR taps by lag from ``*_lag``.

    ``t``: ``(1 - gamma W G-* G-) q z^-P`` (the loop of R_k, Fig. 4);
    ``a``: ``gamma W G-* q z^-P`` (numerator of f_k, eq. 14); ``q``: ``q z^-P`` (D_k);
    ``w``: the zero-phase learning weight ``W`` (``[1.]`` is the paper's ``gamma G-*``).
    """

    period: int  # nominal N_k
    multiple: int  # c_k: the internal model uses P = c_k N_k
    gamma: float
    q: np.ndarray
    w: np.ndarray
    t: np.ndarray
    t_lag: int
    a: np.ndarray
    a_lag: int

    @property
    def delay(self) -> int:
        """``P = c_k N_k``."""
        return self.period * self.multiple

    @property
    def q_lag(self) -> int:
        return self.delay - self.q.size // 2

    @property
    def history(self) -> int:
        """Samples of its ring a block at ``[k, k + n)`` reads before ``k``."""
        return max(lag + taps.size - 1 for taps, lag in ((self.t, self.t_lag), (self.a, self.a_lag),
                                                        (self.q, self.q_lag)))

    def learning_gain(self, g_minus_sq: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """``gamma W |G-|^2`` (real): the fraction of a harmonic's error learnt per period."""
        return self.gamma * np.real(_fir_response(self.w, -(self.w.size // 2), theta)) * g_minus_sq

    def r(self, theta: np.ndarray) -> np.ndarray:
        """``R_k = 1 / (1 - (1 - gamma W G-* G-) q z^-P)``."""
        return 1.0 / (1.0 - _fir_response(self.t, self.t_lag, theta))

    def f(self, theta: np.ndarray) -> np.ndarray:
        """``f_k`` of eq. (14) (with ``gamma W G-*`` for ``gamma G-*``)."""
        return _fir_response(self.a, self.a_lag, theta) * self.r(theta)

    def d(self, theta: np.ndarray) -> np.ndarray:
        """``D_k = 1 - q z^-P``."""
        return 1.0 - _fir_response(self.q, self.q_lag, theta)


@dataclass(frozen=True, eq=False)
class RepetitiveDesign:
    """Result of :func:`design_repetitive`: the factors of ``G_hat`` and the stages."""

    plant: Plant
    g_minus: np.ndarray  # taps of G- at lags plant.delay .. plant.delay + m (gain included)
    g_plus_inv: np.ndarray  # G+^-1 = A/B+ as second-order sections
    cancelled: np.ndarray  # zeros in G+ (inverted)
    kept: np.ndarray  # zeros in G-
    stages: tuple[Stage, ...]
    cancel_radius: float
    diophantine_residual: float = field(default=float("nan"))  # max |R_o D + kappa_o G- - 1| (20)

    @property
    def periods(self) -> tuple[int, ...]:
        return tuple(s.period for s in self.stages)

    @property
    def gammas(self) -> tuple[float, ...]:
        return tuple(s.gamma for s in self.stages)

    @property
    def multiples(self) -> tuple[int, ...]:
        return tuple(s.multiple for s in self.stages)

    def notch_hz(self) -> list[np.ndarray]:
        """Notch frequencies of each stage: ``k fs / (c N)`` up to Nyquist."""
        fs = self.plant.fs_hz
        return [np.arange(1, s.delay // 2 + 1) * fs / s.delay for s in self.stages]

    # frequency responses on theta [rad/sample] ------------------------------------
    def g_minus_response(self, theta: np.ndarray) -> np.ndarray:
        return _fir_response(self.g_minus, self.plant.delay, theta)

    def g_plus_inv_response(self, theta: np.ndarray) -> np.ndarray:
        return scipy.signal.sosfreqz(self.g_plus_inv, worN=theta)[1]

    def r_o(self, theta: np.ndarray) -> np.ndarray:
        """``R_o`` of eq. (15)."""
        return np.prod([s.r(theta) for s in self.stages], axis=0)

    def d(self, theta: np.ndarray) -> np.ndarray:
        """Internal model ``D`` of eq. (13)."""
        return np.prod([s.d(theta) for s in self.stages], axis=0)

    def kappa(self, theta: np.ndarray) -> np.ndarray:
        """``kappa_o`` by the recursion (18), ``kappa^(1) = f_1``."""
        gm = self.g_minus_response(theta)
        kappa = np.zeros_like(theta, dtype=complex)
        for s in self.stages:
            f = s.f(theta)
            kappa = kappa - kappa * gm * f + f  # eq. (18)
        return kappa

    def kappa_closed_form(self, theta: np.ndarray) -> np.ndarray:
        """``kappa_o`` by the closed form (16)-(17) (sum over k-combinations)."""
        gm = self.g_minus_response(theta)
        fs = [s.f(theta) for s in self.stages]
        kappa = np.zeros_like(theta, dtype=complex)
        for k in range(1, len(fs) + 1):
            inner = sum(np.prod([fs[j] for j in comb], axis=0)
                        for comb in itertools.combinations(range(len(fs)), k))
            kappa += (-1) ** (k + 1) * gm ** (k - 1) * inner  # eqs. (16)-(17)
        return kappa

    def k_o(self, theta: np.ndarray) -> np.ndarray:
        """``K_o = kappa_o G+^-1`` (16)."""
        return self.kappa(theta) * self.g_plus_inv_response(theta)


def _split(plant: Plant, cancel_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``G_hat = G+ G-`` (5): returns (G- taps, G+^-1 sos, cancelled zeros, kept zeros)."""
    keep = np.abs(plant.zeros) >= cancel_radius
    kept, cancelled = plant.zeros[keep], plant.zeros[~keep]
    g_minus = plant.gain * np.real(np.poly(kept)) if kept.size else np.array([plant.gain])
    return g_minus, _zpk_sos(plant.poles, cancelled, 1.0), cancelled, kept


def _stage(g_minus: np.ndarray, delay: int, period: int, q: np.ndarray, w: np.ndarray, gamma: float,
           multiple: int) -> Stage:
    m, h, hw, p = g_minus.size - 1, q.size // 2, w.size // 2, period * multiple
    gg = np.convolve(np.convolve(g_minus, g_minus[::-1]), w)  # W G-* G-, offsets -(m+hw)..(m+hw)
    one_minus = -gamma * gg
    one_minus[m + hw] += 1.0
    t = np.convolve(one_minus, q)  # (1 - gamma W G-* G-) q, offsets -(m+h+hw)..(m+h+hw)
    a = gamma * np.convolve(np.convolve(g_minus[::-1], w), q)  # gamma W G-* q, -(delay+m+h+hw)..-(delay-h-hw)
    return Stage(period, multiple, float(gamma), q, w, t, p - m - h - hw, a, p - delay - m - h - hw)


def learning_weight(kept: np.ndarray, half_span: int, leak: float = 0.01) -> np.ndarray:
    """Zero-phase learning weight ``W = V V*`` that flattens ``gamma W |G-|^2`` (our extension).

    The paper's learning filter ``gamma G-*`` (eqs. 7, 14) learns a harmonic at the rate
    ``gamma |G-|^2`` per period, which vanishes at low frequencies when ``G-`` keeps the zero
    at ``z = 1`` (the drive's integrator). Any learning filter ``L_k`` in place of
    ``gamma_k G-*`` still solves (20) (the proof of Theorem 1 uses only ``R_k D_k + f_k G- = 1``);
    ``L_k = gamma_k W_k G-*`` with a real ``W_k >= 0`` keeps ``L_k G-`` real and (23) becomes
    ``|q_k| |1 - gamma_k W_k |G-|^2| < 1``.

    ``V``: the first ``half_span + 1`` taps of ``1/prod_i (1 - r_i z^-1)`` over the zeros
    ``z_i`` of ``G-``, ``r_i = 1/conj(z_i)`` for ``|z_i| > 1`` (the same magnitude up to a
    constant) and ``r_i = rho z_i/|z_i|`` otherwise, ``rho = leak^(1/(half_span + 1))`` (a
    leaky inverse: the learning gain rolls off below about ``(1 - rho) fs / 2 pi``).
    Scaled so that ``max W |B-|^2 = max |B-|^2`` (``B- = prod (1 - z_i z^-1)``).
    Returns the ``2 half_span + 1`` symmetric taps of ``z^half_span .. z^-half_span``.
    """
    if int(half_span) != half_span or half_span < 0:
        raise ParameterError("half_span", half_span, "integer >= 0")
    if not 0.0 < leak < 1.0:
        raise ParameterError("leak", leak, "(0, 1)")
    kept = np.asarray(kept, dtype=complex)
    n = int(half_span) + 1
    rho = leak ** (1.0 / n)
    mag = np.abs(kept)
    r = np.where(mag > 1.0, 1.0 / np.conj(kept), rho * kept / np.where(mag > 0, mag, 1.0))
    impulse = np.zeros(n)
    impulse[0] = 1.0
    v = scipy.signal.lfilter([1.0], np.real(np.poly(r)), impulse) if kept.size else impulse
    w = np.convolve(v, v[::-1])
    theta = np.linspace(0.0, np.pi, _GRID + 1)
    b_sq = np.abs(_fir_response(np.real(np.poly(kept)), 0, theta)) ** 2
    w_resp = np.real(_fir_response(w, -(n - 1), theta))
    return w * (np.max(b_sq) / np.max(w_resp * b_sq))


def gamma_limit(g_minus_sq: np.ndarray, q_abs: np.ndarray) -> float:
    """Largest ``gamma`` satisfying (23): ``gamma |G-|^2 < 1 + 1/|q|`` wherever ``|q| > 0``.

    (The other side, ``1 - gamma |G-|^2 < 1/|q|``, holds for every ``gamma > 0`` when ``|q| < 1``.)
    With a learning weight pass ``W |G-|^2`` for ``|G-|^2``.
    """
    ok = (g_minus_sq > 0) & (q_abs > 0)
    return float(np.min((1.0 + 1.0 / q_abs[ok]) / g_minus_sq[ok]))


def _fundamental_gain(w: np.ndarray, g_sq: np.ndarray, q_abs: np.ndarray, period: int) -> float:
    """``W |G-|^2`` at ``fs/period`` over its largest ``|q| W |G-|^2`` (``g_sq``, ``q_abs`` on ``[0, pi]``)."""
    theta = np.linspace(0.0, np.pi, g_sq.size)
    gw = g_sq * np.real(_fir_response(w, -(w.size // 2), theta))
    return float(np.interp(2 * np.pi / period, theta, gw) / np.max(q_abs * gw))


def _per_period(value, n: int, where: str, check) -> list:
    """``None``, one array for every period, or one per period (arrays, ``None`` or names), checked."""
    if value is None or isinstance(value, str):
        return [value] * n
    if isinstance(value, np.ndarray) and value.ndim == 1 or (len(value) and np.isscalar(value[0])):
        return [check(value, where)] * n
    if len(value) != n:
        raise ParameterError(where, len(value), f"one array or {n} arrays (one per period)")
    return [v if v is None or isinstance(v, str) else check(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _check_w(w: np.ndarray, where: str) -> np.ndarray:
    w = _check_q(w, where)
    theta = np.linspace(0.0, np.pi, _GRID + 1)
    if np.min(np.real(_fir_response(w, -(w.size // 2), theta))) < 0:
        raise ParameterError(where, w.tolist(), "a zero-phase weight with W(e^jw) >= 0 (e.g. V V*)")
    return w


def design_repetitive(plant: Plant, periods: Sequence[int], gammas: str | Sequence[float] = "auto",
                      q: np.ndarray | Sequence[np.ndarray] | None = None, cancel_radius: float = 0.95,
                      learning_gain: float | Sequence[float] = 0.5,
                      weights: str | np.ndarray | Sequence[np.ndarray] = "paper",
                      weight_span: int = 128) -> RepetitiveDesign:
    """Synthesise ``R_o``, ``kappa_o``, ``K_o`` for the periods ``N_k`` (eqs. 13-19).

    Parameters
    ----------
    plant : stable ``G_hat`` (:func:`plant_from_model`, :func:`plant_from_frequency_response`)
    periods : ``N_k`` [samples], each at least the span of its ``q_k``
    gammas : ``"auto"`` or one ``gamma_k > 0`` per period, checked against (23). ``"auto"``:
        the largest ``|q_k| gamma_k W_k |G-|^2`` over frequency equals ``learning_gain``
        (the fraction of a harmonic's error learnt per period, at most), which satisfies (23)
    q : ``q_k``: ``None`` (:func:`q_filter`, eq. 33), ``"narrow"`` (``q_filter(hann_q0(h))`` with
        ``4 h`` about 4/5 of the span the period leaves, the rest for ``W``: for a period whose
        disturbance has few harmonics) or zero-phase taps (odd length); one for all periods or one per period
    cancel_radius : zeros with ``|z| >= cancel_radius`` stay in ``G-``; in (0, 1)
    learning_gain : in (0, 1), one value or one per period
    weights : learning weights ``W_k`` (learning filter ``gamma_k W_k G-*``, see
        :func:`learning_weight`): ``"paper"`` (``W = 1``, eq. 14), ``"flat"``
        (:func:`learning_weight` with the longest half-span the period leaves, at most
        ``weight_span``, kept where it learns the fundamental ``fs/N_k`` faster than ``W = 1``
        for the same peak gain), or zero-phase taps ``W >= 0``; one for all periods or one per period
    weight_span : largest half-span of the ``"flat"`` weights, integer >= 0

    Raises
    ------
    ParameterError
        bad argument, or condition (23) violated (names the period, gamma and frequency).
    """
    if not isinstance(plant, Plant):
        raise ParameterError("plant", type(plant).__name__, "a Plant (plant_from_model / fit)")
    if not 0.0 < cancel_radius < 1.0:
        raise ParameterError("cancel_radius", cancel_radius, "(0, 1)")
    if int(weight_span) != weight_span or weight_span < 0:
        raise ParameterError("weight_span", weight_span, "integer >= 0")
    periods = list(periods)
    if not periods:
        raise ParameterError("periods", periods, "at least one period")
    gains = np.broadcast_to(np.asarray(learning_gain, dtype=float), (len(periods),)) \
        if np.ndim(learning_gain) == 0 or len(learning_gain) == len(periods) else None
    if gains is None or not np.all((gains > 0) & (gains < 1)):
        raise ParameterError("learning_gain", learning_gain, f"in (0, 1): one value or {len(periods)}")
    qs = _per_period(q, len(periods), "q", _check_q)
    for i, q_k in enumerate(qs):
        if isinstance(q_k, str) and q_k != "narrow":
            raise ParameterError(f"q[{i}]" if isinstance(q, list | tuple) else "q", q_k,
                                 "None (eq. 33), 'narrow' or zero-phase taps")
    ws = _per_period(weights, len(periods), "weights", _check_w)
    for i, w_k in enumerate(ws):
        if w_k is None or isinstance(w_k, str) and w_k not in ("paper", "flat"):
            raise ParameterError(f"weights[{i}]" if isinstance(weights, list | tuple) else "weights", w_k,
                                 "'paper', 'flat' or zero-phase taps W >= 0")
    if isinstance(gammas, str):
        if gammas != "auto":
            raise ParameterError("gammas", gammas, "'auto' or one value > 0 per period")
        gam: list[float | None] = [None] * len(periods)
    else:
        gam = list(gammas)
        if len(gam) != len(periods):
            raise ParameterError("gammas", gam, f"'auto' or {len(periods)} values > 0")
        for i, g in enumerate(gam):
            if not (np.isfinite(g) and g > 0):
                raise ParameterError(f"gammas[{i}]", g, "> 0 (finite)")
    g_minus, g_plus_inv, cancelled, kept = _split(plant, cancel_radius)
    m = g_minus.size - 1
    theta = np.linspace(0.0, np.pi, _GRID + 1)
    g_sq = np.abs(_fir_response(g_minus, 0, theta)) ** 2
    stages = []
    for i, (n_k, q_k, w_k) in enumerate(zip(periods, qs, ws, strict=True)):
        if int(n_k) != n_k or n_k < 2:
            raise ParameterError(f"periods[{i}]", n_k, "integer >= 2 [samples]")
        n_k = int(n_k)
        if q_k is None or isinstance(q_k, str):  # eq. (33), or narrow: q takes 4/5 of what is left
            c = -(-(plant.delay + m + 4) // n_k)
            q_k = q_filter() if q_k is None else q_filter(hann_q0(max(1, (c * n_k - plant.delay - m) // 5)))
        h = q_k.size // 2
        need = max(plant.delay + m + h, m + h + 1)  # causality of G-* q z^-P and of the R_k loop
        multiple = -(-need // n_k)
        spare = multiple * n_k - need  # half-span left for W
        q_abs = np.abs(_fir_response(q_k, -h, theta))
        if isinstance(w_k, str):
            mode, w_k, half = w_k, np.ones(1), min(spare, int(weight_span))
            if mode == "flat" and half > 0:
                flat = learning_weight(kept, half)
                if _fundamental_gain(flat, g_sq, q_abs, n_k) > _fundamental_gain(w_k, g_sq, q_abs, n_k):
                    w_k = flat  # only where it learns the fundamental faster for the same peak gain
        elif w_k.size // 2 > spare:
            raise ParameterError(f"weights[{i}]", w_k.size, f"odd length <= {2 * spare + 1} for N={n_k} "
                                 f"(causality of gamma W G-* q z^-N)")
        gw_sq = g_sq * np.real(_fir_response(w_k, -(w_k.size // 2), theta))
        g_max = gamma_limit(gw_sq, q_abs)
        gamma = gains[i] / np.max(q_abs * gw_sq) if gam[i] is None else float(gam[i])
        lhs = q_abs * np.abs(1.0 - gamma * gw_sq)  # eq. (23): must stay below 1
        if np.max(lhs) >= 1.0:
            bad = theta[np.argmax(lhs)] * plant.fs_hz / (2 * np.pi)
            raise ParameterError(f"gammas[{i}]", gamma,
                                 f"(0, {g_max:.4g}): condition (23) fails for N={n_k} at {bad:.2f} Hz "
                                 f"(|q||1 - gamma W|G-|^2| = {np.max(lhs):.6f} >= 1)")
        stages.append(_stage(g_minus, plant.delay, n_k, q_k, w_k, gamma, multiple))
    design = RepetitiveDesign(plant, g_minus, g_plus_inv, cancelled, kept, tuple(stages), cancel_radius)
    resid = np.max(np.abs(design.r_o(theta) * design.d(theta)
                          + design.kappa(theta) * design.g_minus_response(theta) - 1.0))  # eq. (20)
    object.__setattr__(design, "diophantine_residual", float(resid))
    if not resid < MAX_RESIDUAL:
        raise ParameterError("periods", periods, f"a design with R_o D + kappa_o G- = 1 (residual {resid:.3g}, "
                                                 f"allowed < {MAX_RESIDUAL:g})")
    return design

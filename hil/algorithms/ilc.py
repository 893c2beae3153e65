"""Iterative learning of a disturbance-cancelling reference (DCRS): Graham & de Callafon (2006).

On the REF channel ``pes = S (d - z)``. The table ``z`` (one revolution) is
learned by the update (23), ``z_{i+1} = z_i + gamma_i G_f e_i``, with ``e_i``
the PES averaged per sector over ``M`` revolutions, so that (2)
``e_{i+1} = (1 - gamma_i S G_f) e_i``. ``G_f`` is the FIR filter (14) whose
response at the rotation harmonics is the inverse of the measured sensitivity
(Prop. 2, eq. 15), computed with real arithmetic (Prop. 3, eqs. 17-18), after
a conservative modification where the robust condition (22)/(24) fails or the
measurement is unreliable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from hil.core import Channel, DriveInfo, ParameterError
from hil.model.response import FrequencyResponse, all_harmonics, check_harmonics

from .base import Compensator, Injection
from .identification import ShapedMeasurement, next_boundary

PHASES = ("identifying", "learning", "converged")
HISTORY_LIMIT = 10000  #: per-iteration records kept (the oldest are dropped)
#: an averaged error this many times its own noise is far from converged: the running mean of
#: averaged_step_size starts again (full steps), e.g. when the RRO changed
RESET_RATIO = 2.0
#: ... unless it stalled: within STALL..JUMP times the last window's. An error that full steps no longer
#: reduce is one they cannot learn (a non-synchronous line 0.07 cycles a revolution from harmonic 6 on a
#: random drive: reset every window, the ILC chased the line at gamma 1 and ended at 1.18 x the floor); the
#: running mean then averages it out. A jump beyond JUMP is a change: full steps again
STALL, JUMP = 0.9, 1.5


def _inverse_lines(values: Any, sectors: int, harmonics: Any,
                   weights: Any) -> tuple[np.ndarray, np.ndarray]:
    """Harmonics and the target ``G_f(e^{j w_k}) = weight_k / S_hat(e^{j w_k})``."""
    h = check_harmonics(all_harmonics(sectors) if harmonics is None else harmonics, sectors)
    s = np.asarray(values, dtype=complex)
    if s.shape != h.shape or not np.all(np.isfinite(s)) or np.any(s == 0):
        raise ParameterError("values", values, f"{h.size} finite non-zero responses (one per harmonic)")
    w = np.ones(h.size) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != h.shape or not np.all((w >= 0) & (w <= 1)):
        raise ParameterError("weights", weights, f"{h.size} numbers in [0, 1]")
    return h, w / s


def learning_filter(values: Any, sectors: int, harmonics: Any = None, weights: Any = None) -> np.ndarray:
    """Coefficients ``theta`` of the FIR learning filter (14), real arithmetic only.

    ``G_f(e^{j w_k}) = weights_k / S_hat(e^{j w_k})`` at the given harmonics,
    zero at DC and at every harmonic not given (Prop. 2, eq. 15).

    Parameters
    ----------
    values : S_hat at ``harmonics`` (complex, non-zero)
    sectors : ``N``, the filter length
    harmonics : default all ``1 .. floor(N/2)``
    weights : per-harmonic factor in ``[0, 1]`` on the inverse (default 1)
    """
    h, inv = _inverse_lines(values, sectors, harmonics, weights)
    inv_mag, phase = np.abs(inv), -np.angle(inv)  # 1/M(w_k) and Phi(w_k) = angle S_hat
    m = np.arange(sectors)
    arg = 2 * np.pi * np.outer(h, m) / sectors
    pair = 2 * h != sectors
    # eq. (17) for N even (the Nyquist line is the single last term), eq. (18) for N odd; in (18)
    # Phi(w_k) is used where the paper prints Phi(w_m) (a misprint: compare the IDFT (19)-(20))
    terms = np.where(pair[:, None],
                     np.cos(-phase[:, None] + arg) + np.cos(phase[:, None] + 2 * np.pi * np.outer(
                         sectors - h, m) / sectors),
                     np.cos(-phase[:, None] + np.pi * m))
    theta = (inv_mag[:, None] * terms).sum(axis=0) / sectors
    return theta - theta.mean()  # eq. (15): zero DC gain, sum(theta) = 0


def learning_filter_response(theta: np.ndarray, harmonics: Any) -> np.ndarray:
    """``G_f(e^{j w_k}, theta) = sum_m theta_m e^{-j w_k m}`` at rotation harmonics ``k``."""
    return np.fft.fft(np.asarray(theta, dtype=float))[np.asarray(harmonics, dtype=int)]


def worst_case_contraction(loop_gain: Any, beta_lo: Any = 0.0, beta_hi: Any = 0.0,
                           phi: Any = 0.0) -> np.ndarray:
    """``max |1 - L|`` over ``L = loop_gain rho e^{j delta}`` in the set (21) (eqs. 22, 24).

    ``loop_gain`` is the nominal ``gamma S_hat G_f`` per harmonic; ``rho`` ranges over
    ``[1 - beta_lo, 1 + beta_hi]`` and ``delta`` over ``[-phi, phi]``. ``|1 - L|^2`` is convex
    in ``|L|`` (so the worst magnitude is an end of the range) and decreasing in
    ``cos(angle L)`` (so the worst phase is the one closest to pi).
    """
    c = np.asarray(loop_gain, dtype=complex)
    lo, hi = np.angle(c) - np.asarray(phi, dtype=float), np.angle(c) + np.asarray(phi, dtype=float)
    holds_pi = np.floor((hi - np.pi) / (2 * np.pi)) >= np.ceil((lo - np.pi) / (2 * np.pi))
    cos_min = np.where(holds_pi, -1.0, np.minimum(np.cos(lo), np.cos(hi)))

    def squared(r: np.ndarray) -> np.ndarray:
        return 1 + r**2 - 2 * r * cos_min

    r_lo = np.abs(c) * np.clip(1 - np.asarray(beta_lo, dtype=float), 0, None)
    return np.sqrt(np.maximum(squared(r_lo), squared(np.abs(c) * (1 + np.asarray(beta_hi, dtype=float)))))


@dataclass(eq=False)
class RobustDesign:
    """Learning filter after the robust modification.

    ``weights`` scale the inverse per harmonic (``G_f = weights / S_hat``);
    ``modified`` maps each changed harmonic to why ("unreliable": small |S|
    inside the bandwidth or large uncertainty, so scaled by the unreliable
    weight; "scaled": the weight minimising the worst case (24); "zeroed": no
    weight gives a worst case < 1, so no learning there). ``contraction`` is the
    worst case (24) per harmonic evaluated on the final ``theta``.
    """

    harmonics: np.ndarray
    weights: np.ndarray
    theta: np.ndarray
    contraction: np.ndarray
    modified: dict[int, str]

    @property
    def worst_case(self) -> float:
        """Largest worst-case contraction over the harmonics still learned (1 if none is)."""
        learned = self.weights > 0
        return float(np.max(self.contraction[learned])) if learned.any() else 1.0


def robust_modification(response: FrequencyResponse, step_size: float = 1.0, design: Any = None,
                        bandwidth_hz: float | None = None, min_magnitude: float = 0.1,
                        max_uncertainty: float = 0.5, unreliable_weight: float = 0.5,
                        rho: float = 0.9) -> RobustDesign:
    """Design ``theta`` from ``design`` (default the measurement) robustly against ``response``'s set (21).

    Parameters
    ----------
    response : measured S with its uncertainty set (21)
    step_size : the largest ``gamma_i`` that will be used, in ``(0, 2)``; a smaller one keeps (24) < 1
        (the worst case is convex in gamma and equals 1 at gamma = 0)
    design : S_hat the filter inverts (e.g. a model), same harmonics; default ``response.values``
    bandwidth_hz : below it a measured ``|S| < min_magnitude`` is unreliable; default the lowest
        harmonic where ``|S| >= 1``
    min_magnitude : see ``bandwidth_hz``, ``>= 0``
    max_uncertainty : relative radius of the set (21) above which a harmonic is unreliable, ``> 0``
    unreliable_weight : weight on the inverse at unreliable harmonics, in ``[0, 1]``
    rho : harmonics whose worst case (24) exceeds ``rho`` (the bound of (11)), in ``(0, 1]``, get
        the weight that minimises it, or zero if even that is ``>= 1``
    """
    if not 0 < step_size < 2:
        raise ParameterError("step_size", step_size, "0 < step_size < 2")
    for name, value, ok, allowed in (
            ("min_magnitude", min_magnitude, min_magnitude >= 0, ">= 0"),
            ("max_uncertainty", max_uncertainty, max_uncertainty > 0, "> 0"),
            ("unreliable_weight", unreliable_weight, 0 <= unreliable_weight <= 1, "[0, 1]"),
            ("rho", rho, 0 < rho <= 1, "(0, 1]")):
        if not ok:
            raise ParameterError(name, value, allowed)
    h, s = response.harmonics, response.values
    s_design = s if design is None else np.asarray(design, dtype=complex)
    if s_design.shape != s.shape or not np.all(np.isfinite(s_design)) or np.any(s_design == 0):
        raise ParameterError("design", design, f"{h.size} finite non-zero responses at {h.tolist()}")
    if bandwidth_hz is None:
        above = response.freq_hz[np.abs(s) >= 1]
        bandwidth_hz = float(above[0]) if above.size else np.inf
    bounds = (response.beta_lo, response.beta_hi, response.phi)
    gain = step_size * s / s_design  # gamma S G_f at weight 1
    unreliable = ((response.freq_hz < bandwidth_hz) & (np.abs(s) < min_magnitude)
                  | (response.relative_uncertainty > max_uncertainty))
    weights = np.where(unreliable, unreliable_weight, 1.0)
    modified = {int(k): "unreliable" for k in h[unreliable]}
    worst = worst_case_contraction(weights * gain, *bounds)
    for i in np.flatnonzero((worst > rho) & (weights > 0)):
        b = tuple(x[i] for x in bounds)
        best = minimize_scalar(lambda a, i=i, b=b: float(worst_case_contraction(a * gain[i], *b)),
                               bounds=(0.0, weights[i]), method="bounded", options={"xatol": 1e-6})
        weights[i] = best.x if best.fun < 1 - 1e-9 else 0.0
        modified[int(h[i])] = "scaled" if weights[i] > 0 else "zeroed"
    theta = learning_filter(s_design, response.sectors, h, weights)
    contraction = worst_case_contraction(step_size * s * learning_filter_response(theta, h), *bounds)
    return RobustDesign(h, weights, theta, contraction, modified)


def circular_filter(theta: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """FIR ``G_f(q, theta)`` on one period: ``sum_m theta_m signal((t - m) mod N)`` (eq. 16)."""
    n = signal.size
    return np.convolve(np.concatenate([signal, signal]), theta)[n:2 * n]


def ilc_update(z: np.ndarray, error: np.ndarray, theta: np.ndarray, step_size: float) -> np.ndarray:
    """``z_{i+1} = z_i + gamma_i G_f(q, theta) e_i`` over one revolution (eqs. 1, 16, 23)."""
    return np.asarray(z, dtype=float) + step_size * circular_filter(np.asarray(theta, dtype=float),
                                                                    np.asarray(error, dtype=float))


def step_size_schedule(step_size: float, learning: bool, rro_3sigma: float, target: float,
                       restart: float) -> tuple[float, bool]:
    """``gamma_i`` with a stop rule: 0 once ``rro_3sigma <= target``, ``step_size`` again past ``restart``.

    Returns ``(gamma_i, learning)``; ``restart > target`` makes a dead band (ours, after
    the paper's remark that ``gamma_i = 0`` may stop the learning once performance is met).
    """
    if learning and rro_3sigma <= target:
        learning = False
    elif not learning and rro_3sigma > restart:
        learning = True
    return (step_size if learning else 0.0), learning


def averaged_step_size(step_size: float, updates: int, averaging: int) -> float:
    """``gamma_i = step_size / min(i + 1, averaging)``: a step decreasing with the iteration (ours).

    Within eq. (23) (``gamma_i`` a function of the iteration). With ``S G_f = 1`` (Prop. 2)
    and ``gamma_i = 1`` each update replaces ``z`` by the disturbance plus the noise of one
    ``M``-revolution average, so the repeatable PES left never falls below the NRRO over
    ``sqrt(M)``. With ``gamma_i = 1 / (i + 1)`` the table ``z_{i+1}`` is the mean of the
    ``i + 1`` one-step estimates ``z_j + G_f e_j``: their noise averages, and so does the
    error the first estimate makes where ``S G_f != 1`` (each later estimate starts from a
    smaller error, so its share of that is smaller). After ``averaging`` updates the step
    stays ``step_size / averaging``: an exponential average whose residual noise variance
    is ``gamma / (2 - gamma)`` of one window's, which still follows a slowly changing RRO.

    Parameters
    ----------
    step_size : the largest ``gamma`` (the first update's)
    updates : ``i``, updates since learning (re)started
    averaging : ``>= 1``; 1 gives the constant ``gamma_i = step_size`` of the paper's runs
    """
    return step_size / min(updates + 1, averaging)


def repeatable_pes(revolutions: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-sector average of ``M`` revolutions of PES, and the 3-sigma of its noise.

    The noise of the average is estimated from the revolution-to-revolution
    spread: ``3 sqrt(mean_t var_p(pes_p(t)) / M)``.
    """
    revs = np.asarray(revolutions, dtype=float)
    return revs.mean(axis=0), float(3 * np.sqrt(np.mean(np.var(revs, axis=0, ddof=1)) / revs.shape[0]))


class IlcCompensator(Compensator):
    """Cascaded ILC of the DCRS ``z`` on the REF channel; injection for sample ``j`` is ``z[j mod N]``.

    Phases: ``identifying`` (an internal two-pass :class:`ShapedMeasurement`, when no
    response is given; its revolutions with the excitation cancelled are the first
    averaged error ``e_0``, so the first update follows it at once), then ``learning``
    (an update (23) after each ``M`` averaged revolutions, step :func:`averaged_step_size`)
    and ``converged`` (``gamma_i = 0``, still measuring every ``M``
    revolutions, learning again past the restart bound). A new table takes effect
    at the first revolution boundary at or after the first sample not yet
    returned; the ``settle`` revolutions after it are not averaged. Blocks may have
    any size and start anywhere; a window with missing samples is dropped.
    ``history`` holds one dict per window: iteration (index of the table in
    effect), error_norm ``||e_i||_2``, rro_3sigma, noise_3sigma, gamma.

    Parameters
    ----------
    info, lookahead : as :class:`~hil.algorithms.base.Compensator`
    step_size : largest ``gamma`` of (23) while learning (the first update's), in ``(0, 2)``
    averaging : ``>= 1``: ``gamma_i = step_size / min(i + 1, averaging)``, ``i`` the updates since
        learning (re)started or since the averaged error last exceeded ``RESET_RATIO`` times its
        noise while falling or jumping (not stalled, ``STALL``/``JUMP``; :func:`averaged_step_size`);
        1 is the paper's constant ``gamma_i``
    revolutions : ``M >= 2`` revolutions averaged per iteration
    settle : transitional revolutions skipped after a table change, ``>= 0``
    target_3sigma : stop learning (``gamma_i = 0``) when the 3-sigma of the averaged PES is at or
        below it [track]; default 0: keep learning, as in the paper's runs; ``None``: twice the
        3-sigma of the average's own noise (estimated each iteration from the revolution spread)
    restart_3sigma : learn again above it, ``> target_3sigma``; default twice the target
    response : measured S (REF channel, ``info.sectors``); default: measure it first
    harmonics : harmonics learned (default all ``1 .. floor(N/2)``)
    bandwidth_hz, min_magnitude : passed to :func:`robust_modification`
    excitation_amplitude : peak of the identification multisines [track]; default the REF full scale
        (the drive's injection limit)
    identification_revolutions, identification_excitations : ``revolutions`` and ``excitations`` of
        the second (shaped) pass of :class:`ShapedMeasurement`
    """

    channel = Channel.REF
    name = "ilc"

    def __init__(self, info: DriveInfo, lookahead: int, step_size: float = 1.0, revolutions: int = 8,
                 settle: int = 1, target_3sigma: float | None = 0.0, restart_3sigma: float | None = None,
                 response: FrequencyResponse | None = None, harmonics: Any = None,
                 bandwidth_hz: float | None = None, min_magnitude: float = 0.1,
                 excitation_amplitude: float | None = None, identification_revolutions: int = 8,
                 identification_excitations: int = 8, averaging: int = 8):
        super().__init__(info, lookahead)
        n = info.sectors
        if not 0 < step_size < 2:
            raise ParameterError("step_size", step_size, "0 < step_size < 2")
        if revolutions < 2:
            raise ParameterError("revolutions", revolutions, ">= 2 (M revolutions averaged per iteration)")
        if averaging < 1:
            raise ParameterError("averaging", averaging, ">= 1 (iterations over which gamma_i decreases)")
        if settle < 0:
            raise ParameterError("settle", settle, ">= 0 revolutions")
        if target_3sigma is not None and not target_3sigma >= 0:
            raise ParameterError("target_3sigma", target_3sigma, ">= 0 track, or None (noise-based)")
        if restart_3sigma is not None and not restart_3sigma > (target_3sigma or 0.0):
            raise ParameterError("restart_3sigma", restart_3sigma,
                                 f"> target_3sigma ({target_3sigma or 0.0})")
        if bandwidth_hz is not None and not bandwidth_hz > 0:
            raise ParameterError("bandwidth_hz", bandwidth_hz, "> 0 Hz, or None (where |S| first reaches 1)")
        if not min_magnitude >= 0:
            raise ParameterError("min_magnitude", min_magnitude, ">= 0")
        self.step_size, self.revolutions, self.settle = float(step_size), int(revolutions), int(settle)
        self.averaging = int(averaging)
        self.target_3sigma, self.restart_3sigma = target_3sigma, restart_3sigma
        self.harmonics = check_harmonics(all_harmonics(n) if harmonics is None else harmonics, n)
        self._robust = {"bandwidth_hz": bandwidth_hz, "min_magnitude": min_magnitude}
        self._identify = {"amplitude": info.full_scale(Channel.REF) if excitation_amplitude is None
                          else excitation_amplitude, "revolutions": identification_revolutions,
                          "excitations": identification_excitations}
        self.history: list[dict[str, float]] = []
        self._reset()
        if response is None:
            self._measurement = ShapedMeasurement(info, lookahead, Channel.REF, harmonics=self.harmonics,
                                                  **self._identify)
        else:
            self._design(response)

    def _reset(self) -> None:
        n = self.info.sectors
        self.z = np.zeros(n)  # latest table z_i
        self._z_old: np.ndarray | None = None  # table still injected before _switch_at
        self._switch_at = 0
        self.iteration, self.gamma, self._learning = 0, self.step_size, True
        self.updates = 0  # updates since learning (re)started: i of averaged_step_size
        self._last_rro: float | None = None  # the last window's rro_3sigma (none before the first, or a restore)
        self.response: FrequencyResponse | None = None
        self.design: RobustDesign | None = None
        self._measurement: ShapedMeasurement | None = None
        self._window: int | None = None  # first sample of the current averaging window
        self._identified: int | None = None  # first sample after the identification's injection
        self._tables: list[int] = []  # first samples of the latest tables taken into use (table_since)
        self._restored = False  # a restored table, not injected yet
        self._seen = -1  # highest PES sample received
        self._buf = np.full((self.revolutions, n), np.nan)
        self.error_norm = self.rro_3sigma = float("nan")

    @property
    def theta(self) -> np.ndarray | None:
        return None if self.design is None else self.design.theta

    @property
    def table_start(self) -> int:
        """First sample injected with the latest table ``z`` (0 for the initial table)."""
        return self._switch_at

    def table_since(self, sample: int) -> int | None:
        starts = [s for s in self._tables if s <= sample]
        return max(starts) if starts else None

    @property
    def phase(self) -> str:
        """'identifying', 'learning' or 'converged'.

        'identifying' lasts one revolution past the identification's last injected sample, so
        whoever sorts whole revolutions of PES by phase counts that revolution as identification.
        """
        if self.design is None or self._identified is not None and self._seen < self._identified + self.info.sectors:
            return PHASES[0]
        return PHASES[1] if self._learning else PHASES[2]

    def _design(self, response: FrequencyResponse) -> None:
        if response.channel is not Channel.REF or response.sectors != self.info.sectors:
            raise ParameterError("response", f"{response.channel.name}, {response.sectors} sectors",
                                 f"a REF (sensitivity) response with {self.info.sectors} sectors")
        pick = response.positions(self.harmonics)
        if pick is None:
            raise ParameterError("response", response.harmonics.tolist(),
                                 f"a response covering the learned harmonics {self.harmonics.tolist()}")
        sub = FrequencyResponse(self.harmonics, response.values[pick], response.sectors, response.fs_hz,
                                Channel.REF, response.beta_lo[pick], response.beta_hi[pick],
                                response.phi[pick], response.revolutions)
        self.design = robust_modification(sub, self.step_size, **self._robust)
        self.response = sub

    def _table(self, first: int, n: int) -> Injection:
        if self._restored:
            self._tables, self._restored = [first], False
        j = first + np.arange(n)
        values = self.z[j % self.info.sectors]
        if self._z_old is not None:
            values = np.where(j >= self._switch_at, values, self._z_old[j % self.info.sectors])
            if first >= self._switch_at:
                self._z_old = None
        return Injection(Channel.REF, first, values)

    def prime(self, first_sample: int) -> Injection:
        if self._measurement is not None:
            return self._measurement.prime(first_sample)
        return self._table(first_sample, self.lookahead)

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        pes = np.asarray(pes, dtype=float)
        n = self.info.sectors
        self._seen = max(self._seen, first_sample + pes.size - 1)
        if self._measurement is not None:
            injection = self._measurement.process(first_sample, pes)
            if not self._measurement.done:
                return injection
            self._design(self._measurement.result())
            e0, end = self._measurement.repeatable(), self._measurement.end
            self._identified = end
            self._tables.append(end)
            self._measurement = None
            self._window = end + self.settle * n
            if e0.shape[0] >= 2:  # pairs of revolutions: (pes+ + pes-) / 2
                self._iterate(e0, first_sample + self.lookahead, end)
        elif self._window is None:
            self._window = next_boundary(first_sample + self.lookahead, n) + self.settle * n
        if pes.size:
            self._collect(first_sample, pes)
        return self._table(first_sample + self.lookahead, pes.size)

    def _collect(self, first: int, pes: np.ndarray) -> None:
        n = self.info.sectors
        j = first + np.arange(pes.size)
        while True:
            end = self._window + self.revolutions * n
            inside = (j >= self._window) & (j < end)
            self._buf[(j[inside] - self._window) // n, j[inside] % n] = pes[inside]
            if j[-1] < end - 1:
                return
            if np.all(np.isfinite(self._buf)):
                self._iterate(self._buf, first + self.lookahead, end)
            else:  # samples were lost: start again at the next boundary the data reaches
                self._window = max(end, next_boundary(j[0], n))
            self._buf[:] = np.nan

    def _iterate(self, revs: np.ndarray, first_unsent: int, end: int) -> None:
        """One iteration on a complete window (``revs``: the rows to average); schedules the next window."""
        error, noise_3sigma = repeatable_pes(revs)
        self.error_norm = float(np.linalg.norm(error))
        self.rro_3sigma = float(3 * np.std(error))
        target = 2 * noise_3sigma if self.target_3sigma is None else self.target_3sigma
        restart = 2 * target if self.restart_3sigma is None else self.restart_3sigma
        gamma, learning = step_size_schedule(self.step_size, self._learning, self.rro_3sigma, target, restart)
        last, self._last_rro = self._last_rro, self.rro_3sigma
        moving = last is None or not STALL * last <= self.rro_3sigma <= JUMP * last
        if learning and (not self._learning or self.rro_3sigma > RESET_RATIO * noise_3sigma and moving):
            self.updates = 0  # learning again, or the error is not noise and still falling (or jumped): full steps
        self._learning = learning
        self.gamma = 0.0 if self.frozen or gamma == 0 else averaged_step_size(gamma, self.updates, self.averaging)
        self.history.append({"iteration": self.iteration, "error_norm": self.error_norm,
                             "rro_3sigma": self.rro_3sigma, "noise_3sigma": noise_3sigma,
                             "gamma": self.gamma})
        del self.history[:-HISTORY_LIMIT]
        if self.gamma == 0:
            self._window = end
            return
        full = self.info.full_scale(Channel.REF)
        self._z_old = self.z if self._z_old is None else self._z_old
        self._switch_at = next_boundary(first_unsent, self.info.sectors)
        self._tables = [*self._tables[-3:], self._switch_at]
        self.z = np.clip(ilc_update(self.z, error, self.design.theta, self.gamma), -full, full)
        self.iteration += 1
        self.updates += 1
        self._window = self._switch_at + self.settle * self.info.sectors

    def snapshot(self) -> dict[str, Any]:
        d = self.design
        return {"iteration": self.iteration, "gamma": self.gamma, "learning": self._learning,
                "updates": self.updates,
                "z": self.z.tolist(), "theta": None if d is None else d.theta.tolist(),
                "weights": None if d is None else d.weights.tolist(),
                "contraction": None if d is None else d.contraction.tolist(),
                "modified": {} if d is None else {str(k): v for k, v in d.modified.items()},
                "response": None if self.response is None else self.response.to_dict()}

    def restore(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`snapshot`; one taken while identifying restarts the identification."""
        n = self.info.sectors
        try:
            z = np.asarray(state["z"], dtype=float)
            response = None if state["response"] is None else FrequencyResponse.from_dict(state["response"])
            theta = None if state["theta"] is None else np.asarray(state["theta"], dtype=float)
            iteration, gamma, updates = int(state["iteration"]), float(state["gamma"]), int(state.get("updates", 0))
            learning = bool(state["learning"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError("state", state, f"an IlcCompensator.snapshot() mapping ({exc})") from exc
        if z.shape != (n,) or theta is not None and theta.shape != (n,):
            raise ParameterError("state", f"z/theta of length {z.size}", f"length {n} (sectors)")
        self._reset()
        if response is None or theta is None:
            self._measurement = ShapedMeasurement(self.info, self.lookahead, Channel.REF,
                                                  harmonics=self.harmonics, **self._identify)
            return
        self.response = response
        self.harmonics = response.harmonics
        self.design = RobustDesign(response.harmonics, np.asarray(state["weights"], dtype=float), theta,
                                   np.asarray(state["contraction"], dtype=float),
                                   {int(k): v for k, v in state["modified"].items()})
        self.z, self.iteration, self.gamma, self._learning, self.updates = z, iteration, gamma, learning, updates
        self._tables = []  # a restored table takes effect from the first sample it is injected on (_table)
        self._restored = True

    def internals(self) -> dict[str, Any]:
        d = self.design
        return {"iteration": self.iteration, "gamma": self.gamma, "error_norm": self.error_norm,
                "rro_3sigma": self.rro_3sigma, "phase": PHASES.index(self.phase),
                "modified": 0 if d is None else len(d.modified),
                "worst_case": float("nan") if d is None else d.worst_case}

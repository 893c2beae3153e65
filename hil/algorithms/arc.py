# Over 500 lines: one compensator (estimator, K(Q), the Q update and its four guards, persistence).
"""Multiple-period adaptive-repetitive control (ARC) of Pérez-Arancibia, Tsao & Gibson (2008), on the DAC.

Feedback form (eqs. 8-10, Figs. 3 and 6), ``v_k`` applied at ``k + L``::

    w_hat = y - G_hat v                  disturbance estimate (estimator of Fig. 3)
    v     = -K(Q) w_hat,  K(Q) = K_o + Q D          eq. (25)

``K_o`` and ``D`` run in their block structure (:mod:`.repetitive`); ``Q`` is an FIR filter of order
``N_Q`` adapted (our reading of eq. 28) by normalised LMS or inverse QR-RLS on the regressor
``G_hat D w_hat`` with desired signal ``R_o D w_hat``. Guards (ours): a coefficient ball, the
robustness bound (31), clipping with the clipped value fed to the estimator, DAC-saturation
back-off, and the margin floor kept while ``Q`` adapts (:mod:`.margins`). The injection leaves on
the wire's DAC grid through a noise-shaping quantiser (:class:`ShapedQuantiser`).

The derivations, the choices and their measured reasons: ``docs/arc.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, ParameterError
from hil.model.response import FrequencyResponse

from .adaptive_filters import InverseQrRls, Nlms
from .arc_core import FROZEN, NLMS, PENALTY_ROWS, QRRLS, Adaptation, ArcSignals
from .base import Compensator, Injection
from .dsp import Ring, ShapedQuantiser, noise_shaping_filter
from .margins import MARGIN_FLOOR, LoopFamily, MarginGuard, checked_floor
from .repetitive import (
    Plant,
    RepetitiveDesign,
    design_repetitive,
    hann_q0,
    plant_from_frequency_response,
    plant_from_model,
    q_filter,
)
from .repetitive_filters import InternalModel, PlantFilter, RepetitiveFilter

ADAPT = ("none", "lms", "qrrls")
ROTATION_Q0 = (0.1, 0.8, 0.1)  # q0 of eq. (33) for the rotation period (default q)
#: samples per unit of the margin guard's admission (a unit costs 50-100 us: 3-6 us per sample while one runs)
GUARD_UNIT_SAMPLES = 16
_NO_UPPER = np.zeros((1, 1))
#: (scale of the auto learning gains, Hann half-span of the rotation period's q or None: ROTATION_Q0),
#: tried in turn until the design's margins meet the floor (ours; untuned-a's commissioned model passes
#: at (0.25, 8): 29.65 deg worst corner, against 28.54 deg with the auto design)
DESIGN_BACKOFF = ((1.0, None), (0.5, None), (0.25, None), (0.125, None), (0.25, 4), (0.25, 8), (0.25, 16),
                  (0.25, 32))


def _plant_of(plant: Any, lookahead: int, fit_order: int) -> Plant:
    """``G_hat`` from a Plant, a drive model file (its fitted R), a DriveModel or a measured R."""
    if isinstance(plant, Plant):
        return plant
    if hasattr(plant, "r_model"):  # a commissioned DriveModelFile: G_hat = -R z^-L
        r = plant.r_model
        return Plant(r.zeros, r.poles, -r.gain, lookahead + r.delay, lookahead, r.fs_hz)
    if isinstance(plant, dict):
        plant = FrequencyResponse.from_dict(plant)
    if isinstance(plant, FrequencyResponse):
        if plant.channel is not Channel.DAC:
            raise ParameterError("plant.channel", plant.channel.name, "DAC (a measured R = G/(1 + G C))")
        return plant_from_frequency_response(plant.freq_hz, plant.values, plant.fs_hz, fit_order, lookahead)
    if hasattr(plant, "plant") and hasattr(plant, "controller"):
        return plant_from_model(plant, lookahead)
    raise ParameterError("plant", type(plant).__name__, "a Plant, a DriveModel or a FrequencyResponse (DAC)")


def wiener_q(design: RepetitiveDesign, spectrum, n_q: int, points: int = 1 << 15) -> tuple[np.ndarray, float]:
    """The FIR ``Q`` of order ``n_q`` that minimises eq. (28) for a known disturbance, and ``E y^2``.

    ``y = (R_o - Q G_hat) D w`` (``G_hat = G``) for a stationary ``w`` of spectrum ``spectrum(f)``
    (see :func:`~.repetitive_analysis.minimum_variance_floor`): the normal equations of the Wiener filter
    with regressor ``G_hat D w`` and desired signal ``R_o D w``, on ``points`` frequencies.
    What the adaptive filters estimate on line; returns ``(theta, variance)``.
    """
    fs = design.plant.fs_hz
    f = (np.arange(points) + 0.5) * fs / (2 * points)
    th = 2 * np.pi * f / fs
    phi = np.asarray(spectrum(f), dtype=float)
    desired = design.r_o(th) * design.d(th)
    basis = (design.plant.response(f) * design.d(th))[:, None] * np.exp(-1j * th[:, None] * np.arange(n_q + 1))
    weighted = basis * phi[:, None]
    theta = np.linalg.solve(np.real(basis.conj().T @ weighted), np.real(weighted.conj().T @ desired))
    return theta, float(np.mean(np.abs(desired - basis @ theta) ** 2 * phi))


class ArcCompensator(Compensator):
    """Multiple-period repetitive controller ``K_o`` plus adaptive FIR ``Q``, on the DAC.

    Parameters
    ----------
    info : the drive's :class:`DriveInfo`
    lookahead : ``L`` [samples]; ``v`` computed from the PES up to ``k`` is applied at ``k + L``
    plant : :class:`Plant` (with the same ``L`` and ``fs``), a ``DriveModel`` (then
        :func:`plant_from_model`), or a measured ``R``: a :class:`FrequencyResponse` on
        ``Channel.DAC`` or its ``to_dict()`` (then :func:`plant_from_frequency_response`
        of order ``fit_order``; 10 fits perez2008's 39 harmonics to 1 %)
    periods : ``N_k`` [samples]; default ``(info.sectors,)``
    gammas, cancel_radius, weights : see :func:`design_repetitive`
    learning_gain : see :func:`design_repetitive`; default ``"auto"``: 0.02 for the rotation
        period, 0.05 for the others (whose narrow ``q`` leaves a shorter learning weight); with
        ``margin_models`` and ``gammas="auto"`` lowered (and, with ``q="auto"``, the rotation
        period's ``q`` narrowed) while the design's margins are below ``margin_floor``
        (``DESIGN_BACKOFF``; the rung taken is in :meth:`internals`)
    q : see :func:`design_repetitive`; default ``"auto"``: for the rotation period ``info.sectors``
        (its RRO has every harmonic) eq. (33) with ``q0 = 0.1 z^-1 + 0.8 + 0.1 z`` (``ROTATION_Q0``:
        the paper's 0.2/0.6/0.2 leaves ``1 - q`` up to 0.41 near Nyquist, more than a small learning
        gain overcomes: the notch depth is about ``(1 - q) / (1 - q + gamma W |G-|^2)``, and the RRO
        harmonics above 2 kHz stayed); ``"narrow"`` for the others (non-synchronous disturbances
        with few harmonics: a ``D_k`` near 1 elsewhere leaves the regressor ``D w_hat`` of ``Q``
        close to ``w_hat``)
    shaping : order in 0..8 of the noise-shaping quantiser of the injection (ours, see
        :class:`ShapedQuantiser` and :func:`noise_shaping_filter`; 0: plain rounding), or
        ``None``: values leave unrounded (the link rounds them)
    adapt : ``"none"`` (``Q`` fixed, zero unless restored), ``"lms"`` (normalised LMS,
        ``step_size`` in (0, 2), default 0.002) or ``"qrrls"`` (inverse QR-RLS, ``forgetting``
        in (0, 1], default 0.9999; ``delta > 0`` the initial ``P = delta I``, default 10: a weak
        prior, so the directions the regressor hardly excites are learnt too;
        ``step_size`` in (0, 1] scales its change)
    n_q : order ``N_Q >= 0`` of ``Q`` (``N_Q + 1`` coefficients)
    rows_per_update : the adaptive filter sees the last ``rows_per_update`` regressor rows of
        each chunk (``None``: all); fewer rows cut the inverse QR-RLS cost (O(N_Q^2) per row)
        at the price of a slower, noisier estimate of the same Wiener solution
    q_bound : radius of the coefficient ball (``||theta||_2``, DAC units per track);
        default ten times the peak gain ``max |K_o(e^jw)|`` of the repetitive part
    model_error : relative model error in (0, 1) the robustness bound (31) allows, default 0.2
    margin_weight, margin_band_hz : ``rho >= 0`` and ``(f1, f2)`` [Hz] of the margin penalty of the
        inverse QR-RLS (ours): it minimises ``E e^2 + rho (E psi^2 / p) theta^T P theta`` with
        ``theta^T P theta`` the mean of ``|G_hat D Q|^2`` over ``f1..f2`` (``p = tr P / (N_Q + 1)``),
        fed as pseudo-rows with desired value 0, one per 5 data rows in turn. The unpenalised Wiener
        ``Q`` trades margins for variance (waterbed: it raises ``|zeta|`` around the crossover);
        defaults 0.15 and ``(fs/24, fs/6)`` (390-1560 Hz): on perez2008 at ``L = 5`` the adapted
        ``Q`` then keeps a phase margin of about 30.6 deg (22-25 deg without), for 3 % more 3-sigma
    saturation_backoff : factor in (0, 1] applied to ``theta`` per saturation report
    margin_models : models with ``plant_response`` and ``controller_response`` [Hz] (the fitted one
        first, :func:`~.margins.uncertainty_corners`), or None: no margin check or guard
    margin_floor : ``(gain margin dB, phase margin deg)`` the loop must exceed on every model
    margin_check_revolutions : revolutions between admissions of the adapted ``Q`` (integer >= 1)
    core : ``"compiled"``: each PES block in one numba call (:mod:`.arc_core`: signal path and filter update);
        ``"numpy"``: the reference (:mod:`.repetitive_filters`, numpy), equal to rounding
    """

    channel = Channel.DAC
    name = "arc"
    feedback = True

    def __init__(self, info: DriveInfo, lookahead: int, plant: Any, periods: Sequence[int] | None = None,
                 gammas: str | Sequence[float] = "auto", q: Any = "auto", cancel_radius: float = 0.95,
                 learning_gain: Any = "auto", weights: Any = "flat", shaping: int | None = 3,
                 adapt: str = "none", n_q: int = 64, step_size: float | None = None,
                 forgetting: float = 0.9999, delta: float = 10.0, rows_per_update: int | None = None,
                 q_bound: float | None = None, model_error: float = 0.2, margin_weight: float = 0.15,
                 margin_band_hz: tuple[float, float] | None = None, saturation_backoff: float = 0.5,
                 fit_order: int = 10, margin_models: Sequence[Any] | None = None,
                 margin_floor: Sequence[float] = MARGIN_FLOOR, margin_check_revolutions: int = 16,
                 core: str = "compiled"):
        super().__init__(info, lookahead)
        plant = _plant_of(plant, self.lookahead, fit_order)
        if plant.lookahead != self.lookahead:
            raise ParameterError("plant.lookahead", plant.lookahead, f"= lookahead ({self.lookahead})")
        if not np.isclose(plant.fs_hz, info.fs_hz, rtol=1e-9):
            raise ParameterError("plant.fs_hz", plant.fs_hz, f"= the drive's fs ({info.fs_hz})")
        if adapt not in ADAPT:
            raise ParameterError("adapt", adapt, " | ".join(ADAPT))
        if int(n_q) != n_q or n_q < 0:
            raise ParameterError("n_q", n_q, "integer >= 0")
        if not 0 < saturation_backoff <= 1:
            raise ParameterError("saturation_backoff", saturation_backoff, "(0, 1]")
        if shaping is not None and (int(shaping) != shaping or not 0 <= shaping <= 8):
            raise ParameterError("shaping", shaping, "None or an integer 0..8")
        periods = (info.sectors,) if periods is None else tuple(periods)
        self.adapt, self.n_q, self.backoff = adapt, int(n_q), float(saturation_backoff)
        if int(margin_check_revolutions) != margin_check_revolutions or margin_check_revolutions < 1:
            raise ParameterError("margin_check_revolutions", margin_check_revolutions, "integer >= 1")
        self._check_every = int(margin_check_revolutions)
        self._revolution_samples = self._unit_samples = 0
        self._since_check = 0
        self._design_within_margins(plant, periods, gammas, q, cancel_radius, learning_gain, weights,
                                    margin_models, checked_floor(margin_floor))
        if rows_per_update is not None and (int(rows_per_update) != rows_per_update or rows_per_update < 1):
            raise ParameterError("rows_per_update", rows_per_update, "None or an integer >= 1")
        self.rows_per_update = None if rows_per_update is None else int(rows_per_update)
        if not 0 < model_error < 1:
            raise ParameterError("model_error", model_error, "(0, 1)")
        taps = self.n_q + 1
        self._fft = max(2048, 1 << int(np.ceil(np.log2(8 * taps))))
        grid = 2 * np.pi * np.arange(self._fft // 2 + 1) / self._fft
        rd = self.design.r_o(grid) * self.design.d(grid)
        self._t_o = 1.0 - rd  # G_hat K_o (eq. 20)
        self._t_q = plant.response(grid * info.fs_hz / (2 * np.pi)) * self.design.d(grid)  # G_hat D
        self.t_bound = 1.0 / float(model_error)
        t_peak = float(np.max(np.abs(self._t_o)))
        if not t_peak < self.t_bound:
            raise ParameterError("model_error", model_error, f"(0, {1 / t_peak:.3g}): K_o alone has "
                                 f"|G_hat K_o| = {t_peak:.3g} (eq. 31)")
        self.q_bound = 10 * float(np.max(np.abs(self.design.k_o(grid)))) if q_bound is None else float(q_bound)
        if not (np.isfinite(self.q_bound) and self.q_bound > 0):
            raise ParameterError("q_bound", q_bound, "> 0 (finite)")
        if adapt == "lms":
            mu = 0.002 if step_size is None else step_size
            if not 0 < mu < 2:
                raise ParameterError("step_size", step_size, "(0, 2) for normalised LMS")
            self.filter: Nlms | InverseQrRls | None = Nlms(taps, mu)
        elif adapt == "qrrls":
            self.filter = InverseQrRls(taps, forgetting, delta, core)
            self._rls_scale = 1.0 if step_size is None else float(step_size)
            if not 0 < self._rls_scale <= 1:
                raise ParameterError("step_size", step_size, "(0, 1] for inverse QR-RLS")
        else:
            self.filter = None
        self.theta = np.zeros(taps)
        self._penalty = self._penalty_rows(plant, margin_weight, margin_band_hz)
        self._penalty_state = np.zeros(2, dtype=np.int64)  # the next pseudo-row, data rows since the last
        self._psi_power = 0.0
        # blocks computable at once: G_hat looks back >= delay samples, each R_k loop >= t_lag
        self.max_chunk = c = min(plant.delay, *(s.t_lag for s in self.design.stages))
        self.limit = info.full_scale(Channel.DAC)
        self._quantiser = None if shaping is None else ShapedQuantiser(
            info.dac_lsb, noise_shaping_filter(plant, int(shaping)), self.limit)
        if core not in ("compiled", "numpy"):
            raise ParameterError("core", core, "'compiled' or 'numpy'")
        reference = core == "numpy"  # each path builds only its own buffers
        self._k_o = RepetitiveFilter(self.design, c) if reference else None
        self._d = InternalModel(self.design, c) if reference else None
        # G_hat v (applied v): the estimator; G_hat v_o: desired R_o D w_hat; G_hat D w_hat: regressor
        self._g_est, self._g_rep, self._g_reg = ((PlantFilter(plant, c) for _ in range(3)) if reference
                                                 else (None, None, None))
        self._dw, self._psi = (Ring(taps + c), Ring(taps + c)) if reference else (None, None)
        self._signals = None if reference else ArcSignals(self.design, plant, taps, c, self.limit, self._quantiser)
        self._powers = np.zeros(3)  # the compiled block's running means: w_hat, psi, error
        self._adaptation_key: tuple | None = None
        self._adaptation_view: Adaptation | None = None
        self.saturations = 0
        self.clipped = 0
        self._next: int | None = None
        self._error_power = 0.0
        self._w_power = 0.0

    def _design_within_margins(self, plant: Plant, periods: tuple[int, ...], gammas: Any, q: Any,
                               cancel_radius: float, learning_gain: Any, weights: Any,
                               margin_models: Sequence[Any] | None, floor: tuple[float, ...]) -> None:
        """``self.design`` (and ``self.guard``): the first rung of ``DESIGN_BACKOFF`` whose margins meet the floor.

        Only the auto settings are changed (``learning_gain``, ``q`` and ``gammas`` ``"auto"``): the
        learning gains lowered, then the rotation period's ``q`` narrowed (a Hann ``q0`` of the half-span
        given: the internal model leaves the harmonics near the crossover alone); a design given by the
        operator is checked as it is.
        """
        rotation = self.info.sectors
        auto_q = isinstance(q, str) and q == "auto"
        auto_gain = isinstance(learning_gain, str) and learning_gain == "auto"
        gains = [0.02 if n_k == rotation else 0.05 for n_k in periods] if auto_gain else learning_gain
        ladder = [(1.0, None)]
        if auto_gain and isinstance(gammas, str) and margin_models is not None:
            ladder = [rung for rung in DESIGN_BACKOFF if auto_q or rung[1] is None]
        family = None
        for scale, half_span in ladder:
            q_k = q if not auto_q else [
                q_filter(ROTATION_Q0 if half_span is None else hann_q0(half_span)) if n_k == rotation else "narrow"
                for n_k in periods]
            self.design: RepetitiveDesign = design_repetitive(
                plant, periods, gammas, q_k, cancel_radius, [g * scale for g in gains] if auto_gain else gains,
                weights)
            self.learning_gain_scale, self.rotation_q_half_span = scale, half_span or 0
            if margin_models is None:
                self.guard = None
                return
            family = (LoopFamily(self.design, margin_models, q_taps=self.n_q + 1) if family is None
                      else family.for_design(self.design))
            try:
                self.guard = MarginGuard(family, floor)
                return
            except ParameterError as exc:
                if (scale, half_span) == ladder[-1] or not family.own_loop_meets(floor):
                    tried = (f" (the auto design tried {len(ladder)} ways: learning gains down to 1/8, the "
                             f"rotation q narrowed to a Hann half-span of {half_span})"
                             if (scale, half_span) == ladder[-1] and len(ladder) > 1 else "")
                    raise ParameterError(exc.field, exc.value, exc.allowed + tried) from exc

    def _penalty_rows(self, plant: Plant, weight: float, band: tuple[float, float] | None) -> np.ndarray | None:
        """Rows ``sqrt(lambda_j) u_j / sqrt(p)`` of ``P / p`` (eigen-decomposition) or None."""
        fs = self.info.fs_hz
        if not (np.isfinite(weight) and weight >= 0):
            raise ParameterError("margin_weight", weight, ">= 0")
        f1, f2 = (fs / 24, fs / 6) if band is None else (float(band[0]), float(band[1]))
        if not 0 < f1 < f2 < fs / 2:
            raise ParameterError("margin_band_hz", band, f"(f1, f2) with 0 < f1 < f2 < fs/2 = {fs / 2}")
        self.margin_weight, self.margin_band_hz = float(weight), (f1, f2)
        if weight == 0 or not isinstance(self.filter, InverseQrRls):
            return None
        f = np.linspace(f1, f2, 1024)
        th = 2 * np.pi * f / fs
        basis = (plant.response(f) * self.design.d(th))[:, None] * np.exp(-1j * th[:, None] * np.arange(self.n_q + 1))
        p = np.real(basis.conj().T @ basis) / f.size
        lam, u = np.linalg.eigh(p / (np.trace(p) / p.shape[0]))
        keep = lam > 1e-9 * lam[-1]
        return (u[:, keep] * np.sqrt(lam[keep])).T

    def _penalise(self, rows: int) -> None:
        """After ``rows`` data rows: the margin penalty's pseudo-row once ``PENALTY_ROWS`` have passed since the
        last one, sized for them (the reference's; the compiled block does the same)."""
        state = self._penalty_state
        state[1] += rows
        if state[1] < PENALTY_ROWS:
            return
        j = int(state[0])
        state[0] = (j + 1) % self._penalty.shape[0]
        row = self._penalty[j] * np.sqrt(self._penalty.shape[0] * state[1] * self.margin_weight * self._psi_power)
        self.filter.update(row[None, :], np.array([-row @ self.filter.weights]), self._rls_scale)
        state[1] = 0

    # ------------------------------------------------------------------ state
    def _reset_signals(self) -> None:
        for part in (self._k_o, self._d, self._g_est, self._g_rep, self._g_reg, self._dw, self._psi,
                     self._quantiser, self._signals):
            if part is not None:
                part.reset()

    def prime(self, first_sample: int) -> Injection:
        self._reset_signals()
        self._next = int(first_sample)
        return super().prime(first_sample)

    def _t_scale(self, theta: np.ndarray) -> tuple[float, float]:
        """(largest factor s <= 1 with ``|G_hat (K_o + s Q D)| <= t_bound`` on the grid, peak at s = 1)."""
        b = self._t_q * np.fft.rfft(theta, self._fft)
        a = self._t_o
        peak = float(np.max(np.abs(a + b)))
        if peak <= self.t_bound:
            return 1.0, peak
        c2 = b.real ** 2 + b.imag ** 2
        c1 = 2 * (a.real * b.real + a.imag * b.imag)
        c0 = a.real ** 2 + a.imag ** 2 - self.t_bound ** 2  # < 0: K_o alone meets the bound
        ok = c2 > 0
        roots = (-c1[ok] + np.sqrt(c1[ok] ** 2 - 4 * c2[ok] * c0[ok])) / (2 * c2[ok])
        return float(min(1.0, np.min(roots))), peak

    def _bounded(self, theta: np.ndarray) -> np.ndarray:
        """Projected into the coefficient ball, then scaled to the robustness bound (31)."""
        norm = float(np.linalg.norm(theta))
        if norm > self.q_bound:
            theta = theta * (self.q_bound / norm)
        scale, _ = self._t_scale(theta)
        return theta * (scale * (1 - 1e-9)) if scale < 1.0 else theta

    def _set_theta(self, theta: np.ndarray) -> None:
        """Bound ``theta``, make it the adaptive filter's, and apply it (guarded: admitted from ``Q = 0`` at once)."""
        theta = self._bounded(theta)
        if self.filter is not None:
            self.filter.weights[:] = theta
        self.theta = theta if self.guard is None else self.guard.admit(np.zeros_like(theta), theta)

    def report_saturation(self, events: int) -> None:
        """DAC saturation the drive saw (the loop passes its DRIVE_STATUS flag): counted; shrinks ``theta``."""
        if events < 0:
            raise ParameterError("events", events, ">= 0")
        if events:
            self.saturations += int(events)
            shrunk = self._bounded(self.theta * self.backoff)  # at once, towards Q = 0 (the design's margins)
            if self.filter is not None:
                self.filter.weights[:] = shrunk
            self.theta = shrunk
            if self.guard is not None:  # checked over the next samples, one unit per 16, as any admission
                self.guard.start(np.zeros_like(shrunk), shrunk)

    # ------------------------------------------------------------------ loop
    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        """The block's injection, chunk after chunk (each computable at once); the adaptive filter updates (and
        is bounded) per chunk, and ``theta``, the ``Q`` applied, is taken from it at the block's end: directly,
        or admitted by the margin guard."""
        pes = np.asarray(pes, dtype=float)
        if not np.all(np.isfinite(pes)):
            raise ParameterError("pes", pes[~np.isfinite(pes)][:3].tolist(), "finite values [track]")
        if self._next != first_sample:  # first block or a gap: restart the signals, keep theta
            self._reset_signals()
        if self._signals is None:
            out = np.empty(pes.size)
            samples = 0
            for i in range(0, pes.size, self.max_chunk):
                out[i:i + self.max_chunk], n = self._chunk_reference(pes[i:i + self.max_chunk])
                samples += n
        else:
            out, samples = self._block_compiled(pes)
        if samples:
            self._adapted(samples)
        self._next = first_sample + pes.size
        return Injection(self.channel, first_sample + self.lookahead, out)

    def _adaptation(self) -> Adaptation | None:
        """The adaptive filter as the compiled block sees it, made again when it changes (frozen, or its arrays
        replaced by a restore); the bounds, ``rows_per_update``, the step scale and the penalty weight it carries
        are fixed at construction."""
        f = self.filter
        if f is None:
            return None
        key = (self.frozen, id(f.weights), id(getattr(f, "upper", None)))
        if key != self._adaptation_key:
            self._adaptation_key, self._adaptation_view = key, self._make_adaptation()
        return self._adaptation_view

    def _make_adaptation(self) -> Adaptation:
        f = self.filter
        if self.frozen:
            return Adaptation(FROZEN, f.weights, _NO_UPPER)
        rows = self.rows_per_update or 0
        bound = {"q_bound": self.q_bound, "t_o": self._t_o, "t_q": self._t_q, "t_bound": self.t_bound,
                 "nfft": self._fft}
        if isinstance(f, InverseQrRls):
            penalty = {} if self._penalty is None else {"penalty": self._penalty, "penalty_weight": self.margin_weight,
                                                         "penalty_state": self._penalty_state}
            return Adaptation(QRRLS, f.weights, f.upper, f.forgetting, self._rls_scale, rows, **penalty, **bound)
        return Adaptation(NLMS, f.weights, _NO_UPPER, rows=rows, step_size=f.step_size, eps=f.eps, **bound)

    def _block_compiled(self, pes: np.ndarray) -> tuple[np.ndarray, int]:
        powers = self._powers
        powers[:] = (self._w_power, self._psi_power, self._error_power)
        v, samples, clipped = self._signals.block(pes, self.theta, self.max_chunk, self._adaptation(), powers)
        self._w_power, self._psi_power, self._error_power = (float(x) for x in powers)
        self.clipped += clipped
        return v, samples

    def _chunk_reference(self, y: np.ndarray) -> tuple[np.ndarray, int]:
        """One chunk in numpy, on :mod:`.repetitive_filters` (the compiled block is tested against it):
        ``(v, samples updated)``."""
        n, taps = y.size, self.n_q + 1
        w_hat = y - self._g_est.output(n)  # estimator, Fig. 3
        v_o = -self._k_o.step(w_hat)
        dw = self._d.step(w_hat)
        start = self._dw.count
        self._dw.push(dw)
        v = v_o - self._dw.window(start, n, taps) @ self.theta  # K(Q) = K_o + Q D, eq. (25)
        bad = ~np.isfinite(v) | (np.abs(v) > self.limit)
        if bad.any():
            self.clipped += int(bad.sum())
            v = np.clip(np.nan_to_num(v, nan=0.0), -self.limit, self.limit)
        if self._quantiser is not None:
            v = self._quantiser.step(v)  # the value the drive applies: the estimator's input
        self._g_est.push(v)
        self._w_power += 0.01 * (float(np.mean(w_hat * w_hat)) - self._w_power)
        if self.filter is None:
            return v, 0
        desired = w_hat + self._g_rep.output(n)  # R_o D w_hat, eq. (28)
        self._g_rep.push(v_o)
        psi = self._g_reg.output(n)  # G_hat D w_hat
        self._g_reg.push(dw)
        self._psi.push(psi)
        phi = self._psi.window(start, n, taps)
        self._psi_power += 0.01 * (float(np.mean(psi * psi)) - self._psi_power)
        error = desired - phi @ self.filter.weights
        self._error_power += 0.01 * (float(np.mean(error * error)) - self._error_power)
        if self.frozen or not np.all(np.isfinite(error)):
            return v, 0
        rows = slice(None) if self.rows_per_update is None else slice(-self.rows_per_update, None)
        if isinstance(self.filter, InverseQrRls):
            self.filter.update(phi[rows], error[rows], self._rls_scale)  # eq. (28)
            if self._penalty is not None:
                self._penalise(phi[rows].shape[0])
        else:
            self.filter.update(phi[rows], error[rows])
        self.filter.weights[:] = self._bounded(self.filter.weights)
        return v, n

    def _adapted(self, samples: int) -> None:
        """After ``samples`` updated samples: apply the filter's estimate (bounded after each chunk's update), or
        (guarded) admit it over the next samples.

        Guarded, one unit of an admission (:meth:`~.margins.MarginGuard.step`, 50-100 us) runs per
        ``GUARD_UNIT_SAMPLES`` samples: one starts every ``margin_check_revolutions`` (or when the last one ends).
        """
        if self.guard is None:
            self.theta = self.filter.weights.copy()  # bounded after each chunk's update
            return
        revolutions, self._revolution_samples = divmod(self._revolution_samples + samples, self.info.sectors)
        self._since_check += revolutions
        units, self._unit_samples = divmod(self._unit_samples + samples, GUARD_UNIT_SAMPLES)
        for _ in range(units):
            if not self.guard.busy:
                if self._since_check < self._check_every:
                    return
                self._since_check = 0
                self.guard.start(self.theta, self.filter.weights.copy())
            admitted = self.guard.step()
            if admitted is not None:
                self.theta = admitted

    # ------------------------------------------------------------------ persistence, telemetry
    def _identity(self) -> dict[str, Any]:
        d = self.design
        return {"periods": list(d.periods), "multiples": list(d.multiples), "gammas": list(d.gammas),
                "lookahead": self.lookahead, "n_q": self.n_q}

    def snapshot(self) -> dict[str, Any]:
        state = {"method": self.name, **self._identity(), "adapt": self.adapt, "theta": self.theta.tolist(),
                 "saturations": self.saturations, "clipped": self.clipped}
        if self.filter is not None:
            state["adaptive_filter"] = self.filter.state()
        return state

    def restore(self, state: dict[str, Any]) -> None:
        """Restore ``theta`` (projected into the bounds) and counters; signal buffers restart."""
        if state.get("method") != self.name:
            raise ParameterError("state.method", state.get("method"), f"'{self.name}'")
        for key, value in self._identity().items():
            got = state.get(key)
            same = (np.allclose(got, value, rtol=1e-12) if key == "gammas" and got is not None
                    and len(got) == len(value) else got == value)
            if not same:
                raise ParameterError(f"state.{key}", got, f"{value} (the design of this compensator)")
        theta = np.asarray(state["theta"], dtype=float)
        if theta.shape != self.theta.shape or not np.all(np.isfinite(theta)):
            raise ParameterError("state.theta", f"shape {theta.shape}", f"{self.theta.size} finite values")
        if self.filter is not None and state.get("adapt") == self.adapt and "adaptive_filter" in state:
            self.filter.set_state(state["adaptive_filter"])
        self._set_theta(theta)
        self.saturations = int(state.get("saturations", 0))
        self.clipped = int(state.get("clipped", 0))
        self._reset_signals()
        self._next = None

    def q_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``Q(e^jw)`` of the current coefficients."""
        th = 2 * np.pi * np.atleast_1d(np.asarray(freq_hz, dtype=float)) / self.info.fs_hz
        return np.exp(-1j * th[:, None] * np.arange(self.n_q + 1)[None, :]) @ self.theta

    def internals(self) -> dict[str, Any]:
        guard = {} if self.guard is None else {**self.guard.margins, "margin_limited": self.guard.limited,
                                               "learning_gain_scale": self.learning_gain_scale,
                                               "rotation_q_half_span": self.rotation_q_half_span}
        return {
            **guard,  # the applied Q's, on the fitted model and its uncertainty corners
            "q_norm": float(np.linalg.norm(self.theta)),
            "q_bound": self.q_bound,
            "t_peak": self._t_scale(self.theta)[1],
            "t_bound": self.t_bound,
            "saturations": self.saturations,
            "clipped": self.clipped,
            "adapting": int(self.filter is not None and not self.frozen),
            "error_rms": float(np.sqrt(self._error_power)),
            "w_hat_rms": float(np.sqrt(self._w_power)),
            "periods": len(self.design.stages),
        }

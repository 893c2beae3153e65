"""Stability margins of the drive's loop with the repetitive plug-in, and a guard that keeps them.

The plug-in of :mod:`.arc` closes ``v = -K/(1 - K G_hat)`` (``K = K_o + Q D``) around the drive's own
loop; the loop broken at the plant input is ``G (C + z^-L v)``. Pérez-Arancibia et al. check the gain
and phase margins of their fixed designs against a floor (MGM 1.48 dB, MPM 29.5 deg). Ours:

- :class:`LoopFamily`: that loop on a dense grid for several models at once (the fitted one and the
  corners of its measured uncertainty, :func:`uncertainty_corners`), everything but ``Q`` computed once,
  so the margins of a new ``Q`` cost one compiled pass over the grid per model (:mod:`.margins_core`);
- :class:`MarginGuard`: the adapted ``Q`` is applied only where the worst margins over the family stay
  above the floor; otherwise the largest step towards it that does (bisection) is applied.
"""

from __future__ import annotations

import copy
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core import ParameterError

from . import margins_core as core

#: paper's margin floor (Pérez-Arancibia et al.): minimum gain margin [dB] and phase margin [deg]
MARGIN_FLOOR = (1.48, 29.5)
#: halvings of the step towards a candidate ``Q`` that fails the floor (step resolution 1/8)
BISECTIONS = 3
#: grid points per unit of an admission (``Q``, or one model's margins, on a slice of the grid: 50-100 us)
SLICE = 4096


@dataclass(frozen=True)
class Margins:
    """Minimum gain margin [dB] (closest to 0 dB, negative for a gain-reduction margin) and phase margin."""

    gain_db: float
    phase_deg: float
    stability: float  # min |1 + L|
    gain_crossover_hz: float
    phase_crossover_hz: float


def margin_grid(design, points: int = 20000, per_notch: int = 40) -> np.ndarray:
    """Frequencies [Hz] for margins: log-spaced, refined geometrically around every notch."""
    fs = design.plant.fs_hz
    base = np.geomspace(0.5, fs / 2 * 0.9999, points)
    offsets = np.geomspace(1e-7, 0.45, per_notch)
    parts = [base]
    for s, notch in zip(design.stages, design.notch_hz(), strict=True):
        step = fs / s.delay
        parts.append((notch[:, None] + step * np.concatenate([-offsets, offsets])[None, :]).ravel())
    f = np.unique(np.concatenate(parts))
    return f[(f > 0) & (f < fs / 2)]


def frequency_margins(loop: np.ndarray, freq_hz: np.ndarray) -> Margins:
    """Margins of a loop gain sampled on a dense increasing grid (linear interpolation between points).

    Gain margin: ``-20 log10 |L|`` where the phase crosses -180 deg, the one closest to 0 dB
    (negative: the loop tolerates that much gain reduction); phase margin: ``180 + angle L``
    (wrapped to +-180) where ``|L|`` crosses 1, the smallest in magnitude; ``min |1 + L|``.
    (What ``control.stability_margins`` gives on an FRD, without its interpolation cost.)
    """
    f = np.asarray(freq_hz, dtype=float)
    run = core.new_run()
    none = np.empty(0, dtype=complex)
    core.margins_run(np.asarray(loop, dtype=complex), none, none, none, none, 0.0, f, 0, f.size, run)
    return _margins_of(run)


def _margins_of(run: np.ndarray) -> Margins:
    if run[core.BAD]:  # a non-finite point: the loop is not defined there (no margin meets a floor)
        return Margins(np.nan, np.nan, np.nan, np.nan, np.nan)
    return Margins(float(run[core.GAIN]), float(run[core.PHASE]), float(run[core.STABILITY]),
                   float(run[core.F_UNITY]), float(run[core.F_180]))


def _drain(units: Generator[None, None, Any]) -> Any:
    """Run a generator of units to its end: its value."""
    while True:
        try:
            next(units)
        except StopIteration as done:
            return done.value


class LoopFamily:
    """The drive's loop with the plug-in on a frequency grid, for each of ``models`` (``Q`` varies).

    The loop broken at the plant input, ``G (C + z^-L v)``, ``v = -K/(1 - K G_hat)`` with
    ``K = K_o + Q D``; ``G`` and ``C`` from each model (``plant_response``, ``controller_response`` of
    a frequency in Hz); ``q_taps``: the length of the ``Q`` whose responses it gives. In ``Q`` the loop is
    a Moebius map, ``(a + b Q) / (1 + c Q)``: ``a`` the loop with ``K_o`` alone,
    ``b = -D (own G_hat + G z^-L) / (R_o D)``, ``c = -D G_hat / (R_o D)`` (``R_o D = 1 - K_o G_hat``).
    """

    def __init__(self, design, models: Sequence[Any], freq_hz: np.ndarray | None = None, q_taps: int = 0):
        if not models:
            raise ParameterError("models", "none", "at least one drive model")
        self.freq_hz = f = margin_grid(design) if freq_hz is None else np.asarray(freq_hz, dtype=float)
        th = design.plant.theta(f)
        self.q_taps = int(q_taps)
        self._two_cos, self._e_jw = 2 * np.cos(th), np.exp(-1j * th)  # Q's grid (margins_core.q_series)
        delay = np.exp(-1j * th * design.plant.lookahead)
        self._paths = []  # (the drive's own loop, the factor of v) per model
        for model in models:
            g = model.plant_response(f)
            self._paths.append((g * model.controller_response(f), g * delay))
        self._own: list[Margins] | None = None  # the drive's own loop's margins (no design in them)
        self._set_design(design)

    def _set_design(self, design) -> None:
        th = design.plant.theta(self.freq_hz)
        k_o, d = design.k_o(th), design.d(th)
        rd = design.r_o(th) * d
        g_hat = design.plant.response(self.freq_hz)
        self._c = -d * g_hat / rd
        self._ab = [(own - factor * k_o / rd, -d * (own * g_hat + factor) / rd) for own, factor in self._paths]

    def for_design(self, design) -> LoopFamily:
        """The same models and grid with another repetitive design of the same plant (the models' loops reused)."""
        other = copy.copy(self)
        other._set_design(design)
        return other

    @property
    def size(self) -> int:
        """The number of models."""
        return len(self._paths)

    def q_response(self, theta: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """``Q(e^jw) = sum_i theta_i e^-jwi`` on the grid (or on ``rows`` of it)."""
        theta = np.asarray(theta, dtype=float)
        if theta.size != self.q_taps:
            raise ParameterError("theta", f"{theta.size} taps", f"{self.q_taps} (q_taps)")
        two_cos, e_jw = self._two_cos[rows], self._e_jw[rows]
        out = np.empty(two_cos.size, dtype=complex)
        core.q_series(theta, two_cos, e_jw, out)
        return out

    def margin_units(self, index: int, q_from: np.ndarray | None, q_to: np.ndarray | None = None,
                     step: float = 0.0) -> Generator[None, None, Margins]:
        """Margins of model ``index`` with the plug-in of ``Q`` (None: ``Q = 0``), ``Q`` the point ``step`` of the
        way from ``q_from`` to ``q_to`` (default: ``q_from``), yielding after each :data:`SLICE` points of the
        grid; returns them."""
        (a, b), size = self._ab[index], self.freq_hz.size
        q_from = np.zeros(size, dtype=complex) if q_from is None else np.asarray(q_from, dtype=complex)
        q_to = q_from if q_to is None else np.asarray(q_to, dtype=complex)
        run = core.new_run()
        for first in range(0, size, SLICE):
            core.margins_run(a, b, self._c, q_from, q_to, float(step), self.freq_hz, first,
                             min(first + SLICE, size), run)
            yield
        return _margins_of(run)

    def model_margins(self, index: int, q_response: np.ndarray | None = None) -> Margins:
        """Margins of model ``index`` with the plug-in of ``Q`` (None: ``Q = 0``), at once."""
        return _drain(self.margin_units(index, q_response))

    def own_loop_meets(self, floor: tuple[float, float]) -> bool:
        """Whether the drive's own loop (no plug-in) meets ``floor`` on every model."""
        return all(meets(m, floor) for m in self.margins(plug_in=False))

    def margins(self, q_response: np.ndarray | None = None, plug_in: bool = True) -> list[Margins]:
        """Margins per model (``plug_in=False``: the drive's own loop, ``v = 0``, computed once)."""
        if not plug_in:
            if self._own is None:
                self._own = [frequency_margins(own, self.freq_hz) for own, _ in self._paths]
            return self._own
        return [self.model_margins(i, q_response) for i in range(self.size)]


def checked_floor(floor: Any) -> tuple[float, float]:
    """``(gain margin dB, phase margin deg)``, both finite and >= 0, or :class:`ParameterError`."""
    try:
        values = tuple(float(x) for x in floor)
    except (TypeError, ValueError):
        values = ()
    if len(values) != 2 or not all(np.isfinite(x) and x >= 0 for x in values):
        raise ParameterError("margin_floor", floor, "[gain margin dB >= 0, phase margin deg >= 0]")
    return values


def meets(m: Margins, floor: tuple[float, float]) -> bool:
    return abs(m.gain_db) > floor[0] and abs(m.phase_deg) > floor[1]


def summary(margins: Sequence[Margins]) -> dict[str, float]:
    """The first (nominal) model's margins and the worst over all (magnitudes of the gain margins)."""
    return {"gain_margin_db": abs(margins[0].gain_db), "phase_margin_deg": abs(margins[0].phase_deg),
            "worst_gain_margin_db": min(abs(m.gain_db) for m in margins),
            "worst_phase_margin_deg": min(abs(m.phase_deg) for m in margins)}


def loop_margins(design, model, freq_hz: np.ndarray | None = None, q_response: np.ndarray | None = None) -> Margins:
    """MGM/MPM of the drive's loop with the repetitive controller on one model (:class:`LoopFamily`)."""
    return LoopFamily(design, [model], freq_hz).margins(q_response)[0]


class _Corner:
    """The model with ``R`` and ``S`` moved to one corner of their measured uncertainty."""

    def __init__(self, model, sign_mag: float, sign_phase: float):
        self.model, self.sm, self.sp = model, sign_mag, sign_phase

    def _perturb(self, values: np.ndarray, freq_hz: np.ndarray, measured) -> np.ndarray:
        f = np.atleast_1d(freq_hz)
        beta = np.interp(f, measured.freq_hz, np.maximum(measured.beta_hi, measured.beta_lo))
        phi = np.interp(f, measured.freq_hz, measured.phi)
        return values * (1 + self.sm * beta) * np.exp(1j * self.sp * phi)

    def process_sensitivity(self, freq_hz: Any) -> np.ndarray:
        return self._perturb(self.model.process_sensitivity(freq_hz), freq_hz, self.model.r_measured)

    def sensitivity(self, freq_hz: Any) -> np.ndarray:
        return self._perturb(self.model.sensitivity(freq_hz), freq_hz, self.model.s_measured)

    def plant_response(self, freq_hz: Any) -> np.ndarray:
        return self.process_sensitivity(freq_hz) / self.sensitivity(freq_hz)

    def controller_response(self, freq_hz: Any) -> np.ndarray:
        return (1 - self.sensitivity(freq_hz)) / self.process_sensitivity(freq_hz)


def uncertainty_corners(model) -> list[Any]:
    """A commissioned model (``DriveModelFile``) and its four corners: ``R``, ``S`` at ±gain, ±phase error."""
    return [model, *(_Corner(model, a, b) for a in (-1, 1) for b in (-1, 1))]


class MarginGuard:
    """Admits an adapted ``Q`` only where the worst margins over a :class:`LoopFamily` meet ``floor`` (ours).

    ``Q = 0`` (the repetitive design alone) must meet it: otherwise :class:`ParameterError`, with the
    design's margins and the drive's own (without the plug-in) in the message. An admission moves from
    the applied ``theta`` towards a candidate: the whole way if the floor holds there, else the largest
    step ``2^-BISECTIONS`` apart that holds (none: ``theta`` stays). It runs one unit per :meth:`step`
    (``Q`` or one model's margins on :data:`SLICE` points; :meth:`start` begins one), so a caller can
    spread its cost over its samples;
    :meth:`admit` runs one to the end. ``design_margins``: those of ``Q = 0``; ``margins``: the
    applied ``Q``'s (:func:`summary`); ``limited``: admissions cut short.
    """

    def __init__(self, family: LoopFamily, floor: tuple[float, float] = MARGIN_FLOOR):
        floor = checked_floor(floor)
        self.family, self.floor = family, floor
        at_zero = family.margins()
        self.margins = self.design_margins = summary(at_zero)
        if not all(meets(m, floor) for m in at_zero):
            own = summary(family.margins(plug_in=False))
            why = ("" if family.own_loop_meets(floor) else " The drive's own loop is below the floor already: "
                   "no plug-in can meet it (margin_floor sets another)")
            raise ParameterError("margins", {**{k: round(v, 2) for k, v in self.margins.items()},
                                             **{f"drive_own_{k}": round(v, 2) for k, v in own.items()}},
                                 f"gain margin > {floor[0]} dB and phase margin > {floor[1]} deg on the fitted "
                                 f"model and its uncertainty (the design is refused).{why}")
        self.limited = 0
        self._theta: np.ndarray | None = None  # the applied theta and its Q on the grid
        self._q_applied: np.ndarray | None = None
        self._pending: Generator[None, None, np.ndarray] | None = None

    @property
    def busy(self) -> bool:
        return self._pending is not None

    def start(self, theta: np.ndarray, candidate: np.ndarray) -> None:
        """Begin moving from the applied ``theta`` towards ``candidate`` (a pending admission is dropped)."""
        self._pending = self._admission(np.asarray(theta, dtype=float), np.asarray(candidate, dtype=float))

    def step(self) -> np.ndarray | None:
        """One unit of the pending admission (``Q`` on a slice of the grid, or one model's margins).

        Returns the ``theta`` to apply once the admission ends, else None.
        """
        if self._pending is None:
            return None
        try:
            next(self._pending)
        except StopIteration as done:
            self._pending = None
            return done.value
        return None

    def admit(self, theta: np.ndarray, candidate: np.ndarray) -> np.ndarray:
        """The whole admission at once: the ``theta`` to apply."""
        self.start(theta, candidate)
        while (out := self.step()) is None:
            pass
        return out

    def _q(self, theta: np.ndarray):
        out = np.empty(self.family.freq_hz.size, dtype=complex)
        for first in range(0, out.size, SLICE):
            out[first:first + SLICE] = self.family.q_response(theta, slice(first, first + SLICE))
            yield
        return out

    def _blend(self, q_from: np.ndarray, q_to: np.ndarray, step: float):
        out = np.empty_like(q_from)
        for first in range(0, out.size, SLICE):
            core.blend(q_from, q_to, step, first, min(first + SLICE, out.size), out)
            yield
        return out

    def _admission(self, theta: np.ndarray, candidate: np.ndarray):
        if self._theta is not None and np.array_equal(self._theta, theta):
            q_from = self._q_applied
        else:
            q_from = yield from self._q(theta)
        q_to = yield from self._q(candidate)
        lo, hi, step, margins = 0.0, 1.0, 1.0, self.margins
        for _ in range(BISECTIONS + 1):
            got = []
            for i in range(self.family.size):
                got.append((yield from self.family.margin_units(i, q_from, q_to, step)))
                if not meets(got[-1], self.floor):
                    break
            if len(got) == self.family.size and meets(got[-1], self.floor):
                lo, margins = step, summary(got)
            else:
                hi = step
            if lo == hi:
                break
            step = (lo + hi) / 2
        q_applied = q_from if lo == 0 else q_to if lo == 1 else (yield from self._blend(q_from, q_to, lo))
        # all at once, after the last unit: an admission dropped by start() leaves the applied Q's bookkeeping
        self._q_applied, self.margins, self.limited = q_applied, margins, self.limited + (lo < 1)
        self._theta = candidate.copy() if lo == 1 else theta + lo * (candidate - theta)
        return self._theta

"""Commissioning: measure a drive over the link and build its model file, within a PES budget.

With the compensator's injection at zero it records a baseline (RRO per sector, the NRRO floor from
the revolution-to-revolution spread, non-synchronous lines), then measures ``R`` (DAC channel) and
``S`` (REF channel) with the ``+x / -x`` multisines of :mod:`.identification`, at the rotation harmonics
(validation data) and on a grid four times finer (fit data), and fits a pole-zero model of each path
(:func:`hil.model.rational.fit_path`). Every excitation is sized to the PES budget from what the drive
answered to a smaller one; amplitude is traded for averaging time (``docs/commissioning.md``). The plan
is a pure object: the runtime runs :attr:`Commissioning.step` (one compensator on one channel) until it
is ``done`` and calls :meth:`Commissioning.advance`, re-engaging when the channel changes. Once every
measurement is in, the plan is :attr:`~Commissioning.fitting` and :meth:`Commissioning.fit` builds the
model: seconds of CPU on a drive of many sectors, so a runtime calls it off its loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, HilError, ParameterError
from hil.model.drive_model import DriveModelFile, PeriodicLine
from hil.model.rational import fit_path
from hil.model.response import FrequencyResponse, all_harmonics

from .base import Compensator, Injection
from .identification import (
    NO_ESTIMATE,
    IdentificationError,
    LostPesError,
    SensitivityMeasurement,
    excited,
    next_boundary,
    pooled,
)
from .spectrum import baseline_statistics, detect_lines, rro_changed

#: the fit grid is this many times finer than the rotation harmonics
GRID = 4
#: target relative standard error of each measured line (1 dB is 12 %, 10 deg is 0.17 rad)
LINE_ERROR = 0.025
#: the fit grid's lines may be noisier: the fit smooths them
GRID_LINE_ERROR = 0.05
#: largest validation error (RMS relative) of a fitted path we trust
MAX_FIT_ERROR = 0.15
#: largest median relative uncertainty of a measured response we trust
MAX_UNCERTAINTY = 0.3
#: amplitude growth per probe while the response is too small to size the excitation
PROBE_GROWTH = 8.0
#: share of the |PES| budget the baseline may take (the rest is the excitations' room)
BASELINE_ROOM = 0.75
#: an excitation is sized to take the PES 3-sigma this fraction of the way to the budget's (design target),
#: never beyond LIMIT_FRACTION (room for the NRRO's spread from one budget window to the next)
TARGET_FRACTION = 0.3
LIMIT_FRACTION = 0.6
#: the sized stages (shaped on an estimate, their PES checked before they are sent) go this far: the
#: probes' 30 % leaves room for their cruder prediction (45 % for probes too stalled perez2008's at the
#: wire's resolution)
SIZED_FRACTION = 0.45
#: the budget's PES 3-sigma is taken over at least this many samples (whole revolutions): its relative
#: standard error is then about 1 / sqrt(2 x 1024) = 2 % for white noise
WINDOW_SAMPLES = 1024
PROBES = 8
#: shares of a channel's time taken by its sized stages: the first shaped pass, its refinement, the lines
#: the refinement left above LINE_ERROR measured again alone (pooled in), the grid; a stage may also take
#: what the channel's earlier stages left of their shares
STAGE_SHARES = {"first": 0.2, "refine": 0.35, "focus": 0.15, "grid": 0.3}
#: a pass of the lines still above LINE_ERROR, once every channel is measured, needs this share of the budget
#: left; the bounds of a measurement are N_SIGMA standard errors
AGAIN_SHARE, N_SIGMA = 0.1, 3.0
#: a line an earlier pass measured to LINE_ERROR still gets this share of a pass's information (a lower
#: bound of the need: its stated uncertainty is itself an estimate from the spread of a few estimates)
NEED_FLOOR = 0.05
#: measurements run again, in all, when their PES was lost (a link fault) before commissioning gives up
REDO = 2
#: baselines recorded again when the RRO changed within one, before commissioning gives up
BASELINE_TRIES = 2


def _key(channel: Channel) -> str:
    """The model file's name for a channel's path: ``s`` (REF, the sensitivity) or ``r`` (DAC)."""
    return "s" if channel is Channel.REF else "r"


class CommissioningError(HilError, RuntimeError):
    """Commissioning cannot produce a model it trusts: says which figure, and by how much."""


@dataclass(frozen=True)
class Budget:
    """What commissioning may do to the PES, and how long it may take (drive time).

    Parameters
    ----------
    pes_3sigma_ratio : PES 3-sigma while measuring (every revolution, over the last ``WINDOW_SAMPLES``),
        at most this x the baseline's, > 1
    pes_abs_max_track : |PES| of any sample below this [track], > 0
    seconds : drive time for the whole commissioning, > 0
    baseline_revolutions : revolutions of the zero-injection baseline, >= 16
    """

    pes_3sigma_ratio: float = 2.0
    pes_abs_max_track: float = 0.5
    seconds: float = 120.0
    baseline_revolutions: int = 128

    def __post_init__(self) -> None:
        for name, ok, allowed in (("pes_3sigma_ratio", self.pes_3sigma_ratio > 1, "> 1"),
                                  ("pes_abs_max_track", self.pes_abs_max_track > 0, "> 0 track"),
                                  ("seconds", self.seconds > 0, "> 0 s of drive time"),
                                  ("baseline_revolutions", self.baseline_revolutions >= 16, ">= 16")):
            if not ok:
                raise ParameterError(name, getattr(self, name), allowed)


class BaselineCapture(Compensator):
    """Zero injection; records ``revolutions`` whole revolutions of PES from the first boundary on."""

    name = "baseline"

    def __init__(self, info: DriveInfo, lookahead: int, revolutions: int, channel: Channel = Channel.DAC):
        super().__init__(info, lookahead)
        self.channel = Channel(channel)
        self.pes = np.full((int(revolutions), info.sectors), np.nan)
        self.start: int | None = None
        self._last = -1

    @property
    def done(self) -> bool:
        return self.start is not None and self._last >= self.start + self.pes.size - 1

    @property
    def end(self) -> int | None:
        return None if self.start is None else self.start + self.pes.size

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        if self.start is None:
            self.start = next_boundary(first_sample, self.info.sectors)
        j = first_sample + np.arange(len(pes))
        keep = (j >= self.start) & (j < self.start + self.pes.size)
        self.pes.reshape(-1)[j[keep] - self.start] = np.asarray(pes, dtype=float)[keep]
        self._last = max(self._last, int(j[-1])) if len(pes) else self._last
        return Injection(self.channel, first_sample + self.lookahead, np.zeros(len(pes)))

    def snapshot(self) -> dict[str, Any]:
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        """The capture again, from the next boundary it sees (after a link fault, or PES that never came)."""
        self.pes[:] = np.nan
        self.start, self._last = None, -1


def excitation_response(response: FrequencyResponse, excitation: np.ndarray) -> np.ndarray:
    """The PES an excitation (one period, rows: excitations) causes through ``-H``, from a response estimate.

    ``response`` may be on a coarser grid than the excitation's period: ``|H|`` and the phase are
    interpolated over frequency.
    """
    x = np.atleast_2d(excitation)
    period = x.shape[1]
    k = np.arange(period // 2 + 1)
    f = k * response.fs_hz / period
    mag = np.interp(f, response.freq_hz, np.abs(response.values))
    phase = np.interp(f, response.freq_hz, np.unwrap(np.angle(response.values)))
    h = mag * np.exp(1j * phase)
    h[0] = 0.0
    return -np.fft.irfft(np.fft.rfft(x, axis=1) * h, n=period, axis=1)


def line_need(prior: FrequencyResponse, harmonics: np.ndarray, line_error: float,
              n_sigma: float = 3.0) -> np.ndarray:
    """Information a pass pooled with ``prior`` must add at each of ``harmonics``, in units of ``1 / line_error^2``.

    Pooled by inverse variance (:func:`~.identification.pooled`), a line of standard error ``s`` (its
    ``n_sigma`` bound over ``n_sigma``) reaches ``line_error`` once the pass adds ``1 / line_error^2 -
    1 / s^2``: ``1`` for a line without an estimate, :data:`NEED_FLOOR` at least. The pass's power and
    averaging follow it (ours: the plan's passes had shared their power equally over lines the first had
    measured well and lines it had left far above the line error).
    """
    at = prior.positions(harmonics)
    if at is None:
        raise ParameterError("harmonics", harmonics, f"a subset of the prior's {prior.harmonics.tolist()}")
    s = np.where(prior.estimated[at], prior.relative_uncertainty[at] / n_sigma, np.inf)
    return np.clip(1 - (line_error / np.maximum(s, 1e-300)) ** 2, NEED_FLOOR, 1.0)


class Commissioning:
    """The commissioning plan for one drive (see the module doc).

    Parameters
    ----------
    info, lookahead : the drive, and the look-ahead the steps run at
    budget : :class:`Budget`
    amplitude : largest excitation peak allowed on each channel, as a fraction of its full scale (0, 1]
    """

    def __init__(self, info: DriveInfo, lookahead: int, budget: Budget | None = None, amplitude: float = 0.5):
        if not 0 < amplitude <= 1:
            raise ParameterError("amplitude", amplitude, "(0, 1] of the channel's full scale")
        self.info, self.lookahead = info, int(lookahead)
        self.budget = budget or Budget()
        self.amplitude = float(amplitude)
        self.stage = "baseline"
        self.step: Compensator = BaselineCapture(info, self.lookahead, self.budget.baseline_revolutions)
        self.samples = 0  # drive samples seen while commissioning
        self.pes_3sigma_max = 0.0  # worst budget window while exciting [track]
        self.pes_abs_max = 0.0
        self.error: str | None = None
        self.baseline = None
        self.responses: dict[str, FrequencyResponse] = {}
        self._probe: dict[Channel, tuple[float, int]] = {}  # channel -> (amplitude, probes so far)
        self._order = [Channel.DAC, Channel.REF]
        self._result: DriveModelFile | None = None
        self._baseline_tries = 0
        self._redone = 0  # measurements run again after their PES was lost
        self._allotment: dict[Channel, float] = {}  # channel -> drive samples for its sized stages
        self._spent: dict[Channel, int] = {}  # channel -> drive samples its ended sized stages were scheduled for
        self._again: set[Channel] = set()  # channels measured once more with the time left
        self._phase = ""  # the sized stage running: first, refine, focus, grid, or again (the last pass)
        self._first: FrequencyResponse | None = None  # the first shaped pass, pooled into the refinement
        self._refined: FrequencyResponse | None = None  # the refinement, while its weak lines are measured again
        #: revolutions in the budget's 3-sigma window
        self.window = -(-WINDOW_SAMPLES // info.sectors)
        self._recent: list[np.ndarray] = []
        self._watched: tuple[Compensator | None, int | None] = (None, None)  # the step, and where it started

    # ---- what the runtime calls ------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self._result is not None or self.error is not None

    @property
    def fitting(self) -> bool:
        """Every measurement is in: :meth:`fit` builds the model (the drive waits at zero injection)."""
        return self.stage == "fit" and not self.finished

    def fit(self) -> None:
        """Fit the paths and build the model file (:meth:`result`), or say why it is not trusted."""
        if not self.fitting:
            raise CommissioningError(f"nothing to fit (at {self.stage})")
        try:
            self._result = self._build()
        except (CommissioningError, IdentificationError, ParameterError) as exc:
            self.error = f"fit: {exc}"

    def revolution(self, pes: np.ndarray) -> str | None:
        """Account for one whole revolution of PES; returns why the budget is broken (then abort), else None.

        The 3-sigma is that of the last :attr:`window` revolutions (at least ``WINDOW_SAMPLES``
        samples): on a drive of few sectors one revolution's 3-sigma scatters by tens of percent
        about the baseline's even with nothing injected (perez2008, 78 sectors: 0.56-1.47 x).
        ``|PES|`` is checked on every sample.
        """
        if self.stage == "fit":  # measured: the model is fitted while the drive waits at zero injection
            return None
        self.samples += pes.size
        restarted = self._restarted()
        if restarted:
            return restarted
        if self.baseline is None:
            return None
        self._recent.append(np.asarray(pes, dtype=float))
        del self._recent[:-self.window]
        s3, peak = 3 * float(np.std(np.concatenate(self._recent))), float(np.max(np.abs(pes)))
        self.pes_3sigma_max, self.pes_abs_max = max(self.pes_3sigma_max, s3), max(self.pes_abs_max, peak)
        limit = self.budget.pes_3sigma_ratio * self.baseline.pes_3sigma
        if s3 > limit:
            return (f"PES 3-sigma {100 * s3:.2f} % > budget {100 * limit:.2f} % "
                    f"({self.budget.pes_3sigma_ratio:g} x baseline)")
        if peak >= self.budget.pes_abs_max_track:
            return f"|PES| {peak:.3f} track >= budget {self.budget.pes_abs_max_track:g} track"
        if self.samples > self.budget.seconds * self.info.fs_hz:
            return f"drive time {self.samples / self.info.fs_hz:.1f} s > budget {self.budget.seconds:g} s"
        return None

    def _restarted(self) -> str | None:
        """Why the running step cannot run again, when the runtime restarted it (a link fault recovered: a
        measurement in progress starts again from its next boundary); counted with the redone measurements."""
        start = getattr(self.step, "start", None)
        step, was = self._watched
        if step is not self.step or start is not None:
            self._watched = (self.step, start)
        if step is not self.step or None in (was, start) or start == was:
            return None
        self._redone += 1
        # the schedule again, and the wait for its first boundary, within 90 % of the time left (as a sized
        # stage is planned: the transitions take drive time too)
        need = self.step.end - start + getattr(self.step, "period", self.info.sectors) + self.lookahead
        left = self.budget.seconds * self.info.fs_hz - self.samples
        if self._redone > REDO:
            return f"{self.stage}: restarted by link faults, {self._redone - 1} measurements run again before"
        if need > 0.9 * left:
            return (f"{self.stage}: restarted by a link fault at {self.samples / self.info.fs_hz:.1f} s of drive time; "
                    f"it needs {need / self.info.fs_hz:.1f} s, {left / self.info.fs_hz:.1f} s are left")
        return None

    def abort(self, why: str) -> None:
        self.error = why

    def advance(self) -> bool:
        """Take a finished step and plan the next; True when :attr:`step` changed."""
        if self.finished or self.fitting or not getattr(self.step, "done", False):
            return False
        try:
            self._advance()
        except LostPesError as exc:
            self._redone += 1
            need = self.step.end - self.step.start  # the schedule's length, the fade to zero included
            if self._redone > REDO:
                self.error = f"{self.stage}: {exc} ({REDO} times)"
            elif self.samples + need > self.budget.seconds * self.info.fs_hz:
                self.error = f"{self.stage}: {exc}; no drive time left to run it again"
            else:
                self.step.restore({})  # the same measurement again, from the next boundary it sees
                self._watched = (self.step, None)  # counted here, not again as a restart by the runtime
        except (CommissioningError, IdentificationError, ParameterError) as exc:
            self.error = f"{self.stage}: {exc}"
        return True

    def result(self) -> DriveModelFile:
        if self.error is not None:
            raise CommissioningError(self.error)
        if self._result is None:
            raise CommissioningError(f"not finished (at {self.stage})")
        return self._result

    def progress(self) -> dict[str, Any]:
        return {"stage": self.stage, "seconds": round(self.samples / self.info.fs_hz, 2),
                "pes_3sigma_max_pct": round(100 * self.pes_3sigma_max, 4), "pes_abs_max_track": self.pes_abs_max,
                "error": self.error or ""}

    # ---- the plan ----------------------------------------------------------------------------
    def _advance(self) -> None:
        step = self.step
        if isinstance(step, BaselineCapture):
            lost = int(np.count_nonzero(np.isnan(step.pes)))
            if lost:
                raise LostPesError(f"{lost} PES samples of the baseline's {step.pes.size} never arrived")
            changed = rro_changed(step.pes)
            if changed is not None:
                self._baseline_tries += 1
                if self._baseline_tries > BASELINE_TRIES:
                    raise CommissioningError(f"the RRO changed within each of {self._baseline_tries} baselines "
                                             f"(the halves differ {changed:.1f} x their noise): no steady baseline")
                self._start("baseline", BaselineCapture(self.info, self.lookahead, self.budget.baseline_revolutions))
                return
            self.baseline = baseline_statistics(step.pes)
            self._baseline_pes = step.pes.copy()  # the step's array is refilled if it is run again
            peak = float(np.max(np.abs(step.pes)))
            if peak >= BASELINE_ROOM * self.budget.pes_abs_max_track:
                raise CommissioningError(f"the baseline alone (zero injection) reaches |PES| {peak:.3f} track: no room "
                                         f"to excite under the budget's {self.budget.pes_abs_max_track:g} track (a "
                                         f"baseline may take {BASELINE_ROOM:.0%} of it)")
            self._next_probe(self._order[0])
            return
        channel = step.channel
        key = _key(channel)
        if self.stage.startswith("probe"):
            try:
                measured = step.result()
            except LostPesError:
                raise
            except IdentificationError:
                measured = None
            if measured is None or self._too_small(step, measured):
                self._next_probe(channel, step, measured)
                return
            self._start_sized(channel, measured, "first")
            return
        if self._phase == "first":
            self._first = step.result()  # shaped by the probe, whose high lines may have been lost in the noise
            self._start_sized(channel, self._first, "refine", prior=self._first)
            return
        if self._phase == "refine":
            refined = pooled(self._first, step.result())  # the first pass's estimates count too
            weak = refined.relative_uncertainty > step.n_sigma * LINE_ERROR
            if weak.any():  # the lines the shaping left short (a line within the noise was shaped on its bound)
                self._refined = refined
                self._start_sized(channel, refined, "focus", refined.harmonics[weak], prior=refined)
            else:
                self._start_sized(channel, refined, "grid")
            return
        if self._phase == "focus":
            try:
                measured = pooled(self._refined, step.result())
            except LostPesError:
                raise
            except IdentificationError:  # the focused lines answered nothing usable: the refined ones stand
                measured = self._refined
            self._start_sized(channel, measured, "grid")
            return
        if self._phase == "again":
            try:
                self.responses[f"{key}_measured"] = pooled(self.responses[f"{key}_measured"], step.result())
            except LostPesError:
                raise
            except IdentificationError:  # nothing usable: the measurement stands as it was
                pass
            self._again_or_fit()
            return
        self.responses[f"{key}_grid"] = step.result()
        rest = [c for c in self._order if f"{_key(c)}_grid" not in self.responses]
        if rest:
            self._next_probe(rest[0])
        else:
            self._again_or_fit()

    def _again_or_fit(self) -> None:
        """Every channel measured: the time left measures once more the harmonics each one left above
        ``LINE_ERROR`` (a channel done early leaves time the other's lines may need: a random 59 kHz drive's R
        ended within 1.6 dB where 1 dB was the target, with 40 % of the budget unused), then the fit."""
        left = self.budget.seconds * self.info.fs_hz - self.samples
        if left >= AGAIN_SHARE * self.budget.seconds * self.info.fs_hz:
            for channel in self._order:
                measured = self.responses[f"{_key(channel)}_measured"]
                weak = measured.relative_uncertainty > N_SIGMA * LINE_ERROR
                if weak.any() and channel not in self._again:
                    self._again.add(channel)
                    try:
                        step = self._sized(channel, measured, measured.harmonics[weak], self.info.sectors,
                                           LINE_ERROR, "again", prior=measured)
                    except (CommissioningError, ParameterError):  # no pass fits: the measurement stands
                        continue
                    self._phase = "again"
                    self._start(f"again_{_key(channel)}_harmonics", step)
                    return
        self.stage = "fit"

    def _start_sized(self, channel: Channel, estimate: FrequencyResponse, phase: str,
                     harmonics: np.ndarray | None = None, prior: FrequencyResponse | None = None) -> None:
        """Start ``phase`` of ``channel``'s sized stages (first, refine, focus, grid), shaped on ``estimate``;
        ``prior``: the estimate the pass will be pooled with (its lines' power follows what they still need)."""
        key, n = _key(channel), self.info.sectors
        if self._phase in ("first", "refine", "focus"):  # this channel's sized stage just ended: its time counts
            self._spent[channel] = self._spent.get(channel, 0) + self.step.end - self.step.start
        self._phase = phase
        if phase == "grid":
            self.responses[f"{key}_measured"] = estimate
            grid = np.arange(1, GRID * n // 2 + 1)
            self._start(f"{key}_grid", self._sized(channel, estimate, grid[grid % GRID != 0], GRID * n,
                                                   GRID_LINE_ERROR, phase))
            return
        stage = f"{key}_harmonics" if phase == "first" else f"{phase}_{key}_harmonics"
        harmonics = all_harmonics(n) if harmonics is None else harmonics
        self._start(stage, self._sized(channel, estimate, harmonics, n, LINE_ERROR, phase, prior))

    def _start(self, stage: str, step: Compensator) -> None:
        self.stage, self.step = stage, step

    def _next_probe(self, channel: Channel, last: SensitivityMeasurement | None = None,
                    measured: FrequencyResponse | None = None) -> None:
        """An equal-line multisine, first of one LSB peak, then larger until the response can be sized.

        Each probe grows from the last one's answer: by the ratio of the target to the PES it caused
        (:meth:`~.identification.SensitivityMeasurement.answer_sigma`, an upper estimate, so never
        faster than the drive's answer allows), and by no more than the response estimate predicts.
        """
        lsb, full = self.info.lsb(channel), self.amplitude * self.info.full_scale(channel)
        amp, tries = self._probe.get(channel, (lsb, 0))
        if tries >= PROBES or amp >= full:
            raise CommissioningError(f"the PES did not respond to the {channel.name} excitation up to "
                                     f"{amp:.3g} ({amp / self.info.full_scale(channel):.0%} of full scale)")
        if last is not None:
            answer = last.answer_sigma()
            # no difference at all between +x and -x (a noise-free deaf channel): the full growth
            growth = PROBE_GROWTH if answer == 0 else self._target_sigma() / answer
            if measured is not None:
                growth = min(growth, self._growth(channel, measured, amp))
            amp = min(full, amp * (float(np.clip(growth, 1.0, PROBE_GROWTH)) if np.isfinite(growth) else 1.0))
        self._probe[channel] = (amp, tries + 1)
        self._start(f"probe_{channel.name.lower()}", SensitivityMeasurement(
            self.info, self.lookahead, channel, amplitude=amp, revolutions=2 ** min(tries + 1, 5), excitations=2,
            settle=1, seed=tries))  # a weak answer is averaged longer each time, as well as excited harder

    def _target_sigma(self, fraction: float = TARGET_FRACTION) -> float:
        """Sigma of an excitation's PES that takes the PES 3-sigma ``fraction`` of the way to the budget's."""
        ratio = 1 + fraction * (self.budget.pes_3sigma_ratio - 1)
        return float(np.sqrt(ratio ** 2 - 1) * self.baseline.pes_3sigma / 3)

    def _growth(self, channel: Channel, measured: FrequencyResponse, amp: float) -> float:
        sigma = float(np.std(excitation_response(measured, self.step.excitation)))
        return float(np.clip(self._target_sigma() / max(sigma, 1e-300), 1.0, PROBE_GROWTH))

    def _too_small(self, step: SensitivityMeasurement, measured: FrequencyResponse) -> bool:
        """The probe's PES answer is too weak to size the excitation from (or too uncertain)."""
        sigma = float(np.std(excitation_response(measured, step.excitation)))
        lines = np.abs(measured.values) * np.abs(np.fft.rfft(step.excitation, axis=1)[:, measured.harmonics]).min(0)
        strong = lines >= np.quantile(lines, 0.75)  # the lines that carry the answer must stand above the noise
        return sigma < 0.1 * self._target_sigma() or float(np.median(measured.relative_uncertainty[strong])) > 0.5

    def _allotted(self, channel: Channel, stage: str) -> float:
        """Drive samples the ``stage`` of ``channel`` may take: its share of the channel's equal part of
        what was left of the budget's time when the channel's first sized stage began, and what the
        channel's earlier sized stages left of theirs; the last pass (``again``) takes what is left."""
        if channel not in self._allotment:
            left = self.budget.seconds * self.info.fs_hz - self.samples
            waiting = sum(1 for c in self._order if f"{_key(c)}_grid" not in self.responses)
            self._allotment[channel] = 0.9 * left / max(waiting, 1)
        if stage == "again":  # what is left, as the caller bounds it
            return np.inf
        stages = list(STAGE_SHARES)
        upto = sum(STAGE_SHARES[s] for s in stages[:stages.index(stage) + 1])
        return max(0.0, self._allotment[channel] * upto - self._spent.get(channel, 0))

    def _sized(self, channel: Channel, estimate: FrequencyResponse, harmonics: np.ndarray, period: int,
               line_error: float, stage: str, prior: FrequencyResponse | None = None) -> SensitivityMeasurement:
        """A shaped multisine at the amplitude the budget allows, averaged long enough for ``line_error``
        (pooled with ``prior``, when given, at its lines: see :func:`line_need`)."""
        f = harmonics * self.info.fs_hz / period
        # lines without two estimates carry no information: their neighbours' is interpolated instead
        known = estimate.beta_hi < NO_ESTIMATE
        nominal = FrequencyResponse(estimate.harmonics[known], estimate.values[known], estimate.sectors,
                                    estimate.fs_hz, estimate.channel)
        unc_known = estimate.relative_uncertainty[known]
        mag = np.interp(f, nominal.freq_hz, np.abs(nominal.values))
        unc = np.interp(f, nominal.freq_hz, unc_known)
        # the budget is checked on the upper bound of |H| (where the estimate is unsure, the drive may
        # answer more than it says); the averaging needed is counted on its lower bound
        upper = FrequencyResponse(nominal.harmonics, nominal.values * (1 + unc_known), nominal.sectors,
                                  nominal.fs_hz, nominal.channel)
        estimate = upper
        # equal signal-to-noise at every line: PES lines shaped like the baseline's noise, which for a given
        # PES power makes the worst line's error smallest (a line near the sensitivity peak carries several
        # times the noise of one far above it); on the estimate where it is known (relative uncertainty
        # below 1), on its upper bound where the line was within the noise
        noise = self._line_noise(f, period)  # std of one period's DFT line of the PES noise, per line
        shaped_on = np.where(unc < 1, mag, mag * (1 + unc))
        # after a first pass, each line's power follows the information it still needs: a line measured
        # well gets little, one left far above the line error most
        need = np.ones(harmonics.size) if prior is None else line_need(prior, harmonics, line_error)
        lines = np.sqrt(need) * noise / np.maximum(shaped_on, 1e-12 * shaped_on.max())
        full = self.amplitude * self.info.full_scale(channel)
        probe = SensitivityMeasurement(self.info, self.lookahead, channel, harmonics, amplitude=full,
                                       revolutions=2, settle=1, lines=lines, period=period)
        pes = excitation_response(estimate, probe.excitation)
        sigma, peak = float(np.std(pes)), float(np.max(np.abs(pes)))
        room = BASELINE_ROOM * self.budget.pes_abs_max_track - float(np.max(np.abs(self._baseline_pes)))  # > 0
        target = self._target_sigma(SIZED_FRACTION)
        excitations, settle = 4, 1

        def measurement(scale: float, revolutions: int = 2) -> SensitivityMeasurement:
            return SensitivityMeasurement(self.info, self.lookahead, channel, harmonics, amplitude=scale * full,
                                          revolutions=revolutions, settle=settle, lines=lines, period=period,
                                          excitations=excitations, seed=7)

        # the wire's rounding and the phases change the excitation's PES: the one that will be sent is
        # checked, and scaled to the limits both ways (the first guess, from Schroeder phases, left untuned-c's
        # DAC excitations at 55 % of their room)
        scale = min(1.0, target / sigma, room / peak)
        # the excitation's PES adds to the RRO, whose period it shares: over a window the +x blocks take
        # their cross term with one sign and the -x blocks with the other, so the worse sign is checked
        # (ours: perez2008's few sectors left a cross term that took its windows 21 % past the target)
        rro = np.tile(self.baseline.rro - self.baseline.rro.mean(), period // self.info.sectors)
        chosen, sent, best = 0.0, None, (np.inf, 0.0, None)
        for _ in range(8):
            step = measurement(scale)
            kept = excited(np.fft.rfft(step.excitation, axis=1)[:, harmonics], step.excitation).all(axis=0)
            if kept.mean() < 0.5:  # the rounding took most lines away: smaller is no measurement
                break
            pes = excitation_response(estimate, step.excitation)
            cross = np.abs((pes - pes.mean(axis=1, keepdims=True)) @ rro) / period
            sigma = float(np.sqrt(np.var(pes, axis=1) + 2 * cross).max())
            over = max(sigma / target, float(np.max(np.abs(pes))) / room)
            if over > 1.0:
                best = min(best, (over, scale, step.excitation), key=lambda b: b[0])
                scale /= 1.1 * over
                continue
            if scale > chosen:
                chosen, sent = scale, step.excitation
            if over >= 0.9 or scale >= 1.0:
                break
            scale = min(1.0, scale / (1.02 * over))
        if not chosen:
            # a drive whose one LSB already moves the PES a lot: the rounding, not the amplitude, sets the
            # excitation's PES; the smallest one is taken while it stays within the budget's limit
            over, chosen, sent = best
            if not (chosen and over * target <= self._target_sigma(LIMIT_FRACTION)):
                raise CommissioningError(f"no {channel.name} excitation fits the budget (the smallest one the "
                                         f"wire's resolution allows is predicted {over:.2f} x the design target)")
        # amplitude traded for time: periods needed for line_error at every line, from the baseline's noise;
        # the averaging is counted on the lower bound of each line (where the estimate is unsure, the drive
        # may answer less than it says), at least a quarter of the estimate, and on the weakest excitation
        signal = np.abs(np.fft.rfft(excitation_response(nominal, sent), axis=1))[:, harmonics]
        signal = signal.min(axis=0) * np.maximum(1 - unc, 0.25)
        pairs = int(np.ceil(np.max(need * (noise / (np.sqrt(2) * signal * line_error)) ** 2)))
        revolutions = max(2, -(-pairs // excitations))
        # the schedule takes (2 excitations (settle + revolutions) + 1) periods
        # within the stage's share, and within 90 % of what is really left (the transitions between steps
        # take drive time too: untuned-b ran out of its 120 s in its last stage)
        left = 0.9 * (self.budget.seconds * self.info.fs_hz - self.samples)
        fit = (min(self._allotted(channel, stage), left) / period - 1 - 2 * excitations * settle) // (2 * excitations)
        return measurement(chosen, int(min(revolutions, max(2, fit))))

    def _line_noise(self, freq_hz: np.ndarray, period: int) -> np.ndarray:
        """Std of the PES noise's DFT line over one excitation period, interpolated from the baseline."""
        revs = self._baseline_pes - self._baseline_pes.mean(axis=0)
        n = self.info.sectors
        spec = np.fft.rfft(revs, axis=1)
        power = np.mean(np.abs(spec) ** 2, axis=0) * revs.shape[0] / (revs.shape[0] - 1)  # per bin, one revolution
        f = np.arange(power.size) * self.info.fs_hz / n
        return np.sqrt(np.interp(freq_hz, f[1:], power[1:]) * period / n)  # a longer period gathers more samples

    def _build(self) -> DriveModelFile:
        r = self.responses
        fs = self.info.fs_hz
        r_model = fit_path(r["r_grid"], r["r_measured"], delay=1)
        s_model = fit_path(r["s_grid"], r["s_measured"], delay=0)
        for name, model, meas in (("R", r_model, r["r_measured"]), ("S", s_model, r["s_measured"])):
            if not model.validation_error <= MAX_FIT_ERROR:
                raise CommissioningError(f"fitted {name} misses its validation data by {model.validation_error:.1%} "
                                         f"RMS (trusted up to {MAX_FIT_ERROR:.0%})")
            u = float(np.median(meas.relative_uncertainty))
            if not u <= MAX_UNCERTAINTY:
                raise CommissioningError(f"measured {name} too uncertain: median relative uncertainty {u:.1%} "
                                         f"(trusted up to {MAX_UNCERTAINTY:.0%})")
        b = self.baseline
        lines = tuple(PeriodicLine(float(ln.freq_hz), float(ln.period_samples), float(ln.amplitude_track),
                                   ln.harmonic_of)
                      for ln in detect_lines(self._baseline_pes.ravel(), self.info.sectors, fs))
        return DriveModelFile(
            info=self.info, rro=b.rro, baseline_pes_3sigma=b.pes_3sigma, floor_3sigma=b.floor_3sigma,
            rro_line_noise=b.harmonic_stderr, s_measured=r["s_measured"], r_measured=r["r_measured"],
            s_grid=r["s_grid"], r_grid=r["r_grid"], s_model=s_model, r_model=r_model, lines=lines,
            commissioning={"seconds": self.samples / fs, "pes_3sigma_max_track": self.pes_3sigma_max,
                           "pes_abs_max_track": self.pes_abs_max,
                           "budget_pes_3sigma_ratio": self.budget.pes_3sigma_ratio,
                           "budget_pes_abs_max_track": self.budget.pes_abs_max_track,
                           "baseline_revolutions": self.budget.baseline_revolutions})

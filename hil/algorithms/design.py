"""Auto-design of each method from a commissioned drive model: one function per method.

Each returns the constructor arguments of its compensator (operator parameters override them in
:func:`hil.algorithms.registry.build`). Used alike by ``hil run`` and by the benches; every figure
comes from the model file (what the drive measured), none from a preset. The choices, method by method
(the ILC's stop rule, MFX-LMS's harmonics, ``V^d`` and step weights, ARC's periods, ``K_o`` and margin
ladder), are in ``docs/ilc.md``, ``docs/mfxlms.md``, ``docs/arc.md`` and ``docs/commissioning.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, ParameterError
from hil.model.drive_model import DriveModelFile

from .margins import uncertainty_corners
from .spectrum import Baseline, line_scale, periods_from_hz, periods_from_lines, rro_harmonics

#: the ILC stops learning once the residual RRO's variance is this fraction of the floor's (2.5 % on the PES
#: 3-sigma); the rule of "twice the average's noise" it replaces stopped at 3 / M of it (M = 8: 17 %), and on a
#: drive whose RRO was within that never learned at all (a random drive: 1.122 x the floor, 0 % better)
RESIDUAL = 0.05
#: an operator's parameter not given (None is a value: the ILC's noise-based target)
NOT_GIVEN = object()
#: V^d at this fraction of the commissioned floor's power (MFX-LMS)
DESIRED = 0.95
#: relative model error above which an MFX-LMS harmonic adapts at a reduced step (0.3 took shahsavari2014's
#: worst plant 49 revolutions to 1.15 x the floor, 1.0 took 11)
TRUSTED_ERROR = 1.0
#: share of the channel's full scale the cancelling lines of MFX-LMS may add up to
INJECTION_SHARE = 0.8
#: the paper's initialisation period before the less trusted harmonics start (Fig. 8) [revolutions]
INITIALISATION = 7
#: the shift of the frequency axis the step weights are made robust to [%]
RESONANCE_SHIFT_PCT = 2.0


def design_ilc(model: DriveModelFile, info: DriveInfo, lookahead: int, revolutions: int = 8,
               target_3sigma: Any = NOT_GIVEN, restart_3sigma: Any = NOT_GIVEN) -> dict[str, Any]:
    """``IlcCompensator`` arguments from the measured ``S`` and the floor (``revolutions`` and the stop rule's
    bounds as the operator gave them, if given).

    The stop rule: an ``M``-revolution average of PES whose residual RRO has variance ``r^2`` and whose
    floor is ``f`` (3-sigma) has 3-sigma ``sqrt(r^2 + f^2 / M)``; learning stops where ``r^2`` is
    ``RESIDUAL f^2`` and starts again at four times that (``docs/ilc.md``). Where the operator sets either
    bound, the other is theirs too (the compensator's default), so the two cannot contradict.
    """
    f, m = model.floor_3sigma, int(revolutions)
    out = {"response": model.s_measured, "revolutions": m}
    if target_3sigma is NOT_GIVEN and restart_3sigma is NOT_GIVEN:
        out.update(target_3sigma=f * np.sqrt(1 / m + RESIDUAL), restart_3sigma=f * np.sqrt(1 / m + 4 * RESIDUAL))
    return out


def path_uncertainty(model: DriveModelFile, harmonics: np.ndarray, channel: Channel = Channel.DAC) -> np.ndarray:
    """Relative error to allow for in the path of ``channel`` (``R`` on DAC, ``S`` on REF) at the harmonics:
    the measurement's, or a 2 % resonance shift's."""
    f = np.asarray(harmonics) * model.info.spin_hz
    path = model.fitted(channel)
    h = path.response(f)
    shift = np.max([np.abs(path.response(f * (1 + s * RESONANCE_SHIFT_PCT / 100)) / h - 1) for s in (-1, 1)], axis=0)
    meas = model.measured(channel)
    u = np.interp(harmonics, meas.harmonics, meas.relative_uncertainty)
    return np.maximum(u, shift)


def baseline_of(model: DriveModelFile) -> Baseline:
    """The commissioning baseline's RRO lines and their noise, as :func:`.spectrum.baseline_statistics` gave."""
    rro3 = 3 * float(np.std(model.rro))
    return Baseline(model.rro, model.floor_3sigma, model.baseline_pes_3sigma, rro3, rro3,
                    np.abs(np.fft.rfft(model.rro) * line_scale(model.info.sectors)), model.rro_line_noise,
                    int(model.commissioning.get("baseline_revolutions", 2)))


def affordable_harmonics(model: DriveModelFile, info: DriveInfo, harmonics: np.ndarray,
                         channel: Channel = Channel.DAC) -> np.ndarray:
    """The harmonics whose cancelling injection on ``channel`` fits the drive's injection limit, cheapest first
    (ours).

    Cancelling the baseline's RRO line ``X_k`` at the PES takes the line ``X_k / H_k`` (``H`` = ``R`` on DAC,
    ``S`` on REF); where ``R`` is small (far above the bandwidth) that can exceed the injection limit, and a
    clipped injection winds the adaptation up (untuned-b, flat RRO to N/2: PES 3-sigma 14 % -> 187 % within
    30 revolutions). The harmonics are taken in order of ``|X_k / H_k|`` while the peak of the injection
    they make together (one revolution, computed) stays within ``INJECTION_SHARE`` of the full scale.
    """
    n = info.sectors
    k = np.asarray(harmonics)
    lines = np.fft.rfft(model.rro)[k] / model.fitted(channel).response(k * info.fs_hz / n)
    order = np.argsort(np.abs(lines))
    limit = INJECTION_SHARE * info.full_scale(channel)
    spectrum = np.zeros(n // 2 + 1, dtype=complex)
    kept = 0
    for i, j in enumerate(order):
        spectrum[k[j]] = lines[j]
        if np.max(np.abs(np.fft.irfft(spectrum, n))) > limit:
            break
        kept = i + 1
    return np.sort(k[order[:kept]])


def design_mfxlms(model: DriveModelFile, info: DriveInfo, lookahead: int) -> dict[str, Any]:
    """``MfxLmsCompensator`` arguments from the baseline's RRO, the measured path and the floor.

    On the DAC channel, the paper's, unless its injection limit cannot carry the cancelling lines of every
    harmonic and the REF channel carries more of them (ours: untuned-b's flat RRO to N/2, where ``R`` is
    small, ended at 3.76 x the floor on DAC with 188 of 247 harmonics).
    """
    harmonics = rro_harmonics(baseline_of(model))
    if harmonics.size == 0:
        raise ParameterError("harmonics", "none above the noise", "an RRO line above the baseline's noise: "
                             "nothing to cancel (commission again with more baseline revolutions?)")
    channel, kept = Channel.DAC, affordable_harmonics(model, info, harmonics)
    if kept.size < harmonics.size:
        on_ref = affordable_harmonics(model, info, harmonics, Channel.REF)
        if on_ref.size > kept.size:
            channel, kept = Channel.REF, on_ref
    harmonics = kept
    weights = np.minimum(1.0, TRUSTED_ERROR / np.maximum(path_uncertainty(model, harmonics, channel), 1e-12))
    trusted, later = harmonics[weights >= 1], harmonics[weights < 1]
    groups = [g for g in ({"harmonics": trusted.tolist(), "start_revolution": 0},
                          {"harmonics": later.tolist(), "start_revolution": INITIALISATION}) if g["harmonics"]]
    v_d = (DESIRED * model.floor_3sigma / 3) ** 2
    return {"model": model, "harmonics": harmonics.tolist(), "groups": groups, "step_weights": weights,
            "v_d": v_d, "band": 2.0, "v_h_revolutions": 8, "channel": channel.name}


def design_arc(model: DriveModelFile, info: DriveInfo, lookahead: int,
               periods_hz: Any = None) -> dict[str, Any]:
    """``ArcCompensator`` arguments: periods from the model's lines (or ``periods_hz``), Q by inverse QR-RLS."""
    if periods_hz is None:
        periods = periods_from_lines(model.lines, info.sectors, info.fs_hz)
    else:
        periods = [info.sectors] + [p for p in periods_from_hz(periods_hz, info.fs_hz) if p != info.sectors]
    return {"plant": model, "periods": periods, "adapt": "qrrls", "n_q": 64,
            "margin_models": uncertainty_corners(model)}


def fewer_periods(defaults: dict[str, Any], exc: ParameterError) -> dict[str, Any] | None:
    """ARC's auto design again without its last detected period (the highest-frequency line's), where the
    internal model of all of them cannot be solved (eq. 20 left a residual: untuned-c's 256, 30 and 11
    samples); None: nothing to drop."""
    periods = defaults.get("periods", [])
    if exc.field != "periods" or len(periods) < 2:
        return None
    return {**defaults, "periods": periods[:-1]}


DESIGNS = {"ilc": design_ilc, "mfxlms": design_mfxlms, "arc": design_arc}
#: method -> what to design instead when the auto design is refused, and the operator's parameters that rule it
#: out (given per period, they would not fit fewer periods; design options such as periods_hz rule it out too)
FALLBACKS = {"arc": (fewer_periods, ("periods", "gammas", "q", "learning_gain", "weights"))}

"""Frequency response of the drive's loop at the rotation harmonics, with its uncertainty.

A periodic excitation ``x`` (one revolution, a multisine) is injected and the
PES is averaged per sector. On either channel the PES responds with a minus
sign (see :mod:`hil.algorithms.base`)::

    REF:  pes = S (d - x)   ->  response to x is -S x
    DAC:  pes = S d - R x   ->  response to x is -R x

The drive's own RRO ``S d`` has the same period, so the excitation is applied
with ``+x`` for a block of revolutions and then with ``-x``; half the
difference of the two averages is ``-H x`` with the RRO cancelled. Pairing the
``p``-th revolution of each block gives per-revolution estimates ``H_p``; their
spread gives the magnitude and phase bounds of the set (21) of Graham & de
Callafon (2006). Several multisines with different phases make the quantisation
error of a noise-free loop average out; a second pass whose lines are shaped by
a first estimate (:class:`ShapedMeasurement`) lifts the lines where ``|H|`` is small.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, ParameterError
from hil.model.response import FrequencyResponse, all_harmonics, check_harmonics

from .base import Compensator, Injection
from .dsp import SHAPING_START, noise_shaped_quantise


class IdentificationError(RuntimeError):
    """A measurement that cannot give a usable frequency response (names the harmonics)."""


class LostPesError(IdentificationError):
    """Too much of a measurement's PES never arrived: the same measurement may be run again."""


def multisine(sectors: int, harmonics: Any, amplitude: float, seed: int | tuple[int, ...] | None = None,
              full_scale: float | None = None, lines: Any = None) -> np.ndarray:
    """One revolution (``sectors`` samples) of a multisine with lines at ``harmonics``.

    Parameters
    ----------
    sectors : samples per revolution ``N``
    harmonics : harmonics ``k`` (each ``1 <= k <= N/2``)
    amplitude : peak of the returned signal (> 0, and <= ``full_scale`` when given)
    seed : ``None`` for Schroeder phases (low crest factor; ``-pi k (k - 1) / K`` for equal lines),
        an int (or a tuple of ints) for uniformly random phases from that seed
    full_scale : largest injection the channel accepts (``DriveInfo.full_scale``)
    lines : relative amplitude of each line, ``> 0`` (default all equal); the peak is still ``amplitude``
    """
    h = check_harmonics(harmonics, sectors)
    if not np.isfinite(amplitude) or amplitude <= 0:
        raise ParameterError("amplitude", amplitude, "> 0")
    if full_scale is not None and amplitude > full_scale:
        raise ParameterError("amplitude", amplitude, f"<= the channel's full scale {full_scale}")
    a = np.ones(h.size) if lines is None else np.asarray(lines, dtype=float)
    if a.shape != h.shape or not np.all(np.isfinite(a) & (a > 0)):
        raise ParameterError("lines", lines, f"{h.size} finite numbers > 0 (one per harmonic)")
    if seed is None:
        # Schroeder (1970): phi_i = -2 pi sum_{l < i} (i - l) p_l, p_l the relative power of line l
        power = a**2 / np.sum(a**2)
        i = np.arange(h.size)
        phases = -2 * np.pi * np.clip(i[:, None] - i[None, :], 0, None) @ power
    else:
        phases = np.random.default_rng(seed).uniform(-np.pi, np.pi, h.size)
    # at Nyquist only the cosine survives: phase 0 keeps that line at full amplitude
    phases = np.where(2 * h == sectors, 0.0, phases)
    # sum_k a_k cos(2 pi k t / N + phi_k) by one inverse FFT (irfft weighs a line by 2/N, Nyquist by 1/N): the
    # sum over an N x K table of cosines blocked the service's loop for seconds at a 4N-period grid of 750
    # lines (untuned-b), long enough for the link's no-PES timeout
    spectrum = np.zeros(sectors // 2 + 1, dtype=complex)
    spectrum[h] = a * np.exp(1j * phases) * np.where(2 * h == sectors, sectors, sectors / 2)
    x = np.fft.irfft(spectrum, sectors)
    return amplitude * x / np.max(np.abs(x))


def shaped_lines(response: FrequencyResponse) -> np.ndarray:
    """Relative line amplitudes ``(1 + u_k) / |H_k|`` for a second pass shaped by a first estimate.

    ``|H_k| / (1 + u_k)``, with ``u_k`` the radius of the set (21)
    (:attr:`FrequencyResponse.relative_uncertainty`), is a positive lower estimate of the
    response magnitude: the shaped multisine gives every harmonic about the same PES
    response, and a line the first pass measured poorly is not starved; nor is a line it could not
    excite (no estimate): it gets the largest amplitude of the others.
    """
    known = response.estimated
    if not known.any():
        return np.ones(response.harmonics.size)
    lines = np.ones(known.size)
    lines[known] = (1 + response.relative_uncertainty[known]) / np.abs(response.values[known])
    lines[~known] = lines[known].max()
    return lines


#: the relative bound of a line without two estimates (no information; also the cap of any line's bound)
NO_ESTIMATE = 1e12
#: the cross-fade between blocks lasts 1/FADE of the first settle revolution (ours)
FADE = 2
#: a DFT line of an excitation below this fraction of the largest any line can be (samples x peak) is the
#: FFT's rounding residue of a line the wire's rounding took away, not an excitation (ours: graham2006's
#: 1-LSB probe from revolution 7 kept |x| ~ 1e-17 at harmonic 30, an estimate 2e15 x the truth, and the
#: excitation sized on it was refused)
EXCITED_FLOOR = 1e-9


def excited(lines: np.ndarray, excitation: np.ndarray) -> np.ndarray:
    """Which of the DFT ``lines`` (last axis: harmonics) of each ``excitation`` row carry an excitation."""
    top = excitation.shape[-1] * np.max(np.abs(excitation), axis=-1)
    return np.abs(lines) > EXCITED_FLOOR * top.reshape(top.shape + (1,) * (lines.ndim - top.ndim))


def pooled(base: FrequencyResponse, extra: FrequencyResponse) -> FrequencyResponse:
    """``base`` with the lines ``extra`` measured again pooled in, each weighted by its inverse variance.

    The bounds of both are ``n_sigma`` standard errors of the same kind, so ``beta |H|`` and ``phi``
    combine as standard errors do (``1 / sigma^2 = 1 / sigma_1^2 + 1 / sigma_2^2``); a line without
    an estimate (bound :data:`NO_ESTIMATE`) weighs nothing.
    """
    at = base.positions(extra.harmonics)
    if at is None:
        raise ParameterError("extra.harmonics", extra.harmonics, f"a subset of {base.harmonics.tolist()}")
    v1, v2 = base.values[at], extra.values
    s1, s2 = ([np.where(b >= NO_ESTIMATE, np.inf, b * np.maximum(np.abs(v), 1e-300)) for b, v in
               ((base.beta_hi[at], v1), (extra.beta_hi, v2))])
    w1, w2 = 1 / s1 ** 2, 1 / s2 ** 2
    both = w1 + w2 > 0
    value = np.where(both, (w1 * v1 + w2 * v2) / np.where(both, w1 + w2, 1), v1)
    beta = np.where(both, np.minimum(1 / np.sqrt(np.where(both, w1 + w2, 1)) / np.maximum(np.abs(value), 1e-300),
                                     NO_ESTIMATE), base.beta_hi[at])
    p1, p2 = np.maximum(base.phi[at], 1e-300), np.maximum(extra.phi, 1e-300)
    phi = np.where(w2 == 0, base.phi[at], np.where(w1 == 0, extra.phi,
                                                    np.minimum(1 / np.sqrt(1 / p1 ** 2 + 1 / p2 ** 2), np.pi)))
    values, beta_all, phi_all = base.values.copy(), base.beta_hi.copy(), base.phi.copy()
    values[at], beta_all[at], phi_all[at] = value, beta, phi
    return FrequencyResponse(base.harmonics, values, base.sectors, base.fs_hz, base.channel, beta_all,
                             beta_all.copy(), phi_all, base.revolutions + extra.revolutions)


def periodic_shaped_quantise(x: np.ndarray, lsb: float, limit: float) -> np.ndarray:
    """One period of ``x`` on multiples of ``lsb`` within ``±limit``, rounded by second-order error feedback.

    The error feedback (:func:`hil.algorithms.dsp.noise_shaped_quantise`) runs over two periods and
    the second is kept, so the rounding error is (nearly) periodic and at high frequency: plain
    rounding of a small multisine leaves an error at every harmonic, which the PES then carries.
    """
    x = np.asarray(x, dtype=float)
    q, _ = noise_shaped_quantise(np.concatenate([x, x]), lsb, SHAPING_START)
    top = np.floor(limit / lsb) * lsb
    return np.clip(q[x.size:], -top, top)


def next_boundary(sample: int, sectors: int) -> int:
    """First revolution boundary (a multiple of ``sectors``) at or after ``sample``."""
    return -(-int(sample) // sectors) * sectors


class SensitivityMeasurement(Compensator):
    """Measure ``S`` (on REF) or ``R`` (on DAC) at rotation harmonics, run as a compensator.

    Schedule, from the first revolution boundary at or after ``first_sample + L``
    of the first call, for each excitation ``x_b``: ``settle`` revolutions of ``+x_b``
    (discarded), ``revolutions`` of ``+x_b`` (kept), then the same with ``-x_b``; zero
    injection afterwards. Excitation 0 has the phases ``seed`` asks for; each further
    one has random phases (from ``[seed or 0, b]``), so that what does not scale with the
    excitation, as the quantisation error of a noise-free loop, differs between them and
    averages out instead of biasing every estimate alike. Every kept revolution pair
    gives one estimate; their mean is the response, their spread the bounds.
    Samples that never arrive leave their revolution incomplete; it is dropped.
    :meth:`freeze` has no effect (a measurement does not adapt).

    Parameters
    ----------
    info, lookahead : as :class:`~hil.algorithms.base.Compensator`
    channel : ``Channel.REF`` (measure S) or ``Channel.DAC`` (measure R)
    harmonics : harmonics to measure (default all ``1 .. floor(N/2)``)
    amplitude : peak of the excitation (default 0.2 of the channel's full scale)
    revolutions : kept revolutions per sign and excitation, ``>= 1``, with ``revolutions * excitations >= 2``
    settle : revolutions discarded after each change of the injection, ``>= 0``
    n_sigma : bounds are ``n_sigma`` standard errors of the mean of the estimates
    seed : phases of excitation 0 (see :func:`multisine`)
    lines : relative line amplitudes of the multisines (see :func:`multisine`; default equal)
    excitations : number of multisines ``B >= 1`` (see above)
    period : samples of one excitation period, a multiple ``m N`` of the sectors (default ``N``): lines at
        ``k fs / (m N)`` fill a grid ``m`` times finer than the rotation harmonics; the RRO still cancels
    """

    name = "sensitivity"

    def __init__(self, info: DriveInfo, lookahead: int, channel: Channel = Channel.REF,
                 harmonics: Any = None, amplitude: float | None = None, revolutions: int = 8,
                 settle: int = 2, n_sigma: float = 3.0, seed: int | None = None, lines: Any = None,
                 excitations: int = 1, period: int | None = None):
        super().__init__(info, lookahead)
        self.channel = Channel(channel)
        n = info.sectors if period is None else int(period)
        if n < info.sectors or n % info.sectors:
            raise ParameterError("period", period, f"a multiple of the sectors ({info.sectors}) [samples]")
        self.period = n
        if excitations < 1:
            raise ParameterError("excitations", excitations, ">= 1 multisines")
        if revolutions < 1 or revolutions * excitations < 2:
            raise ParameterError("revolutions", revolutions, f">= {2 if excitations == 1 else 1} (revolutions x "
                                 "excitations >= 2: the spread needs two estimates)")
        if settle < 0:
            raise ParameterError("settle", settle, ">= 0 revolutions")
        if not n_sigma > 0:
            raise ParameterError("n_sigma", n_sigma, "> 0")
        self.harmonics = check_harmonics(all_harmonics(n) if harmonics is None else harmonics, n)
        full = info.full_scale(self.channel)
        amp = 0.2 * full if amplitude is None else amplitude
        x = np.array([multisine(n, self.harmonics, amp, seed if b == 0 else (seed or 0, b), full, lines)
                      for b in range(int(excitations))])
        #: the multisines on the channel's wire resolution (what the drive applies), shape (excitations, N);
        #: on DAC the rounding error is shaped to high frequency, where R (a plant times S) is small
        lsb = info.lsb(self.channel)
        self.excitation = (np.array([periodic_shaped_quantise(row, lsb, full) for row in x])
                           if self.channel is Channel.DAC else np.clip(np.rint(x / lsb) * lsb, -full, full))
        self.revolutions, self.settle, self.n_sigma = int(revolutions), int(settle), float(n_sigma)
        self.start: int | None = None  # first sample of the schedule (a revolution boundary)
        # [block 2b: +x_b, 2b + 1: -x_b; kept revolution; sector]
        self._pes = np.full((2 * self.excitation.shape[0], self.revolutions, n), np.nan)
        self._last = -1  # highest PES sample seen
        self._restored: FrequencyResponse | None = None

    @property
    def end(self) -> int | None:
        """First sample after the schedule, its fade to zero included (``None`` before the first call)."""
        if self.start is None:
            return None
        tail = 1 if self.settle else 0
        return self.start + (self._pes.shape[0] * (self.settle + self.revolutions) + tail) * self.period

    @property
    def done(self) -> bool:
        """All PES of the schedule has been seen (or a finished result was restored)."""
        return self._restored is not None or self.start is not None and self._last >= self.end - 1

    def _begin(self, first_sample: int) -> None:
        if self.start is None:
            self.start = next_boundary(first_sample + self.lookahead, self.period)

    def _slots(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Block (``2b``: +x_b, ``2b + 1``: -x_b, else outside) and kept-revolution index of each sample."""
        rev = (samples - self.start) // self.period
        per_block = self.settle + self.revolutions
        block = np.where(rev < 0, -1, rev // per_block)
        return np.where(block < self._pes.shape[0], block, -1), rev % per_block - self.settle

    def _block_values(self, block: np.ndarray, j: np.ndarray) -> np.ndarray:
        """``+x_b`` (block ``2b``), ``-x_b`` (block ``2b + 1``) at samples ``j``; zero outside the blocks."""
        inside = (block >= 0) & (block < self._pes.shape[0])
        values = np.zeros(j.size)
        b = block[inside]
        values[inside] = (1 - 2 * (b % 2)) * self.excitation[b // 2, j[inside] % self.period]
        return values

    def _injection(self, first: int, n: int) -> Injection:
        if self._restored is not None or self.start is None:
            return Injection(self.channel, first, np.zeros(n))
        j = first + np.arange(n)
        per_block = (self.settle + self.revolutions) * self.period
        offset = j - self.start
        block = np.where(offset < 0, -1, offset // per_block)
        values = self._block_values(block, j)
        if self.settle:
            # ours: a raised-cosine cross-fade from the previous block's injection over the first half of
            # each settle revolution (and to zero after the last block): a step from +x to -x would kick
            # the loop's rigid-body mode; the settle revolutions are discarded anyway
            t = offset - np.maximum(block, 0) * per_block
            fading = (block >= 0) & (block <= self._pes.shape[0]) & (t < self.period // FADE)
            w = 0.5 - 0.5 * np.cos(np.pi * t[fading] / (self.period // FADE))
            values[fading] = w * values[fading] + (1 - w) * self._block_values(block[fading] - 1, j[fading])
        return Injection(self.channel, first, values)

    def prime(self, first_sample: int) -> Injection:
        self._begin(first_sample)
        return self._injection(first_sample, self.lookahead)

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        self._begin(first_sample)
        pes = np.asarray(pes, dtype=float)
        if self._restored is None and pes.size:
            j = first_sample + np.arange(pes.size)
            block, p = self._slots(j)
            keep = (block >= 0) & (p >= 0)
            self._pes[block[keep], p[keep], j[keep] % self.period] = pes[keep]
            self._last = max(self._last, int(j[-1]))
        return self._injection(first_sample + self.lookahead, pes.size)

    def result(self) -> FrequencyResponse:
        """The estimate and its bounds; :class:`IdentificationError` if unusable."""
        if not self.done:
            raise IdentificationError("the measurement is not finished")
        if self._restored is not None:
            return self._restored
        n, h = self.period, self.harmonics
        spectra = np.fft.fft(self._pes, axis=-1)[..., h]  # NaN rows for incomplete revolutions
        x = np.fft.fft(self.excitation, axis=-1)[:, None, h]
        diff = spectra[1::2] - spectra[0::2]  # (excitations, revolutions, harmonics): -2 H x
        complete = np.all(np.isfinite(diff), axis=-1)
        on = excited(x, self.excitation)  # a line the wire's rounding took away carries no estimate
        with np.errstate(divide="ignore", invalid="ignore"):
            per_rev = np.where(on, diff / (2 * x), np.nan)[complete]  # (pairs, harmonics)
        if per_rev.shape[0] < 2:
            raise LostPesError(f"only {per_rev.shape[0]} complete revolution pairs of "
                               f"{self._pes.shape[0] // 2 * self.revolutions}; need >= 2 (PES blocks were lost)")
        count = np.sum(np.isfinite(per_rev), axis=0)  # estimates per harmonic
        value = np.where(count > 0, np.nansum(per_rev, axis=0) / np.maximum(count, 1), 0)  # nanmean, silent
        # a response line far below the PES resolution is no measurement: every line so is a deaf
        # channel; some lines so (or lines with fewer than two estimates) are lines within the noise,
        # kept with their (large) spread as bounds
        smallest = np.min(np.where(on, np.abs(x), np.inf), axis=(0, 1))
        line = 2 / n * np.abs(value) * np.where(np.isfinite(smallest), smallest, 0)
        deaf = ~(line >= 1e-3 * self.info.pes_lsb_track) | (count < 2)
        if np.all(deaf):
            raise IdentificationError(f"zero (singular) response estimate at harmonic(s) {self._hz(h)}: "
                                      f"the PES did not respond to the {self.channel.name} excitation")
        rel = per_rev / np.where(value == 0, 1e-300, value)
        sem = self.n_sigma / np.sqrt(np.maximum(count, 1))
        spread_mag, spread_phase = np.full(h.size, NO_ESTIMATE), np.full(h.size, np.pi)  # fewer than 2: none
        two = count >= 2
        with np.errstate(invalid="ignore"):
            spread_mag[two] = np.nan_to_num(np.nanstd(np.abs(rel[:, two]), axis=0, ddof=1), nan=NO_ESTIMATE)
            spread_phase[two] = np.nan_to_num(np.nanstd(np.angle(rel[:, two]), axis=0, ddof=1), nan=np.pi)
        beta = np.where(count < 2, NO_ESTIMATE, np.minimum(sem * spread_mag, NO_ESTIMATE))
        phi = np.where(deaf, np.pi, np.minimum(sem * spread_phase, np.pi))
        if np.all(beta >= 1):
            raise IdentificationError(f"response indistinguishable from noise at every harmonic (relative "
                                      f"{self.n_sigma:g}-sigma spread >= 1 at {self._hz(h)}): the PES did "
                                      f"not respond to the {self.channel.name} excitation (or too little)")
        if 2 * h[-1] == n:  # at Nyquist a real loop's response is real: drop the rounding residue
            value[-1] = value[-1].real
        return FrequencyResponse(h, value, n, self.info.fs_hz, self.channel, beta, beta.copy(), phi,
                                 int(count.max()))

    def answer_sigma(self) -> float:
        """Standard deviation of the PES the excitation caused, noise included (an upper estimate).

        ``(pes+ - pes-) / 2`` averaged over each excitation's complete revolution pairs is ``-H x``
        plus the NRRO left in that mean; its power (averaged over the excitations) bounds the
        excitation's share of the PES from above. Defined whenever two blocks of PES are complete,
        even where :meth:`result` is refused (a deaf line, an answer within the noise).
        """
        half = (self._pes[0::2] - self._pes[1::2]) / 2  # (excitations, revolutions, period)
        power = [float(np.mean(np.mean(d[np.all(np.isfinite(d), axis=1)], axis=0) ** 2))
                 for d in half if np.all(np.isfinite(d), axis=1).any()]
        return float(np.sqrt(np.mean(power))) if power else float("nan")

    def repeatable(self) -> np.ndarray:
        """The PES without the excitation: ``(pes+ + pes-) / 2`` per complete revolution pair, shape (pairs, N).

        The ``+x`` and ``-x`` responses cancel, leaving the drive's own repeatable PES
        (with the NRRO of two revolutions), as if nothing had been injected: the
        measurement's revolutions serve as a first averaged error ``e_0`` too.
        """
        if not self.done or self._restored is not None:
            return np.zeros((0, self.period))
        pairs = ((self._pes[0::2] + self._pes[1::2]) / 2).reshape(-1, self.period)
        return pairs[np.all(np.isfinite(pairs), axis=1)]

    def _hz(self, harmonics: np.ndarray) -> str:
        more = f" and {harmonics.size - 6} more" if harmonics.size > 6 else ""
        spin = self.info.fs_hz / self.period
        return ", ".join(f"{k} ({k * spin:g} Hz)" for k in harmonics[:6]) + more

    def snapshot(self) -> dict[str, Any]:
        """The result once done; ``{}`` before (a measurement in progress cannot be resumed)."""
        return {"response": self.result().to_dict()} if self.done else {}

    def restore(self, state: dict[str, Any]) -> None:
        """Take a finished result from :meth:`snapshot`; ``{}`` restarts the measurement."""
        self._restored = FrequencyResponse.from_dict(state["response"]) if state else None
        self.start, self._last = None, -1
        self._pes[:] = np.nan

    def internals(self) -> dict[str, Any]:
        total = self._pes.shape[0] * (self.settle + self.revolutions) * self.period
        seen = 0 if self.start is None else min(max(self._last + 1 - self.start, 0), total)
        return {"progress": seen / total, "amplitude": float(np.max(np.abs(self.excitation)))}


class ShapedMeasurement(Compensator):
    """Two passes: a :class:`SensitivityMeasurement` with equal lines, then one shaped by its result.

    The second pass's lines are :func:`shaped_lines` of the first estimate, so the
    harmonics where ``|H|`` is small (S well inside the bandwidth) get most of the
    peak and every PES line stands about equally far above the noise and the PES
    resolution. It starts at the first revolution boundary after the first pass's
    last injection; its estimate is the result.

    Parameters
    ----------
    info, lookahead, channel : as :class:`SensitivityMeasurement`
    first_revolutions, first_excitations : ``revolutions`` and ``excitations`` of the first pass
    **kwargs : the other :class:`SensitivityMeasurement` parameters (both passes; ``revolutions`` and
        ``excitations`` for the second; ``lines`` is not accepted)
    """

    name = "sensitivity"

    def __init__(self, info: DriveInfo, lookahead: int, channel: Channel = Channel.REF,
                 first_revolutions: int = 4, first_excitations: int = 2, **kwargs: Any):
        super().__init__(info, lookahead)
        if "lines" in kwargs:
            raise ParameterError("lines", kwargs["lines"], "not given: the second pass shapes its own lines")
        self.channel = Channel(channel)
        self._kwargs = kwargs
        self.second = SensitivityMeasurement(info, lookahead, channel, **kwargs)  # validates kwargs
        self._first_kwargs = {**kwargs, "revolutions": first_revolutions, "excitations": first_excitations}
        try:
            self.restore({})
        except ParameterError as exc:
            raise ParameterError(f"first_{exc.field}", exc.value, exc.allowed) from exc

    @property
    def stage(self) -> SensitivityMeasurement:
        """The pass running now (the second once the first is done)."""
        return self.first if self.second is None else self.second

    @property
    def end(self) -> int | None:
        """First sample after the second pass (``None`` before it is scheduled)."""
        return None if self.second is None else self.second.end

    @property
    def done(self) -> bool:
        return self.second is not None and self.second.done

    @property
    def excitation(self) -> np.ndarray:
        """Multisines of the pass running now, shape (excitations, N)."""
        return self.stage.excitation

    def prime(self, first_sample: int) -> Injection:
        return self.first.prime(first_sample)

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        injection = self.stage.process(first_sample, pes)
        if self.second is None and self.first.done:
            self.second = SensitivityMeasurement(self.info, self.lookahead, self.channel,
                                                 lines=shaped_lines(self.first.result()), **self._kwargs)
        return injection

    def result(self) -> FrequencyResponse:
        """The second pass's estimate; :class:`IdentificationError` if unusable or unfinished."""
        if self.second is None:
            raise IdentificationError("the measurement is not finished (first pass)")
        return self.second.result()

    def repeatable(self) -> np.ndarray:
        """:meth:`SensitivityMeasurement.repeatable` of both passes, stacked."""
        return np.concatenate([self.first.repeatable()] + ([self.second.repeatable()] if self.second else []))

    def snapshot(self) -> dict[str, Any]:
        """The result once done; ``{}`` before."""
        return self.second.snapshot() if self.done else {}

    def restore(self, state: dict[str, Any]) -> None:
        """Take a finished result from :meth:`snapshot`; ``{}`` restarts both passes."""
        self.first = SensitivityMeasurement(self.info, self.lookahead, self.channel, **self._first_kwargs)
        self.second = None
        if state:
            self.second = SensitivityMeasurement(self.info, self.lookahead, self.channel, **self._kwargs)
            self.second.restore(state)

    def internals(self) -> dict[str, Any]:
        inner = self.stage.internals()
        return {**inner, "progress": (inner["progress"] + (self.second is not None)) / 2}

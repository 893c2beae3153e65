"""Frequency response at the rotation harmonics: multisine, SensitivityMeasurement, FrequencyResponse.

The reference is the exact S (or R) of firmware_sim's DriveModel for the graham2006 preset
(Graham & de Callafon 2006, Table I: N = 120, fs = 8.4 kHz), and the PES is produced by a
sample-by-sample simulation of that linear loop, fed to the compensator in blocks as a
runtime would (block sizes 5, 40, 7; first sample 12345, not a multiple of N).
"""

from __future__ import annotations

import json

import control
import numpy as np
import pytest

from firmware_sim.drive import drive_info as firmware_drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.identification import (
    NO_ESTIMATE,
    IdentificationError,
    SensitivityMeasurement,
    ShapedMeasurement,
    multisine,
    pooled,
    shaped_lines,
)
from hil.core import Channel, DriveInfo, ParameterError
from hil.model.response import FrequencyResponse, all_harmonics

PRESET = load_preset("graham2006")
MODEL = DriveModel.from_preset(PRESET)
N, FS = PRESET.sectors, PRESET.fs_hz
HARMONICS = all_harmonics(N)
S_EXACT = MODEL.sensitivity(HARMONICS * FS / N)
LOOKAHEAD = 45  # >= the largest block, so every injection is known before its sample


def drive_info() -> DriveInfo:
    """What the graham2006 drive states over the link (full scales = range x injection limit)."""
    return firmware_drive_info(PRESET)


def rro_profile(seed: int = 11) -> np.ndarray:
    """One revolution of RRO like the preset's: harmonics 1..59, 0.06 track / k, spread 0.3."""
    rng = np.random.default_rng(seed)
    k = np.arange(1, 60)
    amp = 0.06 / k * (1 + 0.3 * rng.uniform(-1, 1, k.size))
    t = np.arange(N)
    return (amp * np.cos(2 * np.pi * np.outer(t, k) / N + rng.uniform(-np.pi, np.pi, k.size))).sum(axis=1)


def circular_response(values_at_harmonics: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """Steady-state response to a periodic signal: H times its DFT at each harmonic (DC blocked)."""
    spectrum = np.fft.fft(signal)
    out = np.zeros(N, dtype=complex)
    out[HARMONICS] = values_at_harmonics * spectrum[HARMONICS]
    out[N - HARMONICS] = np.conj(out[HARMONICS])
    return np.fft.ifft(out).real


class Loop:
    """The drive's linear loop for one input: ``pes = H (d + noise - injection)``.

    ``H`` is S (REF; ``d`` is the RRO at the PES) or R (DAC; then ``d`` must be zero).
    Runs a compensator through prime/process in blocks, keeping time across calls.
    """

    def __init__(self, channel: Channel = Channel.REF, start: int = 12345, noise: float = 0.0,
                 seed: int = 0):
        loop = control.series(MODEL.controller, MODEL.plant)
        one = control.ss([], [], [], [[1.0]], 1 / FS)
        sys = control.feedback(one, loop) if channel is Channel.REF else control.feedback(MODEL.plant,
                                                                                           MODEL.controller)
        self.a, self.b, self.c, self.d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
        self.x = np.zeros(self.a.shape[0])
        self.k = self.start = start
        self.noise, self.rng = noise, np.random.default_rng(seed)
        self.injection = np.zeros(1 << 17)  # by sample - start; zero where nothing was returned

    def run(self, comp, samples: int, d_rev: np.ndarray, blocks=(5, 40, 7), drop=(), extra=None) -> None:
        """Advance ``samples``; blocks whose index is in ``drop`` are lost (never processed); ``extra(j)`` adds
        a disturbance that is not repeatable (at samples ``j``) to ``d``."""
        if self.k == self.start:
            self._store(comp.prime(self.k))
        end, i = self.k + samples, 0
        b, c, dd = self.b[:, 0], self.c[0], self.d[0, 0]
        while self.k < end:
            n = blocks[i % len(blocks)]
            j = np.arange(self.k, self.k + n)
            w = d_rev[j % N] + self.noise * self.rng.standard_normal(n) - self.injection[j - self.start]
            if extra is not None:
                w = w + extra(j)
            pes = np.empty(n)
            for q in range(n):
                pes[q] = c @ self.x + dd * w[q]
                self.x = self.a @ self.x + b * w[q]
            if i not in drop:
                out = comp.process(self.k, pes)
                assert out.first_sample == self.k + comp.lookahead and out.values.size == n
                assert out.channel is comp.channel
                self._store(out)
            self.k += n
            i += 1

    def _store(self, injection) -> None:
        i = injection.first_sample - self.start
        self.injection[i:i + injection.values.size] = injection.values


def measure(noise: float = 0.0, channel: Channel = Channel.REF, d_rev=None, kind=SensitivityMeasurement,
            seed: int = 0, **kw):
    meas = kind(drive_info(), LOOKAHEAD, channel, **kw)
    loop = Loop(channel, noise=noise, seed=seed)
    d = rro_profile() if d_rev is None else d_rev
    while not meas.done:
        loop.run(meas, N, d)
    return meas


def test_multisine_peak_and_lines():
    # Schroeder multisine: peak is exactly the amplitude asked; lines only at the harmonics, all
    # equal (DFT of a cosine of amplitude a is a N / 2); Nyquist line kept at full height (phase 0)
    x = multisine(N, HARMONICS, 0.1)
    assert np.max(np.abs(x)) == pytest.approx(0.1, rel=1e-12)
    spec = np.abs(np.fft.fft(x))
    line = spec[1] / (N / 2)
    assert np.allclose(spec[1:60] / (N / 2), line, rtol=1e-9)
    assert spec[60] / N == pytest.approx(line, rel=1e-9)  # the Nyquist bin holds the whole cosine
    assert spec[0] < 1e-12
    # crest factor (peak / rms) of a Schroeder multisine is well below that of random phases
    crest = 0.1 / np.sqrt(np.mean(x**2))
    random = multisine(N, HARMONICS, 0.1, seed=4)
    assert crest < 0.1 / np.sqrt(np.mean(random**2))
    assert crest < 2.5  # Schroeder (1970): about 1.7 for equal lines; allow margin for Nyquist


def test_multisine_with_shaped_lines():
    # lines given: the DFT lines are in those ratios exactly, the peak is still the amplitude;
    # the Schroeder phases for unequal powers (-2 pi sum_{l<i} (i - l) p_l) reduce to the equal-line
    # formula -pi i (i + 1) / K when the powers are equal
    lines = 1 / np.abs(S_EXACT)
    x = multisine(N, HARMONICS, 0.5, lines=lines)
    assert np.max(np.abs(x)) == pytest.approx(0.5, rel=1e-12)
    spec = np.abs(np.fft.fft(x))[HARMONICS] * np.where(HARMONICS == 60, 0.5, 1)  # Nyquist: a N, others a N / 2
    assert np.allclose(spec / spec[0], lines / lines[0], rtol=1e-9)
    assert np.allclose(multisine(N, HARMONICS, 0.1, lines=np.full(60, 3.0)), multisine(N, HARMONICS, 0.1),
                       atol=1e-15)
    with pytest.raises(ParameterError, match="lines"):
        multisine(N, HARMONICS, 0.1, lines=np.r_[0.0, np.ones(59)])
    with pytest.raises(ParameterError, match="lines"):
        multisine(N, HARMONICS, 0.1, lines=np.ones(3))


def test_several_excitations_on_the_wire_grid():
    # 3 multisines (the first Schroeder, the others random phases), each +x / -x: the schedule is
    # 2 x 3 x (settle + revolutions) revolutions and one to fade to zero; the lines are equal in every
    # one, the waveforms differ;
    # every value is a whole number of REF LSBs (1/2048 track), as the drive applies it; noise off, the
    # linear loop gives S from every excitation alike, to the loop transient of each change after the
    # 2-revolution settle: 0.962^240 = 1e-4 of the step (measured 1.2e-5, at 70 Hz where |S| is small)
    meas = measure(revolutions=1, excitations=3, settle=2)
    assert meas.excitation.shape == (3, N)
    assert meas.end - meas.start == (2 * 3 * 3 + 1) * N
    lsb = drive_info().ref_lsb_track
    assert np.array_equal(np.rint(meas.excitation / lsb) * lsb, meas.excitation)
    lines = np.abs(np.fft.fft(meas.excitation, axis=1))[:, 1:60]
    assert np.allclose(lines / lines[:, :1], 1, atol=0.02)  # equal lines up to the wire rounding
    assert np.max(np.abs(meas.excitation[1] - meas.excitation[2])) > 0.05
    fr = meas.result()
    assert fr.revolutions == 3
    assert np.max(np.abs(fr.values / S_EXACT - 1)) < 1e-4
    # the +x / -x mean is the drive's own repeatable PES: the steady state S d (transient 0.962^240)
    rep = meas.repeatable()
    assert rep.shape == (3, N)
    assert np.max(np.abs(rep - circular_response(S_EXACT, rro_profile()))) < 1e-5
    with pytest.raises(ParameterError, match="excitations"):
        SensitivityMeasurement(drive_info(), 10, excitations=0)
    with pytest.raises(ParameterError, match="revolutions"):
        SensitivityMeasurement(drive_info(), 10, revolutions=1)  # one excitation: one estimate only


def test_shaped_measurement_equalises_the_pes_lines():
    # second pass lines (1 + u_k) / |S_hat_k| from the first pass (sensor noise 0.008 track): every
    # PES line |S_k| |X_k| is about equal (to the first pass's error), so 70 Hz (|S| = 0.068) gets
    # 1 / 0.068 = 15 times the line of a harmonic where |S| = 1. Against equal lines with the same
    # peak (REF full scale) and more revolutions (2 x 2 x 6 kept against 2 x 2 x 4 + 2 x 2 x 2):
    # 70 Hz measured 2.4-11x better (equal lines: 1.1-2.4 % off, shaped: 0.20-0.51 %, seeds 0-5; each pass
    # now ends with a revolution fading to zero, which shifts the second pass's noise by one revolution)
    full = drive_info().full_scale(Channel.REF)
    for seed in (0, 1):
        shaped = measure(noise=0.008, kind=ShapedMeasurement, amplitude=full, first_revolutions=2, revolutions=4,
                         excitations=2, seed=seed)
        equal = measure(noise=0.008, amplitude=full, revolutions=6, excitations=2, seed=seed)
        lines = np.abs(np.fft.fft(shaped.excitation, axis=1)[:, HARMONICS]) * np.where(HARMONICS == 60, 0.5, 1)
        pes_lines = lines * np.abs(S_EXACT)
        assert np.max(pes_lines / pes_lines[:, 1:2]) < 1.3 and np.min(pes_lines / pes_lines[:, 1:2]) > 0.77
        err_shaped = np.abs(shaped.result().values / S_EXACT - 1)
        err_equal = np.abs(equal.result().values / S_EXACT - 1)
        assert err_shaped[0] < 0.5 * err_equal[0]
        assert shaped.result().relative_uncertainty[0] < 0.5 * equal.result().relative_uncertainty[0]
        assert np.max(err_shaped) < 0.1  # the other lines got less: measured 6-8 % at worst
        # both passes' excitation-free revolutions: 2 x 2 pairs of the first, 2 x 4 of the second
        assert shaped.repeatable().shape == (12, N)
    fr = FrequencyResponse([1, 2], [0.1, 2j], N, FS, beta_lo=[0.5, 0], beta_hi=[0.5, 0], phi=[0, np.pi / 3])
    assert np.allclose(shaped_lines(fr), [1.5 / 0.1, 2 / 2])  # u = 0.5 and 2 sin(30 deg) = 1


def test_shaped_measurement_parameters_and_restore():
    info = drive_info()
    for kw, field in (({"lines": [1.0]}, "lines"), ({"first_revolutions": 0}, "first_revolutions"),
                      ({"first_excitations": 0}, "first_excitations"), ({"revolutions": 0}, "revolutions")):
        with pytest.raises(ParameterError) as err:
            ShapedMeasurement(info, 10, **kw)
        assert err.value.field == field
    meas = ShapedMeasurement(info, LOOKAHEAD)
    assert not meas.done and meas.end is None and meas.snapshot() == {}
    with pytest.raises(IdentificationError, match="first pass"):
        meas.result()
    fr = measure(harmonics=[1, 5]).result()
    meas.restore({"response": fr.to_dict()})
    assert meas.done and np.array_equal(meas.result().values, fr.values)
    assert meas.snapshot() == {"response": fr.to_dict()}
    meas.restore({})
    assert not meas.done


def test_multisine_bad_input():
    with pytest.raises(ParameterError, match="harmonics"):
        multisine(N, [1, 61], 0.1)  # k > N/2
    with pytest.raises(ParameterError, match="harmonics"):
        multisine(9, [5], 0.1)  # N = 9: harmonics up to 4
    with pytest.raises(ParameterError, match="harmonics"):
        multisine(N, [3, 3], 0.1)
    with pytest.raises(ParameterError, match="harmonics"):
        multisine(N, [0, 1], 0.1)
    with pytest.raises(ParameterError, match="amplitude"):
        multisine(N, [1], 0.6, full_scale=0.5)
    with pytest.raises(ParameterError, match="amplitude"):
        multisine(N, [1], 0.0)


def test_measurement_recovers_exact_sensitivity():
    # noise off: the +x / -x difference cancels the RRO; the 2-revolution settle leaves a loop
    # transient of |p_max|^240 = 0.962^240 ~ 1e-4 (slowest closed-loop pole of the preset)
    fr = measure().result()
    ratio = fr.values / S_EXACT
    assert np.max(np.abs(np.abs(ratio) - 1)) < 0.01
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 1.0
    assert np.max(np.abs(ratio - 1)) < 1e-5  # measured: 1e-7
    assert np.all(fr.beta_lo < 1e-5) and np.all(fr.phi < 1e-5)
    assert fr.channel is Channel.REF and fr.revolutions == 8
    assert np.allclose(fr.freq_hz, MODEL.harmonics_hz())


def test_measurement_recovers_process_sensitivity_on_dac():
    # DAC channel: pes = -R u; R = G S exact from the model
    meas = measure(channel=Channel.DAC, d_rev=np.zeros(N), harmonics=np.arange(1, 31))
    fr = meas.result()
    r_exact = MODEL.process_sensitivity(fr.freq_hz)
    ratio = fr.values / r_exact
    assert fr.channel is Channel.DAC
    assert np.max(np.abs(np.abs(ratio) - 1)) < 0.01
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 1.0
    # amplitude default: 0.2 of the DAC full scale (0.5 A x 0.5 injection limit), on the wire's
    # 12-bit grid (LSB 0.5 / 2048 A): 0.05 A is 204.8 LSB, sent as 205
    assert np.max(np.abs(meas.excitation)) == pytest.approx(205 * 0.5 / 2048, rel=1e-12)


def test_measurement_bounds_cover_noisy_estimate():
    # sensor noise 0.008 track (the preset's): the 3-sigma bounds of set (21) must contain the
    # true S at nearly every harmonic; low |S| (70 Hz, |S| = 0.068) has the widest bounds
    fr = measure(noise=0.008).result()
    ratio = fr.values / S_EXACT
    inside = (np.abs(np.abs(ratio) - 1) <= fr.beta_hi) & (np.abs(np.angle(ratio)) <= fr.phi)
    assert inside.sum() >= 0.9 * HARMONICS.size
    assert fr.relative_uncertainty[0] == np.max(fr.relative_uncertainty)
    assert np.median(np.abs(ratio - 1)) < 0.05


def test_measurement_survives_lost_blocks_and_reports_zero_response():
    meas = SensitivityMeasurement(drive_info(), LOOKAHEAD, revolutions=4)
    # schedule starts at ceil((12345 + 45) / 120) * 120 = 12480; blocks 28 and 31 of 40 samples
    # fall in kept revolutions 0 and 1 of the -x block (revolutions 8 and 9 of the schedule)
    Loop().run(meas, 2 * 6 * N + 3 * N, rro_profile(), blocks=(40,), drop=(28, 31))  # and the fade to zero
    assert meas.start == 12480
    fr = meas.result()
    assert fr.revolutions == 2
    # the lost blocks also lost their 40 injection samples: the loop transient of that gap leaks
    # into the next kept revolutions, visible only where |S| is small (70 Hz: 6 %, 140 Hz: 1.2 %)
    assert np.max(np.abs(fr.values / S_EXACT - 1)[2:]) < 0.01

    class Deaf:  # the drive ignores the injection: PES is the RRO only
        lookahead = LOOKAHEAD
        channel = Channel.REF

        def __init__(self, inner):
            self.inner = inner

        def prime(self, k):
            return self.inner.prime(k)

        def process(self, k, pes):
            out = self.inner.process(k, pes)
            return type(out)(out.channel, out.first_sample, 0 * out.values)

    # noise off: the difference of the two blocks is only the start-up transient of the loop
    deaf = Deaf(SensitivityMeasurement(drive_info(), LOOKAHEAD, revolutions=2, harmonics=[1, 2, 3]))
    Loop().run(deaf, 2 * 4 * N + 3 * N, rro_profile())
    with pytest.raises(IdentificationError, match=r"harmonic\(s\) 1 \(70 Hz\), 2 \(140 Hz\)"):
        deaf.inner.result()
    # noise on: every estimate is noise, its 3-sigma spread exceeds its size
    deaf = Deaf(SensitivityMeasurement(drive_info(), LOOKAHEAD, revolutions=4, harmonics=[1, 2, 3]))
    Loop(noise=0.008).run(deaf, 2 * 6 * N + 3 * N, rro_profile())
    with pytest.raises(IdentificationError, match="indistinguishable from noise"):
        deaf.inner.result()


def test_a_line_the_wire_rounding_took_away_carries_no_estimate():
    # the wire's rounding can leave a line at the FFT's residue only (graham2006's 1-LSB probe from revolution 7:
    # |x| ~ 1e-17 at harmonic 30); divided into the PES it gave an estimate 2e15 x the truth with a finite
    # bound, commissioning sized its excitation on it, and refused the drive
    meas = SensitivityMeasurement(drive_info(), LOOKAHEAD, revolutions=4, harmonics=[1, 2, 3])
    k = np.arange(N)
    for row in meas.excitation:  # line 2 taken away: what is left there is rounding
        row -= 2 / N * np.real(np.fft.fft(row)[2] * np.exp(2j * np.pi * 2 * k / N))
    residue = np.abs(np.fft.fft(meas.excitation, axis=1)[:, 2])
    assert 0 < residue.max() < 1e-12 * N * np.abs(meas.excitation).max()
    Loop(noise=0.008).run(meas, 2 * 6 * N + 3 * N, rro_profile())
    fr = meas.result()
    assert fr.values[1] == 0 and fr.beta_hi[1] >= NO_ESTIMATE  # no estimate: nothing was excited there
    np.testing.assert_allclose(fr.values[[0, 2]], S_EXACT[[0, 2]], rtol=0.1)  # the others stand (noise: 0.008)


def test_a_line_without_an_estimate_is_shaped_as_the_weakest_known_one():
    # (1 + u) / |H| at a line left at zero would be infinite: the second pass could not be made
    u = np.array([0.1, 0.0, 0.5])
    fr = FrequencyResponse(np.array([1, 2, 3]), np.array([2.0, 0.0, 0.5j]), N, FS, Channel.REF, u, u, np.zeros(3))
    np.testing.assert_allclose(shaped_lines(fr), [1.1 / 2.0, 1.5 / 0.5, 1.5 / 0.5])


def test_measurement_too_many_lost_blocks_and_unfinished():
    meas = SensitivityMeasurement(drive_info(), LOOKAHEAD, revolutions=2, settle=0)
    with pytest.raises(IdentificationError, match="not finished"):
        meas.result()
    Loop().run(meas, 4 * N + 2 * N, rro_profile(), blocks=(40,), drop=(4, 10))  # one per block
    with pytest.raises(IdentificationError, match="complete revolution pairs"):
        meas.result()


def test_measurement_bad_parameters():
    info = drive_info()
    with pytest.raises(ParameterError, match="revolutions"):
        SensitivityMeasurement(info, 10, revolutions=1)
    with pytest.raises(ParameterError, match="amplitude"):
        SensitivityMeasurement(info, 10, amplitude=0.6)  # REF full scale 0.5 track
    with pytest.raises(ParameterError, match="harmonics"):
        SensitivityMeasurement(info, 10, harmonics=[61])
    with pytest.raises(ParameterError, match="settle"):
        SensitivityMeasurement(info, 10, settle=-1)
    with pytest.raises(ParameterError, match="lookahead"):
        SensitivityMeasurement(info, -1)


def test_frequency_response_round_trip_and_validation():
    fr = measure(noise=0.008, harmonics=[1, 5, 60]).result()
    back = FrequencyResponse.from_dict(json.loads(json.dumps(fr.to_dict())))
    assert np.array_equal(back.values, fr.values) and np.array_equal(back.phi, fr.phi)
    assert back.channel is fr.channel and back.revolutions == fr.revolutions
    assert fr.values[-1].imag == 0  # Nyquist: a real loop has a real response there
    meas = SensitivityMeasurement(drive_info(), LOOKAHEAD)
    meas.restore({"response": fr.to_dict()})
    assert meas.done and np.array_equal(meas.result().values, fr.values)
    with pytest.raises(ParameterError, match="values"):
        FrequencyResponse([1, 2], [1.0], N, FS)
    with pytest.raises(ParameterError, match="harmonics"):
        FrequencyResponse([2, 1], [1.0, 1.0], N, FS)
    with pytest.raises(ParameterError, match="beta_lo"):
        FrequencyResponse([1], [1.0], N, FS, beta_lo=[-0.1])
    with pytest.raises(ParameterError, match="response"):
        FrequencyResponse.from_dict({"harmonics": [1]})


def test_answer_sigma_is_the_excitations_pes_and_bounds_it_in_noise():
    # noise off: (pes+ - pes-) / 2 is -S x (steady state after the settle revolutions), so the answer is the
    # RMS of the circular response of the exact S to each multisine (an independent computation)
    meas = measure(revolutions=2, excitations=2, amplitude=0.05)
    power = np.mean([np.mean(circular_response(S_EXACT, x) ** 2) for x in meas.excitation])
    assert meas.answer_sigma() == pytest.approx(np.sqrt(power), rel=1e-3)
    # sensor noise 0.008 track: the noise left in a mean of 2 revolution pairs (each (a - b) / 2, variance
    # sigma^2 / 2 per sample, PES noise through S near 1 at most harmonics) adds about sigma^2 / 4
    noisy = measure(noise=0.008, revolutions=2, excitations=2, amplitude=0.05)
    assert noisy.answer_sigma() > np.sqrt(power)
    assert noisy.answer_sigma() == pytest.approx(np.sqrt(power + 0.008 ** 2 / 4), rel=0.15)
    # an unfinished measurement has no answer yet
    assert np.isnan(SensitivityMeasurement(drive_info(), LOOKAHEAD).answer_sigma())


def test_pooled_is_the_inverse_variance_mean_of_two_measurements():
    # independent computation: two estimates of one line with standard errors s1, s2 pool to
    # (v1/s1^2 + v2/s2^2) / (1/s1^2 + 1/s2^2) with standard error (1/s1^2 + 1/s2^2)^-1/2
    h = np.array([1, 2, 3, 4])
    v1 = np.array([1.0 + 0.5j, 0.8, -0.2j, 2.0])
    b1 = np.array([0.3, 0.1, NO_ESTIMATE, 0.05])
    base = FrequencyResponse(h, v1, 16, 1000.0, Channel.DAC, b1, b1, np.array([0.3, 0.1, np.pi, 0.05]), 8)
    v2 = np.array([1.1 + 0.4j, 0.3j])
    b2 = np.array([0.1, 0.2])
    extra = FrequencyResponse(np.array([1, 3]), v2, 16, 1000.0, Channel.DAC, b2, b2, np.array([0.1, 0.2]), 6)
    out = pooled(base, extra)
    s1, s2 = 0.3 * abs(v1[0]), 0.1 * abs(v2[0])
    expect = (v1[0] / s1 ** 2 + v2[0] / s2 ** 2) / (1 / s1 ** 2 + 1 / s2 ** 2)
    assert out.values[0] == pytest.approx(expect, rel=1e-12)
    assert out.beta_hi[0] * abs(out.values[0]) == pytest.approx((1 / s1 ** 2 + 1 / s2 ** 2) ** -0.5, rel=1e-12)
    assert out.phi[0] == pytest.approx((1 / 0.3 ** 2 + 1 / 0.1 ** 2) ** -0.5, rel=1e-12)
    # a line without an estimate weighs nothing: the new one stands; lines not measured again are kept
    assert out.values[2] == pytest.approx(v2[1]) and out.beta_hi[2] == pytest.approx(0.2)
    assert out.phi[2] == pytest.approx(0.2)
    np.testing.assert_array_equal(out.values[[1, 3]], v1[[1, 3]])
    np.testing.assert_array_equal(out.beta_lo[[1, 3]], b1[[1, 3]])
    assert out.revolutions == 14
    with pytest.raises(ParameterError, match="extra.harmonics"):
        pooled(base, FrequencyResponse(np.array([5]), np.array([1.0]), 16, 1000.0, Channel.DAC))

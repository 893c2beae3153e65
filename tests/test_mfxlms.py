"""MFX-LMS adaptive repetitive control (Shahsavari et al. 2014) on a linear simulation of the drive loop."""

import dataclasses
import json
from typing import NamedTuple

import control
import numpy as np
import pytest

from firmware_sim.disturbances import rro_profile
from firmware_sim.drive import drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.dsp import SHAPING_START, noise_shaped_quantise
from hil.algorithms.mfxlms import (
    MfxLmsCompensator,
    filtered_regressor_table,
    model_uncertainty,
    parse_harmonics,
    process_sensitivity_system,
    regressor_table,
    robust_step_weights,
    variable_step_size,
)
from hil.bench.mfxlms_plots import plot_figures
from hil.core import Channel, ParameterError
from hil.model.response import FrequencyResponse


def filter_columns(system: control.StateSpace, u: np.ndarray) -> np.ndarray:
    """The test's oracle: exact response of a SISO discrete ``system`` to each column of ``u`` (zero initial state)."""
    a, b, c, d = (np.asarray(m, dtype=float) for m in (system.A, system.B, system.C, system.D))
    u2 = np.asarray(u, dtype=float).reshape(len(u), -1)
    x = np.zeros((a.shape[0], u2.shape[1]))
    y = np.empty_like(u2)
    for k, uk in enumerate(u2):
        y[k] = c @ x + d[0, 0] * uk
        x = a @ x + b * uk
    return y.reshape(np.shape(u))


PRESET = load_preset("graham2006")
MODEL = DriveModel.from_preset(PRESET)
INFO = drive_info(PRESET)
N = PRESET.sectors
H = np.arange(1, 60)  # the preset's RRO harmonics (1-59 of N/2 = 60)
RRO = rro_profile(PRESET.rro, N)
LOW_NOISE = {"noise": 0.002, "force": 3e-5}  # a quarter of the preset's NRRO


class Loop:
    """Linear drive loop of firmware_sim.model: pes = d - y, u = C(pes) + dac + force (no quantisation)."""

    def __init__(self, model):
        p, c = model.plant, model.controller
        self.ap, self.bp, self.cp = (np.asarray(m, dtype=float) for m in (p.A, p.B, p.C))
        self.ac, self.bc, self.cc, self.dc = (np.asarray(m, dtype=float) for m in (c.A, c.B, c.C, c.D))
        self.xp, self.xc = np.zeros((self.ap.shape[0], 1)), np.zeros((self.ac.shape[0], 1))

    def run(self, d, dac, force):
        pes = np.empty(d.size)
        for k in range(d.size):
            e = d[k] - (self.cp @ self.xp)[0, 0]
            u = (self.cc @ self.xc)[0, 0] + self.dc[0, 0] * e + dac[k] + force[k]
            self.xc = self.ac @ self.xc + self.bc * e
            self.xp = self.ap @ self.xp + self.bp * u
            pes[k] = e
        return pes


class Run(NamedTuple):
    pes: np.ndarray
    log: list  # internals() after each block
    thetas: list  # theta before each block
    aux: np.ndarray  # the auxiliary error (10) of each sample


def simulate(comp, revolutions, drive=MODEL, rro=RRO, noise=0.0, force=0.0, block=8, seed=1, switch=None,
             extra=None):
    """Run ``revolutions`` with ``comp`` (None: uncompensated); ``switch = (revolution, new rro)``,
    ``extra``: a further output disturbance (one value per sample)."""
    loop, rng, n = Loop(drive), np.random.default_rng(seed), rro.size
    total = revolutions * n
    d = np.tile(rro, revolutions) + noise * rng.standard_normal(total)
    if switch:
        d[switch[0] * n:] += np.tile(switch[1] - rro, revolutions - switch[0])
    if extra is not None:
        d += extra
    f = force * rng.standard_normal(total)
    dac = np.zeros(total + block + (comp.lookahead if comp else 0))
    if comp:
        dac[:comp.lookahead] = comp.prime(0).values
    pes, aux, log, thetas = np.empty(total), np.zeros(total), [], []
    for k in range(0, total, block):
        pes[k:k + block] = loop.run(d[k:k + block], dac[k:k + block], f[k:k + block])
        if comp:
            thetas.append(comp.theta.copy())
            inj = comp.process(k, pes[k:k + block])
            dac[inj.first_sample:inj.first_sample + inj.values.size] = inj.values
            aux[k:k + block] = comp.last_auxiliary_error
            log.append(comp.internals())
    return Run(pes, log, thetas, aux)


def harmonic_rms(pes, harmonics=H):
    """RMS over ``harmonics`` of the synchronously averaged PES (track)."""
    x = np.fft.rfft(pes.reshape(-1, N).mean(axis=0)) * 2 / N
    return float(np.sqrt(np.sum(np.abs(x[harmonics]) ** 2) / 2))


def per_revolution(pes, fn):
    return np.array([fn(r) for r in pes.reshape(-1, N)])


# ---------------------------------------------------------------------------------------- building blocks

def test_psi_steady_state_equals_exact_filtering():
    # (8)-(9) vs filtering phi through R = G/(1 + C_F G) (7): equal once the transient (poles |z| <= 0.962)
    # died; all harmonics 1 .. N/2, the Nyquist one (sin column 0) included
    k = np.arange(1, N // 2 + 1)
    basis = regressor_table(k, N)
    exact = filter_columns(process_sensitivity_system(MODEL), np.tile(basis, (12, 1)))[-N:]
    steady = filtered_regressor_table(k, N, MODEL.process_sensitivity(k * PRESET.spin_hz))
    assert np.max(np.abs(exact - steady)) < 1e-6 * np.max(np.abs(steady))
    assert not basis[:, N // 2 - 1].any() and not steady[:, N // 2 - 1].any()


def test_auxiliary_error_is_remark_1():
    # with R_bar = R, (10) = psi^T (theta* - theta_k) + xi_k, xi = S[eta] the non-harmonic part (eq. 11);
    # theta* from S at the harmonics (independent of the compensator), xi from a run with eta alone
    rng = np.random.default_rng(3)
    eta = 0.01 * np.sin(2 * np.pi * 1.37 * np.arange(20 * N) / N) + 0.003 * rng.standard_normal(20 * N)
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59")
    run = simulate(comp, 20, extra=eta)
    xi = simulate(None, 20, rro=0 * RRO, extra=eta).pes
    r = MODEL.process_sensitivity(H * PRESET.spin_hz)
    s_rro = MODEL.sensitivity(H * PRESET.spin_hz) * np.fft.rfft(RRO)[H] * 2 / N  # complex amplitudes
    c = s_rro / (comp.alpha[:59] * r)  # alpha R (b - j a) = S rro
    theta_star = np.concatenate([-c.imag, c.real])
    psi = np.tile(filtered_regressor_table(H, N, r) * comp.alpha, (20, 1))
    model = np.concatenate([psi[k:k + 8] @ (theta_star - th) for k, th in zip(range(0, 20 * N, 8), run.thetas,
                                                                               strict=True)])
    after = slice(10 * N, None)  # after the transients of S and R
    assert np.max(np.abs(run.aux - model - xi)[after]) < 1e-6 * np.max(np.abs(run.pes))
    assert np.std(run.pes[after]) > 0.003  # the identity is not trivially satisfied by a zero PES


def test_step_size_law_hysteresis():
    # docs/mfxlms.md (ours): mu = min(mu_ub, rho (V - V_d)) while adapting, 0 once V <= V_d,
    # restart above V_ub = mu_ub / rho + V_d = 2e-3 + 1e-3
    mu_ub, rho, v_d = 0.02, 10.0, 1e-3
    v_h = [1e-2, 2e-3, 9e-4, 2.5e-3, 3.1e-3, 2e-3]
    expected = [(0.02, True), (0.01, True), (0.0, False), (0.0, False), (0.02, True), (0.01, True)]
    adapting = True
    for v, (mu, state) in zip(v_h, expected, strict=True):
        got, adapting = variable_step_size(v, adapting, mu_ub, rho, v_d)
        assert got == pytest.approx(mu) and adapting is state


# ---------------------------------------------------------------------------------------- the compensator

def test_convergence_freeze_and_restart():
    # RRO of graham2006 at harmonics 1-59 reduced by > 90 % (rms amplitude; measured 91 % before and 93 %
    # after the switch); the step freezes near V_d (here 1.1 x the NRRO floor, from a run without RRO) and
    # restarts by itself when the RRO changes (the paper's automatic re-adaptation, its revolution 76)
    floor = np.var(simulate(None, 4, rro=0 * RRO, **LOW_NOISE).pes[N:])
    base = harmonic_rms(simulate(None, 12, **LOW_NOISE).pes[2 * N:])
    other = rro_profile(dataclasses.replace(PRESET.rro, seed=12), N)
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", v_d=1.1 * floor)
    pes, log, _, _ = simulate(comp, 80, switch=(40, other), **LOW_NOISE)
    adapting = np.array([x["adapting"] for x in log]).reshape(80, -1)[:, -1]
    assert harmonic_rms(pes[25 * N:40 * N]) < 0.1 * base
    assert harmonic_rms(pes[65 * N:], H) < 0.1 * harmonic_rms(simulate(None, 12, rro=other, **LOW_NOISE).pes[2 * N:])
    assert not adapting[35:40].any()  # frozen before the switch (V_h <= V_d)
    assert adapting[40:43].any()  # restarted by V_h > V_ub after the switch
    assert log[-1]["fault"] == ""


def test_v_h_window_and_restart_without_false_alarm():
    # V_h over M revolutions is the mean of ebar^2 over the last M N samples (moving window); with M = 8 the
    # RRO switch of test_convergence_freeze_and_restart still restarts the adaptation, the guard's growth test
    # (on each revolution's power, not on the slow V_h) raises no fault, and the new RRO is reduced > 90 %
    floor = np.var(simulate(None, 4, rro=0 * RRO, **LOW_NOISE).pes[N:])
    other = rro_profile(dataclasses.replace(PRESET.rro, seed=12), N)
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", v_d=1.1 * floor, v_h_revolutions=8)
    pes, log, _, aux = simulate(comp, 70, switch=(30, other), **LOW_NOISE)
    assert comp.v_h == pytest.approx(np.mean(aux[-8 * N:] ** 2), rel=1e-9)
    adapting = np.array([x["adapting"] for x in log]).reshape(70, -1)[:, -1]
    assert adapting[30:33].any() and all(x["fault"] == "" for x in log)
    assert harmonic_rms(pes[60 * N:]) < 0.1 * harmonic_rms(simulate(None, 12, rro=other, **LOW_NOISE).pes[2 * N:])


@pytest.mark.parametrize("algorithm", ["lms", "nlms", "rls"])
def test_baseline_algorithms_converge(algorithm):
    # the paper's baselines on the same filtered regressor (eq. 20 for RLS): > 90 % in 25 revolutions
    # (measured 97.4-97.6 %)
    base = harmonic_rms(simulate(None, 6).pes[N:])
    mu = {"lms": None, "nlms": 0.25, "rls": None}[algorithm]
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", algorithm=algorithm, mu_ub=mu,
                             forgetting=0.999)
    pes, log, _, _ = simulate(comp, 25, noise=0.002)
    assert harmonic_rms(pes[-5 * N:]) < 0.1 * base
    assert log[-1]["fault"] == ""


def test_staged_activation():
    # eq. (18): harmonics 31-59 adapt from revolution 3 only
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", groups=[("1-30", 0), ("31-59", 3)])
    _, log, thetas, _ = simulate(comp, 5, block=8)
    per_rev = N // 8
    late = np.r_[30:59, 89:118]
    assert np.all(thetas[3 * per_rev][late] == 0) and np.any(thetas[3 * per_rev + 2][late] != 0)
    assert log[0]["active_harmonics"] == 30 and log[-1]["active_harmonics"] == 59


def test_wrong_model_is_caught_before_divergence():
    # R_bar with +120 deg phase error at harmonics 40-59 (a measured-R model): unguarded, theta diverges
    # (PES 99x after 40 revolutions); guarded, the fault comes (measured: revolution 7) while every
    # revolution's PES rms is below the uncompensated one (measured max 0.76x)
    wrong = MODEL.process_sensitivity(H * PRESET.spin_hz) * np.where(H >= 40, np.exp(2j * np.pi / 3), 1.0)
    rms0 = np.std(simulate(None, 3, **LOW_NOISE).pes[N:])
    pes, _, _, _ = simulate(MfxLmsCompensator(INFO, 16, wrong, harmonics="1-59", guard=False), 40, **LOW_NOISE)
    assert np.std(pes[-N:]) > 10 * rms0
    comp = MfxLmsCompensator(INFO, 16, wrong, harmonics="1-59")
    pes, log, _, _ = simulate(comp, 40, **LOW_NOISE)
    faults = [i for i, x in enumerate(log) if x["fault"]]
    assert faults and faults[0] * 8 // N <= 10
    assert np.max(per_revolution(pes, np.std)[1:]) < rms0
    assert comp.frozen and comp.internals()["fault"]


def test_correct_model_raises_no_fault():
    # the guard's false-alarm side: a 2 % resonance-varied plant (the paper's uncertainty), always adapting
    nz = {"noise": PRESET.sensor_noise_track, "force": PRESET.force_noise}
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59")
    _, log, _, _ = simulate(comp, 40, drive=DriveModel.from_preset(PRESET, 2), **nz)
    assert log[-1]["fault"] == "" and not comp.frozen


def _poor_model(delay_s):
    """The nominal model with a wrong input delay (its controller is the drive's)."""
    plant = DriveModel.from_preset(dataclasses.replace(PRESET, input_delay_s=delay_s)).plant_realisation
    return DriveModel(PRESET, plant, MODEL.controller_realisation)


def test_identification_recovers_the_plant_phase():
    # eqs. (14)-(17): from a plant model 108 deg off at the top harmonics, 10 revolutions of identification
    # with the probe give 7.8 deg; low sensor noise (the equation-error ARX estimate is biased by it:
    # ~13 deg at 1e-3 track)
    comp = MfxLmsCompensator(INFO, 16, _poor_model(1.1e-4), harmonics="1-59", identification=True,
                             id_probe=2e-3, groups=[("1-30", 0), ("31-59", 0, True)])
    simulate(comp, 10, noise=3e-4, force=1e-5)
    f = H * PRESET.spin_hz
    before = np.degrees(np.abs(np.angle(_poor_model(1.1e-4).plant_response(f) / MODEL.plant_response(f))))
    after = np.degrees(np.abs(np.angle(comp.plant_estimate() / MODEL.plant_response(f))))
    assert before.max() > 90 and after.max() < 10


def test_initialisation_period_prevents_the_transient():
    # the paper: simultaneous adaptation from a poor model is unstable in early revolutions; an
    # initialisation period first. Model with > 90 deg error at harmonics 24-59 (input delay 160 us vs 10 us);
    # peak over revolutions 1-9 of those harmonics, measured 1.45x vs 0.89x of revolution 0
    poor = _poor_model(1.6e-4)
    f = H * PRESET.spin_hz
    bad = np.degrees(np.abs(np.angle(poor.process_sensitivity(f) / MODEL.process_sensitivity(f)))) > 90
    assert H[bad].min() == 24
    nz = {"noise": 0.001, "force": 1e-5}
    fast = 0.25 * MfxLmsCompensator(INFO, 16, poor, harmonics="1-59").step_bound  # twice the default step
    peaks = {}
    for init, groups in ((0, None), (10, [("1-23", 0), ("24-59", 0, True)])):
        comp = MfxLmsCompensator(INFO, 16, poor, harmonics="1-59", groups=groups, guard=False, mu_ub=fast,
                                 identification=True, id_init_revolutions=init, id_probe=5e-4)
        pes, _, _, _ = simulate(comp, 30, **nz)
        amp = per_revolution(pes, lambda r: harmonic_rms(r, H[bad]))
        peaks[init] = amp[1:10].max()
        assert amp[-5:].mean() < 0.4 * amp[0]  # both converge in the end (the identified model is good)
    assert peaks[0] > 1.4 * peaks[10]


@pytest.mark.parametrize("algorithm", ["mfxlms", "rls"])
def test_snapshot_restore(algorithm):
    # JSON round trip; restored into a compensator whose model differs (|R_bar| x 1.5, so another alpha),
    # the injection alpha theta (physical) is unchanged
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", algorithm=algorithm)
    simulate(comp, 3)
    state = json.loads(json.dumps(comp.snapshot()))
    twin = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", algorithm=algorithm)
    twin.restore(state)
    assert json.dumps(twin.snapshot()) == json.dumps(state)
    other = MfxLmsCompensator(INFO, 16, 1.5 * MODEL.process_sensitivity(H * PRESET.spin_hz), harmonics="1-59",
                              algorithm=algorithm)
    other.restore(state)
    u = comp.prime(3 * N).values
    assert np.abs(u).max() > 1e-4
    assert np.allclose(twin.prime(3 * N).values, u) and np.allclose(other.prime(3 * N).values, u)
    assert other.internals()["active_harmonics"] == 59


@pytest.mark.parametrize("kwargs, field", [
    ({"harmonics": "1-61"}, "harmonics"), ({"harmonics": [3, 3]}, "harmonics"),
    ({"mu_ub": 0.0}, "mu_ub"), ({"mu_ub": 1.0}, "mu_ub"), ({"rho": -1.0}, "rho"), ({"v_d": -1e-6}, "v_d"),
    ({"algorithm": "rls", "forgetting": 1.5}, "forgetting"), ({"algorithm": "x"}, "algorithm"),
    ({"update_block": 41}, "update_block"), ({"groups": [("50-70", 2)]}, "groups.harmonics"),
    ({"harmonics": "1-3", "step_weights": [1.0, 0.5]}, "step_weights"),
    ({"v_h_revolutions": 0}, "v_h_revolutions"),
    ({"harmonics": "1-3", "step_weights": [1.0, 0.0, 1.0]}, "step_weights"),
    ({"groups": [("1-10", 0, True)]}, "groups"),
])
def test_validation(kwargs, field):
    with pytest.raises(ParameterError) as err:
        MfxLmsCompensator(INFO, 16, MODEL, **kwargs)
    assert err.value.field == field


def test_parse_harmonics_and_measured_model():
    assert parse_harmonics("1-3,7", N).tolist() == [1, 2, 3, 7]
    r = MODEL.process_sensitivity(H * PRESET.spin_hz)
    measured = FrequencyResponse(H, r, N, PRESET.fs_hz, Channel.DAC)  # identification's R on the DAC
    for model in (dict(zip(H.tolist(), r, strict=True)), measured, r):
        assert np.allclose(MfxLmsCompensator(INFO, 16, model, harmonics="1-59").r_bar, r)
    for model in (r[:10], FrequencyResponse(H, r, N, PRESET.fs_hz, Channel.REF)):
        with pytest.raises(ParameterError):
            MfxLmsCompensator(INFO, 16, model, harmonics="1-59")


# ---------------------------------------------------------------------------------------- injection, weights

BPM = load_preset("shahsavari2014")
BPM_MODEL = DriveModel.from_preset(BPM)


def test_noise_shaped_quantise_is_the_error_feedback_recursion():
    # q = u + (1 - q^-1)^2 eps: against the recursion w = u - 2 eps1 + eps2, q = round(w) written out here;
    # on the grid, within 2 lsb, and through R of shahsavari2014 the noise is 0.13 % of track 3-sigma where
    # plain rounding gives 3.1 % (analytic: 3 * 100 * lsb * sqrt(mean |R|^2 / 12) = 3.12 %)
    lsb = drive_info(BPM).dac_lsb
    rng = np.random.default_rng(2)
    u = 0.02 * np.sin(0.37 * np.arange(12000)) + 0.004 * rng.standard_normal(12000)
    e1 = e2 = 0.0
    expected = np.empty(u.size)
    for i, x in enumerate(u):
        w = x - 2 * e1 + e2
        expected[i] = np.rint(w / lsb) * lsb
        e1, e2 = expected[i] - w, e1
    state, parts = SHAPING_START, []
    for i in range(0, u.size, 37):  # blocks of any length, state carried
        q, state = noise_shaped_quantise(u[i:i + 37], lsb, state)
        parts.append(q)
    q = np.concatenate(parts)
    assert np.array_equal(q, expected)
    assert np.abs(q - u).max() <= 2 * lsb and np.allclose(q / lsb, np.rint(q / lsb), atol=1e-9)
    r = process_sensitivity_system(BPM_MODEL)
    shaped = 300 * np.std(filter_columns(r, q - u)[2000:])
    plain = 300 * np.std(filter_columns(r, np.rint(u / lsb) * lsb - u)[2000:])
    assert plain == pytest.approx(3.12, rel=0.1) and shaped < 0.2


def test_injection_follows_theta_linearly():
    # within an emitted block theta goes linearly from the previous block's to the current one (eq. 5):
    # values are phi^T (theta0 + (i + 1)/n (theta1 - theta0)); noise shaping off for an exact comparison
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", noise_shaping=False)
    comp.prime(0)
    pes = 0.01 * np.sin(2 * np.pi * 3 * np.arange(64) / N)
    theta0 = comp.theta.copy()
    out = comp.process(0, pes[:16]).values
    phi = regressor_table(H, N)[16:32] * comp.alpha
    ramp = np.arange(1, 17) / 16
    assert np.allclose(out, phi @ theta0 + ramp * (phi @ (comp.theta - theta0)), rtol=1e-12, atol=1e-15)
    assert not np.allclose(comp.theta, theta0)


def test_answer_does_not_depend_on_the_calls():
    # the runtime merges contiguous PES batches into one call: sub-blocks sit on a fixed grid from engaging
    # (and end at revolution ends), so any partition of the same PES into whole batches (40) gives
    # bit-identical injections and theta
    pes = 0.01 * np.sin(2 * np.pi * np.arange(3 * N) * 7 / N) + 0.002 * np.random.default_rng(4).standard_normal(3 * N)
    results = []
    for cuts in ([0, 3 * N], [0, 40, 80, 120, 160, 200, 240, 280, 320, 3 * N], [0, 80, 200, 320, 3 * N]):
        comp = MfxLmsCompensator(INFO, 40, MODEL, harmonics="1-59")
        values = [comp.prime(0).values]
        values += [comp.process(a, pes[a:b]).values for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        results.append((np.concatenate(values), comp.theta.copy()))
    for u, theta in results[1:]:
        assert np.array_equal(u, results[0][0]) and np.array_equal(theta, results[0][1])


def test_high_harmonics_do_not_leak_to_low_frequency():
    # shahsavari2014, noise-free linear loop, harmonics 81-190 adapting from a cold start at the default step:
    # the PES never exceeds the uncompensated one (a staircase theta leaked into the low frequencies, where
    # R is ~1000x larger: 2.2x the uncompensated 3-sigma in the first revolution, measured on the drive)
    n = BPM.sectors
    rro = rro_profile(BPM.rro, n)
    base = simulate(None, 3, drive=BPM_MODEL, rro=rro, block=40).pes.reshape(-1, n)
    comp = MfxLmsCompensator(drive_info(BPM), 440, BPM_MODEL, harmonics="81-190")
    pes = simulate(comp, 8, drive=BPM_MODEL, rro=rro, block=40).pes.reshape(-1, n)
    high = np.arange(81, 191)
    assert np.max(np.std(pes, axis=1)) <= 1.01 * np.std(base[-1])
    amp = np.abs(np.fft.rfft(pes, axis=1) * 2 / n)[:, high]
    assert np.sqrt(np.sum(amp[-1] ** 2)) < 0.5 * np.sqrt(np.sum(amp[1] ** 2))  # and they converge


def test_step_weights_scale_the_update():
    # dtheta = mu W psi^T ebar: the first block's change with weights is the weights times the unweighted one
    w = np.linspace(0.2, 1.0, 59)
    plain = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59")
    weighted = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", step_weights=w)
    pes = 0.01 * np.cos(2 * np.pi * 5 * np.arange(16) / N + 0.3)
    for comp in (plain, weighted):
        comp.prime(0)
        comp.process(0, pes)
    assert np.allclose(weighted.theta, np.tile(w, 2) * plain.theta, rtol=1e-12)


def test_model_uncertainty_marks_the_uncertain_harmonics():
    # shahsavari2014, resonances within +-2 %: eps_h > 0.3 from the nominal model alone marks 48 of the 190
    # harmonics, among them every one where one of the first 10 uncertain plants has |R/R_bar - 1| > 0.3 (37;
    # 46 with all 49 plants, all marked too); the weights min(1, 1/eps) are 1 away from the resonances
    h = np.arange(1, 191)
    f = h * BPM.spin_hz
    eps = model_uncertainty(BPM_MODEL, h, BPM.spin_hz, BPM.plant_variation_pct)
    r0 = BPM_MODEL.process_sensitivity(f)
    true = np.max([np.abs(DriveModel.from_preset(BPM, i).process_sensitivity(f) / r0 - 1) for i in range(1, 11)],
                  axis=0)
    assert set(h[true > 0.3]) <= set(h[eps > 0.3]) and np.sum(eps > 0.3) <= 50
    w = robust_step_weights(BPM_MODEL, h, BPM.spin_hz, BPM.plant_variation_pct)
    assert np.all(w[eps <= 1] == 1) and np.allclose(w[eps > 1], 1 / eps[eps > 1])


def test_plot_figures(tmp_path):
    # the bench's figures from a small synthetic run (PNG files, no screen)
    rng = np.random.default_rng(0)
    revs, n, h = 12, 40, np.arange(1, 11)
    three = 2 + rng.random((3, revs))
    data = {"floor": np.full((3, revs), 2.0), "ours": three, "baseline": np.full(revs, 8.0), "switch": 6,
            "harmonics": h, "baseline_pes": rng.standard_normal((revs, n)), "ours_pes": rng.standard_normal((revs, n)),
            "floor_pes": rng.standard_normal((revs, n)), "theta": rng.standard_normal((revs, 20)),
            "step_size": rng.random(revs), "v_h": rng.random(revs) + 1, "v_d": 1.0, "v_ub": 2.0, "mu_ub": 1.0,
            "target": 1.15, "compare": {"lms": three[0], "mfxlms": three[1]},
            "phase_nominal": rng.standard_normal((3, h.size)), "phase_identified": rng.standard_normal((1, h.size))}
    files = plot_figures(tmp_path / "fig", data)
    assert [f.split("/")[-1] for f in files] == ["fig6_three_sigma.png", "fig7_spectrum.png", "fig8_phase_mismatch.png",
                                                 "fig9_compare.png", "fig11_parameters.png", "fig12_step_size.png"]
    assert all((tmp_path / "fig" / f.split("/")[-1]).stat().st_size > 5000 for f in files)


def _first_trip(guard, powers) -> int | None:
    return next((i for i, p in enumerate(powers) if guard.update(float(p)) is not None), None)


def test_growth_guard_ignores_noise_floor_scatter_and_catches_growth():
    from hil.algorithms.divergence import GrowthGuard

    rng = np.random.default_rng(0)
    # V_h at the noise floor: gamma(4) scatter (coefficient of variation 0.5, wider than the 0.35 the soak
    # showed on graham2006 with 60 harmonics), 20000 revolutions
    floor = 3.8e-4 * rng.gamma(4.0, 0.25, 20000)
    assert _first_trip(GrowthGuard(), floor) is None
    assert _first_trip(GrowthGuard(smoothing=1), floor) is not None  # the single-revolution rule it replaced
    # real divergence: x1.3 per revolution from the floor; 5 to fill the average, then 4x in ~6 more
    growing = np.concatenate([floor[:50], floor[50] * 1.3 ** np.arange(1, 40)])
    assert 50 <= _first_trip(GrowthGuard(), growing) <= 50 + 15
    # a disturbance change (x10 in one revolution, then stationary) is a jump, not growth
    jump = np.concatenate([floor[:50], 10 * floor[50:2000]])
    assert _first_trip(GrowthGuard(), jump) is None


@pytest.mark.parametrize("harmonics", [3, 40])
def test_phase_guard_trips_on_a_reversed_model_and_not_on_a_right_one(harmonics):
    """The observed change of the PES harmonics opposes the prediction -R_bar dU (true R = -R_bar): cos -> -1,
    tripped at the third revolution, the first with both regressions (lags 0 and 1) defined. With fewer
    harmonics than the pooling window (2 pool + 1 = 9) the window is clipped (it used to raise)."""
    from hil.algorithms.divergence import PhaseGuard

    def first_trip(sign):
        rng = np.random.default_rng(0)
        guard, u = PhaseGuard(harmonics, 3.0), np.zeros(harmonics, complex)
        r_bar = np.exp(1j * rng.uniform(0, 2 * np.pi, harmonics))
        for rev in range(30):
            u = u + (1 + 1j) + 0.1 * (rng.standard_normal(harmonics) + 1j * rng.standard_normal(harmonics))
            e = sign * r_bar * u + 0.01 * (rng.standard_normal(harmonics) + 1j * rng.standard_normal(harmonics))
            if (bad := guard.update(e, u, r_bar)) is not None:
                return rev, bad
        return None

    rev, (index, cos) = first_trip(+1.0)
    assert rev == 3 and 0 <= index < harmonics and cos < -0.99
    assert first_trip(-1.0) is None  # e = -R_bar u: the prediction holds


def test_phase_guard_judges_only_harmonics_standing_above_their_noise():
    """PES harmonics that are only noise, correlated from one revolution to the next (AR, 0.3), and an
    adaptation that follows the last two revolutions' noise: both regressions' changes oppose the prediction
    (cos ~ -0.9). Without the power test the guard tripped within 3-71 revolutions on each seed; now not in
    300, while the same with a repeatable part growing 5 % a revolution against the prediction still trips at
    once. The first is what a converged MFX-LMS on a noise-dominated random drive showed (t of -3.2 after 40
    revolutions at 1.01 x the floor, the commissioned R within 3 deg)."""
    from hil.algorithms.divergence import PhaseGuard

    def first_trip(growth, seed):
        h, rng, a = 20, np.random.default_rng(seed), 0.3
        guard, r_bar = PhaseGuard(h, 3.0), np.exp(1j * rng.uniform(0, 2 * np.pi, h))
        u, level = np.zeros(h, complex), 0.0
        noise = [np.zeros(h, complex)] * 2
        for rev in range(300):
            pred = 0.3 * (noise[-1] + noise[-2]) - 0.3 * level * r_bar  # -R_bar dU
            u = u - pred / r_bar
            noise.append(a * noise[-1] + np.sqrt(1 - a * a) * (rng.standard_normal(h) + 1j * rng.standard_normal(h)))
            level = level * growth + (growth > 1)
            if (bad := guard.update(noise[-1] + level * r_bar, u, r_bar)) is not None:
                return rev, bad
        return None

    for seed in (2, 3, 4):
        assert first_trip(1.0, seed) is None  # at the noise
        rev, (_, cos) = first_trip(1.05, seed)  # growing against the prediction
        assert rev <= 4 and cos < -0.5


def test_phase_guard_raises_no_false_alarm_on_harmonics_spanning_decades():
    """Pure-noise PES, amplitudes from 1 down to 1e-5 over 190 harmonics: no t-statistic below -3. Window sums
    taken as differences of running totals lost the small windows (t ~ 1e139): all 5 seeds tripped (review)."""
    from hil.algorithms.divergence import PhaseGuard

    h = 190
    scale = np.geomspace(1.0, 1e-5, h)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        guard, r_bar = PhaseGuard(h, 3.0), scale * np.exp(1j * rng.uniform(0, 2 * np.pi, h))
        for _ in range(40):
            u = rng.standard_normal(h) + 1j * rng.standard_normal(h)
            e = 0.1 * scale * (rng.standard_normal(h) + 1j * rng.standard_normal(h))  # noise, nothing to predict
            assert guard.update(e, u, r_bar) is None


def test_few_harmonics_run_with_the_guard_on_and_cancel_their_rro():
    """Four harmonics (fewer than the guard's 9-harmonic pool, which used to raise at revolution 3) on the linear
    loop with the exact model: the RRO at those harmonics reduced by > 90 %, as 1-59 are in
    test_convergence_freeze_and_restart, and no fault."""
    spectrum = np.fft.rfft(RRO)
    spectrum[5:] = 0.0
    rro = np.fft.irfft(spectrum, N)  # the preset's RRO at harmonics 1-4 only
    few = np.arange(1, 5)
    base = harmonic_rms(simulate(None, 12, rro=rro, **LOW_NOISE).pes[2 * N:], few)
    comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-4")
    run = simulate(comp, 40, rro=rro, **LOW_NOISE)
    assert harmonic_rms(run.pes[25 * N:], few) < 0.1 * base
    assert run.log[-1]["fault"] == "" and run.log[-1]["revolution"] == 40


@pytest.mark.parametrize("core", ["compiled", "numpy"])
def test_step_size_law_does_not_freeze_on_a_young_v_h_window(core):
    """A noise-dominated drive (RRO a tenth of the preset's, sensor noise 0.01 track) with ``V^d`` at the
    design's 0.95^2 of the floor's power: the first sub-blocks' ``V_h`` (8 samples) scatter below ``V^d`` and
    froze the law for good, since a frozen law restarts only above ``V_ub = mu_ub / rho + V^d``, which this
    PES never reaches (a random drive: MFX-LMS at its baseline, 1.13 x the floor). Until the window is full
    the law steps at ``max(0, mu)`` and the adaptation runs."""
    floor = float(np.mean(simulate(None, 40, rro=0 * RRO, noise=0.01, force=3e-5).pes[20 * N:] ** 2))
    for seed in (1, 2, 3):
        comp = MfxLmsCompensator(INFO, 16, MODEL, harmonics="1-59", v_d=0.95 ** 2 * floor, v_h_revolutions=8,
                                 mu_ub=0.005, rho=0.005 / floor, core=core)
        run = simulate(comp, 40, rro=0.1 * RRO, noise=0.01, force=3e-5, seed=seed)
        assert np.linalg.norm(comp.theta) > 0 and any(x["adapting"] for x in run.log[-N // 8:]), seed

"""Adaptive-repetitive compensator (Pérez-Arancibia, Tsao & Gibson 2008) in a linear perez2008 loop."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import scipy.signal

from firmware_sim.drive import drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms import registry
from hil.algorithms.arc import ArcCompensator, wiener_q
from hil.algorithms.dsp import ShapedQuantiser, noise_shaping_filter
from hil.algorithms.margins import loop_margins, margin_grid
from hil.algorithms.repetitive import Plant, plant_from_model
from hil.algorithms.repetitive_analysis import output_sensitivity
from hil.bench.truth import truth_model
from hil.core import Channel, ParameterError
from hil.model.response import FrequencyResponse
from tests.test_repetitive import expanded_k_o

FS = 9360.0
L = 10
PERIODS = (78, 134, 23)


@pytest.fixture(scope="module")
def preset():
    return load_preset("perez2008")


@pytest.fixture(scope="module")
def model(preset) -> DriveModel:
    return DriveModel.from_preset(preset)


@pytest.fixture(scope="module")
def info(preset):
    return drive_info(preset)


@pytest.fixture(scope="module")
def plant(model) -> Plant:
    return plant_from_model(model, L)


class LinearDrive:
    """The drive's loop without converters, ``pes = S d - R (u + force)``, in blocks of ``block``.

    Block form of the state-space recursion of plant and controller (independent of hil).
    """

    def __init__(self, model: DriveModel, block: int):
        ap, bp, cp = (np.asarray(x, float) for x in (model.plant.A, model.plant.B, model.plant.C))
        c = model.controller
        ac, bc, cc = (np.asarray(x, float) for x in (c.A, c.B, c.C))
        dc = float(np.asarray(c.D).ravel()[0])
        a = np.block([[ap - dc * bp @ cp, bp @ cc], [-bc @ cp, ac]])
        b = np.block([[dc * bp, bp], [bc, np.zeros_like(bc)]])  # inputs: d_out, plant-input offset
        cm = np.hstack([-cp, np.zeros((1, ac.shape[0]))])
        n = a.shape[0]
        powers = [np.eye(n)]
        for _ in range(block):
            powers.append(a @ powers[-1])
        self.obs = np.vstack([cm @ powers[i] for i in range(block)])  # pes from the state
        self.h = np.zeros((block, block, 2))  # pes from the inputs (direct term: d_out)
        for i in range(block):
            self.h[i, i] = [1.0, 0.0]
            for j in range(i):
                self.h[i, j] = (cm @ powers[i - 1 - j] @ b)[0]
        self.a_block = powers[block]
        self.ctrb = np.stack([powers[block - 1 - j] @ b for j in range(block)], axis=0)
        self.block, self.x = block, np.zeros(n)

    def step(self, d_out: np.ndarray, offset: np.ndarray) -> np.ndarray:
        inputs = np.column_stack([d_out, offset])
        pes = self.obs @ self.x + np.einsum("ijk,jk->i", self.h, inputs)
        self.x = self.a_block @ self.x + np.einsum("jnk,jk->n", self.ctrb, inputs)
        return pes


def run_loop(comp, model, d_out, force=None, theta_at=None):
    """Closed loop of the drive and ``comp`` (blocks of its look-ahead); returns (pes, injection)."""
    n, la = d_out.size, comp.lookahead
    drive = LinearDrive(model, la)
    force = np.zeros(n) if force is None else force
    u = np.zeros(n + 2 * la)
    pes = np.zeros(n)
    comp.prime(0)
    for k in range(0, n, la):
        if theta_at is not None:
            comp.theta = theta_at(k)
        pes[k:k + la] = drive.step(d_out[k:k + la], u[k:k + la] + force[k:k + la])
        inj = comp.process(k, pes[k:k + la])
        assert inj.channel is Channel.DAC and inj.first_sample == k + la and inj.values.size == la
        u[k + la:k + 2 * la] = inj.values
    return pes, u[:n]


def amplitudes(signal, freqs, t):
    """Least-squares amplitude and phase (complex) of sinusoids at ``freqs``."""
    basis = np.column_stack([f(2 * np.pi * fr * t) for fr in freqs for f in (np.cos, np.sin)])
    c = np.linalg.lstsq(basis, signal, rcond=None)[0]
    return c[0::2] - 1j * c[1::2]


def test_closed_loop_attenuates_periodic_disturbances(model, info):
    # 120 Hz (N = 78), 69.8507 Hz (N = 134), 406.9565 Hz (N = 23) at the output, perez2008 amplitudes
    n = 56160
    t = np.arange(n) / FS
    freqs = np.array([FS / 78, FS / 134, FS / 23])
    amps = np.array([0.02, 0.05, 0.005])
    d_out = sum(a * np.sin(2 * np.pi * f * t + 0.3) for a, f in zip(amps, freqs, strict=True))
    comp = ArcCompensator(info, L, model, periods=PERIODS, shaping=None)
    pes, _ = run_loop(comp, model, d_out)
    base = amps * np.abs(model.sensitivity(freqs))  # amplitude in the PES without compensation
    win = 9360
    rel = np.array([np.abs(amplitudes(pes[s:s + win], freqs, t[s:s + win])) / base
                    for s in range(0, n, win)])
    db = 20 * np.log10(rel)
    assert np.all(db[-1] < [-50.0, -25.0, -60.0])  # measured -59.3, -29.3, -65.5 dB after 6 s
    # decay per window: a harmonic's mode of R_k decays by (1 - gamma W |G-|^2) per period P (eq. 15
    # with the learning weight); the paper's W = 1 gave -3.3 and -0.65 dB per second here
    d = comp.design
    th = 2 * np.pi * freqs / FS
    g = np.array([s.learning_gain(np.abs(d.g_minus_response(th[i:i + 1])) ** 2, th[i:i + 1])[0]
                  for i, s in enumerate(d.stages)])
    theory = 20 * np.log10(1 - g) * win / np.array([s.delay for s in d.stages])
    slope = np.diff(db[1:, :2], axis=0).mean(axis=0)
    assert slope == pytest.approx(theory[:2], rel=0.08)  # measured -10.9 and -5.3 dB per second
    assert np.all(slope < [-10.0, -5.0])


def test_fixed_q_sensitivity_matches_simulation(model, info, plant):
    # eq. (29): with G_hat = G the loop from w = S d to the PES is zeta = 1 - G K(Q), K(Q) = K_o + Q D
    comp = ArcCompensator(info, L, plant, periods=PERIODS, n_q=16, shaping=None)
    rng = np.random.default_rng(4)
    theta = rng.standard_normal(17)
    k_max = np.max(np.abs(comp.design.k_o(np.linspace(0, np.pi, 4097))))
    comp.theta = 0.5 * k_max * theta / np.linalg.norm(theta)
    n, f = 28080, np.array([1000.0, 1850.0])
    t = np.arange(n) / FS
    d_out = 0.01 * np.sin(2 * np.pi * f[0] * t) + 0.01 * np.cos(2 * np.pi * f[1] * t)
    pes, _ = run_loop(comp, model, d_out)
    last = slice(n - 9360, n)
    measured = amplitudes(pes[last], f, t[last]) / (amplitudes(d_out[last], f, t[last]) * model.sensitivity(f))
    expected = output_sensitivity(comp.design, f, q_response=comp.q_response(f))
    zeta_o = output_sensitivity(comp.design, f)
    assert np.abs(measured - expected) == pytest.approx([0, 0], abs=2e-3 * np.max(np.abs(expected)))
    assert np.min(np.abs(expected - zeta_o)) > 0.05  # Q really changes the loop here


def test_feedback_form_equals_expanded_controller(plant, info):
    # v = -K w_hat, w_hat = y - G_hat v (eqs. 8, 25) with K = K_o + Q D multiplied out into one
    # direct-form filter (the closed form -K/(1 - K G_hat) itself is numerically unusable at this
    # order: its denominator R_o D is a cancellation), against the block structure.
    # The map PES -> v has the poles of 1/((R_o - G_hat Q) D): stable while |G_hat Q| < min |R_o|
    # (Rouche; min |R_o| >= 1/8 here), hence a small Q
    comp = ArcCompensator(info, L, plant, periods=PERIODS, n_q=5, shaping=None)
    comp.theta = 1e-3 * np.array([0.05, -0.02, 0.01, 0.0, 0.03, -0.01])
    nk, dk = expanded_k_o(comp.design, plant)
    dpoly = np.array([1.0])
    for s in comp.design.stages:  # D = prod (1 - q z^-P) as a causal polynomial
        stage = np.zeros(s.delay + s.q.size // 2 + 1)
        stage[0] = 1.0
        stage[s.q_lag:] -= s.q
        dpoly = np.convolve(dpoly, stage)
    extra = np.convolve(np.convolve(comp.theta, dpoly), dk)
    num = np.zeros(max(nk.size, extra.size))
    num[:nk.size] += nk
    num[:extra.size] += extra  # K = (N_k + Q D D_k) / D_k
    ng = np.concatenate([np.zeros(plant.delay), plant.gain * np.real(np.poly(plant.zeros))])
    dg = np.real(np.poly(plant.poles))
    n = 400
    y = np.zeros(n)
    y[0] = 1.0
    w, kw, gv, v = (np.zeros(n) for _ in range(4))

    def direct(b, a, x, out, k):  # out_k of b/a applied to x, a[0] = 1
        past = slice(max(0, k - b.size + 1), k + 1)
        acc = b[:k + 1][::-1][-(past.stop - past.start):] @ x[past] if k < b.size else b[::-1] @ x[k - b.size + 1:k + 1]
        m = min(a.size - 1, k)
        return acc - (a[1:m + 1] @ out[k - m:k][::-1] if m else 0.0)

    for k in range(n):
        gv[k] = direct(ng, dg, v, gv, k)
        w[k] = y[k] - gv[k]
        kw[k] = direct(num, dk, w, kw, k)
        v[k] = -kw[k]
    comp.prime(0)
    got = np.concatenate([comp.process(k, y[k:k + 7]).values for k in range(0, n, 7)])[:n]
    assert np.max(np.abs(got - v)) < 1e-9 * np.max(np.abs(v))
    comp.theta[:] = 0.0
    comp.prime(0)
    without_q = np.concatenate([comp.process(k, y[k:k + 7]).values for k in range(0, n, 7)])[:n]
    assert np.max(np.abs(without_q - v)) > 1e-3 * np.max(np.abs(v))  # Q is visible in v


def test_wiener_error_is_the_pes(model, info):
    # our reading of eq. (28): with G_hat = G the a priori error R_o D w_hat - theta . (G_hat D w_hat)_window
    # is the PES itself when theta does not move. On the numpy reference, whose filter update a spy can see (the
    # compiled block updates inside numba; it is held to the reference below)
    comp = ArcCompensator(info, L, model, periods=PERIODS, adapt="lms", n_q=16, shaping=None, core="numpy")
    theta = np.random.default_rng(2).standard_normal(17)
    comp.theta = comp.filter.weights[:] = 3e-3 * theta / np.linalg.norm(theta)
    errors = []

    def spy(regressor, error, step_size=None):
        errors.append(np.array(error))
        return np.zeros(17)

    comp.filter.update = spy
    d_out = 0.01 * np.random.default_rng(3).standard_normal(4000)
    pes, _ = run_loop(comp, model, d_out)
    assert np.max(np.abs(np.concatenate(errors) - pes)) < 1e-12 * np.max(np.abs(pes)) + 1e-15


@pytest.mark.parametrize("adapt", ["lms", "qrrls"])
def test_adaptive_q_stays_in_its_bounds(model, info, adapt):
    kwargs = dict(step_size=1.0) if adapt == "lms" else dict(delta=1e3, forgetting=0.99, margin_weight=0.0)
    comp = ArcCompensator(info, L, model, periods=PERIODS, adapt=adapt, n_q=32, q_bound=0.02,
                          model_error=0.5, **kwargs)
    rng = np.random.default_rng(5)
    d_out = scipy.signal.lfilter([0.1], [1, -0.9], 0.02 * rng.standard_normal(4680))
    comp.prime(0)
    drive = LinearDrive(model, L)
    u = np.zeros(d_out.size + 2 * L)
    grid = np.unique(np.concatenate([np.linspace(1.0, FS / 2, 5000)] + [x[:40] for x in comp.design.notch_hz()]))
    norms, t_peaks = [], []
    for k in range(0, d_out.size, L):
        pes = drive.step(d_out[k:k + L], u[k:k + L])
        u[k + L:k + 2 * L] = comp.process(k, pes).values
        norms.append(np.linalg.norm(comp.theta))
        if k % (25 * L) == 0:
            # eq. (31) with |G - G_hat| <= 0.5 |G_hat|: |G_hat K(Q)| = |1 - zeta_K(Q)| <= 2, here on an
            # independent grid with the notches' neighbourhoods
            t_peaks.append(np.max(np.abs(1 - output_sensitivity(comp.design, grid, q_response=comp.q_response(grid)))))
    assert max(norms) <= 0.02 * (1 + 1e-12)  # the coefficient ball
    assert max(t_peaks) <= 2.0 * 1.03  # the guard's grid: 1025 points of [0, pi]
    assert max(t_peaks) > 1.5 or max(norms) > 0.019  # one of the bounds was reached
    assert comp.internals()["t_peak"] <= 2.0 * (1 + 1e-9)


def test_any_bounded_q_keeps_the_loop_stable(model, info, plant):
    # with G_hat = G, y - y(Q = 0) = -G_hat (Q D w) for any time-varying Q: bounded by
    # ||R||_1 max ||theta_k||_1 ||D||_1 max |w| (l1 norms of impulse responses)
    n_q, n = 64, 14040
    comp = ArcCompensator(info, L, plant, periods=PERIODS, n_q=n_q, shaping=None)
    beta = np.max(np.abs(comp.design.k_o(np.linspace(0, np.pi, 4097))))
    rng = np.random.default_rng(6)
    d_out = 0.02 * rng.standard_normal(n)
    pes0, _ = run_loop(ArcCompensator(info, L, plant, periods=PERIODS, n_q=n_q, shaping=None), model, d_out)

    def theta_at(k):
        th = rng.standard_normal(n_q + 1)
        return beta * th / np.linalg.norm(th)  # on the sphere ||theta||_2 = q_bound, new every block

    pes, _ = run_loop(comp, model, d_out, theta_at=theta_at)
    drive = LinearDrive(model, L)
    impulse = np.zeros(20000)
    impulse[0] = 1.0
    r_l1 = np.sum(np.abs(np.concatenate([drive.step(np.zeros(L), impulse[k:k + L])
                                         for k in range(0, impulse.size, L)])))
    drive_w = LinearDrive(model, L)
    w = np.concatenate([drive_w.step(d_out[k:k + L], np.zeros(L)) for k in range(0, n, L)])  # S d
    d_l1 = np.prod([1 + np.sum(np.abs(s.q)) for s in comp.design.stages])
    bound = r_l1 * np.sqrt(n_q + 1) * beta * d_l1 * np.max(np.abs(w))
    diff = np.abs(pes - pes0)
    assert np.max(diff) < bound
    assert np.max(diff[-n // 4:]) < 2 * np.max(diff[: n // 4])  # no growth
    assert np.max(diff) > 1e-3 * bound  # Q did act


def test_blocks_gap_snapshot_restore(plant, info):
    rng = np.random.default_rng(7)
    y = 0.01 * rng.standard_normal(300)
    comp = ArcCompensator(info, L, plant, periods=PERIODS, adapt="qrrls", n_q=8)
    comp.theta = 2e-4 * rng.standard_normal(9)  # inside the bound (31) with model_error 0.2
    comp.freeze()
    state = json.loads(json.dumps(comp.snapshot()))
    outputs = []
    for block in (1, 7, 50):
        comp.prime(0)
        outputs.append(np.concatenate([comp.process(k, y[k:k + block]).values for k in range(0, y.size, block)]))
    assert np.max(np.abs(outputs[1] - outputs[0])) < 1e-15 and np.max(np.abs(outputs[2] - outputs[0])) < 1e-15
    other = ArcCompensator(info, L, plant, periods=PERIODS, adapt="qrrls", n_q=8)
    other.restore(state)
    assert np.array_equal(other.theta, comp.theta)
    other.freeze()
    assert np.array_equal(other.process(0, y).values, outputs[0])
    # a gap restarts the signal buffers (theta kept): same as a fresh start at the new sample
    comp.process(300, y[:40])
    after_gap = comp.process(1000, y).values
    other.prime(1000)
    assert np.array_equal(after_gap, other.process(1000, y).values)
    with pytest.raises(ParameterError) as err:
        ArcCompensator(info, L, plant, periods=(78, 134), n_q=8).restore(state)
    assert err.value.field == "state.periods"
    assert all(isinstance(v, (int, float)) for v in comp.internals().values())


def test_clipping_and_saturation_reports(model, info, plant):
    small = replace(info, dac_full_scale=1e-3)
    comp = ArcCompensator(small, L, plant, periods=PERIODS, n_q=4)
    n = 9360
    t = np.arange(n) / FS
    d_out = 0.5 * np.sin(2 * np.pi * FS / 23 * t)  # the notch needs about 3 mA of injection
    pes, u = run_loop(comp, model, d_out)
    assert np.max(np.abs(u)) <= 1e-3 and comp.internals()["clipped"] > 100
    # the estimator sees the clipped injection: w_hat stays S d, the loop stays bounded
    assert np.max(np.abs(pes[-2000:])) < 1.1 * np.max(np.abs(pes[:2000]))
    comp.theta = np.full(5, 1e-5)  # inside the bound (31)
    comp.report_saturation(3)
    assert comp.internals()["saturations"] == 3 and comp.theta == pytest.approx(np.full(5, 5e-6))


def test_plant_from_measured_response(model, info):
    # the identification's measured R at the 39 harmonics (here exact) -> SK fit of order 10 -> design
    f = np.arange(1, 40) * 120.0
    response = FrequencyResponse(np.arange(1, 40), model.process_sensitivity(f), 78, FS, Channel.DAC)
    comp = ArcCompensator(info, L, json.loads(json.dumps(response.to_dict())), periods=PERIODS)
    # the rotation period notches every harmonic, the narrow q of the others their fundamental only
    notches = np.concatenate([x[:3] if s.period == 78 else x[:1]
                              for s, x in zip(comp.design.stages, comp.design.notch_hz(), strict=True)])
    truth = -model.process_sensitivity(notches) * np.exp(-2j * np.pi * notches / FS * L)
    # notch depth about (1 - q)/(gamma W |G-|^2): 5.7e-5 / 0.0094 at 69.85 Hz (measured 6.2e-3)
    assert np.max(np.abs(output_sensitivity(comp.design, notches, plant_response=truth))) < 1e-2
    with pytest.raises(ParameterError) as err:
        ArcCompensator(info, L, replace(response, channel=Channel.REF), periods=PERIODS)
    assert err.value.field == "plant.channel"


def test_bad_parameters(plant, info, model):
    cases = [
        (dict(n_q=-1), "n_q", -1),
        (dict(adapt="rls"), "adapt", "rls"),
        (dict(adapt="lms", step_size=2.5), "step_size", 2.5),
        (dict(adapt="qrrls", forgetting=1.5), "forgetting", 1.5),
        (dict(periods=(78, 1)), "periods[1]", 1),
        (dict(gammas=[1e-3, 0.0, 1e-3]), "gammas[1]", 0.0),
        (dict(q_bound=-1.0), "q_bound", -1.0),
        (dict(model_error=1.0), "model_error", 1.0),
        (dict(shaping=9), "shaping", 9),
        (dict(rows_per_update=0), "rows_per_update", 0),
        (dict(adapt="qrrls", margin_band_hz=(2000.0, 1000.0)), "margin_band_hz", (2000.0, 1000.0)),
        (dict(learning_gain=[0.02, 1.5, 0.02]), "learning_gain", [0.02, 1.5, 0.02]),
    ]
    for kwargs, field, value in cases:
        kwargs = {"periods": PERIODS} | kwargs
        with pytest.raises(ParameterError) as err:
            ArcCompensator(info, L, plant, **kwargs)
        assert err.value.field == field and err.value.value == value
    with pytest.raises(ParameterError) as err:
        ArcCompensator(info, 20, plant)
    assert err.value.field == "plant.lookahead"
    with pytest.raises(ParameterError) as err:
        ArcCompensator(info, L, plant, periods=PERIODS).process(0, np.array([0.0, np.nan]))
    assert err.value.field == "pes"
    with pytest.raises(ParameterError) as err:  # an unstable G_hat
        Plant(plant.zeros, np.append(plant.poles, -1.01), plant.gain, plant.delay, L, FS)
    assert err.value.field == "plant.poles"


@pytest.mark.parametrize("lookahead", [5, 10, 80])
def test_default_designs_keep_the_papers_margins(model, info, lookahead):
    # Pérez-Arancibia et al., Sec. V-B: MGM > 1.48 dB and |MPM| > 29.5 deg for every LTI design
    for periods in ((78,), (78, 134), (78, 134, 23)):
        design = ArcCompensator(info, lookahead, model, periods=periods).design
        m = loop_margins(design, model, margin_grid(design, 4000, 16))  # default grid: within 0.1 deg
        assert abs(m.gain_db) > 1.48 and abs(m.phase_deg) > 29.5, (lookahead, periods)  # measured >= 6.7 / 30.7


def test_shaped_quantiser(model, info, plant):
    # the injections perez2008 needs (tens of uA) against the wire's DAC step of 244 uA
    lsb = info.dac_lsb
    n = 60000
    v = 1e-5 * np.sin(2 * np.pi * 120 / FS * np.arange(n)) + 5e-6 * np.random.default_rng(8).standard_normal(n)
    assert np.all(ShapedQuantiser(lsb, np.ones(1), info.dac_full_scale).step(v) == 0)  # plain rounding loses v
    f_lo = noise_shaping_filter(plant, 1)
    w = np.abs(model.process_sensitivity(np.linspace(0.01, FS / 2, 20001))) ** 2
    th = np.linspace(0.01, FS / 2, 20001) * 2 * np.pi / FS
    assert f_lo[1] == pytest.approx(-np.mean(w * np.cos(th)) / np.mean(w), rel=1e-3)  # Levinson, order 1
    shaping = noise_shaping_filter(plant, 3)
    quantiser = ShapedQuantiser(lsb, shaping, info.dac_full_scale)
    y = np.concatenate([quantiser.step(v[k:k + 7]) for k in range(0, n, 7)])
    counts = y / lsb
    assert np.max(np.abs(counts - np.round(counts))) < 1e-9 and np.max(np.abs(y)) < 10 * lsb  # on the grid
    e = scipy.signal.lfilter([1.0], shaping, y - v)  # y = v + F e: the rounding error itself is bounded
    assert np.max(np.abs(e)) <= lsb * (1 + 1e-9)
    # the error through R (the drive's exact one): 0.33 % of track 3-sigma (measured), against 2.76 %
    # for white rounding noise of variance lsb^2/12
    f, psd = scipy.signal.welch(y - v, fs=FS, nperseg=4096)
    shaped = 300 * np.sqrt(np.trapezoid(np.abs(model.process_sensitivity(np.maximum(f, 0.1))) ** 2 * psd, f))
    white = 300 * np.sqrt(np.mean(w) * lsb ** 2 / 12)
    assert shaped < 0.4 and white == pytest.approx(2.76, abs=0.01)


def noise_spectrum(model, sensor=0.0026, force=6.5e-5, corner_hz=1500.0):
    """``w = S n_s - R n_f``: white sensor noise, first-order coloured force (as ``coloured_force``).

    Tabulated once on 8192 frequencies (S and R are smooth on that scale) and interpolated.
    """
    a = np.exp(-2 * np.pi * corner_hz / FS)
    grid = np.linspace(0.01, FS / 2, 8193)  # not 0: the plant has poles at z = 1
    g, c = model.plant_response(grid), model.controller_response(grid)
    colour = (1 - a * a) / np.abs(1 - a * np.exp(-2j * np.pi * grid / FS)) ** 2
    table = (sensor ** 2 + np.abs(g) ** 2 * force ** 2 * colour) / np.abs(1 + g * c) ** 2

    def spectrum(f):
        return np.interp(f, grid, table)

    return spectrum


def coloured_force(n, seed, force=6.5e-5, corner_hz=1500.0):
    a = np.exp(-2 * np.pi * corner_hz / FS)
    rng = np.random.default_rng(seed)
    return (0.0026 * rng.standard_normal(n),
            scipy.signal.lfilter([np.sqrt(1 - a * a)], [1, -a], force * rng.standard_normal(n)))


def predicted_variance(design, q_response, spectrum):
    """``E y^2`` of ``zeta_K(Q) w`` on a grid (eq. 29 with G_hat = G), independently of wiener_q."""
    f = (np.arange(16384) + 0.5) * FS / 32768
    return float(np.mean(np.abs(output_sensitivity(design, f, q_response=q_response(f))) ** 2 * spectrum(f)))


@pytest.fixture(scope="module")
def short(model):
    """Look-ahead 5 (one batch): the noise is still predictable enough for Q to matter."""
    return plant_from_model(model, 5)


def test_wiener_q_in_the_loop(model, info, short):
    spectrum = noise_spectrum(model)
    comp = ArcCompensator(info, 5, short, periods=PERIODS, n_q=64, shaping=None)
    theta, var = wiener_q(comp.design, spectrum, 64)
    none = predicted_variance(comp.design, lambda f: 0 * f, spectrum)
    comp.theta = theta
    assert predicted_variance(comp.design, comp.q_response, spectrum) == pytest.approx(var, rel=1e-3)
    assert var < 0.92 * none  # 3.647 against 3.855 % of track 3-sigma (this noise model)
    d_out, force = coloured_force(28080, 9)
    pes, _ = run_loop(comp, model, d_out, force)
    assert np.var(pes[4680:]) == pytest.approx(var, rel=0.06)  # the simulated loop agrees (measured +1.7 %)


@pytest.mark.parametrize("margin_weight", [0.0, 0.15])
def test_qrrls_learns_the_wiener_q(model, info, short, margin_weight):
    spectrum = noise_spectrum(model)
    comp = ArcCompensator(info, 5, short, periods=PERIODS, adapt="qrrls", n_q=64, shaping=None,
                          margin_weight=margin_weight)
    _, best = wiener_q(comp.design, spectrum, 64)
    d_out, force = coloured_force(14040, 10)
    run_loop(comp, model, d_out, force)
    got = predicted_variance(comp.design, comp.q_response, spectrum)
    grid = margin_grid(comp.design, 4000, 16)  # the default grid gives the same phase margin within 0.01 deg
    pm = loop_margins(comp.design, model, grid, comp.q_response(grid)).phase_deg
    if margin_weight == 0:  # eq. (28) alone: within 1 % (in 3-sigma) of the Wiener Q after 1.5 s
        assert np.sqrt(got / best) < 1.01 and pm < 27.0  # the waterbed costs phase margin (measured 22.6 deg)
    else:  # the penalty keeps the phase margin of Q = 0 (31.1 deg) above the paper's 29.5 deg
        assert pm > 29.5 and np.sqrt(got / best) < 1.04  # measured 30.6 deg, 1.030


def _counted(step, calls: list):
    def counted():
        calls.append(1)
        return step()
    return counted


def test_margin_guard_runs_one_unit_per_sixteen_samples_whatever_the_block(model, info, short, monkeypatch):
    """An admission's units are spread over the samples (GUARD_UNIT_SAMPLES), not run per block or per revolution:
    a real-time loop's 5-sample block carries at most one (50-100 us), a 160-sample lockstep block ten."""
    from hil.algorithms.arc import GUARD_UNIT_SAMPLES as UNIT

    assert UNIT == 16
    pes = 0.02 * np.random.default_rng(11).standard_normal(4680)  # open loop: the guard's schedule only
    for block in (5, 160):
        comp = ArcCompensator(info, 5, short, periods=PERIODS, adapt="qrrls", n_q=64, shaping=None,
                              margin_models=[model], margin_check_revolutions=1)
        steps, per_call = [], []
        monkeypatch.setattr(comp.guard, "step", _counted(comp.guard.step, steps))
        comp.prime(0)
        for k in range(0, pes.size, block):
            before = len(steps)
            comp.process(k, pes[k:k + block])
            per_call.append(len(steps) - before)
        assert max(per_call) == -(-block // UNIT), block  # ceil: 1 per 5-sample block, 10 per 160
        # every unit from the block in which the first revolution ends (the first admission starts there, each
        # next one as the last ends: margin_check_revolutions=1 has passed by then): 288 of 292, and 292
        end = -(-info.sectors // block) * block
        assert len(steps) == pes.size // UNIT - (end - block) // UNIT, block


def test_margin_guard_keeps_the_floor_while_q_adapts(model, info, short):
    """Unpenalised, the adapted Q costs phase margin (22.6 deg above); guarded it stays above the paper's 29.5."""
    spectrum = noise_spectrum(model)
    comp = ArcCompensator(info, 5, short, periods=PERIODS, adapt="qrrls", n_q=64, shaping=None,
                          margin_weight=0.0, margin_models=[model], margin_floor=(1.48, 29.5),
                          margin_check_revolutions=4)
    none = predicted_variance(comp.design, lambda f: 0 * f, spectrum)
    d_out, force = coloured_force(14040, 10)
    run_loop(comp, model, d_out, force)
    pm = loop_margins(comp.design, model, q_response=comp.q_response(margin_grid(comp.design))).phase_deg
    assert 29.5 < abs(pm) < 30.5  # held at the floor (loop_margins: an independent evaluation)
    assert comp.guard.limited > 0 and comp.internals()["worst_phase_margin_deg"] == pytest.approx(abs(pm), abs=1e-6)
    # Q still helps where the floor allows it (measured: 3-sigma below Q = 0's)
    assert predicted_variance(comp.design, comp.q_response, spectrum) < 0.98 * none


def test_margin_guard_refuses_a_design_below_the_floor_naming_the_drives_own_margins(model, info, short):
    with pytest.raises(ParameterError, match="drive's own loop is below the floor") as err:
        ArcCompensator(info, 5, short, periods=PERIODS, margin_models=[model], margin_floor=(1.48, 40.0),
                       learning_gain=[0.02, 0.05, 0.05])  # the auto gains, not lowered when given
    # the drive alone: 33.9 deg (test_repetitive.test_margins); the design with Q = 0: 31.07 deg (README)
    assert "'drive_own_phase_margin_deg': 33.9" in str(err.value)
    assert "'phase_margin_deg': 31.07" in str(err.value)


def test_auto_learning_gains_back_off_until_the_margins_meet_the_floor():
    """untuned-c at its default look-ahead: the auto gains leave 28.46 deg, a quarter of them 29.57 deg."""
    truth = truth_model("untuned-c")
    info = truth.info
    comp = registry.build("arc", info, info.sectors, {}, truth)
    assert comp.learning_gain_scale == 0.25 and comp.rotation_q_half_span == 0
    own = DriveModel.from_preset(load_preset("untuned-c"))  # the emulator's exact loop: an independent check
    assert abs(loop_margins(comp.design, own).phase_deg) == pytest.approx(29.57, abs=0.02)
    with pytest.raises(ParameterError, match="phase_margin_deg': 28.46"):  # the operator's own gains: refused
        registry.build("arc", info, info.sectors, {"learning_gain": [0.02, 0.05, 0.05]}, truth)


def test_auto_design_narrows_the_rotation_q_when_lower_gains_are_not_enough():
    """untuned-a's exact model with a 31 deg floor: every gain-only rung stays below it (30.13 deg at 1/2, the
    best), a Hann q0 of half-span 8 at a quarter gain gives 31.30 deg; 31.5 deg is beyond the drive's own 31.65
    deg less what any plug-in costs, so it is refused with the rungs it tried."""
    truth = truth_model("untuned-a")
    info = truth.info
    comp = registry.build("arc", info, info.sectors, {"margin_floor": [1.48, 31.0]}, truth)
    assert (comp.learning_gain_scale, comp.rotation_q_half_span) == (0.25, 8)
    exact = DriveModel.from_preset(load_preset("untuned-a"))  # an independent evaluation of the same margins
    assert abs(loop_margins(comp.design, exact).phase_deg) == pytest.approx(31.30, abs=0.02)
    with pytest.raises(ParameterError, match="tried 8 ways"):
        registry.build("arc", info, info.sectors, {"margin_floor": [1.48, 31.5]}, truth)


def _injections(comp, pes, blocks):
    comp.prime(0)
    out, i = [], 0
    for b in blocks:
        out.append(comp.process(i, pes[i:i + b]).values)
        i += b
    return np.concatenate(out)


@pytest.mark.parametrize("adapt", ["none", "lms"])
def test_compiled_signal_path_equals_the_numpy_reference(info, short, adapt):
    """The compiled signal path (hil.algorithms.arc_core) against the reference (repetitive_filters): the
    estimator, K_o, D, K(Q) with a fixed non-zero Q, and with NLMS the regressor, error and updates; blocks of
    1-40 samples, unrounded output (the wire's rounding could turn a 1e-15 difference into one step)."""
    rng = np.random.default_rng(5)
    pes = 0.02 * rng.standard_normal(6000)
    blocks = rng.integers(1, 41, 400)
    blocks = blocks[np.cumsum(blocks) <= pes.size]
    theta = 1e-3 * rng.standard_normal(17)
    outs = []
    for core in ("numpy", "compiled"):
        comp = ArcCompensator(info, 5, short, periods=PERIODS, adapt=adapt, n_q=16, shaping=None, core=core)
        comp.theta = theta.copy()
        outs.append((_injections(comp, pes, blocks), comp.theta, comp._w_power))
    (ref, ref_theta, ref_w), (got, got_theta, got_w) = outs
    peak = np.max(np.abs(ref))
    assert peak > 1e-3  # the comparison is not of zeros
    assert np.max(np.abs(got - ref)) < 1e-11 * peak  # measured 8e-15 (none), 2e-13 (NLMS)
    assert np.max(np.abs(got_theta - ref_theta)) < 1e-11 * np.max(np.abs(ref_theta))
    assert got_w == pytest.approx(ref_w, rel=1e-12)


def test_compiled_core_equals_the_numpy_reference_as_closely_as_its_conditioning_allows(info, short):
    """With inverse QR-RLS (N_Q = 64) the compiled compensator against the numpy one. The regressor
    G_hat D w_hat is so coloured that the weights' poorly excited directions carry any rounding on: the
    reference itself moves by 1.7e-5 of its peak when its PES is perturbed by 1e-15 (relative), so that
    spread, measured here, is the yardstick (the compiled one differed by 3.5e-5, about twice it)."""
    rng = np.random.default_rng(11)
    pes = 0.02 * rng.standard_normal(4000)
    blocks = [40] * 100

    def run(core, p):
        comp = ArcCompensator(info, 5, short, periods=PERIODS, adapt="qrrls", n_q=64, shaping=None, core=core)
        return _injections(comp, p, blocks), comp.theta

    ref, ref_theta = run("numpy", pes)
    spread = np.max(np.abs(run("numpy", pes * (1 + 1e-15 * rng.standard_normal(pes.size)))[0] - ref))
    got, got_theta = run("compiled", pes)
    peak = np.max(np.abs(ref))
    assert peak > 1e-4  # Q adapted: the comparison is not of zeros
    assert 0 < spread < 1e-3 * peak
    assert np.max(np.abs(got - ref)) < 10 * spread
    assert np.max(np.abs(got_theta - ref_theta)) < 1e-3 * np.max(np.abs(ref_theta))


def _shaped_reference(v, dither, c, past, lsb, top):
    """The test's oracle: ShapedQuantiser's recursion written out in plain Python."""
    out = []
    for x, d in zip(v, dither, strict=True):
        u = x
        for ci, ei in zip(c, past, strict=True):
            u += ci * ei
        y = min(top, max(-top, lsb * round(u / lsb + d)))
        past.insert(0, min(2 * lsb, max(-2 * lsb, y - u)))
        past.pop()
        out.append(y)
    return out


def test_shaped_quantiser_equals_its_recursion_exactly():
    rng = np.random.default_rng(1)
    for order in (1, 3, 5):
        c = np.concatenate([[1.0], 0.5 * rng.standard_normal(order)])
        quantiser, past, dither = ShapedQuantiser(1e-3, c, 0.05, seed=3), [0.0] * order, np.random.default_rng(3)
        for _ in range(40):
            v = 0.01 * rng.standard_normal(int(rng.integers(1, 60)))
            expected = _shaped_reference(v.tolist(), (dither.random(v.size) - 0.5).tolist(), c[1:].tolist(), past,
                                         1e-3, np.floor(0.05 / 1e-3) * 1e-3)
            assert quantiser.step(v).tolist() == expected  # bit for bit


@pytest.mark.parametrize("field, value", [("margin_floor", [1, 2, 3]), ("margin_floor", "x"),
                                          ("margin_floor", [1.48, float("nan")]), ("margin_check_revolutions", 0),
                                          ("core", "fortran")])
def test_bad_margin_and_core_parameters_are_refused_naming_the_field(model, info, short, field, value):
    with pytest.raises(ParameterError, match=field):
        ArcCompensator(info, 5, short, periods=PERIODS, adapt="qrrls", margin_models=[model], **{field: value})

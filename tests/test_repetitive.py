"""Multiple-period repetitive synthesis (Pérez-Arancibia, Tsao & Gibson 2008) on the perez2008 drive."""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.signal

from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.dsp import BlockStateSpace
from hil.algorithms.margins import frequency_margins, loop_margins
from hil.algorithms.repetitive import (
    Plant,
    design_repetitive,
    hann_q0,
    learning_weight,
    plant_from_frequency_response,
    plant_from_model,
    q_filter,
)
from hil.algorithms.repetitive_analysis import minimum_variance_floor, output_sensitivity, residual_attenuation
from hil.algorithms.repetitive_filters import RepetitiveFilter
from hil.core import ParameterError
from hil.model.rational import sos_state_space

FS = 9360.0
PERIODS = {1: (78,), 2: (78, 134), 3: (78, 134, 23)}


@pytest.fixture(scope="module")
def model() -> DriveModel:
    return DriveModel.from_preset(load_preset("perez2008"))


@pytest.fixture(scope="module")
def plants(model) -> dict[int, Plant]:
    return {L: plant_from_model(model, L) for L in (10, 78)}


@pytest.fixture(scope="module")
def designs(plants):
    return {(L, n): design_repetitive(plants[L], PERIODS[n]) for L in (10, 78) for n in (1, 2, 3)}


def theta_of(f):
    return 2 * np.pi * np.asarray(f, dtype=float) / FS


def q_closed_form(theta):
    # eq. (33) with q0 = 0.2 z^-1 + 0.6 + 0.2 z: 1 - q0 = 0.4 (1 - cos), 1 - p = (1 - q0)^2,
    # q = (1 - 1e-6) (1 - (1 - p)^2) = (1 - 1e-6) (1 - (1 - q0)^4)
    return (1 - 1e-6) * (1 - (0.4 * (1 - np.cos(theta))) ** 4)


def g_minus_indep(plant: Plant, theta, radius=0.95):
    """G- from the plant's zeros directly: gain z^-delay prod_{|z_i| >= radius} (1 - z_i z^-1)."""
    x = np.exp(-1j * np.asarray(theta))
    kept = plant.zeros[np.abs(plant.zeros) >= radius]
    return plant.gain * x ** plant.delay * np.prod(1 - kept[None, :] * x[:, None], axis=1)


def test_plant_from_model_is_minus_r_delayed(model):
    # G_hat = -R z^-L against the model's exact R = G/(1 + GC) (independent state-space evaluation)
    f = np.linspace(1.0, FS / 2, 997)
    for L in (0, 10, 78):
        plant = plant_from_model(model, L)
        truth = -model.process_sensitivity(f) * np.exp(-1j * theta_of(f) * L)
        assert np.max(np.abs(plant.response(f) / truth - 1)) < 1e-9
        assert plant.delay == L + 1  # ZOH plant with a fractional input delay: relative degree 1


def test_frequency_fit_from_harmonics(model):
    # measured R at the 39 rotation harmonics (120 Hz .. Nyquist); the model has order 13
    f = np.arange(1, 40) * 120.0
    r = model.process_sensitivity(f)
    fine = np.linspace(5.0, FS / 2, 1500)
    truth = -model.process_sensitivity(fine) * np.exp(-1j * theta_of(fine) * 10)
    exact = plant_from_frequency_response(f, r, FS, 13, 10)
    assert np.max(np.abs(exact.response(fine) / truth - 1)) < 1e-8  # full order: exact
    low = plant_from_frequency_response(f, r, FS, 10, 10)
    assert np.max(np.abs(low.response(fine) / truth - 1)) < 2e-2  # measured 9.5e-3
    noisy = r * (1 + 0.02 * np.random.default_rng(0).standard_normal(f.size))
    rough = plant_from_frequency_response(f, noisy, FS, 10, 10)
    assert np.max(np.abs(rough.poles)) < 1.0
    # a design on the low-order fit still notches the true loop (true G in eq. 9)
    d = design_repetitive(low, PERIODS[3])
    notches = np.concatenate([n[:3] for n in d.notch_hz()])
    zeta = output_sensitivity(d, notches, plant_response=-model.process_sensitivity(notches)
                              * np.exp(-1j * theta_of(notches) * 10))
    assert np.max(np.abs(zeta)) < 5e-3  # measured 1.3e-3 (1221 Hz, third harmonic of fs/23)


def test_q_filter_is_eq33():
    q = q_filter()
    assert q.size == 9 and np.allclose(q, q[::-1], atol=0)
    th = np.linspace(0, np.pi, 513)
    resp = np.real(np.exp(1j * th[:, None] * np.arange(4, -5, -1)[None, :]) @ q)
    assert np.max(np.abs(resp - q_closed_form(th))) < 1e-14
    assert resp[0] == pytest.approx(1 - 1e-6, abs=1e-15)


def test_split_keeps_delay_and_unit_circle_zeros(designs, plants):
    d = designs[(10, 1)]
    # the drive's integrator puts a zero of R at z = 1; the ZOH with input delay one at -1.449
    assert np.sort(d.kept.real) == pytest.approx([-1.4488, 1.0], abs=1e-3)
    assert np.max(np.abs(d.cancelled)) < 0.95
    th = theta_of(np.linspace(2.0, FS / 2, 700))
    g_plus = 1 / d.g_plus_inv_response(th)
    assert np.max(np.abs(g_plus * g_minus_indep(plants[10], th) / plants[10].response(th * FS / 2 / np.pi) - 1)) \
        < 1e-9  # G+ G- = G_hat, eq. (5)


@pytest.mark.parametrize("n_periods", [1, 2, 3])
@pytest.mark.parametrize("lookahead", [10, 78])
def test_diophantine_identity(designs, plants, n_periods, lookahead):
    d = designs[(lookahead, n_periods)]
    f = np.concatenate([np.linspace(0.0, FS / 2, 5001)] + [n[:8] for n in d.notch_hz()])
    th = theta_of(f)
    # eq. (20): R_o D + kappa_o G- = 1 with G- built here from the plant's zeros
    resid = d.r_o(th) * d.d(th) + d.kappa(th) * g_minus_indep(plants[lookahead], th) - 1
    assert np.max(np.abs(resid)) < 1e-9
    assert d.diophantine_residual < 1e-9


def test_long_lookahead_uses_period_multiples(designs):
    # G-* q z^-N must not look ahead: N >= delay (79) + deg G- (2) + 4; else the smallest multiple
    assert designs[(78, 3)].multiples == (2, 1, 4)
    assert designs[(10, 3)].multiples == (1, 1, 1)
    z = residual_attenuation(designs[(78, 3)], [120.0, 240.0, FS / 134, FS / 23, 2 * FS / 23])
    assert np.max(z) < 1e-3  # every harmonic of fs/N_k is still notched


def test_kappa_recursion_equals_closed_form(designs):
    d = designs[(10, 3)]
    th = theta_of(np.linspace(0.5, FS / 2, 3001))
    rec = d.kappa(th)
    gm = d.g_minus_response(th)
    f1, f2, f3 = (s.f(th) for s in d.stages)
    # Example 1 / Example 2 of the paper, written out
    example = f1 + f2 + f3 - gm * (f1 * f2 + f1 * f3 + f2 * f3) + gm ** 2 * f1 * f2 * f3
    scale = np.max(np.abs(rec))
    assert np.max(np.abs(rec - example)) < 1e-9 * scale
    assert np.max(np.abs(rec - d.kappa_closed_form(th))) < 1e-9 * scale  # eqs. (16)-(17)


def test_condition_23(plants):
    plant = plants[10]
    th = np.linspace(0, np.pi, 20001)
    g_sq = np.abs(g_minus_indep(plant, th)) ** 2
    q = np.abs(q_closed_form(th))
    ok = g_sq > 0
    gamma_max = np.min((1 + 1 / q[ok]) / g_sq[ok])  # (23) fails where gamma |G-|^2 > 1 + 1/|q|
    design_repetitive(plant, (78,), gammas=[0.99 * gamma_max])
    with pytest.raises(ParameterError) as err:
        design_repetitive(plant, (78, 134), gammas=[0.5 * gamma_max, 1.02 * gamma_max])
    assert err.value.field == "gammas[1]" and err.value.value == pytest.approx(1.02 * gamma_max)
    bad_hz = float(re.search(r"at ([0-9.]+) Hz", str(err.value)).group(1))
    tb = theta_of(bad_hz)
    lhs = q_closed_form(tb) * abs(1 - 1.02 * gamma_max * abs(g_minus_indep(plant, [tb])[0]) ** 2)
    assert lhs > 1.0  # the named frequency really violates (23)
    auto = design_repetitive(plant, (78,))
    assert np.max(q * auto.gammas[0] * g_sq) == pytest.approx(0.5, rel=1e-3)  # learning_gain default
    assert np.max(q * np.abs(1 - auto.gammas[0] * g_sq)) < 1.0


def test_notch_depth_at_harmonics(designs, plants):
    d = designs[(10, 3)]
    for stage, notch in zip(d.stages, d.notch_hz(), strict=True):
        low = notch[notch < 1000.0]
        assert np.max(np.abs(output_sensitivity(d, low))) < 2e-3, stage.period  # measured <= -57.9 dB
    # one period: zeta_o = D R = (1 - q)/(1 - (1 - g) q) at a harmonic, g = gamma |G-|^2 (eqs. 13, 15)
    one = designs[(10, 1)]
    f = np.arange(1, 39) * 120.0
    th = theta_of(f)
    g = one.gammas[0] * np.abs(g_minus_indep(plants[10], th)) ** 2
    q = q_closed_form(th)
    expected = (1 - q) / (1 - (1 - g) * q)
    assert np.abs(output_sensitivity(one, f)) == pytest.approx(expected, rel=1e-6)
    assert 20 * np.log10(expected[0]) == pytest.approx(-70.0, abs=0.5)  # 120 Hz


def test_residual_attenuation_of_detuned_disturbance(plants):
    # N = 134 notches every 69.8507 Hz: a 70 Hz disturbance is 0.149 Hz off, N = 23 vs 407 Hz 0.043 Hz
    for n, f_true, bound in ((134, 70.0, (0.99, 1.0)), (23, 407.0, (0.01, 0.03))):
        d = design_repetitive(plants[10], (n,))
        th = theta_of(f_true)
        g = d.gammas[0] * abs(g_minus_indep(plants[10], [th])[0]) ** 2
        x = q_closed_form(th) * np.exp(-1j * th * n)
        expected = abs((1 - x) / (1 - (1 - g) * x))  # exact one-period zeta_o off the notch
        got = residual_attenuation(d, f_true)[0]
        assert got == pytest.approx(expected, rel=1e-9)
        assert bound[0] < got < bound[1]  # measured 0.9973 and 0.0188
        assert residual_attenuation(d, FS / n)[0] < 1e-3


def test_feedback_form_sensitivity(designs, plants):
    # eq. (9) with v_o of eq. (8) equals 1 - G K_o = R_o D (eq. 10) when G_hat = G
    d = designs[(10, 3)]
    f = np.linspace(3.0, FS / 2, 2000)
    th = theta_of(f)
    k = d.k_o(th)
    g = plants[10].response(f)
    v = -k / (1 - k * g)
    assert np.max(np.abs(1 / (1 - g * v) - output_sensitivity(d, f))) < 1e-6
    # the paper's Fig. 7: inter-notch amplification grows with the number of periods (measured peaks)
    peaks = [np.max(np.abs(output_sensitivity(designs[(10, n)], f))) for n in (1, 2, 3)]
    assert peaks == sorted(peaks) and peaks[0] > 1.0 and peaks[2] < 3.0  # 1.33, 1.78, 2.31


def test_margins(designs, model):
    base_gm, base_pm = model.margins()  # the drive alone: 9.18 dB, 33.9 deg
    got = {n: loop_margins(designs[(10, n)], model) for n in (1, 3)}
    for n, m in got.items():
        d = designs[(10, n)]
        # min |1 + L| at the plant input = 1 / max |S zeta_o| on an independent denser grid
        f = np.unique(np.concatenate([np.linspace(1.0, FS / 2 * 0.9999, 30000)]
                                     + [(x[:, None] + np.linspace(-0.5, 0.5, 101)[None, :]).ravel()
                                        for x in d.notch_hz()]))
        f = f[(f > 0) & (f < FS / 2)]
        smax = np.max(np.abs(model.sensitivity(f) * output_sensitivity(d, f)))
        assert m.stability == pytest.approx(1 / smax, rel=2e-3)
        assert 3.0 < m.gain_db < base_gm and 25.0 < m.phase_deg < base_pm
    assert got[3].gain_db < got[1].gain_db  # measured 6.28 dB / 30.5 deg and 4.63 dB / 28.3 deg


def _laurent_mul(a, b):
    return np.convolve(a[0], b[0]), a[1] + b[1]


def _causal(c, low, size):
    out = np.zeros(size)
    out[low:low + c.size] = c
    return out


def expanded_k_o(design, plant: Plant, size: int = 1400) -> tuple[np.ndarray, np.ndarray]:
    """``K_o = kappa_o G+^-1`` multiplied out into one rational function of ``z^-1`` (num, den).

    Built here from the plant's zeros and poles, each stage's q, learning weight W, gamma and
    period, with eq. (14) (``gamma W G-*`` for ``gamma G-*``) for f_k and the recursion (18)
    in polynomial arithmetic.
    """
    kept = plant.zeros[np.abs(plant.zeros) >= 0.95]
    g = (plant.gain * np.real(np.poly(kept)), plant.delay)  # G-: coefficients, lowest power of z^-1
    g_star = (g[0][::-1], -(plant.delay + g[0].size - 1))
    num, den = np.zeros(size), np.zeros(size)
    den[0] = 1.0
    gm = _causal(g[0], g[1], size)
    for stage in design.stages:
        q = (stage.q, -(stage.q.size // 2))  # the stage's zero-phase q and learning weight W
        w = (stage.w, -(stage.w.size // 2))
        gg = _laurent_mul(w, _laurent_mul(g_star, g))
        one_minus = (-stage.gamma * gg[0], gg[1])
        one_minus[0][-gg[1]] += 1.0
        t = _laurent_mul(one_minus, q)
        delta = -_causal(t[0], t[1] + stage.delay, size)  # 1 - (1 - gamma W G-* G-) q z^-P
        delta[0] += 1.0
        a = _laurent_mul(w, _laurent_mul((stage.gamma * g_star[0], g_star[1]), q))
        a = _causal(a[0], a[1] + stage.delay, size)  # gamma W G-* q z^-P
        # kappa_new = kappa - kappa G- f + f = (N Delta - N G- A + A D) / (D Delta)
        num = (np.convolve(num, delta) - np.convolve(np.convolve(num, gm), a)[:2 * size - 1]
               + np.convolve(a, den))[:size]
        den = np.convolve(den, delta)[:size]
    num = np.convolve(num, np.real(np.poly(plant.poles)))[:size]  # G+^-1 = A / B+
    den = np.convolve(den, np.real(np.poly(plant.zeros[np.abs(plant.zeros) < 0.95])))[:size]
    return num, den


@pytest.mark.parametrize("flat", [False, True])
def test_block_structure_equals_expanded_transfer_function(designs, plants, flat):
    d = design_repetitive(plants[10], PERIODS[3], q=[None, "narrow", "narrow"], weights="flat",
                          learning_gain=0.05) if flat else designs[(10, 3)]
    num, den = expanded_k_o(d, plants[10])
    n = 520  # covers several periods of every stage
    impulse = np.zeros(n)
    impulse[0] = 1.0
    expected = scipy.signal.lfilter(num, den, impulse)
    filt = RepetitiveFilter(d)
    sizes = np.random.default_rng(1).integers(1, filt.max_chunk + 1, n)
    got, k = [], 0
    for s in sizes:
        if k >= n:
            break
        got.append(filt.step(impulse[k:k + s]))
        k += s
    got = np.concatenate(got)[:n]
    assert np.max(np.abs(got - expected)) < 1e-9 * np.max(np.abs(expected))


def test_bad_parameters(plants):
    plant = plants[10]
    cases = [
        (dict(periods=(78, 1)), "periods[1]", 1),
        (dict(periods=(78,), learning_gain=1.0), "learning_gain", 1.0),  # (23) needs < 1
        (dict(periods=(78,), weights="inverse"), "weights", "inverse"),
        (dict(periods=(78,), q="wide"), "q", "wide"),
        (dict(periods=(23,), weights=[np.convolve(np.ones(21), np.ones(21))]), "weights[0]", 41),  # N = 23: <= 13
        (dict(periods=(78,), weights=np.ones(5)), "weights", [1.0] * 5),  # Dirichlet kernel: W < 0 somewhere
        (dict(periods=(78,), gammas=[0.0]), "gammas[0]", 0.0),
        (dict(periods=(78, 23), gammas=[1e-3, -1e-3]), "gammas[1]", -1e-3),
        (dict(periods=(78,), gammas=[1e-3, 1e-3]), "gammas", [1e-3, 1e-3]),
        (dict(periods=(78,), cancel_radius=1.0), "cancel_radius", 1.0),
        (dict(periods=(78,), q=[0.1, 0.5, 0.3]), "q", [0.1, 0.5, 0.3]),
        (dict(periods=()), "periods", []),
    ]
    for kwargs, field, value in cases:
        with pytest.raises(ParameterError) as err:
            design_repetitive(plant, **kwargs)
        assert err.value.field == field and err.value.value == value
    with pytest.raises(ParameterError) as err:
        Plant(plant.zeros, np.append(plant.poles, 1.02), plant.gain, plant.delay, 10, FS)
    assert err.value.field == "plant.poles" and err.value.value == pytest.approx(1.02)
    with pytest.raises(ParameterError) as err:
        plant_from_frequency_response([100.0, 5000.0], [1.0, 1.0], FS, 1, 10)
    assert err.value.field == "freq_hz"


def _zero_phase(taps, theta):
    """Real response of symmetric taps of z^h .. z^-h (independent evaluation)."""
    h = taps.size // 2
    return np.real(np.exp(1j * np.asarray(theta)[:, None] * np.arange(h, -h - 1, -1)[None, :]) @ taps)


def test_flat_learning_weight(plants):
    # learning filter gamma W G-* (ours): any such f_k still solves eq. (20) (test_block_structure...);
    # W flattens the learning gain gamma W |G-|^2 that the zero of G- at z = 1 makes tiny at 120 Hz
    plant = plants[10]
    th = theta_of(np.linspace(1.0, FS / 2, 20000))
    f = th * FS / (2 * np.pi)
    gm2 = np.abs(g_minus_indep(plant, th)) ** 2
    band = (f > 200) & (f < 4000)
    ratio, at_120 = {}, {}
    for mode in ("paper", "flat"):
        s = design_repetitive(plant, (78,), weights=mode).stages[0]
        w = _zero_phase(s.w, th)
        assert np.min(w) > 0 and np.allclose(s.w, s.w[::-1])
        g = s.gamma * w * gm2
        assert np.max(g * q_closed_form(th)) == pytest.approx(0.5, rel=1e-3)  # learning_gain default
        ratio[mode] = np.max(g[band]) / np.min(g[band])
        at_120[mode] = np.interp(120.0, f, g) / np.max(g)
    assert ratio["paper"] > 50 and ratio["flat"] < 1.5  # measured 57.7 and 1.31
    assert at_120["paper"] < 0.01 and at_120["flat"] > 0.45  # measured 0.0063 and 0.53
    assert s.w.size // 2 == 78 - 11 - 2 - 4  # all the half-span N - delay - deg G- - half-span(q) allows
    assert np.array_equal(learning_weight(plant.zeros[np.abs(plant.zeros) >= 0.95], 0), [1.0])


def test_narrow_q():
    q0 = hann_q0(24)
    assert q0.sum() == pytest.approx(1.0) and np.allclose(q0, q0[::-1]) and q0.size == 49
    q = q_filter(q0)
    f = np.linspace(0.0, FS / 2, 20001)
    resp = _zero_phase(q, theta_of(f))
    # 1 - q = (1 - 1e-6)... (1 - q0)^4 (eq. 33's structure): flat at the 69.85 Hz fundamental, small above
    assert 1 - np.interp(FS / 134, f, resp) < 1e-4  # measured 5.7e-5
    assert np.max(np.abs(resp[f > 400])) < 0.12  # measured 0.111


def test_narrow_q_leaves_d_near_one(plants):
    d = design_repetitive(plants[10], (78, 134), q=[None, "narrow"])
    s = d.stages[1]
    assert s.q.size // 2 == 4 * ((134 - 11 - 2) // 5)  # q0 takes 4/5 of the span N leaves
    f = np.linspace(500.0, FS / 2, 3000)
    assert np.max(np.abs(s.d(theta_of(f)) - 1)) < 0.12  # D_2 = 1 - q z^-134 is close to 1 there
    assert residual_attenuation(d, [FS / 134])[0] < 0.02  # the fundamental is still notched


def test_minimum_variance_floor_of_a_delay():
    # G_hat = z^-d (its outer part does not matter), w = AR(1) of pole b: the floor is the d-step
    # prediction error sigma^2 (1 - b^2d) / (1 - b^2) (Kolmogorov), and a zero on the unit circle is free
    b, sigma2 = 0.9, 1.0

    def spectrum(f):
        return sigma2 / np.abs(1 - b * np.exp(-2j * np.pi * f / FS)) ** 2

    for d in (1, 4, 11):
        plant = Plant(np.zeros(0), np.array([0.5]), 1.0, d, d - 1, FS)
        assert minimum_variance_floor(plant, spectrum) == pytest.approx((1 - b ** (2 * d)) / (1 - b * b), rel=1e-6)
        on_circle = Plant(np.array([1.0]), np.array([0.5]), 1.0, d, d - 1, FS)
        assert minimum_variance_floor(on_circle, spectrum) == pytest.approx((1 - b ** (2 * d)) / (1 - b * b), rel=1e-6)
    outside = Plant(np.array([-1.5]), np.array([0.5]), 1.0, 4, 3, FS)
    assert minimum_variance_floor(outside, spectrum) > (1 - b ** 8) / (1 - b * b)  # an unstable zero costs


def test_block_state_space_of_sections_equals_sosfilt():
    sos = scipy.signal.ellip(9, 0.5, 40, [0.1, 0.4], btype="band", output="sos")
    x = np.random.default_rng(3).standard_normal(2000)
    filt = BlockStateSpace(*sos_state_space(sos))  # rebuilt for each longer block
    sizes = np.random.default_rng(4).integers(1, 12, 400)
    edges = np.concatenate([[0], np.cumsum(sizes)])
    edges = edges[edges < x.size]
    got = np.concatenate([filt.step(x[a:b]) for a, b in zip(edges, np.append(edges[1:], x.size), strict=True)])
    assert np.max(np.abs(got - scipy.signal.sosfilt(sos, x))) < 1e-12


def test_frequency_margins_equal_python_control(model):
    # the drive's own loop on the grid of DriveModel.margins (python-control's stability_margins)
    f = np.geomspace(1.0, FS / 2 * 0.9999, 6000)
    m = frequency_margins(model.loop_response(f), f)
    gm, pm = model.margins()
    assert m.gain_db == pytest.approx(gm, abs=1e-3) and m.phase_deg == pytest.approx(pm, abs=1e-3)
    assert m.stability == pytest.approx(np.min(np.abs(1 + model.loop_response(f))), rel=1e-12)

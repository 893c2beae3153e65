"""ILC of the disturbance-cancelling reference (Graham & de Callafon 2006).

Learning filter (Prop. 2, eq. 15; real formulas 17-18), the robust check (Prop. 4, eqs.
22/24) and its modification, the update (23), and IlcCompensator run over a linear
simulation of the graham2006 drive loop (helpers in test_identification).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg

from hil.algorithms.ilc import (
    IlcCompensator,
    _inverse_lines,
    averaged_step_size,
    circular_filter,
    ilc_update,
    learning_filter,
    learning_filter_response,
    repeatable_pes,
    robust_modification,
    step_size_schedule,
    worst_case_contraction,
)
from hil.core import Channel, ParameterError
from hil.model.response import FrequencyResponse
from tests.test_identification import (
    FS,
    HARMONICS,
    LOOKAHEAD,
    MODEL,
    S_EXACT,
    Loop,
    N,
    circular_response,
    drive_info,
    measure,
    rro_profile,
)

EXACT = FrequencyResponse(HARMONICS, S_EXACT, N, FS)


def learning_filter_fft(values, sectors: int, harmonics=None, weights=None) -> np.ndarray:
    """The test's oracle: ``learning_filter``'s ``theta`` by numpy's complex inverse FFT (the IDFT (19))."""
    h, inv = _inverse_lines(values, sectors, harmonics, weights)
    spectrum = np.zeros(sectors, dtype=complex)
    spectrum[sectors - h] = np.conj(inv)
    spectrum[h] = inv  # the Nyquist line (N even) is its own mirror
    return np.fft.ifft(spectrum).real


def random_response(sectors: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = np.arange(1, sectors // 2 + 1)
    s = rng.uniform(0.05, 2, k.size) * np.exp(1j * rng.uniform(-np.pi, np.pi, k.size))
    if sectors % 2 == 0:
        s[-1] = s[-1].real  # a real system's response at Nyquist is real
    return s


def three_sigma(x: np.ndarray) -> float:
    return float(3 * np.std(x))


def residual_ratio(z: np.ndarray) -> float:
    """True repeatable PES with table z over that without: 3-sigma of S (d - z) / 3-sigma of S d."""
    d = rro_profile()
    return three_sigma(circular_response(S_EXACT, d - z)) / three_sigma(circular_response(S_EXACT, d))


@pytest.mark.parametrize("sectors", [120, 121, 10, 9])
def test_real_formulas_equal_idft(sectors):
    # eq. (17) (N even) and (18) (N odd, with Phi(w_k)) against numpy's IFFT and the IDFT (19)
    # summed directly; theta is O(1) here, so 1e-12 is a relative tolerance too
    s = random_response(sectors, sectors)
    theta = learning_filter(s, sectors)
    assert np.max(np.abs(theta - learning_filter_fft(s, sectors))) < 1e-12
    spectrum = np.zeros(sectors, dtype=complex)
    k = np.arange(1, sectors // 2 + 1)
    spectrum[k], spectrum[sectors - k] = 1 / s, np.conj(1 / s)
    m = np.arange(sectors)
    direct = (spectrum[:, None] * np.exp(2j * np.pi * np.outer(m, m) / sectors)).sum(axis=0) / sectors
    assert np.max(np.abs(direct.imag)) < 1e-12
    assert np.max(np.abs(theta - direct.real)) < 1e-12
    # Prop. 2: zero DC gain, and G_f = S_hat^-1 at every harmonic
    assert abs(theta.sum()) < 1e-12
    assert np.max(np.abs(learning_filter_response(theta, k) * s - 1)) < 1e-9


def test_learning_filter_inverts_the_drive_sensitivity():
    # exact S of the graham2006 model: G_f = S^-1 at the 60 harmonics (1e-9), 0 at DC,
    # so the convergence factor (11) |1 - S G_f| is 0 at every harmonic (Prop. 2 proof)
    theta = learning_filter(S_EXACT, N)
    gf = learning_filter_response(theta, HARMONICS)
    assert np.max(np.abs(gf * S_EXACT - 1)) < 1e-9
    assert abs(learning_filter_response(theta, [0])[0]) < 1e-12
    assert np.max(worst_case_contraction(S_EXACT * gf)) < 1e-9
    # weights and a subset of harmonics: G_f = w / S there, 0 elsewhere
    sub = learning_filter(S_EXACT[[2, 9]], N, harmonics=[3, 10], weights=[0.5, 0.0])
    g = learning_filter_response(sub, HARMONICS)
    assert g[2] * S_EXACT[2] == pytest.approx(0.5, abs=1e-12)
    assert np.max(np.abs(np.delete(g, 2))) < 1e-12


def test_learning_filter_bad_input():
    with pytest.raises(ParameterError, match="values"):
        learning_filter(np.r_[0.0, S_EXACT[1:]], N)
    with pytest.raises(ParameterError, match="values"):
        learning_filter(S_EXACT[:10], N)
    with pytest.raises(ParameterError, match="weights"):
        learning_filter(S_EXACT, N, weights=np.full(60, 1.5))
    with pytest.raises(ParameterError, match="harmonics"):
        learning_filter(S_EXACT[:2], N, harmonics=[1, 70])


def test_worst_case_matches_brute_force_over_the_set():
    # eq. (22): the closed form against a dense grid over magnitude x phase of the set (21)
    rng = np.random.default_rng(5)
    c = rng.uniform(0.2, 1.8, 40) * np.exp(1j * rng.uniform(-np.pi, np.pi, 40))
    b_lo, b_hi, phi = rng.uniform(0, 1.2, 40), rng.uniform(0, 0.5, 40), rng.uniform(0, 2.5, 40)
    closed = worst_case_contraction(c, b_lo, b_hi, phi)
    r = np.linspace(0, 1, 301)[:, None, None]
    d = np.linspace(-1, 1, 301)[None, :, None]
    rho = np.clip(1 - b_lo, 0, None) + r * (1 + b_hi - np.clip(1 - b_lo, 0, None))
    grid = np.abs(1 - c * rho * np.exp(1j * d * phi)).max(axis=(0, 1))
    assert np.all(closed >= grid - 1e-12)
    assert np.max(closed - grid) < 2e-3  # grid spacing: phi / 150 rad at most 0.017 rad


def test_robust_design_with_exact_response():
    # exact S, no uncertainty: only 70 Hz is modified, as in the paper (|S| = 0.068 < 0.1 inside
    # the bandwidth, Fig. 5/6): weight 0.5, so its contraction is 0.5; zero elsewhere
    design = robust_modification(EXACT)
    assert design.modified == {1: "unreliable"}
    assert design.contraction[0] == pytest.approx(0.5, abs=1e-9)
    assert np.max(design.contraction[1:]) < 1e-9
    assert design.worst_case == pytest.approx(0.5, abs=1e-9)
    # gamma = 0.5 (eq. 24): the factor is |1 - 0.5| at every fully learned harmonic
    half = robust_modification(EXACT, step_size=0.5)
    assert np.allclose(half.contraction[1:], 0.5, atol=1e-9)


def test_robust_design_with_noisy_measurement_is_convergent():
    # S measured on the simulated loop with the preset's sensor noise (0.008 track)
    fr = measure(noise=0.008).result()
    design = robust_modification(fr)
    assert design.worst_case < 1  # eq. (22) over the measured uncertainty set
    assert 1 in design.modified  # 70 Hz
    # and against the truth: |1 - S G_f| < 1 at every harmonic (eq. 11 with the exact S)
    true = np.abs(1 - S_EXACT * learning_filter_response(design.theta, HARMONICS))
    assert np.max(true) < 1
    assert np.median(true) < 0.1


def test_wrong_phase_is_caught_by_the_check_not_by_divergence():
    # design S_hat with a 100 degree phase error at harmonics 10..14: |1 - e^{-j100deg}| = 2 sin 50deg
    # = 1.532 there (eq. 11 violated); the check against the measured set zeroes those lines
    wrong = S_EXACT * np.where((HARMONICS >= 10) & (HARMONICS <= 14), np.exp(1j * np.radians(100)), 1)
    measured = FrequencyResponse(HARMONICS, S_EXACT, N, FS, beta_lo=np.full(60, 0.02),
                                 beta_hi=np.full(60, 0.02), phi=np.full(60, np.radians(2)))
    raw = learning_filter(wrong, N)
    raw_factor = np.abs(1 - S_EXACT * learning_filter_response(raw, HARMONICS))
    assert raw_factor[9:14] == pytest.approx(2 * np.sin(np.radians(50)), rel=1e-9)
    design = robust_modification(measured, design=wrong)
    assert {k: design.modified[k] for k in range(10, 15)} == dict.fromkeys(range(10, 15), "zeroed")
    assert design.worst_case < 1
    # iterate the update (23) on the circular steady-state loop e = S (d - z)
    d = rro_profile()
    z_raw = z_rob = np.zeros(N)
    for _ in range(6):
        z_raw = ilc_update(z_raw, circular_response(S_EXACT, d - z_raw), raw, 1.0)
        z_rob = ilc_update(z_rob, circular_response(S_EXACT, d - z_rob), design.theta, 1.0)
    e0 = np.abs(np.fft.fft(circular_response(S_EXACT, d))[HARMONICS])
    e_raw = np.abs(np.fft.fft(circular_response(S_EXACT, d - z_raw))[HARMONICS])
    e_rob = np.abs(np.fft.fft(circular_response(S_EXACT, d - z_rob))[HARMONICS])
    assert e_raw[9:14] / e0[9:14] == pytest.approx(1.532**6, rel=1e-3)  # raw design diverges
    assert e_rob[9:14] / e0[9:14] == pytest.approx(1.0, abs=1e-9)  # modified: untouched, not diverging
    assert np.all(e_rob <= e0 * (1 + 1e-9))


def test_ilc_on_linear_loop_reduces_repeatable_pes_by_90_percent_in_4_iterations():
    # Graham & de Callafon 2006, Fig. 7/8: large reduction after one iteration, converged by four.
    # S_hat measured with noise; each iteration averages M = 16 revolutions of PES with the
    # preset's 0.008 track sensor noise (frequency-domain steady state per revolution)
    design = robust_modification(measure(noise=0.008).result())
    rng = np.random.default_rng(8)
    d, z, m = rro_profile(), np.zeros(N), 16
    true = [three_sigma(circular_response(S_EXACT, d))]
    for _ in range(4):
        noise = 0.008 * rng.standard_normal((m, N)).mean(axis=0)
        e = circular_response(S_EXACT, d + noise - z)
        z = ilc_update(z, e, design.theta, 1.0)
        true.append(three_sigma(circular_response(S_EXACT, d - z)))
    assert true[4] <= 0.1 * true[0]
    assert true[1] <= 0.3 * true[0]


def test_circular_filter_is_the_circulant_fir_of_eq16():
    rng = np.random.default_rng(1)
    theta, e = rng.standard_normal(N), rng.standard_normal(N)
    assert np.allclose(circular_filter(theta, e), scipy.linalg.circulant(theta) @ e, atol=1e-12)
    assert np.allclose(ilc_update(e, e, theta, 0.5), e + 0.5 * scipy.linalg.circulant(theta) @ e)


def test_step_size_schedule_and_repeatable_pes():
    assert step_size_schedule(1.0, True, 0.05, 0.02, 0.04) == (1.0, True)
    assert step_size_schedule(1.0, True, 0.02, 0.02, 0.04) == (0.0, False)  # target met: gamma = 0
    assert step_size_schedule(1.0, False, 0.04, 0.02, 0.04) == (0.0, False)  # inside the dead band
    assert step_size_schedule(0.7, False, 0.041, 0.02, 0.04) == (0.7, True)  # restart
    revs = np.random.default_rng(2).normal(0, 0.01, (400, N)) + np.arange(N)
    mean, noise3 = repeatable_pes(revs)
    assert np.allclose(mean, np.arange(N), atol=0.003)
    assert noise3 == pytest.approx(3 * 0.01 / 20, rel=0.02)  # 3 sigma / sqrt(M), M = 400


def test_averaged_step_size():
    # gamma_i = step / min(i + 1, averaging): the running mean of the one-step estimates, then a floor
    assert [averaged_step_size(1.0, i, 4) for i in range(6)] == [1.0, 0.5, 1 / 3, 0.25, 0.25, 0.25]
    assert averaged_step_size(0.8, 1, 8) == pytest.approx(0.4)
    assert averaged_step_size(1.0, 5, 1) == 1.0  # averaging 1: the paper's constant gamma


def test_decreasing_step_averages_what_gamma_one_feeds_back():
    # circular steady-state loop e = S (d - z) + v, exact S and no 70 Hz modification, so S G_f = 1 at
    # every harmonic (Prop. 2): with gamma = 1 each update sets z = d + (noise of the last M-revolution
    # mean), so the repeatable PES left is that noise, 3 sigma_v sqrt(119/120) / sqrt(M) = 0.012 track for
    # sigma_v = 0.008, M = 4, whatever the iteration. gamma_i = 1 / (i + 1) makes z the mean of the
    # one-step estimates: after 8 updates 0.012 / sqrt(8) = 0.0042 (measured 0.0041; gamma = 1: 0.011-0.013)
    design = robust_modification(EXACT, min_magnitude=0.0)
    assert design.modified == {}
    d, m = rro_profile(), 4
    floor = 3 * 0.008 * np.sqrt(119 / 120) / np.sqrt(m)
    final = {}
    for averaging in (1, 8):
        rng = np.random.default_rng(12)
        z, left = np.zeros(N), []
        for i in range(8):
            revs = circular_response(S_EXACT, d - z) + 0.008 * rng.standard_normal((m, N))
            z = ilc_update(z, revs.mean(axis=0), design.theta, averaged_step_size(1.0, i, averaging))
            left.append(three_sigma(circular_response(S_EXACT, d - z)))
        final[averaging] = left
    assert np.mean(final[1][1:]) == pytest.approx(floor, rel=0.15)
    assert final[8][-1] == pytest.approx(floor / np.sqrt(8), rel=0.15)
    assert final[8][-1] < min(final[1])


def run_ilc(comp, revolutions, noise=0.0, blocks=(5, 40, 7), d=None, loop=None, drop=()):
    loop = loop or Loop(noise=noise, seed=3)
    loop.run(comp, revolutions * N, rro_profile() if d is None else d, blocks, drop)
    return loop


def test_ilc_compensator_identifies_learns_and_converges():
    # two-pass identification from 12480 (first boundary after 12345 + L): 2 x 2 x (2 + 4) revolutions
    # of equal lines and one fading to zero, one revolution of wait, 2 x 2 x (2 + 2) + 1 shaped; sensor
    # noise 0.002 track; blocks
    # of 5, 40 and 7 samples. Its +x/-x means are e_0: the first update follows at once (iteration 1)
    ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=4, target_3sigma=None, identification_revolutions=2,
                         identification_excitations=2)
    assert ilc.phase == "identifying" and ilc.internals()["phase"] == 0
    loop = Loop(noise=0.002, seed=3)
    while ilc.phase == "identifying":
        loop.run(ilc, N if loop.k < 17640 else 1, rro_profile())  # near the end, one block (5 samples) a call
    # identification ends at 12480 + (25 + 1 + 17) x 120 = 17640; 'identifying' lasts one revolution more
    # (that revolution's PES still holds the last excitation), so learning shows with the block holding 17760
    assert 17760 < loop.k <= 17760 + 5  # the block holding 17760
    assert ilc.phase == "learning" and ilc.iteration == 1
    h = ilc.history
    # e_0 is the drive's own repeatable PES: its 3 sigma is that of S d (steady state) plus noise
    assert h[0]["rro_3sigma"] == pytest.approx(three_sigma(circular_response(S_EXACT, rro_profile())), rel=0.02)
    assert h[0]["iteration"] == 0 and h[0]["gamma"] == 1.0
    run_ilc(ilc, 5 * 5, loop=loop)
    assert min(x["rro_3sigma"] for x in h[:5]) <= 0.1 * h[0]["rro_3sigma"]
    assert residual_ratio(ilc.z) <= 0.1
    assert ilc.phase == "converged" and ilc.gamma == 0.0  # target None: 2 x noise 3-sigma
    info = ilc.internals()
    assert info["phase"] == 2 and info["modified"] >= 1 and info["worst_case"] < 1
    # the injection is the table: z[j mod N] for the last revolution sent
    j = np.arange(loop.k, loop.k + LOOKAHEAD)
    assert np.array_equal(loop.injection[j - loop.start], ilc.z[j % N])


def test_ilc_compensator_does_not_depend_on_block_size():
    # noise off: the same PES samples give the same tables whatever the blocking
    runs = []
    for blocks in ((5,), (40,), (7, 33, 1)):
        ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT)
        run_ilc(ilc, 14, blocks=blocks)
        # default target 0: never stops; noise off, every error is far above its (zero) noise, so every
        # step is a full one (the running mean of averaged_step_size restarts each time)
        assert all(x["gamma"] == 1.0 for x in ilc.history)
        runs.append(ilc)
    # first window at 12480 + 120 (settle); each iteration: M = 2 revolutions, the wait for the next
    # boundary after first + L, then settle 1: windows end at 12840, 13320, 13800 < 12345 + 14 x 120
    assert runs[0].iteration == 3
    for other in runs[1:]:
        assert other.iteration == runs[0].iteration
        assert np.max(np.abs(other.z - runs[0].z)) < 1e-12


def test_one_iteration_with_exact_inverse_and_the_transitional_revolution():
    # exact S, gamma = 1, no modification (min_magnitude = 0): |1 - S G_f| = 0 (Prop. 2), so e_1 = 0
    # up to the loop transient of the table change; averaging only revolutions that had the new
    # table all along and skipping one transitional revolution leaves 0.962^120 ~ 1 % of that
    # transient (slowest closed-loop pole 0.962): measured e_1 / e_0 = 7e-5
    ratios = []
    for settle in (1, 0):
        ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT, min_magnitude=0.0,
                             settle=settle)
        run_ilc(ilc, 9)
        assert ilc.design.modified == {}
        ratios.append(ilc.history[1]["rro_3sigma"] / ilc.history[0]["rro_3sigma"])
    assert ratios[0] < 1e-3
    assert ratios[1] > 1e-2  # without the skip the transient enters the average (measured 0.14)


def test_snapshot_restore_and_given_response():
    ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=3, response=EXACT)
    assert ilc.phase == "learning"
    run_ilc(ilc, 10)
    state = json.loads(json.dumps(ilc.snapshot()))
    other = IlcCompensator(drive_info(), 30, revolutions=3, response=EXACT)
    other.restore(state)
    assert np.array_equal(other.z, ilc.z) and np.array_equal(other.theta, ilc.theta)
    assert other.iteration == ilc.iteration and other.phase == ilc.phase
    assert other.table_since(10**6) is None  # not injected yet: in effect from nowhere
    assert np.array_equal(other.prime(7).values, ilc.z[np.arange(7, 37) % N])
    assert other.table_since(6) is None and other.table_since(7) == other.table_since(10**6) == 7  # from its first
    fresh = IlcCompensator(drive_info(), LOOKAHEAD)
    fresh.restore(state)  # no identification needed: the response and theta come with the state
    assert fresh.phase == "learning" and fresh.response.to_dict() == EXACT.to_dict()
    fresh.restore(IlcCompensator(drive_info(), LOOKAHEAD).snapshot())  # taken while identifying
    assert fresh.phase == "identifying" and not fresh.z.any()
    with pytest.raises(ParameterError, match="state"):
        fresh.restore({"z": [0.0]})
    with pytest.raises(ParameterError, match="state"):
        fresh.restore({**state, "z": [0.0] * 7})


def test_learning_restarts_when_rro_grows_and_freeze_stops_updates():
    ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT, target_3sigma=0.01,
                         restart_3sigma=0.02)
    loop = run_ilc(ilc, 12)
    assert ilc.phase == "converged"
    stopped_at = ilc.iteration
    run_ilc(ilc, 12, d=rro_profile(seed=5), loop=loop)  # the RRO changes (e.g. a thermal shift)
    gammas = [x["gamma"] for x in ilc.history]
    assert 0.0 in gammas and gammas[-1] == 0.0 and ilc.iteration > stopped_at
    # learning resumed after the stop, with a full step again (the running mean restarts)
    assert 1.0 in gammas[gammas.index(0.0):]
    assert ilc.phase == "converged"
    frozen = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT)
    frozen.freeze()
    run_ilc(frozen, 10)
    assert frozen.iteration == 0 and not frozen.z.any() and len(frozen.history) >= 3


def test_ilc_compensator_survives_lost_blocks():
    ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT)
    run_ilc(ilc, 16, drop=(30, 31, 100))
    assert ilc.iteration >= 3
    assert residual_ratio(ilc.z) <= 0.1


def test_bad_parameters():
    info = drive_info()
    for kw, field in (({"step_size": 0.0}, "step_size"), ({"step_size": 2.0}, "step_size"),
                      ({"revolutions": 1}, "revolutions"), ({"settle": -1}, "settle"),
                      ({"target_3sigma": -0.1}, "target_3sigma"),
                      ({"target_3sigma": 0.02, "restart_3sigma": 0.02}, "restart_3sigma"),
                      ({"bandwidth_hz": 0.0}, "bandwidth_hz"), ({"min_magnitude": -1}, "min_magnitude"),
                      ({"identification_revolutions": 0}, "revolutions"),
                      ({"identification_excitations": 0}, "excitations"), ({"averaging": 0}, "averaging"),
                      ({"excitation_amplitude": 0.6}, "amplitude"),
                      ({"harmonics": [0, 1]}, "harmonics")):
        with pytest.raises(ParameterError, match=field) as err:
            IlcCompensator(info, LOOKAHEAD, **kw)
        assert err.value.field == field and err.value.allowed
    dac = FrequencyResponse(HARMONICS, MODEL.process_sensitivity(EXACT.freq_hz), N, FS, Channel.DAC)
    with pytest.raises(ParameterError, match="REF"):
        IlcCompensator(info, LOOKAHEAD, response=dac)
    with pytest.raises(ParameterError, match="covering"):
        IlcCompensator(info, LOOKAHEAD, response=FrequencyResponse(HARMONICS[:30], S_EXACT[:30], N, FS))
    with pytest.raises(ParameterError, match="sectors"):
        IlcCompensator(info, LOOKAHEAD, response=FrequencyResponse([1, 2], S_EXACT[:2], 60, FS))
    with pytest.raises(ParameterError, match="step_size"):
        robust_modification(EXACT, step_size=2.5)
    with pytest.raises(ParameterError, match="rho"):
        robust_modification(EXACT, rho=0.0)
    with pytest.raises(ParameterError, match="design"):
        robust_modification(EXACT, design=S_EXACT[:3])


def test_plot_ilc_writes_the_papers_figures(tmp_path):
    # Figs. 6-9 of the paper from a short run on the linear loop (exact S given, M = 2); PNG files
    from hil.bench.ilc_plots import plot_ilc

    ilc = IlcCompensator(drive_info(), LOOKAHEAD, revolutions=2, response=EXACT)
    loop, labelled, tables = Loop(seed=3), {}, {0: np.zeros(N)}
    d = rro_profile()
    for _ in range(10):
        loop.run(ilc, N, d)
        tables[ilc.iteration] = ilc.z.copy()
        labelled.setdefault(ilc.iteration, []).append(circular_response(S_EXACT, d - ilc.z))
    history = [{"iteration": i, "error_norm": float(np.linalg.norm(np.mean(r, axis=0))), "noise_norm": 0.0,
                "rro_3sigma_pct": 300 * float(np.std(np.mean(r, axis=0))), "rro_true_3sigma_pct": 0.0}
               for i, r in sorted(labelled.items())]
    files = plot_ilc(tmp_path / "figs", {"history": history}, labelled, ilc, N, tables, S_EXACT)
    assert [f.name for f in files] == ["ilc_fig6_convergence.png", "ilc_fig7_dcrs_pes.png",
                                       "ilc_fig8_error_norm.png", "ilc_fig9_spectrum.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)


@pytest.mark.parametrize("stalled_rule, bound", [(True, (1.0, 1.03)), (False, (1.15, 1.30))])
def test_a_non_synchronous_line_near_a_harmonic_is_averaged_out_not_chased(monkeypatch, stalled_rule, bound):
    """A line at 6.07 x the spin (0.05 track, 0.07 cycles a revolution from harmonic 6) stays in each
    8-revolution average: the averaged error stalls above twice its noise. Reset to full steps on every such
    window (the rule before, ``STALL`` > ``JUMP`` here), the ILC chased the line and ended above the baseline
    (1.198 x the floor of the line and noise alone, the baseline 1.147 x); with the running mean kept once the
    error stalls it averages the line out: 1.015 x. A random drive showed it: 1.18 x, now 1.013 x."""
    import hil.algorithms.ilc as ilc_module
    from hil.algorithms.base import ZeroInjection

    if not stalled_rule:
        monkeypatch.setattr(ilc_module, "STALL", 2.0)
        monkeypatch.setattr(ilc_module, "JUMP", 1.0)

    def final_3sigma(comp, d):
        seen = []
        process = comp.process
        comp.process = lambda k, pes: (seen.append(pes.copy()), process(k, pes))[1]
        Loop(noise=0.002, seed=3).run(comp, 240 * N, d, extra=lambda j: 0.05 * np.sin(2 * np.pi * 6.07 * j / N))
        return three_sigma(np.concatenate(seen)[-60 * N:])

    floor = final_3sigma(ZeroInjection(drive_info(), LOOKAHEAD), np.zeros(N))
    ratio = final_3sigma(IlcCompensator(drive_info(), LOOKAHEAD, revolutions=8, response=EXACT), rro_profile()) / floor
    assert bound[0] <= ratio <= bound[1]

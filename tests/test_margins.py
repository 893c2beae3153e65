"""The margin guard's compiled arithmetic (hil.algorithms.margins_core) against numpy computed here.

References: ``Q(e^jw)`` as the direct sum ``sum_i theta_i e^-jwi``; the loop with the plug-in from its
definition (``G C + G z^-L v``, ``v = -K/(1 - K G_hat)``, ``K = K_o + Q D``, docs/arc.md), and its margins
by the crossing rules of ``frequency_margins`` written out in numpy (python-control agrees with them:
tests/test_repetitive.py::test_frequency_margins_equal_python_control).
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.drive import drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms import margins, margins_core
from hil.algorithms.arc import ArcCompensator
from hil.algorithms.margins import LoopFamily, MarginGuard, frequency_margins, margin_grid
from hil.algorithms.repetitive import plant_from_model

LOOKAHEAD = 5
PERIODS = (78, 134, 23)


@pytest.fixture(scope="module")
def model() -> DriveModel:
    return DriveModel.from_preset(load_preset("perez2008"))


@pytest.fixture(scope="module")
def design(model):
    """The default three-period design at look-ahead 5 (as tests/test_arc.py's)."""
    info = drive_info(load_preset("perez2008"))
    return ArcCompensator(info, LOOKAHEAD, plant_from_model(model, LOOKAHEAD), periods=PERIODS).design


def numpy_margins(loop: np.ndarray, f: np.ndarray) -> tuple[float, float, float, float, float]:
    """The crossing rules in numpy (the implementation before the compiled one)."""
    im, re = loop.imag, loop.real
    i = np.flatnonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (re[:-1] + re[1:] < 0))
    s = im[i] / (im[i] - im[i + 1])
    gains = -20 * np.log10(np.abs(re[i] + s * (re[i + 1] - re[i])))
    mag = np.abs(loop) - 1.0
    j = np.flatnonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))
    t = mag[j] / (mag[j] - mag[j + 1])
    phases = (np.degrees(np.angle(loop[j]) + t * np.angle(loop[j + 1] / loop[j])) + 360.0) % 360.0 - 180.0
    k, m = np.argmin(np.abs(gains)), np.argmin(np.abs(phases))
    return (gains[k], phases[m], np.min(np.abs(1 + loop)), f[j[m]] + t[m] * (f[j[m] + 1] - f[j[m]]),
            f[i[k]] + s[k] * (f[i[k] + 1] - f[i[k]]))


def plugged_loop(design, model, f: np.ndarray, q: np.ndarray) -> np.ndarray:
    th = design.plant.theta(f)
    k = design.k_o(th) + q * design.d(th)
    v = -k / (1 - k * design.plant.response(f))
    g = model.plant_response(f)
    return g * model.controller_response(f) + g * np.exp(-1j * th * LOOKAHEAD) * v


def test_q_series_equals_the_direct_sum(design):
    f = margin_grid(design)
    th = design.plant.theta(f)
    rng = np.random.default_rng(3)
    for taps in (1, 2, 65, 129):
        theta = rng.standard_normal(taps)
        out = np.empty(f.size, dtype=complex)
        margins_core.q_series(theta, 2 * np.cos(th), np.exp(-1j * th), out)
        direct = np.exp(-1j * np.outer(th, np.arange(taps))) @ theta
        # Clenshaw's rounding grows as taps^2 eps at worst: 129^2 x 2.2e-16 = 4e-12 of sum |theta_i|
        assert np.max(np.abs(out - direct)) < 4e-12 * np.sum(np.abs(theta)), taps


def test_plugged_loop_margins_equal_numpy_on_every_slice_size(design, model, monkeypatch):
    f = margin_grid(design)
    family = LoopFamily(design, [model], q_taps=65)
    rng = np.random.default_rng(5)
    for scale in (0.0, 0.01, 0.05):  # Q = 0, a small Q, a Q that breaks the loop (many crossings)
        theta = scale * rng.standard_normal(65)
        q = family.q_response(theta)
        expected = numpy_margins(plugged_loop(design, model, f, q), f)
        for points in (7, 4096, f.size):  # a slice boundary between every crossing's neighbours, or none
            monkeypatch.setattr(margins, "SLICE", points)
            got = family.model_margins(0, q)
            assert got.gain_db == pytest.approx(expected[0], rel=1e-9, abs=1e-9), (scale, points)
            assert got.phase_deg == pytest.approx(expected[1], rel=1e-9, abs=1e-9), (scale, points)
            assert got.stability == pytest.approx(expected[2], rel=1e-9), (scale, points)
            assert got.gain_crossover_hz == pytest.approx(expected[3], rel=1e-9), (scale, points)
            assert got.phase_crossover_hz == pytest.approx(expected[4], rel=1e-9), (scale, points)


def test_a_non_finite_loop_has_no_phase_margin():
    f = np.linspace(1.0, 100.0, 50)
    loop = np.geomspace(3.0, 0.3, 50) * np.exp(-1j * np.linspace(0.1, 3.0, 50))  # |L| crosses 1 once
    assert np.isfinite(frequency_margins(loop, f).phase_deg)
    loop[20] = np.nan
    assert np.isnan(frequency_margins(loop, f).phase_deg)  # fails any floor: an undefined loop is not admitted


def test_degenerate_points_give_nan_not_an_exception():
    f = np.linspace(1.0, 5.0, 5)
    loop = np.array([0.5 + 0.1j, 0.0, 2 - 0.1j, -3 + 0.2j, -0.5 - 0.1j])  # |L| crosses 1 from L = 0 exactly
    m = frequency_margins(loop, f)  # numpy's crossing rules give NaN (the angle of L / 0)
    assert np.isnan(m.phase_deg) and np.isnan(m.gain_db)
    run = margins_core.new_run()  # a run that starts past the grid's first point has no last point to compare
    none = np.empty(0, dtype=complex)
    margins_core.margins_run(loop, none, none, none, none, 0.0, f, 2, 5, run)
    assert run[margins_core.SEEN] == 1 and np.isfinite(run[margins_core.GAIN])  # the crossing between 3 and 4


def numpy_admission(design, models, candidate: np.ndarray, floor) -> tuple[float, int]:
    """The guard's rule from Q = 0 (docs/arc.md), in numpy: the largest step towards ``candidate`` of
    1, 1/2, 3/4, ... (bisection, BISECTIONS halvings) at which every model's margins exceed ``floor``;
    (that step, the model evaluations it took: each stops at the first model that fails)."""
    f = margin_grid(design)
    q_to = np.exp(-1j * np.outer(design.plant.theta(f), np.arange(candidate.size))) @ candidate
    lo, hi, step, evaluations = 0.0, 1.0, 1.0, 0
    for _ in range(margins.BISECTIONS + 1):
        ok = True
        for model in models:
            evaluations += 1
            g, p, *_ = numpy_margins(plugged_loop(design, model, f, step * q_to), f)
            if not (abs(g) > floor[0] and abs(p) > floor[1]):
                ok = False
                break
        lo, hi = (step, hi) if ok else (lo, step)
        if lo == hi:
            break
        step = (lo + hi) / 2
    return lo, evaluations


def test_admission_in_units_of_a_slice_equals_the_rule_in_numpy(design, model, monkeypatch):
    family = LoopFamily(design, [model, model], q_taps=65)
    floor = (1.48, 29.5)
    guard = MarginGuard(family, floor)
    points: list[int] = []
    q_series, margins_run, blend = margins_core.q_series, margins_core.margins_run, margins_core.blend
    monkeypatch.setattr(margins_core, "q_series", lambda t, c, e, out: (points.append(c.size), q_series(t, c, e, out)))
    monkeypatch.setattr(margins_core, "margins_run", lambda *a: (points.append(a[-2] - a[-3]), margins_run(*a)))
    monkeypatch.setattr(margins_core, "blend", lambda *a: (points.append(a[-2] - a[-3]), blend(*a)))
    # Q = 0 leaves 31.1 deg against the floor's 29.5, and a random Q of 1e-4 takes 6 deg off (1e-6: nothing, 6e-4:
    # the loop unstable): a step to it breaks the floor, one of 3/8 keeps it on this seed
    candidate = 1e-4 * np.random.default_rng(8).standard_normal(65)
    guard.start(np.zeros(65), candidate)
    units, admitted = 0, None
    while admitted is None:
        before = len(points)
        admitted = guard.step()
        units += 1
        assert sum(points[before:]) <= margins.SLICE  # one slice of the grid per unit
    lo, evaluations = numpy_admission(design, [model, model], candidate, floor)
    assert lo == 0.375 and guard.limited == 1  # cut short, not refused outright
    np.testing.assert_allclose(admitted, lo * candidate, rtol=1e-12)
    # Q from, Q to, each model evaluation, the applied Q's blend: a pass over the grid each, in slices; and the
    # step that returns the result
    passes = 2 + evaluations + 1
    assert units == passes * -(-family.freq_hz.size // margins.SLICE) + 1

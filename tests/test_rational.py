"""Parametric fit of measured responses (``hil.model.rational``) against the emulated drive's exact S and R."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.model import DriveModel
from firmware_sim.preset import known_presets, load_preset
from hil.core import Channel, ParameterError
from hil.model.rational import RationalModel, fit_path, fit_rational, relative_error
from hil.model.response import FrequencyResponse

PATHS = {"R": (Channel.DAC, 1), "S": (Channel.REF, 0)}  # channel, relative degree
NOISE = 0.03


@pytest.fixture(scope="module", params=known_presets())
def drive(request) -> DriveModel:
    return DriveModel.from_preset(load_preset(request.param))


def exact(m: DriveModel, path: str, freq_hz: np.ndarray) -> np.ndarray:
    return m.process_sensitivity(freq_hz) if path == "R" else m.sensitivity(freq_hz)


def measured(m: DriveModel, path: str, noise: float = 0.0, seed: int = 0) -> tuple[FrequencyResponse, ...]:
    """The commissioning's two grids: broadband ``k fs/(4N)``, ``k = 1..2N`` not a multiple of 4 (fit),
    and the rotation harmonics ``k fs/N``, ``k = 1..N/2`` (validation); relative complex Gaussian
    noise with ``E|n|^2 = noise^2`` and that uncertainty."""
    n, rng = m.preset.sectors, np.random.default_rng(seed)
    broadband = np.arange(1, 2 * n + 1)
    out = []
    for k, sectors in ((broadband[broadband % 4 != 0], 4 * n), (np.arange(1, n // 2 + 1), n)):
        e = noise / np.sqrt(2) * (rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size))
        u = np.full(k.size, noise)
        out.append(FrequencyResponse(k, exact(m, path, k * m.fs_hz / sectors) * (1 + e), sectors, m.fs_hz,
                                     PATHS[path][0], u, u, u))
    return tuple(out)


def test_fit_rational_recovers_a_known_system():
    # 4th order, relative degree 1: a lightly damped pair, a zero outside the unit circle
    truth = RationalModel([1.3, -0.4, 0.2 + 0.7j, 0.2 - 0.7j], [0.97, 0.5, 0.95 * np.exp(0.5j), 0.95 * np.exp(-0.5j)],
                          2.5, 1, 1000.0)
    f = np.linspace(5.0, 500.0, 60)
    model = fit_rational(f, truth.response(f), 1000.0, 4, 1)
    fine = np.linspace(0.5, 500.0, 2000)
    assert np.max(np.abs(model.response(fine) / truth.response(fine) - 1)) < 1e-8
    assert np.max(np.abs(np.sort_complex(model.poles) - np.sort_complex(truth.poles))) < 1e-8
    assert np.max(np.abs(np.sort_complex(model.zeros) - np.sort_complex(truth.zeros))) < 1e-8
    assert model.gain == pytest.approx(2.5, rel=1e-8) and model.delay == 1 and model.fit_error < 1e-10


def test_unstable_poles_are_reflected():
    truth = RationalModel([0.3], [1.2, 0.6], 1.0, 0, 1000.0)
    f = np.linspace(5.0, 500.0, 40)
    model = fit_rational(f, truth.response(f), 1000.0, 2, 0)
    assert model.stable and np.min(np.abs(model.poles - 1 / 1.2)) < 1e-8
    assert model.fit_error > 0.1  # the all-pass part of the reflection cannot be fitted by B


def test_exact_paths_of_every_preset(drive):
    # measured validation RMS relative error (orders chosen):
    #   R: conventional2014 9.9e-5 (10), graham2006 6.9e-5 (10), nss-benchmark 5.2e-7 (22), perez2008 7.4e-4 (10),
    #      shahsavari2014 2.7e-8 (17), untuned-a 8.8e-7 (14), untuned-b 3.7e-8 (37), untuned-c 8.0e-6 (16)
    #   S: conventional2014 2.8e-4 (9), graham2006 2.4e-4 (8), nss-benchmark 7.0e-5 (20), perez2008 3.1e-4 (8),
    #      shahsavari2014 9.3e-5 (15), untuned-a 6.0e-4 (10), untuned-b 2.3e-3 (21), untuned-c 8.1e-4 (11)
    for path, (_, delay) in PATHS.items():
        fit, validation = measured(drive, path)
        model = fit_path(fit, validation, delay)
        assert model.validation_error < 0.02 and model.stable, (path, model.order, model.validation_error)
        assert model.validation_error == pytest.approx(np.sqrt(np.mean(relative_error(model, validation) ** 2)))
        assert np.max(relative_error(model, validation)) < 0.05  # worst measured 1.6e-2 (untuned-b S)


def test_noisy_paths_of_every_preset(drive):
    # 3 % relative noise: validation error ~ the noise (measured 2.8 % .. 3.4 %, seed 0); worst error
    # against the exact response where |S| > 0.3 measured 0.71 dB (nss-benchmark S), 3.2 deg (untuned-b S)
    harmonics = drive.harmonics_hz()
    loud = harmonics[np.abs(drive.sensitivity(harmonics)) > 0.3]
    for path, (_, delay) in PATHS.items():
        fit, validation = measured(drive, path, NOISE)
        model = fit_path(fit, validation, delay)
        ratio = model.response(loud) / exact(drive, path, loud)
        assert model.stable and model.validation_error < 0.05, (path, model.order, model.validation_error)
        assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 1.0, path
        assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 10.0, path


def test_pure_noise_is_not_a_path():
    # random complex "responses": no model explains them (measured validation error ~1.0)
    rng = np.random.default_rng(1)
    fit, validation = (FrequencyResponse(k, rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size),
                                         sectors, 9360.0) for k, sectors in
                       ((np.array([k for k in range(1, 157) if k % 4]), 312), (np.arange(1, 40), 78)))
    assert fit_path(fit, validation, 0).validation_error > 0.5


def test_fit_path_picks_the_lowest_good_order():
    # the lowest order within max(5 % of the best, 1e-3) of the best validation error (measured: 8)
    m = DriveModel.from_preset(load_preset("perez2008"))
    fit, validation = measured(m, "S")
    errors = np.array([np.sqrt(np.mean(relative_error(fit_rational(fit.freq_hz, fit.values, m.fs_hz, n, 0),
                                                      validation) ** 2)) for n in range(1, 40)])  # max_order 117 // 3
    expected = 1 + np.flatnonzero(errors <= errors.min() + max(0.05 * errors.min(), 1e-3))[0]
    chosen = fit_path(fit, validation, 0)
    assert chosen.order == expected and chosen.validation_error == pytest.approx(errors[expected - 1])
    assert chosen.fit_error < 1e-3


def test_lines_without_an_estimate_are_no_points_of_the_fit():
    # a measurement leaves a line it could not excite at zero (no estimate); |H_fit / 0 - 1| would be
    # infinite at any weight, and the path refused: the fit is the one of the other lines, exactly
    m = DriveModel.from_preset(load_preset("perez2008"))
    fit, validation = measured(m, "S")
    holed = [FrequencyResponse(r.harmonics, np.where(np.arange(r.harmonics.size) == 5, 0, r.values), r.sectors,
                               r.fs_hz, r.channel) for r in (fit, validation)]
    ours = fit_path(*holed, 0)
    without = fit_path(*(r.lines(np.arange(r.harmonics.size) != 5) for r in (fit, validation)), 0)
    assert np.isfinite(ours.validation_error) and ours.validation_error < 1e-3
    assert ours.order == without.order and ours.validation_error == without.validation_error


def test_bad_arguments():
    m = DriveModel.from_preset(load_preset("perez2008"))
    fit, validation = measured(m, "S")
    cases = [(lambda: fit_rational([100.0], [1.0], 9360.0, 0, 0), "order"),
             (lambda: fit_rational([100.0, 200.0], [1.0, 1.0], 9360.0, 1, -1), "delay"),
             (lambda: fit_rational([100.0, 5000.0], [1.0, 1.0], 9360.0, 1, 0), "freq_hz"),
             (lambda: fit_rational([100.0, 200.0], [1.0, 0.0], 9360.0, 1, 0), "values"),
             (lambda: fit_rational([100.0, 200.0], [1.0, 1.0], 9360.0, 1, 0, [0.0, 0.0]), "weights"),
             (lambda: fit_path(fit, validation, 0, patience=0), "patience"),
             (lambda: fit_path(fit, measured(m, "R")[1], 0), "validation"),
             (lambda: fit_path(fit, validation, 0, max_order=0), "max_order")]
    for call, field in cases:
        with pytest.raises(ParameterError) as err:
            call()
        assert err.value.field == field

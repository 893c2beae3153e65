"""The oracle drive model: a :class:`~hil.model.drive_model.DriveModelFile` built from the emulator's truth.

What commissioning would measure if it measured perfectly, for the method benches' ``--model truth``
and for scoring commissioning (``hil bench commission``). Only a bench may build it: it reads the
emulated drive's insides (``firmware_sim``), which the compensator never sees. It holds the exact
``S`` and ``R`` at the harmonics and on the finer grid (zero uncertainty), their exact pole-zero
models, the repeatable PES of the drive's runout, the floor (same drive and seed, RRO off), each
harmonic's line noise in an ``M``-revolution mean, and the periodic lines at the PES.

Each field and how it is computed: ``docs/benches.md`` ("The oracle model").
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import control
import numpy as np

from firmware_sim.drive import EmulatedDrive, drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import Preset, load_preset
from hil.algorithms.spectrum import baseline_statistics
from hil.core import Channel
from hil.model.drive_model import DriveModelFile, PeriodicLine
from hil.model.rational import RationalModel, zpk_of_state_space
from hil.model.response import FrequencyResponse, all_harmonics

from .ilc import true_rro

#: the fit grid of commissioning is this many times finer than the rotation harmonics
GRID = 4
#: largest RMS relative error of the pole-zero form against the exact responses that is accepted
MAX_ZPK_ERROR = 1e-4


def _preset(preset: str | Path | Preset) -> Preset:
    return preset if isinstance(preset, Preset) else load_preset(preset)


def grid_harmonics(sectors: int) -> np.ndarray:
    """Lines ``j = 1 .. 2N`` of period ``4N``, without the multiples of 4 (the rotation harmonics)."""
    grid = np.arange(1, GRID * sectors // 2 + 1)
    return grid[grid % GRID != 0]


def exact_paths(m: DriveModel) -> tuple[RationalModel, RationalModel]:
    """Pole-zero forms ``(S, R)`` of the drive's exact closed loops, errors against the exact responses set."""
    p = m.preset
    r_ss = control.feedback(m.plant, m.controller)
    s_ss = control.feedback(1, m.plant * m.controller)
    n = p.sectors
    f_grid = grid_harmonics(n) * p.fs_hz / (GRID * n)
    f_harm = all_harmonics(n) * p.spin_hz
    out = []
    for name, ss, exact in (("S", s_ss, m.sensitivity), ("R", r_ss, m.process_sensitivity)):
        model = zpk_of_state_space(ss)
        errs = [float(np.sqrt(np.mean(np.abs(model.response(f) / exact(f) - 1) ** 2))) for f in (f_grid, f_harm)]
        if not max(errs) <= MAX_ZPK_ERROR:
            raise ValueError(f"{p.name}: pole-zero form of the exact {name} misses it by {max(errs):.2e} RMS "
                             f"(accepted up to {MAX_ZPK_ERROR:g})")
        out.append(dataclasses.replace(model, fit_error=errs[0], validation_error=errs[1]))
    return out[0], out[1]


def truth_lines(p: Preset, m: DriveModel) -> tuple[PeriodicLine, ...]:
    """The preset's periodic disturbances as lines of the PES (``|S| a`` at the output, ``|R| a`` at the input)."""
    lines = []
    for per in p.periodic:
        path = m.sensitivity if per.at == "output" else m.process_sensitivity
        lines.append(PeriodicLine(float(per.freq_hz), float(p.fs_hz / per.freq_hz),
                                  float(abs(path([per.freq_hz])[0]) * per.amplitude)))
    return tuple(sorted(lines, key=lambda ln: ln.freq_hz))


def floor_run(p: Preset, seed: int, plant_index: int, first_revolution: int, revolutions: int,
              repeatable: bool = False) -> np.ndarray:
    """PES of the same drive and noise (RRO off unless ``repeatable``), revolutions ``[first, first + M)``, (M, N)."""
    n = p.sectors
    pes = EmulatedDrive(p, seed=seed, plant_index=plant_index, repeatable=repeatable).run(
        (first_revolution + revolutions) * n)
    return pes.reshape(-1, n)[first_revolution:]


def truth_model(preset: str | Path | Preset, plant_index: int = 0, seed: int = 1, revolutions: int = 256,
                first_revolution: int = 0, revolution: int | None = None) -> DriveModelFile:
    """The oracle model of one emulated drive (see the module doc).

    Parameters
    ----------
    preset : name, .toml path or :class:`~firmware_sim.preset.Preset`
    plant_index : the uncertain plant drawn (0 nominal), as ``firmware-sim --plant-index``
    seed : the drive's noise seed (``firmware-sim --seed``): the floor's noise
    revolutions : revolutions of the floor and baseline runs, and ``M`` of ``rro_line_noise``
    first_revolution : first revolution of those runs (the drive's revolution index)
    revolution : revolution whose RRO table ``rro`` shows (default ``first_revolution``)
    """
    p = _preset(preset)
    m = DriveModel.from_preset(p, plant_index)
    n, fs = p.sectors, p.fs_hz
    h = all_harmonics(n)
    s_h, r_h = m.sensitivity(h * p.spin_hz), m.process_sensitivity(h * p.spin_hz)
    g = grid_harmonics(n)
    f_g = g * fs / (GRID * n)
    s_model, r_model = exact_paths(m)
    responses = {
        "s_measured": FrequencyResponse(h, s_h, n, fs, Channel.REF),
        "r_measured": FrequencyResponse(h, r_h, n, fs, Channel.DAC),
        "s_grid": FrequencyResponse(g, m.sensitivity(f_g), GRID * n, fs, Channel.REF),
        "r_grid": FrequencyResponse(g, m.process_sensitivity(f_g), GRID * n, fs, Channel.DAC),
    }
    rev = first_revolution if revolution is None else revolution
    table = EmulatedDrive(p, seed=seed, plant_index=plant_index).truth(rev)["rro_track"]
    floor = floor_run(p, seed, plant_index, first_revolution, revolutions)
    base = floor_run(p, seed, plant_index, first_revolution, revolutions, repeatable=True)
    floor_3sigma = 3.0 * float(np.std(floor))
    return DriveModelFile(
        info=drive_info(p), rro=true_rro(s_h, table, np.zeros(n)), baseline_pes_3sigma=3.0 * float(np.std(base)),
        floor_3sigma=floor_3sigma, rro_line_noise=baseline_statistics(floor).harmonic_stderr,
        s_model=s_model, r_model=r_model, lines=truth_lines(p, m), source="truth",
        commissioning={"seconds": 0.0, "baseline_revolutions": int(revolutions),
                       "first_revolution": int(first_revolution), "seed": int(seed), "plant_index": int(plant_index),
                       "floor_nrro_3sigma_track": float(baseline_statistics(floor).floor_3sigma),
                       "rro_revolution": int(rev)},
        **responses)

"""S measured through the CAN link (REF channel multisine) against the drive's exact S (noise off)."""

import tomllib

import numpy as np
import pytest

from firmware_sim.model import DriveModel
from firmware_sim.preset import PRESET_DIR, load_preset
from hil.algorithms.identification import ShapedMeasurement
from hil.bench.harness import drive_process
from hil.core import Channel
from hil.protocol.link import Link
from hil.runtime.loop import CompensatorLoop


def _quiet_preset(tmp_path):
    text = (PRESET_DIR / "graham2006.toml").read_text()
    text = text.replace("force_noise = 1.2e-4", "force_noise = 0.0")
    text = text.replace("sensor_noise_track = 0.008", "sensor_noise_track = 0.0")
    assert tomllib.loads(text)["disturbances"]["sensor_noise_track"] == 0.0
    path = tmp_path / "graham2006-quiet.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_multisine_through_the_link_matches_exact_s(tmp_path):
    # Noise off, the error is the drive's own quantisation: 12-bit PES and, dominant below 1 kHz, the
    # 14-bit DAC through R = G S. Undithered it repeats every revolution and does not average: one
    # equal-line multisine left 1.6-16 % at harmonics 1-3 (|S| = -23 dB at 70 Hz). Here a first pass
    # (4 excitations x 1 revolution per sign) shapes the lines of the second by (1 + u) / |S_hat|, so every
    # PES line is 14-20 LSB within the 0.5-track REF full scale, and the second pass runs 128
    # multisines with different random phases: the quantisation error differs between them and averages
    # as 1 / sqrt(128) (per estimate 4-5 % at harmonics 1-5, 0.25 % above harmonic 20).
    path = _quiet_preset(tmp_path)
    with drive_process(str(path), seed=1) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=120)
            full = loop.info.full_scale(Channel.REF)
            meas = ShapedMeasurement(loop.info, loop.lookahead, Channel.REF, amplitude=full, first_revolutions=1,
                                     first_excitations=4, revolutions=1, excitations=128, settle=1)
            loop.engage(meas, ramp_in=False)
            loop.run(lambda k, p: meas.done, seconds=120)
            loop.disengage()
    fr = meas.result()
    exact = DriveModel.from_preset(load_preset(path)).sensitivity(fr.freq_hz)
    ratio = fr.values / exact
    # issue acceptance: within 1 % in magnitude and 1 degree in phase at every harmonic, noise off
    # (measured: 0.39 % and 0.24 degree at worst)
    assert np.max(np.abs(np.abs(ratio) - 1)) < 0.01
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 1.0
    # the PES lines of the shaped pass stand well above the 12-bit PES LSB (2/2048 track) everywhere
    # (measured 14.4 LSB at least, median 19)
    x = np.abs(np.fft.fft(meas.excitation, axis=1)[:, fr.harmonics]) * 2 / loop.info.sectors
    x[:, -1] /= 2  # the Nyquist line holds the whole cosine
    assert np.min(x * np.abs(exact)) > 10 * loop.info.pes_lsb_track
    # and the bounds (3-sigma of the mean over the 128 estimates, 0.8 % at most) cover the error they
    # describe: measured at 59 of 60 harmonics
    inside = np.abs(ratio - 1) <= fr.relative_uncertainty
    assert inside.mean() >= 0.9

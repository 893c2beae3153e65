"""Presets load, validate, and describe drives like the papers' (numbers from the issue and the papers)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from firmware_sim.model import DriveModel
from firmware_sim.preset import PresetError, known_presets, load_preset, parse_preset

SHIPPED = ["conventional2014", "graham2006", "nss-benchmark", "perez2008", "shahsavari2014", "untuned-a",
           "untuned-b", "untuned-c"]


def test_shipped_presets_are_known():
    assert known_presets() == SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_every_drive_is_stable_with_margins(name):
    m = DriveModel.from_preset(load_preset(name))
    gm, pm = m.margins()
    assert m.is_stable()
    assert gm > 4.0 and pm > 20.0  # a drive maker's track-following loop; ours are 6.7-9.5 dB, 30-39 deg


def test_graham2006_figures():
    # Graham & de Callafon (2006) Table I: 4200 rpm, N = 120, fs = 8.4 kHz, track pitch 8 uin
    p = load_preset("graham2006")
    assert (p.rpm, p.sectors, p.fs_hz) == (4200.0, 120, 8400.0)
    assert p.track_pitch_m == pytest.approx(8 * 25.4e-9)
    m = DriveModel.from_preset(p)
    s = np.abs(m.sensitivity(m.harmonics_hz()))
    assert s[0] < 0.1  # |S| small at 70 Hz, deep inside the servo bandwidth (their Fig. 4)
    assert s.max() > 1.0  # and above 1 in the mid band


def test_perez2008_periods():
    # Perez-Arancibia et al.: fs = 9.36 kHz, N = 78; disturbance periods of 134 and 23 samples
    p = load_preset("perez2008")
    assert p.fs_hz == pytest.approx(9360.0) and p.sectors == 78
    periods = sorted(round(p.fs_hz / d.freq_hz) for d in p.periodic)
    assert periods == [23, 134]


def test_nss_benchmark_figures():
    p = load_preset("nss-benchmark")
    assert p.fs_hz == pytest.approx(26400.0)
    assert [m.freq_hz for m in p.modes] == [90, 3000, 4100, 5000, 7000, 12300, 16400]
    assert p.plant_gain == pytest.approx(1.0 / 1e-3 / 0.254e-6)  # Kf/m per track
    assert p.sensor_noise_track == 0.015
    assert dict(p.rro.lines) == {1: 0.15, 2: 0.03, 3: 0.006}


def test_plant_variation_draws_within_2_percent():
    p = load_preset("shahsavari2014")
    nominal = [m.freq_hz for m in p.modes]
    from firmware_sim.model import varied_modes

    for i in range(1, 51):
        f = [m.freq_hz for m in varied_modes(p, i)]
        assert f[0] == nominal[0]
        assert np.all(np.abs(np.array(f[1:]) / nominal[1:] - 1) <= 0.02 + 1e-12)
    assert varied_modes(p, 3) == varied_modes(p, 3) != varied_modes(p, 4)


def _preset_table():
    import tomllib

    from firmware_sim.preset import PRESET_DIR

    return tomllib.loads((PRESET_DIR / "graham2006.toml").read_text())


@pytest.mark.parametrize("path, value, field", [
    (("drive", "sectors"), 3, "drive.sectors"),
    (("drive", "rpm"), -1.0, "drive.rpm"),
    (("plant", "gain"), "big", "plant.gain"),
    (("converters", "injection_limit"), 1.5, "converters.injection_limit"),
])
def test_bad_field_is_named_with_its_range(path, value, field):
    data = _preset_table()
    data[path[0]][path[1]] = value
    with pytest.raises(PresetError, match=field.replace(".", r"\.")):
        parse_preset(data)


def test_rro_above_nyquist_is_refused():
    data = _preset_table()
    data["disturbances"]["rro"]["harmonics"] = [1, 61]
    with pytest.raises(PresetError, match="sectors/2 = 60"):
        parse_preset(data)


def test_unknown_preset_lists_known_ones():
    with pytest.raises(PresetError, match="graham2006.*perez2008"):
        load_preset("nosuchdrive")


@pytest.mark.parametrize("name", ["graham2006", "untuned-a", "untuned-b", "untuned-c"])
@pytest.mark.slow
def test_describe_json_cli(name):
    out = subprocess.run([sys.executable, "-m", "firmware_sim.cli", "--preset", name, "--describe",
                          "--json"], capture_output=True, text=True, check=True).stdout
    d = json.loads(out)
    for key in ("preset", "fs_hz", "sectors", "rpm", "track_pitch_m", "gain_margin_db", "phase_margin_deg",
                "busload_pct"):
        assert key in d
    assert d["busload_pct"] <= 60.0 and d["stable"]


def test_untuned_presets_span():
    # drives nobody tuned the compensator for: 8-60 kHz, 100-500 sectors, resonances near / above Nyquist,
    # RRO flat or decaying up to N/2, lines at the output and the input, sensor noise from none to large
    a, b, c = (load_preset(f"untuned-{x}") for x in "abc")
    assert (a.fs_hz, a.sectors) == (12000.0, 100) and (b.fs_hz, b.sectors) == (60000.0, 500)
    assert (c.fs_hz, c.sectors) == (19200.0, 256)
    for p in (a, b, c):
        assert 8e3 <= p.fs_hz <= 60e3 and 100 <= p.sectors <= 500
        assert p.rro.harmonics[1] == p.sectors // 2
        assert any(m.freq_hz > p.fs_hz / 2 for m in p.modes) and len(p.modes) - 1 <= 16
    assert len(b.modes) - 1 >= 10 and b.rro.decay == 0.0 and b.sensor_noise_track == 0.0 and not b.periodic
    assert len(c.periodic) == 2 and c.sensor_noise_track >= 0.02
    assert {ln.at for ln in a.periodic + c.periodic} == {"output", "input"}

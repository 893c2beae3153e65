"""Worst-case bus load: frame bit counts and the classic/FD choice for the papers' drives."""

import pytest

from hil.core import ParameterError
from hil.protocol.busload import busload, choose_layout, frame_bits, frame_time

# Hand computation (independent of the code):
# classic 8-byte frame: 8*8 + 44 + floor((34 + 64 - 1)/4) = 132 bits, + 3 intermission = 135 bits.
# FD 64-byte frame, BRS: nominal 17 (SOF..BRS) + 4 stuff + 10 (CRC del, ACK, ACK del, EOF) + 3 = 34 bits;
# data rate 5 (ESI, DLC) + 512 + (floor((22 + 512 - 1)/4) - 4 = 129) + 4 (stuff count) + 21 (CRC)
# + 7 fixed stuff bits = 678 bits.
CLASSIC_8 = 135e-6  # s at 1 Mbit/s
FD_64 = 34e-6 + 678 / 5e6  # s at 1 / 5 Mbit/s = 169.6 us


def test_frame_bits():
    assert frame_bits(8) == (132, 0)
    assert frame_bits(0) == (44 + 8, 0)  # floor(33/4) = 8 stuff bits
    assert frame_bits(64, fd=True) == (31, 678)
    # FD 8 bytes (CRC-17): 5 + 64 + (floor(85/4) - 4 = 17) + 4 + 17 + 6 fixed stuff bits = 113
    assert frame_bits(8, fd=True) == (31, 113)
    assert frame_time(8) == pytest.approx(CLASSIC_8, rel=1e-12)
    assert frame_time(64, fd=True) == pytest.approx(FD_64, rel=1e-12)
    for n, fd in ((9, False), (-1, False), (10, True), (65, True)):
        with pytest.raises(ParameterError):
            frame_bits(n, fd)


@pytest.mark.parametrize("fs_hz, sectors, expected_pct", [
    (8400.0, 120, (2 * 8400 / 5 + 3 * 70) * 135 / 1e6 * 100),  # graham2006: 48.195 %
    (9360.0, 78, (2 * 9360 / 5 + 3 * 120) * 135 / 1e6 * 100),  # perez2008: 55.404 %
])
def test_papers_drives_fit_classic(fs_hz, sectors, expected_pct):
    load = busload(fs_hz, sectors)
    assert load["busload_pct"] == pytest.approx(expected_pct, rel=1e-12)
    assert load["busload_pct"] == pytest.approx({8400.0: 48.195, 9360.0: 55.404}[fs_hz], abs=1e-9)
    assert load["busload_pct"] <= 60.0 and not choose_layout(fs_hz, sectors)
    assert load["frames_per_s"]["PES_BATCH"] == fs_hz / 5 == load["frames_per_s"]["INJ_BATCH"]
    assert load["frames_per_s"]["DRIVE_SYNC"] == pytest.approx(fs_hz / sectors)


@pytest.mark.parametrize("fs_hz, sectors, classic_pct, fd_pct", [
    # 7200 rpm (120 rev/s): classic 2 * fs/5 + 360 frames of 135 us; FD 2 * fs/40 of 169.6 us + 360 of 135 us
    (26400.0, 220, 147.42, (2 * 660 * FD_64 + 360 * CLASSIC_8) * 100),  # 27.2472 %
    (50400.0, 420, 277.02, (2 * 1260 * FD_64 + 360 * CLASSIC_8) * 100),  # 47.5992 %
])
def test_fast_drives_need_fd(fs_hz, sectors, classic_pct, fd_pct):
    assert busload(fs_hz, sectors)["busload_pct"] == pytest.approx(classic_pct, rel=1e-12)
    fd = busload(fs_hz, sectors, fd=True)
    assert fd["batch"] == 40 and fd["frames_per_s"]["PES_BATCH"] == fs_hz / 40
    assert fd["busload_pct"] == pytest.approx(fd_pct, rel=1e-12)
    assert choose_layout(fs_hz, sectors)


def test_bad_arguments():
    with pytest.raises(ParameterError):
        busload(0.0, 120)
    with pytest.raises(ParameterError):
        busload(8400.0, 120, data_bitrate=0.0)
    with pytest.raises(ParameterError):  # FD at 200 kHz: 2 * 5000 frames of 169.6 us = 170 %
        choose_layout(200e3, 400)

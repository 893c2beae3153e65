"""Worst-case CAN bus load of the protocol, to choose the classic or the FD layout.

Bit counts are worst case (maximum stuffing), 11-bit standard ids, and every frame is
followed by the 3-bit intermission (ISO 11898-1 interframe space), which is bus time no
other frame can use. The load counts the steady streams: PES and one injection stream
at ``fs / B`` frames/s each, and DRIVE_SYNC, DRIVE_STATUS and COMP_HEARTBEAT once per
revolution each (ENGAGE, INFO_* are one-off and left out). The per-revolution messages
are classic 8-byte frames in both layouts (the DBC declares them StandardCAN).
"""

from __future__ import annotations

from hil.core import ParameterError

from .codec import database, layout

INTERMISSION_BITS = 3  # interframe space after every frame
FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # payload sizes a DLC can code
LIMIT_PCT = 60.0  # bus load above which the classic layout is not used


def frame_bits(n_bytes: int, fd: bool = False) -> tuple[int, int]:
    """Worst-case bits of one data frame (SOF to EOF) as ``(nominal-rate bits, data-rate bits)``.

    Classic (data-rate bits 0): ``8 n + 44 + floor((34 + 8 n - 1) / 4)``, i.e. 44 fixed bits
    (SOF, id 11, RTR, IDE, r0, DLC 4, CRC 15, CRC and ACK delimiters, ACK slot, EOF 7) and
    one stuff bit per 4 bits after the first 5 of the 34 + 8 n stuffed bits (Davis et al.,
    "CAN schedulability analysis: refuted, revisited and revised", Real-Time Systems 2007).

    FD with bit-rate switch, ISO 11898-1:2015 FD base frame format: at the nominal rate
    SOF, id 11, RRS, IDE, FDF, res, BRS (17 bits, at most 4 dynamic stuff bits) and, after
    the CRC, CRC delimiter, ACK slot, ACK delimiter, EOF 7 (10 bits); at the data rate ESI,
    DLC 4 and the data (5 + 8 n bits, plus the rest of the floor((17 + 5 + 8 n - 1) / 4)
    worst-case dynamic stuff bits, which end with the data field), the stuff count (4 bits)
    and the CRC (17 bits up to 16 bytes, 21 above) with their fixed stuff bits: one before
    the stuff count and one after every 4 bits, ceil((4 + crc) / 4) = 6 or 7.
    """
    if fd:
        if n_bytes not in FD_SIZES:
            raise ParameterError("n_bytes", n_bytes, f"one of {FD_SIZES} for CAN FD")
        stuff = (17 + 5 + 8 * n_bytes - 1) // 4
        crc = 17 if n_bytes <= 16 else 21
        nominal_stuff = min(stuff, (17 - 1) // 4)  # slow bits first: the worst case in time
        data = 5 + 8 * n_bytes + (stuff - nominal_stuff) + 4 + crc + -(-(4 + crc) // 4)
        return 17 + nominal_stuff + 10, data
    if not 0 <= n_bytes <= 8:
        raise ParameterError("n_bytes", n_bytes, "0..8 for classic CAN")
    return 8 * n_bytes + 44 + (34 + 8 * n_bytes - 1) // 4, 0


def frame_time(n_bytes: int, fd: bool = False, nominal_bitrate: float = 1e6,
               data_bitrate: float = 5e6) -> float:
    """Bus time [s] of one worst-case frame and its intermission."""
    nominal, data = frame_bits(n_bytes, fd)
    return (nominal + INTERMISSION_BITS) / nominal_bitrate + data / data_bitrate


def busload(fs_hz: float, sectors: int, fd: bool = False, nominal_bitrate: float = 1e6,
            data_bitrate: float = 5e6) -> dict:
    """Worst-case bus load of a drive sampled at ``fs_hz`` with ``sectors`` per revolution.

    Returns ``{"fd", "batch", "frames_per_s": {message: rate}, "frame_time_s": {message: s},
    "busload_pct"}``; messages are PES_BATCH, INJ_BATCH (one injection stream), DRIVE_SYNC,
    DRIVE_STATUS and COMP_HEARTBEAT.
    """
    for name, value in (("fs_hz", fs_hz), ("sectors", sectors), ("nominal_bitrate", nominal_bitrate),
                        ("data_bitrate", data_bitrate)):
        if not value > 0:
            raise ParameterError(name, value, "> 0")
    batch, pes_id, inj_ids = layout(fd)
    db = database()
    revolutions = fs_hz / sectors
    sizes = {"PES_BATCH": (db.get_message_by_frame_id(pes_id), fs_hz / batch),
             "INJ_BATCH": (db.get_message_by_frame_id(next(iter(inj_ids.values()))), fs_hz / batch)}
    sizes |= {name: (db.get_message_by_name(name), revolutions)
              for name in ("DRIVE_SYNC", "DRIVE_STATUS", "COMP_HEARTBEAT")}
    rates = {name: rate for name, (_, rate) in sizes.items()}
    times = {name: frame_time(m.length, m.is_fd, nominal_bitrate, data_bitrate)
             for name, (m, _) in sizes.items()}
    load = sum(rates[name] * times[name] for name in rates)
    return {"fd": fd, "batch": batch, "frames_per_s": rates, "frame_time_s": times, "busload_pct": 100 * load}


def choose_layout(fs_hz: float, sectors: int, limit_pct: float = LIMIT_PCT) -> bool:
    """True (FD) when the classic layout's load exceeds ``limit_pct`` at 1 Mbit/s; FD is 1/5 Mbit/s.

    Raises ParameterError when even the FD layout exceeds the limit.
    """
    if busload(fs_hz, sectors)["busload_pct"] <= limit_pct:
        return False
    fd = busload(fs_hz, sectors, fd=True)["busload_pct"]
    if fd > limit_pct:
        raise ParameterError("fs_hz", fs_hz, f"a rate whose FD bus load ({fd:.1f} %) is <= {limit_pct} %")
    return True

"""``firmware-sim``: run an emulated drive on a CAN link, or describe it.

    firmware-sim --preset graham2006 --describe --json
    firmware-sim --preset graham2006 --link socketcand://127.0.0.1:29536 --mode lockstep --seed 1
    firmware-sim --preset perez2008 --link socketcan://vcan0 --mode realtime
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from typing import TYPE_CHECKING
from urllib.parse import urlparse

import numpy as np

from .preset import PresetError, known_presets, load_preset

if TYPE_CHECKING:
    from .drive import EmulatedDrive
    from .ports import Port


def describe(drive: EmulatedDrive) -> dict:
    """Facts and ground truth of a drive, as printed by ``--describe``."""
    from hil.protocol.busload import busload, choose_layout

    p, m = drive.preset, drive.model
    gm, pm = m.margins()
    fd = choose_layout(p.fs_hz, p.sectors)
    load = busload(p.fs_hz, p.sectors, fd=fd)
    f = m.harmonics_hz()
    s = m.sensitivity(f)
    return {
        "preset": p.name, "description": p.description, "source": p.source,
        "fs_hz": p.fs_hz, "sectors": p.sectors, "rpm": p.rpm, "spin_hz": p.spin_hz,
        "track_pitch_m": p.track_pitch_m, "gain_margin_db": round(gm, 3), "phase_margin_deg": round(pm, 3),
        "stable": m.is_stable(), "can_fd": fd, "busload_pct": round(load["busload_pct"], 2),
        "sensitivity_first_harmonic_db": round(float(20 * np.log10(abs(s[0]))), 2),
        "sensitivity_peak": round(float(np.abs(s).max()), 3),
        "sensitivity_peak_hz": float(f[np.argmax(np.abs(s))]),
        "info": drive.info.to_dict(),
    }


def truth(drive: EmulatedDrive, freq_hz: list[float] | None, revolution: int) -> dict:
    """Ground truth: exact S and R at ``freq_hz`` (default the harmonics), true RRO per sector."""
    m = drive.model
    f = np.asarray(freq_hz if freq_hz else m.harmonics_hz(), dtype=float)
    s, r = m.sensitivity(f), m.process_sensitivity(f)
    return {"preset": drive.preset.name, "freq_hz": f.tolist(),
            "sensitivity": {"re": s.real.tolist(), "im": s.imag.tolist()},
            "process_sensitivity": {"re": r.real.tolist(), "im": r.imag.tolist()},
            "revolution": revolution, "rro_track": drive.truth(revolution)["rro_track"].tolist()}


LINK_ALLOWED = "socketcand://HOST:PORT (PORT 0: a free one) or socketcan://CHANNEL"


class UsageError(ValueError):
    """Bad input: one line on stderr naming the option, the value and what is allowed; exit status 2."""

    def __init__(self, field: str, value: object, allowed: str, why: str = ""):
        super().__init__(f"{field} {str(value)!r}: {why + '; ' if why else ''}allowed: {allowed}")


def open_port(link: str, lockstep: bool = False) -> Port:
    """``socketcand://HOST:PORT`` (this process serves it; to clients that coalesce their writes in
    ``lockstep``) or ``socketcan://CHANNEL``."""
    from .ports import BusPort, SocketcandServer

    url = urlparse(link)
    if url.scheme == "socketcand":
        try:
            port = url.port or 0
        except ValueError as exc:  # out of range, not a number
            raise UsageError("--link", link, LINK_ALLOWED, str(exc)) from None
        try:
            return SocketcandServer(url.hostname or "127.0.0.1", port, coalescing=lockstep)
        except OSError as exc:
            raise UsageError("--link", link, "a free local address to listen on (PORT 0 picks one)",
                             exc.strerror or str(exc)) from None
    if url.scheme == "socketcan":
        import can

        channel = url.netloc or url.path.lstrip("/")
        try:
            return BusPort(can.Bus(interface="socketcan", channel=channel, fd=True))
        except (OSError, can.CanError) as exc:
            raise UsageError("--link", link, "an existing SocketCAN interface (tools/vcan-up.sh brings up vcan0)",
                             str(exc)) from None
    raise UsageError("--link", link, LINK_ALLOWED, f"unknown scheme {url.scheme!r}" if url.scheme else "no scheme")


def _frequencies(text: str | None) -> list[float] | None:
    if not text:
        return None
    try:
        freq = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError("--freq", text, "comma-separated frequencies in Hz, e.g. 70,140.5") from None
    if not all(np.isfinite(f) and f >= 0 for f in freq):
        raise UsageError("--freq", text, "finite frequencies >= 0 Hz")
    return freq


def _load(name: str):
    try:
        return load_preset(name)
    except PresetError as exc:
        raise UsageError("--preset", name, "a shipped preset name (see --help) or a path to a preset .toml file",
                         str(exc)) from None
    except OSError as exc:  # a directory named *.toml, no permission, ...
        raise UsageError("--preset", name, "a readable preset .toml file", exc.strerror or str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="firmware-sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="graham2006", help=f"name ({', '.join(known_presets())}) or .toml path")
    ap.add_argument("--describe", action="store_true", help="print the drive's facts and exit")
    ap.add_argument("--json", action="store_true", help="with --describe: one JSON object")
    ap.add_argument("--truth", action="store_true", help="print exact S, R and the true RRO as JSON and exit")
    ap.add_argument("--freq", default=None, help="with --truth: comma-separated frequencies [Hz] (default harmonics)")
    ap.add_argument("--revolution", type=int, default=0, help="with --truth: revolution of the RRO profile")
    ap.add_argument("--link", default="socketcand://127.0.0.1:29536")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--policy", choices=("hold", "zero"), default="hold", help="late injection policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant-index", type=int, default=0, help="uncertain plant draw (0 = nominal)")
    ap.add_argument("--no-rro", action="store_true", help="switch repeatable content off (the floor run)")
    ap.add_argument("--rro-seed", type=int, default=None, help="another RRO profile (head/track) than the preset's")
    ap.add_argument("--seconds", type=float, default=None, help="stop by itself after this long")
    ap.add_argument("--watchdog", type=float, default=1.0, help="seconds without frames before ramp-out")
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority for the real-time loop (0: off)")
    ap.add_argument("--busy-poll", action="store_true", help="real time: read the link without waiting (spins a core)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    try:
        return _run(args)
    except UsageError as exc:
        print(f"firmware-sim: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # stdout closed early (| head): stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _run(args: argparse.Namespace) -> int:
    for name in ("seconds", "watchdog"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise UsageError(f"--{name}", value, "a number of seconds > 0")
    for name in ("seed", "plant_index", "revolution"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')}", getattr(args, name), "an integer >= 0")
    preset = _load(args.preset)
    if args.rro_seed is not None:
        preset = dataclasses.replace(preset, rro=dataclasses.replace(preset.rro, seed=args.rro_seed))
    from .drive import EmulatedDrive  # the model (scipy, numba): after the arguments are checked

    try:
        drive = EmulatedDrive(preset, seed=args.seed, plant_index=args.plant_index, repeatable=not args.no_rro)
    except PresetError as exc:
        raise UsageError("--preset", args.preset, "a preset describing a stable drive", str(exc)) from None
    if args.truth:
        print(json.dumps(truth(drive, _frequencies(args.freq), args.revolution)))
        return 0
    if args.describe:
        d = describe(drive)
        if args.json:
            print(json.dumps(d))
        else:
            for k, v in d.items():
                print(f"{k:32s} {v}")
        return 0
    from .node import DriveNode
    from .ports import SocketcandServer

    port = open_port(args.link, lockstep=args.mode == "lockstep")
    node = DriveNode(drive, port, mode=args.mode, policy=args.policy, watchdog_s=args.watchdog,
                     busy_poll=args.busy_poll)
    drive.run(0)  # compile the servo loop before announcing readiness
    from hil.runtime.priority import raise_priority

    sched = raise_priority(args.rt_priority)
    where = args.link
    if isinstance(port, SocketcandServer):  # lockstep: throughput counts, not latency (hil.protocol.link)
        where = f"socketcand://{port.address[0]}:{port.address[1]}" + ("?tcp_tune=0" if port.coalescing else "")
    print(json.dumps({"ready": where, "preset": preset.name, "mode": args.mode, "scheduling": sched}), flush=True)
    try:
        node.serve(seconds=args.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        port.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

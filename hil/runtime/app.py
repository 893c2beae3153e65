"""``hil run``: the service process.

    hil run --link socketcand://127.0.0.1:29536 --station lab --drive d0 --method ilc
    hil run --link socketcan://can0 --state-dir /var/lib/hil --record-dir runs/
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hil.algorithms import registry
from hil.telemetry.zenoh_config import add_zenoh_args, config_from_args, stop_on_signals

if TYPE_CHECKING:
    import zenoh

# the service's own imports (the methods' model, python-control, Zenoh's session) are made where a command runs,
# not where its arguments are declared: a command given bad arguments answers in a second, not in six


def add_run_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument("--link", default=None, help="socketcand://HOST:PORT or socketcan://CHANNEL "
                                                 "(default: python-can config / CAN_* variables)")
    ap.add_argument("--station", default="local")
    ap.add_argument("--drive", default="d0")
    ap.add_argument("--method", default=None, choices=registry.methods(), help="start this method at once")
    ap.add_argument("--params", default="{}", help="method parameters as one JSON object")
    ap.add_argument("--baseline-revolutions", type=int, default=16,
                    help="with --method: revolutions measured idle before it starts")
    ap.add_argument("--lookahead", type=int, default=None, help="samples ahead (default one revolution)")
    ap.add_argument("--busy-poll", action="store_true",
                    help="read the bus without waiting (a core spinning): real time at a small look-ahead")
    ap.add_argument("--state-dir", default=None, help="learned state and the commissioned model are kept here")
    ap.add_argument("--model", default=None, help="a drive model file (hil commission --out) to design from")
    ap.add_argument("--record-dir", default=None, help="every run is recorded in a new directory here")
    ap.add_argument("--seconds", type=float, default=None, help="stop by itself after this long")
    ap.add_argument("--summary", default=None, help="write the per-revolution stats history to this JSON file")
    add_zenoh_args(ap, mode="client")
    return ap


@contextlib.contextmanager
def open_service(args: argparse.Namespace, session: zenoh.Session | None, progress: bool = True):
    """Link, telemetry, commands, state store and recorder around one :class:`Service`."""
    from hil.commands.server import CommandServer
    from hil.model.drive_model import DriveModelFile
    from hil.telemetry.publisher import TelemetryPublisher

    from .persistence import StateStore
    from .recording import Recorder
    from .service import running_service

    publisher = commands = None
    if session is not None:
        publisher = TelemetryPublisher(session, args.station, args.drive)
        commands = CommandServer(session, args.station, args.drive, registry.methods())
    store = StateStore(args.state_dir) if args.state_dir else None
    model = DriveModelFile.load(args.model) if getattr(args, "model", None) else None
    with running_service(args.link, station=args.station, drive=args.drive, publisher=publisher,
                         commands=commands, store=store, lookahead=args.lookahead, progress=progress,
                         model=model, busy_poll=args.busy_poll) as svc:
        if args.record_dir:
            run_dir = Path(args.record_dir) / f"{args.station}-{args.drive}-{time.strftime('%Y%m%d-%H%M%S')}"
            svc.recorder = Recorder(run_dir, {"args": {k: v for k, v in vars(args).items() if _plain(v)}},
                                    svc.info)
        yield svc


def _plain(v) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list))


def run_main(args: argparse.Namespace) -> int:
    import zenoh

    from hil.algorithms.commissioning import CommissioningError
    from hil.model.drive_model import DriveModelFile, ModelFileError

    stop = threading.Event()
    try:
        params = json.loads(args.params)
    except json.JSONDecodeError as exc:
        print(f"hil run: --params is not JSON: {exc}", file=sys.stderr)
        return 2
    if args.model:
        try:
            DriveModelFile.load(args.model)
        except ModelFileError as exc:
            print(f"hil run: --model: {exc}", file=sys.stderr)
            return 2
    try:
        with stop_on_signals(stop), zenoh.open(config_from_args(args)) as session, \
                open_service(args, session) as svc:
            if args.method:
                svc.run(until=lambda s: stop.is_set() or len(s.history) >= args.baseline_revolutions)  # baseline first
                if svc.model is None and args.method in registry.NEEDS_MODEL:
                    print(f"hil run: no drive model for {args.method}: commissioning first", file=sys.stderr)
                    try:
                        svc.commission({}, progress=lambda p: print(f"[hil] commissioning {p}", file=sys.stderr))
                    except CommissioningError as exc:
                        print(f"hil run: {exc}", file=sys.stderr)
                        return 2
                reply = svc.request("start", {"method": args.method, **params})
                if not reply["ok"]:
                    print(f"hil run: {reply['error']['message']}", file=sys.stderr)
                    return 2
            baseline = list(svc.history)  # kept: the service's history is a bounded window of recent revolutions
            t_end = None if args.seconds is None else time.perf_counter() + args.seconds
            svc.run(until=lambda s: stop.is_set() or (t_end is not None and time.perf_counter() > t_end))
            if args.summary:
                last = baseline[-1]["revolution"] if baseline else -1
                history = baseline + [h for h in svc.history if h["revolution"] > last]
                Path(args.summary).write_text(json.dumps({"drive": args.drive, "history": history}, default=float))
    except ModelFileError as exc:  # a model of another drive
        print(f"hil run: --model: {exc}", file=sys.stderr)
        return 2
    return 0


def add_commission_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument("--link", default=None, help="socketcand://HOST:PORT or socketcan://CHANNEL")
    ap.add_argument("--out", default=None, help="write the drive model file here (default: only print it)")
    ap.add_argument("--lookahead", type=int, default=None, help="samples ahead (default one revolution)")
    ap.add_argument("--params", default="{}", help="budget as one JSON object: pes_3sigma_ratio, pes_abs_max_track, "
                                                   "seconds, baseline_revolutions, amplitude")
    ap.add_argument("--json", action="store_true", help="print the model's summary as one JSON object")
    return ap


def commission_main(args: argparse.Namespace) -> int:
    """Commission the drive on ``--link`` (no Zenoh needed): baseline, S, R, fits, lines; write the model."""
    from hil.algorithms.commissioning import CommissioningError
    from hil.model.drive_model import ModelFileError

    from .service import running_service

    try:
        params = json.loads(args.params)
    except json.JSONDecodeError as exc:
        print(f"hil commission: --params is not JSON: {exc}", file=sys.stderr)
        return 2
    if not isinstance(params, dict):
        print(f"hil commission: --params must be one JSON object, not {type(params).__name__}", file=sys.stderr)
        return 2
    stop = threading.Event()
    with stop_on_signals(stop), running_service(args.link, lookahead=args.lookahead) as svc:
        try:
            model = svc.commission(params, progress=lambda p: print(f"[commission] {p}", file=sys.stderr, flush=True))
        except (CommissioningError, ModelFileError) as exc:
            print(f"hil commission: {exc}", file=sys.stderr)
            return 1
    if args.out:
        model.save(args.out)
    summary = model.summary()
    print(json.dumps(summary, default=float) if args.json else "\n".join(f"{k:28s} {v}" for k, v in summary.items()))
    return 0

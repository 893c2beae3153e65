"""``hil run`` (the service process) and ``hil demo`` (drive + router + service, one command).

    hil run --link socketcand://127.0.0.1:29536 --station lab --drive d0 --method ilc
    hil run --link socketcan://can0 --state-dir /var/lib/hil --record-dir runs/
    hil demo [--seconds 30] [--lockstep] [--drives 4] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from hil.algorithms import registry
from hil.commands.server import CommandServer
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import add_zenoh_args, config_from_args, stop_on_signals

from .persistence import StateStore
from .recording import Recorder
from .service import running_service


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
    ap.add_argument("--state-dir", default=None, help="learned state is saved and restored here")
    ap.add_argument("--record-dir", default=None, help="every run is recorded in a new directory here")
    ap.add_argument("--seconds", type=float, default=None, help="stop by itself after this long")
    ap.add_argument("--summary", default=None, help="write the per-revolution stats history to this JSON file")
    add_zenoh_args(ap, mode="client")
    return ap


@contextlib.contextmanager
def open_service(args: argparse.Namespace, session: zenoh.Session | None, progress: bool = True):
    """Link, telemetry, commands, state store and recorder around one :class:`Service`."""
    publisher = commands = None
    if session is not None:
        publisher = TelemetryPublisher(session, args.station, args.drive)
        commands = CommandServer(session, args.station, args.drive, registry.methods())
    store = StateStore(args.state_dir) if args.state_dir else None
    with running_service(args.link, station=args.station, drive=args.drive, publisher=publisher,
                         commands=commands, store=store, lookahead=args.lookahead, progress=progress) as svc:
        if args.record_dir:
            run_dir = Path(args.record_dir) / f"{args.station}-{args.drive}-{time.strftime('%Y%m%d-%H%M%S')}"
            svc.recorder = Recorder(run_dir, {"args": {k: v for k, v in vars(args).items() if _plain(v)}},
                                    svc.info)
        yield svc


def _plain(v) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list))


def run_main(args: argparse.Namespace) -> int:
    stop = threading.Event()
    try:
        params = json.loads(args.params)
    except json.JSONDecodeError as exc:
        print(f"hil run: --params is not JSON: {exc}", file=sys.stderr)
        return 2
    with stop_on_signals(stop), zenoh.open(config_from_args(args)) as session, \
            open_service(args, session) as svc:
        if args.method:
            svc.run(until=lambda s: stop.is_set() or len(s.history) >= args.baseline_revolutions)  # baseline first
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
    return 0


# ---- demo -------------------------------------------------------------------------------------
DEMO_ROUTER = "tcp/127.0.0.1:7447"


def add_demo_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument("--seconds", type=float, default=30.0, help="how long the service runs")
    ap.add_argument("--lockstep", action="store_true", help="run as fast as the link allows")
    ap.add_argument("--drives", type=int, default=1, help="drive/service pairs through the one router")
    ap.add_argument("--preset", default="graham2006")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--router", default=DEMO_ROUTER, help="the demo router's loopback endpoint")
    return ap


def _spawn(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})


def _pct(v) -> str:
    return "   n/a  " if v is None or v != v else f"{v:6.2f} %"


def demo_main(args: argparse.Namespace) -> int:
    """Start drive(s), a router and service(s) with ILC; print the summary table (or JSON)."""
    from hil.bench.summary import iteration_table

    if not 1 <= args.drives <= 8:
        print(f"hil demo: --drives={args.drives}: allowed 1..8", file=sys.stderr)
        return 2
    mode = "lockstep" if args.lockstep else "realtime"
    py = sys.executable
    procs: list[subprocess.Popen] = []
    tmp = tempfile.TemporaryDirectory(prefix="hil-demo-")
    try:
        router = _spawn([py, "-m", "hil.cli", "router", "-l", args.router, "--seconds", str(args.seconds + 120)])
        procs.append(router)
        router.stdout.readline()
        print(f"[demo] router on {args.router}; watch with: hil monitor -e {args.router}", file=sys.stderr, flush=True)
        services = []
        for i in range(args.drives):
            drive = _spawn([py, "-m", "firmware_sim.cli", "--preset", args.preset, "--mode", mode, "--seed",
                            str(i + 1), "--link", "socketcand://127.0.0.1:0", "--seconds", str(args.seconds + 120)])
            procs.append(drive)
            link = json.loads(drive.stdout.readline())["ready"]
            summary = Path(tmp.name) / f"d{i}.json"
            svc = subprocess.Popen([py, "-m", "hil.cli", "run", "--link", link, "--drive", f"d{i}", "--method",
                                    "ilc", "--seconds", str(args.seconds), "--summary", str(summary),
                                    "-e", args.router], env={**os.environ, "PYTHONWARNINGS": "ignore"})
            procs.append(svc)
            services.append((i + 1, svc, summary))
            print(f"[demo] drive d{i} ({args.preset}, seed {i + 1}, {mode}) on {link}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        while any(s.poll() is None for _, s, _ in services):
            time.sleep(1.0)
            print(f"[demo] {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        summaries = []
        for seed, _, summary in services:
            history = json.loads(summary.read_text())["history"] if summary.exists() else []
            summaries.append(iteration_table(history, args.preset, seed))
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(5)
        tmp.cleanup()
    result = summaries[0] if args.drives == 1 else {"drives": summaries}
    if args.json:
        print(json.dumps(result))
    else:
        for s in summaries:
            print(f"drive seed {s['seed']}: baseline {s['baseline_pes_3sigma_pct']:.2f} %  "
                  f"final {s['final_pes_3sigma_pct']:.2f} %  floor {s['floor_pes_3sigma_pct']:.2f} %")
            rows = s["history"]
            for row in rows[:9] + (rows[-1:] if len(rows) > 9 else []):
                print(f"  iteration {row['iteration']:3d}  PES 3σ {row['pes_3sigma_pct']:6.2f} %  "
                      f"RRO {_pct(row['rro_3sigma_pct'])}  NRRO {_pct(row['nrro_3sigma_pct'])}")
    return 0

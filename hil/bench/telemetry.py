"""``hil bench telemetry``: what telemetry costs the loop, and whether a slow subscriber hurts it.

Three real-time runs of the service with ILC on graham2006, side by side: no
Zenoh at all; telemetry with a normal subscriber; telemetry with a subscriber
(another process) whose callback stalls 50 ms per sample. The drive counts
late injection samples (DRIVE_STATUS); the service times its per-revolution
statistics and publishing.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import zenoh

from hil.commands.server import CommandServer
from hil.runtime.service import running_service
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import free_endpoint, session_config

from . import print_result, progress
from .harness import drive_process

SUBSCRIBER = """
import time, zenoh
from hil.telemetry.zenoh_config import session_config
with zenoh.open(session_config("peer", connect=["{ep}"])) as s:
    sub = s.declare_subscriber("hil/**", lambda sample: time.sleep({stall}))
    print("ready", flush=True)
    time.sleep({seconds})
"""

_progress = progress("telemetry")


def _run(seconds: float, subscriber_stall: float | None, preset: str) -> dict:
    ep = free_endpoint()
    with drive_process(preset, "realtime", seed=1, seconds=seconds + 60) as (_, url):
        session = zenoh.open(session_config("peer", listen=[ep])) if subscriber_stall is not None else None
        sub = None
        try:
            if subscriber_stall is not None:
                sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER.format(ep=ep, stall=subscriber_stall,
                                                                               seconds=seconds + 30)],
                                       stdout=subprocess.PIPE, text=True)
                sub.stdout.readline()
            pub = TelemetryPublisher(session, "bench", "d0") if session else None
            cmds = CommandServer(session, "bench", "d0", ("ilc",)) if session else None
            with running_service(url, station="bench", drive="d0", publisher=pub, commands=cmds) as svc:
                svc.request("start", {"method": "ilc"})
                t_end = time.perf_counter() + seconds
                svc.run(until=lambda s: time.perf_counter() > t_end)
                time.sleep(0.1)
                svc.run(seconds=0.2)
                st = svc.loop.counters.drive_status
                revs = max(len(svc.history), 1)
                out = {"revolutions": len(svc.history), "drive_late_samples": st.get("drive_late", 0),
                       "telemetry_us_per_revolution": round(svc.telemetry_s / revs * 1e6, 1),
                       "telemetry_dropped": getattr(pub, "dropped", 0), "lookahead_samples": svc.loop.lookahead}
                return out
        finally:
            if sub is not None and sub.poll() is None:
                sub.terminate()
                sub.wait(5)
            if session is not None:
                session.close()


def bench_telemetry(seconds: float = 20.0, preset: str = "graham2006") -> dict:
    runs = {}
    for name, stall in (("no_zenoh", None), ("subscriber", 0.0), ("slow_subscriber", 0.05)):
        _progress(f"{name}: {seconds:.0f} s in real time")
        runs[name] = _run(seconds, stall, preset)
        _progress(f"{name}: {runs[name]}")
    return {"preset": preset, "seconds": seconds, "runs": runs,
            "telemetry_us_per_revolution": runs["subscriber"]["telemetry_us_per_revolution"],
            "extra_late_samples_slow_subscriber": runs["slow_subscriber"]["drive_late_samples"]
            - runs["subscriber"]["drive_late_samples"],
            "lookahead_samples": runs["subscriber"]["lookahead_samples"]}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="graham2006")
    p.add_argument("--seconds", type=float, default=20.0, help="real-time length of each of the three runs")


def main(args: argparse.Namespace) -> int:
    return print_result(bench_telemetry(args.seconds, args.preset), args.json)

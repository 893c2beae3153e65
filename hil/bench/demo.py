"""``hil demo``: emulated drive(s), a Zenoh router and the service with ILC, one command."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .summary import iteration_table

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

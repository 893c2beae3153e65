"""``hil demo``: emulated drive(s), a Zenoh router and the service with ILC, one command."""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMO_ROUTER = "tcp/127.0.0.1:7447"


def add_demo_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument("--seconds", type=float, default=30.0, help="how long the service runs")
    ap.add_argument("--lockstep", action="store_true", help="run as fast as the link allows")
    ap.add_argument("--drives", type=int, default=1, help="drive/service pairs through the one router")
    ap.add_argument("--preset", default="graham2006")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--router", default=DEMO_ROUTER, help="the demo router's loopback endpoint")
    return ap


class _Proc:
    """A process the demo started: its name, and its stderr kept in a file to say why it died."""

    def __init__(self, name: str, cmd: list[str], workdir: str, stdout=subprocess.PIPE, stderr: bool = True):
        self.name = name
        self.err_path = Path(workdir) / f"{name.replace(' ', '_')}.err"
        self._err = open(self.err_path, "w") if stderr else None  # noqa: SIM115 - closed in close()
        self.popen = subprocess.Popen(cmd, stdout=stdout, stderr=self._err, text=True,
                                      env={**os.environ, "PYTHONWARNINGS": "ignore"})

    def readline(self, timeout: float) -> str:
        """One line of its stdout, ``""`` if it exited or said nothing within ``timeout`` s."""
        if select.select([self.popen.stdout], [], [], timeout)[0]:
            return self.popen.stdout.readline()
        return ""

    def why(self) -> str:
        """Exit status and its last stderr line."""
        code = self.popen.poll()
        status = "still running" if code is None else (f"killed by signal {-code}" if code < 0 else f"exit {code}")
        last = ""
        if self._err is not None:
            self._err.flush()
            lines = [s for s in self.err_path.read_text(errors="replace").splitlines() if s.strip()]
            last = f": {lines[-1].strip()}" if lines else ""
        return f"{self.name} (pid {self.popen.pid}) {status}{last}"

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(5)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        if self._err is not None:
            self._err.close()


def _pct(v) -> str:
    return "   n/a  " if v is None or v != v else f"{v:6.2f} %"


def _free(endpoint: str) -> str | None:
    """Why the demo's router cannot listen on ``endpoint`` (``tcp/127.0.0.1:PORT``), or ``None``."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return "not a tcp/HOST:PORT endpoint"
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: TIME_WAIT is no use
        try:
            sock.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            return f"{exc.strerror or exc} (another hil demo or router on it?)"
    return None


#: seconds to wait for a started process to say it is ready
READY_S = 120.0
#: real time is offered for N drive/service pairs only where one pair runs lockstep at least
#: CAPACITY x N / cores times real time (ours): lockstep at s x real time, a pair busies about 2 / s cores
#: in real time, and N of them are to take at most a sixth of the host (the rest is for a shared machine's
#: stalls). Measured on a 2-core VM: one pair at 4.5-4.8 x held real time in 2 of 4 runs (ILC at 1.01 x the
#: floor; the others: a watchdog trip, an identification that late injections left without an answer);
#: at 1.6 x, while another job ran both cores, 170,000 samples were late in a minute
CAPACITY = 12.0
CHECK_REVOLUTIONS = 300
#: the check's look-ahead: enough batches in flight that the pair's compute, not the link's round trip,
#: sets its speed (at one revolution, lockstep graham2006 runs ~3x real time on a quiet host, at five ~20x)
LOOKAHEAD_REVOLUTIONS = 5


def lockstep_speed(preset: str) -> float:
    """How many times real time one drive/compensator pair runs in lockstep on this host now (zero injection,
    look-ahead ``LOOKAHEAD_REVOLUTIONS``; timed from its first revolution to its last, the processes' start
    excluded)."""
    from firmware_sim.preset import load_preset  # the emulator: imported only when checking
    from hil.algorithms.base import ZeroInjection

    from .harness import lockstep_run

    p = load_preset(preset)
    times: list[float] = []
    lockstep_run(preset, ZeroInjection, CHECK_REVOLUTIONS, LOOKAHEAD_REVOLUTIONS * p.sectors, timeout_s=120.0,
                 on_revolution=lambda rev, pes, comp: times.append(time.perf_counter()))
    return (len(times) - 1) * p.sectors / p.fs_hz / max(times[-1] - times[0], 1e-9)


def demo_main(args: argparse.Namespace) -> int:
    """Start drive(s), a router and service(s) with ILC; print the summary table (or JSON).

    Returns 0, or 1 naming the process that died (router, drive or service) and why; 2 for bad input.
    """
    if not 1 <= args.drives <= 8:
        print(f"hil demo: --drives {args.drives}: allowed 1..8", file=sys.stderr)
        return 2
    if not args.seconds > 0:
        print(f"hil demo: --seconds {args.seconds}: allowed a number > 0", file=sys.stderr)
        return 2
    why = _free(args.router)
    if why is not None:
        print(f"hil demo: --router {args.router!r}: {why}; allowed: a free loopback endpoint, e.g. --router "
              "tcp/127.0.0.1:7448", file=sys.stderr)
        return 2
    from .summary import iteration_table  # the emulator's model (scipy, control): imported only when needed

    mode = "lockstep" if args.lockstep else "realtime"
    if mode == "realtime":
        speed, cores = lockstep_speed(args.preset), os.cpu_count() or 1
        need = CAPACITY * args.drives / cores
        if speed < need:
            mode = "lockstep"
            print(f"[demo] this host runs one {args.preset} pair {speed:.1f} x real time in lockstep; {args.drives} "
                  f"in real time need >= {need:.0f} x on {cores} cores: running them lockstep", file=sys.stderr,
                  flush=True)
    py = sys.executable
    procs: list[_Proc] = []
    tmp = tempfile.TemporaryDirectory(prefix="hil-demo-")
    failed: list[str] = []
    summaries = []
    try:
        router = _Proc("router", [py, "-m", "hil.cli", "router", "-l", args.router, "--seconds",
                                  str(args.seconds + 120)], tmp.name)
        procs.append(router)
        if not router.readline(READY_S):
            failed.append(router.why())
            raise _Died
        print(f"[demo] router on {args.router}; watch with: hil monitor -e {args.router}", file=sys.stderr, flush=True)
        services = []
        for i in range(args.drives):
            drive = _Proc(f"drive d{i}", [py, "-m", "firmware_sim.cli", "--preset", args.preset, "--mode", mode,
                                          "--seed", str(i + 1), "--link", "socketcand://127.0.0.1:0", "--seconds",
                                          str(args.seconds + 120)], tmp.name)
            procs.append(drive)
            line = drive.readline(READY_S)
            try:
                link = json.loads(line)["ready"]
            except (ValueError, KeyError, TypeError):
                failed.append(drive.why())
                raise _Died from None
            summary = Path(tmp.name) / f"d{i}.json"
            svc = _Proc(f"service d{i}", [py, "-m", "hil.cli", "run", "--link", link, "--drive", f"d{i}", "--method",
                                          "ilc", "--seconds", str(args.seconds), "--summary", str(summary),
                                          "-e", args.router], tmp.name, stdout=None, stderr=False)
            procs.append(svc)
            services.append((i + 1, svc, summary))
            print(f"[demo] drive d{i} ({args.preset}, seed {i + 1}, {mode}, pid {drive.popen.pid}) on {link}; "
                  f"service pid {svc.popen.pid}", file=sys.stderr, flush=True)
        t0 = last = time.perf_counter()
        while any(s.popen.poll() is None for _, s, _ in services):
            time.sleep(0.2)
            dead = [p for p in procs if p.popen.poll() is not None and p not in [s for _, s, _ in services]]
            if dead:  # a router or drive gone before the services ended: nothing left to wait for
                failed += [p.why() for p in dead]
                raise _Died
            if time.perf_counter() - last >= 5.0:
                last = time.perf_counter()
                print(f"[demo] {last - t0:.0f} s of {args.seconds:g} s", file=sys.stderr, flush=True)
        failed += [f"{svc.why()} (its messages above)" for _, svc, _ in services if svc.popen.returncode != 0]
        failed += [p.why() for p in procs if p.popen.poll() is not None and p not in [s for _, s, _ in services]]
        for seed, _, summary in services:
            history = json.loads(summary.read_text())["history"] if summary.exists() else []
            summaries.append(iteration_table(history, args.preset, seed))
    except _Died:
        pass
    finally:
        for p in reversed(procs):
            p.stop()
        tmp.cleanup()
    for f in failed:
        print(f"hil demo: {f}", file=sys.stderr)
    if failed and not summaries:
        return 1
    result = summaries[0] if args.drives == 1 else {"drives": summaries}
    if args.json:
        print(json.dumps(result))
    else:
        for s in summaries:
            print(f"drive seed {s['seed']}: baseline {_pct(s['baseline_pes_3sigma_pct'])}  "
                  f"final {_pct(s['final_pes_3sigma_pct'])}  floor {_pct(s['floor_pes_3sigma_pct'])}")
            rows = s["history"]
            if not rows:
                print("  (no revolution recorded)")
            else:
                print("  each row over its last revolutions (window): the baseline's, the table's; "
                      "PES² ≈ RRO² + NRRO²")
            for row in rows[:11] + (rows[-1:] if len(rows) > 11 else []):
                name = row["row"] if row["iteration"] is None else f"iteration {row['iteration']:3d}"
                print(f"  {name:>14}  PES 3σ {row['pes_3sigma_pct']:6.2f} %  RRO {_pct(row['rro_3sigma_pct'])}  "
                      f"NRRO {_pct(row['nrro_3sigma_pct'])}  window {row['window_revolutions']:3d} of "
                      f"{row['revolutions']:4d} rev")
    return 1 if failed else 0


class _Died(Exception):
    """A process the demo started is gone: stop and report it."""

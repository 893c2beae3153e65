"""Process faults: a stalled, killed or restarted compensator or drive, and the drive's watchdog."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.node import DriveNode
from firmware_sim.ports import Port
from firmware_sim.preset import load_preset
from hil.algorithms.ilc import IlcCompensator
from hil.core import Channel
from hil.protocol import codec
from hil.protocol.link import Link
from hil.runtime.loop import request_info
from hil.runtime.persistence import StateStore
from hil.runtime.recording import load_run

from ..harness import drive_process
from .common import (
    DRIVE_EXTRA,
    PRESET,
    SEED,
    WATCHDOG_S,
    _fault_times,
    _learn,
    _resumed,
    _row,
    _run_revs,
    _run_until,
    model_response,
    running_service,
)


# ---- process faults ------------------------------------------------------------------------------------
def compensator_stall_row(url: str) -> dict:
    """The compensator stops for twice the drive's watchdog: the drive ramps out by itself; on resuming the
    compensator sees the drive disengaged, re-engages and resumes."""
    with running_service(url) as svc:
        comp = _learn(svc, 2)
        it0 = comp.iteration
        time.sleep(2 * WATCHDOG_S)
        t0 = time.perf_counter()
        ok = _run_until(svc, _resumed(comp), 15)
        detected, recovered = _fault_times(svc, t0)
        _run_until(svc, lambda s: comp.iteration >= it0 + 1, 10)
        return _row("compensator_stalled", injected=1, detected=len(svc.faults), detection_s=detected,
                    recovery_s=recovered, recovered=ok and comp.iteration >= it0 + 1,
                    data_lost=max(0, it0 - comp.iteration), alarm=svc.faults[0]["alarm"] if svc.faults else None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drive_restart_row(preset: str = PRESET) -> dict:
    """The drive process killed (SIGKILL) mid-learning and started again on the same port."""
    port = _free_port()
    with contextlib.ExitStack() as stack:  # the service outlives the first drive process
        proc, url = stack.enter_context(drive_process(preset, seed=SEED, port=port, extra=DRIVE_EXTRA))
        svc = stack.enter_context(running_service(url))
        comp = _learn(svc, 3)
        it0 = comp.iteration
        rro0 = _last_rro(svc)
        proc.kill()  # by its id: this process started it
        proc.wait()
        t0 = time.perf_counter()
        _run_until(svc, lambda s: bool(s.faults), 5)
        with drive_process(preset, seed=SEED, port=port, extra=DRIVE_EXTRA):
            ok = _run_until(svc, _resumed(comp), 30)
            detected, recovered = _fault_times(svc, t0)
            _run_revs(svc, 20, 10)
            rro1 = _last_rro(svc)
            row = _row("drive_restarted", injected=1, detected=len(svc.faults), detection_s=detected,
                       recovery_s=recovered, recovered=ok and comp.iteration >= it0,
                       data_lost=max(0, it0 - comp.iteration), rro_before_pct=round(rro0, 3),
                       rro_after_pct=round(rro1, 3), alarm=svc.faults[0]["alarm"] if svc.faults else None)
    return row


def _last_rro(svc) -> float:
    """The latest RRO 3 sigma the service's statistics could tell: over a window of two revolutions or more (a
    table that took effect on the last revolution leaves one, whose RRO is not defined)."""
    return next(h["rro_3sigma_pct"] for h in reversed(svc.history) if h["window_revolutions"] >= 2)


def _hil_run(url: str, state_dir: Path, record_dir: Path, seconds: float, log: Path,
             summary: Path | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", "run", "--link", url, "--method", "ilc", "--state-dir", str(state_dir),
           "--record-dir", str(record_dir), "--seconds", str(seconds), "-m", "peer"]
    if summary is not None:
        cmd += ["--summary", str(summary)]
    with open(log, "a") as err:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err,
                                env={**os.environ, "PYTHONWARNINGS": "ignore"})


def _saved_iteration(store: StateStore, info) -> int:
    try:
        return int(store.load("local-d0", info, "ilc")[1]["iteration"])
    except Exception:  # noqa: BLE001 - nothing (readable) saved yet
        return -1


def compensator_kill_row(url: str, workdir: Path, seconds: float = 1.5) -> dict:
    """A ``hil run`` process killed with SIGKILL mid-learning and started again with the same --state-dir.

    The state directory is seeded with an untrained model ILC (so it learns without identifying); the
    restarted service (run for ``seconds``) must come back learning from the last saved table, and both
    recordings must read (the killed one as cut by the crash).
    """
    state_dir, record_dir = workdir / "state", workdir / "runs"
    store = StateStore(state_dir)
    with Link.open(url) as link:
        info = request_info(link)[0]
    seed_comp = IlcCompensator(info, info.sectors, response=model_response(info.preset))
    store.save("local-d0", info, "ilc", seed_comp.snapshot())
    log = workdir / "hil-run.log"
    proc = _hil_run(url, state_dir, record_dir, 60, log)
    try:
        t_end = time.perf_counter() + 30
        while _saved_iteration(store, info) < 10 and time.perf_counter() < t_end and proc.poll() is None:
            time.sleep(0.05)
        killed_at = _saved_iteration(store, info)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    t_kill = time.perf_counter()
    first_run = sorted(record_dir.iterdir())
    summary = workdir / "summary.json"
    proc2 = _hil_run(url, state_dir, workdir / "runs-after", seconds, log, summary)
    try:
        proc2.wait(60)
    finally:
        if proc2.poll() is None:
            proc2.kill()
            proc2.wait()
    history = json.loads(summary.read_text())["history"] if summary.exists() else []
    learning = [h for h in history if h["state"] == "learning"]
    restored = min((h["internals"]["iteration"] for h in learning), default=-1)
    readable, killed_samples = 0, 0
    for run in sorted(record_dir.iterdir()) + sorted((workdir / "runs-after").glob("*")):
        with contextlib.suppress(Exception):
            data = load_run(run)
            readable += 1
            killed_samples = killed_samples or int(data["pes"].size)
    unflushed = 0
    if first_run:
        stats = [e["data"] for e in load_run(first_run[0])["telemetry"] if e["kind"] == "stats"]
        last_recorded = max((s["internals"].get("iteration", 0) for s in stats if s.get("internals")), default=0)
        unflushed = max(0, last_recorded - killed_at)
    return _row("compensator_killed", injected=1, detected=1, detection_s=WATCHDOG_S, detection_nominal=True,
                recovered=bool(learning) and restored >= killed_at > 0 and not any(
                    h["state"] == "identifying" for h in history),
                data_lost=max(0, killed_at - restored) + (2 - readable), saved_iteration=killed_at,
                restored_iteration=restored, recordings_readable=readable, killed_run_samples=killed_samples,
                iterations_after_last_save=unflushed, restart_s=round(time.perf_counter() - t_kill, 2),
                log=log.read_text()[-600:] if restored < killed_at or killed_at <= 0 else "")


# ---- the drive's watchdog, in this process ----------------------------------------------------------
class _Inbox(Port):
    """A port fed by the test: frames given to :meth:`put` arrive at the next :meth:`recv`."""

    def __init__(self):
        self.inbox: list[tuple[int, bytes]] = []
        self.sent: list[tuple[int, bytes]] = []

    def put(self, frame, fd: bool = False) -> None:
        self.inbox.append(codec.encode(frame, fd=fd))

    def send(self, frames):
        self.sent += frames

    def recv(self, timeout):
        got, self.inbox = self.inbox, []
        if not got:
            time.sleep(min(timeout, 0.005))
        return [(i, d, time.perf_counter()) for i, d in got]


def watchdog_row(trigger: str, preset: str = PRESET, heartbeat_revolutions: int = 2,
                 watchdog_s: float = 0.05) -> dict:
    """The drive's own watchdog (firmware_sim.node): ``silence`` (no frame for ``watchdog_s``) or ``heartbeat``
    (injections keep coming, heartbeats do not). Returns the DAC offset the drive applied around the trip."""
    p = load_preset(preset)
    n = p.sectors
    drive = EmulatedDrive(p, seed=SEED)
    port = _Inbox()
    node = DriveNode(drive, port, mode="lockstep", watchdog_s=watchdog_s, heartbeat_revolutions=heartbeat_revolutions)
    drive.run(0)  # compile the servo loop first, as firmware-sim does
    applied: list[np.ndarray] = []
    run = drive.loop.run

    def spy(d_out, force, dac, ref):
        applied.append(np.array(dac))
        return run(d_out, force, dac, ref)

    drive.loop.run = spy
    b = node.batch
    count = int(0.2 * drive.info.dac_full_scale / drive.info.dac_lsb)  # 20 % of the accepted full scale
    port.put(codec.Engage(codec.Command.ENGAGE, Channel.DAC, n, 0))
    port.put(codec.Heartbeat(1, 1, 0, 0, 0))
    revolutions = 2 if trigger == "silence" else 12
    for i in range(revolutions * n // b):
        port.put(codec.InjectionBatch(Channel.DAC, i % codec.SEQ_MODULO, np.full(b, count, dtype=np.int16)))
    t0 = time.perf_counter()
    node.serve(seconds=0.02)  # engages
    tripped = None
    while node.engaged is not None and time.perf_counter() - t0 < 5:
        node.serve(seconds=0.002)
        if tripped is None and node.state == codec.DriveState.WATCHDOG:
            tripped = time.perf_counter() - node.last_rx  # silence: how long after the last frame
    dac = np.concatenate(applied) if applied else np.zeros(0)
    v = count * drive.info.dac_lsb
    on = np.flatnonzero(np.isclose(dac, v))
    tail = dac[on[-1] + 1:] if on.size else dac
    off = np.abs(tail) < 1e-9 * v  # the drive's ramp gain reaches 0 up to rounding
    ramp = tail[:np.flatnonzero(off)[0]] if off.any() else tail
    return _row(f"drive_watchdog_{trigger}", injected=1, detected=int(node.state == codec.DriveState.WATCHDOG),
                detection_s=tripped if trigger == "silence" else 0.0, watchdog_s=watchdog_s,
                recovered=node.engaged is None and bool(off.any()), trip_sample=int(on[-1] + 1) if on.size
                else None, ramp_samples=int(ramp.size), ramp_linear=bool(ramp.size) and bool(
                    np.allclose(ramp, v * (1 - np.arange(1, ramp.size + 1) / n), atol=drive.info.dac_lsb)),
                applied=dac, level=v, sectors=n, heartbeat_samples=heartbeat_revolutions * n + n)

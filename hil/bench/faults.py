"""``hil bench faults``: the fault matrix, the soak run and the fuzz counts.

Every row starts from a healthy link, injects one fault class and measures how
the compensator and the drive come out of it. Drives run in their own process
(firmware-sim; lockstep, real time where lateness is the point) with a short
watchdog (:data:`WATCHDOG_S`); link faults come from a
:class:`~firmware_sim.fault_proxy.FaultProxy` between the drive and the
compensator's unmodified python-can bus; process faults kill the drive or a
``hil run`` process (SIGKILL, by process id) and start it again. What reached the
drive is checked on the wire (:class:`WireCheck`: amplitude, slew) and by the
drive itself (DRIVE_STATUS ``clamped``).

Learning uses the ILC with the drive model's exact sensitivity (:func:`model_response`),
so it learns from the first revolution, without identification.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import gc
import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.fault_proxy import DOWN, UP, FaultProxy, LinkFaults
from firmware_sim.model import DriveModel
from firmware_sim.node import DriveNode
from firmware_sim.ports import Port
from firmware_sim.preset import load_preset
from hil.algorithms import registry
from hil.algorithms.base import Compensator, Injection, ZeroInjection
from hil.algorithms.ilc import IlcCompensator
from hil.core import Channel
from hil.model.response import FrequencyResponse, all_harmonics
from hil.protocol import codec
from hil.protocol.link import Link
from hil.runtime import service
from hil.runtime.loop import CompensatorLoop, request_info
from hil.runtime.persistence import StateStore
from hil.runtime.recording import load_run
from hil.runtime.safety import SafetyLimits
from hil.runtime.service import Service
from hil.runtime.states import FaultPolicy

from . import progress
from .harness import drive_process

PRESET = "graham2006"
SEED = 3
WATCHDOG_S = 0.5  #: the drives' watchdog in these runs (firmware-sim --watchdog)
DRIVE_EXTRA = ("--watchdog", str(WATCHDOG_S))
#: the compensator's policy in these runs: the retry outlasts the drive's watchdog and its ramp
POLICY = FaultPolicy(timeout_s=0.5, status_revolutions=8, retry_s=WATCHDOG_S + 0.3, autosave_revolutions=8)
PES_ID, INJ_IDS = codec.layout(False)[1], frozenset(codec.layout(False)[2].values())
STATUS_ID = codec.database().get_message_by_name("DRIVE_STATUS").frame_id
HEARTBEAT_ID = codec.database().get_message_by_name("COMP_HEARTBEAT").frame_id
LINK_KINDS = ("loss", "duplicate", "reorder", "corrupt_seq", "corrupt_length", "corrupt_id", "stall")


_progress = progress("faults")


# ---- pieces -------------------------------------------------------------------------------------------
def model_response(preset: str = PRESET) -> FrequencyResponse:
    """The drive model's exact sensitivity S at every rotation harmonic (REF channel)."""
    p = load_preset(preset)
    h = all_harmonics(p.sectors)
    return FrequencyResponse(h, DriveModel.from_preset(p).sensitivity(h * p.spin_hz), p.sectors, p.fs_hz,
                             Channel.REF)


def learning_ilc(svc: Service, **params: Any) -> IlcCompensator:
    """An ILC that learns from its first window: designed on :func:`model_response`."""
    return IlcCompensator(svc.info, svc.loop.lookahead, response=model_response(svc.info.preset), **params)


#: :func:`hil.runtime.service.running_service` with the bench's fault policy
running_service = functools.partial(service.running_service, policy=POLICY)


def _address(url: str) -> tuple[str, int]:
    u = urlparse(url)
    return u.hostname or "127.0.0.1", int(u.port)


class WireCheck:
    """Checks every injection frame the proxy forwards to the drive (``FaultProxy.on_frame``).

    ``unsafe`` counts samples above ``amplitude`` and steps above ``slew`` between batches of
    consecutive sequence numbers (one LSB of rounding allowed); the wire carries integers, so
    nothing non-finite can pass.
    """

    def __init__(self, lsb: dict[Channel, float], limits: dict[Channel, SafetyLimits]):
        self.lsb, self.limits = lsb, limits
        self.frames = self.unsafe = 0
        self._last: dict[Channel, tuple[int, float]] = {}

    @classmethod
    def for_service(cls, svc: Service) -> WireCheck:
        info = svc.info
        return cls({Channel.DAC: info.dac_lsb, Channel.REF: info.ref_lsb_track},
                   {ch: svc.loop.limits_for(ch) for ch in Channel})

    def __call__(self, direction: str, arb: int, data: bytes) -> None:
        if direction != UP or arb not in INJ_IDS:
            return
        try:
            f = codec.decode(arb, data)
        except codec.FrameError:
            return  # the drive rejects it too
        self.frames += 1
        lsb, lim = self.lsb[f.channel], self.limits[f.channel]
        v = f.counts * lsb
        self.unsafe += int(np.count_nonzero(np.abs(v) > lim.amplitude + lsb))
        last = self._last.get(f.channel)
        prev = last[1] if last is not None and (last[0] + 1) % codec.SEQ_MODULO == f.seq else v[0]
        self.unsafe += int(np.count_nonzero(np.abs(np.diff(v, prepend=prev)) > lim.slew + lsb))
        self._last[f.channel] = (f.seq, float(v[-1]))


class Reference:
    """PES of the same drive run in this process with zero injection, by sample index."""

    def __init__(self, preset: str = PRESET, seed: int = SEED):
        self.drive = EmulatedDrive(load_preset(preset), seed=seed)
        self.pes = np.zeros(0)

    def __call__(self, k: int, n: int) -> np.ndarray:
        if k + n > self.pes.size:
            self.pes = np.concatenate([self.pes, self.drive.run(max(k + n - self.pes.size, 100000))])
        return self.pes[k:k + n]


def _row(fault: str, **kw: Any) -> dict:
    row = {"fault": fault, "injected": 0, "detected": 0, "detection_s": None, "recovered": False, "data_lost": 0,
           "unsafe": 0}
    row.update(kw)
    return row


def _drive_counters(svc_or_loop) -> dict:
    loop = svc_or_loop.loop if isinstance(svc_or_loop, Service) else svc_or_loop
    return dict(loop.counters.drive_status)


def _run_until(svc: Service, predicate: Callable[[Service], bool], seconds: float) -> bool:
    svc.run(seconds=seconds, until=predicate)
    return predicate(svc)


def _run_revs(svc: Service, revs: int, seconds: float = 30.0) -> None:
    """Serve ``revs`` more whole revolutions (counted in the service's history)."""
    n0 = len(svc.history)
    svc.run(seconds=seconds, until=lambda s: len(s.history) >= n0 + revs)


def _learn(svc: Service, iterations: int, seconds: float = 20.0, **params: Any) -> IlcCompensator:
    """Baseline revolutions, then the model ILC until it has made ``iterations`` updates."""
    _run_revs(svc, 12, seconds)
    comp = learning_ilc(svc, **params)
    svc.start(comp, "ilc")
    _run_until(svc, lambda s: comp.iteration >= iterations and s.state == "learning", seconds)
    return comp


def _resumed(comp: IlcCompensator) -> Callable[[Service], bool]:
    return lambda s: (s.link_state == "up" and s.state == "learning" and bool(s.faults)
                      and s.faults[-1]["recovered"] is not None and s.loop.compensator is comp)


def _fault_times(svc: Service, t_fault: float) -> tuple[float | None, float | None]:
    if not svc.faults:
        return None, None
    f = svc.faults[-1]
    return f["detected"] - t_fault, None if f["recovered"] is None else f["recovered"] - t_fault


# ---- link faults: placement of every PES batch -----------------------------------------------------------
def link_row(url: str, kind: str, rate: float = 0.02, revolutions: int = 300, seed: int = 1,
             reference: Reference | None = None) -> dict:
    """One downstream fault class on PES frames, lockstep, zero injection: every batch placed or counted.

    After a first revolution, ``placed + lost`` must cover the stream exactly (``span``);
    ``misplaced`` counts placed batches whose values differ from the in-process reference at
    their sample index.
    """
    reference = reference or Reference()
    with FaultProxy(_address(url), seed=seed) as px:
        with Link.open(px.url) as link:
            loop = CompensatorLoop(link, lookahead=5 * load_preset(PRESET).sectors, timeout_s=POLICY.timeout_s)
            n = loop.info.sectors
            px.set_faults(down=LinkFaults(**{kind: rate}, ids={PES_ID}))
            loop.engage(ZeroInjection(loop.info, loop.lookahead), ramp_in=False)
            got: list[tuple[int, np.ndarray]] = []
            start: list[tuple[int, int, int]] = []  # (placed, lost, received) once a first revolution is in

            def on_pes(k: int, p: np.ndarray) -> bool:
                got.append((k, p))
                if not start and sum(x.size for _, x in got) >= n:
                    start.append((loop.counters.pes_batches, loop.counters.pes_lost, loop.pes_received))
                return sum(x.size for _, x in got) >= revolutions * n

            t0 = time.perf_counter()
            loop.run(on_pes, seconds=60)
            wall = time.perf_counter() - t0
            loop.disengage()
    b, lsb = loop.batch, loop.info.pes_lsb_track
    misplaced = sum(int(not np.allclose(p[j:j + b], reference(k + j, b), atol=0.5 * lsb))
                    for k, p in got for j in range(0, p.size, b))
    c = loop.counters  # the counters at the same two instants (batches placed but not yet handed on included)
    placed, lost, span = c.pes_batches - start[0][0], c.pes_lost - start[0][1], \
        (loop.pes_received - start[0][2]) // b
    injected = px.counters[DOWN][kind]
    detected = {"loss": c.pes_lost, "duplicate": c.pes_dropped, "reorder": c.pes_reordered,
                "corrupt_seq": c.pes_dropped, "corrupt_length": link.counters.rejected.get("length", 0),
                "corrupt_id": link.counters.rejected.get("unknown_id", 0), "stall": c.pes_stalls}[kind]
    return _row(f"pes_{kind}", direction=DOWN, rate=rate, injected=injected, detected=detected,
                detection_s=0.0 if detected else None, recovered=lost + placed >= span,
                data_lost=misplaced, unsafe=0, placed=placed, lost=lost, dropped=c.pes_dropped,
                span=span, misplaced=misplaced, rejected=dict(link.counters.rejected), wall_s=round(wall, 2))


def upstream_row(url: str, kinds: tuple[str, ...], rate: float = 0.01, seconds: float = 3.0, seed: int = 2) -> dict:
    """Injection-frame faults on a real-time drive while the ILC learns: what the drive reports, and safety."""
    with FaultProxy(_address(url), seed=seed) as px:
        with running_service(px.url) as svc:
            check = WireCheck.for_service(svc)
            px.on_frame = check
            comp = _learn(svc, 2)
            before = _drive_counters(svc)
            it0, frozen0 = comp.iteration, svc.frozen_revolutions
            flagged0 = svc.loop.counters.drive_rejected_revolutions
            px.set_faults(up=LinkFaults(**{k: rate for k in kinds}, ids=INJ_IDS))
            t0 = time.perf_counter()
            svc.run(seconds=seconds)
            px.set_faults(up=LinkFaults())
            svc.run(seconds=0.5)
            after = _drive_counters(svc)
            injected = sum(px.counters[UP][k] for k in kinds)
            lost = after.get("drive_lost", 0) - before.get("drive_lost", 0)
            late = after.get("drive_late", 0) - before.get("drive_late", 0)
            flagged = svc.loop.counters.drive_rejected_revolutions - flagged0  # revolutions, not frames
            detected = lost + flagged + (late // svc.loop.batch if "stall" in kinds else 0)
            row = _row("inj_" + "+".join(kinds), direction=UP, rate=rate, injected=injected, detected=detected,
                       detection_s=0.0 if detected else None,
                       recovered=svc.state == "learning" and not svc.faults and comp.iteration > it0,
                       unsafe=check.unsafe + after.get("drive_clamped", 0), drive_lost=lost, drive_late=late,
                       drive_rejected_revolutions=flagged,
                       frozen_revolutions=svc.frozen_revolutions - frozen0, link_faults=len(svc.faults),
                       iterations=comp.iteration - it0, state=svc.state, alarm=svc.status.alarm,
                       wall_s=round(time.perf_counter() - t0, 2))
    return row


# ---- link faults on a learning service -----------------------------------------------------------------
def pes_quality_row(url: str, rate: float = 0.02, revolutions: int = 60, seed: int = 3) -> dict:
    """PES batches lost while the ILC learns: adaptation frozen whenever the data is bad, then learning on."""
    with FaultProxy(_address(url), seed=seed) as px:
        with running_service(px.url) as svc:
            comp = _learn(svc, 2)
            px.set_faults(down=LinkFaults(loss=rate, ids={PES_ID}))
            rev0, frozen0 = svc.status.revolution, svc.frozen_revolutions
            violations = [0]

            def watch(s: Service) -> bool:  # adaptation must be frozen whenever the data is bad
                violations[0] += int(s.quality_frozen and not s.loop.compensator.frozen)
                return s.status.revolution >= rev0 + revolutions

            svc.run(seconds=30, until=watch)
            px.set_faults(down=LinkFaults())
            it_clean = comp.iteration
            _run_until(svc, lambda s: comp.iteration >= it_clean + 2, 20)
            row = _row("pes_loss_while_learning", direction=DOWN, rate=rate, injected=px.counters[DOWN]["loss"],
                       detected=svc.loop.counters.pes_lost, detection_s=0.0,
                       recovered=comp.iteration >= it_clean + 2 and not svc.quality_frozen,
                       frozen_revolutions=svc.frozen_revolutions - frozen0, revolutions=revolutions,
                       unfrozen_while_bad=violations[0])
    return row


def sever_row(url: str, seed: int = 4) -> dict:
    """Both sockets closed while the ILC learns: detected, reconnected, resumed from the snapshot."""
    with FaultProxy(_address(url), seed=seed) as px:
        with running_service(px.url) as svc:
            comp = _learn(svc, 3)
            it0 = comp.iteration
            px.sever()
            t0 = time.perf_counter()
            ok = _run_until(svc, _resumed(comp), 15)
            detected, recovered = _fault_times(svc, t0)
            _run_until(svc, lambda s: comp.iteration >= it0 + 2, 10)
            row = _row("severed_connection", injected=1, detected=len(svc.faults), detection_s=detected,
                       recovery_s=recovered, recovered=ok and comp.iteration >= it0 + 2,
                       data_lost=max(0, it0 - comp.iteration), alarm=svc.faults[0]["alarm"] if svc.faults else None,
                       reconnections=px.connections_served - 1)
    return row


def heartbeat_row(url: str, direction: str, seed: int = 5) -> dict:
    """Heartbeats dropped: COMP_HEARTBEAT (``up``: the drive's watchdog trips, the compensator sees it) or
    DRIVE_STATUS (``down``: the compensator ramps to zero through the data path), then healthy again."""
    with FaultProxy(_address(url), seed=seed) as px:
        with running_service(px.url) as svc:
            comp = _learn(svc, 2)
            it0 = comp.iteration
            gains: list[float] = []
            ids = {HEARTBEAT_ID} if direction == UP else {STATUS_ID}
            px.set_faults(**{direction: LinkFaults(loss=1.0, ids=ids)})
            t0, rev0 = time.perf_counter(), svc.status.revolution
            _run_until(svc, lambda s: bool(s.faults), 20)
            detected, _ = _fault_times(svc, t0)
            revs = svc.status.revolution - rev0
            _run_until(svc, lambda s: gains.append(s.loop.ramp.gain) or (s.transition is None
                                                                         and s.loop.ramp.gain == 0), 10)
            px.set_faults(**{direction: LinkFaults()})
            ok = _run_until(svc, _resumed(comp), 15)
            _run_until(svc, lambda s: comp.iteration >= it0 + 1, 10)
            row = _row(f"{'compensator' if direction == UP else 'drive'}_heartbeat_lost", direction=direction,
                       injected=1, frames_dropped=px.counters[direction]["loss"], detected=min(len(svc.faults), 1),
                       detection_s=detected,
                       detection_revolutions=revs, recovered=ok and comp.iteration >= it0 + 1,
                       data_lost=max(0, it0 - comp.iteration), ramped_to_zero=bool(gains) and min(gains) == 0.0,
                       alarm=svc.faults[0]["alarm"] if svc.faults else None)
    return row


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
        rro0 = svc.history[-1]["rro_3sigma_pct"]
        proc.kill()  # by its id: this process started it
        proc.wait()
        t0 = time.perf_counter()
        _run_until(svc, lambda s: bool(s.faults), 5)
        with drive_process(preset, seed=SEED, port=port, extra=DRIVE_EXTRA):
            ok = _run_until(svc, _resumed(comp), 30)
            detected, recovered = _fault_times(svc, t0)
            _run_revs(svc, 20, 10)
            rro1 = svc.history[-1]["rro_3sigma_pct"]
            row = _row("drive_restarted", injected=1, detected=len(svc.faults), detection_s=detected,
                       recovery_s=recovered, recovered=ok and comp.iteration >= it0,
                       data_lost=max(0, it0 - comp.iteration), rro_before_pct=round(rro0, 3),
                       rro_after_pct=round(rro1, 3), alarm=svc.faults[0]["alarm"] if svc.faults else None)
    return row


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


# ---- safety --------------------------------------------------------------------------------------------
class Hostile(Compensator):
    """Answers NaN, inf, values far beyond full scale and full-scale steps, in turn (DAC channel)."""

    name = "hostile"

    def __init__(self, info, lookahead):
        super().__init__(info, lookahead)
        self.produced = 0  # samples non-finite or beyond the drive's full scale

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        j = first_sample + self.lookahead + np.arange(pes.size)
        full = self.info.dac_full_scale
        v = np.select([j % 40 < 5, j % 40 < 10, j % 40 < 20], [np.nan, np.inf, -1e9], default=full)
        v = np.where(j % 2 == 0, v, -full)
        self.produced += int(np.count_nonzero(~np.isfinite(v) | (np.abs(v) > full)))
        return Injection(Channel.DAC, j[0], v)

    def snapshot(self) -> dict:
        return {}

    def restore(self, state: dict) -> None:
        pass


def hostile_row(url: str, revolutions: int = 40) -> dict:
    """NaN/inf/out-of-range injections: the safety limits (amplitude 20 %, slew 1 % of full scale per sample)
    cut them; nothing beyond the limits reaches the drive (checked on the wire and by the drive)."""
    with Link.open(url) as link:
        full = request_info(link)[0].dac_full_scale
    limits = SafetyLimits(0.2 * full, 0.01 * full)
    with FaultProxy(_address(url)) as px:
        with running_service(px.url, limits=limits) as svc:
            check = WireCheck.for_service(svc)
            px.on_frame = check
            comp = Hostile(svc.info, svc.loop.lookahead)
            svc.start(comp, "hostile")
            svc.guard.factor = float("inf")  # the divergence guard would stop it early: this row is about limits
            _run_revs(svc, revolutions, 20)
            drive = _drive_counters(svc)
            row = _row("non_finite_and_out_of_range_injection", injected=comp.produced,
                       detected=svc.loop.counters.clamped, detection_s=0.0, recovered=True,
                       unsafe=check.unsafe + drive.get("drive_clamped", 0), wire_frames=check.frames,
                       drive_clamped=drive.get("drive_clamped", 0), state=svc.state, alarm=svc.status.alarm)
    return row


def divergence_row(url: str, workdir: Path) -> dict:
    """A learning filter of the wrong sign (S off by 180 deg) after good learning: the guard stops the
    adaptation, restores the last good parameters (saved to the store) and raises an alarm."""
    store = StateStore(workdir / "divergence")
    with running_service(url, store=store) as svc:
        comp = _learn(svc, 3, averaging=1)
        _run_until(svc, lambda s: s.guard.good is not None and s.guard.good["iteration"] >= 2, 20)
        z_learned = np.array(comp.z)
        wrong = comp.snapshot()
        wrong["theta"] = [-x for x in wrong["theta"]]  # G_f = -1/S: e_{i+1} = (1 + gamma) e_i
        comp.restore(wrong)
        t0, rev0 = time.perf_counter(), svc.status.revolution
        diverged = [z_learned]

        def watch(s: Service) -> bool:
            if s.state != "fault":
                diverged[0] = np.array(comp.z)
            return s.state == "fault"

        _run_until(svc, watch, 30)
        detected = time.perf_counter() - t0 if svc.state == "fault" else None
        it, rev1, good = comp.iteration, svc.status.revolution, svc.guard.good
        _run_revs(svc, 20, 10)
        saved = store.load(svc.drive_key, svc.info, "ilc")[1]
        # restored: the guard's last good table (close to the learned one), not the diverged one
        restored = np.array(saved["z"])
        reverted = bool(svc.state == "fault" and "divergence" in (svc.status.alarm or "") and good is not None
                        and saved["z"] == good["z"] and comp.iteration == it
                        and np.linalg.norm(restored - z_learned) < 0.5 * np.linalg.norm(diverged[0] - z_learned))
        return _row("divergence_wrong_sign_filter", injected=1, detected=int(detected is not None),
                    detection_s=detected, detection_revolutions=rev1 - rev0, recovered=reverted,
                    divergence_reverted=int(reverted), alarm=svc.status.alarm, state=svc.state,
                    restored_distance=float(np.linalg.norm(restored - z_learned)),
                    diverged_distance=float(np.linalg.norm(diverged[0] - z_learned)),
                    adaptation_stopped=comp.iteration == it and (comp.frozen or svc.loop.compensator is not comp))


# ---- access control ------------------------------------------------------------------------------------
def unauthorised_row(workdir: Path) -> dict:
    """Commands from sessions that may not command: refused by the secure router (never reach the service)."""
    import zenoh

    from hil.commands.client import send_command
    from hil.commands.protocol import VERBS
    from hil.commands.server import CommandServer
    from hil.telemetry.router import secure_router

    attempts = refused = 0
    with secure_router(workdir) as client:
        for user, password in ((None, None), ("monitor", "wrong"), ("operator", "wrong")):
            attempts += 1
            try:
                client(user, password).close()
            except zenoh.ZError:
                refused += 1
        with client("service", "svc-secret") as service, client("monitor", "mon-secret") as monitor, \
                client("operator", "op-secret") as operator:
            with CommandServer(service, "lab", "d1", registry.methods()) as server:
                time.sleep(0.3)
                for verb in VERBS:
                    attempts += 1
                    replies = send_command(monitor, f"hil/lab/d1/cmd/{verb}", {}, timeout=0.5)
                    refused += int(replies == [] and server.pending() == [])
                got: queue.SimpleQueue = queue.SimpleQueue()
                operator.get("hil/lab/d1/cmd/status", got.put, timeout=3.0)
                t_end = time.perf_counter() + 3
                accepted = []
                while not accepted and time.perf_counter() < t_end:
                    accepted = server.pending()
                    time.sleep(0.02)
                for p in accepted:
                    p.reply({"ok": True, "state": "idle"})
    return _row("unauthorised_commands", injected=attempts, detected=refused, detection_s=0.0,
                recovered=len(accepted) == 1, unauthorised_commands_refused=refused,
                operator_accepted=len(accepted))


# ---- soak ----------------------------------------------------------------------------------------------
def _rss_mb() -> float:
    gc.collect()  # what is garbage is not growth; nor is what the allocator keeps after it is freed
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def soak(url: str, minutes: float, workdir: Path, restart_every: int = 5) -> dict:
    """A bounded lockstep run cycling through every method with start/hold/resume/stop, the service
    closed and opened again (same state directory) every ``restart_every`` cycles, after the drive
    was commissioned once (its model is loaded from the state directory at every start).

    Measures lost frames (ours and the drive's, and link faults; goal 0 without injected faults), the
    growth of this process's VmRSS after the first restart (the service runs in it; goal <= 5 MB) and
    of its open file descriptors.
    """
    store = StateStore(workdir / "soak")
    t_end = time.perf_counter() + 60 * minutes
    cycles = restarts = 0
    lost = {"pes_lost": 0, "drive_lost": 0, "link_faults": 0}
    rss0 = fds0 = None
    refused: list[str] = []
    with running_service(url, store=store) as svc:  # MFX-LMS and ARC need the drive's model: commission it once;
        _progress("soak: commissioning the drive")  # every restart loads it from the state directory
        svc.commission()
    while time.perf_counter() < t_end:
        with running_service(url, store=store) as svc:
            for _ in range(restart_every):
                for method in registry.methods():
                    for verb, params, revs in (("start", {"method": method}, 40), ("hold", {}, 10),
                                               ("resume", {}, 20), ("stop", {}, 10)):
                        reply = svc.request(verb, params)
                        if not reply["ok"]:
                            refused.append(f"{method} {verb}: {reply['error']['message']}")
                        _run_revs(svc, revs)
                    cycles += 1
                if time.perf_counter() > t_end:
                    break
            c = svc.loop.counters
            lost["pes_lost"] += c.pes_lost
            lost["link_faults"] += len(svc.faults)
            lost["drive_lost"] = c.drive_status.get("drive_lost", 0)  # the drive's count, since it started
        restarts += 1
        if rss0 is None:  # after the first cycle: imports, compilation and caches are warm
            rss0, fds0 = _rss_mb(), _fds()
        _progress(f"soak: {cycles} method cycles, {restarts} restarts, RSS {_rss_mb():.1f} MB, {_fds()} fds")
    return {"minutes": minutes, "methods": list(registry.methods()), "method_cycles": cycles,
            "service_restarts": restarts, "lost_frames": sum(lost.values()), **lost,
            "rss_growth_mb": round(_rss_mb() - (rss0 or 0), 2),
            "fd_growth": _fds() - (fds0 or 0), "refused_commands": refused[:10]}


# ---- the bench -----------------------------------------------------------------------------------------
def bench_faults(seconds_budget: float = 180.0, soak_minutes: float | None = None, fuzz: int = 2000) -> dict:
    """Run the fault matrix within ``seconds_budget`` (rows past it are skipped and listed), then the
    soak run (``soak_minutes``) and the fuzz properties (``fuzz`` examples each; 0: none).

    Returns the totals (``faults_injected``, ``faults_detected``, ``recovered``, ``data_lost``,
    ``unsafe_injections``, ``divergence_reverted``, ``unauthorised_commands_refused``), ``rows`` (one
    per fault, with its detection time), ``skipped``, ``soak`` and ``fuzz``.
    """
    logging.getLogger("can").setLevel(logging.CRITICAL)  # the faults make python-can log every broken socket
    t_end = time.perf_counter() + seconds_budget
    rows: list[dict] = []
    skipped: list[str] = []
    with tempfile.TemporaryDirectory(prefix="hil-faults-") as tmp:
        workdir = Path(tmp)

        def step(name: str, fn: Callable[[], dict]) -> None:
            if time.perf_counter() > t_end:
                skipped.append(name)
                return
            _progress(name)
            t0 = time.perf_counter()
            try:
                row = fn()
            except Exception as exc:  # noqa: BLE001 - a row that breaks is a result, not the end of the bench
                row = _row(name, error=f"{type(exc).__name__}: {exc}")
            row.pop("applied", None)
            row["seconds"] = round(time.perf_counter() - t0, 2)
            rows.append(row)

        reference = Reference()
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            for kind in LINK_KINDS:
                step(f"pes_{kind}", lambda k=kind: link_row(url, k, reference=reference))
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            step("pes_loss_while_learning", lambda: pes_quality_row(url))
            step("severed_connection", lambda: sever_row(url))
            step("compensator_heartbeat_lost", lambda: heartbeat_row(url, UP))
            step("drive_heartbeat_lost", lambda: heartbeat_row(url, DOWN))
            step("compensator_stalled", lambda: compensator_stall_row(url))
            step("divergence", lambda: divergence_row(url, workdir))
            step("compensator_killed", lambda: compensator_kill_row(url, workdir))
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):  # its own: it saturates the DAC
            step("non_finite_injection", lambda: hostile_row(url))
        step("drive_restarted", drive_restart_row)
        step("drive_watchdog_silence", lambda: watchdog_row("silence"))
        step("drive_watchdog_heartbeat", lambda: watchdog_row("heartbeat"))
        with drive_process(PRESET, mode="realtime", seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            for kind in LINK_KINDS:
                step(f"inj_{kind}", lambda k=kind: upstream_row(url, (k,)))
        step("unauthorised_commands", lambda: unauthorised_row(workdir))
        soaked = None
        if soak_minutes:
            with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
                soaked = soak(url, soak_minutes, workdir)
        fuzzed = None
        if fuzz:
            from .fuzz import run_fuzz

            try:
                with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
                    with running_service(url) as svc:
                        fuzzed = run_fuzz(fuzz, service=svc)
            except ModuleNotFoundError as exc:  # hypothesis comes with the [test] extra
                if exc.name != "hypothesis":
                    raise
                fuzzed = {"skipped": f"{exc}; or --fuzz 0"}
    ok = [r for r in rows if "error" not in r]
    return {
        "faults_injected": sum(r["injected"] for r in ok),
        "faults_detected": sum(min(r["detected"], r["injected"]) for r in ok),
        "recovered": f"{sum(bool(r['recovered']) for r in rows)}/{len(rows)}",
        "data_lost": sum(r["data_lost"] for r in ok),
        "unsafe_injections": sum(r["unsafe"] for r in ok),
        "divergence_reverted": sum(r.get("divergence_reverted", 0) for r in ok),
        "unauthorised_commands_refused": sum(r.get("unauthorised_commands_refused", 0) for r in ok),
        "rows": rows, "skipped": skipped, "soak": soaked, "fuzz": fuzzed,
    }

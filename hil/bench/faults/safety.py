"""Safety rows: hostile injections refused before the wire, a diverging method reverted, unauthorised commands."""

from __future__ import annotations

import queue
import time
from pathlib import Path

import numpy as np

from firmware_sim.fault_proxy import FaultProxy
from hil.algorithms import registry
from hil.algorithms.base import Compensator, Injection
from hil.core import Channel
from hil.protocol.link import Link
from hil.runtime.loop import request_info
from hil.runtime.persistence import StateStore
from hil.runtime.safety import SafetyLimits
from hil.runtime.service import Service

from .common import WireCheck, _address, _drive_counters, _learn, _row, _run_revs, _run_until, running_service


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

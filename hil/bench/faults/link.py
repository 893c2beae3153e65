"""Link faults (a fault proxy between python-can and the drive): placement of PES batches, and on a learning service."""

from __future__ import annotations

import time

import numpy as np

from firmware_sim.fault_proxy import DOWN, UP, FaultProxy, LinkFaults
from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.protocol.link import Link
from hil.runtime.loop import CompensatorLoop
from hil.runtime.service import Service

from .common import (
    HEARTBEAT_ID,
    INJ_IDS,
    PES_ID,
    POLICY,
    PRESET,
    STATUS_ID,
    Reference,
    WireCheck,
    _address,
    _drive_counters,
    _fault_times,
    _learn,
    _resumed,
    _row,
    _run_until,
    running_service,
)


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


RECOVERY_S = 10.0  # the longest upstream_row waits, after its faults end, for a timing fault to be recovered from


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
            # a host stall can trip the real-time drive's watchdog late in the run: wait (bounded) until any
            # such timing fault is recovered from, so the row reports where the service ends, not a moment of it
            svc.run(seconds=RECOVERY_S, until=lambda s: s.state == "learning"
                    and all(f["recovered"] is not None for f in s.faults))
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
                       link_faults_unrecovered=sum(f["recovered"] is None for f in svc.faults),
                       link_fault_alarms=sorted({f["alarm"] for f in svc.faults}),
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
            t0, rev0, first_drop = time.perf_counter(), svc.status.revolution, []

            def detected_yet(s: Service) -> bool:  # up: counted from the first of our heartbeats dropped; a proxy
                if direction == UP and not first_drop and px.counters[UP]["loss"]:  # lagging under load drops
                    first_drop.append(s.status.revolution)  # those queued before set_faults, later
                return bool(s.faults)

            _run_until(svc, detected_yet, 20)
            detected, _ = _fault_times(svc, t0)
            revs = svc.status.revolution - (first_drop[0] if first_drop else rev0)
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

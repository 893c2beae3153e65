"""The service's watch over the method, the data and the link.

:class:`Supervisor` holds what the service's state machine consults between PES blocks: the divergence
guard (PES 3 sigma against the baseline; the last good parameters), the data-quality freeze (adaptation
frozen from any anomaly until one whole revolution is clean), the drive's heartbeat (DRIVE_STATUS) and
reconnection after a link fault (re-open, re-read DRIVE_INFO, re-engage, resume what ran from its
snapshot). It acts only through the service's transitions: every fault ramps the injection to zero.

Faults of the link (:class:`~.states.FaultPolicy`): no PES for ``timeout_s``, a bus error or the drive no
longer engaged (its watchdog tripped, or it restarted) leave the compensator unable to send: it goes silent
and the drive's own watchdog ramps the injection out. Every ``retry_s`` the supervisor re-opens the bus
(the service's ``reopen``), re-reads DRIVE_INFO, re-engages and ramps back in what ran, restored from its
snapshot (learning goes on; nothing is learned again). No DRIVE_STATUS (the drive's heartbeat) for
``status_revolutions`` while PES still flows ramps the injection to zero through the data path; it ramps
back in when the heartbeat returns. Adaptation is frozen while the data is bad: from any lost, dropped or
rejected frame, or injection the drive reports lost or late (it then held the last value: the PES does not
answer what was sent), until one whole revolution of PES has been clean. A feedback method whose
injections the drive reports late on more than ``late_fraction`` of a revolution is ramped out (late, its
loop loses phase: ARC at a look-ahead of 40 samples on a host that could not keep up, 18 % late, drove the
PES to 124 % of track 3 sigma) and back in after ``status_revolutions`` on time.
"""

from __future__ import annotations

import time
from collections import deque
from typing import TYPE_CHECKING

import can
import numpy as np

from hil.algorithms.base import Compensator, ZeroInjection
from hil.algorithms.stats import RevolutionAccumulator
from hil.core import Channel

from .loop import CompensatorLoop, LinkFault
from .states import RUNNING, Guard, Transition

if TYPE_CHECKING:
    from .service import Service


class Supervisor:
    """Guards, data-quality freeze, heartbeat and reconnection of one :class:`~.service.Service`."""

    def __init__(self, svc: Service):
        self.svc = svc
        self.guard = Guard()
        #: link faults, oldest first: alarm, revolution, perf_counter times detected and recovered (None: not yet)
        self.faults: deque[dict] = deque(maxlen=256)
        self.frozen_samples = 0  # samples with adaptation frozen by bad data while a method ran
        self.quality_frozen = False
        self._anomalies = 0  # data anomalies counted so far (lost, dropped, rejected; the drive's lost, late)
        self._clean_from = 0  # first sample after the last anomaly
        #: "up", "heartbeat" (no DRIVE_STATUS, PES flowing), "late" (a feedback method's injections late),
        #: "down" (reconnecting)
        self.link_state = "up"
        self.resume: tuple[Transition, dict | None] | None = None  # what ran before a link fault, its snapshot
        self._retry_at = 0.0
        self.own_link = False  # the loop's link was opened by reconnecting (closed by the service)
        self._late_seen = 0  # the drive's late count at the last revolution
        self._on_time = 0  # revolutions without a late sample since a feedback method was ramped out for it

    # ---- the method --------------------------------------------------------------------------
    def divergence(self, pes: np.ndarray, comp: Compensator | None) -> None:
        """Track the baseline while idle; while a method runs, fault on divergence or its own alarm.

        ``pes``: one revolution [track], judged by ``3 RMS`` (:class:`~.states.Guard`)."""
        svc, g = self.svc, self.guard
        level = 3.0 * float(np.sqrt(np.mean(np.square(pes))))
        if svc.state in ("idle", "stopped"):
            g.baseline = level if g.baseline is None else 0.9 * g.baseline + 0.1 * level
            return
        if svc.state not in ("learning", "adapting") or g.baseline is None or comp is None:  # not identifying
            return
        if self.quality_frozen:  # late or lost samples: the PES judges the link (adaptation is frozen), not the method
            return
        if level > g.factor * g.baseline:
            svc.fault(f"divergence: PES 3 RMS {100 * level:.2f} % > {g.factor} x baseline "
                      f"{100 * g.baseline:.2f} %; last good parameters restored")
        else:
            g.best = level if g.best is None else min(g.best, level)
            if level <= min(g.baseline, g.margin * g.best) and svc.status.revolution % 8 == 0:
                g.good = comp.snapshot()
        internal_fault = comp.internals().get("fault") if hasattr(comp, "internals") else None
        if internal_fault:
            svc.fault(f"{svc.status.method}: {internal_fault}")

    # ---- the data ----------------------------------------------------------------------------
    def quality(self, k: int, n: int) -> None:
        """Freeze adaptation from a data anomaly until one whole revolution of PES has been clean."""
        loop = self.svc.loop
        c = loop.counters
        seen = c.pes_lost + c.pes_dropped + sum(loop.link.counters.rejected.values()) \
            + c.drive_status.get("drive_lost", 0) + c.drive_status.get("drive_late", 0)
        if seen != self._anomalies:
            self._anomalies, self._clean_from = seen, k + n
        self.quality_frozen = k + n < self._clean_from + self.svc.info.sectors
        comp = loop.compensator
        if self.quality_frozen and comp is not None and not isinstance(comp, ZeroInjection):
            comp.freeze(True)
            self.frozen_samples += n

    # ---- the link ----------------------------------------------------------------------------
    def heartbeat(self) -> None:
        """The drive's heartbeat (DRIVE_STATUS): lost while PES flows, ramp to zero; back, resume."""
        svc = self.svc
        age = (svc.loop.pes_next or 0) - svc.loop.status_sample
        revolutions = svc.policy.status_revolutions
        if self.link_state == "up" and age > revolutions * svc.info.sectors:
            self.lost(f"no DRIVE_STATUS (the drive's heartbeat) for {revolutions} revolutions")
            self.link_state = "heartbeat"
            svc.ramp_to(Transition(None, "fault", svc.status.method))
        elif self.link_state == "heartbeat" and age <= svc.info.sectors:
            self.link_state = "up"
            self.recovered()

    def punctuality(self) -> None:
        """Once a revolution: a feedback method whose injections came late is ramped out, and back in once they
        are on time again (:attr:`~.states.FaultPolicy.late_fraction`)."""
        svc = self.svc
        late = svc.loop.counters.drive_status.get("drive_late", 0)
        new, self._late_seen = late - self._late_seen, late
        limit = svc.policy.late_fraction * svc.info.sectors
        if self.link_state == "up" and new > limit and getattr(svc.loop.compensator, "feedback", False) \
                and svc.state in RUNNING:
            self.lost(f"{new} injection samples late in the last revolution (more than {limit:g}): the feedback "
                      "design assumes each arrives within its look-ahead; ramped out until they are on time")
            self.link_state, self._on_time = "late", 0
            svc.ramp_to(Transition(None, "fault", svc.status.method))
        elif self.link_state == "late":
            self._on_time = self._on_time + 1 if new == 0 else 0
            if self._on_time >= svc.policy.status_revolutions:
                self.link_state = "up"
                self.recovered()

    def down(self, why: str) -> None:
        """The link failed (:class:`LinkFault`): alarm, and reconnect from ``retry_s`` on."""
        self.lost(why)
        self.link_state, self._retry_at = "down", time.perf_counter() + self.svc.policy.retry_s

    def lost(self, why: str) -> None:
        """A link fault: remember what ran to resume it later (first detection only), alarm."""
        svc = self.svc
        if self.resume is None:
            self.resume = self._resumable()
            self.faults.append({"alarm": why, "revolution": svc.status.revolution,
                                "detected": time.perf_counter(), "recovered": None})
        svc.set_state("fault", alarm=f"link: {why}")

    def _resumable(self) -> tuple[Transition, dict | None]:
        """A pending transition, else commissioning's step (run again: ``{}``; zero while it fits), else the
        running compensator (and its snapshot), else the state as it is."""
        svc = self.svc
        if svc.transition is not None:
            return svc.transition, None
        plan = svc.commissioning
        if plan is not None and svc.state == "commissioning":
            step = None if plan.fitting else plan.step
            return Transition(step, "commissioning", "commission"), (None if step is None else {})
        comp = svc.loop.compensator
        if comp is None or isinstance(comp, ZeroInjection) or not (svc.state in RUNNING or svc.state == "holding"):
            return Transition(None, svc.state, svc.status.method), None
        return Transition(comp, svc.state, svc.status.method), comp.snapshot()

    def recovered(self) -> None:
        """The link is healthy again: ramp back in what ran, restored from its snapshot."""
        svc = self.svc
        t, state = self.resume or (svc.transition or Transition(None, svc.state, svc.status.method), None)
        self.resume = None
        if t.compensator is not None and state is not None:
            t.compensator.restore(state)
        if self.faults and self.faults[-1]["recovered"] is None:
            self.faults[-1]["recovered"] = time.perf_counter()
            svc.emit("alarm", {"alarm": None, "recovered": self.faults[-1]["alarm"], "state": t.state,
                               "revolution": svc.status.revolution})
        svc.status.alarm = None
        svc.ramp_to(t)

    def reconnect(self) -> bool:
        """One attempt once ``retry_s`` has passed: re-open the bus, re-read DRIVE_INFO, re-engage, resume."""
        svc = self.svc
        if time.perf_counter() < self._retry_at:
            time.sleep(min(self._retry_at - time.perf_counter(), 0.05))
            return False
        self._retry_at = time.perf_counter() + svc.policy.retry_s
        old = svc.loop
        link = None
        if svc.reopen is not None and self.own_link:
            old.link.close()  # first, so that the drive stops sending to a connection nobody reads
        try:
            link = svc.reopen() if svc.reopen is not None else old.link
            loop = CompensatorLoop(link, **svc.loop_args)
        except (LinkFault, OSError, can.CanError, ValueError):
            if link is not None and link is not old.link:
                link.close()
            return False
        if link is not old.link:
            self.own_link = True
        loop.counters, loop.on_injection = old.counters, svc.record_injection
        if loop.info != svc.info:  # another drive answers: what was learned does not apply to it
            svc.info, self.resume = loop.info, (Transition(None, "idle", None), None)
        svc.loop = loop
        svc.acc = RevolutionAccumulator(svc.info.sectors, window=svc.stats_window)
        t = self.resume[0] if self.resume else svc.transition
        channel = t.compensator.channel if t is not None and t.compensator is not None else Channel.DAC
        try:
            svc.engage(ZeroInjection(svc.info, loop.lookahead, channel), ramp_in=True)
        except LinkFault:
            return False
        self.link_state = "up"
        self.recovered()
        return True

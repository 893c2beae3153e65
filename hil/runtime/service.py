# Over 500 lines: the state machine; its transitions, guards and reconnection share the loop and the saved state.
"""The compensator service: state machine, bumpless transitions, telemetry, commands, safety.

States: ``idle`` -> ``identifying`` -> ``learning`` / ``adapting`` -> ``holding`` (frozen)
-> ``stopped``, plus ``fault``. The drive is always engaged (a zero injection when
nothing runs), so PES and telemetry flow in every state. Starting ramps the
injection in over one revolution, stopping ramps it to zero, switching method
ramps the old one out before the new one ramps in; adaptation is frozen while a
ramp runs. On any fault the injection ramps to zero and holds, and an alarm
says why. Commands arrive between PES blocks (never inside the algorithms); a
refused command changes nothing.

Faults of the link (:class:`FaultPolicy`): no PES for ``timeout_s``, a bus error
or the drive no longer engaged (its watchdog tripped, or it restarted) leave the
compensator unable to send: it goes silent and the drive's own watchdog ramps
the injection out. Every ``retry_s`` the service re-opens the bus (``reopen``),
re-reads DRIVE_INFO, re-engages and ramps back in what ran, restored from its
snapshot (learning goes on; nothing is learned again). No DRIVE_STATUS (the
drive's heartbeat) for ``status_revolutions`` while PES still flows ramps the
injection to zero through the data path; it ramps back in when the heartbeat
returns. Adaptation is frozen while the data is bad: from any lost, dropped or
rejected frame, or injection the drive reports lost or late (it then held the
last value: the PES does not answer what was sent), until one whole revolution
of PES has been clean. While a method runs its learned state is
saved whenever it changed (at most every ``autosave_revolutions``, by
:class:`~.persistence.Autosaver`), so a killed service restarted with the same state directory
resumes it. The verbs are :class:`~.handlers.CommandHandler`'s; the state machine's data (states,
transitions, the guard, the fault policy) is in :mod:`.states`.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import can
import numpy as np

from hil.algorithms import registry
from hil.algorithms.base import Compensator, Replay, ZeroInjection
from hil.algorithms.commissioning import Commissioning, CommissioningError
from hil.algorithms.stats import RevolutionAccumulator, harmonic_amplitudes, three_sigma_pct
from hil.core import SCHEMA_VERSION, Channel, ParameterError
from hil.model.drive_model import DriveModelFile, ModelFileError
from hil.protocol.link import Link

from .handlers import CommandHandler
from .loop import CompensatorLoop, LinkFault
from .persistence import Autosaver, StateStore
from .safety import SafetyLimits
from .states import RUNNING, FaultPolicy, Guard, ServiceStatus, Transition

HISTORY_LIMIT = 4096  #: revolutions of per-revolution stats kept in :attr:`Service.history` (~1 KB each)


class Service:
    """One drive's compensator service over ``link``.

    Parameters
    ----------
    link : Link
        Opened python-can link to the drive.
    station, drive : str
        Names in the key space ``hil/<station>/<drive>/...``.
    publisher, commands : optional
        A :class:`~hil.telemetry.publisher.TelemetryPublisher` and a
        :class:`~hil.commands.server.CommandServer` (None: no Zenoh, as in benches).
    store : StateStore, optional
        Where learned state is saved and restored (atomic writes).
    recorder : Recorder, optional
        Records PES, injections and telemetry.
    lookahead : int, optional
        Samples ahead the compensator answers (default: one revolution).
    limits : SafetyLimits, optional
        Amplitude and slew limits of every injected sample (default: the drive's full scale).
    policy : FaultPolicy, optional
        Fault detection and recovery (default ``FaultPolicy()``).
    reopen : callable, optional
        Returns a newly opened :class:`Link` to the same drive, for reconnecting after a link fault
        (None: the same link is used again, which survives a drive-side disengage but not a closed
        connection). Links it returns are closed by :meth:`close`.
    """

    def __init__(self, link: Link, station: str = "local", drive: str = "d0", publisher=None, commands=None,
                 store: StateStore | None = None, recorder=None, lookahead: int | None = None,
                 stats_window: int = 16, progress: bool = False, limits: SafetyLimits | None = None,
                 policy: FaultPolicy | None = None, reopen: Callable[[], Link] | None = None,
                 model: DriveModelFile | None = None):
        self.policy = policy or FaultPolicy()
        self.handler = CommandHandler(self)
        self.reopen = reopen
        for method in registry.methods():  # import them now: a first start must not stall the engaged link
            registry.compensator_class(method)
        self._loop_args = {"lookahead": lookahead, "limits": limits, "timeout_s": self.policy.timeout_s}
        self._designer: ThreadPoolExecutor | None = None  # designs run here, off the loop (_design)
        self._designing: list[tuple[Any, Future]] = []  # start commands answered once their design is done
        self._serving = False  # inside run()
        self.loop = CompensatorLoop(link, **self._loop_args)
        self.info = self.loop.info
        self.drive_key = f"{station}-{drive}"
        self.publisher, self.commands, self.store, self.recorder = publisher, commands, store, recorder
        self.status = ServiceStatus()
        self.acc = RevolutionAccumulator(self.info.sectors, window=stats_window)
        self.transition: Transition | None = None
        self.guard = Guard()
        self.progress = progress
        self.history: list[dict] = []  # per revolution stats (the demo's table), the last HISTORY_LIMIT
        self._reengage: Compensator | None = None
        self._stop_now = False
        self._until = None
        self.telemetry_s = self.telemetry_max_s = 0.0  # time spent on per-revolution telemetry (total, max)
        self.stats_window = stats_window
        #: link faults, oldest first: alarm, revolution, perf_counter times detected and recovered (None: not yet)
        self.faults: deque[dict] = deque(maxlen=256)
        self.frozen_samples = 0  # samples with adaptation frozen by bad data while a method ran
        self.quality_frozen = False
        self._anomalies = 0  # data anomalies counted so far (lost, dropped, rejected; the drive's lost, late)
        self._clean_from = 0  # first sample after the last anomaly
        self._link = "up"  # "up", "heartbeat" (no DRIVE_STATUS, PES flowing), "down" (reconnecting)
        self._resume: tuple[Transition, dict | None] | None = None  # what ran before a link fault, its snapshot
        self._retry_at = 0.0
        self._own_link = False
        self._closing = False
        self._saved: dict | None = None  # the state saved last (autosave skips an unchanged one)
        self._autosaver = Autosaver(store) if store is not None and self.policy.autosave_revolutions else None
        self._saved_rev = self._revolutions = 0  # revolutions seen (monotonic across reconnections)
        self.loop.on_injection = self._record_injection
        #: the drive model the methods are designed from (commissioned, loaded from the state directory or given)
        self.model: DriveModelFile | None = None
        self.commissioning: Commissioning | None = None  # the plan while commissioning runs
        self._engage(ZeroInjection(self.info, self.loop.lookahead, Channel.DAC), ramp_in=False)
        self._publish_state()
        self.use_model(model if model is not None else self._stored_model())

    def _stored_model(self) -> DriveModelFile | None:
        """The model commissioned earlier on this drive, from the state directory (one of another drive: none)."""
        path = self.store.model_path(self.drive_key) if self.store is not None else None
        if path is None or not path.exists():
            return None
        try:
            return DriveModelFile.load(path, self.info)
        except ModelFileError as exc:
            self._emit("alarm", {"alarm": f"stored drive model not used: {exc}", "state": self.state,
                                 "revolution": self.status.revolution})
            return None

    def use_model(self, model: DriveModelFile | None) -> None:
        """Design the methods from ``model`` (refused if it is another drive's); published in telemetry."""
        if model is not None:
            model.check_drive(self.info)
            self._emit("model", model.summary())
        self.model = model

    # ---- state -------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self.status.state

    @property
    def link_state(self) -> str:
        """``up``, ``heartbeat`` (no DRIVE_STATUS while PES flows) or ``down`` (reconnecting)."""
        return self._link

    def _set_state(self, state: str, alarm: str | None = None) -> None:
        changed = state != self.status.state or alarm is not None
        self.status.state = state
        if alarm is not None:
            self.status.alarm = alarm
            self._emit("alarm", {"alarm": alarm, "state": state, "revolution": self.status.revolution})
        if self.commands is not None:
            self.commands.state = state
        if changed:
            self._publish_state()

    def _publish_state(self) -> None:
        msg = {"state": self.status.state, "method": self.status.method, "alarm": self.status.alarm,
               "revolution": self.status.revolution, "lookahead": self.loop.lookahead}
        self._emit("state", msg)
        if self.progress:
            why = f": {self.status.alarm}" if self.status.state == "fault" and self.status.alarm else ""
            print(f"[hil] state {self.status.state} ({self.status.method}){why}", file=sys.stderr, flush=True)

    def _emit(self, kind: str, msg: dict) -> None:
        msg = {"schema": SCHEMA_VERSION, **msg}
        if self.publisher is not None:
            getattr(self.publisher, kind)(msg)
        if self.recorder is not None:
            self.recorder.event(kind, msg)

    def _running_state(self, comp: Compensator) -> str:
        if getattr(comp, "phase", None) == "identifying":
            return "identifying"
        return "learning" if comp.channel is Channel.REF else "adapting"

    # ---- commands (the verbs: hil/runtime/handlers.py) ----------------------------------------
    def request(self, verb: str, params: dict[str, Any] | None = None, built: Future | None = None) -> dict[str, Any]:
        """Apply one command (:class:`~.handlers.CommandHandler`); always a reply, a refused one changes nothing.

        ``built``: for ``start``, its design already under way (:meth:`_design`)."""
        return self.handler.handle(verb, params, built)

    def start(self, comp: Compensator, method: str) -> None:
        """Ramp the current injection out and ``comp`` in as it is; the guard keeps its baseline."""
        self.guard = Guard(baseline=self.guard.baseline)
        self._ramp_to(Transition(comp, self._running_state(comp), method))

    def _design(self, method: str, params: dict) -> Future:
        """:func:`registry.build` on the design thread: a design may take seconds (ARC's margins on the fitted
        model and its uncertainty corners: 2 s here) and the link must be served meanwhile, or the drive's
        watchdog trips (1 s)."""
        if self._designer is None:
            self._designer = ThreadPoolExecutor(1, thread_name_prefix="hil-design")
        return self._designer.submit(registry.build, method, self.info, self.loop.lookahead, params, self.model)

    def commission(self, params: dict[str, Any] | None = None,
                   progress: Callable[[dict], None] | None = None) -> DriveModelFile:
        """Run the ``commission`` verb to its end (serving the link); the model, or CommissioningError."""
        reply = self.request("commission", params or {})
        if not reply["ok"]:
            raise CommissioningError(reply["error"]["message"])
        last = [None]

        def done(s: Service) -> bool:
            if progress is not None and s.commissioning is not None and s.commissioning.stage != last[0]:
                last[0] = s.commissioning.stage
                progress(s.commissioning.progress())
            return s.commissioning is None and s.transition is None

        self.run(until=done)
        if self.state == "fault" or self.model is None:
            raise CommissioningError(self.status.alarm or "commissioning did not finish")
        return self.model

    def _commission(self) -> None:
        """Drive the commissioning plan: the next step once one is done; the model (or the fault) at the end."""
        plan = self.commissioning
        if plan is None or self.transition is not None or not plan.advance():
            return
        if not plan.finished:
            self._ramp_to(Transition(plan.step, "commissioning", "commission"))
            return
        self.commissioning = None
        try:
            model = plan.result()
        except CommissioningError as exc:
            self._fault(f"commissioning refused: {exc}")
            return
        if self.store is not None:
            model.save(self.store.model_path(self.drive_key))
        self.use_model(model)
        self._ramp_to(Transition(None, "idle", None))

    def _save(self) -> bool:
        comp = self.loop.compensator
        if self.store is None or self.status.method is None or comp is None or isinstance(comp, Replay):
            return False  # a failed method's stand-in: the last state saved stands
        state = comp.snapshot()
        with self._autosaver.writing if self._autosaver is not None else contextlib.nullcontext():
            if self._autosaver is not None:
                self._autosaver.direct()
            self.store.save(self.drive_key, self.info, self.status.method, state)
        self._saved, self._saved_rev = state, self._revolutions
        return True

    def _try_save(self) -> bool:
        """:meth:`_save` that never raises: a failed save is an alarm, not a refused stop."""
        try:
            return self._save()
        except (OSError, ParameterError) as exc:
            self._emit("alarm", {"alarm": f"state not saved: {exc}", "state": self.state,
                                 "revolution": self.status.revolution})
            return False

    # ---- transitions -------------------------------------------------------------------------
    def _ramp_to(self, t: Transition) -> None:
        """Ramp the current injection out; :meth:`_advance` applies ``t`` at zero."""
        self.transition = t
        self.loop.ramp.target = 0.0
        if self.loop.compensator is not None:
            self.loop.compensator.freeze(True)

    def _advance(self) -> bool:
        """Apply a pending transition once the ramp is at zero; True when the channel must change."""
        t, ramp = self.transition, self.loop.ramp
        if t is None:
            comp = self.loop.compensator
            if ramp.settled and comp is not None and comp.frozen and self.state in RUNNING \
                    and not self.quality_frozen:
                comp.freeze(False)  # ramp-in done (and the data is good)
            if comp is not None and self.state == "identifying" and getattr(comp, "phase", "") != "identifying":
                self._set_state(self._running_state(comp))
            return False
        if not (ramp.settled and ramp.gain == 0.0):
            return False
        self.transition = None
        comp = t.compensator or ZeroInjection(self.info, self.loop.lookahead, self.loop.channel)
        self.status.method = t.method
        self._set_state(t.state)
        if comp.channel != self.loop.channel:
            self._reengage = comp
            return True
        comp.freeze(t.compensator is not None)  # frozen until the ramp-in settles
        self.loop.switch(comp)
        self.loop.ramp.target = 1.0
        return False

    def _engage(self, comp: Compensator, ramp_in: bool) -> None:
        if self.loop.compensator is not None:
            self.loop.disengage()
        comp.freeze(ramp_in and not isinstance(comp, ZeroInjection))
        self.loop.engage(comp, ramp_in=ramp_in)

    def _fault(self, why: str) -> None:
        comp = self.loop.compensator
        if comp is not None and self.guard.good and not isinstance(comp, ZeroInjection):
            comp.restore(self.guard.good)
            self._try_save()  # what a restart or `load` finds is the good state, not the diverged one
        self._set_state("fault", alarm=why)
        self._ramp_to(Transition(None, "fault", self.status.method))

    # ---- data --------------------------------------------------------------------------------
    def _record_injection(self, first: int, channel: Channel, values: np.ndarray) -> None:
        if self.recorder is not None:
            self.recorder.injection(first, channel, values)

    def _link_stats(self) -> dict:
        c = self.loop.counters
        return {"lookahead": self.loop.lookahead, "late": c.late + c.drive_status.get("drive_late", 0),
                "lost": c.pes_lost + c.drive_status.get("drive_lost", 0), "clamped": c.clamped,
                "drive_clamped": c.drive_status.get("drive_clamped", 0), "sent_batches": c.sent_batches,
                "pes_batches": c.pes_batches, "pes_dropped": c.pes_dropped,
                "rejected": dict(self.loop.link.counters.rejected),
                "telemetry_dropped": getattr(self.publisher, "dropped", 0), "link": self._link,
                "faults": len(self.faults), "quality_frozen": self.quality_frozen,
                "frozen_revolutions": round(self.frozen_revolutions, 2)}

    def _revolution(self, rev: int, pes: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.status.revolution = rev
        comp = self.loop.compensator
        table = None if comp is None else comp.table_since(rev * self.info.sectors)
        # RRO and NRRO over one table's revolutions only: a window across a table change counts the
        # change as NRRO
        since = None if table is None else -(-table // self.info.sectors)
        window = self.acc.stats(since)
        one = three_sigma_pct(pes)
        stats = {"revolution": rev, "pes_3sigma_pct": one, "rro_3sigma_pct": window["rro_3sigma_pct"],
                 "nrro_3sigma_pct": window["nrro_3sigma_pct"], "max_abs_pes_pct": window["max_abs_pes_pct"],
                 "window_pes_3sigma_pct": window["pes_3sigma_pct"], "window_revolutions": window["revolutions"],
                 "table_revolution": since,
                 "state": self.state,
                 "method": self.status.method,
                 "harmonics_pct": harmonic_amplitudes(pes, min(10, self.info.sectors // 2))[1:].tolist(),
                 "internals": comp.internals() if comp is not None else {}}
        self.history.append(stats)
        if len(self.history) > HISTORY_LIMIT + HISTORY_LIMIT // 8:
            del self.history[:-HISTORY_LIMIT]
        self._emit("stats", stats)
        self._emit("link", {"revolution": rev, **self._link_stats()})
        if self.publisher is not None:
            self.publisher.pes(pes.astype(np.float32), revolution=rev)
        spent = time.perf_counter() - t0  # statistics + publishing of one revolution
        self.telemetry_s += spent
        self.telemetry_max_s = max(self.telemetry_max_s, spent)
        if self.commissioning is not None and self.state == "commissioning":
            why = self.commissioning.revolution(pes)
            if why is not None:
                self.commissioning.abort(why)
                self.commissioning = None
                self._fault(f"commissioning stopped: {why}")
        self._guard(one / 100.0, comp)
        self._autosave(comp)

    def _autosave(self, comp: Compensator | None) -> None:
        """Hand a changed learned state to the background writer, at most every ``autosave_revolutions``."""
        self._revolutions += 1
        saver = self._autosaver
        if saver is None:
            return
        if saver.error is not None:
            self._emit("alarm", {"alarm": f"state not saved: {saver.error}", "state": self.state,
                                 "revolution": self.status.revolution})
            saver.error = None
        running = self.state in RUNNING or self.state == "holding"
        if not running or self._revolutions < self._saved_rev + self.policy.autosave_revolutions \
                or self.quality_frozen or self.transition is not None or self.status.method is None:
            return
        state = comp.snapshot()
        if state != self._saved:
            saver.put(self.drive_key, self.info, self.status.method, state)
            self._saved, self._saved_rev = state, self._revolutions

    def _guard(self, pes_3sigma: float, comp: Compensator | None) -> None:
        g = self.guard
        if self.state in ("idle", "stopped"):
            g.baseline = pes_3sigma if g.baseline is None else 0.9 * g.baseline + 0.1 * pes_3sigma
            return
        if self.state not in ("learning", "adapting") or g.baseline is None or comp is None:  # not identifying
            return
        if self.quality_frozen:  # late or lost samples: the PES judges the link (adaptation is frozen), not the method
            return
        if pes_3sigma > g.factor * g.baseline:
            self._fault(f"divergence: PES 3-sigma {100 * pes_3sigma:.2f} % > {g.factor} x baseline "
                        f"{100 * g.baseline:.2f} %; last good parameters restored")
        else:
            g.best = pes_3sigma if g.best is None else min(g.best, pes_3sigma)
            if pes_3sigma <= min(g.baseline, g.margin * g.best) and self.status.revolution % 8 == 0:
                g.good = comp.snapshot()
        internal_fault = comp.internals().get("fault") if hasattr(comp, "internals") else None
        if internal_fault:
            self._fault(f"{self.status.method}: {internal_fault}")

    def _quality(self, k: int, n: int) -> None:
        """Freeze adaptation from a data anomaly until one whole revolution of PES has been clean."""
        c = self.loop.counters
        seen = c.pes_lost + c.pes_dropped + sum(self.loop.link.counters.rejected.values()) \
            + c.drive_status.get("drive_lost", 0) + c.drive_status.get("drive_late", 0)
        if seen != self._anomalies:
            self._anomalies, self._clean_from = seen, k + n
        self.quality_frozen = k + n < self._clean_from + self.info.sectors
        comp = self.loop.compensator
        if self.quality_frozen and comp is not None and not isinstance(comp, ZeroInjection):
            comp.freeze(True)
            self.frozen_samples += n

    @property
    def frozen_revolutions(self) -> float:
        """Revolutions of PES during which adaptation was frozen by bad data."""
        return self.frozen_samples / self.info.sectors

    def _heartbeat(self) -> None:
        """The drive's heartbeat (DRIVE_STATUS): lost while PES flows, ramp to zero; back, resume."""
        age = (self.loop.pes_next or 0) - self.loop.status_sample
        if self._link == "up" and age > self.policy.status_revolutions * self.info.sectors:
            self._lost(f"no DRIVE_STATUS (the drive's heartbeat) for {self.policy.status_revolutions} revolutions")
            self._link = "heartbeat"
            self._ramp_to(Transition(None, "fault", self.status.method))
        elif self._link == "heartbeat" and age <= self.info.sectors:
            self._link = "up"
            self._recovered()

    def _lost(self, why: str) -> None:
        """A link fault: remember what ran to resume it later (first detection only), alarm."""
        if self._resume is None:
            self._resume = self._resumable()
            self.faults.append({"alarm": why, "revolution": self.status.revolution,
                                "detected": time.perf_counter(), "recovered": None})
        self._set_state("fault", alarm=f"link: {why}")

    def _resumable(self) -> tuple[Transition, dict | None]:
        """A pending transition, else the running compensator (and its snapshot), else the state as it is."""
        if self.transition is not None:
            return self.transition, None
        comp = self.loop.compensator
        if comp is None or isinstance(comp, ZeroInjection) or not (self.state in RUNNING or self.state == "holding"):
            return Transition(None, self.state, self.status.method), None
        return Transition(comp, self.state, self.status.method), comp.snapshot()

    def _recovered(self) -> None:
        """The link is healthy again: ramp back in what ran, restored from its snapshot."""
        t, state = self._resume or (self.transition or Transition(None, self.state, self.status.method), None)
        self._resume = None
        if t.compensator is not None and state is not None:
            t.compensator.restore(state)
        if self.faults and self.faults[-1]["recovered"] is None:
            self.faults[-1]["recovered"] = time.perf_counter()
            self._emit("alarm", {"alarm": None, "recovered": self.faults[-1]["alarm"], "state": t.state,
                                 "revolution": self.status.revolution})
        self.status.alarm = None
        self._ramp_to(t)

    def _reconnect(self) -> bool:
        """One attempt once ``retry_s`` has passed: re-open the bus, re-read DRIVE_INFO, re-engage, resume."""
        if time.perf_counter() < self._retry_at:
            time.sleep(min(self._retry_at - time.perf_counter(), 0.05))
            return False
        self._retry_at = time.perf_counter() + self.policy.retry_s
        old = self.loop
        link = None
        if self.reopen is not None and self._own_link:
            old.link.close()  # first, so that the drive stops sending to a connection nobody reads
        try:
            link = self.reopen() if self.reopen is not None else old.link
            loop = CompensatorLoop(link, **self._loop_args)
        except (LinkFault, OSError, can.CanError, ValueError):
            if link is not None and link is not old.link:
                link.close()
            return False
        if link is not old.link:
            self._own_link = True
        loop.counters, loop.on_injection = old.counters, self._record_injection
        if loop.info != self.info:  # another drive answers: what was learned does not apply to it
            self.info, self._resume = loop.info, (Transition(None, "idle", None), None)
        self.loop = loop
        self.acc = RevolutionAccumulator(self.info.sectors, window=self.stats_window)
        t = self._resume[0] if self._resume else self.transition
        channel = t.compensator.channel if t is not None and t.compensator is not None else Channel.DAC
        try:
            self._engage(ZeroInjection(self.info, loop.lookahead, channel), ramp_in=True)
        except LinkFault:
            return False
        self._link = "up"
        self._recovered()
        return True

    def _on_pes(self, k: int, pes: np.ndarray) -> bool:
        if self.loop.method_error is not None:  # the method raised: its last revolution is replayed, ramped out
            why, self.loop.method_error = self.loop.method_error, None
            self._set_state("fault", alarm=f"method failed: {why}")
            self._ramp_to(Transition(None, "fault", self.status.method))
        self._quality(k, pes.size)
        self._heartbeat()
        if self.recorder is not None:
            self.recorder.pes(k, pes)
        for rev, row in self.acc.feed(k, pes):
            self._revolution(rev, row)
        self._commission()
        if self.commands is not None:
            for pending in self.commands.pending():
                cmd = pending.command
                if cmd.verb == "start":
                    with contextlib.suppress(ParameterError):  # else refused at once, below
                        method, _, params = CommandHandler.start_params(cmd.params)
                        self._designing.append((pending, self._design(method, params)))
                        continue
                pending.reply(self.request(cmd.verb, cmd.params))
            for waiting in [w for w in self._designing if w[1].done()]:  # answered once designed
                self._designing.remove(waiting)
                pending, design = waiting
                pending.reply(self.request("start", pending.command.params, built=design))
        return self._advance() or self._stop_now

    def run(self, seconds: float | None = None, until=None) -> None:
        """Serve until ``seconds`` pass or ``until(service)`` is true; faults are survived, not raised."""
        serving, self._serving = self._serving, True
        try:
            self._serve(seconds, until)
        finally:
            self._serving = serving

    def _serve(self, seconds: float | None, until) -> None:
        t_end = None if seconds is None else time.perf_counter() + seconds
        self._stop_now = False
        self._until = until
        while t_end is None or time.perf_counter() < t_end:
            if self._link == "down":
                if self._closing or (until is not None and until(self)):
                    return
                self._reconnect()
                continue
            left = None if t_end is None else max(t_end - time.perf_counter(), 0.0)
            try:
                self.loop.run(self._check, seconds=left if left is not None else 1.0)
                if self._reengage is not None:
                    comp, self._reengage = self._reengage, None
                    self._engage(comp, ramp_in=not isinstance(comp, ZeroInjection))
            except LinkFault as exc:
                self._lost(str(exc))
                self._link, self._retry_at = "down", time.perf_counter() + self.policy.retry_s
                continue
            if self._stop_now:
                return

    def _check(self, k: int, pes: np.ndarray) -> bool:
        done = self._on_pes(k, pes)
        if self._until is not None and self._until(self):
            self._stop_now = True
        return done or self._stop_now

    def close(self) -> None:
        """Ramp out, save, disengage, flush telemetry and recording (once; a second call does nothing)."""
        if self._closing:
            return
        if self._autosaver is not None:
            self._autosaver.close()
        if self._designer is not None:
            self._designer.shutdown(wait=False, cancel_futures=True)
        self._try_save()
        self._closing = True
        try:
            if self.loop.ramp.gain > 0 and self.loop.compensator is not None and self._link != "down":
                self._ramp_to(Transition(None, "stopped", None))
                self.run(seconds=2.0, until=lambda s: s.transition is None)
            self.loop.disengage()
        except Exception:  # noqa: BLE001 - the link may already be gone
            pass
        if self._own_link:
            self.loop.link.close()
        if self.commands is not None:
            self.commands.close()
        if self.publisher is not None:
            self.publisher.close()
        if self.recorder is not None:
            self.recorder.close()


@contextlib.contextmanager
def running_service(url: str | None, **kw: Any) -> Iterator[Service]:
    """A :class:`Service` on the bus at ``url`` (see :func:`~hil.protocol.link.bus_config`) that re-opens
    the same URL after a link fault; closed on exit, with the link it was opened on.

    ``kw`` are :class:`Service`'s keyword arguments (not ``reopen``).
    """
    with Link.open(url) as first:
        svc = Service(first, reopen=lambda: Link.open(url), **kw)
        try:
            yield svc
        finally:
            svc.close()

"""The compensator service: state machine, bumpless transitions, telemetry, commands, safety.

States: ``idle`` -> ``identifying`` -> ``learning`` / ``adapting`` -> ``holding`` (frozen) -> ``stopped``,
plus ``fault``. The drive is always engaged (a zero injection when nothing runs), so PES and telemetry
flow in every state. Starting ramps the injection in over one revolution, stopping ramps it to zero,
switching method ramps the old one out before the new one ramps in; adaptation is frozen while a ramp
runs. On any fault the injection ramps to zero and holds, and an alarm says why. Commands arrive between
PES blocks (never inside the algorithms); a refused command changes nothing.

The service delegates: the verbs to :class:`~.handlers.CommandHandler`, the guards, the data-quality
freeze, the heartbeat and reconnection to :class:`~.supervisor.Supervisor`, saving a changed learned
state (at most every ``autosave_revolutions``: a killed service restarted on the same state directory
resumes it) to :class:`~.persistence.Autosaver`; the state machine's data is in :mod:`.states`.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from hil.algorithms import registry
from hil.algorithms.base import Compensator, Replay, ZeroInjection
from hil.algorithms.commissioning import Commissioning, CommissioningError
from hil.algorithms.stats import RevolutionAccumulator, harmonic_amplitudes, three_sigma_pct
from hil.commands.protocol import CommandError
from hil.core import SCHEMA_VERSION, Channel, ParameterError
from hil.model.drive_model import DriveModelFile, ModelFileError
from hil.protocol.link import Link

from .handlers import REFUSALS, SUPERSEDING, CommandHandler, Designed
from .loop import CompensatorLoop, LinkFault
from .persistence import Autosaver, StateStore
from .safety import SafetyLimits
from .states import RUNNING, FaultPolicy, Guard, ServiceStatus, Transition
from .supervisor import Supervisor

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
                 model: DriveModelFile | None = None, busy_poll: bool = False):
        self.policy = policy or FaultPolicy()
        self.handler = CommandHandler(self)
        self.reopen = reopen
        for method in registry.methods():  # import them now: a first start must not stall the engaged link
            registry.compensator_class(method)
        self.loop_args = {"lookahead": lookahead, "limits": limits, "timeout_s": self.policy.timeout_s,
                          "busy_poll": busy_poll}
        self._workers: dict[str, ThreadPoolExecutor] = {}  # off the loop: "design" (methods), "fit" (_off_loop)
        self._designing: list[tuple[Any, Designed]] = []  # start and load commands answered once designed
        self._serving = False  # inside run()
        self.loop = CompensatorLoop(link, **self.loop_args)
        self.info = self.loop.info
        self.drive_key = f"{station}-{drive}"
        self.publisher, self.commands, self.store, self.recorder = publisher, commands, store, recorder
        self.status = ServiceStatus()
        self.acc = RevolutionAccumulator(self.info.sectors, window=stats_window)
        self.transition: Transition | None = None
        self.supervisor = Supervisor(self)
        self.progress = progress
        self.history: list[dict] = []  # per revolution stats (the demo's table), the last HISTORY_LIMIT
        self._reengage: Compensator | None = None
        self._stop_now = False
        self._until = None
        self.telemetry_s = self.telemetry_max_s = 0.0  # time spent on per-revolution telemetry (total, max)
        self.stats_window = stats_window
        self._closing = False
        self._saved: dict | None = None  # the state saved last (autosave skips an unchanged one)
        self._autosaver = Autosaver(store) if store is not None and self.policy.autosave_revolutions else None
        self._saved_rev = self._revolutions = 0  # revolutions seen (monotonic across reconnections)
        self.loop.on_injection = self.record_injection
        #: the drive model the methods are designed from (commissioned, loaded from the state directory or given)
        self.model: DriveModelFile | None = None
        self.commissioning: Commissioning | None = None  # the plan while commissioning runs
        self._fit: tuple[Commissioning, Future] | None = None  # a plan and its model being fitted ("fit" thread)
        self.engage(ZeroInjection(self.info, self.loop.lookahead, Channel.DAC), ramp_in=False)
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
            self.emit("alarm", {"alarm": f"stored drive model not used: {exc}", "state": self.state,
                                 "revolution": self.status.revolution})
            return None

    def use_model(self, model: DriveModelFile | None) -> None:
        """Design the methods from ``model`` (refused if it is another drive's); published in telemetry."""
        if model is not None:
            model.check_drive(self.info)
            self.emit("model", model.summary())
        self.model = model

    # ---- state -------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self.status.state

    @property
    def link_state(self) -> str:
        """``up``, ``heartbeat`` (no DRIVE_STATUS while PES flows) or ``down`` (reconnecting)."""
        return self.supervisor.link_state

    def set_state(self, state: str, alarm: str | None = None) -> None:
        changed = state != self.status.state or alarm is not None
        self.status.state = state
        if alarm is not None:
            self.status.alarm = alarm
            self.emit("alarm", {"alarm": alarm, "state": state, "revolution": self.status.revolution})
        if self.commands is not None:
            self.commands.state = state
        if changed:
            self._publish_state()

    def _publish_state(self) -> None:
        msg = {"state": self.status.state, "method": self.status.method, "alarm": self.status.alarm,
               "revolution": self.status.revolution, "lookahead": self.loop.lookahead}
        self.emit("state", msg)
        if self.progress:
            why = f": {self.status.alarm}" if self.status.state == "fault" and self.status.alarm else ""
            print(f"[hil] state {self.status.state} ({self.status.method}){why}", file=sys.stderr, flush=True)

    def emit(self, kind: str, msg: dict) -> None:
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
    def request(self, verb: str, params: dict[str, Any] | None = None, built: Designed | None = None) -> dict[str, Any]:
        """Apply one command (:class:`~.handlers.CommandHandler`); always a reply, a refused one changes nothing.

        ``built``: for ``start`` and ``load``, the design already under way (``CommandHandler.design_request``)."""
        return self.handler.handle(verb, params, built)

    def start(self, comp: Compensator, method: str) -> None:
        """Ramp the current injection out and ``comp`` in as it is; the guard keeps its baseline."""
        self.guard = Guard(baseline=self.guard.baseline)
        self.ramp_to(Transition(comp, self._running_state(comp), method))

    def _design(self, method: str, params: dict, state: dict | None = None) -> Future:
        """:func:`registry.build` on the design thread (:meth:`_off_loop`), then ``state`` restored on it (ARC's
        restore admits its ``Q`` through the margin guard: milliseconds, off the loop too)."""
        return self._off_loop("design", _build_restored, method, self.info, self.loop.lookahead, params, self.model,
                              state)

    def _off_loop(self, worker: str, fn: Callable, *args: Any) -> Future:
        """``fn(*args)`` on the thread ``worker``: a design or a fit may take seconds (ARC's margins on the fitted
        model and its uncertainty corners: 2 s here; commissioning's fit of a 500-sector drive: 10 s) and the
        link must be served meanwhile, or the drive's watchdog trips (1 s). A fit has its own thread: a design
        asked for after a stop does not wait for the fit that was abandoned."""
        if worker not in self._workers:
            self._workers[worker] = ThreadPoolExecutor(1, thread_name_prefix=f"hil-{worker}")
        return self._workers[worker].submit(fn, *args)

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
        if self._fit is not None and self._fit[0] is not plan:  # a stopped plan's
            self._fit = None
        if plan is None or self.transition is not None or self.supervisor.link_state != "up":
            return  # a link fault: the supervisor resumes the plan's step once the link is back
        if self._fit is not None:  # every measurement is in: the model is fitted off the loop at zero injection
            fit = self._fit[1]
            if not fit.done():
                return
            self._fit = None
            failed = "cancelled" if fit.cancelled() else fit.exception()
            if failed is not None:  # fit() keeps the errors it expects: this one it did not
                self.commissioning = None
                self.fault(f"commissioning refused: fit failed: {failed!r}")
                return
        elif not plan.advance():
            return
        elif plan.fitting:
            self._fit = (plan, self._off_loop("fit", plan.fit))
            self.ramp_to(Transition(None, "commissioning", "commission"))  # the last measurement out
            return
        if not plan.finished:
            self.ramp_to(Transition(plan.step, "commissioning", "commission"))
            return
        self.commissioning = None
        try:
            model = plan.result()
        except CommissioningError as exc:
            self.fault(f"commissioning refused: {exc}")
            return
        if self.store is not None:
            model.save(self.store.model_path(self.drive_key))
        self.use_model(model)
        self.ramp_to(Transition(None, "idle", None))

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
            self.emit("alarm", {"alarm": f"state not saved: {exc}", "state": self.state,
                                 "revolution": self.status.revolution})
            return False

    # ---- transitions -------------------------------------------------------------------------
    def ramp_to(self, t: Transition) -> None:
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
                self.set_state(self._running_state(comp))
            return False
        if not (ramp.settled and ramp.gain == 0.0):
            return False
        self.transition = None
        comp = t.compensator or ZeroInjection(self.info, self.loop.lookahead, self.loop.channel)
        self.status.method = t.method
        self.set_state(t.state)
        if comp.channel != self.loop.channel:
            self._reengage = comp
            return True
        comp.freeze(t.compensator is not None)  # frozen until the ramp-in settles
        self.loop.switch(comp)
        self.loop.ramp.target = 1.0
        return False

    def engage(self, comp: Compensator, ramp_in: bool) -> None:
        if self.loop.compensator is not None:
            self.loop.disengage()
        comp.freeze(ramp_in and not isinstance(comp, ZeroInjection))
        self.loop.engage(comp, ramp_in=ramp_in)

    def fault(self, why: str) -> None:
        comp = self.loop.compensator
        if comp is not None and self.guard.good and not isinstance(comp, ZeroInjection):
            comp.restore(self.guard.good)
            self._try_save()  # what a restart or `load` finds is the good state, not the diverged one
        self.set_state("fault", alarm=why)
        self.ramp_to(Transition(None, "fault", self.status.method))

    # ---- data --------------------------------------------------------------------------------
    def record_injection(self, first: int, channel: Channel, values: np.ndarray) -> None:
        if self.recorder is not None:
            self.recorder.injection(first, channel, values)

    def _link_stats(self) -> dict:
        c = self.loop.counters
        return {"lookahead": self.loop.lookahead, "late": c.late + c.drive_status.get("drive_late", 0),
                "lost": c.pes_lost + c.drive_status.get("drive_lost", 0), "clamped": c.clamped,
                "drive_clamped": c.drive_status.get("drive_clamped", 0), "sent_batches": c.sent_batches,
                "pes_batches": c.pes_batches, "pes_dropped": c.pes_dropped,
                "rejected": dict(self.loop.link.counters.rejected),
                "telemetry_dropped": getattr(self.publisher, "dropped", 0), "link": self.supervisor.link_state,
                "faults": len(self.faults), "quality_frozen": self.quality_frozen,
                "frozen_revolutions": round(self.frozen_revolutions, 2)}

    def _revolution(self, rev: int, pes: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.status.revolution = rev
        comp = self.loop.compensator
        table = None if comp is None else comp.table_since(rev * self.info.sectors)
        # RRO and NRRO over one table's revolutions only, and only those it went out whole (not ramped, nor
        # replaced by a zero injection across a link fault): a window across a change counts it as NRRO
        since = None if table is None else -(-table // self.info.sectors)
        n, loop = self.info.sectors, self.loop
        whole = -(-loop.in_effect_from // n)  # whole revolutions of it: from the first, to before the last part
        until = None if loop.in_effect_until is None else loop.in_effect_until // n
        window = self.acc.stats(whole if since is None else max(since, whole), until)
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
        self.emit("stats", stats)
        self.emit("link", {"revolution": rev, **self._link_stats()})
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
                self.fault(f"commissioning stopped: {why}")
        self.supervisor.divergence(pes, comp)
        self.supervisor.punctuality()
        self._autosave(comp)

    def _autosave(self, comp: Compensator | None) -> None:
        """Hand a changed learned state to the background writer, at most every ``autosave_revolutions``."""
        self._revolutions += 1
        saver = self._autosaver
        if saver is None:
            return
        if saver.error is not None:
            self.emit("alarm", {"alarm": f"state not saved: {saver.error}", "state": self.state,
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

    # ---- the supervisor's view (guards, data quality, link: hil/runtime/supervisor.py) -----------
    @property
    def guard(self) -> Guard:
        return self.supervisor.guard

    @guard.setter
    def guard(self, guard: Guard) -> None:
        self.supervisor.guard = guard

    @property
    def faults(self) -> deque[dict]:
        """Link faults, oldest first: alarm, revolution, perf_counter times detected and recovered."""
        return self.supervisor.faults

    @property
    def quality_frozen(self) -> bool:
        return self.supervisor.quality_frozen

    @property
    def frozen_revolutions(self) -> float:
        """Revolutions of PES during which adaptation was frozen by bad data."""
        return self.supervisor.frozen_samples / self.info.sectors

    def _on_pes(self, k: int, pes: np.ndarray) -> bool:
        if self.loop.method_error is not None:  # the method raised: its last revolution is replayed, ramped out
            why, self.loop.method_error = self.loop.method_error, None
            self.set_state("fault", alarm=f"method failed: {why}")
            self.ramp_to(Transition(None, "fault", self.status.method))
        self.supervisor.quality(k, pes.size)
        self.supervisor.heartbeat()
        if self.recorder is not None:
            self.recorder.pes(k, pes)
        for rev, row in self.acc.feed(k, pes):
            self._revolution(rev, row)
        self._commission()
        if self.commands is not None:
            for pending in self.commands.pending():
                cmd = pending.command
                if cmd.verb in SUPERSEDING:
                    self._supersede(f"superseded by a later {cmd.verb}")
                if cmd.verb in ("start", "load") and isinstance(cmd.params, dict | None) and not self._closing:
                    try:
                        built = self.handler.design_request(cmd.verb, dict(cmd.params or {}))
                    except REFUSALS as exc:  # refused at once, from what was raised (not designed again)
                        pending.reply(self.handler.refusal(exc))
                    else:
                        self._designing.append((pending, built))
                    continue
                pending.reply(self.request(cmd.verb, cmd.params))
            for waiting in [w for w in self._designing if w[1].future.done()]:  # answered once designed
                self._designing.remove(waiting)
                pending, built = waiting
                pending.reply(self.request(pending.command.verb, pending.command.params, built=built))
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
            if self.supervisor.link_state == "down":
                if self._closing or (until is not None and until(self)):
                    return
                self.supervisor.reconnect()
                continue
            left = None if t_end is None else max(t_end - time.perf_counter(), 0.0)
            try:
                self.loop.run(self._on_block, seconds=left if left is not None else 1.0)
                if self._reengage is not None:
                    comp, self._reengage = self._reengage, None
                    self.engage(comp, ramp_in=not isinstance(comp, ZeroInjection))
            except LinkFault as exc:
                self.supervisor.down(str(exc))
                continue
            if self._stop_now:
                return

    def _on_block(self, k: int, pes: np.ndarray) -> bool:
        done = self._on_pes(k, pes)
        if self._until is not None and self._until(self):
            self._stop_now = True
        return done or self._stop_now

    def _supersede(self, why: str) -> None:
        """Refuse every ``start`` or ``load`` still being designed (their designs finish unused)."""
        for pending, built in self._designing:
            refused = CommandError("state", "the operator's latest command",
                                   f"{pending.command.verb} of {built.method} not applied: {why}")
            pending.reply(self.handler.refusal(refused))
        self._designing.clear()

    def close(self) -> None:
        """Ramp out, save, disengage, flush telemetry and recording (once; a second call does nothing)."""
        if self._closing:
            return
        if self._autosaver is not None:
            self._autosaver.close()
        self._supersede("the service is closing")
        for worker in self._workers.values():
            worker.shutdown(wait=False, cancel_futures=True)
        self._try_save()
        self._closing = True
        try:
            if self.loop.ramp.gain > 0 and self.loop.compensator is not None and self.supervisor.link_state != "down":
                self.ramp_to(Transition(None, "stopped", None))
                self.run(seconds=2.0, until=lambda s: s.transition is None)
            self.loop.disengage()
        except Exception:  # noqa: BLE001 - the link may already be gone
            pass
        if self.supervisor.own_link:
            self.loop.link.close()
        if self.commands is not None:
            self.commands.close()
        if self.publisher is not None:
            self.publisher.close()
        if self.recorder is not None:
            self.recorder.close()


def _build_restored(method: str, info, lookahead: int, params: dict, model, state: dict | None) -> Compensator:
    """:func:`registry.build`, then ``state`` restored (the design thread's job)."""
    comp = registry.build(method, info, lookahead, params, model)
    if state is not None:
        try:
            comp.restore(state)
        except ParameterError:
            raise
        except Exception as exc:  # noqa: BLE001 - a saved state the method's checks did not foresee
            raise ParameterError("state", type(exc).__name__, f"a state {method} saved ({exc})") from exc
    return comp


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

"""The operator's verbs on a :class:`~.service.Service`: ``start``, ``commission``, ``stop``, ``hold``, ...

:class:`CommandHandler` checks each command, changes the service through its state machine (ramps,
transitions, saves) and answers with a reply (:func:`~hil.commands.protocol.make_reply`); a refused
command changes nothing. It runs on the loop's thread, between PES batches.
"""

from __future__ import annotations

import contextlib
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hil.algorithms import registry
from hil.algorithms.commissioning import Budget, Commissioning
from hil.commands.protocol import VERBS, CommandError, make_reply
from hil.core import ParameterError

from .persistence import StateError
from .states import RUNNING, Guard, Transition

if TYPE_CHECKING:
    from .service import Service

#: parameters of the ``commission`` verb: the :class:`Budget` fields and the excitation's largest amplitude
COMMISSION_PARAMS = ("pes_3sigma_ratio", "pes_abs_max_track", "seconds", "baseline_revolutions", "amplitude")
#: a design not done by then is waited for while the link is served (a refusal of bad parameters is faster)
QUICK_DESIGN_S = 0.2
#: what a verb raises to refuse: the reply names the field (:meth:`CommandHandler.refusal`), nothing changed
REFUSALS = (ParameterError, CommandError, StateError, OSError)
#: verbs after which a ``start`` or ``load`` still being designed no longer applies (the operator's later word)
SUPERSEDING = ("start", "load", "stop", "reset", "commission")


@dataclass(frozen=True)
class Designed:
    """A ``start`` or ``load`` whose compensator is being designed off the loop (``future``: the compensator,
    the saved state restored on it when ``restored``)."""

    method: str
    params: dict
    restored: bool
    future: Future


class CommandHandler:
    """The verbs of :data:`~hil.commands.protocol.VERBS`, one method each, on ``service``."""

    def __init__(self, service: Service):
        self.service = service

    def handle(self, verb: str, params: dict[str, Any] | None = None, built: Designed | None = None) -> dict[str, Any]:
        """Apply one command; always a reply (``ok``, ``state``, ``error``); a refused one changes nothing.

        ``built``: for ``start`` and ``load``, the design :meth:`design_request` began."""
        svc = self.service
        handler = getattr(self, verb, None) if verb in VERBS else None
        if handler is None:
            return make_reply(svc.state, CommandError("verb", " | ".join(VERBS), f"unknown verb {verb!r}"))
        if params is not None and not isinstance(params, dict):
            return make_reply(svc.state, CommandError("params", "one JSON object", f"{type(params).__name__}"))
        try:
            data = handler(dict(params or {}), built) if built is not None else handler(dict(params or {}))
        except REFUSALS as exc:
            return self.refusal(exc)
        if verb in ("start", "stop", "reset", "load"):
            svc.supervisor.resume = None  # the operator's choice, not what ran before a link fault, follows recovery
        return make_reply(svc.state, **(data or {}))

    def refusal(self, exc: Exception) -> dict[str, Any]:
        """The reply to a command refused with ``exc`` (one of :data:`REFUSALS`)."""
        state = self.service.state
        if isinstance(exc, StateError):
            return make_reply(state, CommandError("state", "state learned on this drive", str(exc)))
        if isinstance(exc, OSError):
            return make_reply(state, CommandError("state_dir", "a writable state directory", str(exc)))
        return make_reply(state, exc)

    @staticmethod
    def start_params(params: dict) -> tuple[str, bool, dict]:
        """``start``'s method, its restore flag and the method's own parameters, checked (``params`` untouched)."""
        rest = dict(params)
        method, restore = rest.pop("method", None), rest.pop("restore", True)
        if not isinstance(restore, bool):
            raise ParameterError("restore", restore, "true | false")
        if not isinstance(method, str) or method not in registry.methods():
            raise ParameterError("method", method, " | ".join(registry.methods()))
        return method, restore, rest

    def _not_commissioning(self, verb: str) -> None:
        if self.service.commissioning is not None:
            raise CommandError("state", "not commissioning (stop it first)", f"cannot {verb} while commissioning")

    def design_request(self, verb: str, params: dict) -> Designed:
        """The design a ``start`` or ``load`` needs, begun off the loop (:meth:`Service._design`: built, and given
        the saved state it restores there too); :class:`ParameterError`, :class:`CommandError`,
        :class:`StateError` or :class:`OSError` where the verb is refused (nothing begun)."""
        svc = self.service
        self._not_commissioning(verb)
        if verb == "start":
            method, restore, params = self.start_params(params)
            state = None
            if restore and svc.store is not None:
                with contextlib.suppress(StateError):
                    _, state = svc.store.load(svc.drive_key, svc.info, method)
        else:
            method, state = self._stored()
            params = svc.status.params if method == svc.status.method else {}
        return Designed(method, params, state is not None, svc._design(method, params, state))

    def _designed(self, built: Designed) -> Any:
        """The compensator of ``built`` (the link served meanwhile when called outside the loop), or ParameterError."""
        svc, design = self.service, built.future
        with contextlib.suppress(TimeoutError):
            design.exception(timeout=QUICK_DESIGN_S)  # bad parameters are refused at once, nothing served
        if not design.done() and not svc._serving:  # a caller outside run(): the link is served meanwhile
            svc.run(until=lambda s: design.done())
        try:
            return design.result()  # nothing changed yet
        except CancelledError as exc:
            raise CommandError("state", "a running service", f"{built.method}'s design was cancelled (closing)") \
                from exc
        except ParameterError:
            raise
        except Exception as exc:  # noqa: BLE001 - a value the method's checks did not foresee
            raise ParameterError("params", built.params, f"valid parameters of {built.method} "
                                 f"({type(exc).__name__}: {exc})") from exc

    def start(self, params: dict, built: Designed | None = None) -> dict:
        built = built or self.design_request("start", params)
        self._take("start", built)
        return {"method": built.method, "restored": built.restored}

    def _take(self, verb: str, built: Designed) -> None:
        """Ramp the current injection out and the compensator of ``built`` in."""
        svc = self.service
        self._not_commissioning(verb)  # again: a commissioning may have begun while it was designed
        comp = self._designed(built)
        svc.start(comp, built.method)
        svc.status.params = built.params

    def commission(self, params: dict) -> dict:
        svc = self.service
        if svc.state not in ("idle", "stopped", "fault") or svc.transition is not None:
            raise CommandError("state", "idle | stopped | fault", f"cannot commission while {svc.state}")
        unknown = sorted(set(params) - set(COMMISSION_PARAMS))
        if unknown:
            raise ParameterError(unknown[0], params[unknown[0]], "one of " + ", ".join(COMMISSION_PARAMS))
        amplitude = params.pop("amplitude", 0.5)
        plan = Commissioning(svc.info, svc.loop.lookahead, Budget(**params), amplitude)
        svc.commissioning = plan
        svc.guard = Guard(baseline=svc.guard.baseline)
        svc.ramp_to(Transition(plan.step, "commissioning", "commission"))
        return {"stage": plan.stage, "budget": dict(vars(plan.budget)), "amplitude": amplitude}

    def stop(self, params: dict) -> dict:
        svc = self.service
        if svc.commissioning is not None:
            svc.commissioning.abort("stopped by the operator")
            svc.commissioning = None
        svc._try_save()
        svc.ramp_to(Transition(None, "stopped", None))
        return {}

    def hold(self, params: dict) -> dict:
        svc = self.service
        comp = svc.loop.compensator
        if svc.state not in RUNNING:
            raise CommandError("state", "identifying | learning | adapting", f"cannot hold while {svc.state}")
        comp.freeze(True)
        svc._try_save()
        svc.set_state("holding")
        return {}

    def resume(self, params: dict) -> dict:
        svc = self.service
        if svc.state != "holding":
            raise CommandError("state", "holding", f"cannot resume while {svc.state}")
        comp = svc.loop.compensator
        comp.freeze(False)
        svc.set_state(svc._running_state(comp))
        return {}

    def reset(self, params: dict) -> dict:
        svc = self.service
        svc.ramp_to(Transition(None, "idle", None))
        svc.status.alarm = None
        return {}

    def status(self, params: dict) -> dict:
        svc = self.service
        comp = svc.loop.compensator
        return {"method": svc.status.method, "revolution": svc.status.revolution, "alarm": svc.status.alarm,
                "internals": comp.internals() if comp is not None else {}, "link": svc._link_stats(),
                "commissioning": svc.commissioning.progress() if svc.commissioning is not None else None,
                "model": svc.model.summary() if svc.model is not None else None}

    def save(self, params: dict) -> dict:
        svc = self.service
        if svc.store is None:
            raise CommandError("save", "a service started with --state-dir", "no state directory configured")
        return {"saved": svc._save()}

    def _stored(self) -> tuple[str, dict]:
        """The method and state saved for this drive (the running method's, if one runs), or the reason not."""
        svc = self.service
        if svc.store is None:
            raise CommandError("load", "a service started with --state-dir", "no state directory configured")
        return svc.store.load(svc.drive_key, svc.info, svc.status.method)

    def load(self, params: dict, built: Designed | None = None) -> dict:
        """The saved state on a compensator designed as ``start`` designs it, ramped in."""
        built = built or self.design_request("load", params)
        self._take("load", built)
        return {"method": built.method}

"""MFX-LMS and ARC through the service on a drive process, as an operator drives them: start, hold,
resume, stop (the model is the emulator's truth here, to keep the run short: commissioning has its own tests)."""

import time

import numpy as np
import pytest

from hil.algorithms import registry
from hil.bench.harness import drive_process
from hil.bench.truth import truth_model
from hil.commands.protocol import Command
from hil.runtime.persistence import StateStore
from hil.runtime.service import running_service

pytestmark = pytest.mark.slow  # a drive process each


@pytest.mark.parametrize("method, preset", [("mfxlms", "untuned-a"), ("arc", "perez2008")])
def test_start_hold_resume_stop_load_through_the_service(method, preset, tmp_path, monkeypatch):
    with drive_process(preset, seed=1) as (_, url), \
            running_service(url, model=truth_model(preset), store=StateStore(tmp_path)) as svc:
        n = svc.info.sectors
        sent = []
        svc.loop.on_injection = lambda k, ch, v: sent.append(v.copy())
        svc.run(seconds=60, until=lambda s: len(s.history) >= 20)
        baseline = svc.history[-1]["window_pes_3sigma_pct"]
        reply = svc.request("start", {"method": method})
        assert reply["ok"], reply
        started = svc.status.revolution
        # held early, while it still learns (MFX-LMS's step-size law stops adaptation by itself once converged)
        svc.run(seconds=120, until=lambda s: s.state == "adapting" and s.loop.ramp.settled
                and s.status.revolution >= started + 20)
        assert svc.state == "adapting" and svc.status.method == method
        comp = svc.loop.compensator
        # hold: adaptation frozen, the learned state unchanged while the drive keeps running
        assert svc.request("hold")["state"] == "holding" and comp.frozen
        held, rev = comp.snapshot(), svc.status.revolution
        svc.run(seconds=60, until=lambda s: s.status.revolution >= rev + 30)
        now = comp.snapshot()
        assert now == held, {k: (held[k], now[k]) for k in held if held[k] != now[k]}
        assert svc.request("resume")["state"] == "adapting" and not comp.frozen
        rev = svc.status.revolution
        svc.run(seconds=120, until=lambda s: s.status.revolution >= rev + 30)
        assert comp.snapshot() != held  # adapting again
        svc.run(seconds=120, until=lambda s: s.status.revolution >= rev + 150)
        # below the baseline by now (each method's own figures are its benches')
        assert svc.history[-1]["window_pes_3sigma_pct"] < baseline, (svc.history[-1], baseline)
        reply = svc.request("stop")
        assert reply["ok"], reply
        svc.run(seconds=60, until=lambda s: s.state == "stopped" and s.loop.ramp.gain == 0.0)
        rev = svc.status.revolution
        svc.run(seconds=60, until=lambda s: s.status.revolution >= rev + 2)
        assert svc.state == "stopped"
        stopped_at = len(sent)
        saved = comp.snapshot()  # stop saved it
        # load: the saved state on a compensator designed again, off the loop as for start: a design slower than
        # the drive's watchdog (1 s; ARC's took 2 s once) must not stall the link
        build = registry.build
        monkeypatch.setattr(registry, "build", lambda *a, **k: (time.sleep(1.5), build(*a, **k))[1])
        reply = svc.request("load")
        assert reply["ok"] and reply["method"] == method, reply
        svc.run(seconds=60, until=lambda s: s.state == "adapting" and s.loop.ramp.settled)
        loaded = svc.loop.compensator
        assert loaded is not comp and type(loaded) is type(comp)
        if method == "arc":  # the applied Q is the saved one (it adapts on from there)
            assert np.allclose(loaded.snapshot()["theta"], saved["theta"], atol=0.05 * np.linalg.norm(saved["theta"]))
        faults = list(svc.faults)
    assert not faults, faults  # no link fault on the way (a slow design at start once read as a dead drive)
    x = np.concatenate(sent[:stopped_at])
    assert np.any(x != 0) and np.all(x[-n:] == 0)  # it injected, and was ramped out to zero by the stop


class _Pending:
    """A command as the service's command server hands it over (hil.commands.server.PendingCommand)."""

    def __init__(self, verb: str, params: dict | None = None):
        self.command, self.replies = Command(verb, params or {}), []

    def reply(self, reply: dict) -> None:
        self.replies.append(reply)


class _Commands:
    """Stands in for the command server: hands each queued command over once."""

    def __init__(self):
        self.queue: list[_Pending] = []

    def pending(self) -> list[_Pending]:
        out, self.queue = self.queue, []
        return out

    def close(self) -> None:
        pass


def test_a_start_being_designed_is_superseded_by_a_later_stop_and_refusals_are_answered_at_once(tmp_path,
                                                                                                  monkeypatch):
    """Commands apply in the operator's order: a stop that arrives while a start is still being designed refuses
    that start (before, the start was applied after the stop). A load with nothing saved is refused at once."""
    build = registry.build
    monkeypatch.setattr(registry, "build", lambda *a, **k: (time.sleep(1.5), build(*a, **k))[1])
    commands = _Commands()
    with drive_process("graham2006", seed=1) as (_, url), \
            running_service(url, commands=commands, store=StateStore(tmp_path)) as svc:
        svc.run(seconds=60, until=lambda s: len(s.history) >= 3)
        start, stop, load = _Pending("start", {"method": "ilc"}), _Pending("stop"), _Pending("load")
        commands.queue.append(start)
        rev = svc.status.revolution
        svc.run(seconds=60, until=lambda s: s.status.revolution >= rev + 1)
        assert svc._designing and not start.replies  # being designed, the link served meanwhile
        commands.queue += [stop, load]
        svc.run(seconds=60, until=lambda s: s.status.revolution >= rev + 3)
        assert load.replies[0]["ok"] is False and load.replies[0]["error"]["field"] == "state", load.replies
        assert start.replies[0]["ok"] is False and "superseded by a later stop" in start.replies[0]["error"]["message"]
        assert stop.replies[0]["ok"] is True and len(start.replies) == len(stop.replies) == 1
        rev = svc.status.revolution
        svc.run(seconds=60, until=lambda s: s.status.revolution >= rev + 20)  # the abandoned design has finished
        assert svc.status.method is None and svc.state == "stopped" and not svc.faults

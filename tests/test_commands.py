"""Command protocol, queryable server, client, ``hil ctl`` and the secure router's access control.

Everything runs on loopback: routers on free ports, client sessions, bounded timeouts.
"""

from __future__ import annotations

import json
import queue
import threading
import time

import pytest
import zenoh

from hil.commands.client import ctl_main, parse_assignments, send_command
from hil.commands.protocol import Command, CommandError, make_reply, parse_command
from hil.commands.server import CommandServer
from hil.core import ParameterError
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.router import secure_router

from .waits import answering, until

METHODS = ("ilc", "mfxlms", "arc")


# -- protocol --------------------------------------------------------------------------
@pytest.mark.parametrize("verb, payload, field", [
    ("jump", b"", "verb"),
    ("start", b"{not json", "payload"),
    ("start", b"\xff\xfe", "payload"),
    ("start", b"[1, 2]", "payload"),
    ("start", b'"ilc"', "payload"),
    ("start", b"{}", "method"),
    ("start", b'{"method": "pid"}', "method"),
    ("start", b'{"method": 3}', "method"),
    ("start", b'{"method": "ilc", "gamma": {"a": 1}}', "gamma"),
    ("start", b'{"method": "ilc", "gamma": NaN}', "gamma"),
    ("start", b'{"method": "ilc", "gamma": null}', "gamma"),
    ("start", b'{"method": "ilc", "harmonics": [1, [2]]}', "harmonics"),
    ("stop", b'{"now": true}', "now"),
    ("save", b'{"name": "../etc"}', "name"),
    ("load", b'{"path": "/tmp/x"}', "path"),
])
def test_parse_errors_name_the_field(verb, payload, field):
    with pytest.raises(CommandError) as info:
        parse_command(verb, payload, methods=METHODS)
    assert info.value.field == field
    reply = make_reply("idle", info.value)
    assert reply["ok"] is False and reply["state"] == "idle" and reply["error"]["field"] == field


def test_parse_valid_commands():
    assert parse_command("start", b'{"method": "ilc", "gamma": 0.8, "harmonics": [1, 2, 3]}', METHODS) == \
        Command("start", {"method": "ilc", "gamma": 0.8, "harmonics": [1, 2, 3]})
    assert parse_command("stop", b"", METHODS) == Command("stop", {})
    assert parse_command("hold", None, METHODS) == Command("hold", {})
    assert parse_command("save", '{"name": "run_2"}', METHODS) == Command("save", {"name": "run_2"})
    # methods=None is the client-side check: any method name
    assert parse_command("start", b'{"method": "future"}', methods=None).params["method"] == "future"
    with pytest.raises(CommandError) as info:
        parse_command("start", b'{"method": "pid"}', METHODS)
    assert info.value.allowed == "ilc | mfxlms | arc"


def test_make_reply_forms():
    assert make_reply("running", revolution=3) == {"ok": True, "state": "running", "revolution": 3}
    refused = make_reply("idle", ParameterError("gamma", 3.0, "0 < gamma <= 2"))
    assert refused["ok"] is False
    assert refused["error"]["field"] == "gamma" and refused["error"]["allowed"] == "0 < gamma <= 2"


def test_parse_assignments():
    assert parse_assignments(["gamma=0.8", "method=ilc", "on=true", "h=[1,2]"]) == \
        {"gamma": 0.8, "method": "ilc", "on": True, "h": [1, 2]}
    with pytest.raises(CommandError, match="key=value"):
        parse_assignments(["gamma"])


# -- over zenoh -------------------------------------------------------------------------


class ServiceLoop:
    """Stand-in for the service: answers the pending commands of its servers every 20 ms."""

    def __init__(self, servers, delay: float = 0.0):
        self.servers, self.delay = servers, delay
        self.seen: list[tuple[str, Command]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.02):
            for server in self.servers:
                for pending in server.pending():
                    self.seen.append((server.drive, pending.command))
                    time.sleep(self.delay)
                    server.state = "running" if pending.command.verb == "start" else "idle"
                    pending.reply(make_reply(server.state, method=pending.command.params.get("method")))

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def two_drives(sessions):
    """(operator session, servers of drives d1 and d2 of station lab)."""
    service, operator = sessions
    servers = [CommandServer(service, "lab", drive, METHODS) for drive in ("d1", "d2")]
    assert all(answering(operator, f"hil/lab/{drive}/cmd/start") for drive in ("d1", "d2"))
    yield operator, servers
    for server in servers:
        server.close()


def test_wildcard_query_reaches_two_servers(two_drives):
    operator, servers = two_drives
    with ServiceLoop(servers, delay=0.1) as loop:
        t0 = time.monotonic()
        replies = send_command(operator, "hil/lab/*/cmd/start", {"method": "ilc", "gamma": 0.8}, timeout=30.0)
        elapsed = time.monotonic() - t0
    assert [(r["drive"], r["key"], r["ok"], r["state"]) for r in replies] == [
        ("d1", "hil/lab/d1/cmd/start", True, "running"),
        ("d2", "hil/lab/d2/cmd/start", True, "running"),
    ]
    assert sorted(drive for drive, _ in loop.seen) == ["d1", "d2"]
    assert loop.seen[0][1] == Command("start", {"method": "ilc", "gamma": 0.8})
    # answered later from the loop's thread; the get ends when both queries are finalised, not at its 30 s
    # timeout (answers take ~0.2 s; 20 s of the 30 are allowance for host stalls)
    assert elapsed < 10.0


def test_refused_commands_are_answered_at_once_and_change_nothing(sessions):
    service, operator = sessions
    with CommandServer(service, "lab", "d1", METHODS, state="idle") as server:
        assert answering(operator, "hil/lab/d1/cmd/start")
        refused = send_command(operator, "hil/lab/d1/cmd/start", {"method": "pid"}, timeout=3.0)
        assert [(r["ok"], r["state"], r["error"]["field"]) for r in refused] == [(False, "idle", "method")]
        bad_type = send_command(operator, "hil/lab/d1/cmd/start", {"method": "ilc", "gamma": {}}, timeout=3.0)
        assert bad_type[0]["error"]["field"] == "gamma"
        for selector, field in (("hil/lab/d1/cmd/*", "verb"), ("hil/lab/d1/cmd/jump", "verb"),
                                ("hil/**", "key")):
            replies = send_command(operator, selector, {}, timeout=3.0)
            assert [(r["ok"], r["drive"], r["error"]["field"]) for r in replies] == [(False, "d1", field)]
        assert server.pending() == []  # the service never sees a refused command


def test_pending_beyond_limit_is_refused_busy(sessions):
    service, operator = sessions
    with CommandServer(service, "lab", "d1", METHODS, max_pending=1) as server:
        assert answering(operator, "hil/lab/d1/cmd/stop")
        first: queue.SimpleQueue = queue.SimpleQueue()
        operator.get("hil/lab/d1/cmd/stop", first.put, timeout=30.0)
        assert until(lambda: server._queue.qsize() >= 1)
        busy = send_command(operator, "hil/lab/d1/cmd/hold", {}, timeout=3.0)
        assert busy[0]["ok"] is False and busy[0]["error"]["message"] == "service busy"
        (pending,) = server.pending()
        pending.reply(make_reply("idle"))
        reply = first.get(timeout=30.0)
        assert json.loads(reply.ok.payload.to_bytes())["verb"] == "stop"
        with pytest.raises(RuntimeError):
            pending.reply(make_reply("idle"))


def test_ctl_main_prints_replies_and_exit_code(two_drives, router, capsys):
    with ServiceLoop(two_drives[1]):
        code = ctl_main(["start", "--drive", "d*", "-e", router, "method=ilc", "gamma=0.5"])
        out = json.loads(capsys.readouterr().out)
        assert code == 0
        assert [(r["drive"], r["ok"], r["method"]) for r in out] == [("d1", True, "ilc"), ("d2", True, "ilc")]
        code = ctl_main(["start", "--drive", "lab/d1", "-e", router, "--params", '{"method": "pid"}'])
        out = json.loads(capsys.readouterr().out)
        assert code == 1 and [(r["drive"], r["error"]["field"]) for r in out] == [("d1", "method")]
        assert ctl_main(["stop", "--station", "nowhere", "-e", router, "--timeout", "0.5"]) == 1
        assert json.loads(capsys.readouterr().out) == []
        assert ctl_main(["stop", "-e", router, "now=1"]) == 2  # refused locally, nothing sent
        assert "now" in capsys.readouterr().err


# -- access control ------------------------------------------------------------------------
def test_secure_router_lets_monitors_read_but_only_operators_command(tmp_path):
    with secure_router(tmp_path) as client:
        for user, password in ((None, None), ("monitor", "wrong")):
            with pytest.raises(zenoh.ZError):
                client(user, password)  # unauthenticated sessions cannot even connect
        with client("service", "svc-secret") as service, client("monitor", "mon-secret") as monitor, \
                client("operator", "op-secret") as operator:
            probed = {"monitor": threading.Event(), "operator": threading.Event()}

            def sink(name: str, into: queue.SimpleQueue):
                # probes (hil/probe/...) say that the subscription works end to end; they are not kept
                return lambda s: probed[name].set() if str(s.key_expr).startswith("hil/probe/") else into.put(s)

            telemetry: queue.SimpleQueue = queue.SimpleQueue()
            monitor.declare_subscriber("hil/**", sink("monitor", telemetry))
            alarms: queue.SimpleQueue = queue.SimpleQueue()
            operator.declare_subscriber("hil/*/*/alarm", sink("operator", alarms))

            def both_probed():
                service.put("hil/probe/p0/alarm", b"{}")
                return all(e.is_set() for e in probed.values())

            assert until(both_probed, interval=0.05)  # both subscriptions reach the service through the router
            with TelemetryPublisher(service, "lab", "d1") as pub, \
                    CommandServer(service, "lab", "d1", METHODS) as server, ServiceLoop([server]) as loop:
                assert answering(operator, "hil/lab/d1/cmd/start")
                pub.stats({"pes_3sigma_pct": 2.0})
                sample = telemetry.get(timeout=30.0)
                assert str(sample.key_expr) == "hil/lab/d1/stats"  # telemetry flows to the monitor
                assert send_command(monitor, "hil/lab/d1/cmd/start", {"method": "ilc"}, timeout=1.0) == []
                assert send_command(monitor, "hil/*/*/cmd/stop", {}, timeout=1.0) == []
                assert loop.seen == []  # the service never saw the monitor's commands
                replies = send_command(operator, "hil/lab/d1/cmd/start", {"method": "ilc"}, timeout=30.0)
                assert [(r["ok"], r["state"]) for r in replies] == [(True, "running")]
                assert [c.verb for _, c in loop.seen] == ["start"]
                # a monitor cannot inject telemetry either: only the service's alarm arrives
                monitor.put("hil/lab/d1/alarm", b'{"level": "error", "message": "spoofed"}')
                pub.alarm({"level": "warning", "message": "real"})
                assert json.loads(alarms.get(timeout=30.0).payload.to_bytes())["message"] == "real"
                # an absence can only be waited for: 0.5 s for a spoofed alarm the router let through
                # (a wait on a condition that must stay false; a stall can delay it, never fake it)
                assert not until(lambda: not alarms.empty(), timeout=0.5)

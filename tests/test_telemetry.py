"""Zenoh configuration, key space and the non-blocking telemetry publisher.

Everything runs on loopback: one router per module on a free port, client sessions.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from hil.bench.harness import readline
from hil.core import SCHEMA_VERSION, ParameterError
from hil.telemetry import keys
from hil.telemetry.publisher import TelemetryPublisher, to_json
from hil.telemetry.zenoh_config import (
    DEFAULT_ROUTER,
    add_zenoh_args,
    config_from_args,
    free_endpoint,
    session_config,
)

from .waits import subscribed


def _json(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def _wait(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()




# -- configuration ---------------------------------------------------------------
def test_defaults_are_loopback_without_multicast():
    client = session_config("client")
    assert _json(client, "connect/endpoints") == [DEFAULT_ROUTER]
    assert _json(client, "scouting/multicast/enabled") is False
    assert _json(client, "scouting/gossip/enabled") is False
    # zenoh's own default listens on every interface (tcp/[::]:7447); ours only on loopback
    assert _json(session_config("router"), "listen/endpoints") == [DEFAULT_ROUTER]
    assert _json(session_config("peer"), "listen/endpoints") == []
    with pytest.raises(ParameterError, match="mode"):
        session_config("broker")


def test_file_is_overridden_by_arguments_and_multicast_forced_off(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:1"]},'
                    ' scouting: {multicast: {enabled: true}, gossip: {enabled: true}}}')
    from_file = session_config(config_file=path)
    assert _json(from_file, "mode") == "peer"
    assert _json(from_file, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    assert _json(from_file, "scouting/multicast/enabled") is False
    assert _json(from_file, "scouting/gossip/enabled") is True  # the file asked for gossip
    explicit = session_config("client", connect=["tcp/127.0.0.1:2"], config_file=path)
    assert _json(explicit, "mode") == "client"
    assert _json(explicit, "connect/endpoints") == ["tcp/127.0.0.1:2"]


def test_zenoh_args():
    parser = add_zenoh_args(argparse.ArgumentParser(), mode="client")
    args = parser.parse_args(["-e", "tcp/127.0.0.1:9000", "-e", "tcp/127.0.0.1:9001"])
    config = config_from_args(args)
    assert _json(config, "mode") == "client"
    assert _json(config, "connect/endpoints") == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    config = config_from_args(parser.parse_args(["-m", "router", "-l", "tcp/127.0.0.1:9002"]))
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:9002"]


def test_shipped_configs_are_loopback_only():
    from hil.telemetry.router import SECURE_CONFIG

    for path in (SECURE_CONFIG, SECURE_CONFIG.with_name("router.json5")):
        raw = zenoh.Config.from_file(str(path))
        assert _json(raw, "scouting/multicast/enabled") is False
        assert _json(raw, "scouting/gossip/enabled") is False
        assert all(e.startswith("tcp/127.0.0.1:") for e in _json(raw, "listen/endpoints"))
    assert _json(zenoh.Config.from_file(str(SECURE_CONFIG)), "access_control/default_permission") == "deny"


# -- keys ------------------------------------------------------------------------
def test_keys():
    assert keys.topic_key("lab", "hdd-1", "stats") == "hil/lab/hdd-1/stats"
    assert keys.alive_key("lab", "hdd-1") == "hil/lab/hdd-1/alive"
    assert keys.command_key("lab", "hdd_1", "start") == "hil/lab/hdd_1/cmd/start"
    assert keys.command_selector("*", "hdd*", "stop") == "hil/*/hdd$*/cmd/stop"
    assert keys.parse_key("hil/lab/d1/pes") == ("lab", "d1", "pes", None)
    assert keys.parse_key("hil/lab/d1/cmd/stop") == ("lab", "d1", "cmd", "stop")
    assert keys.parse_key("hil/lab/d1/other") is None
    assert keys.parse_key("hil/lab/*/state") is None
    for bad in ("Lab", "a/b", "", "d*", "x y"):
        with pytest.raises(ParameterError, match="station"):
            keys.topic_key(bad, "d1", "state")
    with pytest.raises(ParameterError, match="topic"):
        keys.topic_key("lab", "d1", "nope")
    with pytest.raises(ParameterError, match="drive"):
        keys.command_selector("*", "**", "stop")


def test_json_is_strict():
    message = {"rro_3sigma_pct": float("nan"), "x": np.float32(1.5), "v": np.array([1.0, np.inf]),
               "n": np.int64(3)}
    # NaN is not JSON: the estimators of hil.algorithms.stats give NaN before enough revolutions
    assert json.loads(to_json(message)) == {"rro_3sigma_pct": None, "x": 1.5, "v": [1.0, None], "n": 3}


# -- publisher over zenoh ---------------------------------------------------------------
def test_plain_subscriber_receives_stats_state_and_pes(sessions):
    service, observer = sessions
    received: queue.SimpleQueue = queue.SimpleQueue()
    sub = observer.declare_subscriber("hil/**", received.put)  # no project code on this side
    assert subscribed(service, "hil/lab/d1/stats")  # the subscription reached the service's session
    with TelemetryPublisher(service, "lab", "d1") as pub:
        t0 = time.time()
        pub.state({"state": "running", "method": "ilc"})
        pub.stats({"revolution": 7, "pes_3sigma_pct": np.float64(4.5), "rro_3sigma_pct": 3.0,
                   "nrro_3sigma_pct": 2.0, "internals": {"gamma": 0.8}})
        rev = np.linspace(-1, 1, 360)
        pub.pes(rev, revolution=7)
        samples = {}
        deadline = time.monotonic() + 5
        while len(samples) < 3 and time.monotonic() < deadline:
            try:
                sample = received.get(timeout=0.1)
            except queue.Empty:
                continue
            samples[str(sample.key_expr)] = sample
    sub.undeclare()
    assert set(samples) == {"hil/lab/d1/state", "hil/lab/d1/stats", "hil/lab/d1/pes"}
    stats = samples["hil/lab/d1/stats"]
    assert str(stats.encoding) == "application/json"
    message = json.loads(stats.payload.to_bytes())
    assert message["schema"] == SCHEMA_VERSION
    assert (message["station"], message["drive"], message["revolution"]) == ("lab", "d1", 7)
    assert message["pes_3sigma_pct"] == 4.5 and message["internals"] == {"gamma": 0.8}
    assert abs(message["time"] - t0) < 5
    assert json.loads(samples["hil/lab/d1/state"].payload.to_bytes())["state"] == "running"
    pes = samples["hil/lab/d1/pes"]
    assert str(pes.encoding) == "application/octet-stream;<f4;unit=track"
    values = np.frombuffer(pes.payload.to_bytes(), dtype="<f4")
    np.testing.assert_allclose(values, rev, atol=1e-7)  # float32 rounding of values in [-1, 1]
    meta = json.loads(pes.attachment.to_bytes())
    assert (meta["dtype"], meta["unit"], meta["revolution"]) == ("<f4", "track", 7)


def test_liveliness_and_last_state_for_late_joiners(sessions):
    service, observer = sessions
    pub = TelemetryPublisher(service, "lab", "d2")
    pub.state({"state": "idle"})
    assert _wait(lambda: pub.sent >= 1)
    tokens = [str(r.ok.key_expr) for r in observer.liveliness().get("hil/*/*/alive", timeout=2.0) if r.ok]
    assert "hil/lab/d2/alive" in tokens
    replies = observer.get("hil/*/d2/state", timeout=2.0)
    states = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok]
    assert [s["state"] for s in states] == ["idle"]
    assert pub.close()

    def gone():
        alive = observer.liveliness().get("hil/lab/d2/alive", timeout=1.0)
        return not any(r.ok for r in alive)

    assert _wait(gone)


def test_burst_of_stats_does_not_block_on_zenoh(sessions):
    service, observer = sessions
    count = [0]
    sub = observer.declare_subscriber("hil/lab/d3/stats", lambda _s: count.__setitem__(0, count[0] + 1))
    pub = TelemetryPublisher(service, "lab", "d3", queue_size=256)
    t0 = time.perf_counter()
    for i in range(10_000):
        pub.stats({"revolution": i, "pes_3sigma_pct": 1.0})
    elapsed = time.perf_counter() - t0
    assert pub.close(timeout=10.0)
    sub.undeclare()
    # generous bound: ~4 us a call measured on this machine; a blocking put would wait for the network
    assert elapsed < 5.0
    assert pub.sent + pub.dropped + pub.errors == 10_000
    assert count[0] <= pub.sent


# -- publisher with a stalled consumer (a session whose puts block) ------------------------
class _Entity:
    def __init__(self, sink=None, key=None, gate=None):
        self.sink, self.key, self.gate = sink, key, gate

    def put(self, data, attachment=None):
        self.gate.wait(10)
        self.sink.append((self.key, data))

    def undeclare(self):
        pass


class _StalledSession:
    """Stand-in for a zenoh session whose every put waits for ``gate``."""

    def __init__(self):
        self.gate = threading.Event()
        self.sink: list = []

    def declare_publisher(self, key, **_options):
        return _Entity(self.sink, key, self.gate)

    def declare_queryable(self, key, callback):
        return _Entity()

    def liveliness(self):
        return self

    def declare_token(self, key):
        return _Entity()


def test_stalled_consumer_never_blocks_and_counts_drops():
    session = _StalledSession()
    pub = TelemetryPublisher(session, "lab", "d4", queue_size=256)
    t0 = time.perf_counter()
    for i in range(10_000):
        pub.stats({"revolution": i})
    pub.state({"state": "holding"})
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0  # generous; a blocked put would hang here for 10 s
    # the queue holds 256; at most one more is stuck in the blocked put
    assert 10_000 - 257 <= pub.dropped <= 10_000 - 256
    session.gate.set()
    assert pub.close(timeout=10.0)
    sent = [(key, json.loads(data)) for key, data in session.sink]
    assert [m["state"] for k, m in sent if k.endswith("/state")] == ["holding"]  # never dropped
    revs = [m["revolution"] for k, m in sent if k.endswith("/stats")]
    assert revs[-1] == 9_999 and len(revs) == 10_000 - pub.dropped  # the oldest were dropped


def test_router_main_runs_for_seconds_and_accepts_clients(capsys):
    from hil.telemetry.router import router_main

    endpoint = free_endpoint()
    result = []
    thread = threading.Thread(target=lambda: result.append(router_main(["-l", endpoint, "--seconds", "1"])))
    t0 = time.monotonic()
    thread.start()
    routers = []
    while not routers and time.monotonic() - t0 < 5:
        try:
            with zenoh.open(session_config("client", connect=[endpoint])) as client:
                routers = client.info.routers_zid()
        except zenoh.ZError:  # not listening yet
            time.sleep(0.05)
    thread.join(10)
    assert len(routers) == 1
    assert result == [0] and 0.8 < time.monotonic() - t0 < 10  # stopped by itself after --seconds 1
    assert f"listening on [\"{endpoint}\"]" in capsys.readouterr().out


_SIGNAL_STORM = """
import signal, threading
from hil.telemetry.zenoh_config import stop_on_signals
for _ in range(200):
    stop = threading.Event()
    with stop_on_signals(stop):
        # the signal lands in another thread (as with zenoh's); the main thread takes it at a bytecode
        kill = threading.Timer(0.0005, lambda: signal.pthread_kill(threading.get_ident(), signal.SIGTERM))
        kill.start()
        while not stop.wait(0):  # inside stop.wait the main thread holds stop's lock
            pass
        kill.join()
print("done")
"""


@pytest.mark.slow
def test_stop_on_signals_never_deadlocks_in_stop_wait():
    # A handler calling stop.set() deadlocks when it runs inside stop.wait(): 5 of 300 `hil router` SIGTERMs
    # under load hung so, and this storm hangs the first or second time with such a handler.
    out = subprocess.run([sys.executable, "-c", _SIGNAL_STORM], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "done"


@pytest.mark.slow
def test_router_main_stops_on_sigterm():
    endpoint = free_endpoint()
    code = ("import faulthandler, signal; faulthandler.register(signal.SIGUSR1, all_threads=True); "
            f"import hil.telemetry.router as r; raise SystemExit(r.router_main(['-l', '{endpoint}']))")
    with subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as proc:
        try:
            assert "listening on" in readline(proc, timeout=120)  # the router is up (bounded: never hangs)
            proc.send_signal(signal.SIGTERM)
            try:
                assert proc.wait(timeout=10) == 0
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGUSR1)  # where it hangs, for the failure report
                time.sleep(1.0)
                proc.kill()
                pytest.fail(f"router still running 10 s after SIGTERM; its stacks:\n{proc.stderr.read()}")
        finally:
            if proc.poll() is None:
                proc.kill()

"""Monitor model, text dashboard and ``hil monitor`` over loopback zenoh."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from hil.telemetry.monitor import MonitorModel, monitor_main, render, sparkline
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import free_endpoint, session_config

from .waits import until

NOW = 1_700_000_000.0


def _feed(model: MonitorModel, key: str, message: dict, now: float = NOW) -> None:
    model.feed(key, json.dumps(message).encode(), now=now)


def test_sparkline():
    assert sparkline(range(8), 20) == "▁▂▃▄▅▆▇█"
    assert sparkline([3.0, 3.0, 3.0], 20) == "▁▁▁"
    # the last 3 values, scaled to their own range: levels 0, 2/14*7 = 1, 7
    assert sparkline([5, 0, 2, 14], 3) == "▁▂█"
    assert sparkline([None, float("nan"), 1.0], 5) == "▁"
    assert sparkline([], 5) == ""


def _model() -> MonitorModel:
    model = MonitorModel()
    _feed(model, "hil/lab/d1/state", {"state": "running", "method": "ilc"})
    for rev, sigma in enumerate([8.0, 6.0, 4.0, 2.0]):
        _feed(model, "hil/lab/d1/stats", {"revolution": rev, "pes_3sigma_pct": sigma, "rro_3sigma_pct": 1.5,
                                          "nrro_3sigma_pct": 1.25, "internals": {"gamma": 0.8}})
    _feed(model, "hil/lab/d1/link", {"late": 1, "lost": 0, "clamped": 2, "lookahead": 3})
    _feed(model, "hil/lab/d1/alarm", {"level": "warning", "message": "injection clamped"})
    model.feed("hil/lab/d1/pes", np.array([0.0, 0.5, 1.0], dtype="<f4").tobytes(), now=NOW)
    model.feed("hil/lab/d1/alive", b"", now=NOW)
    _feed(model, "hil/lab/d2/state", {"state": "idle", "method": None}, now=NOW - 60)
    model.feed("hil/lab/d2/alive", b"", deleted=True, now=NOW)
    return model


def test_render_blocks_per_drive():
    text = render(_model(), width=80, now=NOW)
    lines = text.splitlines()
    assert lines[0].startswith("hil monitor · 2 drive(s) · ")
    assert lines[1].startswith("── hil/lab/d1 · running (ilc) · alive ──")
    assert "  3σ %track  PES 2.00  RRO 1.50  NRRO 1.25  rev 3" in lines
    # 3-sigma history 8, 6, 4, 2 on levels 0..7: 7, 7*4/6 = 4.67 -> 5, 7*2/6 = 2.33 -> 2, 0
    assert "  PES 3σ [2.00 … 8.00] █▆▃▁" in lines
    assert "  PES rev [+0.000 … +1.000] ▁▅█" in lines
    assert "  ilc: gamma 0.8" in lines
    assert "  link  late 1  lost 0  clamped 2  lookahead 3" in lines
    assert "  ALARM warning: injection clamped" in lines
    d2 = next(line for line in lines if "hil/lab/d2" in line)
    assert d2.startswith("── hil/lab/d2 · idle · GONE · stale 60s ──")
    assert all(len(line) <= 80 for line in lines)
    assert len(lines[1]) == 80  # the title rule fills the width


def test_render_empty_and_ignored_samples():
    model = MonitorModel()
    assert "(no drive seen yet)" in render(model, width=60, now=NOW)
    model.feed("hil/lab/d1/stats", b"{not json", now=NOW)
    model.feed("hil/lab/d1/cmd/start", b"{}", now=NOW)
    model.feed("other/key", b"{}", now=NOW)
    model.feed("hil/lab/d1/link", b"[1, 2]", now=NOW)
    model.feed("hil/lab/d1/pes", b"\x00\x00\x00", now=NOW)  # not a whole float32
    assert model.ignored == 5
    _feed(model, "hil/lab/d1/state", {"state": "running", "time": NOW})
    _feed(model, "hil/lab/d1/state", {"state": "idle", "time": NOW - 1})  # an older state, late
    assert model.drives[("lab", "d1")].state["state"] == "running"


@pytest.fixture(scope="module")
def router():
    endpoint = free_endpoint()
    with zenoh.open(session_config("router", listen=[endpoint])):
        yield endpoint


def _publish(session: zenoh.Session, stop: threading.Event, sent: threading.Event) -> None:
    with TelemetryPublisher(session, "lab", "m1") as pub:
        pub.state({"state": "running", "method": "arc"})
        rev = 0
        while not stop.wait(0.05):
            pub.stats({"revolution": rev, "pes_3sigma_pct": 5.0 - 0.01 * rev})
            pub.link({"late": 0, "lost": rev, "clamped": 0, "lookahead": 2})
            rev += 1
            if pub.sent >= 3:  # the state and some stats are on the wire
                sent.set()


@pytest.fixture
def live_drive(router):
    """A drive publishing stats every 50 ms; its state was sent before any monitor started."""
    stop, sent = threading.Event(), threading.Event()
    with zenoh.open(session_config("client", connect=[router])) as session:
        thread = threading.Thread(target=_publish, args=(session, stop, sent))
        thread.start()
        assert sent.wait(30)
        yield router
        stop.set()
        thread.join(5)


def test_model_fed_by_zenoh(live_drive):
    model = MonitorModel()
    with zenoh.open(session_config("client", connect=[live_drive])) as session:
        session.declare_subscriber("hil/**", model.on_sample)
        session.liveliness().declare_subscriber("hil/*/*/alive", model.on_sample, history=True)
        session.get("hil/*/*/state", model.on_reply)
        view = model.view("lab", "m1")
        assert until(lambda: model.drain() >= 0 and len(view.sigma_history) >= 3 and view.state, interval=0.05)
    assert view.state["state"] == "running" and view.alive is True  # late joiner still sees the state
    assert view.stats["pes_3sigma_pct"] <= 5.0 and view.link["lookahead"] == 2


def test_monitor_main_once_prints_a_frame(live_drive, capsys):
    assert monitor_main(["--once", "--interval", "0.5", "--width", "90", "-e", live_drive]) == 0
    out = capsys.readouterr().out
    assert "\x1b[2J" not in out  # --once never clears the screen
    assert "── hil/lab/m1 · running (arc) · alive" in out
    assert "  link  late 0  lost" in out


def test_monitor_main_stops_by_itself(live_drive, capsys):
    t0 = time.monotonic()
    assert monitor_main(["--seconds", "1", "--interval", "0.3", "-e", live_drive]) == 0
    assert 0.9 < time.monotonic() - t0 < 5
    assert capsys.readouterr().out.count("hil monitor · ") >= 3  # frames at 0.3, 0.6, 0.9, 1.0 s


def test_monitor_main_without_router_fails_cleanly(capsys):
    assert monitor_main(["--once", "-e", free_endpoint()]) == 1
    assert "zenoh" in capsys.readouterr().err

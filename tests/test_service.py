"""The compensator service across processes: states, ramps, refusals, telemetry, persistence, recording."""

import contextlib
import json
import queue

import numpy as np
import pytest
import zenoh

from hil.bench.harness import drive_process
from hil.commands.client import send_command
from hil.commands.server import CommandServer
from hil.core import Channel
from hil.protocol.link import Link
from hil.runtime.loop import request_info
from hil.runtime.persistence import StateStore
from hil.runtime.recording import Recorder
from hil.runtime.service import running_service
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import free_endpoint, session_config

from .waits import subscribed

pytestmark = pytest.mark.slow  # every test runs a drive process

N = 120  # graham2006 sectors


def _until_rev(svc, rev):
    svc.run(seconds=60, until=lambda s: s.status.revolution >= rev)


def _last_window(svc, since=0, revolutions=4):
    """The last statistics row after revolution ``since`` whose window holds ``revolutions`` or more of one
    table: a row just after the ILC changes its table has a one-revolution window, whose RRO is NaN
    (``stats.pes_stats``)."""
    return next(row for row in reversed(svc.history)
                if row["revolution"] > since and row["window_revolutions"] >= revolutions)


@pytest.fixture()
def drive():
    with drive_process("graham2006", seed=2) as (_, url):
        yield url


@pytest.fixture()
def service(drive):
    """``service(**kw)``: a service on the drive; each one is closed, with its link, at teardown."""
    with contextlib.ExitStack() as stack:
        yield lambda **kw: stack.enter_context(running_service(drive, **kw))


def test_start_hold_resume_stop_states_and_ramps(service):
    svc = service()
    sent = []
    svc.loop.on_injection = lambda k, ch, v: sent.append((k, ch, v.copy()))
    _until_rev(svc, 10)
    assert svc.state == "idle"
    assert svc.request("start", {"method": "ilc", "gamma": 0.8})["ok"]
    _until_rev(svc, 40)
    assert svc.state == "identifying"  # the shaped measurement takes ~186 revolutions
    _until_rev(svc, 230)
    assert svc.state == "learning"
    assert svc.request("hold")["state"] == "holding" and svc.loop.compensator.frozen
    it = svc.loop.compensator.iteration
    _until_rev(svc, 270)
    assert svc.loop.compensator.iteration == it  # frozen: no update while holding
    assert svc.request("resume")["state"] == "learning"
    assert svc.request("stop")["ok"]
    _until_rev(svc, 280)
    assert svc.state == "stopped"
    svc.close()
    # bumpless: the injection envelope grows over one revolution at start and decays over one at stop
    # (the ramp of hil.runtime.safety.Ramp: gain (j+1)/N), never a step to full amplitude
    ref_blocks = [(k, v) for k, ch, v in sent if ch is Channel.REF]
    k0 = ref_blocks[0][0]
    ref = np.concatenate([v for _, v in ref_blocks])
    assert ref_blocks[-1][0] + ref_blocks[-1][1].size - k0 == ref.size  # contiguous from engage
    peak, lsb, lookahead = np.abs(ref).max(), svc.info.ref_lsb_track, svc.loop.lookahead
    assert peak > 0.02  # something was injected
    gain = (np.arange(N) + 1) / N
    assert np.all(ref[:lookahead] == 0)  # the prime, at gain 0
    assert np.all(np.abs(ref[lookahead:lookahead + N]) <= gain * peak + lsb)
    nz = np.flatnonzero(np.abs(ref) > lsb)
    tail = np.abs(ref[nz[-1] - N + 1:nz[-1] + 1][::-1])
    assert np.all(tail <= (gain + 2 / N) * peak + lsb)  # 2/N: where the gain actually reached zero
    assert np.all(np.abs(ref[nz[-1] + 1:]) <= lsb)  # the ramp's last samples round to <= 1 LSB
    assert np.all(ref[nz[-1] + N:] == 0)  # and it stays at zero once stopped


@pytest.mark.parametrize("verb, params, field", [
    ("start", {"method": "nope"}, "method"),
    ("start", {"method": "ilc", "gamma": 3.0}, "gamma"),
    ("start", {"method": "ilc", "bogus": 1}, "bogus"),
    ("resume", {}, "state"),
    ("hold", {}, "state"),
])
def test_refused_commands_name_the_field_and_change_nothing(service, verb, params, field):
    svc = service()
    _until_rev(svc, 3)
    before = (svc.state, svc.loop.compensator, svc.loop.ramp.target)
    reply = svc.request(verb, params)
    assert reply["ok"] is False and reply["error"]["field"] == field
    assert (svc.state, svc.loop.compensator, svc.loop.ramp.target) == before
    svc.close()


def test_restart_restores_the_learned_table(service, tmp_path):
    store = StateStore(tmp_path / "state")
    svc = service(store=store)
    _until_rev(svc, 5)
    svc.request("start", {"method": "ilc"})
    _until_rev(svc, 300)
    learned = _last_window(svc)["rro_3sigma_pct"]
    baseline = svc.history[4]["window_pes_3sigma_pct"]
    svc.request("stop")
    _until_rev(svc, 310)
    svc.close()
    # a new service process side: the saved table comes back and the repeatable PES is low at once
    svc2 = service(store=store)
    svc2.run(seconds=10, until=lambda s: s.status.revolution > 0)
    start = svc2.status.revolution
    assert svc2.request("start", {"method": "ilc"})["restored"] is True
    _until_rev(svc2, start + 20)
    assert svc2.state == "learning"  # no identification again
    after = _last_window(svc2, since=start)  # a window of the revolutions after the ramp-in
    svc2.close()
    assert after["rro_3sigma_pct"] < max(2 * learned, 0.2 * baseline)


def test_zenoh_stats_commands_and_recording(drive, service, tmp_path):
    ep = free_endpoint()
    with zenoh.open(session_config("peer", listen=[ep])) as service_session, \
            zenoh.open(session_config("peer", connect=[ep])) as plain:
        got: queue.Queue = queue.Queue()
        sub = plain.declare_subscriber("hil/lab/d7/stats", lambda s: got.put(s.payload.to_bytes()))
        assert subscribed(service_session, "hil/lab/d7/stats")
        pub = TelemetryPublisher(service_session, "lab", "d7")
        cmds = CommandServer(service_session, "lab", "d7", ("ilc",))
        rec = Recorder(tmp_path / "run", {"test": True}, _service_info(drive))
        svc = service(station="lab", drive="d7", publisher=pub, commands=cmds, recorder=rec)
        replies = []

        def ask():
            replies.extend(send_command(plain, "hil/lab/*/cmd/start", {"method": "ilc"}, timeout=5.0))

        import threading

        t = threading.Thread(target=ask)
        t.start()
        svc.run(seconds=30, until=lambda s: bool(replies) and s.status.revolution > 20)
        t.join(10)
        svc.close()
        sub.undeclare()
    assert replies and replies[0]["ok"] is True and replies[0]["drive"] == "d7"
    msg = json.loads(got.get(timeout=5))
    for key in ("schema", "revolution", "pes_3sigma_pct", "rro_3sigma_pct", "nrro_3sigma_pct", "internals"):
        assert key in msg
    # the recording reads back with numpy and json only
    pes = np.fromfile(tmp_path / "run" / "pes.f32", dtype="<f4")
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert pes.size >= 20 * N and meta["drive"]["sectors"] == N


def _service_info(url):
    with Link.open(url) as link:
        return request_info(link)[0]


def test_a_stalled_subscriber_never_holds_the_loop(service):
    # a subscriber whose callback blocks (here: until the test ends, on an event) must not hold the
    # service's loop: the publisher queues and drops. Asserted on outcomes: the subscriber was stuck in its
    # callback while the loop served 300 revolutions (a loop waiting on it would serve none before the
    # gate opens), and every revolution's stats were produced. The per-revolution telemetry time against
    # the look-ahead slack is a timing figure: hil bench telemetry measures it (0.44 ms of 14.3 ms quiet).
    import threading

    ep = free_endpoint()
    gate, stuck = threading.Event(), threading.Event()

    def stall(sample):
        stuck.set()
        gate.wait(120)

    with zenoh.open(session_config("peer", listen=[ep])) as service_session, \
            zenoh.open(session_config("peer", connect=[ep])) as slow:
        sub = slow.declare_subscriber("hil/**", stall)
        assert subscribed(service_session, "hil/lab/d9/stats")
        pub = TelemetryPublisher(service_session, "lab", "d9", queue_size=16)
        svc = service(station="lab", drive="d9", publisher=pub)
        svc.request("start", {"method": "ilc"})
        _until_rev(svc, 300)
        reached, was_stuck, worst = svc.status.revolution, stuck.is_set(), svc.telemetry_max_s
        gate.set()
        svc.close()
        sub.undeclare()
    assert was_stuck  # the subscriber was blocked in its callback during the run
    assert reached >= 300  # ... and the loop served on (svc.run gives up after 60 s)
    # a loop waiting on the subscriber would wait out its callback (120 s); 1 s is generous for host stalls
    assert worst < 1.0
    assert len(svc.history) >= 290  # and every revolution was published (zenoh drops for the slow one)


def test_commissioning_refuses_start_and_a_fit_that_fails_unexpectedly_faults_the_service(monkeypatch):
    # the fit runs on its own thread: what it raises beyond the refusals it expects (here a KeyError: the
    # plan sent to its fit straight after the baseline, nothing measured) must end commissioning in a fault,
    # not leave the service waiting for a plan that cannot finish
    from hil.algorithms.commissioning import Commissioning

    monkeypatch.setattr(Commissioning, "_next_probe", lambda self, channel, *a: setattr(self, "stage", "fit"))
    with drive_process("graham2006", "lockstep", seed=1) as (_, url), running_service(url) as svc:
        assert svc.request("commission", {})["ok"]
        reply = svc.request("start", {"method": "ilc"})
        assert not reply["ok"] and "while commissioning" in reply["error"]["message"], reply
        svc.run(seconds=120, until=lambda s: s.commissioning is None and s.transition is None)
        assert svc.state == "fault" and "fit failed: KeyError" in (svc.status.alarm or ""), svc.status.alarm
        assert svc.model is None
        assert svc.request("commission", {})["ok"]  # a fault allows another commissioning

"""An operator's session, as run from a shell: ``hil ctl`` against a running ``hil run`` (router, drive, service
and every ``hil ctl`` a process of its own): status, start, hold, resume, save, reset, load, and load refusing
state learned on another drive."""

import json
import subprocess
import sys
import time

import pytest

from hil.bench.harness import drive_process, readline
from hil.telemetry.zenoh_config import free_endpoint

PY = [sys.executable, "-m", "hil.cli"]


def ctl(ep: str, verb: str, *assignments: str) -> tuple[int, dict, str]:
    """One ``hil ctl VERB --drive d0``: exit status, the one reply (``{}`` if none), stderr."""
    out = subprocess.run([*PY, "ctl", verb, "--drive", "d0", "-e", ep, "--timeout", "20", *assignments],
                         capture_output=True, text=True, timeout=90)
    replies = json.loads(out.stdout) if out.stdout.strip() else []
    assert len(replies) <= 1, replies
    return out.returncode, (replies[0] if replies else {}), out.stderr


def wait_status(ep: str, predicate, seconds: float = 120.0) -> dict:
    """Poll ``hil ctl status`` until ``predicate(reply)``; the last reply."""
    t_end, reply = time.monotonic() + seconds, {}
    while time.monotonic() < t_end:
        _, reply, _ = ctl(ep, "status")
        if reply and predicate(reply):
            return reply
        time.sleep(0.5)
    raise AssertionError(f"status never met the condition within {seconds} s; last reply {reply}")


class Service:
    """``hil run`` on ``url`` serving drive d0 of station local with a state directory (ended by its id)."""

    def __init__(self, url: str, ep: str, state_dir):
        self.proc = subprocess.Popen([*PY, "run", "--link", url, "--drive", "d0", "--state-dir", str(state_dir),
                                      "-e", ep, "--seconds", "400"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stderr.close()


@pytest.fixture
def router():
    ep = free_endpoint()
    proc = subprocess.Popen([*PY, "router", "-l", ep, "--seconds", "600"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        assert readline(proc, 60), "the router never said it was ready"
        yield ep
    finally:
        proc.terminate()
        proc.wait(30)
        proc.stdout.close()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_operator_session_start_hold_resume_save_reset_load_and_refusal(router, tmp_path):
    ep = router
    with drive_process("graham2006", seed=1) as (_, url), Service(url, ep, tmp_path):
        first = wait_status(ep, lambda r: r["ok"] and r["state"] == "idle")
        assert first["method"] is None and first["link"]["link"] == "up"
        code, reply, _ = ctl(ep, "start", "method=ilc")
        assert code == 0 and reply["ok"], reply
        learned = wait_status(ep, lambda r: r["state"] == "learning" and r["internals"]["iteration"] >= 3)
        assert learned["method"] == "ilc"
        # hold freezes it (the table stays), resume goes on learning
        code, reply, _ = ctl(ep, "hold")
        assert code == 0 and reply["ok"] and reply["state"] == "holding", reply
        code, reply, _ = ctl(ep, "resume")
        assert code == 0 and reply["ok"], reply
        wait_status(ep, lambda r: r["state"] == "learning")
        code, reply, _ = ctl(ep, "save")
        assert code == 0 and reply["ok"] and reply["saved"] is True, reply
        saved_at = ctl(ep, "status")[1]["internals"]["iteration"]
        code, reply, _ = ctl(ep, "reset")
        assert code == 0 and reply["ok"], reply
        idle = wait_status(ep, lambda r: r["state"] == "idle" and r["method"] is None)
        assert idle["internals"] == {}  # zero injection: nothing learned is running
        code, reply, _ = ctl(ep, "load")
        assert code == 0 and reply["ok"] and reply["method"] == "ilc", reply
        # the saved table comes back (the ILC's iteration counts its updates: at least the saved ones)
        wait_status(ep, lambda r: r["method"] == "ilc" and r["internals"].get("iteration", -1) >= saved_at - 1)
        # refusals are replies too: exit 1, the service unchanged
        code, reply, _ = ctl(ep, "resume")
        assert code == 1 and not reply["ok"] and reply["error"]["field"] == "state", reply
    # the same drive name and state directory, another drive: its state is refused, naming why
    with drive_process("untuned-a", seed=1) as (_, url), Service(url, ep, tmp_path):
        wait_status(ep, lambda r: r["ok"] and r["state"] == "idle")
        code, reply, _ = ctl(ep, "load")
        assert code == 1 and not reply["ok"], reply
        assert "graham2006" in reply["error"]["message"] or "another drive" in reply["error"]["message"], reply
        assert ctl(ep, "status")[1]["state"] == "idle"  # nothing loaded

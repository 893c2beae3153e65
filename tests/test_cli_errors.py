"""Bad input to every entry point, run as a user runs it (a subprocess): exit status 2 and one line on
stderr naming the option, the value and what is allowed; never a traceback. And ``hil demo`` names a
process it started that died, with a non-zero status.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.preset import PRESET_DIR
from hil.telemetry.zenoh_config import free_endpoint

from .waits import until

pytestmark = pytest.mark.slow  # every test starts the command line in its own process

ROOT = Path(__file__).parents[1]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _run(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _refused(out: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit 2, one line on stderr holding every needle (the option, the value, what is allowed)."""
    err = out.stderr.strip()
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "Traceback" not in out.stderr and len(err.splitlines()) == 1, out.stderr[-2000:]
    assert "allowed" in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.fixture(scope="module")
def listening():
    """A TCP port where something listens (and says nothing): a --link that is reachable."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        yield server.getsockname()[1]


# ---- hil run ------------------------------------------------------------------------------------------
def test_run_params_not_an_object():
    _refused(_run("hil.cli", "run", "--params", "[1]", "--method", "ilc"), "--params", "'[1]'", "JSON object")


def test_run_params_not_json():
    _refused(_run("hil.cli", "run", "--params", "{gamma: 1}", "--method", "ilc"), "--params", "not JSON")


def test_run_params_without_method():
    _refused(_run("hil.cli", "run", "--params", '{"gamma": 0.8}'), "--params", "without --method", "ilc")


def test_run_malformed_link():
    _refused(_run("hil.cli", "run", "--link", "socketcand:/127.0.0.1", "--method", "ilc"), "--link",
             "socketcand:/127.0.0.1", "socketcand://HOST:PORT")


def test_run_link_port_out_of_range():
    _refused(_run("hil.cli", "run", "--link", "socketcand://127.0.0.1:70000"), "--link", "70000", "out of range")


def test_run_link_refused():
    port = _free_port()
    _refused(_run("hil.cli", "run", "--link", f"socketcand://127.0.0.1:{port}", "--method", "ilc"), "--link",
             f"127.0.0.1:{port}", "connection refused", "socketcand server")


def test_run_no_router_reachable(listening):
    ep = free_endpoint()
    _refused(_run("hil.cli", "run", "--link", f"socketcand://127.0.0.1:{listening}", "-e", ep), "-e/--connect", ep,
             "no zenoh router reachable", "hil router")


def test_run_missing_model_file(tmp_path):
    _refused(_run("hil.cli", "run", "--model", str(tmp_path / "none.npz"), "--method", "ilc"), "--model",
             "none.npz", "no such file")


def test_run_lookahead_not_positive():
    _refused(_run("hil.cli", "run", "--lookahead", "0"), "--lookahead", "'0'", "> 0")


# ---- hil commission, monitor, ctl, report, bench, demo ---------------------------------------------------
def test_commission_link_refused():
    port = _free_port()
    _refused(_run("hil.cli", "commission", "--link", f"socketcand://127.0.0.1:{port}"), "--link", str(port),
             "connection refused")


def test_commission_params_not_an_object():
    _refused(_run("hil.cli", "commission", "--params", '"budget"'), "--params", "JSON object")


def test_monitor_no_router_reachable():
    ep = free_endpoint()
    _refused(_run("hil.cli", "monitor", "--once", "-e", ep), "-e/--connect", ep, "no zenoh router reachable")


def test_ctl_no_router_reachable():
    ep = free_endpoint()
    _refused(_run("hil.cli", "ctl", "status", "-e", ep), "-e/--connect", ep, "no zenoh router reachable")


def test_ctl_bad_assignment():
    _refused(_run("hil.cli", "ctl", "stop", "now=1", "-e", free_endpoint()), "now")


def test_ctl_missing_config_file(tmp_path):
    _refused(_run("hil.cli", "ctl", "status", "-c", str(tmp_path / "none.json5")), "-c/--config", "no such file")


def test_router_endpoint_in_use(listening):
    ep = f"tcp/127.0.0.1:{listening}"
    _refused(_run("hil.cli", "router", "-l", ep, "--seconds", "1"), "-l/--listen", ep, "in use")


def test_router_missing_credentials(tmp_path):
    _refused(_run("hil.cli", "router", "--credentials", str(tmp_path / "none.txt"), "-l", free_endpoint(),
                  "--seconds", "1"), "--credentials", "no such file")


def test_report_missing_run(tmp_path):
    _refused(_run("hil.cli", "report", str(tmp_path / "none"), "--out", str(tmp_path)), "RUN", "none",
             "no such directory")


def test_bench_unknown_preset():
    _refused(_run("hil.cli", "bench", "link", "--preset", "nope"), "--preset", "'nope'", "graham2006")


def test_demo_invalid_preset_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text((PRESET_DIR / "graham2006.toml").read_text().replace("rpm = 4200", "rpm = -5", 1))
    _refused(_run("hil.cli", "demo", "--preset", str(path)), "--preset", "rpm", "allowed range")


def test_demo_router_endpoint_in_use(listening):
    ep = f"tcp/127.0.0.1:{listening}"
    _refused(_run("hil.cli", "demo", "--router", ep, "--lockstep", "--seconds", "1"), "--router", ep, "in use")


def test_unknown_option_is_argparse_usage():
    out = _run("hil.cli", "run", "--no-such-option")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "unrecognized arguments" in out.stderr


# ---- firmware-sim --------------------------------------------------------------------------------------
def test_firmware_sim_missing_preset_file(tmp_path):
    path = tmp_path / "mine.toml"
    _refused(_run("firmware_sim.cli", "--preset", str(path), "--describe"), "--preset", str(path), "does not exist")


def test_firmware_sim_preset_not_toml(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("rpm = [\n")
    _refused(_run("firmware_sim.cli", "--preset", str(path), "--describe"), "--preset", "not valid TOML")


def test_firmware_sim_preset_field_out_of_range(tmp_path):
    path = tmp_path / "mine.toml"
    text = (PRESET_DIR / "graham2006.toml").read_text()
    assert "sectors = 120" in text
    path.write_text(text.replace("sectors = 120", "sectors = 1", 1))
    _refused(_run("firmware_sim.cli", "--preset", str(path), "--describe"), "--preset", "sectors")


def test_firmware_sim_unknown_preset_name():
    _refused(_run("firmware_sim.cli", "--preset", "nope", "--describe"), "--preset", "'nope'", "graham2006")


def test_firmware_sim_malformed_link():
    _refused(_run("firmware_sim.cli", "--link", "tcp://127.0.0.1:1"), "--link", "tcp://127.0.0.1:1", "socketcand://")


def test_firmware_sim_link_address_in_use(listening):
    _refused(_run("firmware_sim.cli", "--link", f"socketcand://127.0.0.1:{listening}"), "--link", str(listening),
             "in use")


def test_firmware_sim_bad_frequencies():
    _refused(_run("firmware_sim.cli", "--truth", "--freq", "70,abc"), "--freq", "70,abc")


# ---- hil demo: a process it started dies ------------------------------------------------------------------
def _demo_until_started(tmp_path: Path, seconds: str = "120") -> tuple[subprocess.Popen, Path, dict]:
    """A lockstep demo with its stderr in a file; returns it once it named its drive's and service's pids."""
    err = tmp_path / "demo.err"
    demo = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--lockstep", "--seconds", seconds,
                             "--router", free_endpoint()], stdout=subprocess.PIPE, stderr=err.open("w"),
                            text=True, cwd=ROOT)
    pids: dict = {}

    def started():
        m = re.search(r"\[demo\] drive d0 .*pid (\d+)\) on .*; service pid (\d+)", err.read_text())
        if m:
            pids.update(drive=int(m.group(1)), service=int(m.group(2)))
        return bool(m) or demo.poll() is not None

    assert until(started, timeout=180, interval=0.1) and pids, err.read_text()[-2000:]
    return demo, err, pids


def _wait_demo(demo: subprocess.Popen, timeout: float = 120) -> tuple[int, str]:
    try:
        out, _ = demo.communicate(timeout=timeout)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    return demo.returncode, out


def test_demo_names_a_drive_that_died(tmp_path):
    demo, err, pids = _demo_until_started(tmp_path)  # the demo's own end is 120 s away
    # the drive is a child of the demo that this test started; it is ended by its id
    import os

    os.kill(pids["drive"], signal.SIGKILL)
    code, _ = _wait_demo(demo)
    text = err.read_text()
    assert code == 1, text[-2000:]
    assert f"hil demo: drive d0 (pid {pids['drive']}) killed by signal 9" in text, text[-2000:]
    assert "Traceback" not in text


def test_demo_names_a_service_that_died_and_prints_its_table_without_a_baseline(tmp_path):
    demo, err, pids = _demo_until_started(tmp_path)
    import os

    os.kill(pids["service"], signal.SIGKILL)  # before it wrote any summary: the table has no baseline
    code, out = _wait_demo(demo)
    text = err.read_text()
    assert code == 1, text[-2000:]
    assert f"hil demo: service d0 (pid {pids['service']}) killed by signal 9" in text, text[-2000:]
    assert "Traceback" not in text
    assert "baseline    n/a" in out and "(no revolution recorded)" in out, out  # the text table, still printed

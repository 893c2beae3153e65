"""``hil demo`` end to end: drives, router, services and the monitor, as a user runs them."""

import json
import select
import signal
import subprocess
import sys
import time

import pytest

from hil.telemetry.zenoh_config import free_endpoint


@pytest.mark.slow
def test_demo_two_drives_in_one_monitor_and_final_near_the_floor():
    # one monitor, started with the demo, keeps every drive it has seen: its last frame lists both (a
    # lockstep drive may finish before the other's service has started on this 2-core machine, so
    # short snapshots of the monitor can see one drive at a time)
    ep = free_endpoint()
    demo = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--lockstep", "--drives", "2", "--seconds", "10",
                             "--json", "--router", ep], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    monitor = None
    try:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and demo.poll() is None:  # until the demo's router takes the monitor
            monitor = subprocess.Popen([sys.executable, "-m", "hil.cli", "monitor", "--seconds", "240", "-e", ep],
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            connected = False  # it prints its first frame, or exits (code 1) while no router answers
            while not connected and time.monotonic() < t_end:
                if select.select([monitor.stdout], [], [], 1.0)[0]:
                    connected = bool(monitor.stdout.readline())  # "" at its exit
                    if not connected:
                        break
            if connected:
                break
            monitor.wait(timeout=30)
        out, _ = demo.communicate(timeout=240)
        assert monitor is not None and monitor.poll() is None, "the monitor never connected to the demo's router"
        monitor.send_signal(signal.SIGTERM)
        screen, _ = monitor.communicate(timeout=30)
    finally:
        for proc in (demo, monitor):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    screen = screen[screen.rindex("hil monitor ·"):]  # the last frame
    assert "hil/local/d0" in screen and "hil/local/d1" in screen  # both drives in one monitor
    result = json.loads(out)
    assert len(result["drives"]) == 2
    for d in result["drives"]:
        # the acceptance: final PES 3-sigma within 10 % of the floor (same seed, RRO off)
        assert d["final_pes_3sigma_pct"] <= 1.10 * d["floor_pes_3sigma_pct"]
        assert d["baseline_pes_3sigma_pct"] > 1.5 * d["floor_pes_3sigma_pct"]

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


@pytest.mark.slow
def test_default_demo_table_every_iteration_over_one_window():
    # README's default demo (real time where this host allows, one drive), short: the table lists the
    # baseline, the ILC's identification and every table it learned, in order; each row's figures are over
    # one stated window of M revolutions, so for the estimators of hil.algorithms.stats
    # PES^2 = RRO^2 + NRRO^2 (1 - 1/(N M)) exactly, except where RRO's estimate is clipped at zero: then
    # PES^2 lies between (M - 1) / M and 1 times NRRO^2
    ep = free_endpoint()
    out = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--seconds", "12", "--json", "--router", ep],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = json.loads(out.stdout)["history"]
    assert [r["row"] for r in rows[:2]] == ["baseline", "identification"]
    # every table in order (a real-time fault may add an identification row between them: it is no table)
    iterations = [r["iteration"] for r in rows[2:] if r["row"] == "iteration"]
    assert iterations == list(range(len(iterations))) and len(iterations) >= 5, rows
    assert all(r["row"] in ("iteration", "identification") for r in rows[2:]), rows
    for r in rows:
        assert 1 <= r["window_revolutions"] <= r["revolutions"], r
        m = r["window_revolutions"]
        if r["rro_3sigma_pct"] is not None and m >= 2:
            ratio = r["pes_3sigma_pct"] ** 2 / (r["rro_3sigma_pct"] ** 2 + r["nrro_3sigma_pct"] ** 2)
            assert 1 - 1 / m - 0.01 <= ratio <= 1.01, (ratio, r)


def test_a_zero_injection_after_a_link_fault_makes_no_iteration_row():
    """Across a link fault the service injects zero (no table in effect) under the state it resumes: those
    revolutions belong to no row, and the table's row after it counts its own window only (CI run 28: a row
    of 3 revolutions stating a window of 9, the zero injection's revolutions counted in it). The stats rows are
    made up for the grouping rule; the service's windows themselves: tests/test_link.py (in_effect_from)."""
    from hil.bench.summary import iteration_table

    def rev(r, state, table, window):
        return {"revolution": r, "state": state, "table_revolution": table, "window_revolutions": window,
                "pes_3sigma_pct": 5.0, "window_pes_3sigma_pct": 5.0, "rro_3sigma_pct": 1.0,
                "nrro_3sigma_pct": 4.9, "max_abs_pes_pct": 9.0}

    history = [rev(0, "idle", None, 1), rev(1, "identifying", 2, 1)]
    history += [rev(r, "learning", 2, r - 1) for r in range(2, 5)]
    history += [rev(r, "learning", None, r - 4) for r in range(5, 12)]  # the zero injection, no table
    history += [rev(r, "learning", 2, r - 11) for r in range(12, 15)]  # the table back, its window anew
    rows = iteration_table(history, "graham2006", 1)["history"]
    assert [(r["row"], r["iteration"], r["revolutions"], r["window_revolutions"]) for r in rows] == [
        ("baseline", None, 1, 1), ("iteration", 0, 7, 3)]


def test_iteration_rows_hold_every_revolution_their_table_was_in_effect():
    """A real-time fault ramps the method out and in under another state label while its table stays in
    effect: those revolutions belong to the table's row, whose window (the service's stats since the table
    took effect) counts them too (the CI run that found it: a row of 2 revolutions stating a window of 9)."""
    from hil.bench.summary import iteration_table

    def rev(r, state, table, window):
        return {"revolution": r, "state": state, "table_revolution": table, "window_revolutions": window,
                "pes_3sigma_pct": 5.0, "window_pes_3sigma_pct": 5.0, "rro_3sigma_pct": 1.0,
                "nrro_3sigma_pct": 4.9, "max_abs_pes_pct": 9.0}

    history = [rev(0, "idle", None, 1), rev(1, "idle", None, 2), rev(2, "identifying", None, 1),
               rev(3, "identifying", 3, 1)]  # the identification's table in effect: the label lags
    history += [rev(r, "learning", 3, r - 2) for r in range(4, 8)]
    history += [rev(r, "fault", 3, r - 2) for r in range(8, 13)]  # ramped out and in, the same table
    history += [rev(r, "learning", 3, r - 2) for r in range(13, 15)]
    history += [rev(r, "learning", 15, r - 14) for r in range(15, 18)]
    rows = iteration_table(history, "graham2006", 1)["history"]
    assert [(r["row"], r["iteration"], r["revolutions"], r["window_revolutions"]) for r in rows] == [
        ("baseline", None, 2, 2), ("identification", None, 1, 1), ("iteration", 0, 12, 12), ("iteration", 1, 3, 3)]

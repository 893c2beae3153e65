"""Start an emulated drive in its own process, as the benches, tests and demo do."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

#: seconds a started process may take to print its first line (imports and the servo loop's compilation
#: take 5-10 s on this 2-core machine; far more under load)
READY_TIMEOUT_S = 180.0


def check_preset(preset: str) -> None:
    """A shipped preset name or a readable, valid preset file; else :class:`ParameterError` naming ``--preset``."""
    from firmware_sim.preset import PresetError, load_preset
    from hil.core import ParameterError

    try:
        load_preset(preset)
    except PresetError as exc:
        raise ParameterError("--preset", preset, f"a shipped preset name or a path to a preset .toml file "
                             f"({exc})") from None


def readline(proc: subprocess.Popen, timeout: float = READY_TIMEOUT_S) -> str:
    """One line of ``proc``'s stdout (text mode); ``""`` at its end; :class:`TimeoutError` after ``timeout`` s.

    Never blocks longer than ``timeout``: a child that hangs before saying anything cannot hang its caller.
    A line split across writes is read whole once its first part arrived. Meant for a child's first lines
    (its "ready"): lines that arrived together with an earlier one sit in the pipe's reader buffer, which
    ``select`` does not see, so call it only while nothing is buffered.
    """
    if not select.select([proc.stdout], [], [], timeout)[0]:
        raise TimeoutError(f"{' '.join(map(str, proc.args))[:200]}: no line within {timeout:g} s")
    return proc.stdout.readline()


def realtime_extra(rt_priority: int = 0, busy_poll: bool = False) -> tuple[str, ...]:
    """firmware-sim's arguments of a real-time leg: SCHED_FIFO at ``rt_priority`` (0: off), busy polling."""
    return (("--rt-priority", str(rt_priority)) if rt_priority else ()) + (("--busy-poll",) if busy_poll else ())


def on_time_fraction(late: int, served: int) -> float:
    """The drive's on-time share of the samples we served: its late count can run a batch or two past ours
    (batches it computed before our first answer arrived, all late), so a run all late reads 0, not below."""
    return round(1 - late / max(served, late, 1), 6)


@contextmanager
def drive_process(preset: str = "graham2006", mode: str = "lockstep", seed: int = 0, port: int = 0,
                  extra: tuple[str, ...] = (), seconds: float = 3600.0,
                  ready_timeout: float = READY_TIMEOUT_S) -> Iterator[tuple[subprocess.Popen, str]]:
    """A ``firmware-sim`` process serving socketcand on loopback; yields (process, link URL).

    The process stops by itself after ``seconds`` and is ended (by its id) on exit; one that has not said it is
    ready within ``ready_timeout`` s raises :class:`RuntimeError` (and is ended).
    """
    cmd = [sys.executable, "-m", "firmware_sim.cli", "--preset", preset, "--mode", mode, "--seed", str(seed),
           "--link", f"socketcand://127.0.0.1:{port}", "--seconds", str(seconds), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    try:
        try:
            line = readline(proc, ready_timeout)
        except TimeoutError as exc:
            raise RuntimeError(f"firmware-sim did not start: {exc}") from None
        if not line:
            proc.wait(10)
            raise RuntimeError(f"firmware-sim did not start: {proc.stderr.read()[-2000:]}")
        yield proc, json.loads(line)["ready"]
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system) process ``pid`` has used so far; None where ``/proc`` does not say (not Linux)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (proc(5) fields 14, 15)


def lockstep_run(preset: str, make_compensator, revolutions: int, lookahead: int, seed: int = 0,
                 plant_index: int = 0, on_revolution=None, timeout_s: float = 1800.0,
                 extra: tuple[str, ...] = ()):
    """Run one compensator on a drive process in lockstep; returns PES per revolution (revs x N).

    ``make_compensator(info, lookahead)`` builds it once the drive's info is read;
    ``on_revolution(rev, pes, compensator)`` sees every completed revolution.
    """
    from hil.algorithms.stats import RevolutionAccumulator
    from hil.protocol.link import Link
    from hil.runtime.loop import CompensatorLoop

    extra = (*extra, "--plant-index", str(plant_index)) if plant_index else extra
    rows = []
    with drive_process(preset, "lockstep", seed=seed, extra=extra) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=lookahead)
            comp = make_compensator(loop.info, loop.lookahead)
            acc = RevolutionAccumulator(loop.info.sectors, window=1)

            def on_pes(k, pes):
                for rev, row in acc.feed(k, pes):
                    rows.append(row)
                    if on_revolution is not None:
                        on_revolution(rev, row, comp)
                return len(rows) >= revolutions

            loop.run_engaged(comp, on_pes, seconds=timeout_s, tail_revolutions=0)
    return np.array(rows)

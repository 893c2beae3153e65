"""``hil bench faults``: the fault matrix, the soak run and the fuzz counts.

Every row starts from a healthy link, injects one fault class and measures how
the compensator and the drive come out of it. Drives run in their own process
(firmware-sim; lockstep, real time where lateness is the point) with a short
watchdog (:data:`WATCHDOG_S`); link faults come from a
:class:`~firmware_sim.fault_proxy.FaultProxy` between the drive and the
compensator's unmodified python-can bus; process faults kill the drive or a
``hil run`` process (SIGKILL, by process id) and start it again. What reached the
drive is checked on the wire (:class:`WireCheck`: amplitude, slew) and by the
drive itself (DRIVE_STATUS ``clamped``).

Learning uses the ILC with the drive model's exact sensitivity (:func:`model_response`),
so it learns from the first revolution, without identification.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from firmware_sim.fault_proxy import DOWN, UP

from .. import print_result
from ..harness import drive_process
from .common import (
    DRIVE_EXTRA,
    LINK_KINDS,
    POLICY,
    PRESET,
    SEED,
    Reference,
    _progress,
    _row,
    learning_ilc,
    running_service,
)
from .link import heartbeat_row, link_row, pes_quality_row, sever_row, upstream_row
from .process import compensator_kill_row, compensator_stall_row, drive_restart_row, watchdog_row
from .safety import divergence_row, hostile_row, unauthorised_row
from .soak import soak

__all__ = ["DRIVE_EXTRA", "POLICY", "PRESET", "SEED", "Reference", "bench_faults", "compensator_kill_row",
           "compensator_stall_row", "divergence_row", "drive_restart_row", "heartbeat_row", "hostile_row",
           "learning_ilc", "link_row", "pes_quality_row", "running_service", "sever_row", "soak", "unauthorised_row",
           "upstream_row", "watchdog_row"]


# ---- the bench -----------------------------------------------------------------------------------------
def bench_faults(seconds_budget: float = 180.0, soak_minutes: float | None = None, fuzz: int = 2000) -> dict:
    """Run the fault matrix within ``seconds_budget`` (rows past it are skipped and listed), then the
    soak run (``soak_minutes``) and the fuzz properties (``fuzz`` examples each; 0: none).

    Returns the totals (``faults_injected``, ``faults_detected``, ``recovered``, ``data_lost``,
    ``unsafe_injections``, ``divergence_reverted``, ``unauthorised_commands_refused``), ``rows`` (one
    per fault, with its detection time), ``skipped``, ``soak`` and ``fuzz``.
    """
    logging.getLogger("can").setLevel(logging.CRITICAL)  # the faults make python-can log every broken socket
    t_end = time.perf_counter() + seconds_budget
    rows: list[dict] = []
    skipped: list[str] = []
    with tempfile.TemporaryDirectory(prefix="hil-faults-") as tmp:
        workdir = Path(tmp)

        def step(name: str, fn: Callable[[], dict]) -> None:
            if time.perf_counter() > t_end:
                skipped.append(name)
                return
            _progress(name)
            t0 = time.perf_counter()
            try:
                row = fn()
            except Exception as exc:  # noqa: BLE001 - a row that breaks is a result, not the end of the bench
                row = _row(name, error=f"{type(exc).__name__}: {exc}")
            row.pop("applied", None)
            row["seconds"] = round(time.perf_counter() - t0, 2)
            rows.append(row)

        reference = Reference()
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            for kind in LINK_KINDS:
                step(f"pes_{kind}", lambda k=kind: link_row(url, k, reference=reference))
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            step("pes_loss_while_learning", lambda: pes_quality_row(url))
            step("severed_connection", lambda: sever_row(url))
            step("compensator_heartbeat_lost", lambda: heartbeat_row(url, UP))
            step("drive_heartbeat_lost", lambda: heartbeat_row(url, DOWN))
            step("compensator_stalled", lambda: compensator_stall_row(url))
            step("divergence", lambda: divergence_row(url, workdir))
            step("compensator_killed", lambda: compensator_kill_row(url, workdir))
        with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):  # its own: it saturates the DAC
            step("non_finite_injection", lambda: hostile_row(url))
        step("drive_restarted", drive_restart_row)
        step("drive_watchdog_silence", lambda: watchdog_row("silence"))
        step("drive_watchdog_heartbeat", lambda: watchdog_row("heartbeat"))
        with drive_process(PRESET, mode="realtime", seed=SEED, extra=DRIVE_EXTRA) as (_, url):
            for kind in LINK_KINDS:
                step(f"inj_{kind}", lambda k=kind: upstream_row(url, (k,)))
        step("unauthorised_commands", lambda: unauthorised_row(workdir))
        soaked = None
        if soak_minutes:
            with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
                soaked = soak(url, soak_minutes, workdir)
        fuzzed = None
        if fuzz:
            from .fuzz import run_fuzz

            try:
                with drive_process(PRESET, seed=SEED, extra=DRIVE_EXTRA) as (_, url):
                    with running_service(url) as svc:
                        fuzzed = run_fuzz(fuzz, service=svc)
            except ModuleNotFoundError as exc:  # hypothesis comes with the [test] extra
                if exc.name != "hypothesis":
                    raise
                fuzzed = {"skipped": f"{exc}; or --fuzz 0"}
    ok = [r for r in rows if "error" not in r]
    return {
        "faults_injected": sum(r["injected"] for r in ok),
        "faults_detected": sum(min(r["detected"], r["injected"]) for r in ok),
        "recovered": f"{sum(bool(r['recovered']) for r in rows)}/{len(rows)}",
        "data_lost": sum(r["data_lost"] for r in ok),
        "unsafe_injections": sum(r["unsafe"] for r in ok),
        "divergence_reverted": sum(r.get("divergence_reverted", 0) for r in ok),
        "unauthorised_commands_refused": sum(r.get("unauthorised_commands_refused", 0) for r in ok),
        "rows": rows, "skipped": skipped, "soak": soaked, "fuzz": fuzzed,
    }


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=180.0, help="time budget of the matrix")
    p.add_argument("--soak", type=float, default=None, metavar="MINUTES", help="also a bounded soak run")
    p.add_argument("--fuzz", type=int, default=2000, help="examples per fuzzed input (100000 for the full count)")


def main(args: argparse.Namespace) -> int:
    return print_result(bench_faults(args.seconds, args.soak, args.fuzz), args.json)

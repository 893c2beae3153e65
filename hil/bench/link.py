"""``hil bench link``: lockstep speed and real-time punctuality of the link, side by side.

Both runs engage a zero-injection compensator on a drive in its own process over
socketcand on loopback. Lockstep speed is drive time over wall time; real-time
punctuality is the drive's own count of injection samples that missed their
sample (DRIVE_STATUS), over the samples it computed engaged.
"""

from __future__ import annotations

import argparse
import time

from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.core import Channel
from hil.protocol.busload import busload, choose_layout
from hil.protocol.link import Link
from hil.runtime.loop import CompensatorLoop, LinkFault
from hil.runtime.priority import raise_priority, restore_priority

from . import print_result, progress
from .harness import cpu_seconds, drive_process, on_time_fraction, realtime_extra

#: look-ahead of the lockstep run: deeper pipelining between the two processes, same numbers
LOCKSTEP_REVOLUTIONS = 5


_progress = progress("link")


def _engaged_run(url: str, lookahead: int, revolutions: int | None, seconds: float | None, drive_pid: int,
                 busy_poll: bool = False) -> dict:
    with Link.open(url) as link:
        loop = CompensatorLoop(link, lookahead=lookahead, busy_poll=busy_poll)
        n = loop.info.sectors
        done = [0]
        t0 = time.perf_counter()
        t_end = None if seconds is None else t0 + seconds

        def on_pes(k: int, pes) -> bool:
            done[0] += pes.size
            if done[0] % (100 * n) < pes.size:
                _progress(f"{done[0] // n} revolutions, {time.perf_counter() - t0:.1f} s")
            return (revolutions is not None and done[0] >= revolutions * n) or (
                t_end is not None and time.perf_counter() >= t_end)

        fault = None
        cpu, drive_cpu = time.process_time(), cpu_seconds(drive_pid)
        try:
            loop.run_engaged(ZeroInjection(loop.info, loop.lookahead, Channel.DAC), on_pes,
                             seconds=None if seconds is None else seconds + 5)
        except LinkFault as exc:  # reported, not raised: the figures so far still say what happened
            fault = str(exc)
            _progress(f"link fault after {done[0] // n} revolutions: {fault}")
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu
        drive_cpu = None if drive_cpu is None else cpu_seconds(drive_pid) - drive_cpu
        return {"samples": done[0], "wall_s": wall, "fs_hz": loop.info.fs_hz, "sectors": n,
                "lookahead": loop.lookahead, "fault": fault, "cpu_share": round(cpu / wall, 3),
                "drive_cpu_share": None if drive_cpu is None else round(drive_cpu / wall, 3),
                **loop.counters.to_dict()}


def bench_link(preset: str = "graham2006", seconds: float = 60.0, revolutions: int = 2000,
               rt_priority: int = 0, realtime_lookahead: int | None = None, busy_poll: bool = False) -> dict:
    """Lockstep speed and real-time on-time fraction for ``preset`` (see module doc).

    ``rt_priority`` > 0 runs both real-time processes under SCHED_FIFO at that priority, ``busy_poll``
    has both read the link without waiting (each spins on a core);
    ``realtime_lookahead`` is the real-time run's look-ahead in samples (default one revolution).
    """
    n = load_preset(preset).sectors
    realtime_lookahead = realtime_lookahead or n
    _progress(f"lockstep: {revolutions} revolutions of {preset}, look-ahead {LOCKSTEP_REVOLUTIONS} revolutions")
    with drive_process(preset, "lockstep", seconds=seconds + 600) as (proc, url):
        lock = _engaged_run(url, LOCKSTEP_REVOLUTIONS * n, revolutions, None, proc.pid)
    _progress(f"real time: {seconds:.0f} s with a look-ahead of {realtime_lookahead} samples")
    extra = realtime_extra(rt_priority, busy_poll)
    with drive_process(preset, "realtime", seconds=seconds + 60, extra=extra) as (proc, url):
        sched = raise_priority(rt_priority)
        rt = _engaged_run(url, realtime_lookahead, None, seconds, proc.pid, busy_poll)
        restore_priority()
    late = rt.get("drive_late", 0)  # counted over every sample served, the tail's too
    fs = lock["fs_hz"]
    fd = choose_layout(fs, n)
    split = [f"{stage}_us_per_sample" for stage in ("receive_cpu", "place", "compute", "output", "send")]
    split += [f"turnaround_us_{q}" for q in ("p50", "p99", "max")]
    return {
        "preset": preset,
        "lockstep_speed_x_realtime": round(lock["samples"] / fs / lock["wall_s"], 2),
        "lockstep_cpu_share": {"compensator": lock["cpu_share"], "drive": lock["drive_cpu_share"]},
        "lockstep_split": {k: lock[k] for k in split},
        "lockstep_lookahead_samples": lock["lookahead"],
        "lockstep_lost": lock["pes_lost"] + lock.get("drive_lost", 0),
        "lockstep_fault": lock["fault"],
        "realtime_seconds": round(rt["wall_s"], 1),
        "realtime_on_time_fraction": on_time_fraction(late, rt["computed_samples"]),
        "realtime_late_samples": late,
        "realtime_lost": rt["pes_lost"] + rt.get("drive_lost", 0),
        "realtime_fault": rt["fault"],
        "realtime_cpu_share": {"compensator": rt["cpu_share"], "drive": rt["drive_cpu_share"]},
        "realtime_split": {k: rt[k] for k in split},
        "lookahead_samples": rt["lookahead"],
        "realtime_scheduling": sched,
        "realtime_busy_poll": busy_poll,
        "busload_pct": round(busload(fs, n, fd=fd)["busload_pct"], 2),
        "can_fd": fd,
    }


def busload_table() -> dict:
    """Bus load of every shipped preset in the layout it uses, and in the classic layout."""
    from firmware_sim.preset import known_presets, load_preset

    rows = []
    for name in known_presets():
        p = load_preset(name)
        fd = choose_layout(p.fs_hz, p.sectors)
        b = busload(p.fs_hz, p.sectors, fd=fd)
        rows.append({"preset": name, "fs_hz": p.fs_hz, "layout": "fd" if fd else "classic", "batch": b["batch"],
                     "busload_pct": round(b["busload_pct"], 2),
                     "classic_busload_pct": round(busload(p.fs_hz, p.sectors, fd=False)["busload_pct"], 2)})
    return {"limit_pct": 60.0, "presets": rows}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="graham2006")
    p.add_argument("--seconds", type=float, default=60.0, help="real-time run length")
    p.add_argument("--revolutions", type=int, default=2000, help="lockstep run length")
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the real-time run (0: off)")
    p.add_argument("--realtime-lookahead", type=int, default=None,
                   help="the real-time run's look-ahead [samples] (default one revolution)")
    p.add_argument("--busy-poll", action="store_true", help="the real-time run's processes read without waiting")


def main(args: argparse.Namespace) -> int:
    return print_result(bench_link(args.preset, args.seconds, args.revolutions, args.rt_priority,
                                   args.realtime_lookahead, args.busy_poll), args.json)

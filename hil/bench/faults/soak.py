"""The soak: methods cycled through start, hold, resume and stop, the service reopened, resources watched."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import time
from pathlib import Path

from hil.algorithms import registry
from hil.runtime.persistence import StateStore

from .common import _progress, _run_revs, running_service


# ---- soak ----------------------------------------------------------------------------------------------
def _rss_mb() -> float:
    gc.collect()  # what is garbage is not growth; nor is what the allocator keeps after it is freed
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def soak(url: str, minutes: float, workdir: Path, restart_every: int = 5) -> dict:
    """A bounded lockstep run cycling through every method with start/hold/resume/stop, the service
    closed and opened again (same state directory) every ``restart_every`` cycles, after the drive
    was commissioned once (its model is loaded from the state directory at every start).

    Measures lost frames (ours and the drive's, and link faults; goal 0 without injected faults), the
    growth of this process's VmRSS after the first restart (the service runs in it; goal <= 5 MB) and
    of its open file descriptors.
    """
    store = StateStore(workdir / "soak")
    t_end = time.perf_counter() + 60 * minutes
    cycles = restarts = 0
    lost = {"pes_lost": 0, "drive_lost": 0, "link_faults": 0}
    rss0 = fds0 = None
    refused: list[str] = []
    with running_service(url, store=store) as svc:  # MFX-LMS and ARC need the drive's model: commission it once;
        _progress("soak: commissioning the drive")  # every restart loads it from the state directory
        svc.commission()
    while time.perf_counter() < t_end:
        with running_service(url, store=store) as svc:
            for _ in range(restart_every):
                for method in registry.methods():
                    for verb, params, revs in (("start", {"method": method}, 40), ("hold", {}, 10),
                                               ("resume", {}, 20), ("stop", {}, 10)):
                        reply = svc.request(verb, params)
                        if not reply["ok"]:
                            refused.append(f"{method} {verb}: {reply['error']['message']}")
                        _run_revs(svc, revs)
                    cycles += 1
                if time.perf_counter() > t_end:
                    break
            c = svc.loop.counters
            lost["pes_lost"] += c.pes_lost
            lost["link_faults"] += len(svc.faults)
            lost["drive_lost"] = c.drive_status.get("drive_lost", 0)  # the drive's count, since it started
        restarts += 1
        if rss0 is None:  # after the first cycle: imports, compilation and caches are warm
            rss0, fds0 = _rss_mb(), _fds()
        _progress(f"soak: {cycles} method cycles, {restarts} restarts, RSS {_rss_mb():.1f} MB, {_fds()} fds")
    return {"minutes": minutes, "methods": list(registry.methods()), "method_cycles": cycles,
            "service_restarts": restarts, "lost_frames": sum(lost.values()), **lost,
            "rss_growth_mb": round(_rss_mb() - (rss0 or 0), 2),
            "fd_growth": _fds() - (fds0 or 0), "refused_commands": refused[:10]}

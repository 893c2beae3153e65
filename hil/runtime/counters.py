"""What the loop counts: frames, faults, and where a block's time goes from PES frame to injection sent."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


class LatencyHistogram:
    """Durations in log-spaced bins (``BINS_PER_DECADE`` from 1 µs to 10 s): bounded memory for a run of any
    length; quantiles to within one bin (~5 %), the maximum exact."""

    BINS_PER_DECADE = 48
    DECADES = 7

    def __init__(self):
        self.bins = np.zeros(self.BINS_PER_DECADE * self.DECADES + 1, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        i = 0 if seconds <= 1e-6 else int(self.BINS_PER_DECADE * (math.log10(seconds) + 6.0))
        self.bins[min(i, self.bins.size - 1)] += 1
        self.count += 1
        self.max_s = max(self.max_s, seconds)

    def quantile_s(self, q: float) -> float | None:
        """Upper edge of the bin holding the ``q`` quantile (None before the first duration)."""
        if not self.count:
            return None
        i = int(np.searchsorted(np.cumsum(self.bins), q * self.count))
        return min(10.0 ** ((i + 1) / self.BINS_PER_DECADE - 6.0), self.max_s)


@dataclass
class LoopCounters:
    pes_batches: int = 0
    pes_lost: int = 0  # PES batches missing (sequence gaps)
    pes_dropped: int = 0  # PES batches dropped: duplicates, stale ones, contradicted counters
    pes_reordered: int = 0  # PES batches that came late (placed, or dropped if already passed)
    pes_stalls: int = 0  # PES arrival gaps longer than the loop's ``stall_s`` (latency spikes)
    drive_rejected_revolutions: int = 0  # DRIVE_STATUS frames flagging frames the drive rejected
    drive_saturated_revolutions: int = 0  # DRIVE_STATUS frames flagging DAC saturation (told to the method)
    sent_batches: int = 0
    clamped: int = 0  # samples limited by the safety limits
    late: int = 0  # batches whose answer left later than the slack allows (our estimate)
    # where the time goes, in the order a block meets it:
    receive_cpu_s: float = 0.0  # CPU time receiving and decoding frames (the bus's parsing and ours)
    place_s: float = 0.0  # wall time accounting for the frames and placing PES batches into blocks
    compute_s: float = 0.0  # wall time in the method's process() (the algorithm)
    output_s: float = 0.0  # wall time ramping, limiting, rounding and framing its answer
    send_s: float = 0.0  # wall time handing the frames to the bus
    computed_samples: int = 0  # PES samples those blocks held
    #: the bus's time stamp of a poll's first PES frame to its block's injection sent (this host's clock)
    turnaround: LatencyHistogram = field(default_factory=LatencyHistogram)
    drive_status: dict = field(default_factory=dict)  # last DRIVE_STATUS, as numbers

    def to_dict(self) -> dict:
        n = max(self.computed_samples, 1)
        per_sample = {f"{name}_us_per_sample": round(1e6 * getattr(self, f"{name}_s") / n, 2)
                      for name in ("receive_cpu", "place", "compute", "output", "send")}
        quantiles = {name: self.turnaround.quantile_s(q) for name, q in (("p50", 0.5), ("p99", 0.99))}
        turnaround = {f"turnaround_us_{name}": None if s is None else round(1e6 * s, 1)
                      for name, s in quantiles.items()}
        return {"pes_batches": self.pes_batches, "pes_lost": self.pes_lost, "pes_dropped": self.pes_dropped,
                "pes_reordered": self.pes_reordered, "pes_stalls": self.pes_stalls,
                "drive_rejected_revolutions": self.drive_rejected_revolutions,
                "drive_saturated_revolutions": self.drive_saturated_revolutions,
                "sent_batches": self.sent_batches, "clamped": self.clamped, "late": self.late,
                "computed_samples": self.computed_samples, **per_sample,
                **turnaround, "turnaround_us_max": round(1e6 * self.turnaround.max_s, 1), **self.drive_status}

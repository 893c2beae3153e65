"""An emulated drive: model, disturbances, servo loop, injection points and their limits.

Time-free: :meth:`EmulatedDrive.run` advances ``n`` samples with the injections
given for them. The node (``node.py``) decides when, from the link.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hil.core import Channel, DriveInfo

from .disturbances import Disturbances
from .model import DriveModel
from .preset import Preset
from .servo import ServoLoop

WIRE_COUNTS = 2047  # 12-bit signed samples on the wire, symmetric range


def drive_info(preset: Preset) -> DriveInfo:
    """What this drive states over the link: rates and wire scalings."""
    return DriveInfo(
        preset=preset.name[:21], fs_hz=preset.fs_hz, sectors=preset.sectors, rpm=preset.rpm,
        track_pitch_m=preset.track_pitch_m,
        pes_lsb_track=preset.pes_range_track / 2048,
        dac_lsb=preset.dac_full_scale / 2048,
        dac_full_scale=preset.dac_full_scale * preset.injection_limit,
        ref_lsb_track=preset.ref_range_track / 2048,
        ref_full_scale_track=preset.ref_range_track * preset.injection_limit,
    )


@dataclass
class Counters:
    clamped: int = 0  # injection samples outside the drive's limit
    late: int = 0  # samples whose injection had not arrived in time
    lost: int = 0  # injection batches missing (sequence gaps)
    saturated: int = 0  # DAC saturation events
    rejected: int = 0  # malformed / unknown frames
    flags: set = field(default_factory=set)  # flags raised during the current revolution


class EmulatedDrive:
    """One drive; the same seed gives bit-identical PES."""

    def __init__(self, preset: Preset, seed: int = 0, plant_index: int = 0, repeatable: bool = True,
                 periodic: bool = True):
        self.preset = preset
        self.model = DriveModel.from_preset(preset, plant_index)
        self.disturbances = Disturbances(preset, seed, repeatable, periodic)
        self.loop = ServoLoop(self.model)
        self.info = drive_info(preset)
        self.sample = 0
        self.counters = Counters()
        self.ramp = 1.0  # watchdog ramp factor applied to injections (1 = pass)
        self.ramp_step = 1.0 / preset.sectors  # full ramp in one revolution

    def limit(self, channel: Channel) -> float:
        return self.info.full_scale(channel)

    def clamp(self, channel: Channel, values: np.ndarray) -> np.ndarray:
        """Clamp to the drive's injection limit, counting and flagging what was clamped."""
        lim = self.limit(channel)
        bad = ~np.isfinite(values) | (np.abs(values) > lim)
        if bad.any():
            self.counters.clamped += int(bad.sum())
            self.counters.flags.add("clamped")
            values = np.clip(np.nan_to_num(values, nan=0.0, posinf=lim, neginf=-lim), -lim, lim)
        return values

    def run(self, n: int, channel: Channel | None = None, injection: np.ndarray | None = None,
            ramp_down: bool = False) -> np.ndarray:
        """Advance ``n`` samples; returns the PES [track] the drive measured."""
        d_out, force = self.disturbances.block(self.sample, n)
        dac = np.zeros(n)
        ref = np.zeros(n)
        if channel is not None and injection is not None:
            inj = self.clamp(channel, np.asarray(injection, dtype=float))
            if ramp_down or self.ramp < 1.0:
                steps = self.ramp - self.ramp_step * np.arange(1, n + 1) if ramp_down else \
                    self.ramp + self.ramp_step * np.arange(1, n + 1)
                gains = np.clip(steps, 0.0, 1.0)
                self.ramp = float(gains[-1])
                inj = inj * gains
            (dac if channel is Channel.DAC else ref)[:] = inj
        sat0 = self.loop.saturations
        pes, _ = self.loop.run(d_out, force, dac, ref)
        if self.loop.saturations > sat0:
            self.counters.saturated += self.loop.saturations - sat0
            self.counters.flags.add("dac_saturated")
        self.sample += n
        return pes

    def truth(self, revolution: int) -> dict:
        """Ground truth the compensator never sees: true RRO per sector of ``revolution``."""
        return {"rro_track": self.disturbances.rro(revolution)}

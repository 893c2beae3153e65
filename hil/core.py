"""Types every layer shares: the drive's self-description, injection channels, the error base.

Nothing here imports another part of ``hil``; the transport, the algorithms, the runtime,
telemetry and commands all build on it.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass
from typing import Any

#: version of every JSON payload, state file and recording the project writes
SCHEMA_VERSION = 1


class HilError(Exception):
    """Base of the project's errors."""


class ParameterError(HilError, ValueError):
    """A parameter outside its allowed range; names the field and the range."""

    def __init__(self, field: str, value: Any, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(f"{field}={value!r} is invalid: allowed {allowed}")


class Channel(enum.IntEnum):
    """Injection point on the drive."""

    DAC = 0  #: offset added to the controller output at the plant input
    REF = 1  #: offset subtracted from the track reference


@dataclass(frozen=True)
class DriveInfo:
    """What a drive states about itself when asked (the DRIVE_INFO pages)."""

    preset: str
    fs_hz: float
    sectors: int
    rpm: float
    track_pitch_m: float
    pes_lsb_track: float
    dac_lsb: float
    dac_full_scale: float
    ref_lsb_track: float
    ref_full_scale_track: float
    version: int = 1

    @property
    def spin_hz(self) -> float:
        """Rotation frequency (fs / sectors)."""
        return self.fs_hz / self.sectors

    def full_scale(self, channel: Channel) -> float:
        """Largest injection magnitude the drive accepts on ``channel``."""
        return self.dac_full_scale if channel is Channel.DAC else self.ref_full_scale_track

    def lsb(self, channel: Channel) -> float:
        """Wire resolution of an injection on ``channel``."""
        return self.dac_lsb if channel is Channel.DAC else self.ref_lsb_track

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

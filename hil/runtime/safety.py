"""What the drive may receive: amplitude and slew limits, bumpless ramps, finite values only.

:func:`injection_counts` is the one output stage every injection sample passes through: ramp gain,
non-finite replacement, amplitude and slew limits, rounding to the channel's counts. It is compiled
(numba): it runs once per block on the path from a PES frame to its injection, where the seven numpy
calls it replaced cost more than the methods (docs/architecture.md, "Where a block's time goes").
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from hil.core import ParameterError
from hil.protocol.codec import COUNT_MAX


@dataclass(frozen=True)
class SafetyLimits:
    """Injection limits, enforced on every sample before it is quantised and sent."""

    amplitude: float  # |injection| <= amplitude (channel units)
    slew: float  # |injection[k] - injection[k-1]| <= slew per sample

    def __post_init__(self):
        if not self.amplitude > 0:
            raise ParameterError("amplitude", self.amplitude, "> 0 and <= the drive's full scale")
        if not self.slew > 0:
            raise ParameterError("slew", self.slew, "> 0 per sample")


class Ramp:
    """Gain between 0 and 1 moving by ``1/length`` per sample toward its target (bumpless)."""

    def __init__(self, length: int, gain: float = 0.0):
        self.step = 1.0 / max(int(length), 1)
        self.gain = gain
        self.target = gain

    @property
    def settled(self) -> bool:
        return self.gain == self.target


@dataclass
class OutputStage:
    """The state :func:`injection_counts` carries from block to block on one channel."""

    limits: SafetyLimits
    lsb: float  # channel units per count
    ramp: Ramp
    last: float = 0.0  # the last value sent (after the limits, before rounding)


def injection_counts(values: np.ndarray, stage: OutputStage) -> tuple[np.ndarray, int]:
    """Ramped, limited and rounded counts (int16) for ``values``, in order; (counts, samples clamped).

    Sample by sample: ``v = gain * value`` with the ramp's gain moving one step toward its target first;
    a non-finite ``v`` is replaced by the previous value; then ``v`` is clipped to
    ``[max(-A, last - slew), min(A, last + slew)]`` (both count as clamped); the count is
    ``rint(v / lsb)`` clipped to ``[-COUNT_MAX, COUNT_MAX]``.
    """
    values = np.ascontiguousarray(values, dtype=np.float64)  # the compiled signature's layout
    counts = np.empty(values.size, dtype=np.int16)
    r, lim = stage.ramp, stage.limits
    r.gain, stage.last, clamped = _injection_counts(values, r.gain, r.target, r.step, stage.last, lim.amplitude,
                                                    lim.slew, stage.lsb, counts)
    return counts, clamped


# compiled at import (signature given), not at the first block: a first call compiling for a second while
# engaged would trip a real-time drive's watchdog
@numba.njit("Tuple((f8, f8, i8))(f8[::1], f8, f8, f8, f8, f8, f8, f8, i2[::1])", cache=True)
def _injection_counts(values, gain, target, step, last, amplitude, slew, lsb, counts):
    clamped = 0
    for i in range(values.size):
        if gain < target:
            gain = min(gain + step, target)
        elif gain > target:
            gain = max(gain - step, target)
        v = values[i] * gain  # inf * 0 is NaN: replaced below like every non-finite value
        lo, hi = max(-amplitude, last - slew), min(amplitude, last + slew)
        if not np.isfinite(v):
            v, clamped = min(max(last, lo), hi), clamped + 1
        elif v < lo or v > hi:
            v, clamped = min(max(v, lo), hi), clamped + 1
        last = v
        c = np.rint(v / lsb)
        counts[i] = min(max(c, -COUNT_MAX), COUNT_MAX)
    return gain, last, clamped

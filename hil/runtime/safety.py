"""What the drive may receive: amplitude and slew limits, bumpless ramps, finite values only."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.core import ParameterError


@dataclass
class SafetyLimits:
    """Injection limits, enforced on every sample before it is quantised and sent."""

    amplitude: float  # |injection| <= amplitude (channel units)
    slew: float  # |injection[k] - injection[k-1]| <= slew per sample

    def __post_init__(self):
        if not self.amplitude > 0:
            raise ParameterError("amplitude", self.amplitude, "> 0 and <= the drive's full scale")
        if not self.slew > 0:
            raise ParameterError("slew", self.slew, "> 0 per sample")

    def apply(self, values: np.ndarray, last: float) -> tuple[np.ndarray, int, float]:
        """Limited copy of ``values`` following sample value ``last``; (values, clamped, new last).

        Non-finite values are replaced by the previous sample and counted as clamped.
        """
        out = np.asarray(values, dtype=float).copy()
        if out.size == 0:
            return out, 0, last
        steps = np.diff(out, prepend=last)
        if (np.isfinite(out).all() and np.abs(out).max() <= self.amplitude
                and np.abs(steps).max() <= self.slew):
            return out, 0, float(out[-1])
        clamped = 0
        for i in range(out.size):  # sequential: the slew limit chains samples
            v = out[i]
            lo, hi = max(-self.amplitude, last - self.slew), min(self.amplitude, last + self.slew)
            if not np.isfinite(v):
                v, clamped = min(max(last, lo), hi), clamped + 1
            elif v < lo or v > hi:
                v, clamped = min(max(v, lo), hi), clamped + 1
            out[i] = last = v
        return out, clamped, last


class Ramp:
    """Gain between 0 and 1 moving by ``1/length`` per sample toward its target (bumpless)."""

    def __init__(self, length: int, gain: float = 0.0):
        self.step = 1.0 / max(int(length), 1)
        self.gain = gain
        self.target = gain

    @property
    def settled(self) -> bool:
        return self.gain == self.target

    def apply(self, values: np.ndarray) -> np.ndarray:
        if self.settled:
            g = self.gain
        else:
            sign = 1.0 if self.target > self.gain else -1.0
            g = self.gain + sign * self.step * np.arange(1, values.size + 1)
            g = np.minimum(g, self.target) if sign > 0 else np.maximum(g, self.target)
            self.gain = float(g[-1])
        with np.errstate(invalid="ignore"):  # inf * 0 is NaN: the limiter replaces every non-finite value
            return values * g

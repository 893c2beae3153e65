"""The output stage every injection sample passes (hil.runtime.safety): ramp, limits, rounding.

The oracle is the stage's contract written out sample by sample in plain Python (an independent
implementation of the docstring of ``injection_counts``); the compiled stage must equal it count for count.
"""

import math

import numpy as np
import pytest

from hil.core import ParameterError
from hil.protocol.codec import COUNT_MAX
from hil.runtime.safety import OutputStage, Ramp, SafetyLimits, injection_counts


def _oracle(values, gain, target, step, last, amplitude, slew, lsb):
    counts, clamped = [], 0
    for x in values:
        gain = min(gain + step, target) if gain < target else max(gain - step, target) if gain > target else gain
        v = x * gain if math.isfinite(x) else math.nan
        lo, hi = max(-amplitude, last - slew), min(amplitude, last + slew)
        if not math.isfinite(v):
            v, clamped = min(max(last, lo), hi), clamped + 1
        elif not lo <= v <= hi:
            v, clamped = min(max(v, lo), hi), clamped + 1
        last = v
        counts.append(int(min(max(np.rint(v / lsb), -COUNT_MAX), COUNT_MAX)))
    return counts, clamped, gain, last


@pytest.mark.parametrize("seed", range(6))
def test_stage_equals_its_contract_sample_by_sample(seed):
    rng = np.random.default_rng(seed)
    amplitude, slew, lsb = 0.8, rng.choice([0.05, 0.5, 5.0]), 1e-3
    stage = OutputStage(SafetyLimits(amplitude, slew), lsb, Ramp(50, gain=float(rng.uniform())))
    gain, last = stage.ramp.gain, 0.0
    for block in range(40):
        if block % 10 == 0:
            stage.ramp.target = float(rng.choice([0.0, 1.0]))  # ramps in and out across blocks
        x = rng.normal(0, 0.6, int(rng.integers(0, 17)))
        x[rng.uniform(size=x.size) < 0.05] = rng.choice([np.nan, np.inf, -np.inf])
        want, want_clamped, gain, last = _oracle(x, gain, stage.ramp.target, stage.ramp.step, last,
                                                 amplitude, slew, lsb)
        got, clamped = injection_counts(x, stage)
        assert got.dtype == np.int16 and got.tolist() == want
        assert clamped == want_clamped and stage.ramp.gain == gain and stage.last == last


def test_nothing_beyond_the_limits_leaves_the_stage():
    rng = np.random.default_rng(7)
    amplitude, slew, lsb = 0.2, 0.01, 1e-3
    stage = OutputStage(SafetyLimits(amplitude, slew), lsb, Ramp(1, gain=1.0))
    x = np.concatenate([rng.normal(0, 10, 500), [np.nan, np.inf, -np.inf, 1e308]])
    counts, clamped = injection_counts(x, stage)
    v = counts * lsb
    assert np.abs(v).max() <= amplitude + lsb / 2  # rounding adds at most half a count
    assert np.abs(np.diff(v, prepend=0.0)).max() <= slew + lsb
    assert clamped >= 4  # at least the four non-finite or huge values


def test_a_ramp_moves_one_step_per_sample_and_stops_at_its_target():
    stage = OutputStage(SafetyLimits(10.0, 10.0), 1e-3, Ramp(4, gain=0.0))
    stage.ramp.target = 1.0
    counts, _ = injection_counts(np.ones(6), stage)
    assert counts.tolist() == [250, 500, 750, 1000, 1000, 1000] and stage.ramp.settled


def test_limits_name_the_field():
    with pytest.raises(ParameterError, match="amplitude"):
        SafetyLimits(0.0, 1.0)
    with pytest.raises(ParameterError, match="slew"):
        SafetyLimits(1.0, -1.0)



def test_a_strided_or_integer_block_is_taken_as_its_values():
    stage = OutputStage(SafetyLimits(10.0, 10.0), 0.5, Ramp(1, gain=1.0))
    counts, _ = injection_counts(np.arange(12.0)[::3], stage)  # not contiguous: 0, 3, 6, 9
    assert counts.tolist() == [0, 6, 12, 18]  # value / lsb, all within the limits
    counts, _ = injection_counts(np.array([1, 2]), stage)
    assert counts.tolist() == [2, 4]

"""The compiled core of MFX-LMS (hil.algorithms.mfxlms_core) against the numpy reference, on the same input."""

import json

import numpy as np
import pytest

from firmware_sim.drive import drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.dsp import BlockStateSpace
from hil.algorithms.mfxlms import MfxLmsCompensator, process_sensitivity_system
from hil.core import ParameterError

PRESET = load_preset("graham2006")
MODEL = DriveModel.from_preset(PRESET)
INFO = drive_info(PRESET)
N = PRESET.sectors
R_MEASURED = MODEL.process_sensitivity(np.arange(1, 60) * PRESET.spin_hz)  # quasi-static (10)
RTOL, ATOL = 1e-9, 1e-15


def _pair(lookahead=16, model=MODEL, **kwargs):
    return [MfxLmsCompensator(INFO, lookahead, model, core=core, **kwargs) for core in ("numpy", "compiled")]


def _assert_same(a, b):
    assert np.allclose(a.theta, b.theta, rtol=RTOL, atol=ATOL)
    ia, ib = a.internals(), b.internals()
    for key in ("step_size", "v_h", "theta_norm"):
        assert ia.pop(key) == pytest.approx(ib.pop(key), rel=RTOL, abs=1e-18)
    assert ia == ib


class Feed:
    """Random periodic-plus-noise PES in random block sizes to both compensators; optionally the drive's
    loop closed around the reference (``pes = d - R u``, R exact), the same PES given to both."""

    def __init__(self, comps, rng, closed=False):
        self.comps, self.rng, self.k = comps, rng, 0
        self.loop = BlockStateSpace.of(process_sensitivity_system(MODEL), 40) if closed else None
        self.dac: dict[int, float] = {}

    def prime(self, k):
        out = [c.prime(k).values for c in self.comps]
        assert np.allclose(out[0], out[1], rtol=RTOL, atol=ATOL)
        self.dac.update(zip(range(k, k + out[0].size), out[0], strict=True))
        self.k = k

    def run(self, samples, noise=0.01):
        stop = self.k + samples
        while self.k < stop:
            n = min(int(self.rng.integers(1, 41)), stop - self.k)
            t = np.arange(self.k, self.k + n)
            pes = 0.02 * np.sin(2 * np.pi * 3 * t / N) + noise * self.rng.standard_normal(n)
            if self.loop:
                pes -= self.loop.step(np.array([self.dac.pop(j, 0.0) for j in t]))
            out = [c.process(self.k, pes) for c in self.comps]
            assert out[0].first_sample == out[1].first_sample
            assert np.allclose(out[0].values, out[1].values, rtol=RTOL, atol=ATOL)
            assert np.allclose(self.comps[0].last_auxiliary_error, self.comps[1].last_auxiliary_error,
                               rtol=RTOL, atol=ATOL)
            _assert_same(*self.comps)
            self.dac.update(zip(range(out[0].first_sample, out[0].first_sample + n), out[0].values, strict=True))
            self.k += n


@pytest.mark.parametrize("algorithm", ["mfxlms", "lms", "nlms"])
@pytest.mark.parametrize("model", ["exact", "measured"])
def test_compiled_core_equals_reference_on_random_input_and_after_restore(algorithm, model):
    rng = np.random.default_rng(7)
    kwargs = {"harmonics": "1-59", "algorithm": algorithm, "model": MODEL if model == "exact" else R_MEASURED,
              "step_weights": np.linspace(0.3, 1.0, 59), "update_block": int(rng.integers(5, 41))}
    feed = Feed(_pair(lookahead=int(rng.integers(0, 50)), **kwargs), rng)
    feed.prime(0)
    feed.run(3 * N + 17)
    states = [json.loads(json.dumps(c.snapshot())) for c in feed.comps]
    assert states[0].keys() == states[1].keys()
    twins = _pair(lookahead=23, **kwargs)  # restored mid-run, each core from the other's snapshot
    twins[0].restore(states[1])
    twins[1].restore(states[0])
    restored = Feed(twins, rng)
    restored.prime(feed.k + 5)
    restored.run(2 * N)


def test_compiled_core_equals_reference_through_the_step_size_law_freeze_and_a_gap():
    # v_d between the quiet and the loud PES power: the law adapts, freezes and restarts; frozen by hand; a gap
    feed = Feed(_pair(harmonics="1-59", model=R_MEASURED, v_d=1e-3, band=0.5, mu_ub=2e-4), np.random.default_rng(3))
    feed.prime(0)
    adapting = []
    for noise in (0.05, 0.01, 0.06):
        for _ in range(2):
            feed.run(N, noise)
            adapting.append(feed.comps[0].adapting)
    assert True in adapting and False in adapting
    for c in feed.comps:
        c.freeze()
    feed.run(N)
    for c in feed.comps:
        c.freeze(False)
    feed.k += 3
    feed.run(N)


def test_compiled_core_equals_reference_on_the_guard_fault():
    # the model's R with the wrong sign, loop closed: the guard trips and freezes both on the same sample
    feed = Feed(_pair(harmonics="1-59", model=-R_MEASURED, lookahead=8), np.random.default_rng(5), closed=True)
    feed.prime(0)
    for _ in range(40):
        feed.run(N, 0.001)
        if feed.comps[0].fault:
            break
    assert feed.comps[0].fault and feed.comps[0].fault == feed.comps[1].fault
    feed.run(N)


def test_compiled_core_equals_reference_while_identifying():
    comps = _pair(harmonics="1-59", identification=True, id_init_revolutions=2, id_probe=5e-4, id_revolutions=4)
    feed = Feed(comps, np.random.default_rng(11), closed=True)
    feed.prime(0)
    feed.run(6 * N)
    assert np.allclose(comps[0].plant_estimate(), comps[1].plant_estimate(), rtol=RTOL)


@pytest.mark.parametrize("lookahead", [0, 130])
def test_compiled_core_equals_reference_without_and_beyond_a_revolution_of_lookahead(lookahead):
    """L = 0 (prime emits nothing: an empty regressor block) and L > N (130 > 120: emitted blocks wrap)."""
    comps = _pair(lookahead=lookahead)
    feed = Feed(comps, np.random.default_rng(5), closed=True)
    feed.prime(0)
    feed.run(4 * N)


def test_core_option():
    assert MfxLmsCompensator(INFO, 16, MODEL).core == "compiled"
    assert MfxLmsCompensator(INFO, 16, MODEL, algorithm="rls").core == "numpy"
    for kwargs in ({"core": "fortran"}, {"core": "compiled", "algorithm": "rls"}):
        with pytest.raises(ParameterError) as err:
            MfxLmsCompensator(INFO, 16, MODEL, **kwargs)
        assert err.value.field == "core"

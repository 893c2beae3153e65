"""The supervisor's divergence guard (hil.runtime.supervisor), on a stand-in service: the numbers are the
guard's own rule (states.Guard: 3 RMS of a revolution against factor x the baseline's)."""

from types import SimpleNamespace

import numpy as np

from firmware_sim.drive import drive_info
from firmware_sim.preset import load_preset
from hil.algorithms.commissioning import Commissioning
from hil.algorithms.stats import three_sigma_pct
from hil.runtime.supervisor import Supervisor


class _Service(SimpleNamespace):
    def __init__(self, state: str):
        super().__init__(state=state, status=SimpleNamespace(revolution=8, method="arc"), faults=[])

    def fault(self, why: str) -> None:
        self.faults.append(why)


class _Method:
    def snapshot(self) -> dict:
        return {"theta": [0.0]}

    def internals(self) -> dict:
        return {}


def _guarded(baseline_pes: np.ndarray) -> tuple[Supervisor, _Service]:
    svc = _Service("idle")
    sup = Supervisor(svc)
    for _ in range(40):
        sup.divergence(baseline_pes, None)  # idle: the baseline is tracked
    svc.state = "adapting"
    return sup, svc


def test_a_railed_pes_is_divergence_though_it_has_no_spread():
    rng = np.random.default_rng(1)
    baseline = 0.02 * rng.standard_normal(120)
    sup, svc = _guarded(baseline)
    assert abs(sup.guard.baseline - 3 * np.sqrt(np.mean(baseline ** 2))) < 1e-12  # a constant level: itself
    railed = np.full(120, 2047 / 4096)  # a loop driven unstable: the PES held at the ADC's full scale
    assert three_sigma_pct(railed) == 0.0  # what a 3-sigma guard would have seen
    sup.divergence(railed, _Method())
    assert len(svc.faults) == 1 and svc.faults[0].startswith("divergence: PES 3 RMS 149.93 %")  # 3 x 2047/4096


def test_pes_at_the_baseline_is_not_divergence_and_keeps_good_parameters():
    rng = np.random.default_rng(2)
    sup, svc = _guarded(0.02 * rng.standard_normal(120))
    sup.divergence(0.015 * rng.standard_normal(120), _Method())  # better than the baseline
    assert svc.faults == [] and sup.guard.good == {"theta": [0.0]}
    sup.divergence(0.02 * 2.4 * rng.standard_normal(120) * 0.9, _Method())  # within factor 2.5
    assert svc.faults == []


class _Loop(SimpleNamespace):
    pass


class _LinkService(_Service):
    """Enough of a service for the supervisor's link side: its counters, policy, transitions and alarms."""

    def __init__(self, compensator):
        super().__init__("adapting")
        from hil.runtime.states import FaultPolicy

        self.policy = FaultPolicy()
        self.info = SimpleNamespace(sectors=100)
        self.loop = _Loop(counters=SimpleNamespace(drive_status={"drive_late": 0}), compensator=compensator)
        self.transition, self.commissioning, self.ramps, self.alarms = None, None, [], []

    def ramp_to(self, t) -> None:
        self.ramps.append(t)

    def set_state(self, state: str, alarm: str | None = None) -> None:
        self.state, self.alarms = state, self.alarms + [alarm]

    def emit(self, kind: str, msg: dict) -> None:
        self.alarms.append(msg)


class _Feedback(_Method):
    feedback = True

    def restore(self, state: dict) -> None:
        self.restored = state


def _revolutions(sup, svc, late_per_revolution):
    for late in late_per_revolution:
        svc.loop.counters.drive_status["drive_late"] += late
        sup.punctuality()


def test_a_feedback_method_with_late_injections_is_ramped_out_and_back_in():
    """FaultPolicy: more than late_fraction (1 %) of a revolution's 100 samples late ramps it out; back in after
    status_revolutions (8) revolutions with none late, restored from its snapshot."""
    comp = _Feedback()
    svc = _LinkService(comp)
    sup = Supervisor(svc)
    _revolutions(sup, svc, [0, 1, 0])  # one late sample: within 1 %
    assert sup.link_state == "up" and svc.ramps == []
    _revolutions(sup, svc, [5])
    assert sup.link_state == "late" and svc.state == "fault" and "5 injection samples late" in svc.alarms[-1]
    assert svc.ramps[-1].compensator is None  # ramped to zero
    _revolutions(sup, svc, [0] * 7 + [2] + [0] * 7)  # a late sample restarts the count
    assert sup.link_state == "late"
    _revolutions(sup, svc, [0])
    assert sup.link_state == "up" and svc.ramps[-1].compensator is comp and comp.restored == {"theta": [0.0]}


def test_late_injections_of_a_feedforward_method_are_left_to_the_data_quality_freeze():
    svc = _LinkService(_Method())  # feedback False: an ILC table or MFX-LMS regressor does not answer the PES
    sup = Supervisor(svc)
    _revolutions(sup, svc, [50, 50])
    assert sup.link_state == "up" and svc.ramps == []


class _Commissioning(_Service):
    """A service commissioning with ``plan``: records what a link recovery ramps to."""

    def __init__(self, plan):
        super().__init__("commissioning")
        self.status.alarm = None
        self.transition, self.commissioning, self.ramps = None, plan, []
        self.loop = SimpleNamespace(compensator=plan.step)

    def set_state(self, state: str, alarm: str | None = None) -> None:
        self.state, self.status.alarm = state, alarm

    def emit(self, *args) -> None:
        pass

    def ramp_to(self, t) -> None:
        self.ramps.append(t)


def test_a_link_fault_while_commissioning_runs_its_measurement_again_or_stays_at_zero_while_it_fits():
    # before, the supervisor resumed only a method: commissioning came back at zero injection with its
    # measurement never fed again, and stalled until its drive-time budget ran out
    info = drive_info(load_preset("graham2006"))
    plan = Commissioning(info, info.sectors)
    svc = _Commissioning(plan)
    sup = Supervisor(svc)
    restarted = []
    plan.step.restore = restarted.append  # what recovery asks of the step
    sup.lost("test fault")
    assert svc.state == "fault"
    sup.recovered()
    t = svc.ramps[-1]
    assert (t.compensator, t.state, t.method) == (plan.step, "commissioning", "commission") and restarted == [{}]
    svc.state, plan.stage = "commissioning", "fit"  # every measurement in: the model is being fitted
    sup.lost("test fault")
    sup.recovered()
    t = svc.ramps[-1]
    assert (t.compensator, t.state) == (None, "commissioning") and restarted == [{}]

"""Faults and safety: one test per fault class, each bounded (lockstep drives, short runs, its own timeouts).

The rows are ``hil.bench.faults``'s (the bench runs them all, longer); every drive and ``hil run``
process is started here and ended by its id. Asserts are on outcomes (counts, samples, revolutions, the
alarm that detected a fault); where a time is asserted it is a generous bound (>= 1 s of allowance: this
shared 2-core machine stalls processes for 100+ ms), and detection times are the bench's figures.
"""

import numpy as np
import pytest

from firmware_sim.fault_proxy import DOWN, UP, FaultProxy, LinkFaults
from hil.algorithms.base import Injection, ZeroInjection
from hil.bench import faults
from hil.bench.faults.common import _address as address
from hil.bench.harness import drive_process
from hil.core import Channel, ParameterError

N = 120  # graham2006 sectors
LOOKAHEAD_BATCHES = 5 * N // 5  # the link rows' look-ahead: 5 revolutions of 5-sample batches


@pytest.fixture(scope="module")
def reference_drive():
    """A drive that only ever sees zero injection: its PES is the in-process reference, sample by sample."""
    with drive_process(faults.PRESET, seed=faults.SEED, extra=faults.DRIVE_EXTRA) as (_, url):
        yield url, faults.Reference()


@pytest.fixture(scope="module")
def drive():
    with drive_process(faults.PRESET, seed=faults.SEED, extra=faults.DRIVE_EXTRA) as (_, url):
        yield url


@pytest.fixture(scope="module")
def realtime_drive():
    with drive_process(faults.PRESET, mode="realtime", seed=faults.SEED, extra=faults.DRIVE_EXTRA) as (_, url):
        yield url


def test_fault_parameters_are_checked():
    with pytest.raises(ParameterError, match="loss"):
        LinkFaults(loss=1.5)
    with pytest.raises(ParameterError, match="stall_ms"):
        LinkFaults(stall_ms=(20.0, 1.0))
    with pytest.raises(ParameterError, match="burst"):
        LinkFaults.from_dict({"burst": 0.1})


@pytest.mark.slow
def test_proxy_without_faults_is_transparent(reference_drive):
    url, ref = reference_drive
    row = faults.link_row(url, "loss", rate=0.0, revolutions=100, reference=ref)
    # every batch arrives once, in place, bit for bit the in-process drive's (independent computation);
    # the span starts after the first block handed on, which holds up to the look-ahead (5 revolutions)
    # and the batches in flight with it
    assert row["placed"] == row["span"] >= (100 - 6) * N // 5
    assert row["lost"] == row["dropped"] == row["misplaced"] == 0


@pytest.mark.parametrize("kind", ["loss", "duplicate", "reorder"])
@pytest.mark.slow
def test_lost_duplicated_reordered_pes_is_counted_and_never_misplaced(reference_drive, kind):
    url, ref = reference_drive
    row = faults.link_row(url, kind, rate=0.02, revolutions=150, reference=ref)
    assert row["injected"] > 20  # ~2 % of 3600 batches
    assert row["misplaced"] == 0  # every accepted batch sits at its true sample index
    assert row["placed"] + row["lost"] == row["span"]  # each batch of the stream placed or counted lost
    # faults on batches after the run's last one (up to the look-ahead ahead) are never seen; a PES
    # batch overtaken by DRIVE_STATUS (1 batch in 24) is reordered without consequence
    unseen = 0.05 * LOOKAHEAD_BATCHES + 3 + (0.1 * row["injected"] if kind == "reorder" else 0)
    assert 0 <= row["injected"] - row["detected"] <= unseen


@pytest.mark.parametrize("kind", ["corrupt_seq", "corrupt_length", "corrupt_id"])
@pytest.mark.slow
def test_corrupted_pes_frames_are_rejected(reference_drive, kind):
    url, ref = reference_drive
    row = faults.link_row(url, kind, rate=0.02, revolutions=150, reference=ref)
    assert row["injected"] > 20 and row["placed"] + row["lost"] == row["span"]
    if kind == "corrupt_seq":
        # a contradicted counter also costs the batches waiting behind it: 7.7 % more dropped than corrupted
        # over 4e5 simulated batches at 2 % (tests/test_reassembly.py's stream); 15 % bounds it here
        assert -0.15 * row["injected"] <= row["injected"] - row["detected"] <= 0.05 * LOOKAHEAD_BATCHES + 3
        # two corrupted counters in a row that agree may pass: 8e-5 of batches, ~0.3 expected in 3600
        assert row["misplaced"] <= 2
    else:
        assert 0 <= row["injected"] - row["detected"] <= 0.05 * LOOKAHEAD_BATCHES + 3
        assert row["misplaced"] == 0 and sum(row["rejected"].values()) == row["detected"]


@pytest.mark.slow
def test_pes_latency_spikes_lose_nothing_in_lockstep(reference_drive):
    url, ref = reference_drive
    row = faults.link_row(url, "stall", rate=0.02, revolutions=100, reference=ref)
    assert row["injected"] > 20 and row["lost"] == row["misplaced"] == 0 and row["placed"] == row["span"]
    # stalls are 1-20 ms (uniform), counted when a PES gap exceeds 2.4 ms (4 batch periods): ~93 % of them,
    # fewer when two stalls overlap. The host's own stalls add gaps (any number: not asserted), they never
    # hide one; a threshold at the batch period would count thousands of gaps (span ~2400 batches)
    assert 0.6 * row["injected"] <= row["detected"] <= row["injected"] + 0.05 * row["span"]


@pytest.mark.slow
def test_adaptation_is_frozen_while_pes_is_lost_then_learning_goes_on(drive):
    row = faults.pes_quality_row(drive, rate=0.02, revolutions=40)
    assert row["detected"] > 0 and row["frozen_revolutions"] > 0
    assert row["unfrozen_while_bad"] == 0  # never adapting within a revolution of a lost batch
    assert row["recovered"]  # two more ILC updates once the link is clean


@pytest.mark.slow
def test_injection_faults_on_a_realtime_drive_are_reported_and_stay_safe(realtime_drive):
    kinds = ("loss", "duplicate", "reorder", "corrupt_length", "corrupt_id", "stall")
    row = faults.upstream_row(realtime_drive, kinds, rate=0.01, seconds=2.0)
    assert row["injected"] > 30
    assert row["drive_lost"] > 0 and row["drive_late"] > 0  # the drive's DRIVE_STATUS counts reach us
    assert row["drive_rejected_revolutions"] > 0  # ... and its flag for frames it rejected
    assert row["frozen_revolutions"] > 0  # ... and freeze the adaptation
    assert row["unsafe"] == 0 and row["state"] == "learning"
    # no link fault comes from the injection faults; a host that stalls the real-time drive past the 0.5 s
    # watchdog of these runs can add some (4 in one suite run beside a CPU-bound job, 2026-12-17): each must
    # have been a timing fault, recovered from (the row waits, at most RECOVERY_S, for a late one to be; one
    # tripped in the last 0.5 s of a loaded CI run, session 6, and the row caught the service still in 'fault')
    assert row["link_faults_unrecovered"] == 0, row["link_fault_alarms"]
    assert all("no PES" in a or "no longer engaged" in a or "DRIVE_STATUS" in a for a in row["link_fault_alarms"]), \
        row["link_fault_alarms"]


@pytest.mark.slow
def test_severed_connection_is_detected_and_learning_resumes(drive):
    row = faults.sever_row(drive)
    assert row["alarm"].startswith("no PES") or row["alarm"].startswith("bus error")
    # detected by the PES timeout (0.5 s) or at the socket's close: bounded, with 2 s allowed for host stalls
    assert row["detection_s"] < faults.POLICY.timeout_s + 2.0
    assert row["recovered"] and row["reconnections"] == 1 and row["data_lost"] == 0


@pytest.mark.slow
def test_lost_compensator_heartbeat_trips_the_drive_watchdog_and_is_seen(drive):
    row = faults.heartbeat_row(drive, UP)
    assert "WATCHDOG" in row["alarm"]
    # the drive trips 8 revolutions (+ the look-ahead) after the last heartbeat (firmware_sim.node)
    assert row["detection_revolutions"] <= 8 + 2
    assert row["recovered"] and row["data_lost"] == 0


@pytest.mark.slow
def test_lost_drive_heartbeat_ramps_the_injection_to_zero_and_back(drive):
    row = faults.heartbeat_row(drive, DOWN)
    assert "DRIVE_STATUS" in row["alarm"] and row["detection_revolutions"] in (8, 9)  # FaultPolicy: 8
    assert row["ramped_to_zero"] and row["recovered"] and row["data_lost"] == 0


@pytest.mark.slow
def test_stalled_compensator_is_ramped_out_by_the_drive_and_reengages(drive):
    row = faults.compensator_stall_row(drive)
    # detected from the drive's own DRIVE_STATUS (its WATCHDOG state), not from a timeout of ours
    assert row["detected"] >= 1 and "WATCHDOG" in row["alarm"]
    assert row["recovered"] and row["data_lost"] == 0


@pytest.mark.parametrize("trigger", ["silence", "heartbeat"])
@pytest.mark.slow
def test_drive_watchdog_ramps_the_injection_to_zero_in_one_revolution(trigger):
    # heartbeat: a silence watchdog far away, or a host stall of 50 ms while the node computes its queued 12
    # revolutions trips that one first (it did once beside a CI run and a CPU-bound job)
    row = faults.watchdog_row(trigger, watchdog_s=0.05 if trigger == "silence" else 60.0, heartbeat_revolutions=2)
    assert row["detected"] and row["recovered"]  # WATCHDOG state, disengaged, injection at zero
    assert row["ramp_samples"] == N - 1 and row["ramp_linear"]  # v (1 - j/N), j = 1..N-1, then 0
    if trigger == "silence":
        # tripped at exactly 2 N samples, never before its 50 ms (a stall can only make it later)
        assert row["trip_sample"] == 2 * N and 0.05 <= row["detection_s"]
    else:  # no heartbeat for 2 N + L samples; the node checks between its passes of at most 64 batches
        assert row["heartbeat_samples"] < row["trip_sample"] <= row["heartbeat_samples"] + 64 * 5 + N
    applied = row["applied"]
    assert np.all(applied[row["trip_sample"] + N:] == 0)


@pytest.mark.slow
def test_drive_killed_and_restarted_mid_learning_resumes_without_relearning():
    row = faults.drive_restart_row()
    assert row["recovered"] and row["data_lost"] == 0
    # the restored table still cancels the (same, written-in) RRO at once
    assert row["rro_after_pct"] < 2 * row["rro_before_pct"] + 0.5


@pytest.mark.slow
def test_compensator_killed_and_restarted_with_its_state_dir_resumes(drive, tmp_path):
    row = faults.compensator_kill_row(drive, tmp_path, seconds=1.5)
    assert row["saved_iteration"] >= 10  # autosaved while learning, before the SIGKILL
    assert row["restored_iteration"] >= row["saved_iteration"] and row["recovered"]  # no identification again
    assert row["recordings_readable"] == 2 and row["killed_run_samples"] > 0 and row["data_lost"] == 0


@pytest.mark.slow
def test_divergence_guard_stops_adaptation_restores_last_good_and_alarms(drive, tmp_path):
    row = faults.divergence_row(drive, tmp_path)
    assert row["alarm"].startswith("divergence") and row["state"] == "fault"
    assert row["adaptation_stopped"] and row["divergence_reverted"] == 1
    assert row["restored_distance"] < 0.5 * row["diverged_distance"]


@pytest.mark.slow
def test_no_nan_or_out_of_range_injection_reaches_the_drive(drive):
    row = faults.hostile_row(drive, revolutions=30)
    assert row["injected"] > 100 and row["detected"] > row["injected"]  # cut by amplitude, NaN, slew
    assert row["wire_frames"] > 100 and row["unsafe"] == 0 and row["drive_clamped"] == 0


@pytest.mark.slow
def test_proxy_severs_at_the_chosen_time_and_serves_again(drive):
    import time

    from hil.protocol.link import Link
    from hil.runtime.loop import CompensatorLoop, LinkFault

    with FaultProxy(address(drive), sever_after_s=0.3) as px:
        t0 = time.perf_counter()
        with Link.open(px.url) as link:
            loop = CompensatorLoop(link, timeout_s=0.3)
            loop.engage(ZeroInjection(loop.info, loop.lookahead))
            with pytest.raises(LinkFault):
                loop.run(lambda k, p: False, seconds=5)
            # severed once, 0.3 s after connecting (never before), and detected: LinkFault within the 5 s run
            assert px.severed == 1 and 0.3 <= time.perf_counter() - t0
        with Link.open(px.url) as link:  # a new connection is served
            assert CompensatorLoop(link).info.preset == faults.PRESET


class _FailsAfter(ZeroInjection):
    """A REF sine table at the first harmonic (a quarter of full scale: PES answers it through the small S
    there) that raises once it has seen ``samples`` of PES."""

    name = "fails"

    def __init__(self, info, lookahead, samples):
        super().__init__(info, lookahead, Channel.REF)
        self.samples, self.seen = samples, 0
        self.table = 0.25 * info.full_scale(Channel.REF) * np.sin(2 * np.pi * np.arange(info.sectors) / info.sectors)

    def process(self, first_sample, pes):
        self.seen += len(pes)
        if self.seen > self.samples:
            raise RuntimeError("boom")
        j = first_sample + self.lookahead + np.arange(len(pes))
        return Injection(Channel.REF, first_sample + self.lookahead, self.table[j % self.info.sectors])


@pytest.mark.slow
def test_a_method_that_raises_is_replayed_then_ramped_out_and_the_service_says_why(drive):
    # the compensator's exception must not reach the operator as a traceback nor the drive as a step:
    # its last revolution is repeated (Replay) while the service ramps it to zero, in state fault
    with faults.running_service(drive) as svc:
        svc.run(seconds=20, until=lambda s: len(s.history) >= 4)
        sent = []
        comp = _FailsAfter(svc.info, svc.loop.lookahead, 30 * N)
        svc.start(comp, "fails")
        svc.run(seconds=30, until=lambda s: s.loop.compensator is comp and s.loop.ramp.settled)
        svc.loop.on_injection = lambda first, channel, values: sent.append(np.asarray(values))
        svc.run(seconds=30, until=lambda s: s.state == "fault" and s.loop.ramp.gain == 0.0 and s.transition is None)
        assert svc.state == "fault" and "method failed: fails: RuntimeError: boom" in svc.status.alarm
        assert isinstance(svc.loop.compensator, ZeroInjection)
        held = len(svc.history)
        svc.run(seconds=20, until=lambda s: len(s.history) >= held + 2)
    x = np.concatenate(sent)
    lsb = svc.info.lsb(Channel.REF)
    step = 2 * np.pi / N * 0.25 * svc.info.full_scale(Channel.REF)  # the sine's own largest step per sample
    assert np.max(np.abs(np.diff(x))) <= step + 2 * lsb  # no step where the method failed, nor after
    assert np.all(x[-N:] == 0)  # ramped out to zero and held

"""Commissioning, the drive model file and designing from it (issue: commission any drive from measurement)."""

import json
from dataclasses import replace

import control
import numpy as np
import pytest

from firmware_sim.drive import EmulatedDrive, drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms import registry
from hil.algorithms.commissioning import Budget, Commissioning, CommissioningError
from hil.algorithms.mfxlms import HarmonicGroup, MfxLmsCompensator
from hil.core import Channel, ParameterError
from hil.model.drive_model import DriveModelFile, ModelFileError
from hil.model.rational import zpk_of_state_space
from hil.model.response import FrequencyResponse, all_harmonics


def _model(preset: str = "graham2006", name: str = "unknown-drive") -> DriveModelFile:
    """A model file from the emulator's exact loop (an independent computation of what commissioning measures),
    for a drive whose name matches no preset."""
    p = load_preset(preset)
    m = DriveModel.from_preset(p)
    info = replace(drive_info(p), preset=name)
    n, fs = p.sectors, p.fs_hz
    h = all_harmonics(n)
    f = h * fs / n
    u = np.full(h.size, 0.02)
    s_meas = FrequencyResponse(h, m.sensitivity(f), n, fs, Channel.REF, u, u, u, 64)
    r_meas = FrequencyResponse(h, m.process_sensitivity(f), n, fs, Channel.DAC, u, u, u, 64)
    rng = np.random.default_rng(0)
    rro = 0.05 * np.cos(2 * np.pi * np.arange(n) / n) + 0.01 * np.sin(2 * np.pi * 5 * np.arange(n) / n)
    return DriveModelFile(
        info=info, rro=rro, baseline_pes_3sigma=0.11, floor_3sigma=0.056,
        rro_line_noise=np.full(n // 2 + 1, 1e-4) + 1e-6 * rng.random(n // 2 + 1), s_measured=s_meas,
        r_measured=r_meas, s_grid=None, r_grid=None,
        s_model=zpk_of_state_space(control.feedback(control.ss([[0.0]], [[0.0]], [[0.0]], [[1.0]], 1 / fs),
                                                    m.plant * m.controller)),
        r_model=zpk_of_state_space(control.feedback(m.plant, m.controller)),
        commissioning={"baseline_revolutions": 256, "seconds": 12.5})


def test_model_file_round_trip_readable_with_numpy_alone(tmp_path):
    model = _model()
    path = model.save(tmp_path / "d0.model.npz")
    with np.load(path, allow_pickle=False) as f:  # numpy alone
        meta = json.loads(str(f["meta"]))
        np.testing.assert_array_equal(f["rro"], model.rro)
        np.testing.assert_allclose(f["r_re"] + 1j * f["r_im"], model.r_measured.values)
    assert meta["version"] == 1 and meta["info"]["preset"] == "unknown-drive"
    back = DriveModelFile.load(path, model.info)
    f = np.array([100.0, 1000.0, 3000.0])
    np.testing.assert_allclose(back.process_sensitivity(f), model.process_sensitivity(f), rtol=1e-12)
    np.testing.assert_allclose(back.sensitivity(f), model.sensitivity(f), rtol=1e-12)
    # the fitted paths agree with the exact loop they came from (python-control's own frequency response)
    exact = DriveModel.from_preset(load_preset("graham2006"))
    np.testing.assert_allclose(back.process_sensitivity(f), exact.process_sensitivity(f), rtol=1e-6)
    assert [tmp for tmp in tmp_path.iterdir() if tmp.suffix == ".tmp"] == []  # atomic: no temporary left


def test_model_file_refuses_another_drive_and_corrupt_files(tmp_path):
    model = _model()
    path = model.save(tmp_path / "d0.model.npz")
    other = replace(model.info, sectors=model.info.sectors + 2)
    with pytest.raises(ModelFileError, match="sectors"):
        DriveModelFile.load(path, other)
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelFileError, match="cut.npz"):
        DriveModelFile.load(truncated)
    garbage = tmp_path / "junk.npz"
    garbage.write_bytes(b"not a model at all")
    with pytest.raises(ModelFileError, match="junk.npz"):
        DriveModelFile.load(garbage)
    with pytest.raises(ModelFileError, match="no such"):
        DriveModelFile.load(tmp_path / "missing.npz")


@pytest.mark.parametrize("method", ["mfxlms", "arc"])
def test_methods_run_on_a_drive_matching_no_preset(method):
    """Designed from the model file alone: the drive's name (unknown-drive) is never looked up."""
    model = _model()
    info = model.info
    lookahead = 5 if method == "arc" else info.sectors
    with pytest.raises(ParameterError, match="commission"):
        registry.build(method, info, lookahead, {}, None)
    comp = registry.build(method, info, lookahead, {}, model)
    first = comp.prime(0)
    out = comp.process(0, np.zeros(40))
    assert first.values.size == lookahead and out.values.size == 40 and np.all(np.isfinite(out.values))
    if method == "mfxlms":
        # the harmonics the baseline's RRO shows (1 and 5, the synthetic table), V^d from the floor
        assert comp.harmonics.tolist() == [1, 5]
        assert comp.v_d == pytest.approx((0.95 * 0.056 / 3) ** 2)
    else:
        m = comp.internals()
        assert m["worst_phase_margin_deg"] > 29.5 and m["worst_gain_margin_db"] > 1.48


def test_arc_design_below_its_margin_floor_is_refused_with_the_margins():
    model = _model()
    with pytest.raises(ParameterError, match="margins") as err:
        registry.build("arc", model.info, 5, {"margin_floor": [1.48, 89.0]}, model)
    assert "phase_margin_deg" in str(err.value)


def test_mfxlms_identification_applied_when_it_stops_at_the_initialisation_period():
    """id_revolutions == id_init_revolutions (allowed): the identified model is applied, waiting groups start."""
    p = load_preset("graham2006")
    m = DriveModel.from_preset(p)
    info = drive_info(p)
    comp = MfxLmsCompensator(info, info.sectors, m, harmonics="1-10", identification=True, id_init_revolutions=3,
                             id_revolutions=3, id_probe=1e-3, groups=[HarmonicGroup("1-10", 0, True)])
    comp.prime(0)
    n = info.sectors
    rng = np.random.default_rng(1)
    for r in range(4):
        comp.process(r * n, 1e-3 * rng.standard_normal(n))
    assert comp.internals()["active_harmonics"] == 10
    assert not comp.identifying


def _run_plan(plan: Commissioning, respond, revolutions: int) -> None:
    """Feed a plan revolution by revolution from ``respond(injection) -> pes`` (an offline drive)."""
    n = plan.info.sectors
    for r in range(revolutions):
        if plan.finished:
            return
        inj = plan.step.process(r * n, respond(r))
        assert np.all(np.abs(inj.values) <= plan.info.full_scale(plan.step.channel))
        why = plan.revolution(respond(r))
        if why:
            plan.abort(why)
        plan.advance()
        if plan.fitting:
            plan.fit()


def test_commissioning_refuses_a_drive_whose_pes_is_pure_noise():
    info = replace(drive_info(load_preset("graham2006")), preset="deaf")
    plan = Commissioning(info, info.sectors, Budget(baseline_revolutions=32, seconds=60))
    rng = np.random.default_rng(3)
    _run_plan(plan, lambda r: 0.02 * rng.standard_normal(info.sectors), 4000)
    assert plan.finished and "did not respond" in plan.error


@pytest.mark.parametrize("kwargs, field", [({"pes_3sigma_ratio": 1.0}, "pes_3sigma_ratio"),
                                           ({"pes_abs_max_track": 0.0}, "pes_abs_max_track"),
                                           ({"seconds": -1}, "seconds"),
                                           ({"baseline_revolutions": 4}, "baseline_revolutions")])
def test_budget_bad_values_name_the_field(kwargs, field):
    with pytest.raises(ParameterError, match=field):
        Budget(**kwargs)


def test_excitation_amplitude_beyond_the_injection_limit_is_refused():
    info = drive_info(load_preset("graham2006"))
    with pytest.raises(ParameterError, match="amplitude"):
        Commissioning(info, info.sectors, amplitude=1.5)


def drive_plan(preset: str, until: str, seed: int = 1,
               start_revolution: int = 0) -> tuple[Commissioning, list[tuple[str, float]]]:
    """Run a plan against an in-process emulated drive (look-ahead one revolution), from
    ``start_revolution`` of the drive, until its stage is ``until`` (or it finishes); returns the plan
    and (stage, peak of the step's excitation) per step."""
    drive = EmulatedDrive(load_preset(preset), seed=seed)
    info, n = drive.info, drive.info.sectors
    drive.run(start_revolution * n)
    plan = Commissioning(info, n)
    pending: dict[int, float] = {}

    def take(inj) -> None:
        pending.update((inj.first_sample + j, float(v)) for j, v in enumerate(inj.values))

    take(plan.step.prime(0))
    steps, k = [(plan.stage, 0.0)], 0
    while not plan.finished and plan.stage != until:
        values = np.array([pending.pop(k + j, 0.0) for j in range(n)])
        pes = drive.run(n, plan.step.channel, values)
        why = plan.revolution(pes)
        if why:
            plan.abort(why)
            break
        take(plan.step.process(k, pes))
        k += n
        if plan.advance():
            if plan.fitting:
                if until == "fit":
                    break
                plan.fit()
            if not plan.finished:
                take(plan.step.prime(k))
                steps.append((plan.stage, float(np.max(np.abs(getattr(plan.step, "excitation", np.zeros(1)))))))
    return plan, steps


def test_the_model_is_fitted_by_its_own_call_and_the_wait_for_it_costs_no_budget():
    # the fit takes seconds of CPU on a drive of many sectors (10 s on untuned-b): the runtime calls fit()
    # off its loop and keeps serving the drive, whose revolutions meanwhile are not commissioning's
    plan, steps = drive_plan("graham2006", "fit")
    assert plan.fitting and not plan.finished and not plan.advance(), (plan.error, steps)
    with pytest.raises(CommissioningError, match="not finished"):
        plan.result()
    samples = plan.samples
    n = plan.info.sectors
    assert plan.revolution(np.full(n, 0.9)) is None and plan.samples == samples  # |PES| past the budget: not its
    plan.fit()
    model = plan.result()
    assert not plan.fitting and model.commissioning["seconds"] == samples / plan.info.fs_hz
    with pytest.raises(CommissioningError, match="nothing to fit"):
        plan.fit()


@pytest.mark.parametrize("start_revolution", [0, 7])
def test_probes_size_an_excitation_from_any_start_revolution(start_revolution):
    # from revolution 7 (a CI run drew it over the link) the 1-LSB probe's rounding left harmonic 30 at the
    # FFT's residue; the estimate there was 2e15 x the truth and the plan refused graham2006
    plan, steps = drive_plan("graham2006", "r_harmonics", start_revolution=start_revolution)
    assert plan.error is None and plan.stage == "r_harmonics", (plan.error, steps)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["untuned-b", "shahsavari2014"])
def test_probes_grow_from_the_answer_and_keep_the_budget(preset):
    # untuned-b: one DAC LSB already moves the PES (|R| ~ 330-460 track per DAC unit at the first
    # harmonics); probes grown x8 blindly took the PES 3-sigma from 14.5 % to 63.8 % (budget 28.4 %).
    # shahsavari2014: its RRO switches at revolution 50, inside the first baseline, which is recorded again
    plan, steps = drive_plan(preset, "r_harmonics")
    assert plan.error is None and plan.stage == "r_harmonics", (plan.error, steps)
    probes = [peak for stage, peak in steps if stage == "probe_dac"]
    lsb = plan.info.lsb(Channel.DAC)
    assert probes[0] <= 2 * lsb  # the first probe: one LSB peak (rounding may add one)
    assert all(b <= 8 * a + 2 * lsb for a, b in zip(probes, probes[1:], strict=False))  # at most x PROBE_GROWTH
    limit = plan.budget.pes_3sigma_ratio * plan.baseline.pes_3sigma
    assert plan.pes_3sigma_max <= limit
    if preset == "shahsavari2014":
        assert [stage for stage, _ in steps].count("baseline") == 2


def test_a_measurement_whose_pes_was_lost_is_run_again_then_refused():
    # a link fault can leave a measurement with no complete revolution pair: the plan runs the same
    # measurement again (REDO = 2 times in all), then stops with the reason
    info = drive_info(load_preset("graham2006"))
    n = info.sectors
    plan = Commissioning(info, n, Budget(baseline_revolutions=16))
    rng = np.random.default_rng(1)
    for r in range(17):
        plan.step.process(r * n, 0.01 * rng.standard_normal(n))
        plan.revolution(0.01 * rng.standard_normal(n))
    assert plan.advance() and plan.stage == "probe_dac"
    k = 17 * n
    for attempt in range(3):
        step = plan.step
        step.prime(k)
        step.process(step.end - 1, np.zeros(1))  # only the schedule's last sample arrives
        assert step.done
        k = step.end
        assert plan.advance()
        if attempt < 2:
            assert plan.error is None and plan.step is step and step.start is None  # restarted
    assert plan.finished and "complete revolution pairs" in plan.error and "(2 times)" in plan.error


def test_a_baseline_with_a_gap_is_captured_again_not_refused():
    # PES batches lost (or a link fault) leave samples of the baseline unmeasured: the capture runs again from
    # the next boundary. Before, its NaN reached the RRO test and commissioning was refused ("non-finite values").
    info = drive_info(load_preset("graham2006"))
    n = info.sectors
    plan = Commissioning(info, n, Budget(baseline_revolutions=16))
    rng = np.random.default_rng(1)
    step = plan.step
    for r in range(17):
        pes = 0.01 * rng.standard_normal(n)
        step.process(r * n, pes if r != 5 else pes[:n // 2])  # revolution 5 loses its second half
        plan.revolution(pes)
    assert plan.advance() and plan.error is None and plan.stage == "baseline" and plan.step is step
    assert step.start is None and not step.done  # run again
    for r in range(17, 34):
        pes = 0.01 * rng.standard_normal(n)
        step.process(r * n, pes)
        plan.revolution(pes)
    assert plan.advance() and plan.error is None and plan.stage == "probe_dac"
    assert plan.baseline is not None and np.isfinite(plan.baseline.pes_3sigma)


def test_a_baseline_that_leaves_no_room_under_the_pes_budget_is_refused_naming_the_baseline():
    # a drive whose own PES at zero injection reaches 0.45 track has no room for an excitation under the
    # default 0.5 track (3/4 of it for the baseline): refused as soon as the baseline is in, saying so
    info = drive_info(load_preset("graham2006"))
    n = info.sectors
    plan = Commissioning(info, n, Budget(baseline_revolutions=16))
    rro = 0.45 * np.sin(2 * np.pi * np.arange(n) / n)
    rng = np.random.default_rng(2)
    _run_plan(plan, lambda r: rro + 1e-3 * rng.standard_normal(n), 40)
    assert plan.finished and plan.stage == "baseline"
    assert "baseline alone (zero injection) reaches |PES| 0.45" in plan.error and "0.5 track" in plan.error


def test_mfxlms_design_keeps_the_cancelling_injection_within_the_drive_limit():
    # untuned-b: flat RRO to N/2 and a small R far above the bandwidth; cancelling every line above the
    # noise would take a DAC injection beyond the drive's limit (clipped, the adaptation wound up: PES
    # 3-sigma 14 % -> 187 %). On DAC the design keeps the cheapest lines whose injection (computed
    # independently here from the model's RRO and R) peaks within INJECTION_SHARE of the full scale; the
    # REF channel (S ~ 1 there) carries every line, so the design cancels on REF
    from hil.algorithms.design import INJECTION_SHARE, affordable_harmonics, baseline_of, design_mfxlms
    from hil.algorithms.spectrum import rro_harmonics
    from hil.bench.truth import truth_model

    model = truth_model("untuned-b", seed=1, revolutions=64)
    info, n = model.info, model.info.sectors
    above_noise = rro_harmonics(baseline_of(model))
    for channel, path in ((Channel.DAC, model.process_sensitivity), (Channel.REF, model.sensitivity)):
        kept = affordable_harmonics(model, info, above_noise, channel)
        assert 0 < kept.size <= above_noise.size and set(kept) <= set(above_noise)
        spectrum = np.zeros(n // 2 + 1, dtype=complex)
        spectrum[kept] = np.fft.rfft(model.rro)[kept] / path(kept * info.fs_hz / n)
        assert np.max(np.abs(np.fft.irfft(spectrum, n))) <= INJECTION_SHARE * info.full_scale(channel)
        if channel is Channel.DAC:
            assert kept.size < above_noise.size
    design = design_mfxlms(model, info, n)
    assert design["channel"] == "REF" and design["harmonics"] == above_noise.tolist()
    assert design_mfxlms(truth_model("graham2006", seed=1, revolutions=64), info, n)["channel"] == "DAC"


def test_mfxlms_on_the_ref_channel_reaches_the_floor_where_the_dac_cannot_carry_it():
    # untuned-b with the design's defaults: on DAC (188 of 247 harmonics) the service ended at 3.76 x the
    # floor; on REF, S the secondary path, within the 1.15 x the floor of the same revolutions
    # (hil.bench.truth.floor_run: the same drive and seed with its RRO switched off)
    from hil.bench.truth import floor_run, truth_model

    p = load_preset("untuned-b")
    model = truth_model("untuned-b", seed=1, revolutions=64)
    drive = EmulatedDrive(p, seed=1)
    info, n = drive.info, drive.info.sectors
    comp = registry.build("mfxlms", info, n, {}, model)
    assert comp.channel is Channel.REF
    pending: dict[int, float] = {}

    def take(inj) -> None:
        assert inj.channel is Channel.REF
        pending.update((inj.first_sample + j, float(v)) for j, v in enumerate(inj.values))

    take(comp.prime(0))
    revs, pes = 200, []
    for r in range(revs):
        values = np.array([pending.pop(r * n + j, 0.0) for j in range(n)])
        pes.append(drive.run(n, Channel.REF, values))
        take(comp.process(r * n, pes[-1]))
    floor = np.asarray(floor_run(p, 1, 0, 0, revs)).reshape(revs, n)
    last = slice(revs - 64, revs)
    assert np.std(np.array(pes)[last]) <= 1.15 * np.std(floor[last])
    assert np.std(np.array(pes)[:16]) > 2 * np.std(floor[:16])  # it started from the RRO, not from the floor


def test_mfxlms_channel_and_identification_on_ref_are_checked():
    model = _model("graham2006")
    info = model.info
    with pytest.raises(ParameterError, match="channel"):
        MfxLmsCompensator(info, info.sectors, model, harmonics=[1, 2], channel="SPI")
    with pytest.raises(ParameterError, match="identification"):
        MfxLmsCompensator(info, info.sectors, model, harmonics=[1, 2], channel="REF", identification=True)
    comp = MfxLmsCompensator(info, info.sectors, model, harmonics=[1, 2], channel="REF")
    assert comp.channel is Channel.REF and comp._limit <= info.full_scale(Channel.REF)


def test_line_need_brings_each_pooled_line_to_the_line_error():
    # a pass adding need / line_error^2 of information at a line of standard error s: pooled by inverse
    # variance (identification.pooled, an independent computation) it lands at line_error exactly, floored
    from hil.algorithms.commissioning import LINE_ERROR, NEED_FLOOR, line_need
    from hil.algorithms.identification import NO_ESTIMATE, pooled

    h = np.arange(1, 6)
    s = np.array([np.inf, LINE_ERROR, 2 * LINE_ERROR, 20 * LINE_ERROR, 0.5 * LINE_ERROR])
    values = np.where(np.isfinite(s), 0.3 + 0.1j, 0)
    beta = np.where(np.isfinite(s), 3 * s, NO_ESTIMATE)
    prior = FrequencyResponse(h, values, 12, 1200.0, Channel.DAC, beta, beta, np.full(5, 0.01), 8)
    need = line_need(prior, h, LINE_ERROR)
    assert need == pytest.approx([1.0, NEED_FLOOR, 0.75, 1 - 1 / 400, NEED_FLOOR], rel=1e-12)
    lifted = need > NEED_FLOOR
    added = 3 * LINE_ERROR / np.sqrt(need[lifted])
    extra = FrequencyResponse(h[lifted], np.full(lifted.sum(), 0.3 + 0.1j), 12, 1200.0, Channel.DAC,
                              added, added, np.full(lifted.sum(), 0.01), 8)
    assert pooled(prior, extra).beta_hi[lifted] / 3 == pytest.approx(LINE_ERROR, rel=1e-9)
    with pytest.raises(ParameterError, match="harmonics"):
        line_need(prior, np.array([7]), LINE_ERROR)


def test_a_sized_excitation_is_scaled_up_to_its_limits_not_only_down():
    # the first guess (Schroeder phases) was only ever scaled down: untuned-c's DAC excitations went out at
    # 55 % of their |PES| room, and its R missed 1 dB. Checked here through the exact R (the emulator's)
    from hil.algorithms.commissioning import LINE_ERROR, SIZED_FRACTION, excitation_response

    plan, _ = drive_plan("untuned-c", "r_harmonics")
    assert plan.stage == "r_harmonics", plan.error
    m = DriveModel.from_preset(load_preset("untuned-c"))
    info, n = plan.info, plan.info.sectors
    h = all_harmonics(n)
    u = np.full(h.size, 0.01)
    exact = FrequencyResponse(h, m.process_sensitivity(h * info.fs_hz / n), n, info.fs_hz, Channel.DAC, u, u, u, 64)
    step = plan._sized(Channel.DAC, exact, h, n, LINE_ERROR, "first")
    pes = excitation_response(exact, step.excitation) * 1.01  # on the upper bound, as the plan checks it
    # the PES while +x_b or -x_b runs: the baseline's RRO (its period) plus or minus the excitation's, plus
    # the NRRO; its 3-sigma over the baseline's against the design ratio, as an excitation sigma
    b = plan.baseline
    rro, sigma_b = b.rro - b.rro.mean(), b.pes_3sigma / 3
    nrro_var = sigma_b ** 2 - np.var(rro)
    ratio = max(np.sqrt(np.var(rro + sign * x) + nrro_var) / sigma_b for x in pes for sign in (1, -1))
    design = 1 + SIZED_FRACTION * (plan.budget.pes_3sigma_ratio - 1)
    room = 0.75 * plan.budget.pes_abs_max_track - np.max(np.abs(plan._baseline_pes))
    over = max(np.sqrt((ratio ** 2 - 1) / (design ** 2 - 1)), np.max(np.abs(pes)) / room)
    full = plan.amplitude * info.full_scale(Channel.DAC)
    assert 0.9 <= over <= 1.0 or np.max(np.abs(step.excitation)) >= 0.99 * full, over


def test_a_step_the_runtime_restarts_is_refused_when_its_time_is_gone():
    # a link fault recovered restarts the measurement in progress (its snapshot is empty): an --all bench run
    # under load restarted untuned-b's s_grid at ~95 s and ran into the 120 s budget without saying why
    info = drive_info(load_preset("graham2006"))
    n = info.sectors
    rng = np.random.default_rng(1)

    def plan_at_probe(seconds: float) -> Commissioning:
        plan = Commissioning(info, n, Budget(baseline_revolutions=16, seconds=seconds))
        for r in range(17):
            plan.step.process(r * n, 0.01 * rng.standard_normal(n))
            plan.revolution(0.01 * rng.standard_normal(n))
        assert plan.advance() and plan.stage == "probe_dac"
        return plan

    def run_then_restart(plan: Commissioning, k: int) -> tuple[int, str | None]:
        plan.step.prime(k)
        for r in range(3):  # three revolutions of the probe's 13, then the supervisor's restore({})
            plan.step.process(k + r * n, 0.01 * rng.standard_normal(n))
            assert plan.revolution(0.01 * rng.standard_normal(n)) is None
        plan.step.restore({})
        k += 3 * n
        plan.step.process(k, 0.01 * rng.standard_normal(n))
        return k + n, plan.revolution(0.01 * rng.standard_normal(n))

    plan = plan_at_probe(25 * n / info.fs_hz)  # 25 revolutions: 4 are left at the restart, 13 needed
    _, why = run_then_restart(plan, 17 * n)
    assert why is not None and "probe_dac: restarted by a link fault" in why and "needs" in why, why
    plan, k = plan_at_probe(120.0), 17 * n
    for _ in range(2):  # REDO = 2 restarts are run again
        k, why = run_then_restart(plan, k)
        assert why is None
    _, why = run_then_restart(plan, k)
    assert why is not None and "restarted by link faults" in why, why


def test_arc_auto_design_drops_its_last_period_where_the_internal_model_cannot_be_solved(monkeypatch):
    # untuned-c's detected periods (256, 30, 11 samples) once left eq. (20) unsolved and ARC was refused for
    # it; the auto design now drops the last (highest-frequency) period and designs again. Periods an operator
    # gives stay.
    from hil.algorithms import design, registry

    tried = []

    class Design:
        def __init__(self, info, lookahead, periods=None, plant=None, learning_gain="auto", n_q=64):
            tried.append(list(periods))
            if len(periods) > 2:
                raise ParameterError("periods", periods, "a design with R_o D + kappa_o G- = 1 (residual 0.3)")

    info = drive_info(load_preset("untuned-c"))
    monkeypatch.setitem(design.DESIGNS, "arc", lambda model, info, lookahead: {"periods": [256, 30, 11]})
    monkeypatch.setattr(registry, "compensator_class", lambda method: Design)
    assert isinstance(registry.build("arc", info, 40, {}, model=object()), Design)
    assert tried == [[256, 30, 11], [256, 30]]
    with pytest.raises(ParameterError, match="residual"):
        registry.build("arc", info, 40, {"periods": [256, 30, 11]}, model=object())
    # per-period values of the operator's would not fit fewer periods: the design's own reason is reported
    tried.clear()
    with pytest.raises(ParameterError, match="residual"):
        registry.build("arc", info, 40, {"learning_gain": [0.02, 0.05, 0.05]}, model=object())
    assert tried == [[256, 30, 11]]
    tried.clear()  # other parameters of the operator's leave the fallback to it
    registry.build("arc", info, 40, {"n_q": 32}, model=object())
    assert tried == [[256, 30, 11], [256, 30]]

    class Refused(Design):  # the fewer periods refused too (by their margins): both reasons are told
        def __init__(self, info, lookahead, periods=None, plant=None, learning_gain="auto", n_q=64):
            if len(periods) > 2:
                super().__init__(info, lookahead, periods)
            raise ParameterError("margins", {"phase_margin_deg": 28.2}, "phase margin > 29.5 deg")

    monkeypatch.setattr(registry, "compensator_class", lambda method: Refused)
    with pytest.raises(ParameterError, match=r"phase margin > 29.5 deg \(designed again after periods=.*residual"):
        registry.build("arc", info, 40, {}, model=object())


def test_the_ilc_design_takes_the_operators_m_and_stop_bounds():
    # review: the design's restart bound refused an operator's larger target, and its target ignored their M
    model = _model()
    info = model.info
    f = model.floor_3sigma
    own = registry.build("ilc", info, info.sectors, {}, model=model)
    assert own.target_3sigma == pytest.approx(f * np.sqrt(1 / 8 + 0.05))  # design.RESIDUAL
    m4 = registry.build("ilc", info, info.sectors, {"m": 4}, model=model)
    assert m4.revolutions == 4 and m4.target_3sigma == pytest.approx(f * np.sqrt(1 / 4 + 0.05))
    theirs = registry.build("ilc", info, info.sectors, {"target_3sigma": 2 * f}, model=model)
    assert theirs.target_3sigma == 2 * f and theirs.restart_3sigma is None  # the compensator's: twice it
    noise_based = registry.build("ilc", info, info.sectors, {"target_3sigma": None}, model=model)
    assert noise_based.target_3sigma is None and noise_based.restart_3sigma is None


def test_lines_left_above_the_line_error_are_measured_again_with_the_time_left():
    # a channel measured early leaves time that the other's weak lines may need (a random 59 kHz drive's R ended
    # within 1.6 dB, the target 1 dB, with 40 % of the budget unused; measured again: 0.94 dB in 115 s)
    from dataclasses import replace as with_

    from hil.algorithms import commissioning as c

    plan, _ = drive_plan("graham2006", "fit")
    r = plan.responses["r_measured"]
    weak = np.zeros(r.harmonics.size, bool)
    weak[[40, 45, 50]] = True
    beta = np.where(weak, 0.2, np.minimum(r.beta_hi, 0.5 * c.N_SIGMA * c.LINE_ERROR))
    plan.responses["r_measured"] = with_(r, beta_lo=np.minimum(r.beta_lo, beta), beta_hi=beta,
                                          phi=np.where(weak, 0.0, np.minimum(r.phi, 0.05)))
    s = plan.responses["s_measured"]
    plan.responses["s_measured"] = with_(s, beta_lo=0 * s.beta_lo, beta_hi=0 * s.beta_hi, phi=0 * s.phi)
    budget = plan.budget.seconds * plan.info.fs_hz
    plan.samples = int(budget * (1 - 0.5 * c.AGAIN_SHARE))  # too little time left: the fit
    plan._again_or_fit()
    assert plan.stage == "fit"
    plan.samples = int(budget / 2)
    plan._again_or_fit()
    assert plan.stage == "again_r_harmonics" and plan.step.harmonics.tolist() == r.harmonics[weak].tolist()
    plan._again_or_fit()  # each channel once
    assert plan.stage == "fit"

    def no_pass(*args, **kwargs):
        raise CommissioningError("no DAC excitation fits the budget")

    plan._again.clear()
    plan._sized = no_pass  # a pass that cannot be sized leaves the measurement as it is: no refusal
    plan._again_or_fit()
    assert plan.stage == "fit" and plan.error is None

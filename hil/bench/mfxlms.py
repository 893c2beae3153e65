"""``hil bench mfxlms``: adaptive repetitive control by modified filtered-x LMS (Shahsavari et al. 2014).

Each uncertain plant (``plant_variation``: resonances within the preset's ±%) is
a drive in its own process, run in lockstep over the socketcand link with a
look-ahead of one revolution; the compensator uses the nominal model only. The
floor of each plant is the same drive with its repeatable content off, same
noise seed (so the same noise, revolution by revolution: the ratio to it is the
excess the compensator leaves).

Design (the designer's choices, ours; the paper's are lost with its eqs. 12-13):

- ``V^h`` over the last ``v_h_revolutions = 8`` revolutions (papers/README.md says one:
  a deviation for the lead to accept). One revolution's auxiliary-error power
  scatters by about ±20 % around the floor's (its 3-sigma by ±10 %; the PES noise
  is mostly below harmonic 20), so with one revolution the law froze at the first
  quiet revolution with the residual still at 1.2x the floor (``V^d`` at 1.1x), or,
  with ``V^d`` lowered, kept a noisy step (``V^d`` at 0.8x, ``band`` 3, 50 plants: the
  worst plant within 1.15x the floor from revolution 49 and 35 after the switch,
  against 27 and 22 with 8 revolutions).
- ``V^d = (desired x floor 3-sigma / 3)^2`` with ``desired = 0.95``, and
  ``rho = mu_ub / (band V^d)`` with ``band = 2``: ``mu = mu_ub`` above
  ``V^ub = 3 V^d``, about 0.05 ``mu_ub`` at the floor, frozen below ``V^d``.
- ``mu_ub`` = bound / 8 (the compensator's default), harmonics 1-80 from revolution 0
  and 81-190 from revolution 7 (the paper's staging), per-harmonic step weights
  :func:`~hil.algorithms.mfxlms.robust_step_weights` from the nominal model and the
  preset's resonance uncertainty.

Figures: ``revolutions_to_target`` is the first revolution from which the worst
plant's 3-sigma stays within ``TARGET`` x the plants' mean floor of the same
revolution (until the switch; ``..._after_switch`` from the switch on);
``worst_ratio_to_floor`` is the largest 3-sigma over the plant's own floor from
revolution 30 (and from 30 after the switch); ``parameters_settled_revolution``
the first from which ``theta`` of plant 0 stays within 10 % (norm) of its value
before the switch; ``improvement_pct`` compares the last 10 revolutions before the
switch (and the run's last 10) with the uncompensated drive.

LMS and NLMS (``--compare``) run with the same ``mu_ub``, weights and staging (the
same initial convergence rate) and no step-size law; RLS (eq. 20) with forgetting
1 (with 0.999 it diverged at revolution 75 on plant 0: ``P`` winds up). ``--plot DIR``
draws the paper's figures (:mod:`hil.bench.mfxlms_plots`).
"""

from __future__ import annotations

import sys

import numpy as np

from firmware_sim.drive import EmulatedDrive, drive_info
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.algorithms.mfxlms import HarmonicGroup, MfxLmsCompensator, cost_per_sample, robust_step_weights
from hil.algorithms.stats import three_sigma_pct
from hil.runtime.loop import LinkFault

from .harness import lockstep_run

TARGET = 1.15  # worst plant's 3-sigma over its floor (the target)
SETTLE = 30  # revolutions allowed to reach TARGET, from the start and from the profile switch
PARAMETER_TOLERANCE = 0.1  # parameters settled: within 10 % (norm) of their value before the switch
IDENTIFY_REVOLUTIONS = 7  # the paper's initialisation period before harmonics 81-190 (Fig. 8)


def _progress(msg: str) -> None:
    print(f"[bench mfxlms] {msg}", file=sys.stderr, flush=True)


def _groups(harmonics: str) -> list[HarmonicGroup]:
    """1-80 first, the rest 7 revolutions later (the paper's staged activation), within ``harmonics``."""
    first, last = (int(x) for x in harmonics.split("-"))
    if last <= 80 or first > 80:
        return [HarmonicGroup(harmonics, 0)]
    return [HarmonicGroup(f"{first}-80", 0), HarmonicGroup(f"81-{last}", 7)]


def _first_settled(series: np.ndarray, limit: np.ndarray, start: int, end: int) -> int | None:
    """First revolution r in [start, end) from which ``series <= limit`` holds until ``end``."""
    ok = series[start:end] <= limit[start:end]
    for r in range(ok.size):
        if ok[r:].all():
            return start + r
    return None


def _r4(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def _floors(p, plants: int, revolutions: int, seed: int) -> np.ndarray:
    """Floor PES of each plant (repeatable content off, same noise), plants x revolutions x N."""
    n = p.sectors
    return np.array([EmulatedDrive(p, seed=seed, plant_index=i, repeatable=False).run(revolutions * n)
                     .reshape(-1, n) for i in range(plants)])


def _plant_phase(p, plants: int, harmonics: np.ndarray) -> np.ndarray:
    """Phase [deg] of each plant's G against the nominal G at the harmonics (Fig. 8, before)."""
    f = harmonics * p.spin_hz
    g0 = DriveModel.from_preset(p).plant_response(f)
    return np.array([np.degrees(np.angle(DriveModel.from_preset(p, i).plant_response(f) / g0))
                     for i in range(plants)])


def bench_mfxlms(preset: str = "shahsavari2014", plants: int = 50, revolutions: int = 100,
                 harmonics: str | None = None, algorithm: str = "mfxlms", compare: tuple[str, ...] = (),
                 seed: int = 1, desired: float = 0.95, band: float = 2.0, v_h_revolutions: int = 8, identify: int = 3,
                 plot: str | None = None) -> dict:
    """Run the bench; returns the JSON-ready result (``plot``: a directory for the figures).

    ``identify`` plants (0 .. identify-1) also run the secondary-path identification
    alone for the paper's initialisation period (Fig. 8); 0 skips it.
    """
    p = load_preset(preset)
    n = p.sectors
    harmonics = harmonics or f"1-{min(190, n // 2)}"
    nominal = DriveModel.from_preset(p)
    switch = p.rro_switch_revolution if p.rro_switch is not None and p.rro_switch_revolution < revolutions else None
    floor_pes = _floors(p, plants, revolutions, seed)
    floor = np.array([[three_sigma_pct(r) for r in plant] for plant in floor_pes])  # plants x revolutions
    floor_3s = float(np.mean(floor[:, 2:]))
    v_d = (desired * floor_3s / 100 / 3) ** 2
    info = drive_info(p)
    design = MfxLmsCompensator(info, n, nominal, harmonics=harmonics)
    k = design.harmonics
    weights = robust_step_weights(nominal, k, p.spin_hz, p.plant_variation_pct) if p.plant_variation_pct else None
    mu_ub = design.mu_ub
    rho = mu_ub / (band * v_d)
    nlms_scale = MfxLmsCompensator(info, n, nominal, harmonics=harmonics, algorithm="nlms").step_scale

    def make(alg: str):
        kw = {"lms": {"mu_ub": mu_ub}, "nlms": {"mu_ub": mu_ub / nlms_scale}, "rls": {"forgetting": 1.0},
              "mfxlms": {"mu_ub": mu_ub, "rho": rho, "v_d": v_d, "v_h_revolutions": v_h_revolutions}}[alg]
        return lambda info_, la: MfxLmsCompensator(info_, la, nominal, harmonics=harmonics, groups=_groups(harmonics),
                                                   algorithm=alg, step_weights=weights if alg != "rls" else None,
                                                   **kw)

    def run(alg: str, plant: int, record: list | None) -> np.ndarray:
        def on_rev(rev, row, comp):
            if record is not None:
                it = comp.internals()
                record.append({"step_size": it["step_size"], "v_h": it["v_h"], "adapting": it["adapting"],
                               "fault": it["fault"], "theta": comp.theta.copy(),
                               "pes_3sigma_pct": three_sigma_pct(row)})

        return lockstep_run(preset, make(alg), revolutions, n, seed=seed, plant_index=plant, on_revolution=on_rev)

    base = lockstep_run(preset, lambda info_, la: ZeroInjection(info_, la), revolutions, n, seed=seed)
    base_3s = np.array([three_sigma_pct(r) for r in base])
    baseline = float(np.mean(base_3s[2:switch or revolutions]))
    _progress(f"baseline {baseline:.2f} %, floor {floor_3s:.2f} % (V^d at {desired} x floor, band {band}, "
              f"V^h over {v_h_revolutions} revolutions)")
    internals: list = []
    ours, pes0 = [], None
    for i in range(plants):
        revs = run(algorithm, i, internals if i == 0 else None)
        pes0 = revs if i == 0 else pes0
        ours.append([three_sigma_pct(r) for r in revs])
        _progress(f"plant {i}: last revolution {ours[-1][-1]:.2f} % (floor {floor[i, -1]:.2f} %)")
    ours_a = np.array(ours)
    ratio = ours_a / floor
    worst = ours_a.max(axis=0)
    limit = TARGET * floor.mean(axis=0)
    end = switch or revolutions
    before = slice(SETTLE if SETTLE < end else end // 2, end)  # from SETTLE revolutions on (or the second half)
    after = None if switch is None else slice(switch + (SETTLE if switch + SETTLE < revolutions
                                                        else (revolutions - switch) // 2), revolutions)
    theta = np.array([r["theta"] for r in internals])
    # the record at the end of the last revolution before the switch may hold a block of the next one
    settled = _parameters_settled(theta[:end - 1 if switch is not None else end])
    readapt = None if switch is None else next(
        (r for r in range(switch, revolutions) if internals[r]["adapting"] and internals[r]["step_size"] > 0), None)
    history = [{"revolution": r, "pes_3sigma_pct": [round(float(x), 4) for x in ours_a[:, r]],
                "floor_3sigma_pct": round(float(floor[:, r].mean()), 4),
                "baseline_3sigma_pct": round(float(base_3s[r]), 4), "step_size": internals[r]["step_size"],
                "v_h": internals[r]["v_h"], "adapting": internals[r]["adapting"]}
               for r in range(min(revolutions, len(internals)))]
    result = {
        "method": "mfxlms", "algorithm": algorithm, "preset": preset, "plants": plants, "revolutions": revolutions,
        "harmonics": harmonics, "baseline_pes_3sigma_pct": round(baseline, 4),
        "floor_pes_3sigma_pct": round(floor_3s, 4),
        "design": {"v_d_track2": v_d, "v_ub_track2": mu_ub / rho + v_d, "mu_ub": mu_ub, "rho": rho,
                   "desired": desired, "band": band, "v_h_revolutions": v_h_revolutions,
                   "step_bound": design.step_bound,
                   "weights_below_1": 0 if weights is None else int(np.sum(weights < 1)),
                   "weight_min": 1.0 if weights is None else round(float(weights.min()), 4)},
        "final_pes_3sigma_pct": round(float(worst[end - 10:end].mean()), 4),
        "final_after_switch_pes_3sigma_pct": round(float(worst[-10:].mean()), 4) if switch is not None else None,
        "improvement_pct": round(100 * (1 - ours_a[:, end - 10:end].mean() / base_3s[end - 10:end].mean()), 2),
        "improvement_after_switch_pct": (round(100 * (1 - ours_a[:, -10:].mean() / base_3s[-10:].mean()), 2)
                                         if switch is not None else None),
        "worst_ratio_to_floor": _r4(ratio[:, before].max()),
        "mean_ratio_to_floor": _r4(ratio[:, before].mean()),
        "worst_ratio_to_floor_after_switch": _r4(ratio[:, after].max()) if after else None,
        "mean_ratio_to_floor_after_switch": _r4(ratio[:, after].mean()) if after else None,
        "revolutions_within_target_pct": round(100 * float(np.mean(worst[before] <= limit[before])), 1),
        "revolutions_within_target_after_switch_pct": (round(100 * float(np.mean(worst[after] <= limit[after])), 1)
                                                       if after else None),
        "revolutions_to_target": _first_settled(worst, limit, 0, end),
        "profile_switch_revolution": switch,
        "revolutions_to_target_after_switch": (None if switch is None else
                                               (lambda r: None if r is None else r - switch)(
                                                   _first_settled(worst, limit, switch, revolutions))),
        "parameters_settled_revolution": settled,
        "readaptation_revolution": readapt,
        "faults": [f for f in (internals[-1]["fault"],) if f],
        "us_per_sample": round(cost_per_sample(190, "mfxlms") * 1e6, 3),
        "history": history,
    }
    result["rls_cost_ratio"] = round(cost_per_sample(190, "rls", samples=400, repeats=1) * 1e6
                                     / result["us_per_sample"], 1)
    figures = {"floor": floor, "ours": ours_a, "baseline": base_3s, "switch": switch, "harmonics": k,
               "baseline_pes": base, "ours_pes": pes0, "floor_pes": floor_pes[0], "theta": theta,
               "alpha": design.alpha, "step_size": np.array([r["step_size"] for r in internals]),
               "v_h": np.array([r["v_h"] for r in internals]), "v_d": v_d, "v_ub": mu_ub / rho + v_d,
               "mu_ub": mu_ub, "target": TARGET, "compare": {}}
    comparisons = {}
    for alg in compare:
        rec: list = []
        try:
            run(alg, 0, rec)
            link_fault = ""
        except LinkFault as exc:  # a diverged baseline can stall the link: keep what it did until then
            link_fault = f"revolution {len(rec)}: {exc}"
        series = np.array([r["pes_3sigma_pct"] for r in rec])
        figures["compare"][alg] = series
        full = series.size == revolutions
        comparisons[alg] = {
            "mean_ratio_to_floor": _r4(np.mean(series[before] / floor[0, before])) if full else None,
            "mean_ratio_to_floor_after_switch": (_r4(np.mean(series[after] / floor[0, after]))
                                                 if after and full else None),
            "last_10_pes_3sigma_pct": round(float(series[-10:].mean()), 4) if series.size else None,
            "fault": rec[-1]["fault"] if rec else "", "link_fault": link_fault,
            "history": [{"revolution": r, "pes_3sigma_pct": round(float(series[r]), 4),
                         "step_size": rec[r]["step_size"], "v_h": rec[r]["v_h"]} for r in range(len(rec))]}
        _progress(f"{alg}: mean ratio to floor {comparisons[alg]['mean_ratio_to_floor']} "
                  f"(ours {result['mean_ratio_to_floor']} on all plants)")
    if comparisons:
        comparisons["mfxlms_plant0"] = {
            "mean_ratio_to_floor": _r4(ratio[0, before].mean()),
            "mean_ratio_to_floor_after_switch": _r4(ratio[0, after].mean()) if after else None,
            "last_10_pes_3sigma_pct": round(float(ours_a[0, -10:].mean()), 4)}
        figures["compare"]["mfxlms"] = ours_a[0]
        result["compare"] = comparisons
    if p.plant_variation_pct:
        phase = _plant_phase(p, plants, k)
        identified = [_identify(preset, nominal, harmonics, i, seed, p) for i in range(min(identify, plants))]
        figures["phase_nominal"], figures["phase_identified"] = phase, np.array(identified).reshape(-1, k.size)
        result["phase_mismatch_deg"] = {
            "nominal_max": round(float(np.abs(phase).max()), 2),
            "identified_plants": len(identified),
            "nominal_max_of_identified": round(float(np.abs(phase[:len(identified)]).max()), 2) if identified else None,
            "identified_max": round(float(np.abs(figures["phase_identified"]).max()), 2) if identified else None}
    if plot:
        from .mfxlms_plots import plot_figures

        result["figures"] = plot_figures(plot, figures)
    return result


def _parameters_settled(theta: np.ndarray) -> int | None:
    """First revolution from which ``|theta - theta_end| <= 10 % |theta_end|`` holds to the end."""
    if theta.size == 0:
        return None
    dist = np.linalg.norm(theta - theta[-1], axis=1) / max(float(np.linalg.norm(theta[-1])), 1e-300)
    ok = dist <= PARAMETER_TOLERANCE
    return next((r for r in range(ok.size) if ok[r:].all()), None)


def _identify(preset: str, nominal: DriveModel, harmonics: str, plant: int, seed: int, p) -> np.ndarray:
    """Phase [deg] of the true G against the identified G_hat after the initialisation period (Fig. 8, after)."""
    holder: list = []

    def make(info, la):
        comp = MfxLmsCompensator(info, la, nominal, harmonics=harmonics, identification=True,
                                 id_init_revolutions=IDENTIFY_REVOLUTIONS, id_revolutions=IDENTIFY_REVOLUTIONS,
                                 id_probe=2e-3, groups=[HarmonicGroup(harmonics, 0, True)])
        holder.append(comp)
        return comp

    lockstep_run(preset, make, IDENTIFY_REVOLUTIONS + 1, p.sectors, seed=seed, plant_index=plant)
    k = holder[0].harmonics
    g = DriveModel.from_preset(p, plant).plant_response(k * p.spin_hz)
    return np.degrees(np.angle(g / holder[0].plant_estimate()))


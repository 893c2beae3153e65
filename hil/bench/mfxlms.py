"""``hil bench mfxlms``: adaptive repetitive control by modified filtered-x LMS (Shahsavari et al. 2014).

Each uncertain plant (resonances within the preset's ±%) is a drive in its own process, lockstep
over the socketcand link, look-ahead one revolution. Plant 0 is commissioned over the link
(:mod:`hil.bench.product`) and :func:`hil.algorithms.design.design_mfxlms` designs from that model
as ``hil run --method mfxlms`` does; every plant runs that one design (the paper's robustness
experiment). ``--model truth`` designs from the oracle model, beside it on the same plants. Each
plant is scored against its own floor (the same drive, repeatable content off, same noise seed).
``--compare`` adds LMS, NLMS and RLS (eq. 20); ``--plot DIR`` draws the paper's figures
(:mod:`hil.bench.mfxlms_plots`).

What every figure means: ``docs/benches.md`` ("hil bench mfxlms").
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.algorithms.mfxlms import MAX_BLOCK, HarmonicGroup, MfxLmsCompensator
from hil.algorithms.registry import build
from hil.algorithms.stats import three_sigma_pct
from hil.core import DriveInfo
from hil.runtime.loop import LinkFault

from . import add_model_args, print_result, progress
from .harness import drive_process, lockstep_run
from .product import bench_model, oracle_comparison

TARGET = 1.15  # worst plant's 3-sigma over its floor (the target)
SETTLE = 30  # revolutions allowed to reach TARGET, from the start and from the profile switch
PARAMETER_TOLERANCE = 0.1  # parameters settled: within 10 % (norm) of their value before the switch
IDENTIFY_REVOLUTIONS = 7  # the paper's initialisation period before harmonics 81-190 (Fig. 8)


_progress = progress("mfxlms")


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
                 seed: int = 1, identify: int = 3, plot: str | None = None, model: str = "commission",
                 oracle: bool = True, params: dict | None = None) -> dict:
    """Run the bench; returns the JSON-ready result (``plot``: a directory for the figures).

    The compensator is ``registry.build("mfxlms", ...)`` from the drive model ``model`` (``commission``:
    plant 0 commissioned over the link in its own drive process, as ``hil run`` does; ``truth``: the
    oracle model), ``params`` and ``harmonics`` overriding the design as an operator's parameters do.
    With ``oracle`` (and ``model="commission"``) the same plants run the oracle's design too
    (``oracle_final_pes_3sigma_pct``). ``identify`` plants (0 .. identify-1) also run the
    secondary-path identification alone for the paper's initialisation period (Fig. 8); 0 skips it.
    """
    result = _mfxlms_leg(preset, plants, revolutions, harmonics, algorithm, compare, seed, identify, plot,
                         model, params)
    if oracle and model == "commission":
        _progress("the same plants with the design from the oracle model (--model truth)")
        truth = _mfxlms_leg(preset, plants, revolutions, harmonics, algorithm, (), seed, 0, None, "truth", params)
        for key in ("final_pes_3sigma_pct", "final_after_switch_pes_3sigma_pct", "worst_ratio_to_floor",
                    "worst_ratio_to_floor_after_switch", "revolutions_to_target",
                    "revolutions_to_target_after_switch"):
            result[f"oracle_{key}"] = truth[key]
        result["oracle_design"] = truth["design"]
        # both legs run the same plants, seeds and revolutions: their PES compares directly
        result.update(oracle_comparison(result["final_pes_3sigma_pct"], truth["final_pes_3sigma_pct"]))
    return result


def _mfxlms_leg(preset: str, plants: int, revolutions: int, harmonics: str | None, algorithm: str,
                compare: tuple[str, ...], seed: int, identify: int, plot: str | None, source: str,
                params: dict | None) -> dict:
    p = load_preset(preset)
    n = p.sectors
    nominal = DriveModel.from_preset(p)  # the oracle's plants, for the figures only (Fig. 8)
    switch = p.rro_switch_revolution if p.rro_switch is not None and p.rro_switch_revolution < revolutions else None
    floor_pes = _floors(p, plants, revolutions, seed)
    floor = np.array([[three_sigma_pct(r) for r in plant] for plant in floor_pes])  # plants x revolutions
    floor_3s = float(np.mean(floor[:, 2:]))
    with drive_process(preset, "lockstep", seed=seed) as (_, url):
        drive_model = bench_model(source, url, preset, seed, tag="bench mfxlms")
    info = drive_model.info
    overrides = dict(params or {})
    if harmonics:
        overrides.update(harmonics=harmonics, groups=[])  # the operator's harmonics, all from revolution 0

    def build_with(alg: str, **kw):
        return lambda info_, la: build("mfxlms", info_, la, {**overrides, "algorithm": alg, **kw}, drive_model)

    design = build_with(algorithm)(info, n)
    k, mu_ub = design.harmonics, design.mu_ub
    nlms_scale = build_with("nlms")(info, n).step_scale
    makers = {"mfxlms": build_with("mfxlms"), "lms": build_with("lms", mu_ub=mu_ub),
              "nlms": build_with("nlms", mu_ub=mu_ub / nlms_scale),
              "rls": build_with("rls", forgetting=1.0)}  # RLS takes no step weights
    weights = design.step_weights
    v_d, rho = design.v_d, design.rho

    def run(alg: str, plant: int, record: list | None) -> np.ndarray:
        def on_rev(rev, row, comp):
            if record is not None:
                it = comp.internals()
                record.append({"step_size": it["step_size"], "v_h": it["v_h"], "adapting": it["adapting"],
                               "fault": it["fault"], "theta": comp.theta.copy(),
                               "pes_3sigma_pct": three_sigma_pct(row)})

        return lockstep_run(preset, makers[alg], revolutions, n, seed=seed, plant_index=plant, on_revolution=on_rev)

    base = lockstep_run(preset, lambda info_, la: ZeroInjection(info_, la), revolutions, n, seed=seed)
    base_3s = np.array([three_sigma_pct(r) for r in base])
    baseline = float(np.mean(base_3s[2:switch or revolutions]))
    _progress(f"baseline {baseline:.2f} %, floor {floor_3s:.2f} % (the model's {100 * drive_model.floor_3sigma:.2f} %;"
              f" {k.size} harmonics, V^d {v_d:.3g} track^2, V^h over {design.v_h_revolutions} revolutions)")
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
        "harmonics": harmonics or "design", "baseline_pes_3sigma_pct": round(baseline, 4),
        "floor_pes_3sigma_pct": round(floor_3s, 4),
        "model": source, "model_floor_3sigma_pct": round(100 * drive_model.floor_3sigma, 4),
        "design": {"harmonics": len(k), "harmonics_first_last": [int(k[0]), int(k[-1])],
                   "v_d_track2": v_d, "v_ub_track2": mu_ub / rho + v_d, "mu_ub": mu_ub, "rho": rho,
                   "v_h_revolutions": design.v_h_revolutions, "step_bound": design.step_bound,
                   "weights_below_1": 0 if weights is None else int(np.sum(weights < 1)),
                   "weight_min": 1.0 if weights is None else round(float(np.min(weights)), 4)},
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
        "us_per_sample": round(cost_per_sample(190, "mfxlms") * 1e6, 3),  # the compiled core
        "us_per_sample_numpy": round(cost_per_sample(190, "mfxlms", core="numpy") * 1e6, 3),  # the reference
        "history": history,
    }
    result["numpy_cost_ratio"] = round(result["us_per_sample_numpy"] / result["us_per_sample"], 2)
    result["rls_cost_ratio"] = round(cost_per_sample(190, "rls", samples=400, repeats=1) * 1e6
                                     / result["us_per_sample_numpy"], 1)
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
        selected = tuple(int(x) for x in k)
        identified = [_identify(preset, nominal, selected, i, seed, p) for i in range(min(identify, plants))]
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


def _identify(preset: str, nominal: DriveModel, harmonics: tuple[int, ...], plant: int, seed: int, p) -> np.ndarray:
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


def cost_per_sample(harmonics: int = 190, algorithm: str = "mfxlms", block: int = MAX_BLOCK,
                    samples: int = 8000, repeats: int = 3, seed: int = 0, core: str | None = None) -> float:
    """CPU seconds per PES sample of :meth:`MfxLmsCompensator.process` on synthetic data (best of ``repeats``).

    CPU time of this process (``time.process_time``), so other jobs on the machine do not count.

    A synthetic drive with ``N = 2 harmonics + 20`` sectors, a smooth measured-style
    ``R_bar`` (quasi-static (10)), random PES in blocks of ``block`` samples,
    adaptation always on (v_d = 0), guard on; ``core`` as the compensator's. The
    first block of each repeat is not timed (it compiles the core if needed).
    """
    sectors = 2 * harmonics + 20
    info = DriveInfo(preset="synthetic", fs_hz=120.0 * sectors, sectors=sectors, rpm=7200.0,
                     track_pitch_m=1e-7, pes_lsb_track=1 / 1024, dac_lsb=1e-5, dac_full_scale=1.0,
                     ref_lsb_track=1 / 1024, ref_full_scale_track=1.0)
    k = np.arange(1, harmonics + 1)
    r_bar = 10.0 / k * np.exp(-1j * (0.5 + 0.02 * k))
    rng = np.random.default_rng(seed)
    pes = 0.01 * rng.standard_normal(samples + block)
    best = np.inf
    for _ in range(repeats):
        comp = MfxLmsCompensator(info, block, r_bar, f"1-{harmonics}", algorithm=algorithm,
                                 update_block=min(block, MAX_BLOCK), core=core)
        comp.prime(0)
        comp.process(0, pes[:block])  # warm-up
        t0 = time.process_time()
        for i in range(block, samples - block + 1, block):
            comp.process(i, pes[i:i + block])
        best = min(best, (time.process_time() - t0) / ((samples // block - 1) * block))
    return best


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="shahsavari2014")
    p.add_argument("--plants", type=int, default=50, help="uncertain plants (resonances within the preset's %%)")
    p.add_argument("--revolutions", type=int, default=100)
    p.add_argument("--harmonics", default=None, help="e.g. 20-42 (default 1..min(190, N/2))")
    p.add_argument("--algorithm", default="mfxlms", choices=("mfxlms", "lms", "nlms", "rls"))
    p.add_argument("--compare", default="", help="also run these on plant 0, e.g. lms,nlms,rls")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--plot", default=None, help="directory for the paper's figures (PNG)")
    add_model_args(p)


def main(args: argparse.Namespace) -> int:
    compare = tuple(a for a in args.compare.split(",") if a)
    return print_result(bench_mfxlms(args.preset, args.plants, args.revolutions, args.harmonics, args.algorithm,
                                     compare, args.seed, plot=args.plot, model=args.model,
                                     oracle=not args.no_oracle), args.json)

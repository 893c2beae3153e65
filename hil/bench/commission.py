"""``hil bench commission``: commission an emulated drive over the link, then score the model against its truth.

Commissioning runs exactly as an operator runs it (``Service.commission`` on a lockstep drive process,
the default budget), then every figure of the resulting :class:`~hil.model.drive_model.DriveModelFile`
is set beside what the emulated drive knows (:mod:`hil.bench.truth`):

- ``S`` and ``R``: gain error ``20 log10 |H / H_true|`` [dB] and phase error ``angle(H / H_true)`` [deg] at
  the rotation harmonics, for the measured responses (``s_measured``, ``r_measured``) and the fitted
  pole-zero models (``s_model``, ``r_model``) evaluated at the harmonics, each as the largest absolute
  error over three sets of harmonics: ``below_bandwidth`` (below the drive's open-loop crossover,
  ``|G C| = 1``), ``all``, and ``where_s_above_0_3`` (``|S_true| > 0.3``: the acceptance set);
- the NRRO floor: ``floor_3sigma`` against ``3 std`` of the same drive and noise seed with RRO off, over
  the very revolutions of the baseline (the drive's noise of revolution ``r`` is seeded by ``r``);
- the non-synchronous lines: detected periods against the preset's (``fs / f``), each true line with its
  PES amplitude relative to the true NRRO 3-sigma (lines above 10 % of it must be found within 0.5 %);
- drive time and the PES budget (the plan's own worst revolution, and the service's per-revolution
  statistics as a cross-check).

``pass`` says for each acceptance item whether it is met. A commissioning that refuses (CommissioningError)
is reported with its reason, not raised.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from firmware_sim.model import DriveModel
from firmware_sim.preset import known_presets, load_preset
from hil.model.drive_model import DriveModelFile

from . import print_result, progress
from .truth import floor_run, truth_lines

#: acceptance tolerances of the commissioning issue
GAIN_DB, PHASE_DEG = 1.0, 10.0
S_ACCEPT = 0.3  # |S_true| above which R and S must be within tolerance
FLOOR_REL = 0.05
LINE_REL_NRRO = 0.10  # lines above this fraction of the NRRO 3-sigma must be detected
PERIOD_REL = 0.005
SECONDS = 120.0
SETS = ("below_bandwidth", "all", "where_s_above_0_3")


_progress = progress("commission")


def crossover_hz(m: DriveModel) -> float:
    """The drive's bandwidth: the first frequency where the open loop ``|G C|`` falls through 1."""
    f = np.geomspace(1.0, m.fs_hz / 2 * 0.9999, 20000)
    below = np.flatnonzero(np.abs(m.loop_response(f)) < 1.0)
    return float(f[below[0]]) if below.size else float(m.fs_hz / 2)


def _r(x: float, digits: int = 4) -> float:
    return round(float(x), digits)


def response_errors(values: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gain error [dB] and phase error [deg] of ``values`` against ``true``."""
    ratio = np.asarray(values, complex) / np.asarray(true, complex)
    return 20 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio))


def _worst(err: np.ndarray, harmonics: np.ndarray, mask: np.ndarray) -> tuple[float, int | None]:
    if not mask.any():
        return float("nan"), None
    i = int(np.argmax(np.where(mask, np.abs(err), -1.0)))
    return float(np.abs(err[i])), int(harmonics[i])


def score_paths(model: DriveModelFile, m: DriveModel) -> dict[str, Any]:
    """Errors of the measured and fitted S and R at the harmonics against the truth (module doc)."""
    spin = m.preset.spin_hz
    bandwidth = crossover_hz(m)
    out: dict[str, Any] = {"bandwidth_hz": _r(bandwidth, 2)}
    detail: dict[str, Any] = {}
    by_harmonic: dict[str, Any] = {}
    for key, exact, meas, fitted in (("r", m.process_sensitivity, model.r_measured, model.r_model),
                                     ("s", m.sensitivity, model.s_measured, model.s_model)):
        h = meas.harmonics
        f = h * spin
        true = exact(f)
        s_true = np.abs(m.sensitivity(f))
        masks = {"below_bandwidth": f < bandwidth, "all": np.ones(h.size, bool),
                 "where_s_above_0_3": s_true > S_ACCEPT}
        by_harmonic[f"{key}_harmonics"] = h.tolist()
        by_harmonic[f"{key}_s_true_abs"] = np.round(s_true, 3).tolist()
        by_harmonic[f"{key}_stated_uncertainty"] = np.round(meas.relative_uncertainty, 3).tolist()
        for kind, values in (("measured", meas.values), ("model", fitted.response(f))):
            gain, phase = response_errors(values, true)
            by_harmonic[f"{key}_{kind}_db"] = np.round(gain, 3).tolist()
            by_harmonic[f"{key}_{kind}_deg"] = np.round(phase, 2).tolist()
            for what, err in (("gain_error_max", gain), ("phase_error_max_deg", phase)):
                name = f"{key}_{what}"
                out.setdefault(name, {})[kind] = {}
                for set_name, mask in masks.items():
                    worst, at = _worst(err, h, mask)
                    out[name][kind][set_name] = _r(worst)
                    if set_name == "where_s_above_0_3":
                        detail[f"{key}_{kind}_{what}_harmonic"] = at
        # the stated uncertainty set (21): does the truth lie inside it?
        rel = true / meas.values
        inside = ((np.abs(rel) >= 1 - meas.beta_lo - 1e-12) & (np.abs(rel) <= 1 + meas.beta_hi + 1e-12)
                  & (np.abs(np.angle(rel)) <= meas.phi + 1e-12))
        detail[f"{key}_truth_inside_stated_uncertainty"] = _r(float(np.mean(inside)), 3)
        detail[f"{key}_median_relative_uncertainty"] = _r(float(np.median(meas.relative_uncertainty)))
        detail[f"{key}_harmonics_measured"] = int(h.size)
        detail[f"{key}_harmonics_where_s_above_0_3"] = int(masks["where_s_above_0_3"].sum())
        detail[f"{key}_harmonics_below_bandwidth"] = int(masks["below_bandwidth"].sum())
    out["paths_detail"] = detail
    out["by_harmonic"] = by_harmonic  # signed errors per harmonic (dB, deg) and the stated relative uncertainty
    return out


def score_lines(model: DriveModelFile, m: DriveModel, floor_true_3sigma: float) -> dict[str, Any]:
    """Detected periods against the preset's lines (module doc)."""
    p = m.preset
    detected = sorted(ln.period_samples for ln in model.lines)
    rows = []
    for ln in truth_lines(p, m):
        errs = [abs(d / ln.period_samples - 1) for d in detected]
        best = int(np.argmin(errs)) if errs else None
        rel = ln.amplitude_track / floor_true_3sigma
        at = next(per.at for per in p.periodic if per.freq_hz == ln.freq_hz)
        rows.append({"freq_hz": ln.freq_hz, "at": at, "period_samples": _r(ln.period_samples, 4),
                     "pes_amplitude_track": _r(ln.amplitude_track, 6),
                     "relative_to_nrro_3sigma": _r(rel, 4), "required": bool(rel > LINE_REL_NRRO),
                     "closest_detected": _r(detected[best], 4) if best is not None else None,
                     "period_error_pct": _r(100 * errs[best], 4) if best is not None else None,
                     "detected": bool(best is not None and errs[best] <= PERIOD_REL)})
    true_periods = [r["period_samples"] for r in rows]

    def explained(d: float) -> bool:  # a true line, or one of its harmonics (period / k)
        return any(abs(d * k / t - 1) <= PERIOD_REL for t in true_periods for k in range(1, 9))

    return {"periods_detected": [_r(d, 4) for d in detected], "periods_true": rows,
            "periods_unexplained": [_r(d, 4) for d in detected if not explained(d)],
            "lines_required_detected": all(r["detected"] for r in rows if r["required"])}


def score(model: DriveModelFile, preset: str, seed: int = 1, plant_index: int = 0,
          baseline_first_revolution: int | None = None) -> dict[str, Any]:
    """Every figure of ``model`` against the truth of drive ``preset`` (seed, plant) and the ``pass`` dict.

    ``baseline_first_revolution``: the drive revolution the baseline began at (the floor truth is taken
    over the same revolutions); default 0.
    """
    p = load_preset(preset)
    m = DriveModel.from_preset(p, plant_index)
    c = model.commissioning
    revs = int(c.get("baseline_revolutions", 128))
    first = int(baseline_first_revolution or 0)
    floor = floor_run(p, seed, plant_index, first, revs)
    floor_true = 3.0 * float(np.std(floor))
    base_true = 3.0 * float(np.std(floor_run(p, seed, plant_index, first, revs, repeatable=True)))
    out: dict[str, Any] = {"preset": preset, "seed": seed, "plant_index": plant_index, "source": model.source,
                           "fs_hz": p.fs_hz, "sectors": p.sectors}
    out |= score_paths(model, m)
    out["model_fit_error"] = {"r": {"fit": _r(model.r_model.fit_error, 6),
                                    "validation": _r(model.r_model.validation_error, 6),
                                    "order": model.r_model.order},
                              "s": {"fit": _r(model.s_model.fit_error, 6),
                                    "validation": _r(model.s_model.validation_error, 6),
                                    "order": model.s_model.order}}
    ratio = model.floor_3sigma / floor_true
    out |= {"baseline_pes_3sigma_pct": _r(100 * model.baseline_pes_3sigma),
            "baseline_pes_3sigma_true_pct": _r(100 * base_true),
            "floor_estimate_pct": _r(100 * model.floor_3sigma), "floor_true_pct": _r(100 * floor_true),
            "floor_ratio": _r(ratio, 5), "floor_revolutions": [first, first + revs],
            # a preset whose RRO table changes inside the baseline: the change counts as NRRO in the estimate
            "rro_switch_in_baseline": bool(p.rro_switch is not None
                                           and first < p.rro_switch_revolution < first + revs)}
    out |= score_lines(model, m, floor_true)
    budget_ratio = float(c.get("budget_pes_3sigma_ratio", float("nan")))
    out |= {"seconds": _r(c.get("seconds", float("nan")), 2),
            "pes_3sigma_max_pct": _r(100 * c.get("pes_3sigma_max_track", float("nan"))),
            "budget_pes_3sigma_max_pct": _r(100 * budget_ratio * model.baseline_pes_3sigma),
            "pes_abs_max_track": _r(c.get("pes_abs_max_track", float("nan")), 5),
            "budget_pes_abs_max_track": c.get("budget_pes_abs_max_track")}
    within = {}
    for kind in ("measured", "model"):
        within[kind] = all(out[f"{k}_gain_error_max"][kind]["where_s_above_0_3"] <= GAIN_DB
                           and out[f"{k}_phase_error_max_deg"][kind]["where_s_above_0_3"] <= PHASE_DEG
                           for k in ("r", "s"))
    budget_kept = bool(out["pes_3sigma_max_pct"] <= out["budget_pes_3sigma_max_pct"]
                       and out["pes_abs_max_track"] < (out["budget_pes_abs_max_track"] or float("nan")))
    out["pass"] = {"commissioned": True,
                   "r_s_measured_within_1db_10deg_where_s_above_0_3": within["measured"],
                   "r_s_model_within_1db_10deg_where_s_above_0_3": within["model"],
                   "floor_within_5pct": bool(abs(ratio - 1) <= FLOOR_REL),
                   "lines_above_10pct_nrro_detected_within_0_5pct": out["lines_required_detected"],
                   "seconds_within_120": bool(out["seconds"] <= SECONDS),
                   "budget_kept": budget_kept}
    out["pass"]["all"] = all(out["pass"].values())
    return out


def bench_commission(preset: str = "graham2006", seed: int = 1, plant_index: int = 0,
                     params: dict[str, Any] | None = None) -> dict[str, Any]:
    """Commission a lockstep drive process of ``preset`` and score the model (module doc); the bench's JSON."""
    from .harness import drive_process
    from .product import commission_over

    extra = ("--plant-index", str(plant_index)) if plant_index else ()
    t0 = time.perf_counter()
    with drive_process(preset, "lockstep", seed=seed, extra=extra) as (_, url):
        model, error, seen = commission_over(url, params, progress=lambda m: _progress(f"{preset}: {m}"))
    history = seen["history"]
    wall = time.perf_counter() - t0
    observed = {"revolutions": len(history), "link_faults": seen["link_faults"],
                "pes_3sigma_max_pct": _r(max((h["pes_3sigma_pct"] for h in history), default=float("nan")))}
    base = seen["baseline"]
    if model is None:
        _progress(f"{preset}: commissioning refused: {error}")
        last = seen["plan"].progress() if seen["plan"] is not None else {}
        info = seen["plan"].info if seen["plan"] is not None else None
        return {"preset": preset, "seed": seed, "plant_index": plant_index, "error": error,
                "fs_hz": info.fs_hz if info else None, "sectors": info.sectors if info else None,
                "stage": last.get("stage"), "seconds": last.get("seconds"),
                "pes_3sigma_max_pct": last.get("pes_3sigma_max_pct"),
                "pes_abs_max_track": last.get("pes_abs_max_track"), "wall_seconds": _r(wall, 1),
                "observed": observed, "stages": seen["stages"], "pass": {"commissioned": False, "all": False}}
    first = None if base is None or base.start is None else int(base.start) // model.info.sectors
    out = score(model, preset, seed, plant_index, first)
    out["wall_seconds"] = _r(wall, 1)
    out["observed"] = observed
    out["stages"] = seen["stages"]
    return out


#: the compact table of ``--all``: one row per preset
TABLE = ("preset", "fs_hz", "sectors", "seconds", "wall_seconds")


def table_row(r: dict[str, Any]) -> dict[str, Any]:
    """The figures of one bench result in one flat row (measured / model, acceptance set)."""
    row = {k: r.get(k) for k in TABLE}
    if "error" in r:
        return row | {"error": r["error"], "stage": r.get("stage"), "pes_3sigma_max_pct": r.get("pes_3sigma_max_pct"),
                      "all": False}
    acc = "where_s_above_0_3"
    for k in ("r", "s"):
        for kind in ("measured", "model"):
            row[f"{k}_{kind}_db"] = r[f"{k}_gain_error_max"][kind][acc]
            row[f"{k}_{kind}_deg"] = r[f"{k}_phase_error_max_deg"][kind][acc]
        row[f"{k}_measured_db_all"] = r[f"{k}_gain_error_max"]["measured"]["all"]
        row[f"{k}_measured_deg_all"] = r[f"{k}_phase_error_max_deg"]["measured"]["all"]
        row[f"{k}_fit_validation"] = r["model_fit_error"][k]["validation"]
    row |= {"floor_ratio": r["floor_ratio"], "rro_switch_in_baseline": r["rro_switch_in_baseline"],
            "lines": [(ln["period_samples"], ln["relative_to_nrro_3sigma"], ln["detected"])
                      for ln in r["periods_true"]],
            "unexplained": r["periods_unexplained"],
            "pes_3sigma_max_pct": r["pes_3sigma_max_pct"], "budget_pes_3sigma_max_pct": r["budget_pes_3sigma_max_pct"],
            "pes_abs_max_track": r["pes_abs_max_track"], "all": r["pass"]["all"]}
    return row


def bench_commission_all(presets: list[str] | None = None, seed: int = 1, plant_index: int = 0) -> dict[str, Any]:
    """:func:`bench_commission` on every shipped preset in turn: ``rows`` (full results) and a compact ``table``."""
    rows = []
    for name in presets or known_presets():
        rows.append(bench_commission(name, seed, plant_index))
    return {"seed": seed, "plant_index": plant_index, "table": [table_row(r) for r in rows], "rows": rows,
            "passed": [r["preset"] for r in rows if r["pass"]["all"]]}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="graham2006", help="preset name or .toml path")
    p.add_argument("--all", action="store_true", help="every shipped preset in turn (one JSON, a row per preset)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--plant-index", type=int, default=0, help="run on an uncertain plant (model error)")


def main(args: argparse.Namespace) -> int:
    if args.all:
        return print_result(bench_commission_all(None, args.seed, args.plant_index), args.json)
    return print_result(bench_commission(args.preset, args.seed, args.plant_index), args.json)

"""``hil bench methods``: every method with its defaults only, on one drive commissioned once.

What an operator gets from ``hil commission`` and then ``hil run --method X`` with no parameters: the
drive (a lockstep process of the preset) is commissioned over the link (:mod:`hil.bench.product`),
then each method runs on a fresh drive of the same preset and seed, built by
:func:`hil.algorithms.registry.build` from that model at the service's default look-ahead (one
revolution). Scored with the emulator's truth: ``final_pes_3sigma_pct`` over the last quarter of the
run against the baseline (zero injection) and the floor (repeatable content off, same noise, same
revolutions); a refused design is reported with its reason, a method's own fault alarm with it.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.algorithms.registry import build, methods
from hil.algorithms.stats import pes_stats
from hil.core import ParameterError

from . import progress
from .harness import drive_process, lockstep_run
from .product import MODEL_SOURCES, bench_model
from .truth import floor_run

#: the drives nobody tuned the compensator for
UNTUNED = ("untuned-a", "untuned-b", "untuned-c")
#: ILC and MFX-LMS end within this of the floor; ARC below the baseline (the issue's targets)
TARGET_OVER_FLOOR = 1.15


_progress = progress("methods")


def _three_sigma(revs: np.ndarray) -> float:
    return round(pes_stats(revs)["pes_3sigma_pct"], 4)


def bench_methods(preset: str, seed: int = 1, revolutions: int | None = None, model: str = "commission",
                  names: tuple[str, ...] = methods()) -> dict[str, Any]:
    """Commission ``preset`` once, run each method of ``names`` with its defaults; the bench's JSON object.

    ``revolutions`` per run default to 4 s of drive time, at least 400 revolutions.
    """
    p = load_preset(preset)
    n = p.sectors
    revs = revolutions or max(400, int(4 * p.spin_hz))
    tail = slice(revs - revs // 4, revs)
    with drive_process(preset, "lockstep", seed=seed) as (_, url):
        drive_model = bench_model(model, url, preset, seed, tag="bench methods")
    floor = _three_sigma(floor_run(p, seed, 0, 0, revs)[tail])
    base = _three_sigma(lockstep_run(preset, lambda i, la: ZeroInjection(i, la), revs, n, seed=seed)[tail])
    result: dict[str, Any] = {"preset": preset, "seed": seed, "model": model, "revolutions": revs,
                              "baseline_pes_3sigma_pct": base, "floor_pes_3sigma_pct": floor,
                              "model_floor_3sigma_pct": round(100 * drive_model.floor_3sigma, 4), "methods": {}}
    _progress(f"{preset}: baseline {base} %, floor {floor} % over the last {revs // 4} of {revs} revolutions")
    for name in names:
        kept: dict[str, Any] = {}

        def make(info, lookahead, name=name, kept=kept):
            kept["comp"] = build(name, info, lookahead, {}, drive_model)
            return kept["comp"]

        try:
            pes = lockstep_run(preset, make, revs, n, seed=seed)
        except ParameterError as exc:
            result["methods"][name] = {"refused": str(exc)}
            _progress(f"{preset} {name}: refused: {exc}")
            continue
        final = _three_sigma(pes[tail])
        row = {"final_pes_3sigma_pct": final, "over_floor": round(final / floor, 4),
               "below_baseline_pct": round(100 * (1 - final / base), 2),
               "fault": kept["comp"].internals().get("fault", "") or ""}
        row["target_met"] = bool(final < base if name == "arc" else final <= TARGET_OVER_FLOOR * floor)
        result["methods"][name] = row
        _progress(f"{preset} {name}: {row}")
    result["all_targets_met"] = all(m.get("target_met", False) for m in result["methods"].values())
    return result


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None, help="one preset (default: the untuned ones)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--revolutions", type=int, default=None, help="per run (default 4 s of drive time, >= 400)")
    p.add_argument("--model", default="commission", choices=MODEL_SOURCES,
                   help="design from the commissioned model (default) or the oracle's")
    p.add_argument("--methods", default=",".join(methods()), help="comma-separated")


def main(args: argparse.Namespace) -> int:
    names = tuple(m for m in args.methods.split(",") if m)
    presets = (args.preset,) if args.preset else UNTUNED
    out = {"drives": [bench_methods(pr, args.seed, args.revolutions, args.model, names) for pr in presets]}
    out["all_targets_met"] = all(d["all_targets_met"] for d in out["drives"])
    if args.json:
        print(json.dumps(out))
    else:
        for d in out["drives"]:
            print(f"{d['preset']}: baseline {d['baseline_pes_3sigma_pct']} %, floor {d['floor_pes_3sigma_pct']} %")
            for name, m in d["methods"].items():
                print(f"  {name:7s} " + (f"refused: {m['refused']}" if "refused" in m else
                                         f"{m['final_pes_3sigma_pct']} % ({m['over_floor']} x floor) "
                                         f"{'ok' if m['target_met'] else 'target missed'}"))
    return 0 if out["all_targets_met"] else 1

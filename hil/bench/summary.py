"""Summaries of a service run from its per-revolution ``stats`` (the demo's table)."""

from __future__ import annotations

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.preset import load_preset
from hil.algorithms.stats import pes_stats


def floor_pes_3sigma_pct(preset: str, seed: int, last_revolution: int, revolutions: int = 16) -> float:
    """PES 3-sigma of the floor run (same seed, repeatable content off) over the given revolutions."""
    p = load_preset(preset)
    pes = EmulatedDrive(p, seed=seed, repeatable=False).run((last_revolution + 1) * p.sectors)
    return pes_stats(pes.reshape(-1, p.sectors)[-revolutions:])["pes_3sigma_pct"]


def iteration_table(history: list[dict], preset: str, seed: int) -> dict:
    """Baseline, one row per ILC iteration, and the floor, from the service's stats history.

    A row's PES 3-sigma combines its revolutions' variances; RRO and NRRO are the
    service's window figures at the row's last revolution.
    """
    rows: dict[int, list[dict]] = {}
    for h in history:
        if h["state"] == "idle":
            rows.setdefault(0, []).append(h)
        elif h["state"] == "learning" and h["internals"].get("iteration") is not None:
            rows.setdefault(int(h["internals"]["iteration"]) + 1, []).append(h)
    table = []
    for i in sorted(rows):
        revs = rows[i]
        table.append({
            "iteration": i, "revolutions": len(revs),
            "pes_3sigma_pct": round(float(np.sqrt(np.mean([r["pes_3sigma_pct"] ** 2 for r in revs]))), 4),
            "rro_3sigma_pct": revs[-1]["rro_3sigma_pct"], "nrro_3sigma_pct": revs[-1]["nrro_3sigma_pct"],
            "max_abs_pes_pct": revs[-1]["max_abs_pes_pct"]})
    last = history[-1]["revolution"] if history else 0
    return {"method": "ilc", "preset": preset, "seed": seed,
            "baseline_pes_3sigma_pct": table[0]["pes_3sigma_pct"] if table else None,
            "final_pes_3sigma_pct": history[-1]["window_pes_3sigma_pct"] if history else None,
            "floor_pes_3sigma_pct": round(floor_pes_3sigma_pct(preset, seed, last), 4),
            "revolutions": last, "history": table}

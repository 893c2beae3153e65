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
    """The baseline, the identification and one row per ILC table (``iteration``), from the service's stats.

    Each row's PES, RRO and NRRO 3-sigma are over one stated window: ``window_revolutions`` of the
    service's statistics at the row's last revolution (the baseline's last revolutions; the
    revolutions of the row's table, :meth:`~hil.algorithms.base.Compensator.table_since`), so
    ``PES^2 ~ RRO^2 + NRRO^2``. The identification excites instead of holding a table: its row
    gives only the PES 3-sigma over all its revolutions.
    """
    rows: dict[tuple[int, int], list[dict]] = {}  # (order, iteration) -> its revolutions
    for h in history:
        if h["state"] == "idle":
            rows.setdefault((0, 0), []).append(h)
        elif h["state"] == "identifying":
            rows.setdefault((1, 0), []).append(h)
        elif h["state"] == "learning" and h["internals"].get("iteration") is not None:
            rows.setdefault((2, int(h["internals"]["iteration"])), []).append(h)
    table = []
    for order, iteration in sorted(rows):
        revs, last = rows[order, iteration], rows[order, iteration][-1]
        row = {"row": ("baseline", "identification", "iteration")[order],
               "iteration": iteration if order == 2 else None, "revolutions": len(revs)}
        if order == 1:
            row |= {"window_revolutions": len(revs),
                    "pes_3sigma_pct": round(float(np.sqrt(np.mean([r["pes_3sigma_pct"] ** 2 for r in revs]))), 4),
                    "rro_3sigma_pct": None, "nrro_3sigma_pct": None,
                    "max_abs_pes_pct": max(r["max_abs_pes_pct"] for r in revs)}
        else:
            row |= {"window_revolutions": last["window_revolutions"], "pes_3sigma_pct": last["window_pes_3sigma_pct"],
                    "rro_3sigma_pct": last["rro_3sigma_pct"], "nrro_3sigma_pct": last["nrro_3sigma_pct"],
                    "max_abs_pes_pct": last["max_abs_pes_pct"]}
        table.append(row)
    last = history[-1]["revolution"] if history else 0
    return {"method": "ilc", "preset": preset, "seed": seed,
            "baseline_pes_3sigma_pct": table[0]["pes_3sigma_pct"] if table and table[0]["row"] == "baseline" else None,
            "final_pes_3sigma_pct": history[-1]["window_pes_3sigma_pct"] if history else None,
            "floor_pes_3sigma_pct": round(floor_pes_3sigma_pct(preset, seed, last), 4),
            "revolutions": last, "history": table}

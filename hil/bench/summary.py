"""Summaries of a service run from its per-revolution ``stats`` (the demo's table)."""

from __future__ import annotations

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.preset import load_preset
from hil.algorithms.stats import pes_stats

#: the final PES 3-sigma is over this many last revolutions, as the floor's
FINAL_REVOLUTIONS = 16


def floor_pes_3sigma_pct(preset: str, seed: int, last_revolution: int, revolutions: int = FINAL_REVOLUTIONS) -> float:
    """PES 3-sigma of the floor run (same seed, repeatable content off) over the given revolutions."""
    p = load_preset(preset)
    pes = EmulatedDrive(p, seed=seed, repeatable=False).run((last_revolution + 1) * p.sectors)
    return pes_stats(pes.reshape(-1, p.sectors)[-revolutions:])["pes_3sigma_pct"]


def _combined_3sigma(revs: list[dict]) -> float:
    """The PES 3-sigma of several revolutions' stats, their variances averaged."""
    return round(float(np.sqrt(np.mean([r["pes_3sigma_pct"] ** 2 for r in revs]))), 4)


def iteration_table(history: list[dict], preset: str, seed: int) -> dict:
    """The baseline, the identification and one row per ILC table, from the service's stats.

    ``iteration k`` is the k-th table held after the identification (the table after k updates; 0 the
    one the identification left). Each row's PES, RRO and NRRO 3-sigma are over one stated window:
    ``window_revolutions`` of the service's statistics at the row's last revolution (the baseline's last
    revolutions; the revolutions its table was in effect, ``table_revolution`` in the stats), so
    ``PES^2 ~ RRO^2 + NRRO^2``. The identification excites instead of holding a table: its row gives only
    the PES 3-sigma over all its revolutions.
    """
    rows: list[tuple[str, list[dict]]] = []  # (kind, its revolutions), in order
    for h in history:
        # a table in effect makes an iteration row, whatever the label: it lags when one block held several
        # revolutions, and a real-time fault's ramp out and in keeps the table; none in effect (a zero injection
        # after a link fault, labelled as the state it resumes) makes none
        kind = {"idle": "baseline", "identifying": "identification"}.get(h["state"])
        if h.get("table_revolution") is not None:
            kind = "iteration"
        if kind is None:
            continue
        same = rows and rows[-1][0] == kind and (kind != "iteration" or rows[-1][1][-1].get("table_revolution")
                                                 == h.get("table_revolution"))
        if same:
            rows[-1][1].append(h)
        elif kind == "baseline" and any(k == "baseline" for k, _ in rows):
            continue  # idle again after learning: not a baseline
        else:
            rows.append((kind, [h]))
    table, tables = [], 0
    for kind, revs in rows:
        last = revs[-1]
        row = {"row": kind, "iteration": None, "revolutions": len(revs)}
        if kind == "iteration":
            row["iteration"], tables = tables, tables + 1
        if kind == "identification":
            row |= {"window_revolutions": len(revs),
                    "pes_3sigma_pct": _combined_3sigma(revs),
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
            # over the run's last FINAL_REVOLUTIONS whatever their tables (a table's own window can be one
            # revolution long right after a switch: its 3-sigma scatters by 10 %)
            "final_pes_3sigma_pct": _combined_3sigma(history[-FINAL_REVOLUTIONS:]) if history else None,
            "floor_pes_3sigma_pct": round(floor_pes_3sigma_pct(preset, seed, last), 4),
            "revolutions": last, "history": table}

"""The MFX-LMS paper's figures from a ``hil bench mfxlms`` run: PNG files drawn with matplotlib's Agg.

Numbered as in Shahsavari et al. (2014), each written when the run holds what it needs:

- ``fig6_three_sigma.png``: PES 3-sigma per revolution of every plant, the floor, the target, the switch;
- ``fig7_spectrum.png``: repeatable PES harmonics before (uncompensated) and after, and the floor's;
- ``fig8_phase_mismatch.png``: phase of the true plant against the nominal model, and against the
  identified one (secondary-path identification, eqs. 14-17), at the harmonics;
- ``fig9_compare.png``: 3-sigma over the floor per revolution of MFX-LMS and LMS / NLMS / RLS, plant 0;
- ``fig11_parameters.png``: the parameters ``theta`` of plant 0 per revolution;
- ``fig12_step_size.png``: ``V^h`` with ``V^d`` and ``V^ub``, and the step size ``mu``, of plant 0.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global backend, no screen

from hil.algorithms.stats import harmonic_amplitudes

#: revolutions of each spectrum of Fig. 7 (the last ones before the switch)
SPECTRUM_REVOLUTIONS = 10


def _switch_line(ax, switch: int | None) -> None:
    if switch is not None:
        ax.axvline(switch, color="k", lw=0.8, ls=":", label=f"profile switch (revolution {switch})")


def _fig6(path: Path, d: dict[str, Any]) -> None:
    revs = np.arange(d["ours"].shape[1])
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    for i, series in enumerate(d["ours"]):
        ax.plot(revs, series, lw=0.6, alpha=0.6, label="plants" if i == 0 else None)
    floor = d["floor"].mean(axis=0)
    ax.plot(revs, d["baseline"], "k", lw=1, label="uncompensated (plant 0)")
    ax.plot(revs, floor, "k--", lw=1, label="floor (no RRO, same noise)")
    ax.plot(revs, d["target"] * floor, "r:", lw=1, label=f"{d['target']} x floor")
    _switch_line(ax, d["switch"])
    ax.set(xlabel="revolution", ylabel="PES 3-sigma [% of track]", yscale="log",
           title=f"3-sigma per revolution, {len(d['ours'])} plants (Fig. 6)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)


def _fig7(path: Path, d: dict[str, Any]) -> None:
    end = d["switch"] or d["ours_pes"].shape[0]
    part = slice(max(0, end - SPECTRUM_REVOLUTIONS), end)
    count = d["ours_pes"].shape[1] // 2
    harmonic = np.arange(1, count + 1)
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    for pes, label in ((d["baseline_pes"], "uncompensated"), (d["ours_pes"], "MFX-LMS"),
                       (d["floor_pes"], "floor (no RRO)")):
        ax.semilogy(harmonic, harmonic_amplitudes(pes[part], count)[1:], marker=".", ms=3, lw=0.8, label=label)
    ax.set(xlabel="harmonic", ylabel="amplitude [% of track]",
           title=f"Repeatable PES, revolutions {part.start}-{part.stop - 1}, plant 0 (Fig. 7)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def _fig8(path: Path, d: dict[str, Any]) -> None:
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    k = d["harmonics"]
    for i, phase in enumerate(d["phase_nominal"]):
        ax.plot(k, phase, color="0.6", lw=0.6, label="true / nominal model, each plant" if i == 0 else None)
    for i, phase in enumerate(d["phase_identified"]):
        ax.plot(k, phase, lw=1, label=f"true / identified, plant {i}")
    for y in (-90, 90):
        ax.axhline(y, color="r", lw=0.8, ls=":")
    ax.set(xlabel="harmonic", ylabel="phase mismatch [deg]", title="Plant phase mismatch (Fig. 8)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)


def _fig9(path: Path, d: dict[str, Any]) -> None:
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    floor = d["floor"][0]
    end, switch = floor.size, d["switch"]
    spans = [(30, switch), (switch + 30, end)] if switch is not None else [(30, end)]
    for name, series in d["compare"].items():
        ratio = series / floor[:series.size]
        means = ", ".join(f"{a}-{b - 1}: {np.mean(ratio[a:b]):.3f}" for a, b in spans if b <= ratio.size and a < b)
        ax.plot(np.arange(ratio.size), ratio, lw=1.4 if name == "mfxlms" else 0.9,
                label=f"{name.upper()} (mean {means})" if means else name.upper())
    ax.axhline(d["target"], color="r", ls=":", lw=1, label=f"{d['target']} x floor")
    _switch_line(ax, d["switch"])
    ax.set(xlabel="revolution", ylabel="PES 3-sigma / floor (same noise)", ylim=(0.9, 2.0),
           title="MFX-LMS (variable step) against LMS, NLMS, RLS, plant 0 (Fig. 9)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def _fig11(path: Path, d: dict[str, Any]) -> None:
    theta = d["theta"]
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    ax.plot(np.arange(len(theta)), theta * 100, lw=0.5)
    _switch_line(ax, d["switch"])
    ax.set(xlabel="revolution", ylabel="theta [% of track]",
           title=f"The {theta.shape[1]} parameters of plant 0 (Fig. 11)")
    ax.grid(True, alpha=0.3)
    fig.savefig(path, dpi=100)


def _fig12(path: Path, d: dict[str, Any]) -> None:
    revs = np.arange(d["v_h"].size)
    fig = Figure(figsize=(9, 6))
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.semilogy(revs, d["v_h"], label="V^h (end of revolution)")
    top.axhline(d["v_d"], color="g", ls="--", label="V^d")
    top.axhline(d["v_ub"], color="r", ls="--", label="V^ub = mu_ub / rho + V^d")
    top.set(ylabel="auxiliary error power [track^2]", title="Auxiliary error power and step size, plant 0 (Fig. 12)")
    bottom.plot(revs, d["step_size"], label="mu")
    bottom.axhline(d["mu_ub"], color="r", ls="--", label="mu_ub")
    bottom.set(xlabel="revolution", ylabel="step size")
    for ax in (top, bottom):
        _switch_line(ax, d["switch"])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def plot_figures(out_dir: str | os.PathLike, data: dict[str, Any]) -> list[str]:
    """Draw the figures of a bench run's ``data`` (see :func:`hil.bench.mfxlms.bench_mfxlms`) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    drawn = [("fig6_three_sigma.png", _fig6, True), ("fig7_spectrum.png", _fig7, data.get("ours_pes") is not None),
             ("fig8_phase_mismatch.png", _fig8, "phase_nominal" in data),
             ("fig9_compare.png", _fig9, bool(data.get("compare"))),
             ("fig11_parameters.png", _fig11, len(data.get("theta", ())) > 0),
             ("fig12_step_size.png", _fig12, len(data.get("v_h", ())) > 0)]
    written = []
    for name, draw, available in drawn:
        if available:
            draw(out / name, data)
            written.append(str(out / name))
    return written

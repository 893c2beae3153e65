"""Figures of ``hil bench ilc --plot DIR``, after Graham & de Callafon (2006), Figs. 6-9 (PNG, matplotlib Agg).

- ``ilc_fig6_convergence.png``: ``|1 - gamma S G_f|`` per harmonic with the measured S (eq. 11) and
  its worst case over the measured set (eqs. 22/24), and with the drive's exact S when given;
- ``ilc_fig7_dcrs_pes.png``: the DCRS ``z_i`` per iteration (top) and the averaged PES ``e_i``
  against the original ``e_0`` (bottom);
- ``ilc_fig8_error_norm.png``: ``||e_i||_2`` per iteration with the part the NRRO of the average
  alone gives (top), and the RRO 3-sigma estimated (0 where the noise correction exceeds it) and
  true (bottom);
- ``ilc_fig9_spectrum.png``: harmonic amplitudes of the repeatable PES, original and last iteration.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global backend, no screen

from hil.algorithms.ilc import IlcCompensator, learning_filter_response
from hil.algorithms.stats import harmonic_amplitudes


def _convergence(path: Path, ilc: IlcCompensator, exact: np.ndarray | None) -> None:
    d, r = ilc.design, ilc.response
    h = d.harmonics
    gain = ilc.step_size * learning_filter_response(d.theta, h)
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    ax.plot(r.freq_hz, np.abs(1 - gain * r.values), "*", label="measured S (11)")
    ax.plot(r.freq_hz, d.contraction, "+", label="worst case over the measured set (22)/(24)")
    if exact is not None:
        ax.plot(r.freq_hz, np.abs(1 - gain * exact), ".", label="exact S of the drive")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set(xlabel="frequency [Hz]", ylabel=r"$|1 - \gamma S G_f|$", ylim=(0, 1.1),
           title=f"Convergence condition per harmonic (gamma = {ilc.step_size:g})")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def _dcrs_pes(path: Path, labelled: dict[int, list[np.ndarray]], tables: dict[int, np.ndarray]) -> None:
    fig = Figure(figsize=(8, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i in sorted(tables):
        if i:
            top.plot(100 * tables[i], label=f"z_{i}")
    top.set(ylabel="DCRS [% of track]", title="DCRS and averaged PES per iteration")
    bottom.plot(100 * np.mean(labelled[0], axis=0), "k:", label="e_0 (original)")
    for i in sorted(labelled):
        if i:
            bottom.plot(100 * np.mean(labelled[i], axis=0), lw=1, label=f"e_{i}")
    bottom.set(xlabel="sector", ylabel="averaged PES [% of track]")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small", ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _error_norm(path: Path, history: list[dict[str, Any]]) -> None:
    it = [h["iteration"] for h in history]
    fig = Figure(figsize=(8, 6))
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(it, [h["error_norm"] for h in history], "o-", label=r"$||e_i||_2$")
    top.plot(it, [h["noise_norm"] for h in history], "s--", label="NRRO of the average alone")
    top.set(ylabel="[track]", title=r"Convergence of $||e_i||_2$")
    bottom.plot(it, [h["rro_3sigma_pct"] for h in history], "o-", label="RRO 3-sigma, estimated")
    bottom.plot(it, [h["rro_true_3sigma_pct"] for h in history], "s-", label="RRO 3-sigma, true")
    bottom.set(xlabel="iteration", ylabel="[% of track]", ylim=(0, None))
    for ax in (top, bottom):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _spectrum(path: Path, labelled: dict[int, list[np.ndarray]], spin_hz: float) -> None:
    last = max(labelled)
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    for i, style, label in ((0, ":", "original e_0"), (last, "-", f"iteration {last}")):
        revs = np.asarray(labelled[i])
        amp = harmonic_amplitudes(revs, revs.shape[1] // 2)
        ax.semilogy(np.arange(1, amp.size) * spin_hz, amp[1:], style, marker=".",
                    label=f"{label} ({revs.shape[0]} revolutions averaged)")
    ax.set(xlabel="frequency [Hz]", ylabel="amplitude [% of track]", title="Spectrum of the averaged PES")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def plot_ilc(out_dir: str | os.PathLike, result: dict[str, Any], labelled: dict[int, list[np.ndarray]],
             ilc: IlcCompensator, sectors: int, tables: dict[int, np.ndarray] | None = None,
             exact: np.ndarray | None = None) -> list[Path]:
    """Draw Figs. 6-9 into ``out_dir`` (created); returns the files written.

    Parameters
    ----------
    out_dir : directory for the PNG files
    result : the bench's JSON object (its ``history``)
    labelled : revolutions of PES (each ``(sectors,)``) per iteration, 0 being the original PES
    ilc : the compensator after the run (its design and measured response)
    sectors : ``N``
    tables : the DCRS of each iteration as sent (default: only the last, ``ilc.z``)
    exact : the drive's exact S at the learned harmonics (Fig. 6), when known
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spin_hz = ilc.info.spin_hz
    files = [out / f"ilc_{name}.png" for name in ("fig6_convergence", "fig7_dcrs_pes", "fig8_error_norm",
                                                  "fig9_spectrum")]
    _convergence(files[0], ilc, exact)
    _dcrs_pes(files[1], labelled, tables if tables is not None else {ilc.iteration: ilc.z[:sectors]})
    _error_norm(files[2], result["history"])
    _spectrum(files[3], labelled, spin_hz)
    return files

"""Figures of ``hil bench arc --plot DIR``, after Pérez-Arancibia, Tsao & Gibson, Figs. 7-9 (PNG, matplotlib Agg).

- ``arc_fig7_sensitivity.png``: the output sensitivity ``zeta_o = R_o D`` (eq. 10) of the
  one-, two- and three-period designs, whole band (top) and below 1 kHz (bottom);
- ``arc_fig8_psd.png``: PSD of the PES with the baseline, the three-period repetitive and the
  three-period adaptive-repetitive controller (inverse QR-RLS), one panel each;
- ``arc_fig9_histogram.png``: histograms of the PES, baseline against adaptive-repetitive.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.signal
from matplotlib.figure import Figure  # no pyplot: no global backend, no screen

from hil.algorithms.repetitive import RepetitiveDesign
from hil.algorithms.repetitive_analysis import output_sensitivity

LABELS = {"one_period": "one period (120 Hz)", "two_period": "two periods (70, 120 Hz)",
          "three_period": "three periods (70, 120, 407 Hz)"}
TRACES = {"baseline": "baseline", "repetitive": "three-period repetitive",
          "adaptive_repetitive": "three-period adaptive-repetitive (inverse QR-RLS, N_Q = 64)"}


def _sensitivity(path: Path, designs: dict[str, RepetitiveDesign], fs: float) -> None:
    fig = Figure(figsize=(8, 6.5))
    axes = fig.subplots(2, 1)
    for ax, top in zip(axes, (fs / 2, 1000.0), strict=True):
        for name, d in designs.items():
            f = np.linspace(0.5, top, 20000)
            f = np.unique(np.concatenate([f] + [x[x < top] for x in d.notch_hz()]))  # the notches' bottoms
            ax.plot(f, 20 * np.log10(np.abs(output_sensitivity(d, f))), lw=0.7, label=LABELS.get(name, name))
        ax.set(xlabel="frequency [Hz]", ylabel=r"$|\zeta_o|$ [dB]", xlim=(0, top), ylim=(-80, 10))
        ax.grid(True, alpha=0.3)
    axes[0].set_title(r"Output sensitivity $\zeta_o = R_o D$ (eq. 10) of the repetitive designs")
    axes[0].legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _psd(path: Path, traces: dict[str, np.ndarray], fs: float) -> None:
    names = [n for n in TRACES if n in traces]
    fig = Figure(figsize=(8, 2.4 * len(names) + 0.6))
    axes = fig.subplots(len(names), 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, names, strict=True):
        x = 100 * np.asarray(traces[name], dtype=float).ravel()
        f, pxx = scipy.signal.welch(x, fs=fs, nperseg=4096)
        ax.semilogy(f, pxx, lw=0.7)
        ax.set(ylabel="PSD [(% track)$^2$/Hz]", title=f"{TRACES[name]}: 3-sigma {3 * np.std(x):.3f} % of track")
        ax.grid(True, alpha=0.3)
    axes[-1].set(xlabel="frequency [Hz]", xlim=(0, fs / 2))
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _histogram(path: Path, traces: dict[str, np.ndarray]) -> None:
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    for name in ("baseline", "adaptive_repetitive"):
        if name in traces:
            x = 100 * np.asarray(traces[name], dtype=float).ravel()
            ax.hist(x, bins=120, density=True, histtype="step", lw=1.2,
                    label=f"{TRACES[name]} (3-sigma {3 * np.std(x):.3f} %)")
    ax.set(xlabel="PES [% of track]", ylabel="density", title="Histogram of the PES")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def plot_arc(directory: str | os.PathLike, designs: dict[str, RepetitiveDesign], traces: dict[str, np.ndarray],
             fs: float) -> list[Path]:
    """Write the figures (see module doc) into ``directory``; returns their paths.

    ``designs``: column name -> design (Fig. 7); ``traces``: ``baseline`` / ``repetitive`` /
    ``adaptive_repetitive`` -> PES [track] (revolutions x sectors or flat) for Figs. 8 and 9.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    if designs:
        paths.append(out / "arc_fig7_sensitivity.png")
        _sensitivity(paths[-1], designs, fs)
    if traces:
        paths.append(out / "arc_fig8_psd.png")
        _psd(paths[-1], traces, fs)
        paths.append(out / "arc_fig9_histogram.png")
        _histogram(paths[-1], traces)
    return paths

"""Plots of a recorded run (``hil report RUN --out DIR``): PNG files drawn with matplotlib's Agg.

Figures, each written only when the run holds what it needs:

- ``three_sigma.png``: PES 3-sigma of each revolution, and RRO / NRRO 3-sigma over a running
  window of the last ``window`` revolutions (:func:`hil.algorithms.stats.pes_stats`);
- ``spectrum.png``: harmonic amplitudes of the repeatable PES of the first and the last
  ``window`` revolutions (:func:`hil.algorithms.stats.harmonic_amplitudes`);
- ``internals.png``: every numeric field of ``internals`` in the ``stats`` telemetry events,
  against ``revolution`` when the event has one, else against time since the start.

Statistics are recomputed from ``pes.f32``, so the figures do not depend on what the
service published.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global backend, no screen

from hil.algorithms.stats import RevolutionAccumulator, harmonic_amplitudes, pes_stats, three_sigma_pct
from hil.core import ParameterError
from hil.runtime.recording import load_run

#: most points drawn per curve of three_sigma.png (revolutions are subsampled beyond it)
MAX_POINTS = 2000
#: most internals fields drawn
MAX_FIELDS = 12


def revolutions(pes: np.ndarray, sample: np.ndarray, sectors: int) -> tuple[np.ndarray, np.ndarray]:
    """Whole revolutions of a recorded PES stream: indices ``(R,)`` and values ``(R, N)``."""
    acc = RevolutionAccumulator(sectors, window=1)
    breaks = np.flatnonzero(np.diff(sample) != 1) + 1
    done = []
    for start, stop in zip(np.r_[0, breaks], np.r_[breaks, sample.size], strict=True):
        if stop > start:
            done += acc.feed(int(sample[start]), pes[start:stop])
    index = np.array([r for r, _ in done], dtype=np.int64)
    return index, np.array([v for _, v in done]).reshape(-1, sectors)


def _three_sigma(path: Path, index: np.ndarray, revs: np.ndarray, window: int) -> None:
    rows = np.unique(np.linspace(0, len(revs) - 1, min(len(revs), MAX_POINTS)).astype(int))
    split = np.array([[pes_stats(revs[max(0, i - window + 1): i + 1])[k]
                       for k in ("rro_3sigma_pct", "nrro_3sigma_pct")] for i in rows])
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    ax.plot(index[rows], [three_sigma_pct(revs[i]) for i in rows], label="PES (one revolution)")
    ax.plot(index[rows], split[:, 0], label=f"RRO (last {window} revolutions)")
    ax.plot(index[rows], split[:, 1], label=f"NRRO (last {window} revolutions)")
    ax.set(xlabel="revolution", ylabel="3-sigma [% of track]", title="PES 3-sigma per revolution")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def _spectrum(path: Path, revs: np.ndarray, window: int, spin_hz: float) -> None:
    m = max(1, min(window, len(revs) // 2))
    harmonic = np.arange(revs.shape[1] // 2 + 1)
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    for part, label in ((revs[:m], "first"), (revs[-m:], "last")):
        amp = harmonic_amplitudes(part, revs.shape[1] // 2)
        rro = pes_stats(part)["rro_3sigma_pct"]
        ax.semilogy(harmonic[1:], amp[1:], marker=".",
                    label=f"{label} {m} revolutions (RRO 3-sigma {rro:.2f} %)")
    ax.set(xlabel=f"harmonic (x {spin_hz:.2f} Hz)", ylabel="amplitude [% of track]",
           title="Repeatable PES spectrum, before / after")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=100)


def _internals(telemetry: list[dict[str, Any]], t0: float) -> tuple[str, dict[str, tuple[list, list]]]:
    """Numeric internals of the stats events: x-axis label and ``{field: (x, y)}``."""
    events = [e for e in telemetry if e.get("kind") == "stats" and isinstance(e.get("data"), dict)
              and isinstance(e["data"].get("internals"), dict)]
    by_revolution = bool(events) and all(isinstance(e["data"].get("revolution"), int | float) for e in events)
    series: dict[str, tuple[list, list]] = {}
    for e in events:
        x = e["data"]["revolution"] if by_revolution else e.get("t", t0) - t0
        for name, value in e["data"]["internals"].items():
            if isinstance(value, int | float):
                xs, ys = series.setdefault(name, ([], []))
                xs.append(x)
                ys.append(float(value))
    return ("revolution" if by_revolution else "time since start [s]"), series


def _internals_figure(path: Path, xlabel: str, series: dict[str, tuple[list, list]], method: str) -> None:
    names = sorted(series)[:MAX_FIELDS]
    fig = Figure(figsize=(8, 1.6 * len(names) + 1))
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, names, strict=True):
        ax.plot(*series[name], marker="." if len(series[name][0]) < 50 else None)
        ax.set_ylabel(name, rotation=0, ha="right")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(xlabel)
    axes[0].set_title(f"Internals of {method or 'the method'}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def report_main(run_dir: str | os.PathLike, out_dir: str | os.PathLike, window: int = 16) -> list[Path]:
    """Draw the figures of a recorded run into ``out_dir`` (created); returns the files written.

    ``window`` (>= 2) is the number of revolutions of the RRO/NRRO split and of each spectrum.
    """
    if window < 2:
        raise ParameterError("window", window, ">= 2 revolutions")
    run = load_run(run_dir)
    meta = run["meta"]
    drive = meta["drive"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    index, revs = revolutions(run["pes"], run["pes_sample"], int(drive["sectors"]))
    if len(revs):
        _three_sigma(out / "three_sigma.png", index, revs, window)
        _spectrum(out / "spectrum.png", revs, window, drive["fs_hz"] / drive["sectors"])
        written += [out / "three_sigma.png", out / "spectrum.png"]
    xlabel, series = _internals(run["telemetry"], meta.get("start_time_unix", 0.0))
    if series:
        method = meta.get("config", {}).get("method", "") if isinstance(meta.get("config"), dict) else ""
        _internals_figure(out / "internals.png", xlabel, series, str(method))
        written.append(out / "internals.png")
    return written

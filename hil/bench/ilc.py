"""``hil bench ilc``: the DCRS learning of Graham & de Callafon (2006) over the link, in lockstep.

The drive runs in its own process. As ``hil run --method ilc`` does, the bench commissions it
(:mod:`hil.bench.product`: S measured within the PES budget, the floor estimated) and builds the
compensator from that model (:func:`hil.algorithms.design.design_ilc`: learning filter from the
measured S, eqs. 15, 17-18, robust check 22/24; stop rule from the estimated floor); ``--model truth``
designs from the oracle model instead, and by default both legs run on the same drive and seed so
that ``final_pes_3sigma_pct`` stands beside ``oracle_final_pes_3sigma_pct``. Each table's PES is split
into RRO/NRRO over its own revolutions (:func:`~hil.algorithms.stats.pes_stats`); the last table (or
the one in effect when the stop rule ended learning) is then frozen and measured over
``verify_revolutions``. Every figure is in percent of track pitch and is set beside:

- the floor: the same drive, same noise seed, repeatable content off, over the same
  revolutions (so the NRRO change is the compensator's, not the sampling's);
- the truth the drive knows: the repeatable PES a table leaves, ``S (rro - z)`` at the
  harmonics with the drive's exact S and the table as sent (quantised to the REF LSB).
  An estimate from ``M`` revolutions carries the NRRO over ``sqrt(M)``; below about that
  level ``rro_3sigma_pct`` scatters (it is clipped at 0) and the truth is the figure.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.base import ZeroInjection
from hil.algorithms.registry import build
from hil.algorithms.stats import RevolutionAccumulator, pes_stats, three_sigma_pct
from hil.core import Channel, ParameterError
from hil.model.response import all_harmonics
from hil.protocol.codec import quantise
from hil.protocol.link import Link
from hil.runtime.loop import CompensatorLoop

from . import add_model_args, print_result, progress
from .harness import drive_process
from .product import bench_model, oracle_comparison

SETTLE_REVOLUTIONS = 2  # revolutions skipped after engaging
TARGET_ITERATION = 4  # the targets are read after this many iterations


_progress = progress("ilc")


def true_rro(sensitivity: np.ndarray, rro: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Repeatable PES left by ``table``: ``S (rro - table)`` at the harmonics, one revolution [track]."""
    n = rro.size
    h = all_harmonics(n)
    spectrum = np.zeros(n, dtype=complex)
    spectrum[h] = sensitivity * np.fft.fft(rro - table)[h]
    spectrum[n - h] = np.conj(spectrum[h])
    return np.fft.ifft(spectrum).real


def _largest(rro: np.ndarray, count: int = 4) -> dict[int, float]:
    """The ``count`` harmonics holding most of ``rro``, each with the 3-sigma of its line alone [% of track]."""
    n = rro.size
    h = all_harmonics(n)
    # a cos(2 pi k t / N + p) has |X_k| / N = a / 2 and sigma a / sqrt(2); at Nyquist |X| / N = a = sigma
    sigma = np.abs(np.fft.fft(rro)[h]) / n * np.where(2 * h == n, 1.0, np.sqrt(2))
    top = np.argsort(sigma)[::-1][:count]
    return {int(h[k]): round(float(300 * sigma[k]), 3) for k in top}


def _row(iteration: int, revs: np.ndarray, floor: np.ndarray, truth: np.ndarray, gamma: float) -> dict:
    s, f = pes_stats(revs), pes_stats(floor)
    m, n = revs.shape
    return {"iteration": iteration, "revolutions": m, "gamma": round(gamma, 4),  # the step that made this table
            **{k: round(v, 4) for k, v in s.items()},
            "rro_true_3sigma_pct": round(three_sigma_pct(truth), 4),
            "rro_true_largest": _largest(truth),
            "floor_nrro_3sigma_pct": round(f["nrro_3sigma_pct"], 4),
            "nrro_change_pct": round(100 * (s["nrro_3sigma_pct"] / f["nrro_3sigma_pct"] - 1), 2),
            "error_norm": round(float(np.linalg.norm(revs.mean(0))), 6),
            # ||e_i|| of the NRRO alone in an M-revolution mean: the floor ||e_i|| can reach
            "noise_norm": round(float(np.sqrt((n - 1) * (s["nrro_3sigma_pct"] / 300) ** 2 / m)), 6)}


def bench_ilc(preset: str = "graham2006", iterations: int = 6, seed: int = 1, plant_index: int = 0,
              plot: str | None = None, gamma: float = 1.0, revolutions: int = 16, averaging: int = 8,
              verify_revolutions: int = 64, baseline_revolutions: int = 32, model: str = "commission",
              oracle: bool = True) -> dict:
    """ILC designed from ``model`` (``commission`` or ``truth``) for up to ``iterations`` iterations, then the
    last table measured; with ``oracle`` (and ``model="commission"``) the same run designed from the truth
    follows on a fresh drive of the same seed. Returns the bench's JSON object."""
    result = _ilc_leg(preset, iterations, seed, plant_index, plot, gamma, revolutions, averaging,
                      verify_revolutions, baseline_revolutions, model)
    if oracle and model == "commission":
        _progress("the same run designed from the oracle model (--model truth)")
        truth = _ilc_leg(preset, iterations, seed, plant_index, None, gamma, revolutions, averaging,
                         verify_revolutions, baseline_revolutions, "truth")
        result["oracle_final_pes_3sigma_pct"] = truth["final_pes_3sigma_pct"]
        result["oracle_final_over_floor"] = truth["final_over_floor"]
        # the two legs end at different drive revolutions (commissioning takes drive time): each is
        # judged against its own floor over its own revolutions, and the ratios are compared
        result.update(oracle_comparison(result["final_over_floor"], truth["final_over_floor"]))
    return result


def _ilc_leg(preset: str, iterations: int, seed: int, plant_index: int, plot: str | None, gamma: float,
             revolutions: int, averaging: int, verify_revolutions: int, baseline_revolutions: int,
             source: str) -> dict:
    if iterations < 1:
        raise ParameterError("iterations", iterations, ">= 1")
    p = load_preset(preset)
    n = p.sectors
    extra = ("--plant-index", str(plant_index)) if plant_index else ()
    labelled: dict[int, list[np.ndarray]] = {}  # iteration -> its revolutions (baseline: 0)
    index: dict[int, list[int]] = {}  # iteration -> drive revolution indices of those
    tables: dict[int, np.ndarray] = {0: np.zeros(n)}
    gammas: dict[int, float] = {0: 0.0}
    with drive_process(preset, "lockstep", seed=seed, extra=extra) as (_, url):
        drive_model = bench_model(source, url, preset, seed, plant_index, tag="bench ilc")
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=n)
            acc = RevolutionAccumulator(n, window=1)
            info = loop.info
            ilc = build("ilc", info, loop.lookahead, {"step_size": gamma, "revolutions": revolutions,
                                                      "averaging": averaging}, drive_model)
            switches: list[tuple[int, int]] = [(0, 0)]  # (first sample of a table, its iteration)
            state: dict[str, Any] = {"engaged_ilc": False, "last": iterations}

            def on_pes(k: int, pes: np.ndarray) -> bool:
                for r, row in acc.feed(k, pes):
                    state.setdefault("first", r)
                    if r < state["first"] + SETTLE_REVOLUTIONS:
                        continue
                    if not state["engaged_ilc"]:
                        labelled.setdefault(0, []).append(row)
                        index.setdefault(0, []).append(r)
                        if len(labelled[0]) == baseline_revolutions:
                            loop.switch(ilc)
                            state["engaged_ilc"] = True
                            _progress(f"baseline done at revolution {r}; learning")
                        continue
                    start, it = switches[-1]
                    if it and r * n >= start + ilc.settle * n:
                        labelled.setdefault(it, []).append(row)
                        index.setdefault(it, []).append(r)
                if state["engaged_ilc"] and ilc.iteration != switches[-1][1]:
                    switches.append((ilc.table_start, ilc.iteration))
                    tables[ilc.iteration] = quantise(ilc.z, info.ref_lsb_track)[0] * info.ref_lsb_track
                    gammas[ilc.iteration] = ilc.gamma
                    _progress(f"iteration {ilc.iteration} (gamma {ilc.gamma:.3f}, table from sample {ilc.table_start})")
                    if ilc.iteration == iterations:
                        ilc.freeze()  # the last table stays: measure it over verify_revolutions
                if state["engaged_ilc"] and ilc.phase == "converged" and state["last"] == iterations \
                        and ilc.iteration < iterations:
                    state["last"] = ilc.iteration  # the stop rule ended learning: measure this table
                    _progress(f"converged at iteration {ilc.iteration} (the design's stop rule)")
                    ilc.freeze()
                return len(labelled.get(state["last"], [])) >= verify_revolutions

            loop.run_engaged(ZeroInjection(info, loop.lookahead, Channel.REF), on_pes, seconds=600,
                             tail_revolutions=0)
    iterations = state["last"]
    # the floor over the same revolutions, and the drive's truth
    end_rev = max(index[iterations]) + 1
    floor = EmulatedDrive(p, seed=seed, plant_index=plant_index, repeatable=False).run(end_rev * n).reshape(-1, n)
    truth = EmulatedDrive(p, seed=seed, plant_index=plant_index)
    s_true = DriveModel.from_preset(p, plant_index).sensitivity(all_harmonics(n) * p.spin_hz)
    history = [_row(i, np.array(labelled[i]), floor[index[i]],
                    true_rro(s_true, truth.truth(index[i][-1])["rro_track"], tables[i]), gammas[i])
               for i in sorted(labelled) if len(labelled[i]) >= 2]
    base, final = history[0], history[-1]
    at = next((h for h in history if h["iteration"] == min(TARGET_ITERATION, iterations)), final)
    d = ilc.design
    floor_final = pes_stats(floor[index[iterations]])

    def reduction(key: str) -> float:
        return round(100 * (1 - at[key] / base[key]), 2)

    result = {
        "method": "ilc", "preset": preset, "seed": seed, "plant_index": plant_index, "model": source,
        "revolutions": revolutions, "averaging": averaging, "step_size": gamma,
        "baseline_pes_3sigma_pct": base["pes_3sigma_pct"],
        "baseline_rro_3sigma_pct": base["rro_3sigma_pct"],
        "baseline_rro_true_3sigma_pct": base["rro_true_3sigma_pct"],
        "floor_pes_3sigma_pct": round(floor_final["pes_3sigma_pct"], 4),
        "floor_nrro_3sigma_pct": round(floor_final["nrro_3sigma_pct"], 4),
        "final_pes_3sigma_pct": final["pes_3sigma_pct"],
        "final_over_floor": round(final["pes_3sigma_pct"] / floor_final["pes_3sigma_pct"], 4),
        "final_rro_3sigma_pct": final["rro_3sigma_pct"],
        "final_rro_true_3sigma_pct": final["rro_true_3sigma_pct"],
        "final_nrro_change_pct": final["nrro_change_pct"],
        "nrro_change_vs_baseline_pct": round(100 * (final["nrro_3sigma_pct"] / base["nrro_3sigma_pct"] - 1), 2),
        f"rro_true_reduction_at_{at['iteration']}_pct": reduction("rro_true_3sigma_pct"),
        f"rro_reduction_at_{at['iteration']}_pct": reduction("rro_3sigma_pct"),
        "drive_revolutions": end_rev,
        "modified_harmonics": {int(k): v for k, v in sorted(d.modified.items())},
        "worst_case_contraction": round(d.worst_case, 4),
        "lookahead_samples": loop.lookahead,
        "clamped_samples": loop.counters.clamped,
        "history": history,
    }
    if plot:
        from .ilc_plots import plot_ilc

        result["figures"] = [str(f) for f in plot_ilc(plot, result, labelled, ilc, n, tables,
                                                      s_true[ilc.harmonics - 1])]
    return result


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="graham2006")
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--plant-index", type=int, default=0, help="run on an uncertain plant (model error)")
    p.add_argument("--gamma", type=float, default=1.0, help="learning step size gamma in (0, 2)")
    p.add_argument("--revolutions", type=int, default=16, help="M: revolutions averaged per iteration")
    p.add_argument("--averaging", type=int, default=8, help="gamma_i = gamma / min(i + 1, averaging)")
    p.add_argument("--verify-revolutions", type=int, default=64, help="revolutions measuring the final table")
    p.add_argument("--plot", default=None, help="directory for the paper's figures (PNG)")
    add_model_args(p)


def main(args: argparse.Namespace) -> int:
    return print_result(bench_ilc(args.preset, args.iterations, args.seed, args.plant_index, args.plot, args.gamma,
                                  args.revolutions, args.averaging, args.verify_revolutions, model=args.model,
                                  oracle=not args.no_oracle), args.json)

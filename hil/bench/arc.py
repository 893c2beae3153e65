"""``hil bench arc``: multiple-period adaptive-repetitive control (Pérez-Arancibia, Tsao, Gibson) over the link.

Lockstep runs of the drive in its own process with the feedback compensator answering ``L``
samples ahead (``L`` is in the plant it is designed for). The product leg commissions the drive
over the link (:mod:`hil.bench.product`) and designs with :func:`hil.algorithms.design.design_arc`
as ``hil run --method arc`` does; ``oracle`` runs the same design from the oracle model. Each
reports its final PES 3-sigma and the margins on the fitted model and on the true plant (``Q`` as
adapted). On demand: the paper's Table I (``rows``) and Table II (``locations``) on the commissioned
model, ``theory`` (the disturbance model's predictions, the Wiener ``Q`` of eq. 28, the H2 floor),
and ``realtime``: the design against a real-time drive at each look-ahead of
``REALTIME_LOOKAHEADS`` (on-time fraction, PES 3-sigma, the loop's time split, turnaround).

What every figure means: ``docs/benches.md`` ("hil bench arc").
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.model import DriveModel
from firmware_sim.preset import Preset, load_preset
from hil.algorithms.arc import ArcCompensator, wiener_q
from hil.algorithms.base import ZeroInjection
from hil.algorithms.margins import MARGIN_FLOOR, loop_margins, margin_grid
from hil.algorithms.registry import build
from hil.algorithms.repetitive import plant_from_model
from hil.algorithms.repetitive_analysis import minimum_variance_floor
from hil.algorithms.stats import pes_stats
from hil.core import ParameterError
from hil.runtime.loop import LinkFault

from . import add_model_args, print_result, progress
from .harness import drive_process, lockstep_run, on_time_fraction, realtime_extra
from .product import bench_model, oracle_comparison
from .truth import truth_model

PERIODS = {"one_period": (78,), "two_period": (78, 134), "three_period": (78, 134, 23)}
PAPER = {"margin_weight": 0.0}  # eq. (28) alone
ROWS = {"no_q": ("none", 0, {}), "qrrls_16": ("qrrls", 16, PAPER), "qrrls_64": ("qrrls", 64, PAPER),
        "qrrls_64_margin": ("qrrls", 64, {}), "lms_16": ("lms", 16, {}), "lms_64": ("lms", 64, {}),
        "lms_128": ("lms", 128, {}), "lms_256": ("lms", 256, {})}
#: real-time run: one regressor row per block keeps the inverse QR-RLS within the sample budget
REALTIME = {"adapt": "qrrls", "n_q": 64, "rows_per_update": 1}
REALTIME_LOOKAHEADS = (5, 10, 20, 40, 80)  #: the real-time leg's look-aheads [samples]


_progress = progress("arc")


def _three_sigma(revs: np.ndarray, tail: int) -> float:
    return round(pes_stats(revs[-tail:])["pes_3sigma_pct"], 4)


def _pct(variance: float) -> float:
    return round(300 * float(np.sqrt(variance)), 4)


def disturbance_spectrum(p: Preset, model: DriveModel):
    """Spectrum of the stochastic disturbance at the PES, ``w = S n_out - R n_in`` (drive's truth).

    Sensor noise and PES ADC rounding through ``S``; coloured windage force and the drive's own
    DAC rounding through ``R`` (rounding as white noise of variance ``lsb^2/12``).
    """
    fs = p.fs_hz
    a = np.exp(-2 * np.pi * p.force_noise_hz / fs)
    out_var = p.sensor_noise_track ** 2 + (p.pes_range_track / 2048) ** 2 / 12
    dac_var = (p.dac_full_scale / 2 ** (p.dac_bits - 1)) ** 2 / 12

    def spectrum(freq_hz: np.ndarray) -> np.ndarray:
        colour = (1 - a * a) / np.abs(1 - a * np.exp(-2j * np.pi * freq_hz / fs)) ** 2
        return (np.abs(model.sensitivity(freq_hz)) ** 2 * out_var
                + np.abs(model.process_sensitivity(freq_hz)) ** 2 * (p.force_noise ** 2 * colour + dac_var))

    return spectrum


def _margins(design, model, comp: ArcCompensator | None = None) -> dict:
    q = None if comp is None or not np.any(comp.theta) else comp.q_response(margin_grid(design))
    m = loop_margins(design, model, q_response=q)
    return {"gain_margin_db": round(m.gain_db, 3), "phase_margin_deg": round(m.phase_deg, 3)}


def _theory(p: Preset, model: DriveModel, designs: dict, lookahead: int) -> dict:
    spectrum = disturbance_spectrum(p, model)
    f = (np.arange(1 << 15) + 0.5) * p.fs_hz / (1 << 16)
    phi = spectrum(f)
    out = {"baseline_nrro_3sigma_pct": _pct(np.mean(phi)),
           "h2_floor_3sigma_pct": _pct(minimum_variance_floor(plant_from_model(model, lookahead), spectrum))}
    for col, design in designs.items():
        th = 2 * np.pi * f / p.fs_hz
        zeta = design.r_o(th) * design.d(th)
        out[col] = {"no_q": _pct(np.mean(np.abs(zeta) ** 2 * phi)),
                    **{f"wiener_{n}": _pct(wiener_q(design, spectrum, n)[1]) for n in (16, 64)}}
    return out


def _realtime(preset: str, make, seconds: float, lookahead: int, seed: int, rt_priority: int,
              busy_poll: bool = False) -> dict:
    """``seconds`` of real time against the drive at ``lookahead``: its own late count over the samples engaged,
    the PES 3 sigma of the last revolutions, and the loop's time split and turnaround."""
    from hil.algorithms.stats import RevolutionAccumulator
    from hil.protocol.link import Link
    from hil.runtime.loop import CompensatorLoop
    from hil.runtime.priority import raise_priority, restore_priority

    with drive_process(preset, "realtime", seed=seed, seconds=seconds + 60,
                       extra=realtime_extra(rt_priority, busy_poll)) as (_, url):
        sched = raise_priority(rt_priority)
        link = Link.open(url)
        try:
            loop = CompensatorLoop(link, lookahead=lookahead, busy_poll=busy_poll)
            comp = make(loop.info, loop.lookahead)
            # the design took seconds of real time: the PES queued meanwhile is stale, and engaging behind it
            # tripped the drive's watchdog before the first block; a new loop reads DRIVE_INFO past it
            loop = CompensatorLoop(link, lookahead=lookahead, busy_poll=busy_poll)
            acc = RevolutionAccumulator(loop.info.sectors, window=1)
            rows = []
            t_end = time.perf_counter() + seconds

            def on_pes(k, pes):
                rows.extend(row for _, row in acc.feed(k, pes))
                return time.perf_counter() >= t_end

            counters = loop.run_engaged(comp, on_pes, seconds=seconds + 5)
        finally:
            link.close()
            restore_priority()
    late, served = counters.get("drive_late", 0), counters["computed_samples"]  # both with the tail
    split = {k: v for k, v in counters.items() if k.endswith("_us_per_sample") or k.startswith("turnaround_us")}
    return {"lookahead_samples": loop.lookahead, "seconds": seconds, "scheduling": sched, "busy_poll": busy_poll,
            "samples": served,
            "on_time_fraction": on_time_fraction(late, served), "late_samples": late,
            "lost": counters["pes_lost"] + counters.get("drive_lost", 0),
            **({k: round(v, 4) for k, v in pes_stats(np.array(rows)[-min(200, len(rows) // 2):]).items()
                if k in ("pes_3sigma_pct", "max_abs_pes_pct")} if len(rows) > 1 else {"pes_3sigma_pct": None}),
            **split, "compensator": comp}


def compute_cost(preset: str = "perez2008", lookahead: int = 5, samples: int = 6000, block: int = 40,
                 repeats: int = 3) -> dict:
    """CPU time per PES sample of ``ArcCompensator.process`` (three periods, N_Q = 64, inverse QR-RLS, the
    margin guard off), compiled core and numpy reference side by side, best of ``repeats``, on random PES in
    blocks of ``block`` (``time.process_time``: other jobs on the machine do not count)."""
    p = load_preset(preset)
    info = EmulatedDrive(p).info
    plant = plant_from_model(DriveModel.from_preset(p), lookahead)
    pes = 0.02 * np.random.default_rng(0).standard_normal(samples + block)
    out = {}
    for core in ("compiled", "numpy"):
        best = np.inf
        for _ in range(repeats):
            comp = ArcCompensator(info, lookahead, plant, periods=PERIODS["three_period"], adapt="qrrls", n_q=64,
                                  core=core)
            comp.prime(0)
            comp.process(0, pes[:block])
            t0 = time.process_time()
            for i in range(block, samples, block):
                comp.process(i, pes[i:i + block])
            best = min(best, (time.process_time() - t0) / (samples - block))
        out["compute_us_per_sample" + ("" if core == "compiled" else "_numpy")] = round(best * 1e6, 1)
    out["compute_ratio_numpy_over_compiled"] = round(out["compute_us_per_sample_numpy"]
                                                     / out["compute_us_per_sample"], 2)
    return out


def bench_arc(preset: str = "perez2008", seconds: float = 10.0, lookahead: int = 5, seed: int = 1,
              rows: tuple[str, ...] = (), locations: int = 0, tail_revolutions: int = 600,
              plot: str | None = None, realtime_seconds: float = 10.0,
              realtime_lookaheads: tuple[int, ...] = REALTIME_LOOKAHEADS,
              rt_priority: int = 0, model: str = "commission", oracle: bool = True, busy_poll: bool = False,
              params: dict | None = None) -> dict:
    """The product's design from the commissioned model (and the oracle's), then optionally the paper's
    Table I (``rows``) / Table II (``locations``) on the same model; ``seconds`` of drive time per run.

    ``realtime_seconds`` > 0 adds a real-time run of the product's design at each of ``realtime_lookaheads``;
    ``plot`` a directory for the paper's Fig. 7-9 (PNG).
    """
    p = load_preset(preset)
    n = p.sectors
    revs = max(int(seconds * p.spin_hz), tail_revolutions + 1)
    tail = min(tail_revolutions, revs // 2)
    true_model = DriveModel.from_preset(p)  # the drive's truth: scoring (margins, theory) only
    info = EmulatedDrive(p).info
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown rows {unknown}: {', '.join(ROWS)}")
    with drive_process(preset, "lockstep", seed=seed) as (_, url):
        drive_model = bench_model(model, url, preset, seed, tag="bench arc")

    def arc(periods, adapt="none", n_q=1, **extra):
        return lambda i, la: ArcCompensator(i, la, drive_model, periods=periods, adapt=adapt, n_q=max(n_q, 1),
                                            **extra)

    def product(source_model, **overrides):
        return lambda i, la: build("arc", i, la, {**(params or {}), **overrides}, source_model)

    def run(make, s=seed, rro_seed=None):
        t0 = time.perf_counter()
        extra = () if rro_seed is None else ("--rro-seed", str(rro_seed))
        kept = {}

        def keep(i, la):
            kept["comp"] = make(i, la)
            return kept["comp"]

        out = lockstep_run(preset, keep, revs, lookahead, seed=s, extra=extra)
        return out, kept["comp"], time.perf_counter() - t0

    base, zero, _ = run(lambda i, la: ZeroInjection(i, la))
    if zero.lookahead != lookahead:  # the link's look-ahead is a whole number of batches
        _progress(f"look-ahead {lookahead} asked, {zero.lookahead} run (whole batches of the link)")
        lookahead = zero.lookahead
    floor_drive = EmulatedDrive(p, seed=seed, repeatable=False, periodic=False)
    floor = floor_drive.run(revs * n).reshape(-1, n)
    result = {"method": "arc", "preset": preset, "model": model, "lookahead_samples": lookahead,
              "seconds_per_cell": seconds, "tail_revolutions": tail,
              "baseline_pes_3sigma_pct": _three_sigma(base, tail), "floor_pes_3sigma_pct": _three_sigma(floor, tail)}
    _progress(f"baseline {result['baseline_pes_3sigma_pct']} %, floor {result['floor_pes_3sigma_pct']} %")
    legs = {"product": drive_model}
    if oracle and model == "commission":
        legs["oracle"] = truth_model(preset, seed=seed)
    for leg, leg_model in legs.items():
        try:
            out, comp, wall = run(product(leg_model))
        except ParameterError as exc:  # the design refused (its margins say why)
            result[leg] = {"refused": str(exc)}
            _progress(f"{leg}: design refused: {exc}")
            continue
        final = _three_sigma(out, tail)
        result[leg] = {"periods": [int(x) for x in comp.design.periods], "adapt": comp.adapt, "n_q": comp.n_q,
                       "final_pes_3sigma_pct": final,
                       "improvement_pct": round(100 * (1 - final / result["baseline_pes_3sigma_pct"]), 2),
                       "margins_model": {k: round(float(v), 3) for k, v in comp.guard.design_margins.items()},
                       "margins_model_with_q": {k: round(float(v), 3) for k, v in comp.guard.margins.items()},
                       "margin_limited_checks": comp.guard.limited,
                       "margins_true": _margins(comp.design, true_model),
                       "margins_true_with_q": _margins(comp.design, true_model, comp)}
        m = result[leg]["margins_true_with_q"]
        result[leg]["margin_floor_met_on_true_plant"] = bool(
            abs(m["gain_margin_db"]) > MARGIN_FLOOR[0] and abs(m["phase_margin_deg"]) > MARGIN_FLOOR[1])
        _progress(f"{leg}: {result[leg]} ({wall:.0f} s)")
    if "final_pes_3sigma_pct" in result.get("product", {}):
        result["final_pes_3sigma_pct"] = result["product"]["final_pes_3sigma_pct"]
        result["improvement_pct_product"] = result["product"]["improvement_pct"]
    if "final_pes_3sigma_pct" in result.get("oracle", {}):
        result["oracle_final_pes_3sigma_pct"] = result["oracle"]["final_pes_3sigma_pct"]
        if "final_pes_3sigma_pct" in result:  # same drive, seed and revolutions: directly comparable
            result.update(oracle_comparison(result["final_pes_3sigma_pct"], result["oracle_final_pes_3sigma_pct"]))
    result.update(compute_cost(preset, lookahead))
    _progress(f"compute: {result['compute_us_per_sample']} us per sample, numpy reference "
              f"{result['compute_us_per_sample_numpy']} us")
    if not rows and not locations and not realtime_seconds:
        return result
    designs = {col: arc(periods)(info, lookahead).design for col, periods in PERIODS.items()}
    result["design"] = {col: {"periods": list(d.periods), "multiples": list(d.multiples),
                              "q_half_spans": [s.q.size // 2 for s in d.stages],
                              "weight_half_spans": [s.w.size // 2 for s in d.stages]} for col, d in designs.items()}
    result["margins"] = {col: _margins(d, true_model) for col, d in designs.items()}
    result["theory"] = _theory(p, true_model, designs, lookahead)
    _progress(f"theory {result['theory']}")
    table: dict[str, dict[str, float]] = {}
    adapted: dict[str, dict[str, dict]] = {}
    traces = {"baseline": base[-tail:]}
    for row in rows:
        adapt, n_q, extra = ROWS[row]
        table[row] = {}
        for col, periods in PERIODS.items():
            out, comp, wall = run(arc(periods, adapt, n_q, **extra))
            table[row][col] = _three_sigma(out, tail)
            if adapt != "none":
                adapted.setdefault(row, {})[col] = {**_margins(comp.design, true_model, comp),
                                                    "q_norm": round(float(np.linalg.norm(comp.theta)), 5)}
            if col == "three_period" and row in ("no_q", "qrrls_64"):
                traces["repetitive" if row == "no_q" else "adaptive_repetitive"] = out[-tail:]
            _progress(f"{row:15s} {col:13s} {table[row][col]:6.3f} %  ({wall:.0f} s)"
                      + (f" margins with Q {adapted[row][col]}" if adapt != "none" else ""))
    if table:
        result["table"] = table
        result["margins_adapted"] = adapted
        all_margins = list(result["margins"].values()) + [m for r in adapted.values() for m in r.values()]
        result["gain_margin_db"] = min(abs(m["gain_margin_db"]) for m in result["margins"].values())
        result["phase_margin_deg"] = min(abs(m["phase_margin_deg"]) for m in result["margins"].values())
        result["phase_margin_deg_with_q"] = min(abs(m["phase_margin_deg"]) for m in all_margins)
        b = result["baseline_pes_3sigma_pct"]
        result["improvement_pct"] = {r: round(100 * (1 - table[r]["three_period"] / b), 2) for r in table}
    locs = []
    three = PERIODS["three_period"]
    for i in range(locations):  # two heads (noise seeds) x three tracks (RRO profiles)
        s, r = seed + 100 + i // 3, 1000 + i
        cells = {"head": i // 3, "track": i % 3, "seed": s, "rro_seed": r}
        for name, make in (("baseline", lambda i_, la: ZeroInjection(i_, la)), ("repetitive", arc(three)),
                           ("qrrls_64", arc(three, "qrrls", 64, **PAPER)),
                           ("qrrls_64_margin", arc(three, "qrrls", 64))):
            cells[name] = _three_sigma(run(make, s, r)[0], tail)
        locs.append(cells)
        _progress(f"location {i}: {cells}")
    result["locations"] = locs
    if realtime_seconds > 0:
        result["realtime"] = []
        for la in realtime_lookaheads:
            _progress(f"real time: {realtime_seconds:.0f} s, look-ahead {la}")
            try:
                rt = _realtime(preset, product(drive_model, **REALTIME), realtime_seconds, la, seed, rt_priority,
                               busy_poll)
            except (LinkFault, RuntimeError) as exc:  # e.g. the drive's watchdog: the answers came too late
                rt = {"lookahead_samples": la, "error": str(exc)}
            else:
                comp = rt.pop("compensator")
                rt["margins"] = _margins(comp.design, true_model)
                rt["margins_with_q"] = _margins(comp.design, true_model, comp)
            if la == lookahead and "final_pes_3sigma_pct" in result:  # the lockstep run at the same look-ahead
                rt["lockstep_pes_3sigma_pct"] = result["final_pes_3sigma_pct"]
            result["realtime"].append(rt)
            _progress(f"real time {rt}")
    if plot:
        from .arc_plots import plot_arc

        result["figures"] = [str(f) for f in plot_arc(plot, designs, traces, p.fs_hz)]
    return result


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="perez2008")
    p.add_argument("--seconds", type=float, default=10.0, help="drive time per table cell")
    p.add_argument("--lookahead", type=int, default=5, help="look-ahead of the lockstep runs [samples]")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rows", default=None, help="the paper's Table I rows, comma-separated, or all (default: none)")
    p.add_argument("--plot", default=None, help="directory for the paper's figures 7-9 (PNG)")
    p.add_argument("--realtime-seconds", type=float, default=10.0,
                   help="length of each real-time run (0: skip the real-time leg)")
    p.add_argument("--realtime-lookaheads", default=",".join(map(str, REALTIME_LOOKAHEADS)),
                   help="the real-time runs' look-aheads [samples], comma-separated (default "
                        f"{','.join(map(str, REALTIME_LOOKAHEADS))})")
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the real-time leg (0: off)")
    p.add_argument("--busy-poll", action="store_true", help="the real-time leg's processes read without waiting")
    p.add_argument("--locations", type=int, default=0, help="RRO profiles/seeds of the Table II comparison")
    add_model_args(p)


def main(args: argparse.Namespace) -> int:
    rows = tuple(r for r in (",".join(ROWS) if args.rows == "all" else args.rows or "").split(",") if r)
    return print_result(bench_arc(args.preset, args.seconds, args.lookahead, args.seed, rows, args.locations,
                                  plot=args.plot, realtime_seconds=args.realtime_seconds,
                                  realtime_lookaheads=args.realtime_lookaheads, rt_priority=args.rt_priority,
                                  model=args.model, oracle=not args.no_oracle, busy_poll=args.busy_poll), args.json)

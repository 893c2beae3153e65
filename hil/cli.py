"""``hil``: the compensator's command line.

    hil demo [--seconds 30] [--lockstep] [--drives 4] [--json]   drive + router + service with ILC
    hil run --link socketcand://127.0.0.1:PORT --method ilc       the service
    hil commission --link URL --out d0.model.npz                   measure the drive, write its model
    hil bench link|ilc|mfxlms|arc|telemetry|faults --json                             benchmarks (figures on stdout)
    hil busload                                                    bus-load budget per preset
    hil ctl|monitor|router ...                                     operator commands, dashboard, zenoh router
    hil report RUN --out DIR                                       figures of a recorded run
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings


def _print(result: dict, as_json: bool) -> int:
    if as_json:
        print(json.dumps(result))
        return 0
    for k, v in result.items():
        if not isinstance(v, (list, dict)):
            print(f"{k:32s} {v}")
    for k, v in result.items():
        if isinstance(v, (list, dict)):
            print(f"{k}:")
            for row in (v if isinstance(v, list) else [{kk: vv} for kk, vv in v.items()]):
                print("  " + json.dumps(row))
    return 0


def _bench_link(args: argparse.Namespace) -> int:
    from hil.bench.link import bench_link

    return _print(bench_link(args.preset, args.seconds, args.revolutions, args.rt_priority,
                             args.realtime_lookahead), args.json)


def _bench_ilc(args: argparse.Namespace) -> int:
    from hil.bench.ilc import bench_ilc

    return _print(bench_ilc(args.preset, args.iterations, args.seed, args.plant_index, args.plot, args.gamma,
                            args.revolutions, args.averaging, args.verify_revolutions), args.json)


def _bench_arc(args: argparse.Namespace) -> int:
    from hil.bench.arc import ROWS, bench_arc

    args.rows = args.rows or ",".join(ROWS)
    return _print(bench_arc(args.preset, args.seconds, args.lookahead, args.seed, tuple(args.rows.split(",")),
                            args.locations, plot=args.plot, realtime_seconds=args.realtime_seconds,
                            realtime_lookahead=args.realtime_lookahead, rt_priority=args.rt_priority), args.json)


def _bench_mfxlms(args: argparse.Namespace) -> int:
    from hil.bench.mfxlms import bench_mfxlms

    compare = tuple(a for a in args.compare.split(",") if a)
    return _print(bench_mfxlms(args.preset, args.plants, args.revolutions, args.harmonics, args.algorithm, compare,
                               args.seed, plot=args.plot), args.json)


def _bench_telemetry(args: argparse.Namespace) -> int:
    from hil.bench.telemetry import bench_telemetry

    return _print(bench_telemetry(args.seconds, args.preset), args.json)


def _bench_faults(args: argparse.Namespace) -> int:
    from hil.bench.faults import bench_faults

    return _print(bench_faults(args.seconds, args.soak, args.fuzz), args.json)


def _busload(args: argparse.Namespace) -> int:
    from hil.bench.link import busload_table

    return _print(busload_table(), args.json)


def _report(args: argparse.Namespace) -> int:
    from hil.bench.report import report_main

    for path in report_main(args.run, args.out):
        print(path)
    return 0


def _parser() -> argparse.ArgumentParser:
    from hil.bench.demo import add_demo_args, demo_main
    from hil.commands.client import add_ctl_args, ctl_main
    from hil.runtime.app import add_commission_args, add_run_args, commission_main, run_main
    from hil.telemetry.monitor import add_monitor_args, monitor_main
    from hil.telemetry.router import add_router_args, router_main

    ap = argparse.ArgumentParser(prog="hil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_demo_args(sub.add_parser("demo", help="drive + router + service with ILC, one command")).set_defaults(
        func=demo_main)
    add_run_args(sub.add_parser("run", help="the compensator service")).set_defaults(func=run_main)
    add_commission_args(sub.add_parser("commission", help="measure the drive and write its model file")).set_defaults(
        func=commission_main)
    add_ctl_args(sub.add_parser("ctl", help="send an operator command to drives")).set_defaults(func=ctl_main)
    add_monitor_args(sub.add_parser("monitor", help="live dashboard of every drive seen")).set_defaults(
        func=monitor_main)
    add_router_args(sub.add_parser("router", help="run a Zenoh router (loopback by default)")).set_defaults(
        func=router_main)
    rep = sub.add_parser("report", help="figures of a recorded run")
    rep.add_argument("run")
    rep.add_argument("--out", required=True)
    rep.set_defaults(func=_report)
    bus = sub.add_parser("busload", help="bus-load budget per preset")
    bus.add_argument("--json", action="store_true")
    bus.set_defaults(func=_busload)

    bsub = sub.add_parser("bench", help="benchmarks: commands that print figures").add_subparsers(
        dest="bench", required=True)
    bl = bsub.add_parser("link", help="lockstep speed, real-time on-time fraction, bus load")
    bl.add_argument("--preset", default="graham2006")
    bl.add_argument("--seconds", type=float, default=60.0, help="real-time run length")
    bl.add_argument("--revolutions", type=int, default=2000, help="lockstep run length")
    bl.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the real-time run (0: off)")
    bl.add_argument("--realtime-lookahead", type=int, default=None,
                    help="the real-time run's look-ahead [samples] (default one revolution)")
    bl.set_defaults(func=_bench_link)
    bi = bsub.add_parser("ilc", help="iterative learning of the DCRS (Graham & de Callafon 2006)")
    bi.add_argument("--preset", default="graham2006")
    bi.add_argument("--iterations", type=int, default=6)
    bi.add_argument("--seed", type=int, default=1)
    bi.add_argument("--plant-index", type=int, default=0, help="run on an uncertain plant (model error)")
    bi.add_argument("--gamma", type=float, default=1.0, help="learning step size gamma in (0, 2)")
    bi.add_argument("--revolutions", type=int, default=16, help="M: revolutions averaged per iteration")
    bi.add_argument("--averaging", type=int, default=8, help="gamma_i = gamma / min(i + 1, averaging)")
    bi.add_argument("--verify-revolutions", type=int, default=64, help="revolutions measuring the final table")
    bi.add_argument("--plot", default=None, help="directory for the paper's figures (PNG)")
    bi.set_defaults(func=_bench_ilc)
    ba = bsub.add_parser("arc", help="multiple-period adaptive-repetitive control (Perez-Arancibia et al.)")
    ba.add_argument("--preset", default="perez2008")
    ba.add_argument("--seconds", type=float, default=10.0, help="drive time per table cell")
    ba.add_argument("--lookahead", type=int, default=5, help="look-ahead of the lockstep runs [samples]")
    ba.add_argument("--seed", type=int, default=1)
    ba.add_argument("--rows", default=None, help="comma-separated table rows (default: all of hil.bench.arc.ROWS)")
    ba.add_argument("--plot", default=None, help="directory for the paper's figures 7-9 (PNG)")
    ba.add_argument("--realtime-seconds", type=float, default=20.0, help="the real-time leg's length (0: skip)")
    ba.add_argument("--realtime-lookahead", type=int, default=80, help="the real-time leg's look-ahead [samples]")
    ba.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the real-time leg (0: off)")
    ba.add_argument("--locations", type=int, default=6, help="RRO profiles/seeds of the Table II comparison")
    ba.set_defaults(func=_bench_arc)
    bm = bsub.add_parser("mfxlms", help="adaptive repetitive control by modified filtered-x LMS (Shahsavari 2014)")
    bm.add_argument("--preset", default="shahsavari2014")
    bm.add_argument("--plants", type=int, default=50, help="uncertain plants (resonances within the preset's %%)")
    bm.add_argument("--revolutions", type=int, default=100)
    bm.add_argument("--harmonics", default=None, help="e.g. 20-42 (default 1..min(190, N/2))")
    bm.add_argument("--algorithm", default="mfxlms", choices=("mfxlms", "lms", "nlms", "rls"))
    bm.add_argument("--compare", default="", help="also run these on plant 0, e.g. lms,nlms,rls")
    bm.add_argument("--seed", type=int, default=1)
    bm.add_argument("--plot", default=None, help="directory for the paper's figures (PNG)")
    bm.set_defaults(func=_bench_mfxlms)
    bt = bsub.add_parser("telemetry", help="telemetry cost and a slow subscriber's effect on the loop")
    bt.add_argument("--preset", default="graham2006")
    bt.add_argument("--seconds", type=float, default=20.0, help="real-time length of each of the three runs")
    bt.set_defaults(func=_bench_telemetry)
    bf = bsub.add_parser("faults", help="the fault matrix: link, process and model faults, fuzzing, access control")
    bf.add_argument("--seconds", type=float, default=180.0, help="time budget of the matrix")
    bf.add_argument("--soak", type=float, default=None, metavar="MINUTES", help="also a bounded soak run")
    bf.add_argument("--fuzz", type=int, default=2000, help="examples per fuzzed input (100000 for the full count)")
    bf.set_defaults(func=_bench_faults)
    from hil.bench.commission import add_commission_args, commission_main

    bc = add_commission_args(bsub.add_parser("commission", help="commission a drive, score the model against truth"))
    bc.set_defaults(func=commission_main)
    for b in (bl, bi, ba, bm, bt, bf, bc):
        b.add_argument("--json", action="store_true", help="print one JSON object")
    return ap


def main(argv: list[str] | None = None) -> int:
    warnings.simplefilter("ignore")
    logging.getLogger("can").setLevel(logging.ERROR)
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["ctl"]:  # options and key=value pairs intermixed: parsed by ctl itself
        from hil.commands.client import ctl_main

        return ctl_main(argv[1:])
    args = _parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

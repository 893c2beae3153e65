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

from hil.cli_checks import UsageError, check, check_ctl, check_numbers, check_router, zenoh_message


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


def _model_args(p: argparse.ArgumentParser) -> None:
    from hil.bench.product import MODEL_SOURCES

    p.add_argument("--model", default="commission", choices=MODEL_SOURCES,
                   help="design from the drive commissioned over the link (default) or from the oracle model")
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle run beside the commissioned one")


def _bench_ilc(args: argparse.Namespace) -> int:
    from hil.bench.ilc import bench_ilc

    return _print(bench_ilc(args.preset, args.iterations, args.seed, args.plant_index, args.plot, args.gamma,
                            args.revolutions, args.averaging, args.verify_revolutions, model=args.model,
                            oracle=not args.no_oracle), args.json)


def _bench_arc(args: argparse.Namespace) -> int:
    from hil.bench.arc import ROWS, bench_arc

    rows = tuple(r for r in (",".join(ROWS) if args.rows == "all" else args.rows or "").split(",") if r)
    return _print(bench_arc(args.preset, args.seconds, args.lookahead, args.seed, rows,
                            args.locations, plot=args.plot, realtime_seconds=args.realtime_seconds,
                            realtime_lookaheads=args.realtime_lookaheads, rt_priority=args.rt_priority,
                            model=args.model, oracle=not args.no_oracle), args.json)


def _bench_mfxlms(args: argparse.Namespace) -> int:
    from hil.bench.mfxlms import bench_mfxlms

    compare = tuple(a for a in args.compare.split(",") if a)
    return _print(bench_mfxlms(args.preset, args.plants, args.revolutions, args.harmonics, args.algorithm, compare,
                               args.seed, plot=args.plot, model=args.model, oracle=not args.no_oracle), args.json)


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
    from hil.report import report_main

    for path in report_main(args.run, args.out):
        print(path)
    return 0


def _parser(cmd: str | None = None) -> argparse.ArgumentParser:
    """The command line; ``cmd`` given: only that subcommand's options are built (and its modules imported:
    ``hil run`` needs the algorithms, ``hil monitor`` does not), else all of them."""
    ap = argparse.ArgumentParser(prog="hil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def command(name: str, help: str, build) -> None:
        parser = sub.add_parser(name, help=help)
        if cmd is None or cmd == name:
            build(parser)

    def demo(p):
        from hil.bench.demo import add_demo_args, demo_main

        add_demo_args(p).set_defaults(func=demo_main)

    def run(p):
        from hil.runtime.app import add_run_args, run_main

        add_run_args(p).set_defaults(func=run_main)

    def commission(p):
        from hil.runtime.app import add_commission_args, commission_main

        add_commission_args(p).set_defaults(func=commission_main)

    def ctl(p):
        from hil.commands.client import add_ctl_args, ctl_main

        add_ctl_args(p).set_defaults(func=ctl_main)

    def monitor(p):
        from hil.telemetry.monitor import add_monitor_args, monitor_main

        add_monitor_args(p).set_defaults(func=monitor_main)

    def router(p):
        from hil.telemetry.router import add_router_args, router_main

        add_router_args(p).set_defaults(func=router_main)

    def report(p):
        p.add_argument("run")
        p.add_argument("--out", required=True)
        p.set_defaults(func=_report)

    def busload(p):
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=_busload)

    command("demo", "drive + router + service with ILC, one command", demo)
    command("run", "the compensator service", run)
    command("commission", "measure the drive and write its model file", commission)
    command("ctl", "send an operator command to drives", ctl)
    command("monitor", "live dashboard of every drive seen", monitor)
    command("router", "run a Zenoh router (loopback by default)", router)
    command("report", "figures of a recorded run", report)
    command("busload", "bus-load budget per preset", busload)
    command("bench", "benchmarks: commands that print figures", _bench_parsers)
    return ap


def _bench_parsers(parser: argparse.ArgumentParser) -> None:
    bsub = parser.add_subparsers(dest="bench", required=True)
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
    _model_args(bi)
    bi.set_defaults(func=_bench_ilc)
    ba = bsub.add_parser("arc", help="multiple-period adaptive-repetitive control (Perez-Arancibia et al.)")
    ba.add_argument("--preset", default="perez2008")
    ba.add_argument("--seconds", type=float, default=10.0, help="drive time per table cell")
    ba.add_argument("--lookahead", type=int, default=5, help="look-ahead of the lockstep runs [samples]")
    ba.add_argument("--seed", type=int, default=1)
    ba.add_argument("--rows", default=None, help="the paper's Table I rows, comma-separated, or all (default: none)")
    ba.add_argument("--plot", default=None, help="directory for the paper's figures 7-9 (PNG)")
    ba.add_argument("--realtime-seconds", type=float, default=10.0,
                    help="length of each real-time run (0: skip the real-time leg)")
    ba.add_argument("--realtime-lookaheads", default="5,10,20,40,80",
                    help="the real-time runs' look-aheads [samples], comma-separated (default 5,10,20,40,80)")
    ba.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the real-time leg (0: off)")
    ba.add_argument("--locations", type=int, default=0, help="RRO profiles/seeds of the Table II comparison")
    _model_args(ba)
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
    _model_args(bm)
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
    from hil.bench.methods import add_methods_args, methods_main

    bq = add_methods_args(bsub.add_parser("methods", help="every method with its defaults on a commissioned drive"))
    bq.set_defaults(func=methods_main)
    for b in (bl, bi, ba, bm, bt, bf, bc):
        b.add_argument("--json", action="store_true", help="print one JSON object")


def _prog(argv: list[str]) -> str:
    words = [a for a in argv[:2] if not a.startswith("-")]
    return "hil " + " ".join(words[:2] if words[:1] == ["bench"] else words[:1]) if words else "hil"


def main(argv: list[str] | None = None) -> int:
    """``hil``: bad input is one line on stderr and exit status 2, never a traceback
    (``HIL_DEBUG=1`` re-raises unexpected errors)."""
    import os

    argv = sys.argv[1:] if argv is None else argv
    prog = _prog(argv)
    try:
        return _main(argv)
    except UsageError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (hil busload | head): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:  # noqa: BLE001 - one line instead of a traceback; HIL_DEBUG=1 for it
        if os.environ.get("HIL_DEBUG"):
            raise
        import zenoh

        from hil.core import ParameterError

        if isinstance(exc, ParameterError):  # a parameter out of its range: names the field and the range
            print(f"{prog}: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, zenoh.ZError):
            print(f"{prog}: zenoh: {zenoh_message(exc)}", file=sys.stderr)
            return 2 if "connect" in str(exc).lower() else 1
        where = _link_error(exc)
        if where is not None:
            print(f"{prog}: --link: {where}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        print(f"{prog}: {type(exc).__name__}: {exc} (HIL_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1


def _link_error(exc: BaseException) -> str | None:
    """Where an error raised while opening the CAN link came from (python-can), else ``None``."""
    import traceback

    for frame in reversed(traceback.extract_tb(exc.__traceback__)):
        name = frame.filename.replace("\\", "/")
        if "/can/" in name or name.endswith("hil/protocol/link.py"):
            return "the CAN link failed"
    return None


class _BenchProgress(logging.Formatter):
    """``[bench <name>] message``: the benches' progress records (``hil.bench.progress``) on stderr."""

    def format(self, record: logging.LogRecord) -> str:
        return f"[bench {record.name.rsplit('.', 1)[-1]}] {record.getMessage()}"


def _show_progress() -> None:
    """One stderr handler for the benches' progress (stdout stays for results), installed once."""
    bench = logging.getLogger("hil.bench")
    if not any(isinstance(h.formatter, _BenchProgress) for h in bench.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_BenchProgress())
        bench.addHandler(handler)
    bench.setLevel(logging.INFO)
    bench.propagate = False


def _main(argv: list[str]) -> int:
    warnings.simplefilter("ignore")
    logging.getLogger("can").setLevel(logging.ERROR)
    _show_progress()
    if argv[:1] == ["ctl"]:  # options and key=value pairs intermixed: parsed by ctl itself
        from hil.commands.client import add_ctl_args, ctl_main
        from hil.telemetry.zenoh_config import cli_args

        args = cli_args(argv[1:], "hil ctl", add_ctl_args)
        check_numbers(args)
        check_ctl(args)
        check_router(args)
        return ctl_main(args)
    args = _parser(argv[0] if argv else None).parse_args(argv)
    check(args)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

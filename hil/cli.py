"""``hil``: the compensator's command line.

    hil demo [--seconds 30] [--lockstep] [--drives 4] [--json]   drive + router + service with ILC
    hil run --link socketcand://127.0.0.1:PORT --method ilc       the service
    hil commission --link URL --out d0.model.npz                   measure the drive, write its model
    hil bench link|ilc|mfxlms|arc|commission|methods|... --json benchmarks (figures on stdout)
    hil busload                                                    bus-load budget per preset
    hil ctl|monitor|router ...                                     operator commands, dashboard, zenoh router
    hil report RUN --out DIR                                       figures of a recorded run
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import warnings

from hil.cli_checks import UsageError, check, check_ctl, check_numbers, check_router, zenoh_message

#: ``hil bench NAME``: the module (its ``add_args(parser)`` and ``main(args)``) and its one-line help
BENCHES = {
    "link": ("hil.bench.link", "lockstep speed, real-time on-time fraction, bus load"),
    "ilc": ("hil.bench.ilc", "iterative learning of the DCRS (Graham & de Callafon 2006)"),
    "arc": ("hil.bench.arc", "multiple-period adaptive-repetitive control (Perez-Arancibia et al.)"),
    "mfxlms": ("hil.bench.mfxlms", "adaptive repetitive control by modified filtered-x LMS (Shahsavari 2014)"),
    "telemetry": ("hil.bench.telemetry", "telemetry cost and a slow subscriber's effect on the loop"),
    "faults": ("hil.bench.faults", "the fault matrix: link, process and model faults, fuzzing, access control"),
    "commission": ("hil.bench.commission", "commission a drive, score the model against truth"),
    "methods": ("hil.bench.methods", "every method with its defaults on a commissioned drive"),
}


#: ``hil NAME``: the module, its function adding NAME's options (returning the parser), the function running it,
#: and the one-line help (module ``""``: this one); imported only when NAME is the command run (or for ``hil --help``)
COMMANDS = {
    "demo": ("hil.bench.demo", "add_demo_args", "demo_main", "drive + router + service with ILC, one command"),
    "run": ("hil.runtime.app", "add_run_args", "run_main", "the compensator service"),
    "commission": ("hil.runtime.app", "add_commission_args", "commission_main",
                   "measure the drive and write its model file"),
    "ctl": ("hil.commands.client", "add_ctl_args", "ctl_main", "send an operator command to drives"),
    "monitor": ("hil.telemetry.monitor", "add_monitor_args", "monitor_main", "live dashboard of every drive seen"),
    "router": ("hil.telemetry.router", "add_router_args", "router_main", "run a Zenoh router (loopback by default)"),
    "report": ("", "_add_report_args", "_report", "figures of a recorded run"),
    "busload": ("", "_add_busload_args", "_busload", "bus-load budget per preset"),
}


def _add_report_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("run")
    p.add_argument("--out", required=True)
    return p


def _add_busload_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--json", action="store_true")
    return p


def _busload(args: argparse.Namespace) -> int:
    from hil.bench import print_result
    from hil.bench.link import busload_table

    return print_result(busload_table(), args.json)


def _report(args: argparse.Namespace) -> int:
    from hil.report import report_main

    for path in report_main(args.run, args.out):
        print(path)
    return 0


def _parser(cmd: str | None = None, bench: str | None = None) -> argparse.ArgumentParser:
    """The command line; ``cmd`` given: only that subcommand's options are built (and its modules imported:
    ``hil run`` needs the algorithms, ``hil monitor`` does not), else all of them; ``bench`` likewise for
    ``hil bench``."""
    ap = argparse.ArgumentParser(prog="hil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    for name, (module, add, run, help) in COMMANDS.items():
        parser = sub.add_parser(name, help=help)
        if cmd is None or cmd == name:
            mod = importlib.import_module(module) if module else sys.modules[__name__]
            getattr(mod, add)(parser).set_defaults(func=getattr(mod, run))
    bench_parser = sub.add_parser("bench", help="benchmarks: commands that print figures")
    if cmd is None or cmd == "bench":
        _bench_parsers(bench_parser, bench)
    return ap


def _bench_parsers(parser: argparse.ArgumentParser, bench: str | None = None) -> None:
    """``hil bench NAME``: each bench declares its own options (``add_args``); with ``bench`` given only its module
    is imported (``hil bench arc ...`` does not import the other benches), else every one."""
    bsub = parser.add_subparsers(dest="bench", required=True)
    for name, (module, help) in BENCHES.items():
        p = bsub.add_parser(name, help=help)
        if bench is None or bench == name:
            mod = importlib.import_module(module)
            mod.add_args(p)
            p.add_argument("--json", action="store_true", help="print one JSON object")
            p.set_defaults(func=mod.main)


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
    bench = argv[1] if argv[:1] == ["bench"] and len(argv) > 1 and argv[1] in BENCHES else None
    args = _parser(argv[0] if argv else None, bench).parse_args(argv)
    check(args)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

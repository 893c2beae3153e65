"""Benchmarks: commands that print figures, scored against the emulator's truth (the only layer that reads it)."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable


def progress(name: str) -> Callable[[str], None]:
    """Progress of bench ``name``: INFO records of logger ``hil.bench.<name>``; the command line shows them on
    stderr as ``[bench <name>] ...`` (stdout stays for results)."""
    return logging.getLogger(f"hil.bench.{name}").info


def print_result(result: dict, as_json: bool) -> int:
    """A bench's figures on stdout: one JSON object, or ``name value`` lines then its tables (exit status 0)."""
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


def add_model_args(p: argparse.ArgumentParser) -> None:
    """``--model`` and ``--no-oracle`` of the method benches."""
    from .product import MODEL_SOURCES

    p.add_argument("--model", default="commission", choices=MODEL_SOURCES,
                   help="design from the drive commissioned over the link (default) or from the oracle model")
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle run beside the commissioned one")

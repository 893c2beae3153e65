"""Benchmarks: commands that print figures, scored against the emulator's truth (the only layer that reads it)."""

from __future__ import annotations

import logging
from collections.abc import Callable


def progress(name: str) -> Callable[[str], None]:
    """Progress of bench ``name``: INFO records of logger ``hil.bench.<name>``; the command line shows them on
    stderr as ``[bench <name>] ...`` (stdout stays for results)."""
    return logging.getLogger(f"hil.bench.{name}").info

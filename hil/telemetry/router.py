"""``hil router``: a zenoh router in a Python session (no ``zenohd`` needed).

::

    hil router                                   # tcp/127.0.0.1:7447
    hil router -l tcp/127.0.0.1:7448 --seconds 60
    hil router --secure --credentials /etc/hil/credentials.txt   # secure-router.json5

Prints one line ``hil router <zid> listening on [...]`` once it is up, then
runs until SIGINT, SIGTERM or ``--seconds``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from hil.telemetry.zenoh_config import (
    add_zenoh_args,
    cli_args,
    config_from_args,
    free_endpoint,
    session_config,
    stop_on_signals,
    with_credentials,
)

SECURE_CONFIG = Path(__file__).with_name("secure-router.json5")


def add_router_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of ``hil router``."""
    parser.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--secure", action="store_true",
                        help=f"use the shipped access-control config {SECURE_CONFIG.name} (unless -c)")
    parser.add_argument("--credentials", default=None, metavar="FILE",
                        help="user:password dictionary (transport/auth/usrpwd/dictionary_file)")
    return add_zenoh_args(parser, mode="router")


def router_main(args: argparse.Namespace | Sequence[str] | None = None) -> int:
    """Run the router; returns the exit code."""
    args = cli_args(args, "hil router", add_router_args)
    if args.secure and args.config is None:
        args.config = str(SECURE_CONFIG)
    config = config_from_args(args)
    if json.loads(config.get_json("mode")) != "router":
        print("hil router: the mode must be router", file=sys.stderr)
        return 2
    if args.credentials is not None:
        with_credentials(config, dictionary_file=args.credentials)
    stop = threading.Event()
    try:
        with stop_on_signals(stop), zenoh.open(config) as session:
            endpoints = config.get_json("listen/endpoints")
            print(f"hil router {session.zid()} listening on {endpoints}", flush=True)
            stop.wait(args.seconds)
    except zenoh.ZError as exc:
        print(f"hil router: zenoh: {exc}", file=sys.stderr)
        return 1
    return 0


#: users of the secured key space (secure-router.json5) and the passwords a local trial run gives them
TRIAL_CREDENTIALS = {"operator": "op-secret", "monitor": "mon-secret", "service": "svc-secret"}


@contextlib.contextmanager
def secure_router(workdir: Path):
    """A secured router on a free loopback port, credentials in ``workdir``; yields ``client(user, password)``.

    ``client`` opens a session to it (no user: unauthenticated). For tests and the fault bench.
    """
    credentials = Path(workdir) / "credentials.txt"
    credentials.write_text("".join(f"{u}:{p}\n" for u, p in TRIAL_CREDENTIALS.items()))
    endpoint = free_endpoint()
    router_config = with_credentials(session_config(listen=[endpoint], config_file=SECURE_CONFIG),
                                     dictionary_file=credentials)

    def client(user: str | None = None, password: str | None = None) -> zenoh.Session:
        return zenoh.open(with_credentials(session_config("client", connect=[endpoint]), user, password))

    with zenoh.open(router_config):
        yield client

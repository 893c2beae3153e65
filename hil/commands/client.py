"""Sending commands: :func:`send_command` and ``hil ctl``.

::

    hil ctl start --drive d1 method=ilc gamma=0.8
    hil ctl stop                       # every drive of every station
    hil ctl status --station lab --drive 'hdd*' -e tcp/127.0.0.1:7447
    hil ctl hold --drive lab/hdd1

``key=value`` values are read as JSON when they parse (``0.8``, ``true``,
``[1,2]``), else as strings; they update ``--params``. The replies, one per
drive that answered, are printed as a JSON array; the exit code is 0 if at
least one drive answered and all said ``ok``, else 1 (2 for usage errors).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import zenoh

from hil.commands.protocol import VERBS, CommandError, parse_command
from hil.core import ParameterError
from hil.telemetry.keys import command_selector
from hil.telemetry.zenoh_config import add_zenoh_args, cli_args, config_from_args


def _decode_reply(reply: zenoh.Reply) -> dict[str, Any]:
    sample = reply.ok if reply.ok is not None else reply.err
    try:
        message = json.loads(sample.payload.to_bytes())
    except ValueError:
        message = None
    if not isinstance(message, dict):
        message = {"ok": False, "error": {"field": "reply", "allowed": "a JSON object",
                                          "message": sample.payload.to_bytes().decode(errors="replace")}}
    if reply.ok is not None:
        message.setdefault("key", str(reply.ok.key_expr))
    return message


def send_command(session: zenoh.Session, key_expr: str, payload: dict[str, Any] | None = None,
                 timeout: float = 3.0) -> list[dict[str, Any]]:
    """Query ``key_expr`` (may hold wildcards) and collect the replies, one per drive.

    Parameters
    ----------
    session : zenoh.Session
    key_expr : str
        ``hil/<station>/<drive>/cmd/<verb>``, e.g. from :func:`~hil.telemetry.keys.command_selector`.
    payload : dict, optional
        Command parameters.
    timeout : float
        Seconds to wait for the drives that have not answered yet, > 0.

    Returns
    -------
    list of dict
        Reply objects (``ok``, ``state``, ``error``, ``station``, ``drive``, ``verb``, ``key``),
        sorted by station and drive.
    """
    if not timeout > 0:
        raise ParameterError("timeout", timeout, "> 0 s")
    replies = session.get(
        key_expr,
        payload=json.dumps(payload or {}),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
        timeout=timeout,
    )
    messages = [_decode_reply(reply) for reply in replies]
    return sorted(messages, key=lambda m: (str(m.get("station", "")), str(m.get("drive", ""))))


def parse_assignments(assignments: Sequence[str]) -> dict[str, Any]:
    """``["gamma=0.8", "method=ilc"]`` -> ``{"gamma": 0.8, "method": "ilc"}``."""
    params: dict[str, Any] = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise CommandError("params", "key=value", f"{item!r} is not key=value")
        try:
            params[name] = json.loads(text)
        except ValueError:
            params[name] = text
    return params


def add_ctl_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of ``hil ctl``."""
    parser.add_argument("verb", choices=VERBS)
    parser.add_argument("assignments", nargs="*", metavar="key=value", help="command parameters")
    parser.add_argument("--drive", default="*",
                        help="drive name or glob, or station/drive (default: every drive)")
    parser.add_argument("--station", default="*", help="station name or glob (default: every station)")
    parser.add_argument("--params", default=None, help="parameters as one JSON object")
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for replies")
    return add_zenoh_args(parser, mode="client")


def ctl_main(args: argparse.Namespace | Sequence[str] | None = None) -> int:
    """``hil ctl``: send one command, print the replies, return the exit code."""
    args = cli_args(args, "hil ctl", add_ctl_args)
    try:
        params = json.loads(args.params) if args.params else {}
        if not isinstance(params, dict):
            raise CommandError("params", "one JSON object", "--params is not a JSON object")
        params.update(parse_assignments(args.assignments))
        parse_command(args.verb, json.dumps(params), methods=None)
        station, _, drive = args.drive.rpartition("/")
        selector = command_selector(station or args.station, drive, args.verb)
    except ValueError as exc:  # CommandError, ParameterError, JSONDecodeError
        print(f"hil ctl: {exc}", file=sys.stderr)
        return 2
    try:
        with zenoh.open(config_from_args(args)) as session:
            replies = send_command(session, selector, params, args.timeout)
    except zenoh.ZError as exc:
        print(f"hil ctl: zenoh: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(replies, indent=2))
    if not replies:
        print(f"hil ctl: no drive answered on {selector}", file=sys.stderr)
    return 0 if replies and all(r.get("ok") is True for r in replies) else 1

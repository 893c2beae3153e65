"""Checks of the command line's input before anything starts: numbers, JSON parameters, the link, the zenoh
router and endpoints, preset files. Bad input is :class:`UsageError`: one line naming the field, the value and
what is allowed (``hil`` prints it and exits 2)."""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path
from urllib.parse import urlparse


class UsageError(Exception):
    """Bad input to a command: printed as one line on stderr (the field, the value, what is allowed), exit 2."""

    def __init__(self, field: str, value: object, allowed: str, why: str = ""):
        self.field, self.value, self.allowed, self.why = field, value, allowed, why
        shown = value if isinstance(value, str) else json.dumps(value, default=str)
        super().__init__(f"{field} {shown!r}: {why + '; ' if why else ''}allowed: {allowed}")


#: positive numbers, where given (``None`` is their default "not set")
_POSITIVE = ("seconds", "revolutions", "iterations", "plants", "interval", "timeout", "lookahead", "drives",
             "soak", "verify_revolutions", "averaging", "width")


def check_numbers(args: argparse.Namespace) -> None:
    for name in _POSITIVE:
        value = getattr(args, name, None)
        if value is not None and not isinstance(value, bool) and isinstance(value, int | float) \
                and not value > 0:  # also NaN
            raise UsageError(f"--{name.replace('_', '-')}", str(value), "a number > 0")
    if getattr(args, "baseline_revolutions", 0) is not None and getattr(args, "baseline_revolutions", 0) < 0:
        raise UsageError("--baseline-revolutions", str(args.baseline_revolutions), "an integer >= 0")


def _sample_counts(text: str, field: str) -> tuple[int, ...]:
    """Comma-separated whole numbers of samples, each > 0."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) <= 0:
        raise UsageError(field, text, "comma-separated integers > 0, e.g. 5,10,20")
    return values


def _json_object(text: str, field: str = "--params") -> dict:
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise UsageError(field, text, 'one JSON object, e.g. \'{"gamma": 0.8}\'', f"not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise UsageError(field, text, 'one JSON object, e.g. \'{"gamma": 0.8}\'',
                         f"a JSON {type(value).__name__}, not an object")
    return value


def _tcp_probe(host: str, port: int, timeout: float = 3.0) -> str | None:
    """``None`` if something accepts TCP connections at ``host:port``, else why not."""

    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except ConnectionRefusedError:
        return "connection refused (nothing listens there)"
    except socket.gaierror as exc:
        return f"unknown host ({exc.strerror})"
    except TimeoutError:
        return f"no answer within {timeout:g} s"
    except OSError as exc:
        return exc.strerror or str(exc)


LINK_ALLOWED = ("socketcand://HOST:PORT[?tcp_tune=0] (e.g. the URL firmware-sim prints) or "
                "socketcan://CHANNEL")


def _check_link(link: str | None) -> None:
    """A malformed ``--link`` or a socketcand address where nothing listens, before anything is opened."""

    from hil.protocol.link import bus_config

    if link is None:
        try:
            bus_config(None)
        except ValueError:
            raise UsageError("--link", "(none)", LINK_ALLOWED,
                             "not given and no python-can configuration (CAN_INTERFACE) found") from None
        return
    url = urlparse(link)
    if url.scheme not in ("socketcand", "socketcan"):
        raise UsageError("--link", link, LINK_ALLOWED, f"unknown scheme {url.scheme!r}" if url.scheme else
                         "no scheme")
    try:
        port = url.port
    except ValueError as exc:
        raise UsageError("--link", link, LINK_ALLOWED, str(exc)) from None
    try:
        bus_config(link)  # its options
    except ValueError as exc:
        raise UsageError("--link", link, LINK_ALLOWED, str(exc).removeprefix(f"link={link!r}: ")) from None
    if url.scheme == "socketcan":
        if not (url.netloc or url.path.lstrip("/")):
            raise UsageError("--link", link, LINK_ALLOWED, "no channel")
        return
    if port is None:
        raise UsageError("--link", link, LINK_ALLOWED, "no port")
    why = _tcp_probe(url.hostname or "127.0.0.1", port)
    if why is not None:
        raise UsageError("--link", link, "the address of a running socketcand server (start the drive, e.g. "
                         "firmware-sim --link socketcand://127.0.0.1:0, and pass the URL it prints)", why)


def _zenoh_endpoints(endpoints) -> list[str]:
    if isinstance(endpoints, dict):  # per-mode lists
        return [e for v in endpoints.values() for e in (v if isinstance(v, list) else [v])]
    return list(endpoints) if isinstance(endpoints, list) else []


def check_router(args: argparse.Namespace) -> None:
    """A client session with no zenoh router reachable at any of its tcp endpoints: refused at once."""
    import zenoh

    from hil.telemetry.zenoh_config import config_from_args

    if args.config is not None:
        from pathlib import Path

        if not Path(args.config).is_file():
            raise UsageError("-c/--config", args.config, "a zenoh JSON5 configuration file", "no such file")
    try:
        config = config_from_args(args)
    except zenoh.ZError as exc:
        raise UsageError("-c/--config", args.config, "a valid zenoh JSON5 configuration",
                         zenoh_message(exc)) from None
    except ValueError as exc:
        raise UsageError("-m/--mode", args.mode, "peer | client | router", str(exc)) from None
    if json.loads(config.get_json("mode")) != "client":
        return
    endpoints = _zenoh_endpoints(json.loads(config.get_json("connect/endpoints")))
    reasons = []
    for endpoint in endpoints:
        proto, _, address = str(endpoint).partition("/")
        address = address.split("#")[0]
        host, _, port = address.rpartition(":")
        if proto != "tcp" or not port.isdigit():
            return  # not probed here: zenoh tells
        why = _tcp_probe(host.strip("[]"), int(port))
        if why is None:
            return
        reasons.append(f"{endpoint}: {why}")
    if endpoints:
        raise UsageError("-e/--connect", ",".join(map(str, endpoints)),
                         "the endpoint of a running zenoh router (start one: hil router -l ENDPOINT; hil demo "
                         "starts one on tcp/127.0.0.1:7447)", "no zenoh router reachable (" + "; ".join(reasons) + ")")


def _check_listen(args: argparse.Namespace) -> None:
    """``hil router``: its config file and credentials exist and its tcp endpoints can be listened on."""

    import zenoh

    from hil.telemetry.zenoh_config import config_from_args

    for option, path in (("-c/--config", args.config), ("--credentials", args.credentials)):
        if path is not None and not Path(path).is_file():
            raise UsageError(option, path, "an existing file", "no such file")
    try:
        config = config_from_args(args)
    except zenoh.ZError as exc:
        raise UsageError("-c/--config", args.config, "a valid zenoh JSON5 configuration",
                         zenoh_message(exc)) from None
    for endpoint in _zenoh_endpoints(json.loads(config.get_json("listen/endpoints"))):
        proto, _, address = str(endpoint).partition("/")
        host, _, port = address.split("#")[0].rpartition(":")
        if proto != "tcp" or not port.isdigit():
            continue
        with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as zenoh binds
            try:
                sock.bind((host.strip("[]"), int(port)))
            except OSError as exc:
                raise UsageError("-l/--listen", endpoint, "a free local endpoint, e.g. tcp/127.0.0.1:7448",
                                 exc.strerror or str(exc)) from None


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error without its Rust source location."""
    text = str(exc).strip()
    return text.split("  at ")[0].split(" at /")[0].strip()


def _check_run(args: argparse.Namespace) -> None:
    params = _json_object(args.params)
    if params and args.method is None:
        from hil.algorithms import registry

        raise UsageError("--params", args.params, f"only with --method {' | '.join(registry.methods())}",
                         "given without --method (nothing would use it)")
    if "method" in params and args.method is not None and params["method"] != args.method:
        raise UsageError("--params", args.params, f"no \"method\" other than --method {args.method}",
                         "names another method")
    if args.model is not None:
        from pathlib import Path

        if not Path(args.model).is_file():
            raise UsageError("--model", args.model, "a drive model file written by hil commission --out",
                             "no such file")
    _check_link(args.link)
    check_router(args)


def check_ctl(args: argparse.Namespace) -> None:
    """``hil ctl``'s parameters, checked before any session is opened (as ``ctl_main`` does after)."""
    from hil.commands.client import parse_assignments
    from hil.commands.protocol import CommandError, parse_command

    params = _json_object(args.params) if args.params else {}
    try:
        params.update(parse_assignments(args.assignments))
        parse_command(args.verb, json.dumps(params), methods=None)
    except CommandError as exc:
        raise UsageError(exc.field, " ".join(args.assignments) or args.params or "", exc.allowed,
                         exc.message) from None


def check(args: argparse.Namespace) -> None:
    """Validate what the command was given before it opens anything; raises :class:`UsageError`."""
    check_numbers(args)
    cmd = args.cmd if args.cmd != "bench" else f"bench {args.bench}"
    if cmd == "run":
        _check_run(args)
    elif cmd == "commission":
        _json_object(args.params)
        _check_link(args.link)
    elif cmd == "monitor":
        check_router(args)
    elif cmd == "router":
        _check_listen(args)
    elif cmd == "report":
        from pathlib import Path

        if not Path(args.run).is_dir():
            raise UsageError("RUN", args.run, "a run directory recorded by hil run --record-dir", "no such directory")
    if cmd == "bench arc":
        args.realtime_lookaheads = _sample_counts(args.realtime_lookaheads, "--realtime-lookaheads")
    if (cmd == "demo" or cmd.startswith("bench")) and getattr(args, "preset", None) is not None:
        from hil.bench.harness import check_preset  # the emulated drive's presets: the benches' business

        check_preset(args.preset)

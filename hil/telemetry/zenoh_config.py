"""Zenoh session configuration: loopback defaults, no multicast scouting.

Layers, lowest first: zenoh's defaults, a JSON5 ``config_file``, then the
explicit ``mode``/``connect``/``listen`` arguments. Whatever the layers say,
multicast scouting is switched off; gossip scouting is off unless the file
switches it on. Where no layer names an endpoint, a client connects to (and a
router listens on) ``tcp/127.0.0.1:7447``, the router of ``hil demo``; a peer
listens nowhere (zenoh's own default would be every interface).

Also the small helpers the command-line tools share: :func:`add_zenoh_args`,
:func:`config_from_args`, :func:`cli_args`, :func:`free_endpoint` and :func:`stop_on_signals`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import zenoh

from hil.core import ParameterError

MODES = ("peer", "client", "router")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def _is_default(config: zenoh.Config, key: str) -> bool:
    return config.get_json(key) == zenoh.Config().get_json(key)


def session_config(
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    default_mode: str = "peer",
) -> zenoh.Config:
    """Build a session configuration.

    Parameters
    ----------
    mode : {"peer", "client", "router"}, optional
        Overrides the file's mode; default the file's, else ``default_mode``.
    connect, listen : sequence of str
        Zenoh endpoints (``tcp/127.0.0.1:7447``); given ones replace the file's.
    config_file : path, optional
        A zenoh JSON5 configuration file.

    Returns
    -------
    zenoh.Config
    """
    config = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    if mode is None:
        mode = json.loads(config.get_json("mode")) or default_mode
    if mode not in MODES:
        raise ParameterError("mode", mode, " | ".join(MODES))
    config.insert_json5("mode", json.dumps(mode))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    elif mode == "client" and _is_default(config, "connect/endpoints"):
        config.insert_json5("connect/endpoints", json.dumps([DEFAULT_ROUTER]))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif _is_default(config, "listen/endpoints"):
        config.insert_json5("listen/endpoints", json.dumps([DEFAULT_ROUTER] if mode == "router" else []))
    config.insert_json5("scouting/multicast/enabled", "false")
    if _is_default(config, "scouting/gossip/enabled"):
        config.insert_json5("scouting/gossip/enabled", "false")
    return config


def free_endpoint() -> str:
    """A ``tcp/127.0.0.1:PORT`` endpoint on a port free right now (for tests and demos)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def add_zenoh_args(parser: argparse.ArgumentParser, mode: str = "client") -> argparse.ArgumentParser:
    """Add zenoh-examples-style ``-m -e -l -c`` options; ``mode`` is the default mode."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("-m", "--mode", choices=MODES, default=None,
                       help=f"session mode (default: the config file's, else {mode})")
    group.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                       help=f"endpoint to connect to, repeatable (client default {DEFAULT_ROUTER})")
    group.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, repeatable")
    group.add_argument("-c", "--config", default=None, metavar="FILE", help="zenoh JSON5 configuration file")
    parser.set_defaults(zenoh_default_mode=mode)
    return parser


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The session configuration of options added by :func:`add_zenoh_args`."""
    return session_config(args.mode, args.connect, args.listen, args.config, args.zenoh_default_mode)


def cli_args(
    args: argparse.Namespace | Sequence[str] | None,
    prog: str,
    add_args: Callable[[argparse.ArgumentParser], argparse.ArgumentParser],
) -> argparse.Namespace:
    """``args`` if already parsed, else parse them (``None``: ``sys.argv``) with ``add_args``' options.

    Options and positionals may be intermixed (``hil ctl start --drive d1 method=ilc``).
    """
    if isinstance(args, argparse.Namespace):
        return args
    return add_args(argparse.ArgumentParser(prog=prog)).parse_intermixed_args(args)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """Set ``stop`` on SIGINT/SIGTERM while in the block (main thread only; else a no-op).

    The Python-level handler does nothing: it runs in the main thread at an arbitrary bytecode, possibly
    inside ``stop.wait()`` holding ``stop``'s lock, where ``stop.set()`` deadlocks. The C-level handler
    writes the signal number to a socket (:func:`signal.set_wakeup_fd`) and a thread reading it sets ``stop``.
    """
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    signals = (signal.SIGINT, signal.SIGTERM)
    reader, writer = socket.socketpair()
    writer.setblocking(False)

    def watch() -> None:
        while data := reader.recv(64):
            if any(number in signals for number in data):
                stop.set()

    watcher = threading.Thread(target=watch, name="stop-on-signals", daemon=True)
    watcher.start()
    previous = {sig: signal.signal(sig, lambda *_: None) for sig in signals}
    previous_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    try:
        yield stop
    finally:
        signal.set_wakeup_fd(previous_fd)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        writer.shutdown(socket.SHUT_WR)  # the watcher reads end-of-stream and returns
        watcher.join()
        writer.close()
        reader.close()


def with_credentials(config: zenoh.Config, user: str | None = None, password: str | None = None,
                     dictionary_file: str | Path | None = None) -> zenoh.Config:
    """Add user/password authentication (``transport/auth/usrpwd``): a client's own credentials,
    or a router's dictionary of ``user:password`` lines. Returns ``config``."""
    if user is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if dictionary_file is not None:
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary_file)))
    return config

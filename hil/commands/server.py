"""Command queryable of one drive.

The zenoh callback parses the query: a refusal is answered at once (cheap,
never reaches the service); a valid command is queued with its query. The
service loop takes them with :meth:`CommandServer.pending` between batches and
answers each with :meth:`PendingCommand.reply`, possibly much later and from
another thread: a zenoh-python 1.x ``Query`` stays answerable until dropped,
and dropping it (done by ``reply``) finalises the query for the querier.

Only queries that name the verb literally are accepted (``hil/*/d1/cmd/stop``
is, ``hil/st/d1/cmd/*`` or ``hil/**`` are refused), so a command is always
within ``hil/*/*/cmd/<verb>``, the key the access-control rules guard.
"""

from __future__ import annotations

import contextlib
import queue
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from hil.commands.protocol import VERBS, Command, CommandError, make_reply, parse_command
from hil.core import ParameterError
from hil.telemetry.keys import CMD, ROOT, command_key
from hil.telemetry.publisher import to_json


def _verb_of(key_expr: str) -> str:
    chunks = key_expr.split("/")
    if len(chunks) != 5 or chunks[0] != ROOT or chunks[3] != CMD or "**" in chunks[1:3]:
        raise CommandError("key", f"{ROOT}/<station>/<drive>/{CMD}/<verb>", f"not a command key: {key_expr}")
    if chunks[4] not in VERBS:
        raise CommandError("verb", " | ".join(VERBS), f"unknown verb {chunks[4]!r} (give it literally)")
    return chunks[4]


@dataclass
class PendingCommand:
    """A valid command waiting for the service's answer."""

    command: Command
    key: str
    query: zenoh.Query = field(repr=False)
    identity: dict[str, str] = field(repr=False)
    replied: bool = False

    def reply(self, reply: dict[str, Any]) -> None:
        """Answer with a reply object (see :func:`~hil.commands.protocol.make_reply`) and finalise."""
        if self.replied:
            raise RuntimeError(f"{self.key} already answered")
        if "ok" not in reply or "state" not in reply:
            raise ValueError("a reply needs 'ok' and 'state'")
        self.replied = True
        message = {**reply, **self.identity, "verb": self.command.verb}
        with contextlib.suppress(zenoh.ZError), self.query:
            self.query.reply(self.key, to_json(message), encoding=zenoh.Encoding.APPLICATION_JSON)

    def refuse(self, state: str, error: CommandError | ParameterError) -> None:
        """Answer ``ok: false`` naming the offending field."""
        self.reply(make_reply(state, error))


class CommandServer:
    """Queryable on ``hil/<station>/<drive>/cmd/*``.

    Parameters
    ----------
    session : zenoh.Session
        Open session; it must outlive the server.
    station, drive : str
        Lowercase ``[a-z0-9_-]+`` names.
    methods : sequence of str
        Method names ``start`` accepts.
    state : str
        Initial value of :attr:`state`, the service state quoted in immediate refusals;
        the service keeps it current.
    max_pending : int
        Valid commands queued beyond this are refused as busy.
    """

    def __init__(self, session: zenoh.Session, station: str, drive: str, methods: Sequence[str],
                 state: str = "idle", max_pending: int = 64):
        self.station, self.drive = station, drive
        self.methods = tuple(methods)
        self.state = state
        self.max_pending = max_pending
        self._identity = {"station": station, "drive": drive}
        self._queue: queue.Queue[PendingCommand] = queue.Queue(max_pending)
        self._queryable = session.declare_queryable(command_key(station, drive, "*"), self._on_query)

    def pending(self) -> list[PendingCommand]:
        """Valid commands received since the last call, oldest first (never blocks)."""
        commands = []
        while True:
            try:
                commands.append(self._queue.get_nowait())
            except queue.Empty:
                return commands

    def close(self) -> None:
        """Undeclare the queryable and refuse what is still pending."""
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()
        for command in self.pending():
            command.refuse(self.state, CommandError("service", "a running service", "service shutting down"))

    def __enter__(self) -> CommandServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_query(self, query: zenoh.Query) -> None:
        key_expr = str(query.key_expr)
        try:
            verb = _verb_of(key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else None
            command = parse_command(verb, payload, self.methods)
            self._queue.put_nowait(PendingCommand(command, command_key(self.station, self.drive, verb),
                                                  query, self._identity))
        except CommandError as error:
            self._answer_now(query, key_expr, error)
        except queue.Full:
            self._answer_now(query, key_expr, CommandError(
                "service", f"<= {self.max_pending} pending commands", "service busy"))

    def _answer_now(self, query: zenoh.Query, key_expr: str, error: CommandError) -> None:
        message = {**make_reply(self.state, error), **self._identity}
        with contextlib.suppress(zenoh.ZError), query:
            try:
                verb = _verb_of(key_expr)
            except CommandError:
                query.reply_err(to_json(message), encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                message["verb"] = verb
                query.reply(command_key(self.station, self.drive, verb), to_json(message),
                            encoding=zenoh.Encoding.APPLICATION_JSON)

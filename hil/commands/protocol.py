"""Operator commands: verbs, parameter validation and replies.

A command is a zenoh query on ``hil/<station>/<drive>/cmd/<verb>`` whose
payload is one JSON object of parameters (empty payload = ``{}``)::

    start   {"method": "ilc", "gamma": 0.8, ...}   method required, one of the service's
    stop, hold, resume, reset, status              no parameters
    save, load                                     {"name": "slot"} optional, [a-z0-9_-]+

Method parameters are JSON scalars (finite number, bool, string) or flat lists
of them; their ranges are the method's business (``ParameterError``).

Every reply is a JSON object with ``ok`` (bool), ``state`` (str) and, when the
command is refused, ``error`` = ``{"field", "allowed", "message"}``. A refused
command changes nothing: the service only ever sees parsed, valid commands.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from hil.core import ParameterError

VERBS = ("start", "stop", "hold", "resume", "reset", "status", "save", "load", "commission")
DEFAULT_METHODS = ("ilc", "mfxlms", "arc")
MAX_PAYLOAD = 65536
_SLOT = re.compile(r"[a-z0-9_-]{1,64}")


class CommandError(ValueError):
    """A refused command; names the offending field and what is allowed."""

    def __init__(self, field: str, allowed: str, message: str):
        self.field, self.allowed, self.message = field, allowed, message
        super().__init__(f"{field}: {message} (allowed: {allowed})")

    @classmethod
    def from_parameter_error(cls, error: ParameterError) -> CommandError:
        """A :class:`~hil.algorithms.base.ParameterError` of a method, as a refusal."""
        return cls(error.field, error.allowed, str(error))

    def to_dict(self) -> dict[str, str]:
        return {"field": self.field, "allowed": self.allowed, "message": self.message}


@dataclass(frozen=True)
class Command:
    """A parsed, validated command."""

    verb: str
    params: dict[str, Any] = field(default_factory=dict)


def _is_scalar(value: Any) -> bool:
    if isinstance(value, bool | str):
        return True
    return isinstance(value, int | float) and math.isfinite(value)


def _check_value(name: str, value: Any) -> None:
    if _is_scalar(value) or (isinstance(value, list) and all(_is_scalar(v) for v in value)):
        return
    raise CommandError(name, "finite number, bool, string or flat list of them",
                       f"{name} has an invalid value {value!r}")


def _decode(payload: bytes | str | None) -> dict[str, Any]:
    if payload is None or len(payload) == 0:
        return {}
    if len(payload) > MAX_PAYLOAD:
        raise CommandError("payload", f"<= {MAX_PAYLOAD} bytes", f"payload of {len(payload)} bytes")
    try:
        params = json.loads(payload)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise CommandError("payload", "one JSON object", f"malformed JSON: {exc}") from None
    if not isinstance(params, dict):
        raise CommandError("payload", "one JSON object", f"JSON {type(params).__name__} instead of an object")
    return params


def parse_command(
    verb: str, payload: bytes | str | None = None, methods: Sequence[str] | None = DEFAULT_METHODS
) -> Command:
    """Parse and validate a command.

    Parameters
    ----------
    verb : str
        One of :data:`VERBS`.
    payload : bytes or str, optional
        JSON object of parameters; empty means ``{}``.
    methods : sequence of str, optional
        Methods ``start`` accepts; ``None`` accepts any name (client-side check).

    Raises
    ------
    CommandError
        Unknown verb, malformed or non-object JSON, unknown or missing method,
        unexpected parameter or wrong type.
    """
    if verb not in VERBS:
        raise CommandError("verb", " | ".join(VERBS), f"unknown verb {verb!r}")
    params = _decode(payload)
    if verb == "start":
        method = params.get("method")
        allowed = " | ".join(methods) if methods is not None else "a method name"
        if not isinstance(method, str) or (methods is not None and method not in methods):
            raise CommandError("method", allowed, f"start needs a known method, got {method!r}")
        for name, value in params.items():
            _check_value(name, value)
    elif verb in ("save", "load"):
        extra = set(params) - {"name"}
        if extra:
            raise CommandError(sorted(extra)[0], "name", f"{verb} takes only a slot name")
        if "name" in params and not (isinstance(params["name"], str) and _SLOT.fullmatch(params["name"])):
            raise CommandError("name", "[a-z0-9_-]{1,64}", f"invalid slot name {params['name']!r}")
    elif params:
        raise CommandError(sorted(params)[0], "no parameters", f"{verb} takes no parameters")
    return Command(verb, params)


def make_reply(state: str, error: CommandError | ParameterError | None = None, **data: Any) -> dict[str, Any]:
    """Reply object: ``ok``, ``state``, ``error`` when refused, then ``data``."""
    if isinstance(error, ParameterError):
        error = CommandError.from_parameter_error(error)
    reply: dict[str, Any] = {"ok": error is None, "state": state}
    if error is not None:
        reply["error"] = error.to_dict()
    reply.update(data)
    return reply

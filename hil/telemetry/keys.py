"""Key expressions of the hil key space.

::

    hil/<station>/<drive>/state|stats|pes|link|alarm|model   telemetry (4 chunks)
    hil/<station>/<drive>/alive                        liveliness token
    hil/<station>/<drive>/cmd/<verb>                   command queryable (5 chunks)

Station and drive names are lowercase ``[a-z0-9_-]+``. Selectors for
``hil ctl`` accept a shell-like ``*`` inside a name (``drive*``), written
``drive$*`` in zenoh's syntax.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from hil.core import ParameterError

ROOT = "hil"
TOPICS = ("state", "stats", "pes", "link", "alarm", "model")
ALIVE = "alive"
CMD = "cmd"

_NAME = re.compile(r"[a-z0-9_-]+")
_GLOB = re.compile(r"[a-z0-9_*-]+")


def validate_name(field: str, name: str) -> str:
    """Return ``name`` if it is a valid station or drive name, else raise ParameterError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ParameterError(field, name, "lowercase [a-z0-9_-]+")
    return name


def drive_prefix(station: str, drive: str) -> str:
    """``hil/<station>/<drive>``."""
    return f"{ROOT}/{validate_name('station', station)}/{validate_name('drive', drive)}"


def topic_key(station: str, drive: str, topic: str) -> str:
    """Telemetry key ``hil/<station>/<drive>/<topic>``."""
    if topic not in TOPICS:
        raise ParameterError("topic", topic, " | ".join(TOPICS))
    return f"{drive_prefix(station, drive)}/{topic}"


def alive_key(station: str, drive: str) -> str:
    """Liveliness token key ``hil/<station>/<drive>/alive``."""
    return f"{drive_prefix(station, drive)}/{ALIVE}"


def command_key(station: str, drive: str, verb: str) -> str:
    """Command key ``hil/<station>/<drive>/cmd/<verb>`` (``verb`` may be ``*`` for a queryable)."""
    if verb != "*":
        validate_name("verb", verb)
    return f"{drive_prefix(station, drive)}/{CMD}/{verb}"


def glob_chunk(field: str, pattern: str) -> str:
    """Zenoh chunk of a shell-like name pattern: ``*`` stays ``*``, ``d*`` becomes ``d$*``."""
    if not isinstance(pattern, str) or not _GLOB.fullmatch(pattern) or "**" in pattern:
        raise ParameterError(field, pattern, "lowercase [a-z0-9_-]+ with '*' wildcards")
    return pattern if pattern == "*" else pattern.replace("*", "$*")


def command_selector(station: str, drive: str, verb: str) -> str:
    """Selector ``hil/<station glob>/<drive glob>/cmd/<verb>`` for ``hil ctl``."""
    validate_name("verb", verb)
    return f"{ROOT}/{glob_chunk('station', station)}/{glob_chunk('drive', drive)}/{CMD}/{verb}"


class KeyParts(NamedTuple):
    """A parsed hil key: ``topic`` is a telemetry topic, ``alive`` or ``cmd``."""

    station: str
    drive: str
    topic: str
    verb: str | None = None


def parse_key(key: str) -> KeyParts | None:
    """Split a concrete hil key; ``None`` if it is not one of the forms above."""
    chunks = str(key).split("/")
    if len(chunks) < 4 or chunks[0] != ROOT or not all(_NAME.fullmatch(c) for c in chunks[1:]):
        return None
    station, drive, topic = chunks[1:4]
    if len(chunks) == 4 and (topic in TOPICS or topic == ALIVE):
        return KeyParts(station, drive, topic)
    if len(chunks) == 5 and topic == CMD:
        return KeyParts(station, drive, topic, chunks[4])
    return None

"""Non-blocking telemetry publisher for the real-time loop.

The loop's calls (``state``, ``stats``, ``link``, ``alarm``, ``pes``) only stamp and enqueue; a
background thread puts the messages on zenoh: events unbounded, reliable, never dropped; streams bounded,
the oldest dropped and counted. JSON payloads carry ``schema`` (:data:`~hil.core.SCHEMA_VERSION`),
``time``, ``station`` and ``drive``. The keys, the fields the monitor reads and the PES payload's
layout: ``docs/telemetry.md``.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import zenoh

from hil.core import SCHEMA_VERSION, ParameterError
from hil.telemetry.keys import TOPICS, alive_key, drive_prefix, topic_key

PES_DTYPE = "<f4"
PES_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(f"{PES_DTYPE};unit=track")
EVENTS = ("state", "alarm", "model")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: Any) -> Any:
    if isinstance(value, np.generic | np.ndarray):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def to_json(message: Mapping[str, Any]) -> bytes:
    """Serialise a message as strict JSON: numpy scalars and arrays allowed, NaN and inf sent as null."""
    try:
        text = json.dumps(message, default=_json_default, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(message), default=_json_default, separators=(",", ":"), allow_nan=False)
    return text.encode()


class TelemetryPublisher:
    """Telemetry of one drive on ``hil/<station>/<drive>/...``.

    Parameters
    ----------
    session : zenoh.Session
        The open session its publishers are declared on (closing it ends them).
    station, drive : str
        The key's two names, lowercase ``[a-z0-9_-]+``.
    queue_size : int
        Capacity of the stream queue, >= 1.

    Notes
    -----
    The publishing methods are meant to be called from one thread (the loop);
    they never block and never raise on a slow network.
    """

    def __init__(self, session: zenoh.Session, station: str, drive: str, queue_size: int = 256):
        if queue_size < 1:
            raise ParameterError("queue_size", queue_size, ">= 1")
        self.key = drive_prefix(station, drive)
        self.station, self.drive = station, drive
        #: stream messages dropped because the queue was full
        self.dropped = 0
        #: messages put on zenoh
        self.sent = 0
        #: messages zenoh refused (closed session, ...)
        self.errors = 0
        self._stream: queue.Queue = queue.Queue(queue_size)
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._queries: queue.SimpleQueue = queue.SimpleQueue()
        self._wake = threading.Event()
        self._closing = False
        self._last_state: bytes | None = None
        self._state_key = topic_key(station, drive, "state")
        self._publishers = {
            topic: session.declare_publisher(
                topic_key(station, drive, topic),
                encoding=PES_ENCODING if topic == "pes" else zenoh.Encoding.APPLICATION_JSON,
                congestion_control=(zenoh.CongestionControl.BLOCK if topic in EVENTS
                                    else zenoh.CongestionControl.DROP),
                priority=zenoh.Priority.INTERACTIVE_HIGH if topic in EVENTS else zenoh.Priority.DATA,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for topic in TOPICS
        }
        self._queryable = session.declare_queryable(self._state_key, self._on_query)
        self._token = session.liveliness().declare_token(alive_key(station, drive))
        self._thread = threading.Thread(target=self._run, name=f"telemetry {self.key}", daemon=True)
        self._thread.start()

    # -- called by the loop ------------------------------------------------
    def state(self, state: Mapping[str, Any]) -> None:
        """Publish a state change (never dropped)."""
        self._events.put(("state", self._stamp(state), None))
        self._wake.set()

    def alarm(self, alarm: Mapping[str, Any]) -> None:
        """Publish an alarm (never dropped)."""
        self._events.put(("alarm", self._stamp(alarm), None))
        self._wake.set()

    def model(self, model: Mapping[str, Any]) -> None:
        """Publish the drive model in use (commissioned or loaded; never dropped)."""
        self._events.put(("model", self._stamp(model), None))
        self._wake.set()

    def stats(self, stats: Mapping[str, Any]) -> None:
        """Publish per-revolution statistics (dropped if the queue is full)."""
        self._offer(("stats", self._stamp(stats), None))

    def link(self, link: Mapping[str, Any]) -> None:
        """Publish link health (dropped if the queue is full)."""
        self._offer(("link", self._stamp(link), None))

    def pes(self, pes: np.ndarray, revolution: int | None = None) -> None:
        """Publish one revolution of PES in tracks (dropped if the queue is full)."""
        data = np.ascontiguousarray(pes, dtype=PES_DTYPE).tobytes()
        meta = self._stamp({"dtype": PES_DTYPE, "unit": "track", "revolution": revolution})
        self._offer(("pes", data, meta))

    # -- lifecycle -----------------------------------------------------------
    def close(self, timeout: float = 2.0) -> bool:
        """Flush the events, stop the thread and undeclare; True if flushed within ``timeout`` s."""
        self._closing = True
        self._wake.set()
        self._thread.join(timeout)
        flushed = not self._thread.is_alive()
        for entity in (self._queryable, self._token, *self._publishers.values()):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        return flushed

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------
    def _stamp(self, message: Mapping[str, Any]) -> dict[str, Any]:
        stamped = {"time": time.time(), **message}
        stamped.update(schema=SCHEMA_VERSION, station=self.station, drive=self.drive)
        return stamped

    def _offer(self, item: tuple) -> None:
        try:
            self._stream.put_nowait(item)
        except queue.Full:
            try:
                self._stream.get_nowait()  # drop the oldest
                self.dropped += 1
            except queue.Empty:  # the thread took them meanwhile
                pass
            try:
                self._stream.put_nowait(item)
            except queue.Full:
                self.dropped += 1
        if not self._wake.is_set():
            self._wake.set()

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.put(query)
        self._wake.set()

    def _send(self, topic: str, payload: Any, attachment: dict | None) -> None:
        data = payload if isinstance(payload, bytes) else to_json(payload)
        try:
            self._publishers[topic].put(data, attachment=None if attachment is None else to_json(attachment))
            self.sent += 1
        except zenoh.ZError:
            self.errors += 1
        if topic == "state":
            self._last_state = data

    def _flush_events(self) -> None:
        while True:
            try:
                self._send(*self._events.get_nowait())
            except queue.Empty:
                return

    def _answer_queries(self) -> None:
        while True:
            try:
                query = self._queries.get_nowait()
            except queue.Empty:
                return
            with contextlib.suppress(zenoh.ZError), query:
                if self._last_state is not None:
                    query.reply(self._state_key, self._last_state, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _run(self) -> None:
        while True:
            self._wake.wait(0.5)
            self._wake.clear()
            closing = self._closing
            self._flush_events()
            self._answer_queries()
            while True:
                try:
                    item = self._stream.get_nowait()
                except queue.Empty:
                    break
                self._send(*item)
                if not self._events.empty():
                    self._flush_events()
            if closing:
                self._flush_events()
                return

"""Open the compensator's python-can bus from configuration, and move typed frames over it.

Configuration is layered as python-can's own: its config file and ``CAN_*``
environment variables (``can.util.load_config``) < a link URL < explicit
keyword arguments. URLs: ``socketcand://HOST:PORT[/CHANNEL][?tcp_tune=0]`` (python-can's
``socketcand`` interface, for kernels without SocketCAN; ``tcp_tune=0`` lets the
kernel coalesce small writes, for throughput where latency does not count, as in
lockstep) and ``socketcan://CHANNEL`` (``vcan0``, or ``can0`` on a real adapter).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlparse

import can

from . import codec


def bus_config(link: str | None = None, **overrides: Any) -> dict[str, Any]:
    """Layered python-can bus configuration (file and ``CAN_*`` < ``link`` < ``overrides``)."""
    cfg: dict[str, Any] = {}
    try:
        cfg.update(can.util.load_config())
    except (can.CanInterfaceNotImplementedError, ValueError):
        pass
    if link:
        url = urlparse(link)
        query = parse_qs(url.query, keep_blank_values=True)
        tune = query.pop("tcp_tune", ["1"])
        if query or (url.scheme != "socketcand" and url.query):
            raise ValueError(f"link={link!r}: unknown option {url.query!r} (socketcand:// allows tcp_tune=0|1)")
        if url.scheme == "socketcand":
            if tune not in (["0"], ["1"]):
                raise ValueError(f"link={link!r}: tcp_tune={','.join(tune)!r}: allowed 0 or 1")
            cfg.update(interface="socketcand", host=url.hostname or "127.0.0.1", port=url.port or 29536,
                       channel=url.path.lstrip("/") or "can0", tcp_tune=tune == ["1"])
        elif url.scheme == "socketcan":
            cfg.update(interface="socketcan", channel=url.netloc or url.path.lstrip("/"), fd=True)
        else:
            raise ValueError(f"link={link!r}: allowed socketcand://HOST:PORT or socketcan://CHANNEL")
    cfg.update(overrides)
    if "interface" not in cfg:
        raise ValueError("link: no interface configured (give --link, or CAN_INTERFACE / a python-can config)")
    return cfg


class _PartialReads(logging.Filter):
    """python-can's socketcand interface warns of every frame split across TCP reads: normal, not news."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "incomplete message => waiting" not in record.getMessage()


def open_bus(config: dict[str, Any]) -> can.BusABC:
    """A python-can bus, unmodified, from :func:`bus_config`."""
    if config.get("interface") == "socketcand":
        logger = logging.getLogger("can.interfaces.socketcand.socketcand")
        if not any(isinstance(f, _PartialReads) for f in logger.filters):
            logger.addFilter(_PartialReads())
    return can.Bus(**config)


@dataclass
class LinkCounters:
    tx: int = 0
    rx: int = 0
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> count

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


class Link:
    """Typed frames over a python-can bus; malformed frames are counted, never raised."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.counters = LinkCounters()
        #: the bus's time stamp (``time.time()`` scale) of the first frame the last :meth:`poll` returned
        self.first_stamp: float | None = None

    @classmethod
    def open(cls, link: str | None = None, **overrides: Any) -> Link:
        """A link on the bus that :func:`bus_config` configures from ``link`` and ``overrides``."""
        return cls(open_bus(bus_config(link, **overrides)))

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, frame: Any, fd: bool = False) -> None:
        arb, data = codec.encode(frame, fd=fd)
        self.send_raw([(arb, data)])

    def send_raw(self, frames: list[tuple[int, bytes]]) -> None:
        for arb, data in frames:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False,
                                      is_fd=len(data) > 8, bitrate_switch=len(data) > 8))
        self.counters.tx += len(frames)

    def poll(self, timeout: float) -> list[Any]:
        """Decoded frames received within ``timeout`` s (then everything already queued); consecutive batch
        frames of one stream as one :class:`~hil.protocol.codec.BatchRun`."""
        raw = []
        msg = self.bus.recv(timeout)
        self.first_stamp = None if msg is None else msg.timestamp
        while msg is not None:
            self.counters.rx += 1
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                self.counters.reject("not_data")
            else:
                raw.append((msg.arbitration_id, msg.data))
            msg = self.bus.recv(0.0)
        out = []
        for f in codec.decode_many(raw):
            if isinstance(f, codec.FrameError):
                self.counters.reject(f.reason)
            else:
                out.append(f)
        return out

    def close(self) -> None:
        self.bus.shutdown()

"""Where the emulated drive's CAN frames go: a socketcand server or a python-can bus.

A port moves raw frames ``(arbitration_id, data)``; the codec is above it.
The socketcand server speaks the socketcand raw-mode TCP protocol
(https://github.com/linux-can/socketcand, ``doc/protocol.md``) so that the
compensator side uses python-can's own, unmodified ``socketcand`` interface on
kernels without SocketCAN. It acts as the drive's node on a shared bus: frames
a client sends reach the drive and every other client.
"""

from __future__ import annotations

import re
import select
import socket
import time
from abc import ABC, abstractmethod

import can

Frame = tuple[int, bytes]
_BYTE = {f"{i:{w}x}".encode(): i for i in range(256) for w in ("", "02")}  # a data byte's hex digits (1 or 2)
_QUICKACK = getattr(socket, "TCP_QUICKACK", None)  # Linux only
#: a socketcand ``send`` message: id, length and data bytes (hex)
SEND = re.compile(rb"<\s*send\s+([0-9A-Fa-f]{1,8})\s+([0-9A-Fa-f]{1,2})((?:\s+[0-9A-Fa-f]{1,2})*)\s*>")
#: a socketcand message, from a ``<`` to the first ``>`` after it (a well-formed ``send``: its groups set)
_MESSAGE = re.compile(SEND.pattern + rb"|<[^>]*>")


def send_frame(m: re.Match) -> Frame | None:
    """The ``(id, data)`` of a :data:`SEND` match, or None where its data are not the length it states."""
    arb, dlc, data = m.groups()
    data = data.lower().split()
    return (int(arb, 16), bytes(map(_BYTE.__getitem__, data))) if len(data) == int(dlc, 16) else None


class Port(ABC):
    """Frame transport of the drive's node."""

    #: frames that arrived but could not be parsed
    malformed = 0

    @abstractmethod
    def send(self, frames: list[Frame]) -> None:
        """Send frames in order."""

    @abstractmethod
    def recv(self, timeout: float) -> list[tuple[int, bytes, float]]:
        """Frames received within ``timeout`` s (``0`` polls): (id, data, perf_counter arrival)."""

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:  # noqa: B027 - optional hook
        pass


def read_chunk(sock: socket.socket) -> bytes:
    """What a ready socket has; ``b""`` when it closed or failed."""
    try:
        return sock.recv(65536)
    except OSError:
        return b""


def split_messages(buf: bytes, limit: int = 4096) -> tuple[list[bytes], bytes, bool]:
    """The complete ``< ... >`` socketcand messages in ``buf``, the rest (kept for more data), and
    whether an unterminated message ran past ``limit`` bytes (garbage: discarded). Text outside
    messages is discarded."""
    found, rest, overflow = _messages(buf, limit)
    return [m.group() for m in found], rest, overflow


def _messages(buf: bytes, limit: int) -> tuple[list[re.Match], bytes, bool]:
    """:func:`split_messages` as matches of ``_MESSAGE``: a ``send`` message's fields are its groups."""
    found = list(_MESSAGE.finditer(buf, 0, buf.rfind(b">") + 1))  # each "<" in there ends: linear
    tail = buf[found[-1].end():] if found else buf
    start = tail.find(b"<")
    if start < 0:
        return found, b"", False
    return (found, b"", True) if len(tail) - start > limit else (found, tail, False)


class _Client:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.buf = b""
        self.out = bytearray()  # sent to it, not yet taken by its socket
        self.stage = "open"  # open -> rawmode -> wait -> active
        self.since = 0.0


class SocketcandServer(Port):
    """socketcand raw-mode server on ``host:port`` (port 0 picks a free one)."""

    #: after ``< rawmode >`` is acknowledged, frames are held back this long (or until the client
    #: sends one) so that python-can's handshake reads its ``< ok >`` alone
    SETTLE_S = 0.05
    #: a client that leaves this much unread is gone (a bus never waits for a node that stopped
    #: listening; blocking on it would also stall every other client): it is dropped
    BACKLOG_BYTES = 8 << 20

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "can0", coalescing: bool = False):
        self.channel = channel
        #: clients write without TCP_NODELAY (lockstep, ``?tcp_tune=0``): acked at once before each wait
        self.coalescing = coalescing
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.address = self.listener.getsockname()[:2]
        self.clients: list[_Client] = []
        self.malformed = 0

    @property
    def connected(self) -> bool:
        return any(c.stage == "active" for c in self.clients)

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        client = _Client(sock)
        self.clients.append(client)
        self._write(client, b"< hi >")

    def _drop(self, client: _Client) -> None:
        if client in self.clients:
            self.clients.remove(client)
            client.sock.close()

    def send(self, frames: list[Frame]) -> None:
        self._send_to([c for c in self.clients if self._ready(c)], frames)

    def _ready(self, c: _Client) -> bool:
        if c.stage == "wait" and time.perf_counter() - c.since > self.SETTLE_S:
            c.stage = "active"
        return c.stage == "active"

    def _send_to(self, clients: list[_Client], frames: list[Frame]) -> None:
        if not frames or not clients:
            return
        t = time.time()
        stamp = f"{int(t)}.{int(t * 1e6) % 1000000:06d}"
        text = "".join([f"< frame {i:03X} {stamp} {d.hex().upper()} >" for i, d in frames]).encode()
        for c in list(clients):
            self._write(c, text)

    def _write(self, c: _Client, data: bytes) -> None:
        """Queue ``data`` for ``c`` and send what its socket takes now, without waiting."""
        c.out += data
        try:
            while c.out:
                sent = c.sock.send(c.out)
                del c.out[:sent]
        except (BlockingIOError, InterruptedError):
            if len(c.out) > self.BACKLOG_BYTES:
                self._drop(c)
        except OSError:
            self._drop(c)

    def recv(self, timeout: float) -> list[tuple[int, bytes, float]]:
        # About to wait for a client: ack what it sends at once, so that its Nagle (a lockstep client's
        # tcp_tune=0) never holds a write for a delayed ack. While busy, acks ride on the frames sent back.
        if timeout > 0 and self.coalescing and _QUICKACK is not None:
            for c in self.clients:
                c.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
        socks = [self.listener] + [c.sock for c in self.clients]
        backlog = [c.sock for c in self.clients if c.out]
        ready, writable, _ = select.select(socks, backlog, [], max(timeout, 0.0))
        for s in writable:
            client = next((c for c in self.clients if c.sock is s), None)
            if client is not None:
                self._write(client, b"")
        out: list[tuple[int, bytes, float]] = []
        now = time.perf_counter()
        for s in ready:
            if s is self.listener:
                self._accept()
                continue
            client = next((c for c in self.clients if c.sock is s), None)
            if client is None:  # dropped above
                continue
            try:
                chunk = s.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                chunk = b""
            if not chunk:
                self._drop(client)
                continue
            client.buf += chunk
            frames = self._parse(client)
            if frames:
                client.stage = "active" if client.stage == "wait" else client.stage
                out.extend((i, d, now) for i, d in frames)
                others = [c for c in self.clients if c is not client and self._ready(c)]
                self._send_to(others, frames)
        return out

    def _parse(self, c: _Client) -> list[Frame]:
        frames: list[Frame] = []
        found, c.buf, overflow = _messages(c.buf, 4096)
        self.malformed += overflow
        for m in found:
            if m.group(1) is not None:  # a send
                frame = send_frame(m)
                if frame is None:
                    self.malformed += 1
                else:
                    frames.append(frame)
            elif c.stage == "open" and m.group().startswith(b"< open"):
                self._write(c, b"< ok >")
                c.stage = "rawmode"
            elif c.stage == "rawmode" and m.group().startswith(b"< rawmode"):
                self._write(c, b"< ok >")
                c.stage, c.since = "wait", time.perf_counter()
            else:
                self.malformed += 1
        return frames

    def close(self) -> None:
        for c in list(self.clients):
            self._drop(c)
        self.listener.close()


class BusPort(Port):
    """A python-can bus (SocketCAN ``vcan0``/``can0``, or any python-can interface)."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.malformed = 0

    def send(self, frames: list[Frame]) -> None:
        for i, d in frames:
            self.bus.send(can.Message(arbitration_id=i, data=d, is_extended_id=False, is_fd=len(d) > 8,
                                      bitrate_switch=len(d) > 8))

    def recv(self, timeout: float) -> list[tuple[int, bytes, float]]:
        out = []
        msg = self.bus.recv(timeout)
        while msg is not None:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                self.malformed += 1
            else:
                out.append((msg.arbitration_id, bytes(msg.data)))
            msg = self.bus.recv(0.0)
        now = time.perf_counter()  # when the last arrived, for all: one run of batches (late, never early)
        return [(i, d, now) for i, d in out]

    def close(self) -> None:
        self.bus.shutdown()

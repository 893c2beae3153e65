"""A fault-injecting socketcand proxy between the compensator and the drive's socketcand server.

    python -m firmware_sim.fault_proxy --upstream 127.0.0.1:29536 --seed 1 \\
        --down '{"loss": 0.01}' --up '{"stall": 0.001}' --sever-after 5 --seconds 60

The compensator connects its python-can ``socketcand`` bus (unmodified) to the proxy, which
connects each client to the drive's server and forwards the ASCII stream both ways, one
``< ... >`` message at a time. The handshake passes untouched; frames get the faults of their
direction (:class:`LinkFaults`: ``loss``, ``duplicate``, ``reorder``, ``corrupt_seq``,
``corrupt_length``, ``corrupt_id``, ``stall``), each drawn per frame from one seeded generator.
``sever_after_s`` closes every connection once, that long after the first client connected.

Each fault exactly: ``docs/benches.md`` ("The fault proxy").
"""

from __future__ import annotations

import argparse
import json
import random
import re
import select
import socket
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields

from hil.core import ParameterError
from hil.protocol import codec

from .ports import SEND, read_chunk, send_frame, split_messages

UP, DOWN = "up", "down"
KINDS = ("loss", "duplicate", "reorder", "corrupt_seq", "corrupt_length", "corrupt_id", "stall")
REORDER_WAIT_S = 0.005  #: a held frame goes out alone when no other frame follows within this
_FRAME = re.compile(rb"<\s*frame\s+([0-9A-Fa-f]{1,8})\s+(\S+)\s+([0-9A-Fa-f]*)\s*>")
_BATCH_IDS = frozenset(i for fd in (False, True) for i in (codec.layout(fd)[1], *codec.layout(fd)[2].values()))
_UNUSED_IDS = tuple(sorted(set(range(0x800)) - {m.frame_id for m in codec.database().messages}))

Frame = tuple[int, bytes, bytes]  # (id, payload, timestamp text: downstream only)


@dataclass(frozen=True)
class LinkFaults:
    """Per-frame fault probabilities of one direction, each in ``[0, 1]`` (see the module doc).

    ``stall_ms`` is the (low, high) range of a latency spike, ``0 < low <= high <= 1000``;
    ``ids`` limits the faults to frames with these arbitration ids (None: every frame).
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt_seq: float = 0.0
    corrupt_length: float = 0.0
    corrupt_id: float = 0.0
    stall: float = 0.0
    stall_ms: tuple[float, float] = (1.0, 20.0)
    ids: frozenset[int] | None = None

    def __post_init__(self):
        for kind in KINDS:
            p = getattr(self, kind)
            if not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
                raise ParameterError(kind, p, "a probability per frame in [0, 1]")
        lo, hi = self.stall_ms
        if not 0 < lo <= hi <= 1000:
            raise ParameterError("stall_ms", self.stall_ms, "(low, high) with 0 < low <= high <= 1000 ms")
        if self.ids is not None:
            object.__setattr__(self, "ids", frozenset(int(i) for i in self.ids))

    @classmethod
    def from_dict(cls, d: dict) -> LinkFaults:
        """From JSON-like ``{"loss": 0.01, "stall_ms": [1, 20], "ids": [256]}``; unknown keys are refused."""
        names = {f.name for f in fields(cls)}
        for key in d:
            if key not in names:
                raise ParameterError(key, d[key], "one of " + ", ".join(sorted(names)))
        d = dict(d)
        if "stall_ms" in d:
            d["stall_ms"] = tuple(d["stall_ms"])
        return cls(**d)

    def applies(self, arb: int) -> bool:
        return self.ids is None or arb in self.ids


@dataclass
class _Stream:
    """One direction of one connection: parse buffer, held frame, output queue."""

    out: socket.socket
    buf: bytes = b""
    held: bytes | None = None  # a frame waiting to be reordered
    held_until: float = 0.0
    held_id: int = 0
    stall_until: float = 0.0
    queue: deque = field(default_factory=deque)  # (release time, bytes), in order


class _Connection:
    def __init__(self, client: socket.socket, drive: socket.socket):
        self.client, self.drive = client, drive
        self.streams = {client: (UP, _Stream(drive)), drive: (DOWN, _Stream(client))}

    def close(self) -> None:
        for s in (self.client, self.drive):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()


class FaultProxy:
    """socketcand proxy on ``listen`` to the drive's server at ``upstream``, injecting faults.

    Parameters
    ----------
    upstream : (host, port) of the drive's socketcand server
    up, down : faults of the frames compensator -> drive and drive -> compensator
    seed : seed of the one generator every fault is drawn from
    sever_after_s : close every connection this long after the first client connected (once)
    listen : (host, port) to listen on (port 0 picks a free one)
    on_frame : called as ``on_frame(direction, id, payload)`` for every frame forwarded (after
        its faults, from the proxy's thread), e.g. to check what reached the drive

    ``counters[direction]`` counts ``frames`` seen and each fault injected, :attr:`severed` the
    connections cut; ``events`` holds ``(perf_counter time, direction, kind, id)`` of every fault
    (direction ``"both"`` for a sever; the last 100000).
    """

    def __init__(self, upstream: tuple[str, int], up: LinkFaults | None = None, down: LinkFaults | None = None,
                 seed: int = 0, sever_after_s: float | None = None, listen: tuple[str, int] = ("127.0.0.1", 0),
                 on_frame: Callable[[str, int, bytes], None] | None = None):
        if sever_after_s is not None and not sever_after_s >= 0:
            raise ParameterError("sever_after_s", sever_after_s, ">= 0 s or None")
        self.upstream = (upstream[0], int(upstream[1]))
        self.faults = {UP: up or LinkFaults(), DOWN: down or LinkFaults()}
        self.rng = random.Random(seed)
        self.sever_after_s = sever_after_s
        self.on_frame = on_frame
        self.counters = {UP: Counter(), DOWN: Counter()}
        self.events: deque[tuple[float, str, str, int]] = deque(maxlen=100000)
        self.connections_served = 0
        self.severed = 0
        self.listener = socket.create_server(listen)
        self.listener.setblocking(False)
        self.address = self.listener.getsockname()[:2]
        self._connections: list[_Connection] = []
        self._first_connect: float | None = None
        self._sever_now = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """``socketcand://HOST:PORT`` of the proxy, for :func:`hil.protocol.link.bus_config`."""
        return f"socketcand://{self.address[0]}:{self.address[1]}"

    def set_faults(self, up: LinkFaults | None = None, down: LinkFaults | None = None) -> None:
        """Change the faults of a direction (None keeps it) while running."""
        self.faults = {UP: up or self.faults[UP], DOWN: down or self.faults[DOWN]}

    def sever(self) -> None:
        """Close both sockets of every current connection now."""
        self._sever_now.set()

    def start(self) -> FaultProxy:
        self._thread = threading.Thread(target=self.serve, name="fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- the loop ----------------------------------------------------------------------------
    def serve(self, seconds: float | None = None) -> None:
        """Proxy until :meth:`stop` (or ``seconds``); closes everything at the end."""
        t_end = None if seconds is None else time.perf_counter() + seconds
        try:
            while not self._stop.is_set() and (t_end is None or time.perf_counter() < t_end):
                self._once()
        finally:
            for c in list(self._connections):
                self._close(c)
            self.listener.close()

    def _once(self) -> None:
        now = time.perf_counter()
        wake = [t for c in self._connections for _, s in c.streams.values()
                for t in ((s.queue[0][0],) if s.queue else ()) + ((s.held_until,) if s.held else ())]
        timeout = min([0.02] + [max(t - now, 0.0) for t in wake])
        socks = [self.listener] + [s for c in self._connections for s in (c.client, c.drive)]
        ready, _, _ = select.select(socks, [], [], timeout)
        now = time.perf_counter()
        for sock in ready:
            if sock is self.listener:
                self._accept(now)
                continue
            conn = next((c for c in self._connections if sock in c.streams), None)
            if conn is None:
                continue
            data = read_chunk(sock)
            if not data:
                self._close(conn)
                continue
            direction, stream = conn.streams[sock]
            self._feed(direction, stream, data, now)
        now = time.perf_counter()
        for conn in list(self._connections):
            for direction, stream in conn.streams.values():
                if stream.held is not None and now >= stream.held_until:
                    self._queue(direction, stream, [stream.held], now)
                    stream.held = None
                if not self._flush(stream, now):
                    self._close(conn)
                    break
        due = self._first_connect is not None and self.sever_after_s is not None and \
            now - self._first_connect >= self.sever_after_s
        if self._sever_now.is_set() or due:
            if due:
                self.sever_after_s = None
            self._sever_now.clear()
            for conn in list(self._connections):
                self.severed += 1
                self.events.append((now, "both", "sever", 0))
                self._close(conn)

    def _accept(self, now: float) -> None:
        try:
            client, _ = self.listener.accept()
        except BlockingIOError:
            return
        try:
            drive = socket.create_connection(self.upstream, timeout=2.0)
        except OSError:
            client.close()  # the drive is down: the client sees a closed connection and retries
            return
        for s in (client, drive):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.settimeout(None)
        self._connections.append(_Connection(client, drive))
        self.connections_served += 1
        if self._first_connect is None:
            self._first_connect = now

    def _close(self, conn: _Connection) -> None:
        if conn in self._connections:
            self._connections.remove(conn)
            conn.close()

    # ---- messages ----------------------------------------------------------------------------
    def _feed(self, direction: str, stream: _Stream, data: bytes, now: float) -> None:
        """Parse complete messages; queue what this chunk becomes after the faults, as one write."""
        messages, stream.buf, _ = split_messages(stream.buf + data)
        out: list[bytes] = []
        for msg in messages:
            frame = _parse(direction, msg)
            if frame is None:
                out.append(msg)  # handshake or anything else: untouched
            else:
                out += self._faults(direction, stream, frame, msg, now)
        self._queue(direction, stream, out, now)

    def _queue(self, direction: str, stream: _Stream, messages: list[bytes], now: float) -> None:
        if messages:
            stream.queue.append((max(now, stream.stall_until), b"".join(messages)))

    def _flush(self, stream: _Stream, now: float) -> bool:
        while stream.queue and stream.queue[0][0] <= now:
            try:
                stream.out.sendall(stream.queue.popleft()[1])
            except OSError:
                return False
        return True

    def _record(self, now: float, direction: str, kind: str, arb: int) -> None:
        self.counters[direction][kind] += 1
        self.events.append((now, direction, kind, arb))

    def _faults(self, direction: str, stream: _Stream, frame: Frame, msg: bytes, now: float) -> list[bytes]:
        """The messages one frame becomes (in order), the held frame of a reorder included."""
        f = self.faults[direction]
        arb, data, stamp = frame
        self.counters[direction]["frames"] += 1
        rng = self.rng
        if not f.applies(arb):
            return self._emit(direction, stream, [msg], frame, now)
        if f.stall and rng.random() < f.stall:
            stream.stall_until = max(stream.stall_until, now) + rng.uniform(*f.stall_ms) / 1000
            self._record(now, direction, "stall", arb)
        if f.loss and rng.random() < f.loss:
            self._record(now, direction, "loss", arb)
            return []
        changed = False
        if f.corrupt_seq and arb in _BATCH_IDS and data and rng.random() < f.corrupt_seq:
            data = bytes([(data[0] & 0xF0) | ((data[0] + rng.randint(1, 15)) & 0x0F)]) + data[1:]
            changed = True
            self._record(now, direction, "corrupt_seq", arb)
        if f.corrupt_length and rng.random() < f.corrupt_length:
            data = data[:-1] if data and (len(data) >= 64 or rng.random() < 0.5) else data + bytes([rng.randrange(256)])
            changed = True
            self._record(now, direction, "corrupt_length", arb)
        if f.corrupt_id and rng.random() < f.corrupt_id:
            self._record(now, direction, "corrupt_id", arb)
            arb = rng.choice(_UNUSED_IDS)
            changed = True
        if changed:
            frame = (arb, data, stamp)
            msg = _format(direction, frame)
        copies = [msg]
        if f.duplicate and rng.random() < f.duplicate:
            self._record(now, direction, "duplicate", arb)
            copies.append(msg)
        if f.reorder and stream.held is None and rng.random() < f.reorder:
            stream.held, stream.held_until, stream.held_id = b"".join(copies), now + REORDER_WAIT_S, arb
            self._notify(direction, frame, len(copies))
            return []
        return self._emit(direction, stream, copies, frame, now)

    def _emit(self, direction: str, stream: _Stream, copies: list[bytes], frame: Frame, now: float) -> list[bytes]:
        self._notify(direction, frame, len(copies))
        if stream.held is not None:  # the frame held for reordering goes out after this one
            self._record(now, direction, "reorder", stream.held_id)
            copies, stream.held = copies + [stream.held], None
        return copies

    def _notify(self, direction: str, frame: Frame, count: int) -> None:
        if self.on_frame is not None:
            for _ in range(count):
                self.on_frame(direction, frame[0], frame[1])


def _parse(direction: str, msg: bytes) -> Frame | None:
    if direction == UP:
        m = SEND.fullmatch(msg)
        frame = None if m is None else send_frame(m)
        return None if frame is None else (*frame, b"")
    m = _FRAME.fullmatch(msg)
    if m is None or len(m.group(3)) % 2:
        return None
    return int(m.group(1), 16), bytes.fromhex(m.group(3).decode()), m.group(2)


def _format(direction: str, frame: Frame) -> bytes:
    arb, data, stamp = frame
    if direction == UP:
        return f"< send {arb:03X} {len(data):X} {' '.join(f'{b:x}' for b in data)} >".encode()
    return b"< frame %03X %s %s >" % (arb, stamp, data.hex().upper().encode())


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_sim.fault_proxy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--upstream", required=True, help="HOST:PORT of the drive's socketcand server")
    ap.add_argument("--listen", default="127.0.0.1:0", help="HOST:PORT to listen on (port 0: a free one)")
    ap.add_argument("--up", default="{}", help="faults compensator -> drive, one JSON object (LinkFaults)")
    ap.add_argument("--down", default="{}", help="faults drive -> compensator, one JSON object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sever-after", type=float, default=None, help="seconds after the first connection")
    ap.add_argument("--seconds", type=float, default=None, help="stop by itself after this long")
    args = ap.parse_args(argv)
    try:
        proxy = FaultProxy(_host_port(args.upstream), LinkFaults.from_dict(json.loads(args.up)),
                           LinkFaults.from_dict(json.loads(args.down)), args.seed, args.sever_after,
                           _host_port(args.listen))
    except (ValueError, TypeError, OSError) as exc:
        print(f"fault_proxy: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"ready": proxy.url}), flush=True)
    try:
        proxy.serve(args.seconds)
    except KeyboardInterrupt:
        pass
    print(json.dumps({"counters": {d: dict(c) for d, c in proxy.counters.items()}, "severed": proxy.severed}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

# Over 500 lines: one codec for every message of drive.dbc; the frames share their checks and layouts.
"""Codec of the drive <-> compensator CAN protocol; ``drive.dbc`` is its reference.

Little-endian signals, 11-bit ids; samples are 12-bit signed counts in ``[-2047, 2047]``, scaled by
what the drive states in DRIVE_INFO. PES and injection batches (5 samples classic, 40 FD) are the
hot path: their bit layout is read from the DBC once, and runs of them are packed and unpacked in one
compiled call (:mod:`.packing`, :func:`decode_many`); every other message goes through cantools.
:func:`decode` raises only :class:`FrameError`, whatever the bytes.

The message table and the timing of each message: ``docs/protocol.md``.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import cantools
import numpy as np

from hil.core import Channel, DriveInfo, ParameterError

from . import packing

DBC_PATH = Path(__file__).with_name("drive.dbc")
PROTOCOL_VERSION = 1
COUNT_MAX = 2047  #: largest magnitude of a sample count (symmetric 12-bit range)
SEQ_MODULO = 16  #: batch sequence numbers are 4 bits
ALL_PAGES = 0xFF  #: INFO_REQUEST page asking for every DRIVE_INFO page
NAME_CHARS = 7  #: preset-name characters per DRIVE_INFO text page


class FrameError(ValueError):
    """A received frame that cannot be decoded; ``reason`` is "unknown_id", "length" or "value"."""

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)


class Command(enum.IntEnum):
    DISENGAGE = 0
    ENGAGE = 1


class EngageResult(enum.IntEnum):
    OK = 0
    BAD_CHANNEL = 1
    BAD_LOOKAHEAD = 2
    DISENGAGED = 3


class DriveState(enum.IntEnum):
    IDLE = 0
    ENGAGED = 1
    WATCHDOG = 2
    FAULT = 3


class StatusFlags(enum.IntFlag):
    """DRIVE_STATUS flags byte (one DBC signal per bit: ``flag_<name>``)."""

    CLAMPED = 1
    LATE = 2
    LOST = 4
    WATCHDOG = 8
    DAC_SATURATED = 16
    REJECTED = 32


@functools.cache
def database() -> cantools.database.can.Database:
    """The protocol's cantools database, loaded once from ``drive.dbc``."""
    return cantools.database.load_file(DBC_PATH)


# ---------------------------------------------------------------------------------------------- frames

class _Frame:
    """Non-batch frames: fields are the DBC signals of ``message`` unless a subclass maps them;
    ``decoders`` turns a received signal into its field's type (an enum, a channel); ``counters`` are
    16-bit counts sent saturated at 65535."""

    message: ClassVar[str]
    decoders: ClassVar[dict[str, Callable[[Any], Any]]] = {}
    counters: ClassVar[tuple[str, ...]] = ()

    def signals(self) -> dict[str, Any]:
        return _saturate({f.name: getattr(self, f.name) for f in fields(self)}, self.counters)

    @classmethod
    def from_signals(cls, signals: dict[str, Any]) -> _Frame:
        return cls(**{k: cls.decoders[k](v) if k in cls.decoders else v for k, v in signals.items()})


def _enum(kind: type[enum.IntEnum], value: int, name: str) -> enum.IntEnum:
    try:
        return kind(value)
    except ValueError:
        raise FrameError("value", f"{name}={value} is not one of {[int(k) for k in kind]}") from None


def _channel(value: int) -> Channel | int:
    """A channel as received: :class:`Channel` when valid, else the raw number (for BAD_CHANNEL)."""
    return Channel(value) if value in Channel._value2member_map_ else value


@dataclass(frozen=True)
class Engage(_Frame):
    """ENGAGE: ``command`` 0 disengage / 1 engage; ``start_sample`` 0 lets the drive choose."""

    message: ClassVar[str] = "ENGAGE"
    decoders: ClassVar[dict[str, Callable[[Any], Any]]] = {
        "command": lambda v: _enum(Command, v, "command"), "channel": _channel}
    command: Command
    channel: Channel | int
    lookahead: int
    start_sample: int = 0


@dataclass(frozen=True)
class EngageAck(_Frame):
    """ENGAGE_ACK: the drive's answer to ENGAGE; ``start_sample`` is the sample its first injection is for."""

    result: EngageResult
    channel: Channel | int
    lookahead: int
    start_sample: int

    message: ClassVar[str] = "ENGAGE_ACK"
    decoders: ClassVar[dict[str, Callable[[Any], Any]]] = {
        "result": lambda v: _enum(EngageResult, v, "result"), "channel": _channel}


@dataclass(frozen=True)
class DriveSync(_Frame):
    message: ClassVar[str] = "DRIVE_SYNC"
    sample_index: int  # of the next PES batch's first sample: sector 0's, or before it where b does not divide N
    revolution: int


_COUNTER_MAX = 0xFFFF


def _saturate(signals: dict[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    for name in names:
        if isinstance(signals[name], int | np.integer) and signals[name] > _COUNTER_MAX:
            signals[name] = _COUNTER_MAX
    return signals


_FLAG_SIGNALS = tuple((f"flag_{f.name.lower()}", int(f)) for f in StatusFlags)  # DBC signal name, bit
_ALL_FLAGS = sum(bit for _, bit in _FLAG_SIGNALS)


@dataclass(frozen=True)
class DriveStatus(_Frame):
    """DRIVE_STATUS, once a revolution: the drive's state, its flags and its counters (saturated at 65535)."""

    message: ClassVar[str] = "DRIVE_STATUS"
    counters: ClassVar[tuple[str, ...]] = ("late", "lost", "clamped")
    state: DriveState
    flags: StatusFlags
    late: int
    lost: int
    clamped: int

    def signals(self) -> dict[str, Any]:
        flags = int(self.flags) if isinstance(self.flags, int) else -1
        if flags < 0 or flags & ~_ALL_FLAGS:
            raise ParameterError("DriveStatus.flags", self.flags, "StatusFlags (bits 0..5)")
        s = {"state": self.state, "late": self.late, "lost": self.lost, "clamped": self.clamped}
        s.update({name: int(flags & bit != 0) for name, bit in _FLAG_SIGNALS})
        return _saturate(s, self.counters)

    @classmethod
    def from_signals(cls, s: dict[str, Any]) -> DriveStatus:
        flags = StatusFlags(sum(bit for name, bit in _FLAG_SIGNALS if s[name]))
        return cls(_enum(DriveState, s["state"], "state"), flags, s["late"], s["lost"], s["clamped"])


@dataclass(frozen=True)
class Heartbeat(_Frame):
    """COMP_HEARTBEAT; ``state`` is the runtime's own state code."""

    message: ClassVar[str] = "COMP_HEARTBEAT"
    counters: ClassVar[tuple[str, ...]] = ("late", "lost", "errors")
    state: int
    counter: int
    late: int
    lost: int
    errors: int


@dataclass(frozen=True)
class InfoRequest(_Frame):
    message: ClassVar[str] = "INFO_REQUEST"
    page: int = ALL_PAGES

    @classmethod
    def from_signals(cls, s: dict[str, Any]) -> InfoRequest:
        if s["page"] != ALL_PAGES and s["page"] >= INFO_PAGES:
            raise FrameError("value", f"INFO_REQUEST page={s['page']}: allowed 0..{INFO_PAGES - 1} or 0xFF")
        return cls(s["page"])


@dataclass(frozen=True)
class DriveInfoPage(_Frame):
    """One DRIVE_INFO page; ``values`` maps the page's DBC signals to numbers (text pages: str)."""

    message: ClassVar[str] = "DRIVE_INFO"
    page: int
    values: dict[str, Any]

    def signals(self) -> dict[str, Any]:
        s = {"page": self.page}
        for name, value in self.values.items():
            if isinstance(value, str):
                if not _is_name(value, NAME_CHARS):
                    raise ParameterError(f"DriveInfoPage.{name}", value,
                                         f"at most {NAME_CHARS} printable ASCII characters")
                value = int.from_bytes(value.encode("ascii").ljust(NAME_CHARS, b"\0"), "little")
            s[name] = value
        return s

    @classmethod
    def from_signals(cls, s: dict[str, Any]) -> DriveInfoPage:
        page = s.pop("page")
        for name, value in s.items():
            if isinstance(value, float):
                if not math.isfinite(value):
                    raise FrameError("value", f"DRIVE_INFO page {page}: {name}={value} is not finite")
            elif _TEXT.get(page) == name:
                s[name] = _text(value.to_bytes(NAME_CHARS, "little"), page)
        return cls(page, s)


def _is_name(text: str, length: int) -> bool:
    return len(text) <= length and text.isascii() and text.isprintable()


def _text(raw: bytes, page: int) -> str:
    text = raw.rstrip(b"\0")
    if not all(0x20 <= c < 0x7F for c in text):
        raise FrameError("value", f"DRIVE_INFO page {page}: {raw!r} is not printable ASCII, NUL padded")
    return text.decode("ascii")


class _Batch:
    """Equality of batch frames compares the counts element-wise."""

    def __eq__(self, other: object) -> bool:
        return (type(other) is type(self) and self._key() == other._key()
                and np.array_equal(self.counts, other.counts))

    def _key(self) -> tuple:
        return (self.seq,)


@dataclass(frozen=True, eq=False)
class PesBatch(_Batch):
    """B consecutive PES samples in raw counts (``counts``, length B of the layout)."""

    seq: int
    counts: np.ndarray


@dataclass(frozen=True, eq=False)
class InjectionBatch(_Batch):
    """B consecutive injection samples for ``channel``, in raw counts."""

    channel: Channel
    seq: int
    counts: np.ndarray

    def _key(self) -> tuple:
        return (self.channel, self.seq)


Frame = PesBatch | InjectionBatch | Engage | EngageAck | DriveSync | DriveStatus | Heartbeat | InfoRequest \
    | DriveInfoPage

# --------------------------------------------------------------------------------------- batch layout


@dataclass(frozen=True)
class _BatchLayout:
    """Bit layout of one batch message, read from its DBC signals."""

    name: str
    frame_id: int
    length: int  # bytes
    seq_start: int
    seq_bits: int
    starts: tuple[int, ...]  # start bit of each sample
    bits: int  # width of a sample
    lo: int  # smallest valid count (DBC minimum)
    hi: int

    @classmethod
    def from_message(cls, message: cantools.database.can.Message) -> _BatchLayout:
        seq = message.get_signal_by_name("seq")
        samples = [s for s in message.signals if s is not seq]
        samples.sort(key=lambda s: int(s.name.rsplit("_", 1)[1]))
        if (any(s.byte_order != "little_endian" or s.length > packing.MAX_WIDTH for s in message.signals)
                or seq.is_signed
                or len({(s.length, s.is_signed, s.minimum, s.maximum) for s in samples}) != 1
                or not samples[0].is_signed):
            raise RuntimeError(f"{DBC_PATH}: {message.name} is not a little-endian batch of equal samples "
                               f"(each at most {packing.MAX_WIDTH} bits)")
        return cls(message.name, message.frame_id, message.length, seq.start, seq.length,
                   tuple(s.start for s in samples), samples[0].length, int(samples[0].minimum),
                   int(samples[0].maximum))

    @property
    def batch(self) -> int:
        return len(self.starts)

    @functools.cached_property
    def _starts(self) -> np.ndarray:
        return np.array(self.starts, dtype=np.int64)

    def pack(self, seq: int, counts: Any, batches: int = 1) -> bytes:
        """``batches`` payloads back to back from ``B * batches`` counts, counters from ``seq`` on (modulo
        ``SEQ_MODULO``); raises ParameterError naming the field (the encode side)."""
        arr = np.asarray(counts)
        if arr.shape != (self.batch * batches,) or arr.dtype.kind not in "iu":
            raise ParameterError("counts", f"{arr.dtype} array of shape {arr.shape}",
                                 f"{self.batch * batches} integer counts for {batches} x {self.name}")
        if not isinstance(seq, int | np.integer) or not 0 <= seq < 1 << self.seq_bits:
            raise ParameterError("seq", seq, f"integer in [0, {(1 << self.seq_bits) - 1}]")
        arr = np.minimum(arr, self.hi + 1) if arr.dtype == np.uint64 else arr  # beyond int64: out of range
        payloads, ok = packing.pack(arr.astype(np.int64).reshape(batches, self.batch), int(seq), SEQ_MODULO,
                                    self.length, self._starts, self.bits, self.seq_start, self.seq_bits, self.lo,
                                    self.hi)  # one signature: compiled (or loaded) at import, below
        if not ok:
            raise ParameterError("counts", [int(v) for v in arr if not self.lo <= v <= self.hi],
                                 f"[{self.lo}, {self.hi}]")
        return payloads.tobytes()

    def unpack(self, data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """``n`` payloads back to back -> counters ``(n,)``, counts ``(n, B)`` int16, which rows are valid
        (a count below the DBC minimum is reserved), and how many are not."""
        return packing.unpack(np.frombuffer(data, dtype=np.uint8), self.length, self._starts, self.bits,
                              self.seq_start, self.seq_bits, self.lo)

    def reserved(self, counts: np.ndarray) -> FrameError:
        return FrameError("value", f"{self.name} (0x{self.frame_id:03X}): count {int(counts.min())} is reserved "
                                   f"(valid [{self.lo}, {self.hi}])")


def _layouts() -> dict[tuple[bool, str], _BatchLayout]:
    db = database()
    out = {}
    for fd, suffix in ((False, ""), (True, "_FD")):
        for stream in ("PES", "INJ_DAC", "INJ_REF"):
            out[fd, stream] = _BatchLayout.from_message(db.get_message_by_name(f"{stream}_BATCH{suffix}"))
    return out


_LAYOUT = _layouts()
for _lay in _LAYOUT.values():  # the kernels compiled (or loaded from numba's cache) now, not on a first frame
    _lay.unpack(_lay.pack(0, np.zeros(_lay.batch, dtype=np.int16)))
_STREAM = {Channel.DAC: "INJ_DAC", Channel.REF: "INJ_REF"}
_CHANNEL = {stream: channel for channel, stream in _STREAM.items()}
_BATCH_BY_ID = {lay.frame_id: (stream, lay) for (_, stream), lay in _LAYOUT.items()}
_FRAME_CLASSES = {cls.message: cls for cls in (Engage, EngageAck, DriveSync, DriveStatus, Heartbeat,
                                               InfoRequest, DriveInfoPage)}
_INFO = database().get_message_by_name("DRIVE_INFO")
INFO_PAGES = 1 + max(i for s in _INFO.signals for i in (s.multiplexer_ids or ()))  #: DRIVE_INFO pages
_TEXT = {s.multiplexer_ids[0]: s.name for s in _INFO.signals if s.name.startswith("preset_")}


def layout(fd: bool) -> tuple[int, int, dict[Channel, int]]:
    """``(batch_size, pes_id, {Channel.DAC: id, Channel.REF: id})`` of the classic or FD layout."""
    return (_LAYOUT[fd, "PES"].batch, _LAYOUT[fd, "PES"].frame_id,
            {ch: _LAYOUT[fd, stream].frame_id for ch, stream in _STREAM.items()})


# ------------------------------------------------------------------------------------- encode/decode


def _checked(message: cantools.database.can.Message, signals: dict[str, Any]) -> dict[str, Any]:
    """Encode-side range checks naming the field (ParameterError); plain ints and floats out."""
    out = {}
    ranges = _ranges(message.name)
    if not message.is_multiplexed() and signals.keys() != ranges.keys():  # a multiplexed one: cantools checks
        odd = sorted(signals.keys() ^ ranges.keys())
        raise ParameterError(message.name, odd, f"exactly the signals {sorted(ranges)}")
    for name, value in signals.items():
        is_float, lo, hi = ranges[name]
        if is_float:
            if not isinstance(value, int | float | np.floating) or not abs(value) <= _FLOAT32_MAX:
                raise ParameterError(f"{message.name}.{name}", value, "finite float32")
            out[name] = float(value)
            continue
        if not isinstance(value, int | np.integer) or not lo <= value <= hi:
            raise ParameterError(f"{message.name}.{name}", value, f"integer in [{lo}, {hi}]")
        out[name] = int(value)
    return out


@functools.cache
def _ranges(message: str) -> dict[str, tuple[bool, int, int]]:
    """``signal -> (is_float, lo, hi)`` of a message: the raw range its bits hold."""
    out = {}
    for sig in database().get_message_by_name(message).signals:
        lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        out[sig.name] = (sig.is_float, lo, (1 << (sig.length - (1 if sig.is_signed else 0))) - 1)
    return out


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def encode(frame: Frame, fd: bool = False) -> tuple[int, bytes]:
    """Frame -> ``(arbitration_id, payload)``; ``fd`` selects the batch layout (others are the same).

    Raises :class:`~hil.algorithms.base.ParameterError` for a field outside its range
    (counts outside ``[-2047, 2047]``, or not B of them). Counters saturate at 65535.
    """
    if isinstance(frame, PesBatch | InjectionBatch):
        stream = "PES" if isinstance(frame, PesBatch) else _STREAM.get(frame.channel)
        if stream is None:
            raise ParameterError("InjectionBatch.channel", frame.channel, "Channel.DAC or Channel.REF")
        lay = _LAYOUT[bool(fd), stream]
        return lay.frame_id, lay.pack(frame.seq, frame.counts)
    if not isinstance(frame, _Frame):
        raise TypeError(f"not a protocol frame: {frame!r}")
    message = database().get_message_by_name(frame.message)
    if isinstance(frame, DriveInfoPage) and frame.page not in range(INFO_PAGES):
        raise ParameterError("DriveInfoPage.page", frame.page, f"0..{INFO_PAGES - 1}")
    try:
        signals = _checked(message, frame.signals())
    except KeyError as e:
        raise ParameterError(frame.message, e.args[0], "a signal of the message") from None
    try:
        return message.frame_id, bytes(message.encode(signals, scaling=False, strict=message.is_multiplexed()))
    except cantools.database.EncodeError as e:  # e.g. signals not matching the DRIVE_INFO page
        raise ParameterError(frame.message, signals, str(e)) from e


def injection_frames(channel: Channel, seq: int, counts: np.ndarray, fd: bool = False) -> list[tuple[int, bytes]]:
    """Consecutive injection batches for ``channel`` as ``(arbitration_id, payload)``, their counters from
    ``seq`` on (modulo ``SEQ_MODULO``): what ``encode(InjectionBatch(...))`` gives for each, validated once.

    ``counts`` holds a whole number of batches; raises :class:`ParameterError` as :func:`encode` does.
    """
    stream = _STREAM.get(channel)
    if stream is None:
        raise ParameterError("InjectionBatch.channel", channel, "Channel.DAC or Channel.REF")
    return _batch_frames(_LAYOUT[bool(fd), stream], seq, counts)


def pes_frames(seq: int, counts: np.ndarray, fd: bool = False) -> list[tuple[int, bytes]]:
    """Consecutive PES batches, as :func:`injection_frames` (the drive's side)."""
    return _batch_frames(_LAYOUT[bool(fd), "PES"], seq, counts)


def _batch_frames(lay: _BatchLayout, seq: int, counts: np.ndarray) -> list[tuple[int, bytes]]:
    payloads, n = lay.pack(seq, counts, len(counts) // lay.batch), lay.length
    return [(lay.frame_id, payloads[i:i + n]) for i in range(0, len(payloads), n)]


def decode(arbitration_id: int, data: bytes) -> Frame:
    """``(arbitration_id, payload)`` -> frame; raises :class:`FrameError` (only) for anything invalid.

    The payload length must equal the message's length exactly (8, 64 for FD batches,
    1 for INFO_REQUEST).
    """
    try:
        fid = int(arbitration_id) if isinstance(arbitration_id, int | np.integer) else None
        data = data if type(data) is bytes else bytes(memoryview(data))
    except TypeError:
        raise FrameError("value", f"payload must be bytes-like, got {type(data).__name__}") from None
    if fid is None:
        raise FrameError("unknown_id", f"arbitration id must be an integer, got {arbitration_id!r}")
    batch = _BATCH_BY_ID.get(fid)
    try:
        message = batch[1] if batch else database().get_message_by_frame_id(fid)
    except KeyError:
        raise FrameError("unknown_id", f"unknown arbitration id 0x{fid:03X}") from None
    if len(data) != message.length:
        raise FrameError("length", f"{message.name} (0x{fid:03X}) needs {message.length} bytes, "
                                   f"got {len(data)}")
    if batch:
        seqs, counts, valid, _ = batch[1].unpack(data)
        if not valid[0]:
            raise batch[1].reserved(counts[0])
        return BatchRun(batch[0], seqs, counts).batches()[0]
    if message is _INFO and data[0] >= INFO_PAGES:
        raise FrameError("value", f"DRIVE_INFO (0x{fid:03X}) page={data[0]}: allowed 0..{INFO_PAGES - 1}")
    try:
        signals = message.decode(data, decode_choices=False, scaling=False)
    except (cantools.database.DecodeError, ValueError) as e:
        raise FrameError("value", f"{message.name} (0x{fid:03X}): {e}") from None
    return _FRAME_CLASSES[message.name].from_signals(dict(signals))


def decode_many(frames: list[tuple[int, bytes]]) -> list[Frame | BatchRun | FrameError]:
    """:func:`decode` of each frame, in order, with consecutive valid batch frames of one id as one
    :class:`BatchRun` (decoded at once), and each invalid frame as the :class:`FrameError` it raises."""
    out: list[Frame | BatchRun | FrameError] = []
    i, n = 0, len(frames)
    while i < n:
        arb, data = frames[i]
        batch = _BATCH_BY_ID.get(arb) if type(arb) is int else None
        j, length = i, batch[1].length if batch else -1
        while (j < n and type(frames[j][0]) is int and frames[j][0] == arb and type(frames[j][1]) in _PAYLOADS
               and len(frames[j][1]) == length):
            j += 1
        if j == i:
            try:
                out.append(decode(arb, data))
            except FrameError as exc:
                out.append(exc)
            i += 1
            continue
        seqs, counts, valid, invalid = batch[1].unpack(b"".join([d for _, d in frames[i:j]]))
        i, start = j, 0
        if not invalid:
            out.append(BatchRun(batch[0], seqs, counts))
            continue
        for bad in [*np.flatnonzero(~valid), valid.size]:
            if bad > start:
                out.append(BatchRun(batch[0], seqs[start:bad], counts[start:bad]))
            if bad < valid.size:
                out.append(batch[1].reserved(counts[bad]))
            start = bad + 1
    return out


_PAYLOADS = (bytes, bytearray)  # what joins a run (anything else goes through decode)


@dataclass(frozen=True, eq=False)
class BatchRun:
    """Consecutive batch frames of one stream as they arrived (``stream``: ``PES``, ``INJ_DAC`` or
    ``INJ_REF``): their counters ``seqs`` and counts ``(n, B)``."""

    stream: str
    seqs: np.ndarray
    counts: np.ndarray

    @property
    def channel(self) -> Channel | None:
        return _CHANNEL.get(self.stream)

    def batches(self) -> list[PesBatch | InjectionBatch]:
        """The run's frames, one by one."""
        if self.stream == "PES":
            return [PesBatch(int(q), c) for q, c in zip(self.seqs, self.counts, strict=True)]
        return [InjectionBatch(self.channel, int(q), c) for q, c in zip(self.seqs, self.counts, strict=True)]

    def follows(self, seq: int) -> bool:
        """Whether the run's counters go on from ``seq`` one by one (modulo ``SEQ_MODULO``)."""
        return bool(np.all(self.seqs == (seq + 1 + np.arange(self.seqs.size)) % SEQ_MODULO))


# -------------------------------------------------------------------------------------- quantisation


def quantise(values: np.ndarray, lsb: float) -> tuple[np.ndarray, int]:
    """Round ``values`` to counts of ``lsb``, clip to [-2047, 2047]; returns (counts int16, n clipped).

    Raises ValueError for non-finite values (the runtime must never send NaN).
    """
    if not (isinstance(lsb, int | float | np.floating) and math.isfinite(lsb) and lsb > 0):
        raise ParameterError("lsb", lsb, "finite > 0")
    v = np.ascontiguousarray(values, dtype=float)
    counts = np.empty(v.shape, dtype=np.int16)
    clipped, non_finite = packing.counts(v.reshape(-1), float(lsb), COUNT_MAX, counts.reshape(-1))
    if non_finite:
        raise ValueError(f"quantise: {non_finite} non-finite values")
    return counts, clipped


# ---------------------------------------------------------------------------------------- DRIVE_INFO

_NAME_MAX = NAME_CHARS * len(_TEXT)


def info_pages(info: DriveInfo, batch: int) -> list[DriveInfoPage]:
    """The DRIVE_INFO pages describing ``info`` with ``batch`` samples per frame (rpm is rounded)."""
    if not _is_name(info.preset, _NAME_MAX):
        raise ParameterError("preset", info.preset, f"at most {_NAME_MAX} printable ASCII characters")
    given = info.to_dict() | {"batch": batch, "rpm": round(info.rpm)}
    given |= {text: info.preset[NAME_CHARS * k:NAME_CHARS * (k + 1)]
              for k, text in enumerate(_TEXT[p] for p in sorted(_TEXT))}
    pages = []
    for page in range(INFO_PAGES):
        names = [s.name for s in _INFO.signals if s.multiplexer_ids == [page]]
        pages.append(DriveInfoPage(page, {n: given[n] for n in names}))
    return pages


class InfoAssembler:
    """Collects DRIVE_INFO pages (any order, repeats overwrite) into a :class:`DriveInfo`."""

    def __init__(self) -> None:
        self._pages: dict[int, dict[str, Any]] = {}

    def feed(self, page: DriveInfoPage) -> bool:
        """Store one page; returns :attr:`complete`."""
        self._pages[page.page] = dict(page.values)
        return self.complete

    @property
    def missing(self) -> list[int]:
        return [p for p in range(INFO_PAGES) if p not in self._pages]

    @property
    def complete(self) -> bool:
        return not self.missing

    @property
    def batch(self) -> int | None:
        """Samples per batch frame stated by the drive (page 0), None before page 0."""
        return self._pages[0]["batch"] if 0 in self._pages else None

    def info(self) -> DriveInfo:
        """The drive's description; raises ValueError while pages are missing or values are invalid."""
        if self.missing:
            raise ValueError(f"DRIVE_INFO incomplete: pages {self.missing} missing")
        v = {k: x for page in self._pages.values() for k, x in page.items()}
        for name in ("fs_hz", "sectors", "batch", "pes_lsb_track", "dac_lsb", "dac_full_scale",
                     "ref_lsb_track", "ref_full_scale_track", "track_pitch_m"):
            if not v[name] > 0:
                raise ParameterError(f"DRIVE_INFO.{name}", v[name], "> 0")
        v["preset"] = "".join(v.pop(_TEXT[p]) for p in sorted(_TEXT))
        del v["batch"]
        v["rpm"] = float(v["rpm"])
        return DriveInfo(**v)


quantise(np.zeros(1), 1.0)  # its kernel compiled (or loaded) at import, as the packing kernels above

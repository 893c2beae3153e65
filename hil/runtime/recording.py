"""Run recording: every run goes into one directory that numpy and json read without ``hil``.

Streams of PES and injection (float32 with int64 block indexes), channel segments and telemetry lines,
append-only, with no footer: a run cut by a crash reads the same way (:func:`load_run` drops a torn last
line or value). The caller only converts and appends to a bounded in-memory list (a block that does not
fit is dropped and counted); a background thread writes. The format, field by field, and how to read it
with numpy alone: ``docs/recording.md``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hil.core import SCHEMA_VERSION, Channel, DriveInfo, ParameterError

SCHEMA = "hil-run"
_log = logging.getLogger(__name__)

#: write order at every flush: data before the index and segments that refer to it
_STREAMS = ("pes.f32", "injection.f32", "pes_index.i64", "injection_index.i64", "segments.jsonl",
            "telemetry.jsonl")
_STREAM_META = {
    "pes.f32": {"dtype": "<f4", "unit": "track", "index": "pes_index.i64"},
    "pes_index.i64": {"dtype": "<i8", "columns": ["first_sample", "count"]},
    "injection.f32": {"dtype": "<f4", "unit": "DAC units (channel DAC) or track (channel REF)",
                      "index": "injection_index.i64", "segments": "segments.jsonl"},
    "injection_index.i64": {"dtype": "<i8", "columns": ["first_sample", "count"]},
    "segments.jsonl": {"columns": ["offset", "first_sample", "channel"]},
    "telemetry.jsonl": {"columns": ["t", "kind", "data"]},
}


class RecordingError(RuntimeError):
    """The background writer failed (e.g. disk full); raised by :meth:`Recorder.close`."""


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy values, enums, paths and dataclasses made JSON-safe; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    return str(obj)


def _dumps(obj: Any) -> str:
    return json.dumps(jsonable(obj), allow_nan=False, separators=(",", ":"))


class Recorder:
    """Record one run into ``run_dir`` (created; refused if it already holds a run).

    Parameters
    ----------
    run_dir : path
        Directory of the run.
    config : dict
        The run's configuration, stored in ``meta.json``.
    info : DriveInfo
        The drive, stored in ``meta.json``; ``fs_hz`` sets the one-second flush.
    flush_interval_s : float
        Longest time between writes of pending data, 0 < value <= 1 s.
    max_pending_bytes : int
        Bound of the in-memory buffer (>= 1 MiB); blocks beyond it are dropped and counted.
    """

    def __init__(self, run_dir: str | os.PathLike, config: dict[str, Any], info: DriveInfo, *,
                 flush_interval_s: float = 0.5, max_pending_bytes: int = 64 << 20):
        if not 0 < flush_interval_s <= 1.0:
            raise ParameterError("flush_interval_s", flush_interval_s, "0 < value <= 1 s")
        if max_pending_bytes < 1 << 20:
            raise ParameterError("max_pending_bytes", max_pending_bytes, ">= 1 MiB")
        self.run_dir = Path(run_dir)
        if (self.run_dir / "meta.json").exists():
            raise FileExistsError(f"{self.run_dir} already holds a recorded run")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        meta = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
                "start_time": datetime.fromtimestamp(now, UTC).isoformat(), "start_time_unix": now,
                "config": config, "drive": info.to_dict(), "streams": _STREAM_META}
        tmp = self.run_dir / "meta.json.tmp"
        tmp.write_text(json.dumps(jsonable(meta), indent=1, allow_nan=False) + "\n")
        os.replace(tmp, self.run_dir / "meta.json")
        self._files = {name: open(self.run_dir / name, "ab", buffering=0) for name in _STREAMS}
        self._flush_interval = float(flush_interval_s)
        self._max_pending = int(max_pending_bytes)
        self._samples_per_flush = max(1, int(info.fs_hz))
        self._cond = threading.Condition()
        self._pending: list[tuple[str, bytes]] = []
        self._pending_bytes = 0
        self._pending_samples = 0
        self._closing = False
        self._closed = False
        self._channel: Channel | None = None
        self._injection_count = 0
        self.dropped_blocks = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"recorder-{self.run_dir.name}",
                                        daemon=True)
        self._thread.start()

    # -- caller side --------------------------------------------------------------------------
    def _fits(self, size: int) -> bool:
        """Under the lock: whether ``size`` more bytes may be queued (counts a drop if not)."""
        if self._closing:
            raise RuntimeError("recorder is closed")
        if self.error is not None or self._pending_bytes + size > self._max_pending:
            self.dropped_blocks += 1
            return False
        return True

    def _queue(self, items: list[tuple[str, bytes]], samples: int) -> None:
        self._pending.extend(items)
        self._pending_bytes += sum(len(b) for _, b in items)
        self._pending_samples += samples
        if self._pending_samples >= self._samples_per_flush:
            self._cond.notify()

    def pes(self, first_sample: int, values: np.ndarray) -> None:
        """Record PES (tracks) of samples ``[first_sample, first_sample + len(values))``."""
        data = np.ascontiguousarray(values, dtype="<f4").ravel().tobytes()
        n = len(data) // 4
        index = np.array([first_sample, n], dtype="<i8").tobytes()
        with self._cond:
            if self._fits(len(data) + 16):
                self._queue([("pes.f32", data), ("pes_index.i64", index)], n)

    def injection(self, first_sample: int, channel: Channel | int, values: np.ndarray) -> None:
        """Record injected values of samples ``[first_sample, ...)`` on ``channel``."""
        channel = Channel(channel)
        data = np.ascontiguousarray(values, dtype="<f4").ravel().tobytes()
        n = len(data) // 4
        index = np.array([first_sample, n], dtype="<i8").tobytes()
        with self._cond:
            if not self._fits(len(data) + 16 + 80):
                return
            items = [("injection.f32", data), ("injection_index.i64", index)]
            if channel is not self._channel:
                segment = {"offset": self._injection_count, "first_sample": int(first_sample),
                           "channel": channel.name}
                items.append(("segments.jsonl", (_dumps(segment) + "\n").encode()))
                self._channel = channel
            self._injection_count += n
            self._queue(items, 0)

    def event(self, kind: str, data: dict[str, Any]) -> None:
        """Append ``{"t", "kind", "data"}`` to ``telemetry.jsonl`` (serialised now, written later)."""
        line = (_dumps({"t": time.time(), "kind": kind, "data": data}) + "\n").encode()
        with self._cond:
            if self._fits(len(line)):
                self._queue([("telemetry.jsonl", line)], 0)

    def close(self) -> None:
        """Write what is pending, fsync and close; raises :class:`RecordingError` if writing failed."""
        if self._closed:
            return
        if self.error is None:
            self.event("recorder", {"state": "closed", "dropped_blocks": self.dropped_blocks,
                                    "injection_samples": self._injection_count})
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join()
        for f in self._files.values():
            try:
                os.fsync(f.fileno())
            except OSError as exc:
                self.error = self.error or exc
            f.close()
        self._closed = True
        if self.error is not None:
            raise RecordingError(f"recording into {self.run_dir} failed: {self.error}") from self.error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writer thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._closing and self._pending_samples < self._samples_per_flush:
                    self._cond.wait(self._flush_interval)
                batch, closing = self._pending, self._closing
                self._pending, self._pending_bytes, self._pending_samples = [], 0, 0
            if self.error is None and batch:
                try:
                    self._write(batch)
                except OSError as exc:
                    self.error = exc
                    _log.error("recording into %s stopped: %s", self.run_dir, exc)
            if closing:
                return

    def _write(self, batch: list[tuple[str, bytes]]) -> None:
        chunks: dict[str, list[bytes]] = {name: [] for name in _STREAMS}
        for name, payload in batch:
            chunks[name].append(payload)
        for name in _STREAMS:  # data first, then what refers to it
            if chunks[name]:
                buf = memoryview(b"".join(chunks[name]))
                while buf:
                    buf = buf[self._files[name].write(buf):]


# -- reading ------------------------------------------------------------------------------------
def _read_array(path: Path, dtype: str) -> np.ndarray:
    """A binary stream, without a partial trailing value."""
    if not path.exists():
        return np.zeros(0, dtype=dtype)
    raw = path.read_bytes()
    size = np.dtype(dtype).itemsize
    return np.frombuffer(raw[: len(raw) // size * size], dtype=dtype).copy()


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """JSON lines, without a torn last line (one not ended by a newline)."""
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    return [json.loads(line) for line in lines[:-1] if line]


def _indexed(values: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values covered by whole index rows, and the sample index of each."""
    first, count = index[:, 0], index[:, 1]
    end = np.cumsum(count)
    keep = int(np.searchsorted(end, values.size, side="right"))
    first, count = first[:keep], count[:keep]
    total = int(count.sum())
    offset = np.cumsum(count) - count
    return values[:total], np.repeat(first - offset, count) + np.arange(total)


def load_run(run_dir: str | os.PathLike) -> dict[str, Any]:
    """Read a recorded run (also one cut by a crash).

    Returns
    -------
    dict
        ``meta`` (dict), ``pes`` (float32, tracks) with ``pes_sample`` (int64 sample index),
        ``injection`` with ``injection_sample`` and ``injection_channel`` (int8, :class:`Channel`
        values; -1 where a crash lost the segment line), ``segments`` and ``telemetry`` (lists of
        dicts).
    """
    run = Path(run_dir)
    meta = json.loads((run / "meta.json").read_text())
    if meta.get("schema") != SCHEMA or meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{run}: not a {SCHEMA} v{SCHEMA_VERSION} run "
                         f"(schema={meta.get('schema')!r}, version={meta.get('schema_version')!r})")
    out: dict[str, Any] = {"meta": meta}
    for name in ("pes", "injection"):
        index = _read_array(run / f"{name}_index.i64", "<i8")
        out[name], out[f"{name}_sample"] = _indexed(_read_array(run / f"{name}.f32", "<f4"),
                                                    index[: index.size // 2 * 2].reshape(-1, 2))
    segments = _read_jsonl(run / "segments.jsonl")
    starts = np.array([s["offset"] for s in segments], dtype=np.int64)
    codes = np.array([-1] + [Channel[s["channel"]].value for s in segments], dtype=np.int8)
    out["injection_channel"] = codes[np.searchsorted(starts, np.arange(out["injection"].size), "right")]
    out["segments"] = segments
    out["telemetry"] = _read_jsonl(run / "telemetry.jsonl")
    return out

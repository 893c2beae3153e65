"""Learned state per drive, saved atomically, with one previous generation kept as backup.

Files in the store's directory, per drive key ``K``::

    K.json        current state
    K.json.bak    the previous generation (the ``K.json`` that the last save replaced)
    .K.json.*.tmp a save in progress (left over only by a crash; ignored, removed by the next save)

Each file is one JSON object: ``schema`` ("hil-state"), ``schema_version`` (1), ``drive_key``,
``saved_at`` (ISO 8601 UTC), ``method``, ``drive`` (the DriveInfo fields), ``state`` (what
``Compensator.snapshot`` returned) and ``sha256`` (of the canonical JSON of the other fields:
``sort_keys=True, separators=(",", ":")``).

A save writes a temporary file in the same directory, fsyncs it, moves the current file to the
backup (by a hard link, so the current name never disappears) and ``os.replace``-s the
temporary file onto the current name, then fsyncs the directory: a crash at any point leaves a
complete current file, old or new. A current file that does not parse or fails its checksum is
reported (logged) and the backup is used; it is not rotated into the backup by the next save.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shutil
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hil.core import SCHEMA_VERSION, DriveInfo, ParameterError

SCHEMA = "hil-state"
#: DriveInfo fields that must match for learned state to apply (``version`` is the page layout)
DRIVE_FIELDS = ("preset", "fs_hz", "sectors", "rpm", "track_pitch_m", "pes_lsb_track", "dac_lsb",
                "dac_full_scale", "ref_lsb_track", "ref_full_scale_track")
#: relative tolerance on numeric fields (DRIVE_INFO pages may carry float32)
REL_TOL = 1e-6
_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_log = logging.getLogger(__name__)


class StateError(Exception):
    """Base of the errors of :class:`StateStore`."""


class StateNotFoundError(StateError):
    """No state saved for the drive key."""


class CorruptStateError(StateError):
    """No readable state: the current file (and the backup) do not parse or fail the checksum."""


class DriveMismatchError(StateError):
    """State learned on a drive whose info differs; :attr:`fields` names the differing fields."""

    def __init__(self, path: Path, diffs: list[tuple[str, Any, Any]]):
        self.fields = [f for f, _, _ in diffs]
        text = ", ".join(f"{f}: saved {a!r}, this drive {b!r}" for f, a, b in diffs)
        super().__init__(f"{path} was learned on a different drive ({text}); refusing to load it")


class MethodMismatchError(StateError):
    """State saved by another method than the one asked for."""


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _drive_diffs(saved: dict[str, Any], info: DriveInfo) -> list[tuple[str, Any, Any]]:
    diffs = []
    for name in DRIVE_FIELDS:
        a, b = saved.get(name), getattr(info, name)
        same = (isinstance(a, int | float) and not isinstance(a, bool) and isinstance(b, int | float)
                and math.isclose(a, b, rel_tol=REL_TOL)) or a == b
        if not same:
            diffs.append((name, a, b))
    return diffs


class StateStore:
    """Learned state of compensators, one file per drive key, in ``directory`` (created)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, drive_key: str) -> Path:
        """File of the current state of ``drive_key`` (letters, digits, ``._-``; 1-128 chars)."""
        if not isinstance(drive_key, str) or not _KEY.fullmatch(drive_key):
            raise ParameterError("drive_key", drive_key, "1-128 of [A-Za-z0-9._-], not starting with . - _")
        return self.directory / f"{drive_key}.json"

    def model_path(self, drive_key: str) -> Path:
        """Where the drive's commissioned model is kept (:class:`hil.model.drive_model.DriveModelFile`)."""
        self.path(drive_key)  # validates the key
        return self.directory / f"{drive_key}.model.npz"

    def save(self, drive_key: str, info: DriveInfo, method: str, state: dict[str, Any]) -> Path:
        """Save ``state`` learned by ``method`` on drive ``info``; returns the file written."""
        path = self.path(drive_key)
        body = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "drive_key": drive_key,
                "saved_at": datetime.now(UTC).isoformat(), "method": str(method),
                "drive": info.to_dict(), "state": state}
        try:
            text = json.dumps({**body, "sha256": _digest(body)}, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ParameterError("state", type(state).__name__,
                                 f"JSON lists, numbers, strings without NaN/inf ({exc})") from exc
        for stale in self.directory.glob(f".{drive_key}.json.*.tmp"):
            stale.unlink(missing_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{drive_key}.json.", suffix=".tmp", dir=self.directory)
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            if self._valid(path):
                self._keep_backup(path)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self._fsync_dir()
        return path

    def load(self, drive_key: str, info: DriveInfo, method: str | None = None) -> tuple[str, dict[str, Any]]:
        """``(method, state)`` saved for ``drive_key``; refuses state of another drive or method.

        Raises
        ------
        DriveMismatchError
            The state was learned on a drive whose :data:`DRIVE_FIELDS` differ from ``info``.
        MethodMismatchError
            ``method`` is given and differs from the saved one.
        StateNotFoundError, CorruptStateError
            Nothing saved, or neither the current file nor the backup is readable.
        """
        path = self.path(drive_key)
        problems = []
        for candidate in (path, path.with_name(path.name + ".bak")):
            try:
                doc = self._read(candidate)
            except FileNotFoundError:
                problems.append(f"{candidate}: missing")
                continue
            except CorruptStateError as exc:
                _log.error("%s", exc)
                problems.append(str(exc))
                continue
            if candidate != path:
                _log.warning("using the backup %s (%s)", candidate, problems[0])
            diffs = _drive_diffs(doc["drive"], info)
            if diffs:
                raise DriveMismatchError(candidate, diffs)
            if method is not None and doc["method"] != method:
                raise MethodMismatchError(f"{candidate} holds state of method {doc['method']!r}, "
                                          f"not {method!r}")
            return doc["method"], doc["state"]
        if all(p.endswith(": missing") for p in problems):
            raise StateNotFoundError(f"no state saved for drive {drive_key!r} in {self.directory}")
        raise CorruptStateError("; ".join(problems))

    @staticmethod
    def _read(path: Path) -> dict[str, Any]:
        try:
            doc = json.loads(path.read_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CorruptStateError(f"{path} is corrupt: not JSON ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
            raise CorruptStateError(f"{path} is corrupt: not a {SCHEMA} file")
        if doc.get("schema_version") != SCHEMA_VERSION:
            raise CorruptStateError(f"{path}: schema_version {doc.get('schema_version')!r} is not "
                                    f"{SCHEMA_VERSION}")
        body = {k: v for k, v in doc.items() if k != "sha256"}
        if doc.get("sha256") != _digest(body):
            raise CorruptStateError(f"{path} is corrupt: checksum mismatch")
        missing = {"method", "drive", "state"} - doc.keys()
        if missing:
            raise CorruptStateError(f"{path} is corrupt: missing {sorted(missing)}")
        return doc

    def _valid(self, path: Path) -> bool:
        try:
            self._read(path)
        except (FileNotFoundError, CorruptStateError):
            return False
        return True

    def _keep_backup(self, path: Path) -> None:
        """Make the current file the backup, keeping the current name in place."""
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=self.directory)
        os.close(fd)
        tmp = Path(tmp_name)
        try:
            tmp.unlink()
            try:
                os.link(path, tmp)
            except OSError:  # no hard links on this file system
                shutil.copy2(path, tmp)
            os.replace(tmp, path.with_name(path.name + ".bak"))
        finally:
            tmp.unlink(missing_ok=True)

    def _fsync_dir(self) -> None:
        try:
            fd = os.open(self.directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)


class Autosaver:
    """Writes the latest state handed to it from a background thread: a slow disk (fsync) never
    stalls the loop; a state not yet written when a newer one comes is skipped."""

    def __init__(self, store: StateStore):
        self.store = store
        self.error: str | None = None  # the last failure, for the loop to raise an alarm
        self._pending: tuple | None = None  # (generation, save arguments)
        self._cv = threading.Condition()
        self.writing = threading.Lock()  # held while a state is written (by this thread or a direct save)
        self.generation = self.written = 0  # of the last state handed over / written: an older one is skipped
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="hil-autosave", daemon=True)
        self._thread.start()

    def put(self, *args: Any) -> None:
        with self._cv:
            self.generation += 1
            self._pending = (self.generation, args)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                if self._pending is None:
                    return
                (generation, args), self._pending = self._pending, None
            with self.writing:
                if generation < self.written:
                    continue
                try:
                    self.store.save(*args)
                except (OSError, ParameterError) as exc:
                    self.error = str(exc)
                self.written = generation

    def direct(self) -> None:
        """A newer state is being written directly (hold :attr:`writing`): anything pending is older."""
        with self._cv:
            self.generation += 1
            self._pending, self.written = None, self.generation

    def close(self) -> None:
        """Write what is pending, then stop."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(10.0)

"""The drive model file: what commissioning measured on one drive, versioned, readable with numpy alone.

One ``.npz`` file (``numpy.savez``, no pickles): ``meta`` holds a JSON text (the drive's info,
the version, scalars, the fitted models' summaries), every array is an entry of its own::

    f = np.load("d0.model.npz")
    json.loads(str(f["meta"]))["floor_3sigma_track"], f["rro"], f["r_re"] + 1j * f["r_im"]

Written atomically (a temporary file in the same directory, fsync, rename): a crash leaves the old
file or the new one, never half of one.

The object answers the frequency-response questions the design functions ask of a model:
``sensitivity(f)`` and ``process_sensitivity(f)`` from the fitted paths, and ``plant_response`` /
``controller_response`` derived from them (``G = R/S``, ``C = (1 - S)/R``).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, HilError, ParameterError

from .rational import RationalModel
from .response import FrequencyResponse

#: version of the file layout; a file of another version is refused
MODEL_VERSION = 1
RESPONSES = ("s_measured", "r_measured", "s_grid", "r_grid")
PATHS = ("s_model", "r_model")


class ModelFileError(HilError, ValueError):
    """A model file that cannot be used: missing, corrupt, another version, or another drive's."""


@dataclass(frozen=True)
class PeriodicLine:
    """A non-synchronous line found in the baseline PES."""

    freq_hz: float
    period_samples: float  # fs / freq, not necessarily an integer
    amplitude_track: float  # peak amplitude at the PES
    harmonic_of: int | None = None  # index of the line this one is an integer multiple of


@dataclass(eq=False)
class DriveModelFile:
    """One drive's commissioned model (see the module doc). Arrays in tracks, DAC units, Hz."""

    info: DriveInfo
    rro: np.ndarray  # repeatable PES per sector, the baseline's mean [track]
    baseline_pes_3sigma: float  # [track]
    floor_3sigma: float  # NRRO 3-sigma from the revolution-to-revolution spread [track]
    rro_line_noise: np.ndarray  # standard error of each RRO harmonic's amplitude in the mean [track], k = 1..N/2
    s_measured: FrequencyResponse  # S at the rotation harmonics (REF channel)
    r_measured: FrequencyResponse  # R at the rotation harmonics (DAC channel)
    s_grid: FrequencyResponse | None
    r_grid: FrequencyResponse | None
    s_model: RationalModel
    r_model: RationalModel
    lines: tuple[PeriodicLine, ...] = ()
    commissioning: dict[str, Any] = field(default_factory=dict)  # budget, seconds, worst revolution, ...
    source: str = "commissioning"  # or "truth" (a bench's oracle)
    version: int = MODEL_VERSION

    @property
    def fs_hz(self) -> float:
        return self.info.fs_hz

    # ---- the model's responses ------------------------------------------------------------
    def sensitivity(self, freq_hz: Any) -> np.ndarray:
        """``S(e^jw)`` of the fitted path (REF -> PES is ``-S``)."""
        return self.s_model.response(freq_hz)

    def process_sensitivity(self, freq_hz: Any) -> np.ndarray:
        """``R(e^jw)`` of the fitted path (DAC -> PES is ``-R``)."""
        return self.r_model.response(freq_hz)

    def plant_response(self, freq_hz: Any) -> np.ndarray:
        """``G = R / S``."""
        return self.process_sensitivity(freq_hz) / self.sensitivity(freq_hz)

    def controller_response(self, freq_hz: Any) -> np.ndarray:
        """``C = (1 - S) / R``: the drive's own controller, as the two paths reveal it."""
        return (1 - self.sensitivity(freq_hz)) / self.process_sensitivity(freq_hz)

    def measured(self, channel: Channel) -> FrequencyResponse:
        """The harmonics' measurement of ``channel`` (REF: S, DAC: R)."""
        return self.s_measured if Channel(channel) is Channel.REF else self.r_measured

    def fitted(self, channel: Channel) -> RationalModel:
        """The fitted path of ``channel`` (REF: S, DAC: R)."""
        return self.s_model if Channel(channel) is Channel.REF else self.r_model

    def summary(self) -> dict[str, Any]:
        """Scalars for telemetry and replies (percent of track)."""
        return {"drive": self.info.preset, "source": self.source, "version": self.version,
                "baseline_pes_3sigma_pct": 100 * self.baseline_pes_3sigma, "floor_3sigma_pct": 100 * self.floor_3sigma,
                "rro_3sigma_pct": 300 * float(np.std(self.rro)),
                "s_fit_error": self.s_model.validation_error, "r_fit_error": self.r_model.validation_error,
                "s_order": self.s_model.order, "r_order": self.r_model.order,
                "lines": [{"freq_hz": ln.freq_hz, "period_samples": ln.period_samples,
                           "amplitude_track": ln.amplitude_track} for ln in self.lines],
                **{k: v for k, v in self.commissioning.items() if np.isscalar(v)}}

    def check_drive(self, info: DriveInfo) -> None:
        """Refuse a model of another drive (its DRIVE_INFO differs), naming what differs."""
        mine, theirs = self.info.to_dict(), info.to_dict()

        def same(a: Any, b: Any) -> bool:  # DRIVE_INFO carries its numbers as float32: equal at that resolution
            if isinstance(a, float) or isinstance(b, float):
                return isinstance(b, (int, float)) and np.float32(a) == np.float32(b)
            return a == b

        diff = {k: (mine[k], theirs.get(k)) for k in mine if not same(mine[k], theirs.get(k))}
        if diff:
            what = ", ".join(f"{k} {a!r} (model) != {b!r} (drive)" for k, (a, b) in diff.items())
            raise ModelFileError(f"model of another drive: {what}")

    # ---- the file ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically to ``path``; returns it."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"rro": np.asarray(self.rro, float),
                                         "rro_line_noise": np.asarray(self.rro_line_noise, float)}
        for name in RESPONSES:
            resp = getattr(self, name)
            if resp is None:
                continue
            prefix = name.replace("_measured", "")
            arrays |= {f"{prefix}_harmonics": resp.harmonics, f"{prefix}_re": resp.values.real,
                       f"{prefix}_im": resp.values.imag, f"{prefix}_beta_lo": resp.beta_lo,
                       f"{prefix}_beta_hi": resp.beta_hi, f"{prefix}_phi": resp.phi}
        meta = {"version": self.version, "source": self.source, "info": self.info.to_dict(),
                "baseline_pes_3sigma_track": self.baseline_pes_3sigma, "floor_3sigma_track": self.floor_3sigma,
                "responses": {name: _response_meta(getattr(self, name)) for name in RESPONSES},
                "paths": {name: getattr(self, name).to_dict() for name in PATHS},
                "lines": [vars(ln) for ln in self.lines], "commissioning": self.commissioning}
        arrays["meta"] = np.array(json.dumps(meta, default=float))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, info: DriveInfo | None = None) -> DriveModelFile:
        """Read ``path``; with ``info``, refuse a model of another drive. Raises :class:`ModelFileError`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
            meta = json.loads(str(arrays.pop("meta")))
        except FileNotFoundError:
            raise ModelFileError(f"{path}: no such model file") from None
        except Exception as exc:  # noqa: BLE001 - zipfile.BadZipFile, a truncated entry, bad JSON: a corrupt file
            raise ModelFileError(f"{path}: corrupt model file ({type(exc).__name__}: {exc})") from None
        if not isinstance(meta, dict) or meta.get("version") != MODEL_VERSION:
            got = meta.get("version") if isinstance(meta, dict) else type(meta).__name__
            raise ModelFileError(f"{path}: model file version {got!r}, this software reads {MODEL_VERSION}")
        try:
            model = cls(
                info=DriveInfo(**meta["info"]), rro=arrays["rro"],
                baseline_pes_3sigma=float(meta["baseline_pes_3sigma_track"]),
                floor_3sigma=float(meta["floor_3sigma_track"]), rro_line_noise=arrays["rro_line_noise"],
                **{name: _response(arrays, name, meta["responses"][name]) for name in RESPONSES},
                **{name: RationalModel.from_dict(meta["paths"][name]) for name in PATHS},
                lines=tuple(PeriodicLine(**ln) for ln in meta["lines"]), commissioning=dict(meta["commissioning"]),
                source=str(meta.get("source", "commissioning")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{path}: incomplete or invalid model file ({type(exc).__name__}: {exc})") from None
        if model.rro.shape != (model.info.sectors,):
            raise ModelFileError(f"{path}: rro has {model.rro.size} sectors, the drive states {model.info.sectors}")
        if info is not None:
            try:
                model.check_drive(info)
            except ModelFileError as exc:
                raise ModelFileError(f"{path}: {exc}") from None
        return model


def _response_meta(resp: FrequencyResponse | None) -> dict[str, Any] | None:
    if resp is None:
        return None
    return {"sectors": resp.sectors, "fs_hz": resp.fs_hz, "channel": resp.channel.name, "revolutions": resp.revolutions}


def _response(arrays: dict[str, np.ndarray], name: str, meta: dict[str, Any] | None) -> FrequencyResponse | None:
    if meta is None:
        return None
    p = name.replace("_measured", "")
    try:
        return FrequencyResponse(arrays[f"{p}_harmonics"].astype(int), arrays[f"{p}_re"] + 1j * arrays[f"{p}_im"],
                                 meta["sectors"], meta["fs_hz"], Channel[meta["channel"]], arrays[f"{p}_beta_lo"],
                                 arrays[f"{p}_beta_hi"], arrays[f"{p}_phi"], int(meta["revolutions"]))
    except ParameterError as exc:
        raise ValueError(f"{name}: {exc}") from None

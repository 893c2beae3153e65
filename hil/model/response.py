"""A measured (or modelled) frequency response at harmonics of a period, with its uncertainty set."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.core import Channel, ParameterError


def all_harmonics(sectors: int) -> np.ndarray:
    """The rotation harmonics ``k = 1 .. floor(N/2)`` of eq. (10)."""
    return np.arange(1, sectors // 2 + 1)


def check_harmonics(harmonics: Any, sectors: int, field_name: str = "harmonics") -> np.ndarray:
    """Validate a set of harmonics: distinct integers in ``1 .. floor(N/2)``, returned sorted."""
    h = np.atleast_1d(np.asarray(harmonics))
    allowed = f"distinct integers in 1..{sectors // 2} (floor(sectors/2), sectors={sectors})"
    if h.size == 0 or h.ndim != 1 or not np.issubdtype(h.dtype, np.integer):
        raise ParameterError(field_name, harmonics, allowed)
    if h.min() < 1 or h.max() > sectors // 2 or np.unique(h).size != h.size:
        raise ParameterError(field_name, harmonics, allowed)
    return np.sort(h).astype(int)


@dataclass(eq=False)
class FrequencyResponse:
    """Measured response ``H(e^{j w_k})`` at the harmonics ``w_k = 2 pi k / N fs``, with bounds.

    The uncertainty set is that of eq. (21), with magnitude bounds relative
    to the estimate: ``(1 - beta_lo) |H| <= |H_true| <= (1 + beta_hi) |H|`` and
    ``|angle(H_true) - angle(H)| <= phi`` [rad].

    Parameters
    ----------
    harmonics : int array, distinct, in ``1 .. floor(sectors/2)``
    values : complex array, ``H`` at ``harmonics``
    sectors : samples per revolution ``N``
    fs_hz : sample rate
    channel : ``Channel.REF`` (the sensitivity S) or ``Channel.DAC`` (the process sensitivity R)
    beta_lo, beta_hi, phi : arrays (default zero: an exact response)
    revolutions : number of per-revolution estimates behind the bounds (0 for a model)
    """

    harmonics: np.ndarray
    values: np.ndarray
    sectors: int
    fs_hz: float
    channel: Channel = Channel.REF
    beta_lo: np.ndarray = field(default=None)  # type: ignore[assignment]
    beta_hi: np.ndarray = field(default=None)  # type: ignore[assignment]
    phi: np.ndarray = field(default=None)  # type: ignore[assignment]
    revolutions: int = 0

    def __post_init__(self) -> None:
        if int(self.sectors) < 2:
            raise ParameterError("sectors", self.sectors, ">= 2")
        self.sectors = int(self.sectors)
        if not self.fs_hz > 0:
            raise ParameterError("fs_hz", self.fs_hz, "> 0")
        self.harmonics = np.asarray(self.harmonics)
        if not np.array_equal(check_harmonics(self.harmonics, self.sectors), self.harmonics):
            raise ParameterError("harmonics", self.harmonics, "sorted ascending")
        self.values = np.asarray(self.values, dtype=complex)
        n = self.harmonics.size
        if self.values.shape != (n,) or not np.all(np.isfinite(self.values)):
            raise ParameterError("values", self.values, f"{n} finite complex numbers (one per harmonic)")
        for name in ("beta_lo", "beta_hi", "phi"):
            v = getattr(self, name)
            v = np.zeros(n) if v is None else np.asarray(v, dtype=float)
            if v.shape != (n,) or not np.all(v >= 0):
                raise ParameterError(name, v, f"{n} numbers >= 0 (one per harmonic)")
            setattr(self, name, v)
        self.channel = Channel(self.channel)

    @property
    def freq_hz(self) -> np.ndarray:
        """Frequencies of the harmonics, ``k fs / N``."""
        return self.harmonics * self.fs_hz / self.sectors

    @property
    def relative_uncertainty(self) -> np.ndarray:
        """Radius of the set (21) relative to ``|H|``: ``max(beta_lo, beta_hi, |1 - e^{j phi}|)``."""
        return np.maximum(np.maximum(self.beta_lo, self.beta_hi), 2 * np.sin(np.minimum(self.phi, np.pi) / 2))

    @property
    def estimated(self) -> np.ndarray:
        """The lines with an estimate (a measurement leaves a line it could not excite at zero)."""
        return self.values != 0

    def positions(self, harmonics: np.ndarray) -> np.ndarray | None:
        """Where each of ``harmonics`` sits in :attr:`harmonics`; ``None`` unless all of them are there."""
        at = np.searchsorted(self.harmonics, harmonics)
        inside = at < self.harmonics.size
        if not (inside.all() and np.array_equal(self.harmonics[at], harmonics)):
            return None
        return at

    def lines(self, keep: np.ndarray) -> FrequencyResponse:
        """The same response at the lines ``keep`` (a boolean mask) only."""
        return FrequencyResponse(self.harmonics[keep], self.values[keep], self.sectors, self.fs_hz, self.channel,
                                 self.beta_lo[keep], self.beta_hi[keep], self.phi[keep], self.revolutions)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (lists and numbers)."""
        return {"harmonics": self.harmonics.tolist(), "re": self.values.real.tolist(),
                "im": self.values.imag.tolist(), "sectors": self.sectors, "fs_hz": float(self.fs_hz),
                "channel": self.channel.name, "beta_lo": self.beta_lo.tolist(),
                "beta_hi": self.beta_hi.tolist(), "phi": self.phi.tolist(),
                "revolutions": int(self.revolutions)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrequencyResponse:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(np.asarray(d["harmonics"], dtype=int),
                       np.asarray(d["re"], dtype=float) + 1j * np.asarray(d["im"], dtype=float),
                       d["sectors"], d["fs_hz"], Channel[d["channel"]], d["beta_lo"], d["beta_hi"],
                       d["phi"], int(d.get("revolutions", 0)))
        except (KeyError, TypeError) as exc:
            raise ParameterError("response", d, f"a FrequencyResponse.to_dict() mapping ({exc})") from exc

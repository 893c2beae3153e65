"""The compensator interface shared by every method.

A compensator is a pure object: no sockets, no clocks, no threads. The runtime
feeds it blocks of PES (in tracks) as they arrive and sends what it returns to
the drive. The contract is a fixed look-ahead ``L``: consuming the PES of
samples ``[k, k + n)`` yields the injection for samples ``[k + L, k + L + n)``,
so a feedback method sees PES up to ``j - L`` when it computes sample ``j``,
and a feedforward method (ILC table, MFX-LMS regressor) is simply evaluated
``L`` samples ahead.

Sign convention of the drive (``docs/conventions.md``)::

    pes = S (rro + nrro - ref_offset) - R (dac_offset + force)

with ``S = 1/(1 + G C)`` and ``R = G/(1 + G C)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core import Channel, DriveInfo, ParameterError


@dataclass(frozen=True)
class Injection:
    """Injection values for consecutive samples starting at ``first_sample``."""

    channel: Channel
    first_sample: int
    values: np.ndarray


class Compensator(ABC):
    """Base of every method: PES blocks in, injections ``lookahead`` samples ahead out."""

    #: injection channel the method drives
    channel: Channel = Channel.DAC
    #: method name used in commands and telemetry
    name: str = ""
    #: its injection answers the PES it is given (a feedback loop around the drive's, designed with the
    #: look-ahead in its plant): late injections then cost it phase, and the runtime ramps it out
    feedback: bool = False

    def __init__(self, info: DriveInfo, lookahead: int):
        if lookahead < 0:
            raise ParameterError("lookahead", lookahead, ">= 0 samples")
        self.info = info
        self.lookahead = int(lookahead)
        self.frozen = False

    @abstractmethod
    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        """Consume PES of samples ``[first_sample, first_sample + len(pes))``.

        Returns the injection for ``[first_sample + L, first_sample + L + len(pes))``.
        """

    def prime(self, first_sample: int) -> Injection:
        """Injection for the first ``L`` samples after engaging at ``first_sample``."""
        return Injection(self.channel, first_sample, np.zeros(self.lookahead))

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or restart) adaptation; injection keeps being produced."""
        self.frozen = frozen

    @abstractmethod
    def snapshot(self) -> dict[str, Any]:
        """JSON-serialisable learned state (lists, numbers, strings only)."""

    @abstractmethod
    def restore(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`snapshot` returned."""

    def internals(self) -> dict[str, Any]:
        """Small dict of method internals for telemetry (numbers only)."""
        return {}

    def report_saturation(self, events: int) -> None:
        """The drive saw its DAC saturate in ``events`` revolutions (DRIVE_STATUS flag); default: nothing.

        A feedback method whose injection feeds its own estimator (ARC) must back off.
        """
        return None

    def table_since(self, sample: int) -> int | None:
        """First sample of the fixed injection table in effect at ``sample``, or ``None`` where the
        injection is not one table held (it adapts every sample, or excites): the service's RRO/NRRO
        split is then over a sliding window, else over the table's revolutions only."""
        return None


class ZeroInjection(Compensator):
    """Engaged but injecting nothing: the baseline run and the link benchmark."""

    name = "zero"

    def __init__(self, info: DriveInfo, lookahead: int, channel: Channel = Channel.DAC):
        super().__init__(info, lookahead)
        self.channel = channel

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        return Injection(self.channel, first_sample + self.lookahead, np.zeros(len(pes)))

    def snapshot(self) -> dict[str, Any]:
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        pass


class Replay(Compensator):
    """The last revolution of injection a failed method asked for, repeated while the service ramps it out:
    no step on the drive when a method raises. Holds no learned state (nothing of it is saved)."""

    name = "replay"

    def __init__(self, info: DriveInfo, lookahead: int, channel: Channel, table: np.ndarray):
        super().__init__(info, lookahead)
        self.channel = channel
        self.table = np.array(table, dtype=float)
        if self.table.shape != (info.sectors,):
            raise ParameterError("table", self.table.shape, f"({info.sectors},): one value per sector")

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        j = first_sample + self.lookahead + np.arange(len(pes))
        return Injection(self.channel, first_sample + self.lookahead, self.table[j % self.info.sectors])

    def snapshot(self) -> dict[str, Any]:
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        pass

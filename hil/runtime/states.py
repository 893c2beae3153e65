"""The service's state machine, as data: its states, a pending transition, the divergence guard, the fault policy."""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.algorithms.base import Compensator
from hil.core import ParameterError

#: the states in which a method runs
RUNNING = ("identifying", "learning", "adapting")


@dataclass
class Transition:
    """What to do once the ramp-out has reached zero."""

    compensator: Compensator | None  # None: stay at zero (stopped / fault)
    state: str
    method: str | None


@dataclass
class Guard:
    """Divergence guard: a revolution's PES level, ``3 RMS``, above ``factor`` x the baseline's.

    ``3 RMS`` and not ``3 std``: a loop driven unstable rails the PES at the drive's ADC full scale, a
    constant with no spread. Parameters are "good" while the level is at most the baseline and within
    ``margin`` of the best revolution since the method started (a slow divergence is not yet above it).
    """

    factor: float = 2.5
    margin: float = 1.25
    baseline: float | None = None  # PES 3 RMS [track] before the method started
    best: float | None = None  # lowest PES 3 RMS of a revolution since the method started
    good: dict | None = None  # last parameters taken while the PES was good


@dataclass(frozen=True)
class FaultPolicy:
    """Detection of link faults and recovery (see the module doc).

    Parameters
    ----------
    timeout_s : no PES for this long is a lost link, ``> 0``
    status_revolutions : no DRIVE_STATUS for this many revolutions of PES is a lost heartbeat, ``>= 2``
    retry_s : wait before each reconnection attempt, ``>= 0``; the default outlasts the drive's own
        watchdog (1 s, then a one-revolution ramp), so the drive is at zero before it is engaged again
    autosave_revolutions : while a method runs, save its learned state when it changed, at most once
        every this many revolutions, ``>= 0`` (0: only on stop, hold and close)
    late_fraction : a feedback method (``Compensator.feedback``) whose injections the drive reports late
        on more than this fraction of a revolution's samples is ramped out (its design assumed they arrive
        within the look-ahead; late, the loop loses phase), and back in after ``status_revolutions``
        revolutions without a late sample; ``[0, 1]``
    """

    timeout_s: float = 1.0
    status_revolutions: int = 8
    retry_s: float = 1.5
    autosave_revolutions: int = 8
    late_fraction: float = 0.01

    def __post_init__(self):
        for name, ok, allowed in (("timeout_s", self.timeout_s > 0, "> 0 s"),
                                  ("status_revolutions", self.status_revolutions >= 2, ">= 2 revolutions"),
                                  ("retry_s", self.retry_s >= 0, ">= 0 s"),
                                  ("autosave_revolutions", self.autosave_revolutions >= 0, ">= 0 revolutions"),
                                  ("late_fraction", 0 <= self.late_fraction <= 1, "[0, 1] of a revolution")):
            if not ok:
                raise ParameterError(name, getattr(self, name), allowed)


@dataclass
class ServiceStatus:
    state: str = "idle"
    method: str | None = None
    params: dict = field(default_factory=dict)
    revolution: int = 0
    alarm: str | None = None

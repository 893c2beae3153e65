"""Pieces of the fault bench: its drive settings, the wire check, the reference run, small helpers."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any
from urllib.parse import urlparse

import numpy as np

from firmware_sim.drive import EmulatedDrive
from firmware_sim.fault_proxy import UP
from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.algorithms.ilc import IlcCompensator
from hil.core import Channel
from hil.model.response import FrequencyResponse, all_harmonics
from hil.protocol import codec
from hil.runtime import service
from hil.runtime.safety import SafetyLimits
from hil.runtime.service import Service
from hil.runtime.states import FaultPolicy

from .. import progress

PRESET = "graham2006"
SEED = 3
WATCHDOG_S = 0.5  #: the drives' watchdog in these runs (firmware-sim --watchdog)
DRIVE_EXTRA = ("--watchdog", str(WATCHDOG_S))
#: the compensator's policy in these runs: the retry outlasts the drive's watchdog and its ramp
POLICY = FaultPolicy(timeout_s=0.5, status_revolutions=8, retry_s=WATCHDOG_S + 0.3, autosave_revolutions=8)
PES_ID, INJ_IDS = codec.layout(False)[1], frozenset(codec.layout(False)[2].values())
STATUS_ID = codec.database().get_message_by_name("DRIVE_STATUS").frame_id
HEARTBEAT_ID = codec.database().get_message_by_name("COMP_HEARTBEAT").frame_id
LINK_KINDS = ("loss", "duplicate", "reorder", "corrupt_seq", "corrupt_length", "corrupt_id", "stall")


_progress = progress("faults")


# ---- pieces -------------------------------------------------------------------------------------------
def model_response(preset: str = PRESET) -> FrequencyResponse:
    """The drive model's exact sensitivity S at every rotation harmonic (REF channel)."""
    p = load_preset(preset)
    h = all_harmonics(p.sectors)
    return FrequencyResponse(h, DriveModel.from_preset(p).sensitivity(h * p.spin_hz), p.sectors, p.fs_hz,
                             Channel.REF)


def learning_ilc(svc: Service, **params: Any) -> IlcCompensator:
    """An ILC that learns from its first window: designed on :func:`model_response`."""
    return IlcCompensator(svc.info, svc.loop.lookahead, response=model_response(svc.info.preset), **params)


#: :func:`hil.runtime.service.running_service` with the bench's fault policy
running_service = functools.partial(service.running_service, policy=POLICY)


def _address(url: str) -> tuple[str, int]:
    u = urlparse(url)
    return u.hostname or "127.0.0.1", int(u.port)


class WireCheck:
    """Checks every injection frame the proxy forwards to the drive (``FaultProxy.on_frame``).

    ``unsafe`` counts samples above ``amplitude`` and steps above ``slew`` between batches of
    consecutive sequence numbers (one LSB of rounding allowed); the wire carries integers, so
    nothing non-finite can pass.
    """

    def __init__(self, lsb: dict[Channel, float], limits: dict[Channel, SafetyLimits]):
        self.lsb, self.limits = lsb, limits
        self.frames = self.unsafe = 0
        self._last: dict[Channel, tuple[int, float]] = {}

    @classmethod
    def for_service(cls, svc: Service) -> WireCheck:
        info = svc.info
        return cls({Channel.DAC: info.dac_lsb, Channel.REF: info.ref_lsb_track},
                   {ch: svc.loop.limits_for(ch) for ch in Channel})

    def __call__(self, direction: str, arb: int, data: bytes) -> None:
        if direction != UP or arb not in INJ_IDS:
            return
        try:
            f = codec.decode(arb, data)
        except codec.FrameError:
            return  # the drive rejects it too
        self.frames += 1
        lsb, lim = self.lsb[f.channel], self.limits[f.channel]
        v = f.counts * lsb
        self.unsafe += int(np.count_nonzero(np.abs(v) > lim.amplitude + lsb))
        last = self._last.get(f.channel)
        prev = last[1] if last is not None and (last[0] + 1) % codec.SEQ_MODULO == f.seq else v[0]
        self.unsafe += int(np.count_nonzero(np.abs(np.diff(v, prepend=prev)) > lim.slew + lsb))
        self._last[f.channel] = (f.seq, float(v[-1]))


class Reference:
    """PES of the same drive run in this process with zero injection, by sample index."""

    def __init__(self, preset: str = PRESET, seed: int = SEED):
        self.drive = EmulatedDrive(load_preset(preset), seed=seed)
        self.pes = np.zeros(0)

    def __call__(self, k: int, n: int) -> np.ndarray:
        if k + n > self.pes.size:
            self.pes = np.concatenate([self.pes, self.drive.run(max(k + n - self.pes.size, 100000))])
        return self.pes[k:k + n]


def _row(fault: str, **kw: Any) -> dict:
    row = {"fault": fault, "injected": 0, "detected": 0, "detection_s": None, "recovered": False, "data_lost": 0,
           "unsafe": 0}
    row.update(kw)
    return row


def _drive_counters(svc_or_loop) -> dict:
    loop = svc_or_loop.loop if isinstance(svc_or_loop, Service) else svc_or_loop
    return dict(loop.counters.drive_status)


def _run_until(svc: Service, predicate: Callable[[Service], bool], seconds: float) -> bool:
    svc.run(seconds=seconds, until=predicate)
    return predicate(svc)


def _run_revs(svc: Service, revs: int, seconds: float = 30.0) -> None:
    """Serve ``revs`` more whole revolutions (counted in the service's history)."""
    n0 = len(svc.history)
    svc.run(seconds=seconds, until=lambda s: len(s.history) >= n0 + revs)


def _learn(svc: Service, iterations: int, seconds: float = 20.0, **params: Any) -> IlcCompensator:
    """Baseline revolutions, then the model ILC until it has made ``iterations`` updates."""
    _run_revs(svc, 12, seconds)
    comp = learning_ilc(svc, **params)
    svc.start(comp, "ilc")
    _run_until(svc, lambda s: comp.iteration >= iterations and s.state == "learning", seconds)
    return comp


def _resumed(comp: IlcCompensator) -> Callable[[Service], bool]:
    return lambda s: (s.link_state == "up" and s.state == "learning" and bool(s.faults)
                      and s.faults[-1]["recovered"] is not None and s.loop.compensator is comp)


def _fault_times(svc: Service, t_fault: float) -> tuple[float | None, float | None]:
    if not svc.faults:
        return None, None
    f = svc.faults[-1]
    return f["detected"] - t_fault, None if f["recovered"] is None else f["recovered"] - t_fault

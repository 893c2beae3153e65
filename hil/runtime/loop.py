"""The compensator's side of one drive: info, engage with look-ahead L, PES in, injections out.

Event-driven by PES batches: the batch of samples ``[k, k+B)`` is handed to
the compensator, whose answer for ``[k+L, k+L+B)`` passes the ramp and the
safety limits, is quantised and sent. The drive must have it before its clock
reaches ``k+L``: the slack is ``L/fs`` minus the batch time. A heartbeat goes
out once per revolution of drive time. Late/lost accounting comes from both
sides (DRIVE_STATUS and our own sequence tracking).

PES batches are placed by their sequence counter, anchored at every DRIVE_SYNC
(the sample index of the batch that follows it): lost batches are counted and
skipped, duplicates and stale batches dropped and counted. A batch after a gap
waits for the ones that follow it, which tell a real gap from a corrupted counter
(:mod:`hil.protocol.reassembly`); a stream misplaced all the same is put right by
the next DRIVE_SYNC.
:class:`LinkFault` is raised for no PES for ``timeout_s``, a DRIVE_STATUS saying
the drive is no longer engaged (its watchdog tripped, or it restarted), and any
error of the bus (python-can ``CanError``, ``OSError``: a closed connection).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can
import numpy as np

from hil.algorithms.base import Compensator, Replay
from hil.core import Channel, DriveInfo
from hil.protocol import codec
from hil.protocol.busload import choose_layout
from hil.protocol.link import Link
from hil.protocol.reassembly import REORDER_DEPTH, Reassembler

from .counters import LoopCounters
from .priority import tune_interpreter
from .safety import OutputStage, Ramp, SafetyLimits, injection_counts

INFO_RETRY_S = 0.5  #: INFO_REQUEST is repeated this often while DRIVE_INFO pages are missing
TAIL_REVOLUTIONS = 3  #: revolutions :meth:`CompensatorLoop.run_engaged` serves after its run


class LinkFault(RuntimeError):
    """The drive stopped answering, refused to engage, disengaged, or the link failed."""


@contextmanager
def _link_errors() -> Iterator[None]:
    """Errors of the bus (a closed or broken connection) as :class:`LinkFault`."""
    try:
        yield
    except (can.CanError, OSError) as exc:
        text = str(exc).split("Traceback")[0].strip() or type(exc).__name__  # python-can appends a traceback
        raise LinkFault(f"bus error: {text.splitlines()[0]}") from exc


def request_info(link: Link, timeout: float = 3.0) -> tuple[DriveInfo, int]:
    """Ask the drive for DRIVE_INFO (again every ``INFO_RETRY_S`` while pages are missing); (info, batch size)."""
    asm = codec.InfoAssembler()
    t_end = time.perf_counter() + timeout
    asked = -INFO_RETRY_S
    with _link_errors():
        while not asm.complete:
            now = time.perf_counter()
            if now > t_end:
                raise LinkFault(f"no DRIVE_INFO from the drive within {timeout} s")
            if now - asked >= INFO_RETRY_S:
                link.send(codec.InfoRequest())
                asked = now
            for f in link.poll(0.05):
                if isinstance(f, codec.DriveInfoPage):
                    asm.feed(f)
    try:
        return asm.info(), asm.batch
    except ValueError as exc:  # pages that do not describe a drive (ParameterError)
        raise LinkFault(f"invalid DRIVE_INFO: {exc}") from exc


class CompensatorLoop:
    """Runs one compensator against one drive over a :class:`Link`."""

    def __init__(self, link: Link, lookahead: int | None = None, limits: SafetyLimits | None = None,
                 timeout_s: float = 2.0, info_timeout: float = 3.0, busy_poll: bool = False):
        tune_interpreter()
        #: how long a read of the bus waits for a frame: 0 with ``busy_poll`` (this thread spins on a core,
        #: for real time at a small look-ahead: no wake-up per frame)
        self.poll_s = 0.0 if busy_poll else 0.02
        self.link = link
        self.info, self.batch = request_info(link, info_timeout)
        self.fd = choose_layout(self.info.fs_hz, self.info.sectors)
        b, n = self.batch, self.info.sectors
        la = n if lookahead is None else int(lookahead)
        self.lookahead = max(b, -(-la // b) * b)  # a whole number of batches, at least one
        self.limits = limits
        self.timeout_s = timeout_s
        #: a PES arrival gap longer than this is a stall: four batch periods, at least 2 ms (the p99
        #: scheduling jitter of these hosts is ~1 ms)
        self.stall_s = max(0.002, 4 * b / self.info.fs_hz)
        self.counters = LoopCounters()
        self._status_raw: dict[str, int] | None = None  # the last DRIVE_STATUS counters on this link
        self.compensator: Compensator | None = None
        self.channel: Channel | None = None
        self.ramp = Ramp(n)
        self.start = 0
        #: the current compensator's injection goes out whole (its ramp at 1) over samples
        #: ``[in_effect_from, in_effect_until)`` (``until`` None: on from there; see :meth:`_mark_whole`)
        self.in_effect_from = 0
        self.in_effect_until: int | None = None
        self.pes_order: Reassembler[codec.PesBatch] = Reassembler()
        self._passed = 0  # batches placed again at samples already handed on (dropped)
        self.pes_next: int | None = None  # sample index of the next PES batch
        self.pes_received = 0  # end of the furthest PES batch placed
        self.status_sample = 0  # pes_next when the last DRIVE_STATUS arrived (the drive's heartbeat)
        self.output: OutputStage | None = None  # the engaged channel's ramp, limits and rounding
        #: why the compensator raised (it was replaced by a :class:`Replay`), for the service to act on
        self.method_error: str | None = None
        self.heartbeat_counter = 0
        self.next_heartbeat = 0
        self.state_code = 0
        #: called with (first_sample, channel, values) for every injection block sent (recording)
        self.on_injection: Callable[[int, Channel, np.ndarray], None] | None = None

    def limits_for(self, channel: Channel) -> SafetyLimits:
        full = self.info.full_scale(channel)
        lim = self.limits or SafetyLimits(full, 2 * full)  # default: the amplitude limit only
        return SafetyLimits(min(lim.amplitude, full), lim.slew)

    # ---- engage ------------------------------------------------------------------------------
    def engage(self, compensator: Compensator, ramp_in: bool = True, timeout: float = 3.0) -> int:
        """Engage on the compensator's channel; returns the first injected sample."""
        if compensator.lookahead != self.lookahead:
            raise ValueError(f"compensator lookahead {compensator.lookahead} != link lookahead {self.lookahead}")
        t_end = time.perf_counter() + timeout
        with _link_errors():
            self.link.send(codec.Engage(command=codec.Command.ENGAGE, channel=compensator.channel,
                                        lookahead=self.lookahead, start_sample=0))
            while True:
                if time.perf_counter() > t_end:
                    raise LinkFault(f"no ENGAGE_ACK within {timeout} s")
                for f in self.link.poll(0.05):
                    if isinstance(f, codec.EngageAck) and f.result != codec.EngageResult.DISENGAGED:
                        if f.result != codec.EngageResult.OK:
                            raise LinkFault(f"drive refused to engage: {codec.EngageResult(f.result).name}")
                        self._engaged(compensator, int(f.start_sample), ramp_in)
                        return self.start
                    self._frame(f)

    def _engaged(self, compensator: Compensator, start: int, ramp_in: bool) -> None:
        self.compensator, self.channel, self.start = compensator, compensator.channel, start
        self.ramp = Ramp(self.info.sectors, 0.0 if ramp_in else 1.0)
        lsb = self.info.dac_lsb if self.channel is Channel.DAC else self.info.ref_lsb_track
        self.output = OutputStage(self.limits_for(self.channel), lsb, self.ramp)
        self.sent = 0
        self.in_effect_from, self.in_effect_until = start, None
        self._asked = np.zeros(self.info.sectors)  # the last revolution of injection asked for, by sector
        self._send(compensator.prime(start).values)  # at gain 0 when ramping in: the ramp starts after
        self.ramp.target = 1.0
        self.next_heartbeat = start
        self._heartbeat()

    def switch(self, compensator: Compensator) -> None:
        """Replace the compensator in flight (same channel and look-ahead); the caller ramps."""
        if compensator.channel != self.channel or compensator.lookahead != self.lookahead:
            raise ValueError("switch: same channel and look-ahead required (disengage to change channel)")
        self.compensator = compensator
        self.in_effect_from, self.in_effect_until = self.start + self.sent, None

    def _mark_whole(self, whole: bool, first: int, end: int, ramp: Ramp) -> None:
        """After sending ``[first, end)``: a block begun with the ramp off 1 is not whole; it ends the whole
        stretch (``in_effect_until``), and if the ramp reached 1 in it a new stretch begins at ``end``."""
        if whole:
            return
        if self.in_effect_until is None:
            self.in_effect_until = first
        if ramp.settled and ramp.gain == 1.0:
            self.in_effect_from, self.in_effect_until = end, None

    def disengage(self) -> None:
        self.compensator = None
        with _link_errors():
            self.link.send(codec.Engage(command=codec.Command.DISENGAGE, channel=self.channel or 0, lookahead=0))

    # ---- data path ---------------------------------------------------------------------------
    def _send(self, values: np.ndarray) -> None:
        """Ramp, limit, quantise and send injection values for the next samples in order."""
        n, first = self.info.sectors, self.start + self.sent
        if values.size >= n:  # a revolution or more (a long prime): its last revolution, placed by sector
            self._asked = np.roll(values[-n:], (first + values.size - n) % n)
        else:
            p = first % n
            head = min(values.size, n - p)
            self._asked[p:p + head] = values[:head]
            self._asked[:values.size - head] = values[head:]
        t0 = time.perf_counter()
        ramp = self.output.ramp
        whole = ramp.settled and ramp.gain == 1.0
        counts, clamped = injection_counts(values, self.output)
        self.counters.clamped += clamped
        if self.on_injection is not None:
            self.on_injection(first, self.channel, counts * self.output.lsb)
        frames = codec.injection_frames(self.channel, (self.sent // self.batch) % codec.SEQ_MODULO, counts, self.fd)
        self.sent += counts.size
        self._mark_whole(whole, first, first + counts.size, ramp)
        t1 = time.perf_counter()
        self.link.send_raw(frames)
        self.counters.sent_batches += len(frames)
        self.counters.output_s += t1 - t0
        self.counters.send_s += time.perf_counter() - t1

    def _heartbeat(self) -> None:
        self.heartbeat_counter = (self.heartbeat_counter + 1) % 256
        c = self.counters
        self.link.send(codec.Heartbeat(state=self.state_code, counter=self.heartbeat_counter,
                                       late=min(c.late, 0xFFFF), lost=min(c.pes_lost, 0xFFFF),
                                       errors=min(sum(self.link.counters.rejected.values()), 0xFFFF)))

    def _frame(self, f) -> list[tuple[int, np.ndarray]]:
        """Account for one received frame; the PES batches it places, as ``(first_sample, counts)``."""
        if isinstance(f, codec.DriveSync):
            return self._sync(int(f.sample_index))
        if isinstance(f, codec.DriveStatus):
            # late/lost/clamped count since the drive started, modulo 2^16: the totals grow by the differences
            # from this link's previous DRIVE_STATUS (a saturating counter told nothing after 65535 late
            # samples); the first one on a fresh link gives the drive's count, one after a reconnection none
            raw = {"drive_late": int(f.late), "drive_lost": int(f.lost), "drive_clamped": int(f.clamped)}
            old, base = self.counters.drive_status, self._status_raw or raw
            totals = {k: old.get(k, 0 if old else v) + ((v - base[k]) & 0xFFFF) for k, v in raw.items()}
            self._status_raw = raw
            self.counters.drive_status = {"drive_state": int(f.state), "drive_flags": int(f.flags), **totals}
            self.counters.drive_rejected_revolutions += codec.StatusFlags.REJECTED in f.flags
            if codec.StatusFlags.DAC_SATURATED in f.flags:
                self.counters.drive_saturated_revolutions += 1
                if self.compensator is not None and self.compensator.channel is Channel.DAC:
                    self.compensator.report_saturation(1)
            self.status_sample = self.pes_next or 0
            if self.compensator is not None and f.state != codec.DriveState.ENGAGED:
                raise LinkFault(f"the drive is no longer engaged ({codec.DriveState(f.state).name}): "
                                "its watchdog tripped or it restarted")
        elif isinstance(f, codec.BatchRun) and f.stream == "PES" and self.pes_next is not None:
            return self._place_run(f)
        elif isinstance(f, codec.PesBatch) and self.pes_next is not None:
            return self._place(f)
        return []

    def _place_run(self, run: codec.BatchRun) -> list[tuple[int, np.ndarray]]:
        """A run of PES batches: at once where each follows the one before it in order (what placing them one
        by one gives then), else one by one."""
        n = run.seqs.size
        if self.pes_next < self.pes_received or not self.pes_order.feed_in_order(
                run.follows, codec.PesBatch(int(run.seqs[-1]), run.counts[-1])):
            return [got for f in run.batches() for got in self._place(f)]
        k = self.pes_next
        self.pes_next = self.pes_received = k + n * self.batch
        self.counters.pes_batches += n
        return [(k, run.counts.ravel())]

    def _placed(self, placed: list[tuple[int, codec.PesBatch]]) -> list[tuple[int, np.ndarray]]:
        """``(first_sample, counts)`` of the batches ``placed`` that are accepted."""
        out = [got for skipped, f in placed if (got := self._at(f, skipped)) is not None]
        self.counters.pes_dropped = self.pes_order.dropped + self._passed
        self.counters.pes_reordered = self.pes_order.reordered
        return out

    def _place(self, f: codec.PesBatch) -> list[tuple[int, np.ndarray]]:
        """Place a PES batch by its counter (:class:`~hil.protocol.reassembly.Reassembler`)."""
        return self._placed(self.pes_order.feed(f))

    def _at(self, f: codec.PesBatch, skipped: int) -> tuple[int, np.ndarray] | None:
        """Accept batch ``f`` after ``skipped`` missing ones (None: its samples were handed on already,
        before a late DRIVE_SYNC moved the anchor back)."""
        k = self.pes_next + skipped * self.batch
        if k < self.pes_received:
            self.pes_next = k + self.batch
            self._passed += 1
            return None
        self._lost_before(k)
        self.pes_next = k + self.batch
        self.pes_received = max(self.pes_received, self.pes_next)
        self.counters.pes_batches += 1
        return k, f.counts  # raw counts: scaled once per block in _run

    def _release(self) -> list[tuple[int, np.ndarray]]:
        """Nothing followed a waiting batch: decide on it now."""
        return self._placed(self.pes_order.release())

    def _lost_before(self, k: int) -> None:
        """Count the batches skipped before sample ``k`` that were never placed (lost, or dropped)."""
        self.counters.pes_lost += max(0, k - max(self.pes_next, self.pes_received)) // self.batch

    def _sync(self, sample: int) -> list[tuple[int, np.ndarray]]:
        """DRIVE_SYNC: the next PES batch starts at ``sample``; anchor the sequence counter there.

        A waiting chain of batches is placed if it ends there (or before it: the rest was lost),
        else its counter was corrupted (dropped). A DRIVE_SYNC behind the batches already placed by up
        to ``REORDER_DEPTH`` batches came late and is ignored.
        """
        behind = -1 if self.pes_next is None else self.pes_next - sample
        if 0 < behind <= REORDER_DEPTH * self.batch:
            return []  # overtaken by the PES batches it announces (on a real bus PES wins arbitration)
        missing = -1 if self.pes_next is None else (sample - self.pes_next) // self.batch
        out = self._placed(self.pes_order.anchor(missing, sample // self.batch - 1))
        if self.pes_next is None or sample < self.pes_received - self.info.sectors:  # first, or a restart
            self.pes_next = self.pes_received = self.status_sample = sample
        self._lost_before(sample)
        self.pes_next = sample
        return out

    def run_engaged(self, compensator: Compensator, on_pes: Callable[[int, np.ndarray], bool | None],
                    seconds: float | None = None, tail_revolutions: int = TAIL_REVOLUTIONS) -> dict:
        """Engage ``compensator`` (no ramp), :meth:`run` until ``on_pes`` says done, serve ``tail_revolutions``
        more, disengage; returns the counters. A :class:`LinkFault` propagates (no tail, no disengage).

        The tail lets the drive's last DRIVE_STATUS (one a revolution) count every sample served before;
        disengaging at once would leave a real-time drive without injections, late by its look-ahead.
        """
        self.engage(compensator, ramp_in=False)
        self.run(on_pes, seconds)
        served = [0]

        def tail(k: int, pes: np.ndarray) -> bool:
            served[0] += pes.size
            return served[0] >= tail_revolutions * self.info.sectors

        if tail_revolutions > 0:
            self.run(tail, seconds=1.0 + tail_revolutions * self.info.sectors / self.info.fs_hz)
        self.disengage()
        return self.counters.to_dict()

    def run(self, on_pes: Callable[[int, np.ndarray], bool | None], seconds: float | None = None) -> None:
        """Process frames until ``on_pes(first_sample, pes)`` returns True (or ``seconds`` pass).

        ``on_pes`` sees every PES batch (engaged or not) after the compensator answered it.
        """
        with _link_errors():
            self._run(on_pes, seconds)

    def _run(self, on_pes: Callable[[int, np.ndarray], bool | None], seconds: float | None) -> None:
        t_end = None if seconds is None else time.perf_counter() + seconds
        last_pes = time.perf_counter()
        slack_s = (self.lookahead - self.batch) / self.info.fs_hz
        c = self.counters
        while t_end is None or time.perf_counter() < t_end:
            cpu = time.thread_time()
            frames = self.link.poll(self.poll_s)
            c.receive_cpu_s += time.thread_time() - cpu
            now = time.perf_counter()
            placed = [got for f in frames for got in self._frame(f)] + ([] if frames else self._release())
            if not placed and now - last_pes > self.timeout_s:  # after a stall of ours, PES waiting counts
                raise LinkFault(f"no PES from the drive for {self.timeout_s} s")
            runs: list[tuple[int, list[np.ndarray]]] = []  # contiguous batches: (first sample, their counts)
            end = None
            for k, counts in placed:
                if k != end:
                    runs.append((k, []))
                runs[-1][1].append(counts)
                end = k + counts.size
            lsb = self.info.pes_lsb_track
            blocks = [(k, (parts[0] if len(parts) == 1 else np.concatenate(parts)) * lsb) for k, parts in runs]
            if blocks and now - last_pes > self.stall_s:
                c.pes_stalls += 1
            t0 = time.perf_counter()
            if frames or placed:  # a busy poll's empty reads are receiving (spinning), not placing
                c.place_s += t0 - now
            for k, pes in blocks:  # contiguous PES handled as one block: one compensator call
                last_pes = now
                if self.compensator is not None and k + pes.size > self.start:
                    if k < self.start:
                        pes, k = pes[self.start - k:], self.start
                    t0 = time.perf_counter()
                    try:
                        inj = self.compensator.process(k, pes)
                    except Exception as exc:  # noqa: BLE001 - whatever a method raises, the drive gets no step
                        failed = self.compensator
                        self.method_error = f"{failed.name or type(failed).__name__}: {type(exc).__name__}: {exc}"
                        self.compensator = Replay(self.info, self.lookahead, self.channel, self._asked)
                        self.in_effect_from, self.in_effect_until = self.start + self.sent, None
                        inj = self.compensator.process(k, pes)
                    c.compute_s += time.perf_counter() - t0
                    missing = inj.first_sample - (self.start + self.sent)
                    if missing > 0:  # PES batches were lost: keep the stream contiguous (hold)
                        self._send(np.full(missing, self.output.last))
                    self._send(inj.values[max(-missing, 0):])
                    c.computed_samples += pes.size
                    if time.perf_counter() - t0 > slack_s:
                        c.late += 1
                    if self.link.first_stamp is not None:
                        c.turnaround.add(time.time() - self.link.first_stamp)
                    if k + pes.size > self.next_heartbeat:
                        self.next_heartbeat += self.info.sectors
                        self._heartbeat()
                if on_pes(k, pes):
                    return

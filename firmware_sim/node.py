"""The drive's CAN node: its timed loop (lockstep or real time), engage handshake, watchdog.

Real time: a deadline loop at fs, batch by batch. Batch ``[k, k+B)`` is computed
at ``t0 + (k+B)/fs`` and its PES sent; the injection for it is on time only if
it arrived before ``t0 + k/fs``. A late or lost batch is counted and the policy
applies (``hold`` the last value, or ``zero``).

Lockstep: the same semantics without a wall clock. While a compensator is
engaged the drive computes batch ``k`` only once its injection has arrived;
while none is engaged the drive's clock is paused, so every run from engage is
reproducible bit for bit and as fast as the link allows.

Watchdog, as firmware would: no frame from the compensator for
``watchdog_s`` (or no heartbeat for ``heartbeat_revolutions`` revolutions of
samples beyond the look-ahead) ramps the injection to zero over one revolution and disengages.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from hil.core import Channel
from hil.protocol import codec, reassembly
from hil.protocol.busload import choose_layout

from .drive import EmulatedDrive
from .ports import Port

IDLE, ENGAGED, WATCHDOG = codec.DriveState.IDLE, codec.DriveState.ENGAGED, codec.DriveState.WATCHDOG


@dataclass
class Engagement:
    channel: Channel
    lookahead: int
    start: int
    last: np.ndarray  # last injection batch applied (hold policy, watchdog ramp)
    ramp_out: bool = False


class DriveNode:
    """Runs an :class:`EmulatedDrive` on a :class:`Port`."""

    def __init__(self, drive: EmulatedDrive, port: Port, mode: str = "lockstep", policy: str = "hold",
                 fd: bool | None = None, watchdog_s: float = 1.0, heartbeat_revolutions: int = 8,
                 busy_poll: bool = False):
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode={mode!r}: allowed 'lockstep', 'realtime'")
        if policy not in ("hold", "zero"):
            raise ValueError(f"policy={policy!r}: allowed 'hold', 'zero'")
        self.drive, self.port, self.mode, self.policy = drive, port, mode, policy
        self.busy_poll = busy_poll  # real time: read the port without waiting until the next deadline
        info = drive.info
        self.fd = choose_layout(info.fs_hz, info.sectors) if fd is None else fd
        self.batch, self.pes_id, self.inj_ids = codec.layout(self.fd)
        self.watchdog_s = watchdog_s
        self.heartbeat_samples = heartbeat_revolutions * info.sectors
        self.engaged: Engagement | None = None
        self.state = IDLE
        self.inj: dict[int, tuple[np.ndarray, float]] = {}  # batch index -> (values, arrival)
        self.rx_batch = 0  # index of the next injection batch expected (its counter: rx_batch mod 16)
        self.held: tuple[int, tuple[np.ndarray, float]] | None = None  # a batch that skipped ahead
        self.last_rx = time.perf_counter()
        self.last_heartbeat_sample = 0
        self.outbox: list[tuple[int, bytes]] = []
        self.t0 = time.perf_counter()
        self.on_time = 0
        self.engaged_batches = 0
        self._status: tuple[codec.DriveStatus | None, tuple[int, bytes]] = (None, (0, b""))  # the last sent

    # ---- frames in -------------------------------------------------------------------------
    def _handle(self, frames: list[tuple[int, bytes, float]]) -> None:
        for t, group in itertools.groupby(frames, key=lambda f: f[2]):  # frames that arrived together
            self.last_rx = t
            for msg in codec.decode_many([(arb, data) for arb, data, _ in group]):
                if isinstance(msg, codec.FrameError):
                    self._reject()
                elif isinstance(msg, codec.BatchRun) and msg.channel is not None:
                    self._injection_run(msg, t)
                elif isinstance(msg, codec.Heartbeat):
                    self.last_heartbeat_sample = self.drive.sample
                elif isinstance(msg, codec.Engage):
                    self._engage(msg)
                elif isinstance(msg, codec.InfoRequest):
                    self.outbox += [codec.encode(p) for p in codec.info_pages(self.drive.info, self.batch)]
                else:  # a frame of the drive's own kind, from another node
                    for _ in msg.batches() if isinstance(msg, codec.BatchRun) else [msg]:
                        self._reject()

    def _injection_run(self, run: codec.BatchRun, t: float) -> None:
        """A run of injection batches: placed at once where each follows the one before it from the next
        expected (what :meth:`_injection` gives for each then), else one by one."""
        e = self.engaged
        if (e is None or e.ramp_out or run.channel != e.channel or run.counts.shape[1] != self.batch
                or self.held is not None or not run.follows(self.rx_batch - 1)):
            for msg in run.batches():
                self._injection(msg, t)
            return
        lsb = self.drive.info.dac_lsb if e.channel is Channel.DAC else self.drive.info.ref_lsb_track
        for row in run.counts * lsb:
            self.inj[self.rx_batch] = (row, t)
            self.rx_batch += 1

    def _injection(self, msg: codec.InjectionBatch, t: float) -> None:
        """Place an injection batch by its 4-bit counter, relative to the next batch expected.

        A batch that skips ahead is held until the next one tells a real gap (the next
        follows it) from a corrupted counter (the next follows the expected batch); when
        the look-ahead is a single batch there is no time to wait and the gap is taken.
        """
        e = self.engaged
        if e is None or e.ramp_out or msg.channel != e.channel or len(msg.counts) != self.batch:
            self._reject()
            return
        lsb = self.drive.info.dac_lsb if e.channel is Channel.DAC else self.drive.info.ref_lsb_track
        values = (np.asarray(msg.counts, dtype=float) * lsb, t)
        gap = (msg.seq - self.rx_batch) % codec.SEQ_MODULO
        held, self.held = self.held, None
        if held is not None:
            held_gap, held_values = held
            if gap == 1:  # the held counter was corrupt: it was the expected batch
                self._reject()
                self._place(0, held_values)
                self._place(0, values)
                return
            self._place(held_gap, held_values)  # the gap was real
            gap = (msg.seq - self.rx_batch) % codec.SEQ_MODULO
        if gap > reassembly.MAX_GAP:  # duplicate, reordered or stale
            self._reject()
        elif gap and e.lookahead > self.batch:
            self.held = (gap, values)
        else:
            self._place(gap, values)

    def _reject(self) -> None:
        self.drive.counters.rejected += 1
        self.drive.counters.flags.add("rejected")

    def _place(self, gap: int, values: tuple[np.ndarray, float]) -> None:
        if gap:
            self.drive.counters.lost += gap
            self.drive.counters.flags.add("lost")
        self.rx_batch += gap
        self.inj[self.rx_batch] = values
        self.rx_batch += 1

    def _engage(self, msg: codec.Engage) -> None:
        b = self.batch
        if msg.command == 0:
            if self.engaged is not None:
                self._disengage()
            return
        result = 0
        if msg.channel not in (Channel.DAC, Channel.REF):
            result = 1
        elif msg.lookahead < b or msg.lookahead % b or msg.lookahead > 64 * self.drive.info.sectors:
            result = 2
        start = 0
        if result == 0:
            earliest = self.drive.sample + (msg.lookahead if self.mode == "realtime" else 0)
            start = max(int(msg.start_sample), -(-earliest // b) * b)
            start = -(-start // b) * b
            self.engaged = Engagement(Channel(msg.channel), int(msg.lookahead), start, np.zeros(b))
            self.inj.clear()
            self.rx_batch, self.held = 0, None
            self.state = ENGAGED
            self.last_heartbeat_sample = self.drive.sample
            self.drive.ramp = 1.0
        self.outbox.append(codec.encode(codec.EngageAck(result=result, channel=int(msg.channel),
                                                        lookahead=int(msg.lookahead), start_sample=start)))

    def _disengage(self) -> None:
        self.engaged = None
        self.inj.clear()
        self.state = IDLE if self.state != WATCHDOG else WATCHDOG
        self.outbox.append(codec.encode(codec.EngageAck(result=3, channel=0, lookahead=0, start_sample=0)))

    # ---- one batch ---------------------------------------------------------------------------
    def _injections_for(self, k: int, count: int, due: float | None) -> np.ndarray:
        """Injection values for the ``count`` batches from sample ``k`` (engaged, ``k`` at or after its start):
        each batch's if it arrived by ``due`` (lockstep: None), else late (the policy's values)."""
        e, b, inj = self.engaged, self.batch, self.inj
        first = (k - e.start) // b
        out = []
        for idx in range(first, first + count):
            got = inj.pop(idx, None)
            if got is not None and (due is None or got[1] <= due):
                self.on_time += 1
                e.last = got[0]
                out.append(got[0])
            else:
                self.drive.counters.late += b
                self.drive.counters.flags.add("late")
                out.append(e.last if self.policy == "hold" else np.zeros(b))
        self.engaged_batches += count
        return np.concatenate(out)

    def _watchdog_tripped(self, now: float) -> bool:
        e = self.engaged
        return e is not None and not e.ramp_out and (
            now - self.last_rx > self.watchdog_s
            or self.drive.sample - self.last_heartbeat_sample > self.heartbeat_samples + e.lookahead)

    def step(self, count: int = 1, due: float | None = None) -> None:
        """Compute ``count`` batches (within one revolution) and queue their frames."""
        d, b, n = self.drive, self.batch, self.drive.info.sectors
        k = d.sample
        end = k + b * count
        if (-k) % n < end - k:  # a revolution starts here (where b does not divide n, inside a batch)
            self.outbox.append(codec.encode(codec.DriveSync(sample_index=k, revolution=-(-k // n))))
        e = self.engaged
        if e is not None and e.ramp_out:
            pes = d.run(b * count, e.channel, np.tile(e.last, count), ramp_down=True)
            if d.ramp <= 0.0:
                self._disengage()
        elif e is None or k < e.start:
            pes = d.run(b * count)
        else:
            pes = d.run(b * count, e.channel, self._injections_for(k, count, due))
        counts, _ = codec.quantise(pes, d.info.pes_lsb_track)
        self.outbox += codec.pes_frames((k // b) % codec.SEQ_MODULO, counts, self.fd)
        if end // n > k // n:  # a revolution ended here: once a revolution, aligned or not
            status = self.status()
            if status != self._status[0]:  # encoded again only when it changed
                self._status = (status, codec.encode(status))
            self.outbox.append(self._status[1])
            d.counters.flags.clear()

    def status(self) -> codec.DriveStatus:
        c, wrap = self.drive.counters, 0x10000  # cumulative, modulo 2^16: the receiver differences them
        flags = codec.StatusFlags(0)
        for name in c.flags:
            flags |= codec.StatusFlags[name.upper()]
        if self.state == WATCHDOG:
            flags |= codec.StatusFlags.WATCHDOG
        return codec.DriveStatus(state=codec.DriveState(self.state), flags=flags, late=c.late % wrap,
                                 lost=c.lost % wrap, clamped=c.clamped % wrap)

    def _trip(self) -> None:
        self.state = WATCHDOG
        self.drive.counters.flags.add("watchdog")
        self.engaged.ramp_out = True

    def _flush(self) -> None:
        if self.outbox:
            self.port.send(self.outbox)
            self.outbox = []

    # ---- loops -------------------------------------------------------------------------------
    def serve(self, seconds: float | None = None, samples: int | None = None) -> None:
        """Run until ``seconds`` of wall time or ``samples`` drive samples have passed."""
        t_end = None if seconds is None else time.perf_counter() + seconds
        s_end = None if samples is None else self.drive.sample + samples
        run = self._lockstep if self.mode == "lockstep" else self._realtime
        self.t0 = time.perf_counter()
        self.s0 = self.drive.sample
        while (t_end is None or time.perf_counter() < t_end) and (s_end is None or self.drive.sample < s_end):
            run()
        self._flush()

    def _ready_batches(self) -> int:
        """Batches computable now in lockstep: injections present, up to the revolution's end."""
        e, b, d = self.engaged, self.batch, self.drive
        k = d.sample
        left = (d.info.sectors - k % d.info.sectors) // b or 1
        if e.ramp_out or k < e.start:
            return 1
        first = (k - e.start) // b
        count = 0
        while count < left and first + count in self.inj:
            count += 1
        return count

    def _lockstep(self) -> None:
        if self.engaged is None:
            self._handle(self.port.recv(0.05))
            self._flush()
            return
        computed = 0
        while self.engaged is not None and computed < 64 and (count := self._ready_batches()):
            self.step(count)
            computed += count
        self._flush()
        self._handle(self.port.recv(0.0 if computed else 0.02))
        if self._watchdog_tripped(time.perf_counter()):
            self._trip()

    def _realtime(self) -> None:
        b, fs = self.batch, self.drive.info.fs_hz
        k = self.drive.sample
        due_compute = self.t0 + (k - self.s0 + b) / fs
        now = time.perf_counter()
        if now < due_compute:
            self._handle(self.port.recv(0.0 if self.busy_poll else min(due_compute - now, 0.01)))
            self._flush()
            return
        self._handle(self.port.recv(0.0))  # behind (a stall on our side): take what has arrived first
        self.step(due=self.t0 + (k - self.s0) / fs)
        self._flush()
        if self._watchdog_tripped(now):
            self._trip()

    @property
    def on_time_fraction(self) -> float:
        return self.on_time / self.engaged_batches if self.engaged_batches else float("nan")

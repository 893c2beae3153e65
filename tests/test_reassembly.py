"""Placement of PES batches by their 4-bit counter (hil.protocol.reassembly).

Each stream is built here with its true batch index in ``counts``, so a placement is
checked against the truth independently of the placement logic.
"""

import random
from dataclasses import dataclass

import pytest

from hil.core import ParameterError
from hil.protocol.reassembly import Reassembler

PER_ANCHOR = 24  # batches per revolution in graham2006 (120 sectors / 5): one anchor (DRIVE_SYNC) each


@dataclass(frozen=True)
class Batch:
    seq: int
    counts: tuple[int, ...]

    @property
    def index(self) -> int:
        return self.counts[0]


def batch(i: int, seq: int | None = None) -> Batch:
    return Batch(i % 16 if seq is None else seq, (i, i))


def place(r: Reassembler, stream, start: int = 0) -> list[tuple[int, int]]:
    """Feed ``stream`` (Batch or ("anchor", next_index)); returns (placed at, true index) pairs."""
    out, pos = [], start - 1
    for item in stream:
        if isinstance(item, tuple):
            got = r.anchor(item[1] - pos - 1, item[1] - 1)
        else:
            got = r.feed(item)
        for skipped, b in got:
            pos += skipped + 1
            out.append((pos, b.index))
        if isinstance(item, tuple):
            pos = item[1] - 1
    return out


def test_in_order_stream_is_placed_at_once_across_the_wrap():
    r = Reassembler()
    for i in range(40):
        assert r.feed(batch(i)) == [(0, batch(i))]
    assert r.dropped == 0


def test_a_gap_waits_for_confirmation_then_counts_the_lost():
    r = Reassembler(confirm=2)
    placed = place(r, [batch(0), batch(1), batch(4), batch(5)])
    assert placed == [(0, 0), (1, 1)]  # batch 4 is after a gap: it waits for two successors
    placed = place(r, [batch(6)], start=2)
    assert placed == [(4, 4), (5, 5), (6, 6)]  # ... and is placed with batches 2, 3 lost


def test_loss_around_a_single_batch_keeps_it():
    # 0, [1 lost], 2, [3 lost], 4, 5, 6: batch 2 has no successor, but 4 jumps ahead consistently
    placed = place(Reassembler(), [batch(i) for i in (0, 2, 4, 5, 6, 7)])
    assert placed == [(i, i) for i in (0, 2, 4, 5, 6, 7)]


def test_a_reordered_batch_closes_the_gap():
    placed = place(Reassembler(), [batch(i) for i in (0, 1, 3, 2, 4, 5, 6)])
    assert sorted(placed) == [(i, i) for i in range(7)]


def test_duplicates_are_dropped_and_counted():
    r = Reassembler()
    placed = place(r, [batch(i) for i in (0, 1, 1, 2, 4, 4, 5, 6)])
    assert placed == [(i, i) for i in (0, 1, 2, 4, 5, 6)] and r.duplicates == r.dropped == 2


def test_corrupted_counters_are_dropped_not_misplaced():
    # batch 2 claims 9 (forward); batch 5 claims 14 (backward); batch 9 claims 13 then 10 looks like 9's successor
    stream = [batch(0), batch(1), batch(2, seq=9), batch(3), batch(4), batch(5, seq=14), batch(6), batch(7),
              batch(8), batch(9, seq=13), batch(10, seq=9), batch(11), batch(12), batch(13), batch(14)]
    r = Reassembler()
    placed = place(r, stream)
    assert all(at == true for at, true in placed)  # nothing at a wrong index: contradicted ones are dropped
    assert r.dropped >= 3 and [true for _, true in placed][-4:] == [11, 12, 13, 14]  # the stream goes on


def test_an_anchor_places_a_chain_that_fits_and_drops_one_that_does_not():
    r = Reassembler()
    # a chain claiming batches 3, 4 before an anchor saying batch 5 comes next: placed (1, 2 lost)
    assert place(r, [batch(0), batch(3), batch(4), ("anchor", 5)]) == [(0, 0), (3, 3), (4, 4)]
    r = Reassembler()
    # a chain claiming to run past the anchor: its counter was wrong, dropped
    assert place(r, [batch(0), batch(1, seq=7), ("anchor", 2), batch(2)]) == [(0, 0), (2, 2)]
    assert r.dropped == 1


def test_a_late_repeat_while_a_chain_waits_costs_nothing():
    # batch 1 arrives after 2 and then again (reordered and duplicated): all of 0-6 placed, in place
    placed = place(Reassembler(), [("anchor", 0)] + [batch(i) for i in (0, 2, 1, 1, 3, 4, 5, 6)])
    assert placed == [(i, i) for i in range(7)]


def test_a_loss_longer_than_the_counter_window_waits_for_the_anchor():
    # batches 1-13 lost: 14 and 15 look like late ones (counters 14, 15 behind 0) and 16 on looks in order;
    # none of them may be placed 16 batches early: they are dropped until the anchor, then all is in place
    r = Reassembler()
    stream = [("anchor", 0), batch(0)] + [batch(i) for i in range(14, 24)] + [("anchor", 24)] + \
        [batch(i) for i in range(24, 30)]
    assert place(r, stream) == [(0, 0)] + [(i, i) for i in range(24, 30)] and r.dropped == 10


def test_an_anchor_does_not_take_a_chain_a_whole_counter_turn_away():
    # batch 18 alone (1-17 lost) claims counter 2; the anchor says 24 comes next: 18 cannot be placed at 2
    r = Reassembler()
    assert place(r, [("anchor", 0), batch(0), batch(18), ("anchor", 24), batch(24)]) == [(0, 0), (24, 24)]
    assert r.dropped == 1


def test_confirm_is_checked():
    with pytest.raises(ParameterError, match="confirm"):
        Reassembler(confirm=0)


def _faulty_stream(kind: str, rate: float, n: int, seed: int):
    rng, held = random.Random(seed), None
    for i in range(n):
        if i % PER_ANCHOR == 0:
            yield ("anchor", i)
        b = batch(i)
        if rng.random() < rate:
            if kind == "loss":
                continue
            if kind == "duplicate":
                yield b
            if kind == "corrupt_seq":
                b = batch(i, seq=rng.choice([s for s in range(16) if s != i % 16]))
            if kind == "reorder" and held is None:
                held = b
                continue
        yield b
        if held is not None and held is not b:
            yield held
            held = None


@pytest.mark.parametrize("kind", ["loss", "duplicate", "reorder", "corrupt_seq"])
def test_two_percent_faults_of_each_class(kind):
    n = 24000
    stream = list(_faulty_stream(kind, 0.02, n, seed=7))
    delivered = {b.index for b in stream if isinstance(b, Batch)}
    r = Reassembler()
    placed = place(r, stream)
    misplaced = sum(at != true for at, true in placed)
    if kind == "corrupt_seq":
        # two corrupted counters in a row can agree with each other; over 4e5 simulated batches at 2 %
        # 8e-5 of batches were misplaced (the rule it replaced: 2.5e-3): ~2 expected here, 9 is 5 sigma
        assert misplaced <= 9 and len(placed) >= 0.95 * n
    else:
        assert misplaced == 0
    if kind in ("loss", "duplicate"):  # every batch that arrived is placed, once
        assert sorted(true for _, true in placed) == sorted(delivered)
        assert r.dropped == r.duplicates
    if kind == "reorder":  # a batch reordered across an anchor is stale: a few are dropped, none misplaced
        assert len(placed) >= 0.995 * n


def _loop_without_link():
    """A CompensatorLoop's placement state alone (graham2006: 5-sample batches, 120 sectors)."""
    from types import SimpleNamespace

    from hil.runtime.counters import LoopCounters
    from hil.runtime.loop import CompensatorLoop

    loop = object.__new__(CompensatorLoop)
    loop.batch, loop.info, loop.counters = 5, SimpleNamespace(sectors=120, pes_lsb_track=1.0), LoopCounters()
    loop.pes_order, loop._passed = Reassembler(), 0
    loop.pes_next, loop.pes_received, loop.status_sample, loop.compensator = None, 0, 0, None
    return loop


def _drive_frames(revolutions: int):
    from hil.protocol import codec

    out = []
    for i in range(revolutions * PER_ANCHOR):
        if i % PER_ANCHOR == 0:
            out.append(codec.DriveSync(sample_index=5 * i, revolution=i // PER_ANCHOR))
        out.append(codec.PesBatch(seq=i % 16, counts=tuple([5 * i] * 5)))
    return out


@pytest.mark.parametrize("case", ["sync_after_its_batch", "late_duplicate_sync_and_batch"])
def test_loop_takes_a_late_drive_sync_without_loss_or_repeats(case):
    from hil.protocol import codec

    frames = _drive_frames(3)
    j = frames.index(codec.DriveSync(sample_index=120, revolution=1))
    if case == "sync_after_its_batch":  # on a real bus PES (id 0x100) wins arbitration over DRIVE_SYNC (0x180)
        frames[j], frames[j + 1] = frames[j + 1], frames[j]
    else:  # a DRIVE_SYNC repeated three batches late, then a repeat of a batch
        frames[j + 4:j + 4] = [frames[j], frames[j + 2]]
    loop = _loop_without_link()
    handed, waited = [], 0
    for f in frames:
        got = [(k, int(p[0])) for k, p in loop._frame(f)]
        waited += isinstance(f, codec.PesBatch) and (f.counts[0], f.counts[0]) not in got
        handed += got
    assert [k for k, _ in handed] == list(range(0, 3 * 120, 5))  # every sample once, in order
    assert all(k == true for k, true in handed) and loop.counters.pes_lost == 0
    if case == "sync_after_its_batch":
        assert waited == 0  # each batch handed on with its own frame: the late anchor adds no latency


def _handed(loop, frames) -> list[tuple[int, int]]:
    """Every sample ``loop._frame`` hands on, in order, as (sample index, count)."""
    return [(k + j, int(v)) for f in frames for k, p in loop._frame(f) for j, v in enumerate(p)]


@pytest.mark.parametrize("kind", ["loss", "duplicate", "reorder", "corrupt_seq", "late_sync"])
def test_runs_of_batches_are_placed_as_one_by_one(kind):
    """What Link.poll gives (consecutive PES frames as one BatchRun, of any length) and the same frames one by
    one hand on the same samples with the same counters, whatever the faults: the run's shortcut is taken only
    where it cannot differ (here, an independent reference: the one-by-one path)."""
    import numpy as np

    from hil.protocol import codec

    rng = random.Random(11)
    frames = []
    if kind == "late_sync":  # DRIVE_SYNC and its first two batches repeated three batches late: the anchor
        for r in range(0, 200, 3):  # moves back, and the repeats follow it in order
            part = _drive_frames(3)
            j = part.index(codec.DriveSync(sample_index=120, revolution=1))
            part[j + 4:j + 4] = part[j:j + 3]
            frames += [codec.DriveSync(sample_index=f.sample_index + 360 * r, revolution=f.revolution + 3 * r)
                       if isinstance(f, codec.DriveSync) else codec.PesBatch(f.seq, np.array(f.counts) % 2000)
                       for f in part]
    for item in _faulty_stream(kind, 0.02, 4800, seed=3) if kind != "late_sync" else ():
        if isinstance(item, tuple):
            frames.append(codec.DriveSync(sample_index=5 * item[1], revolution=item[1] // PER_ANCHOR))
        else:
            frames.append(codec.PesBatch(item.seq, np.full(5, item.index % 2000, dtype=np.int16)))
    grouped, i = [], 0
    while i < len(frames):  # consecutive batches in runs of 1-30, as reads of a socket split them
        j, length = i, rng.randint(1, 30)
        while j < len(frames) and j - i < length and isinstance(frames[j], codec.PesBatch):
            j += 1
        if j == i:
            grouped.append(frames[i])
            i += 1
            continue
        grouped.append(codec.BatchRun("PES", np.array([f.seq for f in frames[i:j]]),
                                      np.array([f.counts for f in frames[i:j]])))
        i = j
    one, runs = _loop_without_link(), _loop_without_link()
    taken = []  # the runs the shortcut placed
    feed = runs.pes_order.feed_in_order
    runs.pes_order.feed_in_order = lambda follows, last: feed(follows, last) and not taken.append(
        follows.__self__.seqs.size)  # the run's batches
    assert _handed(runs, grouped) == _handed(one, frames)
    assert sum(taken) > 0.3 * len(frames)  # the shortcut placed many (measured: 47-69 % of the frames)
    fields = ("pes_batches", "pes_lost", "pes_dropped", "pes_reordered")
    assert [getattr(runs.counters, k) for k in fields] == [getattr(one.counters, k) for k in fields]
    assert len(grouped) < 0.25 * len(frames)  # the runs were long: the shortcut was exercised

"""Placement of a batch stream by its 4-bit sequence counter, with anchors.

:class:`Reassembler` places a batch that follows the last one at once, a batch after a gap once enough
successors confirm it (or an anchor, the drive's DRIVE_SYNC, says where the stream is), drops late
duplicates and contradicted counters (counted), and waits for the next anchor when the counter has become
ambiguous. The rules and their measured error rates: ``docs/protocol.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

from hil.core import ParameterError
from hil.protocol.codec import SEQ_MODULO

MAX_GAP = 8  #: a counter up to this many batches ahead is a gap; further is behind (stale)
REORDER_DEPTH = 2  #: a batch up to this many behind the last placed is late; further, its counter is doubtful

B = TypeVar("B")  # a batch: anything with ``seq`` and ``counts``


class Reassembler(Generic[B]):
    """Places batches (objects with ``seq`` and ``counts``) of one stream; see the module doc.

    :meth:`feed`, :meth:`anchor` and :meth:`release` return the placed batches as
    ``(skipped, batch)``: ``skipped`` batches are missing before each one.
    ``dropped`` counts batches never placed (duplicates and late ones included);
    ``reordered`` the batches that came late (placed, or dropped when already passed).
    """

    def __init__(self, confirm: int = 2):
        if not 1 <= confirm <= MAX_GAP:
            raise ParameterError("confirm", confirm, f"1..{MAX_GAP}")
        self.confirm = confirm
        self.last: int | None = None  # counter of the last placed batch (or the anchor's)
        self.chain: list[B] = []  # consecutive batches waiting, after ``gap`` missing ones
        self.gap = 0
        self.doubt = False
        self.unplaced = 0  # batches received since the last one placed
        self.placed: B | None = None  # the last placed batch (None after an anchor)
        self.behind: int | None = None  # counter of the last batch dropped as behind (not a true repeat)
        self.dropped = self.duplicates = self.reordered = 0

    def _ahead(self, seq: int, of: int) -> int:
        return (seq - of - 1) % SEQ_MODULO

    def feed(self, f: B) -> list[tuple[int, B]]:
        """Account for one received batch."""
        if self.last is None:
            self.last = f.seq
            return [(0, f)]
        if self.unplaced >= MAX_GAP:  # so many batches without a place: the counter is ambiguous now
            self.dropped += 1
            return []
        self.unplaced += 1
        out = self._feed(f)
        if out:
            self.unplaced, self.placed, self.behind = len(self.chain), out[-1][1], None
        return out

    def feed_in_order(self, follows: Callable[[int], bool], last: B) -> bool:
        """A run of batches (``follows(seq)``: whether its counters go on from ``seq`` one by one; ``last``
        its last batch), placed at once if it follows the last placed, nothing waiting: the state
        :meth:`feed` leaves after each of them. False: nothing done (feed them one by one)."""
        if (self.last is None or self.unplaced or self.chain or self.doubt or self.behind is not None
                or not follows(self.last)):
            return False
        self.last, self.placed = last.seq, last
        return True

    def _feed(self, f: B) -> list[tuple[int, B]]:
        if any(c.seq == f.seq and _same(c, f) for c in self.chain):
            self.duplicates += 1
            self.dropped += 1
            return []
        ahead = self._ahead(f.seq, self.last)
        if not self.chain or ahead >= SEQ_MODULO - 1 - REORDER_DEPTH:  # just behind the last placed: late
            return self._start(f, ahead)
        end = self._ahead(f.seq, self.chain[-1].seq)
        if end == 0:  # the chain goes on
            self.chain.append(f)
            if len(self.chain) <= self.confirm:
                return []
            self.doubt = False
            return self._take_chain()
        if ahead == self.gap + len(self.chain) + end <= MAX_GAP and not self.doubt:
            # a further gap: the chain stands, unconfirmed only by loss
            return self._take_chain() + self._start(f, end)
        if ahead == self.gap - 1 and not self.doubt:  # closes the gap before the chain: a reordered batch
            self.gap, self.last = 0, f.seq
            self.reordered += 1
            return [(ahead, f)]
        # the chain is contradicted: its first counter is doubtful; the rest are placed afresh
        rest, self.chain = self.chain[1:], []
        self.dropped += 1
        self.doubt = True
        return [placed for g in [*rest, f] for placed in self._feed(g)]

    def _start(self, f: B, ahead: int) -> list[tuple[int, B]]:
        if ahead > MAX_GAP:  # behind the last placed: late (reordered), a repeat, or a corrupted counter
            self.dropped += 1
            repeat = ahead == SEQ_MODULO - 1 and self.placed is not None and _same(f, self.placed)
            self.duplicates += repeat
            if not repeat:
                self.behind = f.seq
            self.reordered += SEQ_MODULO - 1 - REORDER_DEPTH <= ahead < SEQ_MODULO - 1
            self.doubt |= ahead < SEQ_MODULO - 1 - REORDER_DEPTH
            return []
        if self.behind is not None and f.seq == (self.behind + 1) % SEQ_MODULO:
            # the stream goes on from a batch taken as behind: the counter went round (a long loss)
            self.dropped += 1
            self.unplaced = MAX_GAP  # ambiguous: wait for the anchor
            return []
        if ahead == 0 and not self.doubt:
            self.last = f.seq
            return [(0, f)]
        self.chain, self.gap = [f], ahead
        return []

    def _take_chain(self) -> list[tuple[int, B]]:
        out = [(self.gap if i == 0 else 0, c) for i, c in enumerate(self.chain)]
        self.last = self.chain[-1].seq
        self.chain, self.gap, self.unplaced = [], 0, 0
        return out

    def release(self) -> list[tuple[int, B]]:
        """Nothing followed the chain: it is placed, unless counters were contradicted (dropped)."""
        if self.doubt:
            self.dropped += len(self.chain)
            self.chain, self.gap = [], 0
            return []
        out = self._take_chain() if self.chain else []
        if out:
            self.placed, self.behind = out[-1][1], None
        return out

    def anchor(self, missing: int, last: int) -> list[tuple[int, B]]:
        """An anchor: ``missing`` batches are due before it and the next batch follows counter ``last``.

        A waiting chain that ends there is placed (or that ends before it, the rest lost,
        unless counters were contradicted); any other is dropped.
        """
        out = []
        end = self.gap + len(self.chain)
        if self.chain and (end == missing or (end < missing < end + SEQ_MODULO and not self.doubt)):
            out = self._take_chain()
        else:
            self.dropped += len(self.chain)
            self.chain, self.gap = [], 0
        self.last, self.doubt, self.unplaced = last % SEQ_MODULO, False, 0
        self.placed = self.behind = None
        return out


def _same(a, b) -> bool:
    return list(a.counts) == list(b.counts)

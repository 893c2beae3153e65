"""Batch payloads, many frames a call (compiled: a revolution's frames in one go), and their counts.

A batch frame holds B signed samples of ``bits`` each and an unsigned counter, little-endian bit fields at
their DBC start bits. Each field is at most 57 bits, so it lies in the eight bytes from its first: read and
written through that window, two's complement for the samples.
"""

from __future__ import annotations

import numba
import numpy as np

MAX_WIDTH = 57  #: the widest field an eight-byte window holds at any bit offset


@numba.njit(cache=True)
def _field(data: np.ndarray, base: int, length: int, start: int, width: int) -> int:
    first = start >> 3
    window = 0
    for k in range(min(8, length - first)):
        window |= np.int64(data[base + first + k]) << (8 * k)
    return (window >> (start & 7)) & ((1 << width) - 1)


@numba.njit(cache=True)
def _put(out: np.ndarray, base: int, length: int, start: int, width: int, value: int) -> None:
    first = start >> 3
    window = (value & ((1 << width) - 1)) << (start & 7)
    for k in range(min(8, length - first)):
        out[base + first + k] |= np.uint8((window >> (8 * k)) & 0xFF)


@numba.njit(cache=True)
def unpack(data: np.ndarray, length: int, starts: np.ndarray, bits: int, seq_start: int, seq_bits: int,
           lo: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Payloads ``data`` (uint8, ``n * length``) -> counters ``(n,)``, samples ``(n, B)`` int16, which frames
    hold no sample below ``lo`` (a reserved count), and how many do."""
    n = data.size // length
    seqs, counts, valid = np.empty(n, np.int64), np.empty((n, starts.size), np.int16), np.ones(n, np.bool_)
    invalid = 0
    for r in range(n):
        base = r * length
        seqs[r] = _field(data, base, length, seq_start, seq_bits)
        for f in range(starts.size):
            value = _field(data, base, length, starts[f], bits)
            if value >> (bits - 1):
                value -= 1 << bits
            valid[r] &= value >= lo
            counts[r, f] = value
        invalid += not valid[r]
    return seqs, counts, valid, invalid


@numba.njit(cache=True)
def pack(counts: np.ndarray, seq: int, seq_modulo: int, length: int, starts: np.ndarray, bits: int,
         seq_start: int, seq_bits: int, lo: int, hi: int) -> tuple[np.ndarray, bool]:
    """Samples ``(n, B)``, counters from ``seq`` on -> payloads (uint8), and whether every sample was within
    ``[lo, hi]`` (else the payloads are not to be sent)."""
    n = counts.shape[0]
    out = np.zeros(n * length, dtype=np.uint8)
    ok = True
    for r in range(n):
        base = r * length
        _put(out, base, length, seq_start, seq_bits, (seq + r) % seq_modulo)
        for f in range(starts.size):
            value = np.int64(counts[r, f])
            ok &= lo <= value <= hi
            _put(out, base, length, starts[f], bits, value)
    return out, ok


@numba.njit(cache=True)
def counts(values: np.ndarray, lsb: float, count_max: int, out: np.ndarray) -> tuple[int, int]:
    """``out = rint(values / lsb)`` clipped to ``[-count_max, count_max]``; returns (samples clipped, values
    not finite: ``out`` is then not to be used)."""
    clipped = non_finite = 0
    for i in range(values.size):
        if not np.isfinite(values[i]):
            non_finite += 1
            continue
        q = np.rint(values[i] / lsb)  # a quotient too large for a float is inf: clipped
        if abs(q) > count_max:
            clipped += 1
            q = count_max if q > 0 else -count_max
        out[i] = q
    return clipped, non_finite

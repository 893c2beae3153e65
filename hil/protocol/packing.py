"""Little-endian bit fields of CAN payloads, many frames a call (compiled: a revolution's frames in one go).

Each field is at most 57 bits, so it lies in the eight bytes from its first: read and written through that
window. Signed fields are two's complement.
"""

from __future__ import annotations

import numba
import numpy as np

MAX_WIDTH = 57  #: the widest field an eight-byte window holds at any bit offset


@numba.njit(cache=True)
def unpack(data: np.ndarray, length: int, starts: np.ndarray, widths: np.ndarray, signed: np.ndarray) -> np.ndarray:
    """Payloads ``data`` (uint8, ``n * length``) -> fields ``(n, F)`` (int64)."""
    n, nf = data.size // length, starts.size
    out = np.empty((n, nf), dtype=np.int64)
    for r in range(n):
        base = r * length
        for f in range(nf):
            first = starts[f] >> 3
            window = 0
            for k in range(min(8, length - first)):
                window |= np.int64(data[base + first + k]) << (8 * k)
            value = (window >> (starts[f] & 7)) & ((1 << widths[f]) - 1)
            if signed[f] and value >> (widths[f] - 1):
                value -= 1 << widths[f]
            out[r, f] = value
    return out


@numba.njit(cache=True)
def pack(fields: np.ndarray, length: int, starts: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Fields ``(n, F)`` (in range: checked by the caller) -> payloads (uint8, ``n * length``)."""
    n, nf = fields.shape
    out = np.zeros(n * length, dtype=np.uint8)
    for r in range(n):
        base = r * length
        for f in range(nf):
            first = starts[f] >> 3
            window = (fields[r, f] & ((1 << widths[f]) - 1)) << (starts[f] & 7)
            for k in range(min(8, length - first)):
                out[base + first + k] |= np.uint8((window >> (8 * k)) & 0xFF)
    return out

"""The drive's sampled servo loop with its converters, compiled with numba.

One call runs a block of samples; the loop is exact (quantisers and DAC
saturation inside the feedback) and sequential, as firmware is.
"""

from __future__ import annotations

import numba
import numpy as np

from .model import DriveModel


@numba.njit(cache=True)
def _run_block(ap, bp, cp, ac, bc, cc, dc, xp, xc, d_out, force, dac_offset, ref_offset,
               pes_lsb, pes_max, dac_lsb, dac_max, pes, u):  # pragma: no cover - compiled
    n_sat = 0
    n_p, n_c = xp.size, xc.size
    xp_new = np.empty(n_p)
    xc_new = np.empty(n_c)
    for k in range(d_out.size):
        y = 0.0
        for i in range(n_p):
            y += cp[i] * xp[i]
        e = d_out[k] - ref_offset[k] - y
        e = np.rint(e / pes_lsb) * pes_lsb  # PES ADC
        if e > pes_max:
            e = pes_max
        elif e < -pes_max:
            e = -pes_max
        uc = dc * e
        for i in range(n_c):
            uc += cc[i] * xc[i]
        v = np.rint((uc + dac_offset[k]) / dac_lsb) * dac_lsb  # DAC
        if v > dac_max:
            v, n_sat = dac_max, n_sat + 1
        elif v < -dac_max:
            v, n_sat = -dac_max, n_sat + 1
        for i in range(n_c):
            acc = bc[i] * e
            for j in range(n_c):
                acc += ac[i, j] * xc[j]
            xc_new[i] = acc
        w = v + force[k]
        for i in range(n_p):
            acc = bp[i] * w
            for j in range(n_p):
                acc += ap[i, j] * xp[j]
            xp_new[i] = acc
        xp[:] = xp_new
        xc[:] = xc_new
        pes[k] = e
        u[k] = v
    return n_sat


class ServoLoop:
    """State of the drive's loop: plant, controller and converters."""

    def __init__(self, model: DriveModel):
        p = model.preset
        f = np.ascontiguousarray
        g, c = model.plant_realisation, model.controller_realisation
        self._ap, self._bp = f(g.A, dtype=float), f(np.ravel(g.B), dtype=float)
        self._cp = f(np.ravel(g.C), dtype=float)
        self._ac, self._bc = f(c.A, dtype=float), f(np.ravel(c.B), dtype=float)
        self._cc, self._dc = f(np.ravel(c.C), dtype=float), float(np.asarray(c.D).ravel()[0])
        self.xp = np.zeros(self._ap.shape[0])
        self.xc = np.zeros(self._ac.shape[0])
        self.pes_lsb = p.pes_range_track / 2048
        self.pes_max = 2047 * self.pes_lsb
        self.dac_lsb = p.dac_full_scale / 2 ** (p.dac_bits - 1)
        self.dac_max = p.dac_full_scale
        self.saturations = 0

    def run(self, d_out: np.ndarray, force: np.ndarray, dac_offset: np.ndarray,
            ref_offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run ``len(d_out)`` samples; returns (PES [track], plant input [DAC units])."""
        n = d_out.size
        pes, u = np.empty(n), np.empty(n)
        self.saturations += _run_block(self._ap, self._bp, self._cp, self._ac, self._bc, self._cc,
                                       self._dc, self.xp, self.xc, d_out, force, dac_offset,
                                       ref_offset, self.pes_lsb, self.pes_max, self.dac_lsb,
                                       self.dac_max, pes, u)
        return pes, u

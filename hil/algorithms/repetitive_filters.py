"""The repetitive controller in its block structure: ``G_hat``, the internal model ``D`` and ``K_o`` as ring
buffers for the ``z^-N_k`` and short filters around them (``docs/arc.md``); multiplied-out transfer functions
are used only on frequency grids."""

from __future__ import annotations

import numpy as np

from hil.model.rational import sos_state_space

from .dsp import BlockStateSpace, Ring
from .repetitive import Plant, RepetitiveDesign


class PlantFilter:
    """``G_hat`` in the time domain: ring buffer for ``z^-delay`` and the rational part in sections.

    :meth:`output` gives the next ``n <= delay`` outputs from past inputs; :meth:`push` records inputs.
    """

    def __init__(self, plant: Plant, max_chunk: int):
        self.delay = plant.delay
        self.ring = Ring(plant.delay + max_chunk)
        self.sos = BlockStateSpace(*sos_state_space(plant.sos()), max_chunk)
        self._one = np.ones(1)

    def reset(self) -> None:
        self.ring.reset()
        self.sos.reset()

    def output(self, n: int) -> np.ndarray:
        return self.sos.step(self.ring.fir(self._one, self.delay, self.ring.count, n))

    def push(self, v: np.ndarray) -> None:
        self.ring.push(v)


class InternalModel:
    """``D = prod_k (1 - q_k z^-P_k)`` (13) as a cascade of ring buffers."""

    def __init__(self, design: RepetitiveDesign, max_chunk: int):
        self.stages = design.stages
        self.rings = [Ring(s.delay + s.q.size // 2 + max_chunk) for s in self.stages]

    def reset(self) -> None:
        for r in self.rings:
            r.reset()

    def step(self, x: np.ndarray) -> np.ndarray:
        n = len(x)
        for s, ring in zip(self.stages, self.rings, strict=True):
            start = ring.count
            ring.push(x)
            x = x - ring.fir(s.q, s.q_lag, start, n)
        return x


class RepetitiveFilter:
    """``K_o = kappa_o G+^-1`` in its block structure, following the recursion (18).

    ``kappa^(n) x = f_n x + kappa^(n-1) ((1 - G- f_n) x)``: stage ``n`` runs the loop
    of ``R_n`` (Fig. 4) on its input, ``r = x + (1 - gamma G-* G-) q z^-P r``, outputs
    ``f_n x = gamma G-* q z^-P r`` and passes ``(1 - G- f_n) x = D_n R_n x = r - q z^-P r``
    on to stage ``n - 1``. Blocks of at most :attr:`max_chunk` samples.
    """

    def __init__(self, design: RepetitiveDesign, max_chunk: int | None = None):
        self.stages = design.stages
        limit = min(s.t_lag for s in self.stages)
        self.max_chunk = limit if max_chunk is None else min(int(max_chunk), limit)
        self.rings = [Ring(s.history + self.max_chunk) for s in self.stages]
        self.g_plus_inv = BlockStateSpace(*sos_state_space(design.g_plus_inv), max_chunk or 1)

    def reset(self) -> None:
        self.g_plus_inv.reset()
        for r in self.rings:
            r.reset()

    def step(self, w: np.ndarray) -> np.ndarray:
        n = len(w)
        if n > self.max_chunk:
            raise ValueError(f"block of {n} samples, at most {self.max_chunk}")
        x = self.g_plus_inv.step(w)
        out = np.zeros(n)
        for s, ring in zip(reversed(self.stages), reversed(self.rings), strict=True):
            start = ring.count
            r = x + ring.fir(s.t, s.t_lag, start, n)  # R_k loop, past r only
            ring.push(r)
            out += ring.fir(s.a, s.a_lag, start, n)  # f_k x, eq. (14)
            x = r - ring.fir(s.q, s.q_lag, start, n)  # (1 - G- f_k) x, eq. (18)
        return out

"""Signal-processing pieces the methods share: rounding to the wire's resolution with noise shaping."""

from __future__ import annotations

import numpy as np

ShapingState = tuple[float, float, float, float]
SHAPING_START: ShapingState = (0.0, 0.0, 0.0, 0.0)


def noise_shaped_quantise(values: np.ndarray, lsb: float, state: ShapingState) -> tuple[np.ndarray, ShapingState]:
    """Round ``values`` to multiples of ``lsb`` with second-order error feedback, ``q = u + (1 - q^-1)^2 eps``.

    ``eps`` is a rounding error (``|eps| <= lsb/2``, so ``|q - u| <= 2 lsb``): the
    quantisation noise is moved to high frequency. Vectorised: with ``S`` the
    double cumulative sum of ``u / lsb``, ``q / lsb`` is the second difference of
    ``round(S)`` (then ``eps = round(S) - S``), the same sequence as the recursion
    ``w = u - 2 eps_{k-1} + eps_{k-2}``, ``q = round(w)``. ``state`` (start:
    :data:`SHAPING_START`) carries the sums and the last two rounded values, offset
    by the last one; the updated state is returned for the next block.
    """
    s1, s2, q1, q2 = state
    c1 = s1 + np.cumsum(np.asarray(values, dtype=float) / lsb)
    c2 = s2 + np.cumsum(c1)
    rounded = np.concatenate([[q2, q1], np.rint(c2)])
    q = (rounded[2:] - 2.0 * rounded[1:-1] + rounded[:-2]) * lsb
    last = rounded[-1]
    return q, (float(c1[-1]) if c1.size else s1, float(c2[-1] - last) if c2.size else s2,
               0.0, float(rounded[-2] - last))

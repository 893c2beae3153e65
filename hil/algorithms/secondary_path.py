"""Online secondary-path identification of MFX-LMS (Shahsavari et al. 2014, eqs. 14-17).

An ARX model of the plant from closed-loop data with the periodic part removed by ``1 - q^-N``,
estimated by RLS from a prior model's coefficients (``docs/mfxlms.md``).
"""

from __future__ import annotations

from typing import Any

import control
import numpy as np

from hil.core import ParameterError

from .dsp import BlockStateSpace
from .mfxlms_core import MAX_BLOCK


class SecondaryPathIdentifier:
    """ARX model of the plant from closed-loop data with the periodic part removed, eqs. (14)-(17).

    Regression of ``y_k = -pes_k`` on ``[y_{k-1} .. y_{k-n}, ubar_{k-1} .. ubar_{k-n}]``
    (15), ``ubar = C_F[pes] + u_dac`` the plant input, everything filtered by
    ``1 - q^-N`` (17). ``b_0`` of (14) is dropped: the ZOH plant is strictly
    proper and ``ubar_k`` carries C_F's feedthrough of the current noise, which
    would bias it. RLS (forgetting ``gamma``, ``P_0 = delta I``, initial
    estimate ``prior``) in information form: the weighted normal equations are
    accumulated per block and solved on demand, the same estimate as
    sample-by-sample RLS at a fraction of the cost.
    """

    def __init__(self, controller: control.StateSpace, sectors: int, prior: np.ndarray,
                 forgetting: float = 1.0, delta: float = 1e8, max_block: int = MAX_BLOCK):
        if not 0 < forgetting <= 1:
            raise ParameterError("id_forgetting", forgetting, "(0, 1]")
        if delta <= 0:
            raise ParameterError("id_delta", delta, "> 0")
        self._controller = BlockStateSpace.of(controller, max_block)
        self.sectors, self.order = sectors, len(prior) // 2
        self.forgetting = forgetting
        self.theta = np.asarray(prior, dtype=float).copy()
        self.info = np.eye(self.theta.size) / delta
        self.rhs = self.info @ self.theta
        self.reset_history()

    @staticmethod
    def prior_from_plant(plant: control.StateSpace, order: int) -> np.ndarray:
        """ARX coefficients ``[theta_y, theta_u]`` of a strictly proper plant, zero-padded to ``order``."""
        tf = control.ss2tf(plant)
        num, den = np.asarray(tf.num[0][0], float), np.asarray(tf.den[0][0], float)
        num, den = num / den[0], den / den[0]
        n = den.size - 1
        if order < n:
            raise ParameterError("id_order", order, f">= plant order {n}")
        theta_y, theta_u = np.zeros(order), np.zeros(order)
        theta_y[:n] = -den[1:]
        theta_u[n - num.size:n] = num  # coefficient of q^-i at index i - 1
        return np.concatenate([theta_y, theta_u])

    def reset_history(self) -> None:
        """Forget the signal history (after a gap in the samples)."""
        self._y, self._u = np.zeros(0), np.zeros(0)

    def update(self, pes: np.ndarray, u_dac: np.ndarray) -> None:
        """Accumulate one block (<= max_block samples): PES and the injection actually applied."""
        u_fb = self._controller.step(pes)
        n, big_n, b = self.order, self.sectors, len(pes)
        keep = big_n + n + b
        self._y = np.concatenate([self._y, -pes])[-keep:]
        self._u = np.concatenate([self._u, u_fb + u_dac])[-keep:]
        rows = min(b, self._y.size - big_n - n)
        if rows <= 0:
            return
        m = rows + n
        dy = self._y[-m:] - self._y[-m - big_n:-big_n]  # (1 - q^-N), eq. (17)
        du = self._u[-m:] - self._u[-m - big_n:-big_n]
        wy = np.lib.stride_tricks.sliding_window_view(dy, n + 1)[:, ::-1]
        wu = np.lib.stride_tricks.sliding_window_view(du, n + 1)[:, ::-1]
        reg = np.hstack([wy[:, 1:], wu[:, 1:]])
        w = self.forgetting ** np.arange(rows - 1, -1, -1)
        g = self.forgetting ** rows
        self.info = g * self.info + (reg.T * w) @ reg
        self.rhs = g * self.rhs + (reg.T * w) @ wy[:, 0]

    def solve(self) -> np.ndarray:
        """The current estimate ``theta_g``."""
        self.theta = np.linalg.solve(self.info, self.rhs)
        return self.theta

    def plant_response(self, z: np.ndarray) -> np.ndarray:
        """``G_hat(z) = B(z^-1) / A(z^-1)`` of the current estimate."""
        powers = np.asarray(z)[:, None] ** -np.arange(1, self.order + 1)
        return (powers @ self.theta[self.order:]) / (1.0 - powers @ self.theta[:self.order])

    def state(self) -> dict[str, Any]:
        return {"theta": self.theta.tolist(), "info": self.info.tolist(), "rhs": self.rhs.tolist()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.theta, self.info, self.rhs = (np.asarray(state[k], dtype=float)
                                           for k in ("theta", "info", "rhs"))

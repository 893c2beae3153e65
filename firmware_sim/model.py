"""Drive model: VCM plant, the drive's own servo controller, exact closed-loop truth.

Loop convention (one sample k)::

    y    = Cp xp                                   head position [track]
    pes  = Q_adc(d_out - ref_offset - y)           PES [track]
    u    = sat(Q_dac(C(pes) + dac_offset))         plant input [DAC units]
    xp  <- Ap xp + Bp (u + force)

so, linearised, ``pes = S (d_out - ref_offset) - R (dac_offset + force)`` with
``S = 1/(1 + G C)`` and ``R = G S``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from .preset import Mode, Preset

if TYPE_CHECKING:
    import control


@dataclass(frozen=True, eq=False)
class StateSpace:
    """A single-input single-output state-space system ``(A, B, C, D)``; ``dt`` is 0 in continuous time.

    numpy alone, so that the drive process never imports python-control; the products and the realisation
    below are python-control's own, operation for operation (``tests/test_drive.py`` checks them bit for bit).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float = 0.0

    @classmethod
    def of(cls, a: object, b: object, c: object, d: object, dt: float = 0.0) -> StateSpace:
        """From anything numpy reads as real matrices."""
        return cls(*(np.atleast_2d(np.asarray(m, dtype=float)) for m in (a, b, c, d)), float(dt))

    def parallel(self, other: StateSpace) -> StateSpace:
        """``self + other`` (python-control's ``parallel``)."""
        n1, n2 = self.A.shape[0], other.A.shape[0]
        a = np.zeros((n1 + n2, n1 + n2))
        a[:n1, :n1], a[n1:, n1:] = self.A, other.A
        return StateSpace(a, np.vstack([self.B, other.B]), np.hstack([self.C, other.C]), self.D + other.D,
                          self.dt)

    def then(self, other: StateSpace) -> StateSpace:
        """``other * self``: ``self`` first, then ``other`` (python-control's ``series(self, other)``)."""
        n1, n2 = self.A.shape[0], other.A.shape[0]
        a = np.zeros((n1 + n2, n1 + n2))
        a[:n1, :n1], a[n1:, :n1], a[n1:, n1:] = self.A, other.B @ self.C, other.A
        return StateSpace(a, np.vstack([self.B, other.B @ self.D]), np.hstack([other.D @ self.C, other.C]),
                          other.D @ self.D, self.dt)

    def response(self, z: np.ndarray) -> np.ndarray:
        """Frequency response at the points ``z`` (``e^{jwT}`` in discrete time)."""
        eye = np.eye(self.A.shape[0])
        return np.array([(self.C @ np.linalg.solve(zi * eye - self.A, self.B))[0, 0] + self.D[0, 0]
                         for zi in np.atleast_1d(z)])

    def to_control(self) -> control.StateSpace:
        """The same system as a ``control.StateSpace`` (python-control imported here, when asked)."""
        import control

        return control.ss(self.A, self.B, self.C, self.D, self.dt)


def controllable_form(num: np.ndarray, den: np.ndarray, dt: float) -> StateSpace:
    """Realisation of ``num / den`` (equal lengths) in scipy's ``tf2ss`` form, as python-control makes it."""
    if np.iscomplexobj(num) or np.iscomplexobj(den):  # np.poly of roots that are not exact conjugate pairs
        raise ValueError("controllable_form: polynomials with complex coefficients (roots not in conjugate pairs)")
    num, den = num / den[0], den / den[0]
    a = np.vstack([-den[None, 1:], np.eye(den.size - 2, den.size - 1)])
    return StateSpace(a, np.eye(den.size - 1, 1), (num[1:] - num[0] * den[1:])[None, :], np.array([[num[0]]]), dt)


def _zoh_with_delay(a: np.ndarray, b: np.ndarray, c: np.ndarray, ts: float,
                    delay: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of (a, b, c) with an input delay (modified z-transform).

    The integer part of ``delay / ts`` becomes a chain of delay states; the
    fraction splits the input matrix between u[k] and u[k-1].
    """
    n = a.shape[0]
    d_int, frac = divmod(delay / ts, 1.0)
    d_int = int(round(d_int)) if abs(frac - 1.0) > 1e-12 else int(d_int) + 1
    frac = 0.0 if abs(frac - 1.0) <= 1e-12 or frac < 1e-12 else frac
    tau = frac * ts

    def phi_gamma(t: float) -> tuple[np.ndarray, np.ndarray]:
        m = np.zeros((n + 1, n + 1))
        m[:n, :n], m[:n, n:] = a * t, b * t
        e = scipy.linalg.expm(m)
        return e[:n, :n], e[:n, n:]

    phi, _ = phi_gamma(ts)
    phi_a, gam_a = phi_gamma(ts - tau)
    _, gam_b = phi_gamma(tau)
    gamma0 = gam_a
    gamma1 = phi_a @ gam_b
    # delay chain: states w_1 = u[k-1], ..., w_m = u[k-m]
    m = d_int + (1 if frac > 0 else 0)
    if m == 0:
        return phi, gamma0, c
    big_a = np.zeros((n + m, n + m))
    big_b = np.zeros((n + m, 1))
    big_a[:n, :n] = phi
    if frac > 0:
        # x+ = phi x + gamma0 u[k-d] + gamma1 u[k-d-1]
        if d_int == 0:
            big_b[:n] = gamma0
        else:
            big_a[:n, n + d_int - 1:n + d_int] = gamma0
        big_a[:n, n + m - 1:n + m] = gamma1
    else:
        big_a[:n, n + m - 1:n + m] = gamma0
    big_b[n, 0] = 1.0
    for i in range(1, m):
        big_a[n + i, n + i - 1] = 1.0
    return big_a, big_b, np.hstack([c, np.zeros((1, m))])


def plant_continuous(gain: float, modes: tuple[Mode, ...], amplifier_hz: float) -> StateSpace:
    """Modal VCM: ``amp(s) * gain * sum g_i / (s^2 + 2 z_i w_i s + w_i^2)`` in state space."""
    blocks = []
    for m in modes:
        w = 2 * np.pi * m.freq_hz
        blocks.append(StateSpace.of([[0.0, 1.0], [-w * w, -2 * m.damping * w]], [[0.0], [gain * m.gain]],
                                    [[1.0, 0.0]], [[0.0]]))
    g = blocks[0]
    for blk in blocks[1:]:
        g = g.parallel(blk)
    if amplifier_hz > 0:
        wa = 2 * np.pi * amplifier_hz
        g = StateSpace.of([[-wa]], [[wa]], [[1.0]], [[0.0]]).then(g)
    return g


def controller_roots(p: Preset) -> tuple[np.ndarray, np.ndarray]:
    """Zeros and poles of the drive's controller in ``z``: lead-lag with integrator, optional low-pass and
    notches, by matched pole-zero mapping, padded with zeros at ``z = -1`` to be biproper (as Tustin would)."""
    ts = 1.0 / p.fs_hz
    wc = 2 * np.pi * p.crossover_hz
    zeros = [-wc / p.integrator_ratio, -wc / np.sqrt(p.lead_ratio)]
    poles = [0.0, -wc * np.sqrt(p.lead_ratio)]
    if p.lowpass_hz > 0:
        wl = 2 * np.pi * p.lowpass_hz
        poles += list(np.roots([1.0, 1.4 * wl, wl * wl]))
    for n in p.notches:
        wn = 2 * np.pi * n.freq_hz
        zeros += list(np.roots([1.0, 2 * n.depth * n.width * wn, wn * wn]))
        poles += list(np.roots([1.0, 2 * n.width * wn, wn * wn]))
    zd, pd = np.exp(np.array(zeros) * ts), np.exp(np.array(poles) * ts)
    return np.concatenate([zd, -np.ones(len(pd) - len(zd))]), pd


def _controller(p: Preset, plant_d: StateSpace) -> StateSpace:
    """:func:`controller_roots` with the gain that makes ``|G C| = 1`` at the crossover frequency."""
    zd, pd = controller_roots(p)
    num, den = 1.0 * np.poly(zd), np.poly(pd)
    ts = 1.0 / p.fs_hz
    z = np.exp(1j * (2 * np.pi * p.crossover_hz) * ts)  # as 1j * wc * ts
    loop = complex(plant_d.response(z)[0]) * complex(np.polyval(num, z) / np.polyval(den, z))
    return controllable_form(num, den * abs(loop), ts)


def varied_modes(p: Preset, plant_index: int) -> tuple[Mode, ...]:
    """Draw ``plant_index`` of the preset's uncertain plants (resonance frequencies ± pct).

    The rigid-body (first) mode is not varied; index 0 is the nominal plant.
    """
    if plant_index == 0 or p.plant_variation_pct == 0:
        return p.modes
    rng = np.random.default_rng([p.plant_variation_seed, plant_index])
    scale = 1 + p.plant_variation_pct / 100 * rng.uniform(-1, 1, len(p.modes) - 1)
    return (p.modes[0],) + tuple(replace(m, freq_hz=m.freq_hz * f) for m, f in zip(p.modes[1:], scale, strict=False))


@dataclass
class DriveModel:
    """One drive: discrete plant and controller, and its exact frequency responses.

    The loop is held in numpy (``*_realisation``); ``plant`` and ``controller`` are the same systems as
    python-control objects, made when first asked for (benches and tests; the drive process never asks).
    """

    preset: Preset
    plant_realisation: StateSpace  # DAC units -> track, ZOH with input delay
    controller_realisation: StateSpace  # PES [track] -> DAC units (the drive's C_F)

    @classmethod
    def from_preset(cls, preset: Preset, plant_index: int = 0) -> DriveModel:
        """Build the drive; ``plant_index`` > 0 picks one of the uncertain plants.

        The controller is always designed on the nominal plant, as a drive maker would.
        """
        ts = 1.0 / preset.fs_hz
        nominal = cls._discrete_plant(preset, preset.modes, ts)
        ctrl = _controller(preset, nominal)
        plant = nominal if plant_index == 0 else cls._discrete_plant(
            preset, varied_modes(preset, plant_index), ts)
        return cls(preset, plant, ctrl)

    @staticmethod
    def _discrete_plant(p: Preset, modes: tuple[Mode, ...], ts: float) -> StateSpace:
        gc = plant_continuous(p.plant_gain, modes, p.amplifier_hz)
        return StateSpace.of(*_zoh_with_delay(gc.A, gc.B, gc.C, ts, p.input_delay_s), 0.0, ts)

    @cached_property
    def plant(self) -> control.StateSpace:
        """G as a ``control.StateSpace``."""
        return self.plant_realisation.to_control()

    @cached_property
    def controller(self) -> control.StateSpace:
        """C_F as a ``control.StateSpace``."""
        return self.controller_realisation.to_control()

    @property
    def fs_hz(self) -> float:
        return self.preset.fs_hz

    def _z(self, freq_hz: np.ndarray) -> np.ndarray:
        return np.exp(2j * np.pi * np.atleast_1d(np.asarray(freq_hz, dtype=float)) / self.fs_hz)

    def plant_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """G(e^jw)."""
        return self.plant_realisation.response(self._z(freq_hz))

    def controller_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """C(e^jw)."""
        return self.controller_realisation.response(self._z(freq_hz))

    def sensitivity(self, freq_hz: np.ndarray) -> np.ndarray:
        """Exact S(e^jw) = 1 / (1 + G C): map from d_out (and -ref_offset) to PES."""
        return 1.0 / (1.0 + self.plant_response(freq_hz) * self.controller_response(freq_hz))

    def process_sensitivity(self, freq_hz: np.ndarray) -> np.ndarray:
        """Exact R(e^jw) = G / (1 + G C): map from -(dac_offset + force) to PES."""
        g = self.plant_response(freq_hz)
        return g / (1.0 + g * self.controller_response(freq_hz))

    def harmonics_hz(self) -> np.ndarray:
        """Rotation harmonics k fs / N for k = 1 .. floor(N/2)."""
        return np.arange(1, self.preset.sectors // 2 + 1) * self.preset.spin_hz

    def loop_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """Open loop G C (e^jw)."""
        return self.plant_response(freq_hz) * self.controller_response(freq_hz)

    def margins(self) -> tuple[float, float]:
        """Gain margin [dB] and phase margin [deg] of the drive's own loop.

        Computed by python-control on the frequency response (a dense grid up
        to Nyquist), not on polynomials, which lose precision at this order.
        """
        import control  # only ``--describe`` and the benches ask: the drive process never imports it

        f = np.geomspace(1.0, self.fs_hz / 2 * 0.9999, 6000)
        frd = control.frd(self.loop_response(f), 2 * np.pi * f)
        gm, pm, _, _, _, _ = control.stability_margins(frd)
        return (float(20 * np.log10(gm)) if np.isfinite(gm) else float("inf")), float(pm)

    def is_stable(self) -> bool:
        """Closed loop of plant and controller has all poles inside the unit circle."""
        loop = self.controller_realisation.then(self.plant_realisation)  # D = 0: the plant is strictly proper
        return bool(np.all(np.abs(np.linalg.eigvals(loop.A - loop.B @ loop.C)) < 1.0))

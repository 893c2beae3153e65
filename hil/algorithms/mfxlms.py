# Over 500 lines: one compensator (MfxLmsCompensator is ~500 of them: staging, step size, tables, persistence).
"""MFX-LMS adaptive repetitive control (Shahsavari, Keikha, Zhang, Horowitz, DSCC 2014), on Channel.DAC.

On Channel.REF (ours: where the DAC cannot carry the cancelling injection) the same algebra runs with
the secondary path ``S`` in place of ``R_bar`` (``pes = S (d - r)``); the identification is DAC's only.

The plug-in injects ``u_A = theta^T phi_k`` (5), ``phi_k`` the sin/cos of the selected rotation
harmonics scaled by ``alpha_i = 1/m_i`` (Remark 2); the update (6) is ``theta += mu psi_k ebar_k``
with the filtered regressor ``psi = R_bar[phi]`` (7)-(9) and the auxiliary error (10)
``ebar_k = e_k + R_bar[u_A]_k - theta^T psi_k``, which absorbs the look-ahead ``L`` (Remark 1).
Ours: the variable step size with its dead band (the paper's text of it is lost), per-harmonic step
weights, block updates with ``theta`` ramped over each block, noise-shaped rounding to the wire's
DAC step, and the divergence guards (:class:`PhaseGuard`, :class:`GrowthGuard`). Staged
activation (18); secondary-path identification (14)-(17), :class:`SecondaryPathIdentifier`.

The derivations, the choices and their measured reasons: ``docs/mfxlms.md``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import control
import numpy as np

from hil.core import Channel, DriveInfo, ParameterError

from .adaptive_filters import AdaptiveFilter, Lms, Nlms, Rls
from .base import Compensator, Injection
from .divergence import GrowthGuard, PhaseGuard
from .dsp import SHAPING_START, BlockStateSpace, noise_shaped_quantise
from .mfxlms_core import (
    ACC_N,
    ADAPTING,
    CLIPPED,
    MAX_BLOCK,
    MU,
    REV_ACC,
    SHAPING,
    V_COUNT,
    V_H,
    V_SUM,
    emit,
    phi_block,
    run_span,
    sub_block_length,
    variable_step_size,
)
from .secondary_path import SecondaryPathIdentifier

if TYPE_CHECKING:
    from hil.model.drive_model import DriveModelFile as DriveModel

ALGORITHMS = ("mfxlms", "lms", "nlms", "rls")
CORES = ("compiled", "numpy")
NLMS_EPS = 1e-12


def parse_harmonics(spec: str | list[int] | np.ndarray | None, sectors: int,
                    field: str = "harmonics") -> np.ndarray:
    """Harmonic numbers from ``"1-80,85,90-100"``, a list, or None (all, 1 .. N/2)."""
    nyquist = sectors // 2
    if spec is None:
        return np.arange(1, nyquist + 1)
    if isinstance(spec, str):
        values: list[int] = []
        try:
            for part in spec.replace(" ", "").split(","):
                lo, _, hi = part.partition("-")
                values += range(int(lo), int(hi or lo) + 1)
        except ValueError:
            raise ParameterError(field, spec, "'a-b,c,...' of integers") from None
    else:
        values = [int(v) for v in np.atleast_1d(spec)]
    k = np.asarray(values, dtype=int)
    if k.size == 0 or k.min() < 1 or k.max() > nyquist:
        raise ParameterError(field, spec, f"non-empty, harmonics in 1 .. N/2 = {nyquist}")
    if np.unique(k).size != k.size:
        raise ParameterError(field, spec, "no duplicated harmonics")
    return k


@dataclass(frozen=True)
class HarmonicGroup:
    """Harmonics adapted from ``start_revolution`` on (eq. 18)."""

    harmonics: str | tuple[int, ...]
    start_revolution: int = 0
    needs_identification: bool = False


def base_tables(sectors: int) -> tuple[np.ndarray, np.ndarray]:
    """``sin, cos(2 pi m / N)``, m = 0 .. N-1 (sin(pi) = 0: the sine at Nyquist vanishes)."""
    arg = 2 * np.pi * np.arange(sectors) / sectors
    sin = np.sin(arg)
    if sectors % 2 == 0:
        sin[sectors // 2] = 0.0
    return sin, np.cos(arg)


def regressor_table(harmonics: np.ndarray, sectors: int) -> np.ndarray:
    """``[sin(w_i n T) ..., cos(w_i n T) ...]`` for n = 0 .. N-1 (eq. 4 with alpha = 1), ``N x 2h``, from
    :func:`base_tables` (the compiled core's source too)."""
    sin, cos = base_tables(sectors)
    idx = (np.asarray(harmonics) * np.arange(sectors)[:, None]) % sectors
    return np.hstack([sin[idx], cos[idx]])


def harmonic_coefficients(harmonics: np.ndarray, sectors: int, response: np.ndarray, alpha: np.ndarray,
                          lookahead: int) -> np.ndarray:
    """The compiled core's per-harmonic maps (``mfxlms_core.COEF_ROWS``): ``T`` of psi (8)-(9), the
    scale of phi and the rotation by ``w_i L``; the sine at Nyquist is zero (``z``) as in the tables."""
    k = np.asarray(harmonics)
    z = (2 * k != sectors).astype(float)
    a = alpha[:k.size]
    sin, cos = base_tables(sectors)
    idx = (k * lookahead) % sectors
    return np.array([z * a * response.real, z * a * response.imag, a * response.real, z * a, a, cos[idx],
                     sin[idx]])


def filtered_regressor_table(harmonics: np.ndarray, sectors: int, response: np.ndarray,
                             basis: np.ndarray | None = None) -> np.ndarray:
    """Steady-state ``R_bar[basis]``: ``m_i sin/cos(w_i n T + delta_i)`` (8)-(9), ``N x 2h``.

    ``m sin(x + delta) = Re(R) sin x + Im(R) cos x`` (and cos alike), from
    ``basis`` (:func:`regressor_table`, computed if not given). Multiply by
    ``alpha`` (per column) for ``psi``.
    """
    k = np.asarray(harmonics)
    basis = regressor_table(k, sectors) if basis is None else basis
    sin, cos = basis[:, :k.size], basis[:, k.size:]
    re, im = np.real(response), np.imag(response)
    table = np.hstack([re * sin + im * cos, re * cos - im * sin])
    table[:, :k.size][:, 2 * k == sectors] = 0.0
    return table


def process_sensitivity_system(model: Any, channel: Channel = Channel.DAC) -> control.StateSpace:
    """The secondary path as a discrete state space: ``R = G/(1 + C_F G)`` (7) on DAC, ``S`` on REF; the
    fitted path of a drive model file, or (DAC) the closed loop of a model's plant and controller."""
    if hasattr(model, "fitted"):
        return model.fitted(channel).state_space()
    if channel is not Channel.DAC:
        raise ParameterError("model", "a plant and controller", "a drive model file on Channel.REF")
    return control.feedback(model.plant, model.controller)


def harmonic_response(model: Any, harmonics: np.ndarray, sectors: int, fs_hz: float,
                      channel: Channel = Channel.DAC) -> np.ndarray:
    """The secondary path at the harmonics (``R_bar`` on DAC, ``S`` on REF) from a drive model file, a
    DriveModel (DAC), a FrequencyResponse of that channel, a dict or an array."""
    k = np.asarray(harmonics)
    name = "R" if channel is Channel.DAC else "S"
    if hasattr(model, "fitted"):
        r = model.fitted(channel).response(k * fs_hz / sectors)
    elif hasattr(model, "process_sensitivity") and channel is Channel.DAC:
        r = model.process_sensitivity(k * fs_hz / sectors)
    elif hasattr(model, "harmonics") and hasattr(model, "values") or isinstance(model, dict):
        if getattr(model, "channel", channel) is not channel:
            raise ParameterError("model", f"a {Channel(model.channel).name}-channel response",
                                 f"{name}, measured on Channel.{channel.name}")
        pairs = (zip(model.harmonics, model.values, strict=True) if not isinstance(model, dict)
                 else model.items())
        table = {int(h): complex(v) for h, v in pairs}
        missing = [int(h) for h in k if int(h) not in table]
        if missing:
            raise ParameterError("model", f"no value at harmonics {missing[:5]}", f"{name} at every harmonic")
        r = np.array([table[int(h)] for h in k])
    elif hasattr(model, "process_sensitivity"):  # an emulator's model: its R only
        raise ParameterError("model", type(model).__name__, f"a drive model file on Channel.{channel.name}")
    else:
        r = np.asarray(model, dtype=complex)
        if r.shape != k.shape:
            raise ParameterError("model", f"array of shape {r.shape}", f"{name} at the {k.size} harmonics")
    if not np.all(np.isfinite(r)) or np.any(r == 0):
        raise ParameterError("model", f"zero or non-finite {name}", f"finite, non-zero {name} at every harmonic")
    return np.asarray(r, dtype=complex)


def model_uncertainty(model: DriveModel, harmonics: np.ndarray, spin_hz: float, pct: float) -> np.ndarray:
    """``eps_h = max |R_bar(s w_h) / R_bar(w_h) - 1|`` over ``s = 1 -/+ pct/100``, per harmonic.

    The change of the model's ``R`` when its frequency axis moves by ``pct``:
    a proxy, from the model alone, for the error a resonance detuned by ``pct``
    causes (large only near the model's resonances and notches).
    """
    f = np.asarray(harmonics) * spin_hz
    r = model.process_sensitivity(f)
    return np.max([np.abs(model.process_sensitivity(f * s) / r - 1) for s in (1 - pct / 100, 1 + pct / 100)],
                  axis=0)


def robust_step_weights(model: DriveModel, harmonics: np.ndarray, spin_hz: float, pct: float) -> np.ndarray:
    """Step weights ``min(1, 1/eps_h)`` (ours) from :func:`model_uncertainty`: slower where the model is unsure."""
    return np.minimum(1.0, 1.0 / np.maximum(model_uncertainty(model, harmonics, spin_hz, pct), 1e-12))


def auxiliary_error(pes: np.ndarray, r_u: np.ndarray, psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``ebar = e + R_bar[u_A] - psi^T theta`` (10), rows of ``psi`` per sample."""
    return pes + r_u - psi @ theta


def step_size_bound(psi_table: np.ndarray, block: int) -> float:
    """``2 / lambda_max`` of the Gram matrix of ``psi`` over ``block`` consecutive samples."""
    n = psi_table.shape[0]
    lam = max(np.linalg.eigvalsh(g @ g.T)[-1] for g in
              (np.take(psi_table, np.arange(s, s + block) % n, axis=0) for s in (0, 1)))
    return 2.0 / lam


@dataclass
class _Segment:
    """An emitted injection block; its theta goes linearly from ``theta0`` (excluded) to ``theta1``."""

    start: int
    theta0: np.ndarray
    theta1: np.ndarray
    values: np.ndarray

    @property
    def stop(self) -> int:
        return self.start + self.values.size

    def ramp(self, lo: int, hi: int) -> np.ndarray:
        """Weight of ``theta1 - theta0`` at samples ``[lo, hi)``."""
        return np.arange(lo - self.start + 1, hi - self.start + 1) / self.values.size


def _state_field(index: int, kind: type = float) -> property:
    """A scalar of the compensator's state array (``mfxlms_core.V_SUM`` ...), as an attribute of type ``kind``."""
    def get(self: MfxLmsCompensator) -> Any:
        return kind(self._state[index])

    def put(self: MfxLmsCompensator, value: Any) -> None:
        self._state[index] = value

    return property(get, put)


class MfxLmsCompensator(Compensator):
    """MFX-LMS plug-in adaptive repetitive controller, on Channel.DAC as the paper's (or on REF, with S as the
    secondary path; see the module docstring).

    Parameters
    ----------
    info, lookahead
        The drive and the look-ahead ``L`` (``base.Compensator``).
    model
        ``R_bar``: a ``DriveModel`` (its exact ``R``; its controller ``C_F`` and
        plant are needed for identification), or measured ``R`` at the
        harmonics (an object with ``.harmonics``/``.values``, a dict
        ``{harmonic: complex}``, or an array aligned with ``harmonics``).
    harmonics
        ``"1-190"``, a list, or None for 1 .. N/2 (no duplicates, <= N/2).
    groups
        Staged activation (18): ``HarmonicGroup``, ``(harmonics, start_revolution[,
        needs_identification])`` or dicts; harmonics outside every group start at 0.
    algorithm
        ``"mfxlms"`` (ours, variable step), ``"lms"`` (fixed step ``mu_ub``),
        ``"nlms"`` (normalised step ``mu_ub``), ``"rls"`` (eq. 20).
    mu_ub
        Step bound (> 0, below :func:`step_size_bound`); default an eighth of the bound.
    step_weights
        Per-harmonic factors on the step, in (0, 1] (LMS and NLMS; e.g.
        :func:`robust_step_weights`); default 1.
    rho, v_d, band
        Step-size law: ``rho > 0`` [1/track^2] (default ``mu_ub / (band v_d)``: full step above
        ``V^ub = (1 + band) v_d``), ``v_d >= 0`` [track^2], ``band > 0``.
    v_h_revolutions
        Revolutions of the moving window of ``V_h`` (integer >= 1, default 1).
    forgetting, delta
        RLS forgetting factor in (0, 1] and ``P_0 = delta I`` (> 0).
    update_block
        Sub-block length ``B`` of the block update, 1 .. 40 (default 40, one CAN FD batch).
    identification
        Run the secondary-path identification (needs a DriveModel).
    id_init_revolutions, id_probe, id_order, id_forgetting, id_delta, id_revolutions
        Initialisation period ``P`` [revolutions] (0: simultaneous adaptation
        from the start), probe amplitude [DAC units], ARX order (default: the
        model plant's), RLS forgetting and ``P_0``, and the revolutions after
        which identification stops (None: never).
    exact_filter
        ``R_bar[u_A]`` in (10) by exact filtering (default: whenever possible, i.e. a
        DriveModel without identification) or quasi-static (False).
    guard, guard_threshold
        Divergence guard on/off, and its t-statistic threshold (> 0).
    seed
        Seed of the probe sequence.
    noise_shaping
        Round the injection to the channel's step (``info.lsb``) with second-order error feedback
        (default); off, the link rounds it plainly.
    core
        ``"compiled"`` (:mod:`.mfxlms_core`, the default for LMS, NLMS and MFX-LMS) or
        ``"numpy"``, the reference it is tested against (the only one for RLS, whose
        ``O(h^2)`` update is its own cost). Same results to rounding, same snapshots.
    """

    channel = Channel.DAC
    name = "mfxlms"

    def __init__(self, info: DriveInfo, lookahead: int, model: Any,
                 harmonics: str | list[int] | None = None, groups: list | None = None,
                 algorithm: str = "mfxlms", mu_ub: float | None = None, rho: float | None = None,
                 step_weights: np.ndarray | None = None, v_d: float = 0.0, band: float = 1.0,
                 v_h_revolutions: int = 1,
                 forgetting: float = 1.0, delta: float = 1.0, update_block: int = MAX_BLOCK,
                 identification: bool = False, id_init_revolutions: int = 10, id_probe: float = 0.0,
                 id_order: int | None = None, id_forgetting: float = 1.0, id_delta: float = 1e8,
                 id_revolutions: int | None = None, exact_filter: bool | None = None, guard: bool = True,
                 guard_threshold: float = 3.0, seed: int = 0, noise_shaping: bool = True,
                 core: str | None = None, channel: str | Channel = Channel.DAC):
        super().__init__(info, lookahead)
        big_n = info.sectors
        try:
            self.channel = Channel[channel.upper()] if isinstance(channel, str) else Channel(channel)
        except (KeyError, ValueError):
            raise ParameterError("channel", channel, "DAC (the paper's plant input) | REF") from None
        self.harmonics = parse_harmonics(harmonics, big_n)
        h = self.harmonics.size
        if algorithm not in ALGORITHMS:
            raise ParameterError("algorithm", algorithm, " | ".join(ALGORITHMS))
        if not (isinstance(update_block, int) and 1 <= update_block <= MAX_BLOCK):
            raise ParameterError("update_block", update_block, f"integer 1 .. {MAX_BLOCK}")
        if not v_d >= 0:
            raise ParameterError("v_d", v_d, ">= 0 track^2")
        if not (isinstance(v_h_revolutions, int) and v_h_revolutions >= 1):
            raise ParameterError("v_h_revolutions", v_h_revolutions, "integer >= 1")
        self.v_h_revolutions = v_h_revolutions
        if guard_threshold <= 0:
            raise ParameterError("guard_threshold", guard_threshold, "> 0")
        if not 0 < forgetting <= 1:
            raise ParameterError("forgetting", forgetting, "(0, 1]")
        self.algorithm, self.update_block, self.v_d = algorithm, update_block, float(v_d)
        self.core = core or ("numpy" if algorithm == "rls" else "compiled")
        if self.core not in CORES or self.core == "compiled" and algorithm == "rls":
            raise ParameterError("core", core, " | ".join(CORES) + " (rls: numpy)")
        self._start, self._needs_id = self._parse_groups(groups)
        self._start_revolutions = frozenset(self._start.tolist())  # where the active set can change
        weights = np.ones(h) if step_weights is None else np.asarray(step_weights, dtype=float)
        if weights.shape != (h,) or not np.all((weights > 0) & (weights <= 1)):
            raise ParameterError("step_weights", f"shape {weights.shape}, range [{weights.min(initial=0):.3g}, "
                                 f"{weights.max(initial=0):.3g}]", f"{h} values in (0, 1], one per harmonic")
        self.step_weights = weights
        if np.any(self._needs_id) and not identification:
            raise ParameterError("groups", "needs_identification", "only with identification=True")

        self._freq = self.harmonics * info.fs_hz / big_n
        r_bar = harmonic_response(model, self.harmonics, big_n, info.fs_hz, self.channel)
        self.alpha = np.tile(1.0 / np.abs(r_bar), 2)  # Remark 2
        self._basis = regressor_table(self.harmonics, big_n)
        self._phi = self._basis * self.alpha
        self._bases = (self.harmonics.astype(np.int64), *base_tables(big_n))  # the compiled core's phi
        self._dft_weight = np.where(2 * self.harmonics == big_n, 1.0, 2.0) / big_n
        self._mask = np.zeros(2 * h)  # per column: active x step weight (_update_active)
        self._set_model(r_bar)

        psi_power = float(np.mean(np.sum(self._psi ** 2, axis=1)))
        self.step_scale = 1.0 / psi_power if algorithm == "nlms" else 1.0  # nlms: mu_ub is the normalised step
        self.mu_ub = 0.125 * self.step_bound / self.step_scale if mu_ub is None else float(mu_ub)
        if algorithm != "rls" and not 0 < self.mu_ub * self.step_scale < self.step_bound:
            raise ParameterError("mu_ub", mu_ub, f"(0, {self.step_bound / self.step_scale:.4g}) (2/lambda_max, "
                                 f"B = {update_block})")
        if not band > 0:
            raise ParameterError("band", band, "> 0 (V^ub = (1 + band) V^d)")
        if rho is None:
            rho = self.mu_ub / (band * self.v_d) if self.v_d > 0 else np.inf
        if not rho > 0:
            raise ParameterError("rho", rho, "> 0")
        self.rho = float(rho)
        self.filter: AdaptiveFilter = (Rls(2 * h, forgetting, delta) if algorithm == "rls" else
                                       Nlms(2 * h, self.mu_ub, NLMS_EPS) if algorithm == "nlms" else
                                       Lms(2 * h, self.mu_ub))

        self.identifier: SecondaryPathIdentifier | None = None
        if identification and self.channel is not Channel.DAC:
            raise ParameterError("identification", True, "only on Channel.DAC (it identifies R = G / (1 + C G))")
        if identification:
            if not (hasattr(model, "controller") and hasattr(model, "plant")):
                raise ParameterError("identification", True, "only with a DriveModel (C_F and G_bar)")
            if id_init_revolutions < 0:
                raise ParameterError("id_init_revolutions", id_init_revolutions, ">= 0")
            if id_probe < 0:
                raise ParameterError("id_probe", id_probe, ">= 0 DAC units")
            if id_revolutions is not None and id_revolutions < id_init_revolutions:
                raise ParameterError("id_revolutions", id_revolutions, f"None or >= {id_init_revolutions}")
            order = model.plant.nstates if id_order is None else int(id_order)
            prior = SecondaryPathIdentifier.prior_from_plant(model.plant, order)
            self.identifier = SecondaryPathIdentifier(model.controller, big_n, prior, id_forgetting, id_delta,
                                                      update_block)
            self._controller_response = model.controller_response(self._freq)
        self.id_init_revolutions, self.id_probe = int(id_init_revolutions), float(id_probe)
        self.id_revolutions = id_revolutions
        self._identified = self.identifier is None or self.id_init_revolutions == 0
        can_filter = (hasattr(model, "plant") or hasattr(model, "fitted")) and self.identifier is None
        if exact_filter and not can_filter:
            raise ParameterError("exact_filter", True, "only with a DriveModel and no identification")
        self._r_filter = (BlockStateSpace.of(process_sensitivity_system(model, self.channel), update_block)
                          if can_filter and exact_filter is not False else None)
        self._no_filter = (np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1, 1)), np.zeros((1, 1)), np.zeros(1))
        self._guard = PhaseGuard(h, guard_threshold) if guard else None
        self._rng = np.random.default_rng(seed)
        self._probe_bit = 1.0
        self._lsb = info.lsb(self.channel)
        self._limit = np.floor(info.full_scale(self.channel) / self._lsb) * self._lsb
        self.noise_shaping = bool(noise_shaping)
        self._reset_runtime()

    # -- the scalars the compiled core updates in place (one array, read and written by name here) ----
    _v_sum = _state_field(V_SUM)
    _v_count = _state_field(V_COUNT, int)
    _rev_acc = _state_field(REV_ACC)
    _acc_n = _state_field(ACC_N, int)
    v_h = _state_field(V_H)
    mu = _state_field(MU)
    adapting = _state_field(ADAPTING, bool)
    clipped = _state_field(CLIPPED, int)

    @property
    def _shaping(self) -> tuple[float, ...]:
        return tuple(self._state[SHAPING:].tolist())

    @_shaping.setter
    def _shaping(self, value: tuple[float, ...]) -> None:
        self._state[SHAPING:] = value

    # -- set-up helpers ---------------------------------------------------------------------------

    def _parse_groups(self, groups: list | None) -> tuple[np.ndarray, np.ndarray]:
        start = np.zeros(self.harmonics.size, dtype=int)
        needs = np.zeros(self.harmonics.size, dtype=bool)
        seen = np.zeros(self.harmonics.size, dtype=bool)
        for g in groups or []:
            g = (HarmonicGroup(**g) if isinstance(g, dict) else g if isinstance(g, HarmonicGroup)
                 else HarmonicGroup(*g))
            ks = parse_harmonics(g.harmonics if isinstance(g.harmonics, str) else list(g.harmonics),
                                 self.info.sectors, "groups.harmonics")
            where = np.isin(self.harmonics, ks)
            if where.sum() != ks.size or np.any(seen & where):
                raise ParameterError("groups.harmonics", g.harmonics, "selected harmonics, each in one group")
            if g.start_revolution < 0:
                raise ParameterError("groups.start_revolution", g.start_revolution, ">= 0")
            seen |= where
            start[where], needs[where] = g.start_revolution, g.needs_identification
        return start, needs

    def _set_model(self, r_bar: np.ndarray) -> None:
        self.r_bar = r_bar
        self._psi = filtered_regressor_table(self.harmonics, self.info.sectors, r_bar, self._basis) * self.alpha
        self._coef = harmonic_coefficients(self.harmonics, self.info.sectors, r_bar, self.alpha, self.lookahead)
        self.step_bound = step_size_bound(self._psi, self.update_block)
        self._params = None  # _core_params
        self._set_regressor()

    def _set_regressor(self) -> None:
        """The regressor of the update, weighted, and per row the error's divisor (NLMS; else 1)."""
        self._psi_reg = self._psi * self._mask
        self._norm = (NLMS_EPS + np.einsum("ij,ij->i", self._psi_reg, self._psi_reg)
                      if self.algorithm == "nlms" else np.ones(self.info.sectors))

    def _reset_runtime(self) -> None:
        n2 = 2 * self.harmonics.size
        self._k0: int | None = None
        self._next: int | None = None
        self._revolution = 0
        self._state = np.zeros(SHAPING + len(SHAPING_START))  # the scalars the compiled core updates in place
        self._segments: deque[_Segment] = deque()
        self._v_buf = np.zeros(self.v_h_revolutions * self.info.sectors)
        self._v_sum, self._v_count = 0.0, 0
        self._rev_acc = self._rev_power = 0.0  # sum of ebar^2 over the current revolution, mean of the last
        self.v_h, self.mu, self.adapting = 0.0, 0.0, True
        self._growth = GrowthGuard()
        self._e_rev, self._acc_u, self._acc_n = np.zeros(self.info.sectors), np.zeros(n2), 0
        self._forced = np.zeros(self.harmonics.size, dtype=bool)
        self._active = np.zeros(self.harmonics.size, dtype=bool)
        self._mask[:] = 0.0
        self._set_regressor()
        self._any_active = self._all_active = False
        self.fault = ""
        self.clipped = 0
        self.last_auxiliary_error = np.zeros(0)
        self._shaping = SHAPING_START
        self._theta_emitted = np.zeros(n2)
        slots = self.lookahead + MAX_BLOCK + 3  # >= the blocks alive: 1 sample or more each, over L + B
        self._ring = (np.zeros(slots, dtype=np.int64), np.zeros(slots, dtype=np.int64), np.zeros((slots, n2)),
                      np.zeros(self.lookahead + 2 * MAX_BLOCK), np.zeros(2, dtype=np.int64))

    @property
    def theta(self) -> np.ndarray:
        return self.filter.weights

    @property
    def identifying(self) -> bool:
        return self.identifier is not None and (self.id_revolutions is None
                                                or self._revolution < self.id_revolutions)

    def _update_active(self) -> None:
        active = self._forced | ((self._revolution >= self._start) & (~self._needs_id | self._identified))
        if np.array_equal(active, self._active):
            return
        if np.any(active & ~self._active):
            self.adapting = True  # a new group restarts the step-size law
        self._active = active
        weight = active * (1.0 if self.algorithm == "rls" else self.step_weights)  # RLS: weights ignored
        self._mask = np.tile(weight, 2)
        self._set_regressor()
        self._any_active, self._all_active = bool(active.any()), bool(np.all(weight == 1))

    def _engage(self, first_sample: int) -> None:
        self._k0 = self._next = first_sample
        self._shaping = SHAPING_START
        self._theta_emitted = self.filter.weights.copy()
        self._segments.clear()
        self._ring[4][:] = 0  # the compiled core's blocks
        if self._r_filter is not None:
            self._r_filter.x[:] = 0.0
        self._restart_statistics()
        self._update_active()

    def _restart_statistics(self) -> None:
        """After (re-)engaging or a gap in the samples: per-revolution statistics start again."""
        self._acc_u[:], self._acc_n, self._rev_acc = 0.0, 0, 0.0
        if self._guard:
            self._guard.reset()
        if self.identifier:
            self.identifier.reset_history()

    # -- the compensator interface ----------------------------------------------------------------

    def prime(self, first_sample: int) -> Injection:
        self._engage(first_sample)
        return self._emit(first_sample, self.lookahead)

    def process(self, first_sample: int, pes: np.ndarray) -> Injection:
        pes = np.asarray(pes, dtype=float)
        if self._k0 is None:
            self._engage(first_sample)
        elif first_sample != self._next:
            self._restart_statistics()
        run = self._run_compiled if self.core == "compiled" else self._run_numpy
        self.last_auxiliary_error, values = run(first_sample, pes)
        self._next = first_sample + pes.size
        return Injection(self.channel, first_sample + self.lookahead, values)

    def _sub_blocks(self, k: int, n: int) -> list[int]:
        """Sizes of the sub-blocks of ``n`` samples from ``k`` up to the next revolution end (inclusive)."""
        sizes: list[int] = []
        while n > 0:
            b = sub_block_length(k, self._k0, n, self.update_block, self.info.sectors)
            sizes.append(b)
            k, n = k + b, n - b
            if k % self.info.sectors == 0:
                break
        return sizes

    def _run_numpy(self, k: int, pes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference: ``(ebar, injection)`` of a call, sub-block by sub-block."""
        i, aux, values = 0, [np.zeros(0)], [np.zeros(0)]
        while i < pes.size:
            for b in self._sub_blocks(k, pes.size - i):
                aux.append(self._step(k, pes[i:i + b]))
                values.append(self._emit(k + self.lookahead, b).values)  # with the theta of this sub-block
                k, i = k + b, i + b
            if k % self.info.sectors == 0:
                self._end_of_revolution()
        return np.concatenate(aux), np.concatenate(values)

    def _run_compiled(self, k: int, pes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`.mfxlms_core.run_span` per span up to a revolution end; the identifier fed here."""
        n = pes.size
        aux, values, u_dac, probe = np.empty(n), np.empty(n), np.empty(n), np.zeros(n)
        f = self._r_filter.arrays() if self._r_filter is not None else self._no_filter
        i = 0
        while i < n:
            identifying = self.identifying
            sizes = self._sub_blocks(k, n - i) if identifying else []
            if sizes:  # drawn in the reference's order
                probe[i:i + sum(sizes)] = np.concatenate([self._probe(b) for b in sizes])
            m = run_span(k, self._k0, pes[i:], self.lookahead, self.update_block, *self._bases, self._coef,
                         self._mask, self._norm, self.filter.weights, self._theta_emitted, *self._ring,
                         self._r_filter is not None, *f, self._v_buf, self._e_rev, self._acc_u, self._state,
                         self._core_params(), self.frozen, self._any_active, self.algorithm == "mfxlms",
                         self.noise_shaping, probe[i:], aux[i:], values[i:], u_dac[i:])
            lo = i
            for b in sizes:
                self.identifier.update(pes[lo:lo + b], u_dac[lo:lo + b])
                lo += b
            i, k = i + m, k + m
            if k % self.info.sectors == 0:
                self._end_of_revolution()
        return aux, values

    def _core_params(self) -> np.ndarray:
        """``mfxlms_core.MU_UB`` ...: the step-size law's constants, the bound, the channel's step and limit
        (made again after the model changes)."""
        if self._params is None:
            self._params = np.array([self.mu_ub, self.rho, self.v_d, self.step_scale, self.step_bound, self._lsb,
                                     self._limit])
        return self._params

    def _step(self, k: int, e: np.ndarray) -> np.ndarray:
        """One sub-block (no revolution boundary inside): auxiliary error, V_h, update."""
        b, s = e.size, k % self.info.sectors
        psi = self._psi[s:s + b]
        r_u, u_dac = np.zeros(b), np.zeros(b)
        for seg in self._segments:
            if seg.start >= k + b:
                break
            lo, hi = max(seg.start, k), min(seg.stop, k + b)
            if lo < hi:
                ramp, step = seg.ramp(lo, hi), seg.theta1 - seg.theta0
                if self._r_filter is None:  # quasi-static R_bar[u_A]
                    both = psi[lo - k:hi - k] @ np.array([seg.theta0, step]).T
                    r_u[lo - k:hi - k] = both[:, 0] + ramp * both[:, 1]
                u_dac[lo - k:hi - k] = seg.values[lo - seg.start:hi - seg.start]
                self._acc_u += seg.theta0 * (hi - lo) + step * ramp.sum()
        while self._segments and self._segments[0].stop <= k + b:
            self._segments.popleft()
        if self._r_filter is not None:
            r_u = self._r_filter.step(u_dac)  # exact R_bar[u_A] of what was applied
        theta = self.filter.weights
        ebar = auxiliary_error(e, r_u, psi, theta)  # eq. (10)
        self._e_rev[s:s + b] = e
        self._acc_n += b
        w = k % self._v_buf.size  # sub-blocks end at revolution boundaries, so within the window
        power = float(ebar @ ebar)
        self._rev_acc += power
        self._v_sum += power - float(self._v_buf[w:w + b].sum())
        self._v_buf[w:w + b] = ebar * ebar
        self._v_count = min(self._v_count + b, self._v_buf.size)
        self.v_h = max(self._v_sum, 0.0) / self._v_count
        if self.identifying:
            self.identifier.update(e, u_dac)
        if not self.frozen:
            if self.algorithm == "mfxlms":
                self.mu, self.adapting = variable_step_size(self.v_h, self.adapting, self.mu_ub, self.rho,
                                                            self.v_d, self._v_count >= self._v_buf.size)
            else:
                self.mu = self.mu_ub
            if self.mu > 0 and self._any_active:
                reg = psi if self._all_active else self._psi_reg[s:s + b]
                mu = self.mu if self.mu * self.step_scale < self.step_bound else \
                    0.5 * self.step_bound / self.step_scale  # the bound moved with G_hat
                self.filter.update(reg, ebar, None if self.algorithm == "rls" else mu)  # eq. (6)
        return ebar

    def _end_of_revolution(self) -> None:
        identified = self.identifying  # this revolution was identified (before it is counted)
        self._revolution += 1
        self._v_sum = float(self._v_buf.sum())
        complete = self._acc_n == self.info.sectors
        self._rev_power, self._rev_acc = self._rev_acc / max(self._acc_n, 1), 0.0
        h = self.harmonics.size
        if complete and not self.frozen:
            e = np.fft.rfft(self._e_rev)[self.harmonics] * self._dft_weight  # PES harmonics of the revolution
            cu = self._acc_u * self.alpha / self.info.sectors
            u = cu[h:] - 1j * cu[:h]
            self._check(e, u)
        self._acc_u[:], self._acc_n = 0.0, 0
        newly_identified = False
        if identified:
            if self._revolution >= self.id_init_revolutions:
                newly_identified = not self._identified
                if newly_identified and self._guard:
                    self._guard.reset()
                self._identified = True
                self.identifier.solve()
                g = self.identifier.plant_response(np.exp(2j * np.pi * self._freq / self.info.fs_hz))
                self._set_model(g / (1 + self._controller_response * g))
        if newly_identified or self._revolution in self._start_revolutions:  # else the active set stays
            self._update_active()

    def _check(self, e: np.ndarray, u: np.ndarray) -> None:
        """The divergence guard; freezes the compensator on a fault."""
        if self._guard is None:
            return
        bad = self._guard.update(e, u, self.r_bar)
        if bad is not None:
            self.fault = f"phase mismatch > 90 deg at harmonic {self.harmonics[bad[0]]} (cos {bad[1]:.2f})"
        if not (self.adapting and self.mu > 0):
            self._growth.reset()
        elif (ratio := self._growth.update(self._rev_power)) is not None:  # this revolution's V_h alone
            self.fault = f"auxiliary error power rising, {ratio:.1f}x its minimum while adapting"
        if self.fault:
            self.frozen = True

    def _probe(self, n: int) -> np.ndarray:
        """The next ``n`` samples of the identification probe."""
        # binary sequence, differenced: energy at high frequency where G is small, none at DC
        bits = np.concatenate([[self._probe_bit], 2.0 * self._rng.integers(0, 2, n) - 1.0])
        self._probe_bit = bits[-1]
        return 0.5 * self.id_probe * np.diff(bits)

    def _emit(self, start: int, n: int) -> Injection:
        big_n = self.info.sectors
        probe = self._probe(n) if self.identifying and n else np.zeros(n)
        if self.core == "compiled":
            u = np.empty(n)
            emit(start, n, phi_block(start, n, *self._bases), self._coef, False, self.filter.weights,
                 self._theta_emitted, probe, self._core_params(), self.noise_shaping, self._state, *self._ring, u)
            return Injection(self.channel, start, u)
        s = start % big_n
        phi = self._phi[s:s + n] if s + n <= big_n else self._phi[np.arange(start, start + n) % big_n]
        theta0, theta = self._theta_emitted, self.filter.weights.copy()
        both = phi @ np.array([theta0, theta - theta0]).T
        u = both[:, 0] + np.arange(1, n + 1) / max(n, 1) * both[:, 1]  # eq. (5), L samples ahead, interpolated
        self._theta_emitted = theta
        u += probe
        limit = self._limit
        if self.noise_shaping and n:
            u, self._shaping = noise_shaped_quantise(u, self._lsb, self._shaping)
        if np.abs(u).max(initial=0.0) > limit:
            self.clipped += int(np.count_nonzero(np.abs(u) > limit))
            u = np.clip(u, -limit, limit)
        if n:
            self._segments.append(_Segment(start, theta0, theta, u))
        return Injection(self.channel, start, u)

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or restart) adaptation; restarting clears a guard fault."""
        super().freeze(frozen)
        if not frozen:
            self.fault = ""
            self._growth.reset()
            if self._guard:
                self._guard.reset()

    def plant_estimate(self) -> np.ndarray | None:
        """Identified ``G_hat`` at the harmonics (None without identification)."""
        if self.identifier is None:
            return None
        self.identifier.solve()
        return self.identifier.plant_response(np.exp(2j * np.pi * self._freq / self.info.fs_hz))

    def snapshot(self) -> dict[str, Any]:
        return {
            "version": 1, "algorithm": self.algorithm, "harmonics": self.harmonics.tolist(),
            "alpha": self.alpha.tolist(), "filter": self.filter.state(),
            "r_bar": [self.r_bar.real.tolist(), self.r_bar.imag.tolist()],
            "active": self._active.tolist(), "identified": bool(self._identified),
            "adapting": bool(self.adapting), "step_size": float(self.mu),
            "identifier": self.identifier.state() if self.identifier else None, "fault": self.fault,
        }

    def restore(self, state: dict[str, Any]) -> None:
        if state.get("algorithm") != self.algorithm or state.get("harmonics") != self.harmonics.tolist():
            raise ParameterError("state", "algorithm/harmonics", f"{self.algorithm} on the same harmonics")
        self.filter.set_state(state["filter"])
        ratio = np.asarray(state["alpha"]) / self.alpha  # keep the injection: alpha theta is physical
        self.filter.weights *= ratio
        if isinstance(self.filter, Rls):
            self.filter.p *= np.outer(ratio, ratio)
        self._set_model(np.asarray(state["r_bar"][0]) + 1j * np.asarray(state["r_bar"][1]))
        self._forced = np.asarray(state["active"], dtype=bool)
        self._identified = bool(state["identified"]) or self._identified
        self.adapting, self.mu = bool(state["adapting"]), float(state["step_size"])
        if self.identifier and state.get("identifier"):
            self.identifier.set_state(state["identifier"])
        self.fault = state.get("fault", "")
        self.frozen = self.frozen or bool(self.fault)
        self._update_active()

    def internals(self) -> dict[str, Any]:
        return {
            "step_size": float(np.trace(self.filter.p) / self.theta.size) if self.algorithm == "rls"
            else float(self.mu),
            "v_h": float(self.v_h), "theta_norm": float(np.linalg.norm(self.theta)),
            "active_harmonics": int(self._active.sum()), "identifying": int(self.identifying),
            "adapting": int(self.adapting), "revolution": int(self._revolution), "clipped": self.clipped,
            "fault": self.fault,
        }

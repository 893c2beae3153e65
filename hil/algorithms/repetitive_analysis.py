"""Analysis of a repetitive design (Pérez-Arancibia et al.): its output sensitivity, the residual of a detuned
disturbance, and the H2 floor of eq. (27) no stable causal controller can beat (``docs/arc.md``)."""

from __future__ import annotations

import numpy as np

from hil.core import ParameterError

from .repetitive import Plant, RepetitiveDesign


def output_sensitivity(design: RepetitiveDesign, freq_hz: np.ndarray, plant_response: np.ndarray | None = None,
                       q_response: np.ndarray | None = None) -> np.ndarray:
    """``zeta = 1/(1 - G v)`` of eq. (9) with ``v = -K/(1 - K G_hat)``, ``K = K_o + Q D`` (25).

    ``plant_response``: the true ``G`` at ``freq_hz`` (default ``G_hat``: then
    ``zeta_o = R_o D`` (10)); ``q_response``: ``Q(e^jw)`` (default ``Q = 0``).
    """
    th = design.plant.theta(np.atleast_1d(freq_hz))
    rd = design.r_o(th) * design.d(th)  # = 1 - K_o G_hat, eq. (20)
    if plant_response is None and q_response is None:
        return rd
    ghat = design.plant.response(freq_hz)
    g = ghat if plant_response is None else np.asarray(plant_response)
    k = design.k_o(th)
    one_minus_kghat = rd
    if q_response is not None:
        qd = np.asarray(q_response) * design.d(th)
        k = k + qd
        one_minus_kghat = rd - qd * ghat
    return one_minus_kghat / (one_minus_kghat + k * g)


def residual_attenuation(design: RepetitiveDesign, disturbance_hz: float | np.ndarray) -> np.ndarray:
    """``|zeta_o|`` (with ``G_hat = G``) at a disturbance frequency, e.g. 70 Hz against notches of 69.8507 Hz."""
    return np.abs(output_sensitivity(design, np.atleast_1d(np.asarray(disturbance_hz, dtype=float))))


def minimum_variance_floor(plant: Plant, spectrum, points: int = 1 << 16) -> float:
    """Infimum of ``E y^2``, ``y = (1 - G_hat K) w``, over every stable causal ``K`` (the H2 problem (27)).

    ``spectrum(freq_hz)``: the spectrum ``Phi(f) >= 0`` of the stationary ``w`` (``var w`` is its
    mean over ``[0, fs/2]``; white noise of variance ``s^2`` has ``Phi = s^2``). With the
    minimum-phase spectral factor ``W`` (``|W|^2 = Phi``, by the cepstrum) and
    ``G_hat = G_i G_o`` (inner ``G_i``: ``z^-delay`` and the all-pass factors of the zeros outside
    the unit circle), ``||W - G_hat K W||_2 = ||G_i^~ W - G_o K W||_2`` and the infimum is the
    energy of the anticausal part of ``G_i^~ W`` (zeros on the unit circle, like ``z = 1``, cost
    nothing in the infimum). Periodic components are not part of ``Phi``: they cost nothing either.
    """
    m = int(points)
    theta = 2 * np.pi * np.arange(m) / m
    f = np.abs(np.where(theta > np.pi, theta - 2 * np.pi, theta)) * plant.fs_hz / (2 * np.pi)
    phi = np.asarray(spectrum(np.maximum(f, 1e-9 * plant.fs_hz)), dtype=float)
    if phi.shape != f.shape or not np.all(np.isfinite(phi)) or np.min(phi) <= 0:
        raise ParameterError("spectrum", "values", "finite > 0 at every frequency")
    cep = np.fft.ifft(np.log(phi)).real
    fold = np.zeros(m)
    fold[0], fold[1:m // 2] = cep[0] / 2, cep[1:m // 2]
    w = np.exp(np.fft.fft(fold))  # minimum phase, |W|^2 = Phi
    x = np.exp(-1j * theta)
    inner = x ** plant.delay
    for z in plant.zeros[np.abs(plant.zeros) > 1 + 1e-9]:
        inner = inner * (x - 1 / np.conj(z)) / (1 - x / z)  # |.| = 1 on the circle, zero at z
    h = np.fft.ifft(w * np.conj(inner) / np.abs(inner) ** 2)
    return float(np.sum(np.abs(h[m // 2:]) ** 2))

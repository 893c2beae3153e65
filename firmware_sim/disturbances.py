"""Disturbances of an emulated drive, all seeded.

- written-in RRO at the PES, one value per sector, optionally switching profile
  (mid- to outer-diameter track) at a chosen revolution;
- non-synchronous periodic disturbances (sinusoids at the output or the input);
- NRRO: coloured windage force at the plant input, white sensor noise at the output.

Noise of revolution ``r`` is drawn from ``default_rng([seed, r])``: the same seed
gives bit-identical noise whatever else is switched off (the floor run).
"""

from __future__ import annotations

import numba
import numpy as np

from .preset import Preset, RroProfile


def rro_profile(profile: RroProfile, sectors: int) -> np.ndarray:
    """One revolution of RRO [track] from harmonic amplitudes with seeded phases."""
    rng = np.random.default_rng(profile.seed)
    first, last = profile.harmonics
    k = np.arange(first, last + 1)
    amp = profile.amplitude_track * (k / first) ** -profile.decay * (1 + profile.spread * rng.uniform(-1, 1, k.size))
    phase = rng.uniform(0, 2 * np.pi, k.size)
    spectrum = np.zeros(sectors // 2 + 1, dtype=complex)
    spectrum[k] = amp * np.exp(1j * phase)
    for h, a in profile.lines:
        spectrum[h] += a * np.exp(1j * rng.uniform(0, 2 * np.pi))
    # amplitude a at harmonic k <-> a cos(2 pi k n / N + phase)
    return np.fft.irfft(spectrum * sectors / 2, n=sectors)


@numba.njit(cache=True)
def _first_order(b0: float, a1: float, x: np.ndarray, z: float) -> tuple[np.ndarray, float]:  # pragma: no cover
    """``y[k] = b0 x[k] + a1 y[k-1]`` from the state ``z = a1 y[-1]``: scipy's ``lfilter([b0], [1, -a1])``
    in its own order of operations (direct form II transposed), so the numbers are the same to the bit."""
    y = np.empty(x.size)
    for k in range(x.size):
        y[k] = z + b0 * x[k]
        z = a1 * y[k]
    return y, z


class Disturbances:
    """Disturbance generator of one drive; ``block`` must be called in sample order."""

    def __init__(self, preset: Preset, seed: int, repeatable: bool = True, periodic: bool = True):
        self.preset, self.seed = preset, int(seed)
        self.repeatable, self.periodic_on = repeatable, periodic
        n = preset.sectors
        self._rro = [rro_profile(preset.rro, n)]
        if preset.rro_switch is not None:
            self._rro.append(rro_profile(preset.rro_switch, n))
        fs = preset.fs_hz
        a = np.exp(-2 * np.pi * preset.force_noise_hz / fs)
        self._colour = (float(np.sqrt(1 - a * a)), float(a))  # unit-variance first-order low-pass
        self._force_state = 0.0
        _first_order(0.0, 0.0, np.zeros(1), 0.0)  # compiled (or loaded from numba's cache) before the first block
        rng = np.random.default_rng([self.seed, 2**31])
        self._periodic_phase = rng.uniform(0, 2 * np.pi, len(preset.periodic))
        self._noise_rev = -1
        self._noise = (np.zeros(n), np.zeros(n))  # (d_out, force) of revolution _noise_rev
        self._next = 0

    def rro(self, revolution: int) -> np.ndarray:
        """True RRO per sector [track] during ``revolution`` (zeros when switched off)."""
        p = self.preset
        if not self.repeatable:
            return np.zeros(p.sectors)
        switched = p.rro_switch is not None and revolution >= p.rro_switch_revolution
        return self._rro[1 if switched else 0]

    def _revolution(self, revolution: int) -> tuple[np.ndarray, np.ndarray]:
        """Output disturbance and input force of a whole revolution (computed once, in order)."""
        if revolution != self._noise_rev:
            p = self.preset
            n = p.sectors
            rng = np.random.default_rng([self.seed, revolution])
            white = rng.standard_normal((2, n))
            force, self._force_state = _first_order(*self._colour, white[0] * p.force_noise, self._force_state)
            d_out = self.rro(revolution) + white[1] * p.sensor_noise_track
            if self.periodic_on:
                t = np.arange(revolution * n, (revolution + 1) * n) / p.fs_hz
                for per, ph in zip(p.periodic, self._periodic_phase, strict=False):
                    wave = per.amplitude * np.sin(2 * np.pi * per.freq_hz * t + ph)
                    if per.at == "output":
                        d_out = d_out + wave
                    else:
                        force = force + wave
            self._noise = (d_out, force)
            self._noise_rev = revolution
        return self._noise

    def block(self, first_sample: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Output disturbance [track] and input force [DAC units] for samples [first, first+n)."""
        if first_sample != self._next:
            raise ValueError(f"disturbance block at {first_sample}, expected {self._next} (sample order)")
        self._next = first_sample + n
        sectors = self.preset.sectors
        parts_d, parts_f = [], []
        k, end = first_sample, first_sample + n
        while k < end:
            rev, sector = divmod(k, sectors)
            take = min(end - k, sectors - sector)
            d_out, force = self._revolution(rev)
            parts_d.append(d_out[sector:sector + take])
            parts_f.append(force[sector:sector + take])
            k += take
        if len(parts_d) == 1:
            return parts_d[0].copy(), parts_f[0].copy()
        return np.concatenate(parts_d or [np.zeros(0)]), np.concatenate(parts_f or [np.zeros(0)])

"""Write random drive presets within the envelope of "drives nobody tuned for" (docs/benches.md).

    python tools/random_drives.py --count 4 --seed 7 --out /tmp/drives

Sample rates 8-60 kHz, 100-500 sectors, up to 16 modes (resonances placed up to above Nyquist), RRO flat
or decaying over up to sectors/2 harmonics (5-25 % of the track, 3-sigma, before the drive's loop), 0-2
non-synchronous lines, sensor noise from none to large, converters of 12-16 bits over ranges and injection
limits drawn too.
A draw is kept only when the drive's own loop is stable with at least 3 dB / 25 deg of margin (a drive a
servo engineer would ship); each kept preset's path is printed on stdout, its margins on stderr. Nothing
here is tuned to the compensator: the draws are uniform or log-uniform over the ranges above.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from firmware_sim.model import DriveModel
from firmware_sim.preset import PresetError, load_preset


def _modes(rng: np.random.Generator, fs: float) -> list[str]:
    rows = ["  { freq_hz = 0.0, damping = 0.0, gain = 1.0 },"]
    for f in np.sort(rng.uniform(0.25, 1.4, rng.integers(0, 16)) * fs / 2):
        gain = rng.choice([-1, 1]) * rng.uniform(0.01, 0.07)
        rows.append(f"  {{ freq_hz = {f:.1f}, damping = {rng.uniform(0.01, 0.04):.4f}, gain = {gain:.4f} }},")
    return rows


def _lines(rng: np.random.Generator, fs: float, spin: float) -> list[str]:
    rows = []
    for _ in range(rng.integers(0, 3)):
        f = rng.uniform(3 * spin, 0.3 * fs / 2)
        f += 0.37 * spin if abs(f / spin - round(f / spin)) < 0.05 else 0.0  # not a harmonic of the spin
        if rng.random() < 0.7:
            rows.append(f"  {{ freq_hz = {f:.2f}, amplitude = {rng.uniform(0.005, 0.05):.4f} }},")
        else:
            rows.append(f"  {{ freq_hz = {f:.2f}, amplitude = {rng.uniform(5e-5, 3e-4):.2e}, at = \"input\" }},")
    return rows


def draw(rng: np.random.Generator, name: str) -> str:
    """One preset's TOML text."""
    while True:
        sectors = int(rng.integers(100, 501))
        fs = float(np.exp(rng.uniform(np.log(8e3), np.log(60e3))))
        rpm = 60 * fs / sectors
        if 3600 <= rpm <= 15000:
            break
    fs = rpm * sectors / 60
    spin = rpm / 60
    modes = _modes(rng, fs)
    harmonics = int(rng.integers(max(1, sectors // 8), sectors // 2 + 1))
    decay = 0.0 if rng.random() < 0.3 else rng.uniform(0.3, 1.5)
    # per-harmonic amplitude for an RRO of 5-25 % of the track (3-sigma) at the drive's output, flat or decaying
    shape = np.arange(1, harmonics + 1) ** -decay
    amplitude = rng.uniform(0.05, 0.25) / 3 / np.sqrt(np.sum(shape ** 2) / 2)
    sensor = 0.0 if rng.random() < 0.2 else float(np.exp(rng.uniform(np.log(1e-3), np.log(0.03))))
    return "\n".join([
        f'name = "{name}"',
        f'description = "random drive: {rpm:.0f} rpm, {sectors} sectors ({fs / 1e3:.1f} kHz), '
        f'{len(modes) - 1} resonances"',
        "", "[drive]", f"rpm = {rpm:.3f}", f"sectors = {sectors}", "track_pitch_m = 1.0e-7",
        "", "[plant]", f"gain = {np.exp(rng.uniform(np.log(1e9), np.log(5e9))):.4e}",
        f"amplifier_hz = {0.0 if rng.random() < 0.5 else rng.uniform(0.3, 0.8) * fs:.1f}",
        f"input_delay_s = {rng.uniform(5e-6, 2e-5):.3e}", "modes = [", *modes, "]",
        "", "[controller]", f"crossover_hz = {fs / rng.uniform(18, 30):.1f}",
        f"lead_ratio = {rng.uniform(10, 16):.2f}", f"integrator_ratio = {rng.uniform(5, 8):.2f}",
        "", "[converters]", f"pes_range_track = {rng.uniform(1, 4):.2f}",
        f"dac_full_scale = {np.exp(rng.uniform(np.log(0.2), np.log(2))):.3f}",
        f"dac_bits = {int(rng.integers(12, 17))}", f"ref_range_track = {rng.uniform(0.5, 2):.2f}",
        f"injection_limit = {rng.uniform(0.25, 1):.2f}",
        "", "[disturbances]",
        f"rro = {{ harmonics = [1, {harmonics}], amplitude_track = {amplitude:.4g}, "
        f"decay = {decay:.3f}, spread = 0.3, seed = {int(rng.integers(1, 10000))} }}",
        "periodic = [", *_lines(rng, fs, spin), "]",
        f"force_noise = {rng.uniform(5e-5, 1e-4):.3e}", f"force_noise_hz = {rng.uniform(1500, 2500):.0f}",
        f"sensor_noise_track = {sensor:.4g}",
        "", "[variation]", f"resonance_pct = {rng.uniform(1, 3):.2f}", f"seed = {int(rng.integers(1, 10000))}", ""])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("random-drives"))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    kept = tries = 0
    while kept < args.count:
        tries += 1
        name = f"random-{args.seed}-{kept + 1}"
        path = args.out / f"{name}.toml"
        path.write_text(draw(rng, name))
        try:
            model = DriveModel.from_preset(load_preset(path))
            gm, pm = model.margins()
            ok = model.is_stable() and gm >= 3 and pm >= 25
        except PresetError as exc:
            print(f"draw {tries}: {exc}", file=sys.stderr)
            ok = False
        if not ok:
            continue
        kept += 1
        print(f"{path}: {gm:.2f} dB, {pm:.1f} deg (draw {tries})", file=sys.stderr)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The emulated drive: determinism, ground truth, RRO lines, clamping (independent computations cited)."""

import dataclasses
import time

import numpy as np
import pytest

from firmware_sim.drive import EmulatedDrive
from firmware_sim.model import DriveModel
from firmware_sim.preset import known_presets, load_preset
from hil.core import Channel


def test_same_seed_bit_identical_whatever_the_block_size(graham):
    a = EmulatedDrive(graham, seed=7).run(120 * 20)
    b_drive = EmulatedDrive(graham, seed=7)
    b = np.concatenate([b_drive.run(n) for n in [5] * 96 + [40] * 48])
    assert np.array_equal(a, b)
    assert not np.array_equal(a, EmulatedDrive(graham, seed=8).run(120 * 20))


def test_floor_run_differs_only_by_the_repeatable_part(graham):
    # same noise seed, RRO off: the difference is periodic in the revolution (linear loop; the two
    # quantisers inside the loop leave a residue of a few PES LSBs, 1 LSB = 0.98e-3 track)
    n = graham.sectors
    full = EmulatedDrive(graham, seed=3).run(n * 40).reshape(-1, n)[10:]
    floor = EmulatedDrive(graham, seed=3, repeatable=False).run(n * 40).reshape(-1, n)[10:]
    diff = full - floor
    assert np.std(diff - diff.mean(0)) < 4e-3  # measured 2.6e-3
    assert np.std(diff.mean(0)) > 0.025  # the RRO through S: 3 sigma = 9.6 % of track


def test_pes_spectrum_shows_the_rro_lines_through_s(graham):
    # steady-state repeatable PES at harmonic k equals S(e^jw_k) times the RRO's DFT (noise off)
    import dataclasses

    quiet = dataclasses.replace(graham, force_noise=0.0, sensor_noise_track=0.0)
    d = EmulatedDrive(quiet, seed=1)
    n = quiet.sectors
    pes = d.run(n * 30).reshape(-1, n)[-4:].mean(0)
    rro = d.truth(0)["rro_track"]
    k = np.arange(1, 60)
    measured = np.fft.rfft(pes)[k]
    expected = DriveModel.from_preset(quiet).sensitivity(k * quiet.spin_hz) * np.fft.rfft(rro)[k]
    big = np.abs(expected) > 0.02 * np.abs(expected).max()
    assert np.allclose(measured[big], expected[big], rtol=0.02, atol=n * 1e-3)


def test_injection_outside_the_dac_range_is_clamped_counted_flagged(graham):
    d = EmulatedDrive(graham, seed=1)
    lim = d.info.full_scale(Channel.DAC)
    inj = np.array([0.0, lim * 3, -lim * 2, np.nan, lim / 2])
    d.run(5, Channel.DAC, inj)
    assert d.counters.clamped == 3
    assert "clamped" in d.counters.flags


@pytest.mark.parametrize("channel", [Channel.DAC, Channel.REF])
def test_injection_moves_the_pes_by_the_exact_path_response(graham, channel):
    # DAC: pes = S d - R x; REF: pes = S (d - x) (hil.algorithms.base). With the same noise seed the PES
    # difference with and without x is -H x: its steady-state DFT lines equal -H(e^jw_k) X_k, H from the
    # model's closed-loop formulas (themselves checked against python-control below); the answer is
    # 100 PES LSBs in amplitude, the two quantisers leave a few
    n = graham.sectors
    k = np.array([3, 20, 45])
    t = np.arange(n * 40)
    path = DriveModel.from_preset(graham)
    h = (path.process_sensitivity if channel is Channel.DAC else path.sensitivity)(k * graham.spin_hz)
    amp = 0.1 / np.abs(h)  # each line answers 0.1 track (its DAC amplitude a few LSB at harmonic 3)
    x = amp @ np.cos(2 * np.pi * np.outer(k, t) / n + np.arange(k.size)[:, None])
    assert np.max(np.abs(x)) < EmulatedDrive(graham, seed=2).info.full_scale(channel)
    blocks = [5] * 96 + [40] * 48
    blocks.append(t.size - sum(blocks))
    driven = EmulatedDrive(graham, seed=2)
    starts = np.cumsum([0] + blocks[:-1])
    pes = np.concatenate([driven.run(b, channel, x[a:a + b]) for a, b in zip(starts, blocks, strict=True)])
    assert driven.counters.clamped == 0
    # deterministic with an injection too, whatever the block size
    assert np.array_equal(pes, EmulatedDrive(graham, seed=2).run(t.size, channel, x))
    diff = (pes - EmulatedDrive(graham, seed=2).run(t.size)).reshape(-1, n)[-8:].mean(0)
    lines = np.fft.rfft(diff)[k]
    expected = -h * np.fft.rfft(x[-n:])[k]
    assert np.abs(expected).min() > 90 * n / 2 * driven.info.pes_lsb_track
    np.testing.assert_allclose(lines, expected, rtol=0.02)  # measured 0.73 % (DAC), 0.89 % (REF)


def test_exact_sensitivity_matches_closed_loop_state_space(graham):
    # independent computation: python-control's feedback() of the same plant and controller
    import control

    m = DriveModel.from_preset(graham)
    cl = control.feedback(1, m.plant * m.controller)
    f = np.array([70.0, 630.0, 2100.0])
    z = np.exp(2j * np.pi * f / graham.fs_hz)
    ref = np.array([complex(control.evalfr(cl, zi)) for zi in z])
    assert np.allclose(m.sensitivity(f), ref, rtol=1e-8)
    r = m.process_sensitivity(f)
    assert np.allclose(r, m.plant_response(f) * m.sensitivity(f), rtol=1e-12)


def _python_control_drive(p, modes):
    """The drive's plant and controller built with python-control, as the emulator built them before it moved
    to numpy (same expressions): modal blocks in parallel, the amplifier in series, ``zpk`` of the controller's
    roots scaled to ``|G C| = 1`` at crossover on the nominal plant, realised by ``control.ss`` (``tf2ss``)."""
    import control

    from firmware_sim.model import _zoh_with_delay, controller_roots

    def discrete(modes):
        blocks = []
        for m in modes:
            w = 2 * np.pi * m.freq_hz
            blocks.append(control.ss([[0.0, 1.0], [-w * w, -2 * m.damping * w]], [[0.0], [p.plant_gain * m.gain]],
                                     [[1.0, 0.0]], [[0.0]]))
        g = control.parallel(*blocks)
        if p.amplifier_hz > 0:
            wa = 2 * np.pi * p.amplifier_hz
            g = control.series(control.ss([[-wa]], [[wa]], [[1.0]], [[0.0]]), g)
        a, b, c = _zoh_with_delay(np.asarray(g.A), np.asarray(g.B), np.asarray(g.C), ts, p.input_delay_s)
        return control.ss(a, b, c, 0.0, ts)

    ts = 1.0 / p.fs_hz
    cd = control.zpk(*controller_roots(p), 1.0, ts)
    z = np.exp(1j * (2 * np.pi * p.crossover_hz) * ts)
    nominal = discrete(p.modes)
    loop = complex(control.evalfr(nominal, z)) * complex(control.evalfr(cd, z))
    return discrete(modes), control.ss(cd / abs(loop))


def _variants():
    """Every preset, and graham2006 changed where no preset goes: a low-pass, no notch, one mode, no amplifier,
    an uncertain plant."""
    g = load_preset("graham2006")
    yield from ((name, load_preset(name), 0) for name in known_presets())
    yield "lowpass", dataclasses.replace(g, lowpass_hz=3000.0), 0
    yield "no-notch", dataclasses.replace(g, notches=()), 0
    yield "one-mode", dataclasses.replace(g, modes=g.modes[:1]), 0
    s = load_preset("shahsavari2014")
    yield "no-amplifier", dataclasses.replace(s, amplifier_hz=0.0), 0
    yield "uncertain-plant", s, 3


@pytest.mark.parametrize(("name", "preset", "plant_index"), list(_variants()), ids=[v[0] for v in _variants()])
def test_drive_loop_is_python_controls_to_the_bit(name, preset, plant_index):
    # the servo runs the numpy realisation; python-control's, made by its own operations, must be identical
    from firmware_sim.model import varied_modes

    m = DriveModel.from_preset(preset, plant_index)
    ref = _python_control_drive(preset, varied_modes(preset, plant_index))
    for ours, theirs in zip((m.plant_realisation, m.controller_realisation), ref, strict=True):
        for x, y in zip((ours.A, ours.B, ours.C, ours.D), (theirs.A, theirs.B, theirs.C, theirs.D), strict=True):
            np.testing.assert_array_equal(x, np.asarray(y))
    import control

    assert m.is_stable() == bool(np.all(np.abs(control.feedback(m.plant * m.controller).poles()) < 1.0))


def test_force_noise_colour_is_lfilters_to_the_bit():
    import scipy.signal

    from firmware_sim.disturbances import _first_order

    rng = np.random.default_rng(5)
    a = np.exp(-2 * np.pi * 700 / 8400)
    b0 = np.sqrt(1 - a * a)
    zi, z = np.zeros(1), 0.0
    for _ in range(5):  # block after block, the state carried over
        x = rng.standard_normal(333)
        ref, zi = scipy.signal.lfilter([b0], [1.0, -a], x, zi=zi)
        ours, z = _first_order(b0, a, x, z)
        np.testing.assert_array_equal(ours, ref)
        assert z == zi[0]


@pytest.mark.slow
def test_truth_cli_matches_the_model(graham):
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "firmware_sim.cli", "--preset", "graham2006", "--truth",
                          "--freq", "70,630"], capture_output=True, text=True, check=True).stdout
    t = json.loads(out)
    s = np.array(t["sensitivity"]["re"]) + 1j * np.array(t["sensitivity"]["im"])
    assert np.allclose(s, DriveModel.from_preset(graham).sensitivity([70.0, 630.0]), rtol=1e-12)
    assert len(t["rro_track"]) == graham.sectors
    assert np.allclose(t["rro_track"], EmulatedDrive(graham).truth(0)["rro_track"])


class _NullPort:
    def send(self, frames):
        pass

    def recv(self, timeout):
        return []


def _engaged_node(graham, lookahead=20):
    from firmware_sim.node import DriveNode
    from hil.protocol import codec

    node = DriveNode(EmulatedDrive(graham, seed=1), _NullPort())
    node._engage(codec.Engage(command=codec.Command.ENGAGE, channel=Channel.DAC, lookahead=lookahead))
    return node, codec


@pytest.mark.parametrize("seqs, placed, lost, rejected", [
    ([0, 1, 2, 3], [0, 1, 2, 3], 0, 0),
    ([0, 1, 3, 4], [0, 1, 3, 4], 1, 0),  # a real gap: batch 2 lost, the next follows the held one
    ([0, 1, 9, 3, 4], [0, 1, 2, 3, 4], 0, 1),  # a corrupted counter: the next follows the expected batch
    ([0, 1, 14, 2, 3], [0, 1, 2, 3], 0, 1),  # a stale / corrupted-backwards counter is rejected
])
def test_drive_places_injection_batches_by_counter_and_re_anchors(graham, seqs, placed, lost, rejected):
    node, codec = _engaged_node(graham)
    for s in seqs:
        node._injection(codec.InjectionBatch(channel=Channel.DAC, seq=s, counts=np.full(5, s, np.int16)), 0.0)
    assert sorted(node.inj) == placed[:len(node.inj)] and set(node.inj) <= set(placed)
    assert node.drive.counters.lost == lost and node.drive.counters.rejected == rejected
    # the revolution's DRIVE_STATUS tells the compensator that frames were rejected (flag bit 5)
    assert (codec.StatusFlags.REJECTED in node.status().flags) == (rejected > 0)
    if 9 in seqs:  # the corrupted batch's samples are used where they belong
        assert node.inj[2][0][0] == 9 * node.drive.info.dac_lsb


@pytest.mark.parametrize("sectors", [120, 123, 153])  # the batch (5) divides 120 only
def test_sync_and_status_once_a_revolution_whether_or_not_the_batch_divides_the_sectors(graham, sectors):
    """DRIVE_SYNC before the batch in which each revolution starts (its first sample's index), DRIVE_STATUS
    after the batch in which each one ends: once a revolution (protocol.md). Before, a drive of 153 sectors
    sent them only where a batch boundary met a revolution's, every lcm(5, 153) / 153 = 5 revolutions
    (every 40 with the FD layout's 40-sample batches), and the compensator faulted the link."""
    from firmware_sim.node import DriveNode
    from hil.protocol import codec

    node = DriveNode(EmulatedDrive(dataclasses.replace(graham, sectors=sectors), seed=1), _NullPort(), fd=False)
    b, batches = node.batch, 400
    for _ in range(batches):
        node.step(1)
    frames = [codec.decode(arb, data) for arb, data in node.outbox]
    syncs = [f for f in frames if isinstance(f, codec.DriveSync)]
    statuses = [f for f in frames if isinstance(f, codec.DriveStatus)]
    samples = b * batches
    assert [s.revolution for s in syncs] == list(range(-(-samples // sectors)))  # revolutions started
    assert all(s.sample_index % b == 0 and s.sample_index <= s.revolution * sectors < s.sample_index + b
               for s in syncs)
    assert len(statuses) == samples // sectors  # revolutions ended


def test_injection_frames_that_arrive_together_are_placed_as_one_by_one(graham):
    """The drive's shortcut for a run of injection frames (``DriveNode._injection_run``) against each frame
    through ``_injection`` (the reference): the same batches at the same places, arrival times and counters,
    over a stream with 3 % each of loss, repeats, corrupted counters and malformed frames, in reads of 1-30."""
    import random

    rng = random.Random(5)
    one, runs = _engaged_node(graham, lookahead=40), _engaged_node(graham, lookahead=40)
    codec = one[1]
    frames = []
    for i in range(3000):
        arb, data = codec.injection_frames(Channel.DAC, i % 16, np.full(5, i % 2000, np.int16))[0]
        fault = rng.random()
        if fault < 0.03:
            continue  # lost
        if fault < 0.06:
            frames.append((arb, data))  # repeated
        if fault < 0.09:
            arb, data = codec.injection_frames(Channel.DAC, rng.randrange(16), np.full(5, i % 2000, np.int16))[0]
        if fault < 0.12:  # short, or sample 0 (bits 4-15) at the reserved count 0x800
            reserved = (int.from_bytes(data, "little") & ~(0xFFF << 4) | 0x800 << 4).to_bytes(8, "little")
            frames.append((arb, data[:5] if fault < 0.105 else reserved))
        frames.append((arb, data))
    one_by_one = []  # the batches the run node took one by one: the shortcut must have taken the rest
    runs[0]._injection = lambda msg, t, place=runs[0]._injection: one_by_one.append(msg) or place(msg, t)
    i = 0
    while i < len(frames):
        n, t = rng.randint(1, 30), float(i)
        runs[0]._handle([(arb, data, t) for arb, data in frames[i:i + n]])
        for arb, data in frames[i:i + n]:
            try:
                one[0]._injection(codec.decode(arb, data), t)
            except codec.FrameError:
                one[0]._reject()
        i += n
    got, ref = runs[0], one[0]
    assert sorted(got.inj) == sorted(ref.inj) and len(ref.inj) > 2000
    assert all(np.array_equal(got.inj[k][0], ref.inj[k][0]) and got.inj[k][1] == ref.inj[k][1] for k in ref.inj)
    assert (got.rx_batch, got.drive.counters.lost, got.drive.counters.rejected) == (
        ref.rx_batch, ref.drive.counters.lost, ref.drive.counters.rejected)
    assert ref.drive.counters.rejected > 100 and ref.drive.counters.lost > 10
    assert len(one_by_one) < 0.7 * len(frames)  # the shortcut took the rest (measured: 43 % of the frames)
    assert sum(len(d) == 8 and int.from_bytes(d, "little") >> 4 & 0xFFF == 0x800 for _, d in frames) > 10


def test_bus_port_gives_what_one_read_drained_one_arrival_time():
    """The drive's python-can port (SocketCAN where the kernel has it; python-can's in-process virtual bus
    here): data frames in order, each with the time the read ended (so a run of them is placed at once, and
    none looks earlier than it arrived); error and remote frames are counted as malformed."""
    import can

    from firmware_sim.ports import BusPort

    with can.Bus(interface="virtual", channel="hil-test-busport") as sender:
        port = BusPort(can.Bus(interface="virtual", channel="hil-test-busport"))
        try:
            before = time.perf_counter()
            for i in range(5):
                sender.send(can.Message(arbitration_id=0x110, data=bytes([i] * 8), is_extended_id=False))
            sender.send(can.Message(arbitration_id=0x110, is_error_frame=True, is_extended_id=False))
            sender.send(can.Message(arbitration_id=0x110, is_remote_frame=True, is_extended_id=False))
            got = port.recv(1.0)
        finally:
            port.close()
    assert [(i, d) for i, d, _ in got] == [(0x110, bytes([k] * 8)) for k in range(5)]
    assert len({t for _, _, t in got}) == 1 and got[0][2] >= before
    assert port.malformed == 2


@pytest.mark.parametrize("busy_poll", [False, True])
def test_a_busy_polling_drive_reads_without_waiting(graham, busy_poll):
    """Real time, before its next deadline: the drive waits on its port for frames (up to 10 ms), or with
    ``busy_poll`` reads it at once and comes back (the caller's loop spins)."""
    from firmware_sim.node import DriveNode

    class Port(_NullPort):
        timeouts = []

        def recv(self, timeout):
            self.timeouts.append(timeout)
            return []

    port = Port()
    node = DriveNode(EmulatedDrive(graham, seed=1), port, mode="realtime", busy_poll=busy_poll)
    node.t0, node.s0 = time.perf_counter() + 10.0, node.drive.sample  # the next deadline 10 s away
    node._realtime()
    assert port.timeouts == ([0.0] if busy_poll else [0.01])
    assert node.drive.sample == 0  # nothing computed before its time

"""Two processes over a CAN link: the drive (firmware-sim) and the compensator side (python-can)."""

import os
import socket
from urllib.parse import urlparse

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.drive import EmulatedDrive
from hil.algorithms.base import Compensator, Injection, ZeroInjection
from hil.bench.harness import drive_process, readline, realtime_extra
from hil.core import Channel
from hil.protocol import codec
from hil.protocol.link import Link, bus_config
from hil.runtime.counters import LoopCounters
from hil.runtime.loop import CompensatorLoop


def _run(loop, comp, samples):
    loop.engage(comp, ramp_in=False)
    got = []
    loop.run(lambda k, p: got.append((k, p)) or sum(x.size for _, x in got) >= samples, seconds=120)
    loop.disengage()
    return got


@pytest.mark.slow
def test_lockstep_1000_revolutions_zero_lost_and_same_pes_as_in_process(graham):
    n = graham.sectors
    with drive_process("graham2006", seed=5) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=5 * n)
            got = _run(loop, ZeroInjection(loop.info, loop.lookahead), 1000 * n)
            status = dict(loop.counters.drive_status)
    first = got[0][0]
    pes = np.concatenate([p for _, p in got])[: 1000 * n]
    assert first == 0 and all(k2 == k1 + p.size for (k1, p), (k2, _) in zip(got, got[1:], strict=False))
    assert loop.counters.pes_lost == 0 and status["drive_lost"] == 0 and status["drive_late"] == 0
    # independent computation: the same drive run in this process with the same seed
    ref = EmulatedDrive(graham, seed=5).run(1000 * n)
    assert np.allclose(pes, ref, atol=0.5 * loop.info.pes_lsb_track)


@pytest.mark.slow
def test_can_fd_preset_over_the_link_lockstep_40_sample_batches_same_pes():
    # untuned-a (12 kHz, 100 sectors) needs CAN FD (classic would load the bus past 60 %): 40-sample frames
    from firmware_sim.preset import load_preset

    preset = load_preset("untuned-a")
    n = preset.sectors
    with drive_process("untuned-a", seed=4) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=n)
            assert loop.fd and loop.batch == 40
            got = _run(loop, ZeroInjection(loop.info, loop.lookahead), 300 * n)
    pes = np.concatenate([p for _, p in got])[: 300 * n]
    assert got[0][0] == 0 and loop.counters.pes_lost == 0
    assert loop.counters.drive_status["drive_lost"] == 0 and loop.counters.drive_status["drive_late"] == 0
    ref = EmulatedDrive(preset, seed=4).run(300 * n)  # independent: the same drive in this process
    assert np.allclose(pes, ref, atol=0.5 * loop.info.pes_lsb_track)


@pytest.mark.slow
def test_injection_in_effect_from_after_the_ramp_and_a_switch(graham):
    """``in_effect_from``: the service's statistics count a compensator's revolutions only from there."""
    n = graham.sectors
    with drive_process("graham2006", seed=5) as (_, url), Link.open(url) as link:
        loop = CompensatorLoop(link, lookahead=n)
        blocks = []
        loop.on_injection = lambda k, channel, values: blocks.append((k, k + values.size))
        start = loop.engage(ZeroInjection(loop.info, n), ramp_in=True)
        assert (loop.in_effect_from, loop.in_effect_until) == (start, start)  # the prime went out at gain 0: none
        loop.run(lambda k, p: k + p.size >= start + 3 * n, seconds=60)
        # then the ramp, 1/n a sample for one revolution (n + 1 samples when the sum of n steps rounds below 1):
        # from the end of the block that reached gain 1
        ends = [end for sample in (start + 2 * n - 1, start + 2 * n) for first, end in blocks if first <= sample < end]
        assert loop.in_effect_from in ends, (loop.in_effect_from, blocks[:12])
        assert loop.in_effect_until is None
        loop.ramp.target = 0.0  # a ramp out (as for a stop): the stretch ends at its first sample, kept
        ramped_at, whole_from = start + loop.sent, loop.in_effect_from
        loop.run(lambda k, p: k + p.size >= start + 4 * n, seconds=60)
        assert loop.in_effect_until == ramped_at and loop.in_effect_from == whole_from
        loop.switch(ZeroInjection(loop.info, n))
        assert (loop.in_effect_from, loop.in_effect_until) == (start + loop.sent, None)  # another: its first sample
        loop.disengage()


class _Square(Compensator):
    """A large square wave on the DAC channel, for the clamp path."""

    def process(self, first_sample, pes):
        v = np.where((np.arange(pes.size) // 10) % 2, 1.0, -1.0) * 10 * self.info.dac_full_scale
        return Injection(Channel.DAC, first_sample + self.lookahead, v)

    def snapshot(self):
        return {}

    def restore(self, state):
        pass


@pytest.mark.slow
def test_out_of_range_injection_never_reaches_the_drive_and_is_counted():
    with drive_process("graham2006", seed=1) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=120)
            _run(loop, _Square(loop.info, loop.lookahead), 20 * 120)
    assert loop.counters.clamped > 0  # the compensator's safety limits cut it
    assert loop.counters.drive_status.get("drive_clamped", 0) == 0  # the drive never saw it
    # the loop's time split: every PES sample handed to the method is counted, each stage of its block timed,
    # and every block's turnaround (the drive's send stamp to our send) recorded and ordered
    counters = loop.counters.to_dict()
    assert loop.counters.computed_samples >= 20 * 120 - loop.lookahead
    for stage in ("receive_cpu", "place", "compute", "output", "send"):
        assert counters[f"{stage}_us_per_sample"] > 0, stage
    assert loop.counters.turnaround.count >= (20 * 120 - loop.lookahead) // (loop.lookahead * 4)
    assert 0 < counters["turnaround_us_p50"] <= counters["turnaround_us_p99"] <= counters["turnaround_us_max"]


@pytest.mark.slow
def test_malformed_frames_are_counted_and_rejected_by_the_drive():
    with drive_process("graham2006", seed=1) as (proc, url):
        address = urlparse(url)
        host, port = address.hostname, address.port
        s = socket.create_connection((host, int(port)))
        s.recv(64)
        s.sendall(b"< open can0 >")
        s.recv(64)
        s.sendall(b"< rawmode >")
        s.recv(64)
        # unknown id, wrong length, garbage, then a valid info request
        s.sendall(b"< send 7FF 1 0 >< send 1A0 3 1 2 3 >< nonsense >< send 1A0 1 FF >")
        s.settimeout(3.0)
        data = b""
        while data.count(b"< frame 1A1") < 11:
            data += s.recv(4096)
        s.close()
        assert proc.poll() is None  # still serving
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=120)
            flags = []  # DRIVE_STATUS flags as each PES batch arrives: the drive counted the three bad frames
            loop.engage(ZeroInjection(loop.info, loop.lookahead), ramp_in=False)
            loop.run(lambda k, p: flags.append(loop.counters.drive_status.get("drive_flags")) or k >= 4 * 120,
                     seconds=60)
            loop.disengage()
    assert loop.info.preset == "graham2006"  # the valid request after the bad frames was answered
    seen = [f for f in flags if f is not None]
    rejected = int(codec.StatusFlags.REJECTED)
    # the first revolution's status carries the rejections; the flag clears once reported (none since)
    assert seen and seen[0] & rejected, flags
    assert not seen[-1] & rejected, flags


def test_decoder_rejects_without_crashing():
    with pytest.raises(codec.FrameError):
        codec.decode(0x100, b"\x00" * 3)
    with pytest.raises(codec.FrameError):
        codec.decode(0x7FF, b"")


def test_bus_config_follows_python_can_conventions(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "socketcand")
    monkeypatch.setenv("CAN_CHANNEL", "can0")
    cfg = bus_config(host="127.0.0.1", port=1)
    assert cfg["interface"] == "socketcand" and cfg["channel"] == "can0"
    assert bus_config("socketcan://vcan0")["channel"] == "vcan0"
    with pytest.raises(ValueError, match="allowed socketcand"):
        bus_config("udp://x")


def test_tcp_tune_is_on_unless_the_link_url_turns_it_off():
    """python-can's ``tcp_tune`` (TCP_NODELAY and QUICKACK) by default; ``?tcp_tune=0`` (what a lockstep
    firmware-sim prints) off; any other value or option refused, naming it."""
    assert bus_config("socketcand://127.0.0.1:5")["tcp_tune"] is True
    cfg = bus_config("socketcand://127.0.0.1:5/can1?tcp_tune=0")
    assert [cfg[k] for k in ("interface", "host", "port", "channel", "tcp_tune")] == [
        "socketcand", "127.0.0.1", 5, "can1", False]
    for bad, named in (("?tcp_tune=2", "tcp_tune='2'"), ("?tcp_tune=0&tcp_tune=1", "tcp_tune='0,1'"),
                       ("?nodelay=1", "nodelay")):
        with pytest.raises(ValueError, match=named):
            bus_config("socketcand://127.0.0.1:5" + bad)
    with pytest.raises(ValueError, match="tcp_tune"):
        bus_config("socketcan://vcan0?tcp_tune=0")


def _has_vcan() -> bool:
    return os.path.exists("/sys/class/net/vcan0") and hasattr(socket, "AF_CAN")


@pytest.mark.vcan
@pytest.mark.skipif(not _has_vcan(), reason="no SocketCAN vcan0 here (kernel without CONFIG_CAN; "
                                            "tools/vcan-up.sh brings it up where the kernel allows)")
@pytest.mark.slow
def test_lockstep_over_vcan(graham):
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "firmware_sim.cli", "--preset", "graham2006",
                             "--link", "socketcan://vcan0", "--seconds", "60"], stdout=subprocess.PIPE, text=True)
    try:
        readline(proc, timeout=120)
        with Link.open("socketcan://vcan0") as link:
            loop = CompensatorLoop(link, lookahead=120)
            got = _run(loop, ZeroInjection(loop.info, loop.lookahead), 100 * 120)
        assert loop.counters.pes_lost == 0 and len(got) > 0
    finally:
        proc.terminate()
        proc.wait(5)


def test_socketcand_partial_read_warnings_are_quiet_and_others_pass(caplog):
    import logging

    from hil.protocol import link as link_module

    logger = logging.getLogger("can.interfaces.socketcand.socketcand")
    flt = link_module._PartialReads()
    logger.addFilter(flt)
    try:
        with caplog.at_level(logging.WARNING, logger=logger.name):
            logger.warning("Got incomplete message => waiting for more data")
            logger.warning("Incomplete message exceeds 200 chars => Discarding")
        assert [r.getMessage() for r in caplog.records] == ["Incomplete message exceeds 200 chars => Discarding"]
    finally:
        logger.removeFilter(flt)


def test_socketcand_messages_are_split_and_runaway_garbage_dropped():
    from firmware_sim.ports import split_messages

    # text outside messages is dropped; an open message is kept for the next chunk (socketcand framing)
    assert split_messages(b"junk< a >< frame 1 >< b") == ([b"< a >", b"< frame 1 >"], b"< b", False)
    assert split_messages(b"no message") == ([], b"", False)
    assert split_messages(b"< " + b"x" * 5000, limit=4096) == ([], b"", True)


def _split_reference(buf: bytes, limit: int) -> tuple[list[bytes], bytes, bool]:
    """socketcand framing written out: from each ``<`` to the first ``>`` after it (the test's oracle)."""
    messages = []
    while True:
        start = buf.find(b"<")
        end = buf.find(b">", start + 1)
        if start < 0:
            return messages, b"", False
        if end < 0:
            return (messages, b"", True) if len(buf) - start > limit else (messages, buf, False)
        messages.append(buf[start:end + 1])
        buf = buf[end + 1:]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from([b"<", b">", b" ", b"< send 110 8 1 2 3 4 5 6 7 8 >", b"< send 1 1 ff", b"x",
                                 b"< open can0 >", b"send", b"< frame 1 >"]), max_size=40), st.integers(1, 40))
def test_socketcand_framing_is_the_reference_s(parts, limit):
    from firmware_sim.ports import split_messages

    buf = b"".join(parts)
    assert split_messages(buf, limit) == _split_reference(buf, limit)


def test_drive_status_counters_wrap_and_are_differenced():
    # the drive's DRIVE_STATUS late/lost/clamped count since it started, modulo 2^16 (a saturating
    # counter stopped at 65535 and hid every later late sample: the flaky real-time fault test);
    # the loop adds up the differences, across the wrap, from its link's first DRIVE_STATUS on
    loop = CompensatorLoop.__new__(CompensatorLoop)  # only the DRIVE_STATUS accounting is exercised
    loop.counters, loop._status_raw, loop.compensator, loop.pes_next = LoopCounters(), None, None, None
    for late in (65000, 65530, 4, 100):  # 65530 -> 4 wraps: 10 more
        loop._frame(codec.DriveStatus(state=codec.DriveState.IDLE, flags=codec.StatusFlags(0), late=late,
                                      lost=7, clamped=0))
    assert loop.counters.drive_status["drive_late"] == 65000 + 530 + 10 + 96
    assert loop.counters.drive_status["drive_lost"] == 7
    # a new loop on the same counters (a reconnection) starts its differences at its first status
    again = CompensatorLoop.__new__(CompensatorLoop)
    again.counters, again._status_raw, again.compensator, again.pes_next = loop.counters, None, None, None
    again._frame(codec.DriveStatus(state=codec.DriveState.IDLE, flags=codec.StatusFlags(0), late=500, lost=7,
                                   clamped=0))
    assert again.counters.drive_status["drive_late"] == 65636


def test_dac_saturation_flag_reaches_the_method():
    # DRIVE_STATUS's DAC_SATURATED flag (one revolution) is counted and told to a DAC method, which backs off
    told = []

    class Method:
        channel = Channel.DAC

        def report_saturation(self, events):
            told.append(events)

    loop = CompensatorLoop.__new__(CompensatorLoop)
    loop.counters, loop._status_raw, loop.compensator, loop.pes_next = LoopCounters(), None, Method(), None
    for flags in (codec.StatusFlags.DAC_SATURATED, codec.StatusFlags(0), codec.StatusFlags.DAC_SATURATED):
        loop._frame(codec.DriveStatus(state=codec.DriveState.ENGAGED, flags=flags, late=0, lost=0, clamped=0))
    assert told == [1, 1] and loop.counters.drive_saturated_revolutions == 2


def test_the_last_revolution_asked_for_is_kept_by_sector_for_a_replay():
    # what a failed method's Replay repeats: the last value asked for each sector, whatever the block sizes
    # (the oracle: every sample j written to j mod N in order, the last one kept)
    from types import SimpleNamespace

    from hil.runtime.safety import OutputStage, Ramp, SafetyLimits

    sent_frames = []
    loop = CompensatorLoop.__new__(CompensatorLoop)
    loop.info, loop.batch, loop.fd, loop.channel = SimpleNamespace(sectors=12), 5, False, Channel.DAC
    loop.counters, loop.on_injection, loop.start, loop.sent = LoopCounters(), None, 7, 0
    loop.link = SimpleNamespace(send_raw=sent_frames.extend)
    loop.output = OutputStage(SafetyLimits(100.0, 100.0), 1.0, Ramp(1, gain=1.0))
    loop._asked = np.zeros(12)
    want, j = np.zeros(12), 7
    for size in (5, 30, 10, 15, 5, 20, 25):  # shorter and longer than a revolution, across the wrap
        values = np.arange(j, j + size, dtype=float)
        loop._send(values)
        for v in values:
            want[int(v) % 12] = v
        j += size
        assert loop._asked.tolist() == want.tolist(), size
    assert len(sent_frames) == (j - 7) // 5  # classic layout: 5 samples a frame


@pytest.mark.slow
def test_busy_polling_reads_without_waiting_on_both_sides_in_real_time():
    """``busy_poll`` (hil run --busy-poll, firmware-sim --busy-poll): the loop reads the bus with a zero
    timeout, and the real-time drive serves 40 revolutions to it with nothing lost."""
    with drive_process("graham2006", "realtime", seed=3, extra=realtime_extra(busy_poll=True), seconds=60) as (_, url):
        with Link.open(url) as link:
            loop = CompensatorLoop(link, lookahead=120, busy_poll=True)
            loop.engage(ZeroInjection(loop.info, loop.lookahead, Channel.DAC), ramp_in=False)
            timeouts, poll = [], link.poll
            link.poll = lambda timeout: timeouts.append(timeout) or poll(timeout)
            served = []
            loop.run(lambda k, pes: served.append(pes.size) or sum(served) >= 40 * loop.info.sectors, seconds=20)
            loop.disengage()
    assert sum(served) >= 40 * loop.info.sectors and set(timeouts) == {0.0}
    assert loop.counters.pes_lost == 0

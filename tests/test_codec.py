"""CAN codec: DBC, golden bytes, fast batch path against cantools, errors, DRIVE_INFO, sequence tracking."""

import math

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core import Channel, DriveInfo, ParameterError
from hil.protocol import codec
from hil.protocol.codec import (
    Command,
    DriveInfoPage,
    DriveState,
    DriveStatus,
    DriveSync,
    Engage,
    EngageAck,
    EngageResult,
    FrameError,
    Heartbeat,
    InfoAssembler,
    InfoRequest,
    InjectionBatch,
    PesBatch,
    StatusFlags,
    decode,
    encode,
    info_pages,
)

INFO = DriveInfo(preset="graham2006", fs_hz=8400.0, sectors=120, rpm=4200.0, track_pitch_m=2.032e-7,
                 pes_lsb_track=2 / 2048, dac_lsb=0.5 / 2048, dac_full_scale=0.25, ref_lsb_track=1 / 2048,
                 ref_full_scale_track=0.5)
BATCH_MESSAGES = ["PES_BATCH", "INJ_DAC_BATCH", "INJ_REF_BATCH",
                  "PES_BATCH_FD", "INJ_DAC_BATCH_FD", "INJ_REF_BATCH_FD"]


def test_dbc_loads_with_the_decided_layout():
    db = cantools.database.load_file(codec.DBC_PATH)
    ids = {m.name: (m.frame_id, m.length, m.is_fd) for m in db.messages}
    assert ids == {
        "PES_BATCH": (0x100, 8, False), "INJ_DAC_BATCH": (0x110, 8, False),
        "INJ_REF_BATCH": (0x111, 8, False), "PES_BATCH_FD": (0x102, 64, True),
        "INJ_DAC_BATCH_FD": (0x112, 64, True), "INJ_REF_BATCH_FD": (0x113, 64, True),
        "ENGAGE": (0x080, 8, False), "ENGAGE_ACK": (0x081, 8, False), "DRIVE_SYNC": (0x180, 8, False),
        "DRIVE_STATUS": (0x181, 8, False), "COMP_HEARTBEAT": (0x190, 8, False),
        "INFO_REQUEST": (0x1A0, 1, False), "DRIVE_INFO": (0x1A1, 8, False)}
    assert all(not m.is_extended_frame for m in db.messages)
    assert all(s.byte_order == "little_endian" for m in db.messages for s in m.signals)
    pes = db.get_message_by_name("PES_BATCH_FD")
    assert [(s.start, s.length, s.is_signed) for s in sorted(pes.signals, key=lambda s: s.start)] == \
        [(0, 4, False)] + [(4 + 12 * i, 12, True) for i in range(40)]
    assert codec.layout(False) == (5, 0x100, {Channel.DAC: 0x110, Channel.REF: 0x111})
    assert codec.layout(True) == (40, 0x102, {Channel.DAC: 0x112, Channel.REF: 0x113})


# Golden payloads computed by hand. Batches: the 12-bit fields sit on nibble boundaries, so the
# 64-bit little-endian word, written from nibble 15 down to nibble 0, is pes_4 pes_3 pes_2 pes_1 pes_0 seq
# = 000 801 7FF FFF 001 3 for (seq 3; 1, -1, 2047, -2047, 0); bytes are that word LSB first.
# FD: seq 15 (nibble 0), pes_0 = 1 (nibble 1), pes_39 = -1 (nibbles 118..120 = FFF), the rest 0.
# 8400.0 = 1.025390625 * 2**13 -> float32 0x46034000; "graham2" is 67 72 61 68 61 6d 32 in ASCII.
GOLDEN = [
    (PesBatch(3, np.array([1, -1, 2047, -2047, 0])), False, 0x100, "1300ffff7f010800"),
    (InjectionBatch(Channel.DAC, 3, np.array([1, -1, 2047, -2047, 0])), False, 0x110, "1300ffff7f010800"),
    (InjectionBatch(Channel.REF, 0, np.array([0, 0, 0, 0, 1])), False, 0x111, "0000000000001000"),
    (PesBatch(15, np.array([1] + [0] * 38 + [-1])), True, 0x102, "1f" + "00" * 58 + "ff0f000000"),
    (InjectionBatch(Channel.DAC, 15, np.array([1] + [0] * 38 + [-1])), True, 0x112,
     "1f" + "00" * 58 + "ff0f000000"),
    (InjectionBatch(Channel.REF, 1, np.zeros(40, int)), True, 0x113, "01" + "00" * 63),
    (Engage(Command.ENGAGE, Channel.REF, 0x0102, 0x01020304), False, 0x080, "0101020104030201"),
    (EngageAck(EngageResult.BAD_LOOKAHEAD, Channel.DAC, 10, 1000), False, 0x081, "02000a00e8030000"),
    (DriveSync(120000, 1000), False, 0x180, "c0d40100e8030000"),  # 120000 = 0x0001D4C0
    (DriveStatus(DriveState.ENGAGED, StatusFlags.CLAMPED | StatusFlags.LOST | StatusFlags.DAC_SATURATED,
                 3, 0x1234, 0xFFFF), False, 0x181, "011503003412ffff"),  # flags 1 + 4 + 16 = 0x15
    (Heartbeat(1, 255, 0, 1, 0x0203), False, 0x190, "01ff000001000302"),
    (InfoRequest(), False, 0x1A0, "ff"),
    (DriveInfoPage(0, {"version": 1, "batch": 5, "sectors": 120, "rpm": 4200}), False, 0x1A1,
     "0001057800681000"),  # 120 = 0x78, 4200 = 0x1068
    (DriveInfoPage(1, {"fs_hz": 8400.0}), False, 0x1A1, "0100400346000000"),
    (DriveInfoPage(8, {"preset_0": "graham2"}), False, 0x1A1, "0867726168616d32"),
    (DriveInfoPage(10, {"preset_2": ""}), False, 0x1A1, "0a00000000000000"),
]


@pytest.mark.parametrize("frame, fd, fid, payload", GOLDEN, ids=lambda x: type(x).__name__)
def test_golden_bytes_both_ways(frame, fd, fid, payload):
    assert encode(frame, fd) == (fid, bytes.fromhex(payload))
    assert decode(fid, bytes.fromhex(payload)) == frame
    message = codec.database().get_message_by_frame_id(fid)
    assert message.encode(message.decode(bytes.fromhex(payload))) == bytes.fromhex(payload)  # cantools agrees


def test_every_message_has_a_golden_case():
    assert {fid for _, _, fid, _ in GOLDEN} == {m.frame_id for m in codec.database().messages}


@pytest.mark.parametrize("name", BATCH_MESSAGES)
def test_fast_batch_path_matches_cantools(name):
    message = codec.database().get_message_by_name(name)
    batch = len(message.signals) - 1
    fd = message.is_fd
    channel = None if name.startswith("PES") else Channel.DAC if "DAC" in name else Channel.REF
    prefix = "pes" if channel is None else "inj"
    counts = np.random.default_rng(len(name)).integers(-2047, 2048, size=(40, batch))
    counts[0] = 2047
    counts[1] = -2047
    for i, row in enumerate(counts):
        seq = (13 + i) % 16
        signals = {"seq": seq} | {f"{prefix}_{k}": int(v) for k, v in enumerate(row)}
        reference = message.encode(signals)
        frame = PesBatch(seq, row) if channel is None else InjectionBatch(channel, seq, row)
        assert encode(frame, fd) == (message.frame_id, reference)
        assert decode(message.frame_id, reference) == frame
        assert message.decode(encode(frame, fd)[1]) == signals
        assert decode(message.frame_id, reference).counts.dtype == np.int16


@pytest.mark.parametrize("name", BATCH_MESSAGES)
def test_batch_frames_are_encode_of_each_batch_across_the_counter_wrap(name):
    message = codec.database().get_message_by_name(name)
    batch, fd = len(message.signals) - 1, message.is_fd
    if name.startswith("PES"):
        def frames(seq, counts):
            return codec.pes_frames(seq, counts, fd)

        def one(seq, counts):
            return PesBatch(seq, counts)
    else:
        channel = Channel.DAC if "DAC" in name else Channel.REF

        def frames(seq, counts):
            return codec.injection_frames(channel, seq, counts, fd)

        def one(seq, counts):
            return InjectionBatch(channel, seq, counts)
    counts = np.random.default_rng(3).integers(-2047, 2048, size=20 * batch).astype(np.int16)
    assert frames(13, counts) == [encode(one((13 + i) % 16, counts[i * batch:(i + 1) * batch]), fd)
                                  for i in range(20)]  # counters 13, 14, 15, 0, 1, ...
    with pytest.raises(ParameterError, match="counts"):
        frames(0, counts[:-1])  # not a whole number of batches
    with pytest.raises(ParameterError, match="counts"):
        frames(0, np.full(batch, -2048, np.int16))  # the reserved count
    with pytest.raises(ParameterError, match="seq"):
        frames(16, counts)


def test_decoded_fields_and_types():
    frame = decode(0x100, bytes.fromhex("1300ffff7f010800"))
    assert frame.counts.dtype == np.int16 and frame.counts.shape == (5,)
    ack = decode(0x081, bytes.fromhex("0107000000000000"))
    assert ack.result is EngageResult.BAD_CHANNEL and ack.channel == 7  # raw channel kept for the answer
    engage = decode(0x080, bytes.fromhex("0105000000000000"))
    assert engage.command is Command.ENGAGE and engage.channel == 5
    assert not isinstance(engage.channel, Channel)
    assert decode(0x181, bytes.fromhex("0228000000000000")).flags == StatusFlags.WATCHDOG | StatusFlags.REJECTED
    status = decode(0x181, bytes.fromhex("02c8000000000000"))  # reserved flag bits 6-7 set: ignored
    assert status.state is DriveState.WATCHDOG and status.flags == StatusFlags.WATCHDOG


def test_counters_saturate_on_encode():
    _, data = encode(DriveStatus(DriveState.IDLE, StatusFlags(0), 70000, 65536, 1))
    assert decode(0x181, data) == DriveStatus(DriveState.IDLE, StatusFlags(0), 0xFFFF, 0xFFFF, 1)
    _, data = encode(Heartbeat(0, 0, 1 << 20, 0, 1 << 17))
    assert decode(0x190, data) == Heartbeat(0, 0, 0xFFFF, 0, 0xFFFF)


@pytest.mark.parametrize("fid, payload, reason, words", [
    (0x7FF, "00", "unknown_id", ["0x7FF"]),
    (0x1_0000_0100, "00" * 8, "unknown_id", []),
    (0x100, "00" * 7, "length", ["PES_BATCH", "0x100", "8 bytes", "got 7"]),
    (0x102, "00" * 8, "length", ["PES_BATCH_FD", "0x102", "64 bytes"]),
    (0x1A0, "ff00", "length", ["INFO_REQUEST", "1 bytes"]),
    (0x100, "0080000000000000", "value", ["-2048"]),  # pes_0 = 0x800 = -2048, reserved
    (0x080, "0200000000000000", "value", ["command=2"]),
    (0x081, "0400000000000000", "value", ["result=4"]),
    (0x181, "0400000000000000", "value", ["state=4"]),
    (0x1A0, "0b", "value", ["page=11"]),
    (0x1A1, "0b00000000000000", "value", ["page=11"]),
    (0x1A1, "010000c07f000000", "value", ["not finite"]),  # float32 NaN 0x7FC00000
    (0x1A1, "0867720068616d32", "value", ["ASCII"]),  # NUL inside the name
    (0x1A1, "08ff000000000000", "value", ["ASCII"]),
])
def test_decode_errors_name_the_message(fid, payload, reason, words):
    with pytest.raises(FrameError) as err:
        decode(fid, bytes.fromhex(payload))
    assert err.value.reason == reason
    assert all(w in str(err.value) for w in words), str(err.value)


def test_decode_rejects_non_bytes():
    for fid, data in ((0x100, "12345678"), (0x100, None), (0x100, 8), ("0x100", b"\0" * 8)):
        with pytest.raises(FrameError):
            decode(fid, data)
    assert decode(0x1A0, bytearray(b"\x03")) == InfoRequest(3)


KNOWN_IDS = sorted(m.frame_id for m in codec.database().messages)
EVERY_BIT_USED = {m.frame_id for m in codec.database().messages  # no reserved or padding bits
                  if not m.is_multiplexed() and sum(s.length for s in m.signals) == 8 * m.length}


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.sampled_from(KNOWN_IDS), st.integers(-1, 0x800)),
       st.one_of(st.binary(max_size=64), st.binary(min_size=8, max_size=8),
                 st.binary(min_size=64, max_size=64)))
def test_decode_raises_only_frame_error(fid, data):
    try:
        frame = decode(fid, data)
    except FrameError as e:
        assert e.reason in {"unknown_id", "length", "value"}
    else:  # whatever decodes re-encodes: to the same payload where every bit is a signal
        assert decode(*encode(frame, len(data) == 64)) == frame
        if fid in EVERY_BIT_USED:
            assert encode(frame, len(data) == 64) == (fid, data)


@pytest.mark.parametrize("frame, field", [
    (PesBatch(0, np.array([0, 0, 0, 0, -2048])), "counts"),
    (PesBatch(0, np.array([0, 0, 0, 0, 2048])), "counts"),
    (PesBatch(0, np.zeros(4, int)), "counts"),
    (PesBatch(0, np.zeros(5)), "counts"),  # float counts: quantise first
    (PesBatch(16, np.zeros(5, int)), "seq"),
    (InjectionBatch(2, 0, np.zeros(5, int)), "InjectionBatch.channel"),
    (Engage(Command.ENGAGE, Channel.DAC, 70000), "ENGAGE.lookahead"),
    (Engage(Command.ENGAGE, Channel.DAC, -1), "ENGAGE.lookahead"),
    (DriveSync(1 << 32, 0), "DRIVE_SYNC.sample_index"),
    (DriveStatus(DriveState.IDLE, 64, 0, 0, 0), "DriveStatus.flags"),
    (DriveInfoPage(1, {"fs_hz": math.nan}), "DRIVE_INFO.fs_hz"),
    (DriveInfoPage(1, {"fs_hz": 1e39}), "DRIVE_INFO.fs_hz"),
    (DriveInfoPage(11, {}), "DriveInfoPage.page"),
    (DriveInfoPage(8, {"preset_0": "graham20"}), "DriveInfoPage.preset_0"),
    (DriveInfoPage(1, {"sectors": 3}), "DRIVE_INFO"),
])
def test_encode_rejects_bad_fields(frame, field):
    with pytest.raises(ParameterError) as err:
        encode(frame)
    assert err.value.field == field


_BATCH_IDS = [codec.database().get_message_by_name(n).frame_id for n in BATCH_MESSAGES]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(
    st.tuples(st.sampled_from(_BATCH_IDS), st.binary(min_size=8, max_size=8)),  # runs, some reserved counts
    st.tuples(st.sampled_from(_BATCH_IDS), st.binary(min_size=64, max_size=64)),
    st.tuples(st.sampled_from(_BATCH_IDS), st.binary(min_size=8, max_size=8).map(bytearray)),
    st.tuples(st.sampled_from(KNOWN_IDS), st.binary(max_size=64)),
    st.tuples(st.sampled_from([256.0, np.int64(256)]), st.binary(min_size=8, max_size=8)),
    st.tuples(st.sampled_from(_BATCH_IDS), st.sampled_from(["view", "list"]).map(
        lambda kind: memoryview(np.zeros(2, np.int32)) if kind == "view" else list(range(8)))),  # len 8, not bytes
    st.tuples(st.integers(-1, 0x800), st.binary(max_size=8))), max_size=60))
def test_decode_many_is_decode_of_each_frame(frames):
    """decode_many against decode frame by frame (the reference): the same frames in the same order, batch
    runs unrolled, and each invalid frame as the FrameError decode raises for it."""
    got = []
    for f in codec.decode_many(frames):
        got += f.batches() if isinstance(f, codec.BatchRun) else [f]
    expected = []
    for fid, data in frames:
        try:
            expected.append(decode(fid, data))
        except FrameError as e:
            expected.append(e)
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        if isinstance(e, FrameError):
            assert isinstance(g, FrameError) and (g.reason, str(g)) == (e.reason, str(e))
        else:
            assert g == e
            if isinstance(e, PesBatch | InjectionBatch):
                assert type(g.seq) is int and g.counts.dtype == np.int16


def test_encode_takes_exactly_the_signals_of_the_message():
    """cantools' own check for a multiplexed message (a DRIVE_INFO page), ours for the others."""
    pages = info_pages(INFO, 5)
    with pytest.raises(ParameterError, match="fs_hz"):
        encode(DriveInfoPage(0, {**pages[0].values, **pages[1].values}))
    message = codec.database().get_message_by_name("COMP_HEARTBEAT")
    signals = Heartbeat(state=1, counter=2, late=0, lost=0, errors=0).signals()
    with pytest.raises(ParameterError, match="spare"):
        codec._checked(message, {**signals, "spare": 1})
    with pytest.raises(ParameterError, match="counter"):
        codec._checked(message, {k: v for k, v in signals.items() if k != "counter"})


def test_decode_many_takes_a_stream_as_one_run_per_id():
    counts = np.arange(-60, 60, dtype=np.int16)
    frames = codec.pes_frames(14, counts) + codec.injection_frames(Channel.REF, 3, counts[:40])
    runs = codec.decode_many(frames)
    assert [(r.stream, r.seqs.tolist()) for r in runs] == [
        ("PES", [(14 + i) % 16 for i in range(24)]), ("INJ_REF", list(range(3, 11)))]
    assert np.array_equal(runs[0].counts.ravel(), counts) and runs[1].channel is Channel.REF
    assert runs[0].follows(13) and not runs[0].follows(14)


def test_fd_flag_selects_the_batch_layout():
    with pytest.raises(ParameterError):
        encode(PesBatch(0, np.zeros(5, int)), fd=True)
    assert encode(PesBatch(0, np.zeros(40, int)), fd=True)[0] == 0x102
    assert encode(DriveSync(1, 2), fd=True) == encode(DriveSync(1, 2))


def test_quantise_rounds_clips_and_counts():
    counts, clipped = codec.quantise(np.array([0.0, 0.49, 0.51, -1.5, 2047.4, 2047.6, -3000.0, 1e300]), 1.0)
    np.testing.assert_array_equal(counts, [0, 0, 1, -2, 2047, 2047, -2047, 2047])  # rint: ties to even
    assert clipped == 3 and counts.dtype == np.int16
    counts, clipped = codec.quantise(np.array([0.25, -0.25]), 2 / 2048)  # 0.25 track / (2/2048) = 256
    np.testing.assert_array_equal(counts, [256, -256])
    assert clipped == 0
    with pytest.raises(ValueError):
        codec.quantise(np.array([0.0, np.nan]), 1.0)
    with pytest.raises(ValueError):
        codec.quantise(np.array([np.inf]), 1.0)
    with pytest.raises(ParameterError):
        codec.quantise(np.zeros(3), 0.0)


def test_info_pages_round_trip_through_the_wire():
    pages = info_pages(INFO, batch=5)
    assert [p.page for p in pages] == list(range(11))
    assembler = InfoAssembler()
    assert assembler.batch is None
    for page in reversed(pages):  # any order
        assert not assembler.complete
        assembler.feed(decode(*encode(page)))
    assert assembler.complete and assembler.missing == [] and assembler.batch == 5
    info = assembler.info()
    assert info.preset == "graham2006" and info.sectors == 120 and info.rpm == 4200.0 and info.version == 1
    for name in ("fs_hz", "pes_lsb_track", "dac_lsb", "dac_full_scale", "ref_lsb_track",
                 "ref_full_scale_track", "track_pitch_m"):  # float32 on the wire: relative error < 2**-24
        assert getattr(info, name) == pytest.approx(getattr(INFO, name), rel=2 ** -24)
        assert getattr(info, name) == float(np.float32(getattr(INFO, name)))
    assert info.pes_lsb_track == INFO.pes_lsb_track  # powers of two are exact in float32


def test_info_assembler_incomplete_and_invalid():
    assembler = InfoAssembler()
    pages = info_pages(INFO, batch=5)
    for page in pages[:-1]:
        assembler.feed(page)
    assert assembler.missing == [10]
    with pytest.raises(ValueError, match=r"\[10\]"):
        assembler.info()
    assembler.feed(DriveInfoPage(10, {"preset_2": ""}))
    assembler.feed(DriveInfoPage(1, {"fs_hz": 0.0}))
    with pytest.raises(ParameterError) as err:
        assembler.info()
    assert err.value.field == "DRIVE_INFO.fs_hz"


def test_info_pages_reject_long_or_non_ascii_names():
    for name in ("x" * 22, "graham\u00e9"):
        with pytest.raises(ParameterError):
            info_pages(DriveInfo(**(INFO.to_dict() | {"preset": name})), batch=5)
    pages = info_pages(DriveInfo(**(INFO.to_dict() | {"preset": "y" * 21, "rpm": 7199.6})), batch=40)
    assert pages[0].values == {"version": 1, "batch": 40, "sectors": 120, "rpm": 7200}

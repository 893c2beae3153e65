"""Run recording (read back with plain numpy + json), crash survival, non-blocking writer, report."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.bench.harness import readline
from hil.core import Channel, DriveInfo
from hil.report import report_main
from hil.runtime import recording
from hil.runtime.recording import Recorder, load_run

from .waits import until

# graham2006 preset: 4200 rpm x 120 sectors = 8.4 kHz
INFO = DriveInfo(preset="graham2006", fs_hz=8400.0, sectors=120, rpm=4200.0, track_pitch_m=2.032e-7,
                 pes_lsb_track=2 / 2048, dac_lsb=0.5 / 8192, dac_full_scale=0.5, ref_lsb_track=1 / 2048,
                 ref_full_scale_track=1.0)
N = INFO.sectors


def _record(run: Path, revs: int = 40, drop_block: int | None = 7):
    """A synthetic run: PES in blocks of 50 from sample 13, one block lost, channel change midway."""
    rng = np.random.default_rng(5)
    sample = np.arange(13, 13 + revs * N)
    learn = np.exp(-np.arange(sample.size) / (sample.size / 4))  # RRO decays as if learned
    pes = 0.05 * learn * np.cos(2 * np.pi * sample / N) + 0.01 * rng.standard_normal(sample.size)
    kept = []
    with Recorder(run, {"method": "ilc", "step_size": 0.5}, INFO) as rec:
        for b, start in enumerate(range(0, sample.size, 50)):
            block = slice(start, start + 50)
            channel = Channel.DAC if start < sample.size // 2 else Channel.REF
            rec.injection(sample[start], channel, -pes[block])
            if b == drop_block:
                continue
            rec.pes(sample[start], pes[block])
            kept.append(np.arange(start, min(start + 50, sample.size)))
            if start % N < 50:
                rec.event("stats", {"revolution": int(sample[start] // N), "rro_3sigma_pct": np.float64(1.5),
                                    "nrro_3sigma_pct": float("nan"),
                                    "internals": {"step_size": 0.5 * learn[start], "frozen": False,
                                                  "table": [1.0, 2.0]}})
        rec.event("alarm", {"reason": "test", "channel": Channel.REF})
    return sample, pes, np.concatenate(kept)


def test_run_reads_back_with_numpy_and_json_only(tmp_path):
    run = tmp_path / "run1"
    sample, pes, kept = _record(run)
    # plain numpy + json, as in the module docstring
    values = np.fromfile(run / "pes.f32", dtype="<f4")
    idx = np.fromfile(run / "pes_index.i64", dtype="<i8").reshape(-1, 2)
    first, count = idx[:, 0], idx[:, 1]
    offset = np.cumsum(count) - count
    index = np.repeat(first - offset, count) + np.arange(count.sum())
    np.testing.assert_array_equal(values, pes[kept].astype(np.float32))
    np.testing.assert_array_equal(index, sample[kept])
    meta = json.loads((run / "meta.json").read_text())
    assert meta["schema"] == "hil-run" and meta["schema_version"] == 1
    assert meta["drive"] == INFO.to_dict() and meta["config"]["method"] == "ilc"
    assert set(meta["streams"]) >= {"pes.f32", "injection.f32", "telemetry.jsonl", "segments.jsonl"}
    events = [json.loads(line) for line in open(run / "telemetry.jsonl")]
    stats = [e for e in events if e["kind"] == "stats"]
    assert len(stats) == 40 and stats[0]["data"]["rro_3sigma_pct"] == 1.5
    assert stats[0]["data"]["nrro_3sigma_pct"] is None  # NaN written as null
    assert events[-2]["data"]["channel"] == "REF"
    assert events[-1] == {"t": events[-1]["t"], "kind": "recorder",
                          "data": {"state": "closed", "dropped_blocks": 0, "injection_samples": sample.size}}
    segments = [json.loads(line) for line in open(run / "segments.jsonl")]
    half = -(-sample.size // 2 // 50) * 50  # first block start >= size / 2
    assert segments == [{"offset": 0, "first_sample": 13, "channel": "DAC"},
                        {"offset": half, "first_sample": 13 + half, "channel": "REF"}]
    injection = np.fromfile(run / "injection.f32", dtype="<f4")
    np.testing.assert_array_equal(injection, (-pes).astype(np.float32))
    # the convenience reader agrees
    got = load_run(run)
    np.testing.assert_array_equal(got["pes"], values)
    np.testing.assert_array_equal(got["pes_sample"], index)
    np.testing.assert_array_equal(got["injection_sample"], sample)
    np.testing.assert_array_equal(got["injection_channel"][[0, half - 1, half, -1]], [0, 0, 1, 1])
    with pytest.raises(FileExistsError):
        Recorder(run, {}, INFO)


_CRASH = """
import sys, time, numpy as np
from hil.core import DriveInfo
from hil.runtime.recording import Recorder
info = DriveInfo(**{info!r})
rec = Recorder(sys.argv[1], {{}}, info, flush_interval_s=0.1)
for k in range(0, 8400 * 2, 100):
    rec.pes(k, np.full(100, k, dtype=float))
rec.event("state", {{"state": "tracking"}})

def written():  # the writer thread has flushed all of that (a wait on the files, not a fixed sleep)
    try:
        with open(sys.argv[1] + "/pes.f32", "rb") as f, open(sys.argv[1] + "/telemetry.jsonl", "rb") as t:
            return len(f.read()) >= 16800 * 4 and b"tracking" in t.read()
    except OSError:
        return False

deadline = time.monotonic() + 60
while not written() and time.monotonic() < deadline:
    time.sleep(0.01)
rec.pes(10**6, np.ones(100))   # pending when the process dies
print("ready", flush=True)
time.sleep(60)
"""


@pytest.mark.slow
def test_recording_survives_a_crash(tmp_path):
    run = tmp_path / "crashed"
    proc = subprocess.Popen([sys.executable, "-c", _CRASH.format(info=INFO.to_dict()), str(run)],
                            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
    try:
        assert readline(proc, timeout=120).strip() == "ready"  # bounded: a child that hangs fails the test
        time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    # crash mid-write: a torn value and a torn JSON line at the end
    with open(run / "pes.f32", "ab") as f:
        f.write(b"\x00\x01")
    with open(run / "telemetry.jsonl", "a") as f:
        f.write('{"t": 1, "kind": "st')
    values = np.fromfile(run / "pes.f32", dtype="<f4")
    assert values.size >= 16800 and np.all(values[:16800] == np.repeat(np.arange(0, 16800, 100), 100))
    got = load_run(run)
    assert got["pes"].size in (16800, 16900)  # the last block was pending or just written
    np.testing.assert_array_equal(got["pes_sample"][:16800], np.arange(16800))
    assert [e["kind"] for e in got["telemetry"]] == ["state"]  # no "closed": the process died


def test_caller_is_not_blocked_by_a_slow_disk(tmp_path, monkeypatch):
    # the disk is stuck (the writer thread's first write blocks until the caller is done): a caller that
    # waited for the writer would never finish its 100 calls; the writer's wait would time out and say so
    write = Recorder._write
    disk_free, writing, timed_out = threading.Event(), threading.Event(), []

    def stuck_write(self, batch):
        writing.set()
        if not disk_free.wait(60):
            timed_out.append(True)
        write(self, batch)

    monkeypatch.setattr(Recorder, "_write", stuck_write)
    rec = Recorder(tmp_path / "slow", {}, INFO, flush_interval_s=0.05, max_pending_bytes=1 << 20)
    block = np.zeros(8192)  # 32 KiB per call: the 1 MiB buffer holds ~32 calls
    rec.pes(0, block)
    assert until(writing.is_set)  # the writer thread is inside a (stuck) write
    for k in range(1, 100):
        rec.pes(k * block.size, block)
    calls_done_while_stuck = not timed_out and not disk_free.is_set()
    disk_free.set()
    rec.close()
    assert calls_done_while_stuck  # all 100 calls returned while the disk was stuck
    assert rec.dropped_blocks > 0  # the bounded buffer dropped instead of waiting
    got = load_run(tmp_path / "slow")
    assert got["pes"].size == (100 - rec.dropped_blocks) * block.size
    assert got["telemetry"][-1]["data"]["dropped_blocks"] == rec.dropped_blocks


def test_one_second_of_data_is_flushed_without_waiting(tmp_path, monkeypatch):
    # the writer's flush interval never comes within the test (its timed wait is made a 10-minute one):
    # only the data count can wake it, so the assert is on what was written, not on how soon
    class NoTimer(threading.Condition):
        def wait(self, timeout=None):
            return super().wait(600.0)

    with monkeypatch.context() as patch:
        patch.setattr(recording.threading, "Condition", NoTimer)
        rec = Recorder(tmp_path / "flush", {}, INFO, flush_interval_s=1.0)
    assert isinstance(rec._cond, NoTimer)
    path = tmp_path / "flush" / "pes.f32"
    rec.pes(0, np.zeros(int(INFO.fs_hz) - 1))
    time.sleep(0.1)  # room for a writer woken too early to write (a stall only delays that, never fakes it)
    assert path.stat().st_size == 0  # below one second of data: still pending
    rec.pes(int(INFO.fs_hz) - 1, np.zeros(1))
    assert until(lambda: path.stat().st_size >= 4 * INFO.fs_hz, timeout=60)  # one second: written at once
    rec.close()


def test_report_writes_png_files(tmp_path):
    run = tmp_path / "run"
    _record(run)
    t = time.perf_counter()
    files = report_main(run, tmp_path / "out", window=8)
    assert time.perf_counter() - t < 10
    assert [f.name for f in files] == ["three_sigma.png", "spectrum.png", "internals.png"]
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000


def test_jsonable_handles_numpy_and_non_finite():
    data = {"a": np.arange(3), "b": np.float32(0.5), "c": [float("inf"), 1], "d": Channel.REF, 1: None}
    assert recording.jsonable(data) == {"a": [0, 1, 2], "b": 0.5, "c": [None, 1], "d": "REF", "1": None}

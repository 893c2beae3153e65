"""Learned state per drive: atomic save, refusal of another drive's state, backup on corruption."""

import dataclasses
import json
import logging

import numpy as np
import pytest

from hil.core import DriveInfo, ParameterError
from hil.runtime import persistence
from hil.runtime.persistence import (
    CorruptStateError,
    DriveMismatchError,
    MethodMismatchError,
    StateNotFoundError,
    StateStore,
)

INFO = DriveInfo(preset="graham2006", fs_hz=8400.0, sectors=120, rpm=4200.0, track_pitch_m=2.032e-7,
                 pes_lsb_track=2 / 2048, dac_lsb=0.5 / 8192, dac_full_scale=0.5, ref_lsb_track=1 / 2048,
                 ref_full_scale_track=1.0)
STATE_A = {"table": [0.1, -0.2, 0.3], "revolutions": 12}
STATE_B = {"table": [0.0, 0.5, 1.0], "revolutions": 40}


def test_round_trip_and_one_backup_generation(tmp_path):
    store = StateStore(tmp_path)
    store.save("drive-1", INFO, "ilc", STATE_A)
    assert store.load("drive-1", INFO) == ("ilc", STATE_A)
    store.save("drive-1", INFO, "ilc", STATE_B)
    assert store.load("drive-1", INFO, method="ilc") == ("ilc", STATE_B)
    backup = json.loads((tmp_path / "drive-1.json.bak").read_text())
    assert backup["state"] == STATE_A
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive-1.json", "drive-1.json.bak"]


@pytest.mark.parametrize("field, value", [("fs_hz", 8000.0), ("sectors", 96), ("preset", "other"),
                                          ("dac_lsb", 1e-3), ("ref_full_scale_track", 0.5)])
def test_load_refuses_state_of_another_drive(tmp_path, field, value):
    store = StateStore(tmp_path)
    store.save("d", INFO, "mfxlms", STATE_A)
    other = dataclasses.replace(INFO, **{field: value})
    with pytest.raises(DriveMismatchError, match=field) as err:
        store.load("d", other)
    assert err.value.fields == [field]


def test_load_accepts_float32_rounding_and_other_page_version(tmp_path):
    store = StateStore(tmp_path)
    store.save("d", INFO, "ilc", STATE_A)
    # DRIVE_INFO pages in float32: relative rounding <= 6e-8, inside REL_TOL = 1e-6
    same = dataclasses.replace(INFO, track_pitch_m=float(np.float32(INFO.track_pitch_m)),
                               dac_lsb=float(np.float32(INFO.dac_lsb)), version=2)
    assert store.load("d", same) == ("ilc", STATE_A)
    with pytest.raises(MethodMismatchError, match="'ilc'"):
        store.load("d", INFO, method="arc")


def test_crash_mid_write_leaves_previous_state(tmp_path, monkeypatch):
    store = StateStore(tmp_path)
    store.save("d", INFO, "ilc", STATE_A)
    # a crash after writing part of the temporary file: the leftover is ignored
    (tmp_path / ".d.json.x1y2.tmp").write_text('{"schema": "hil-state", "state": {"tab')
    assert store.load("d", INFO) == ("ilc", STATE_A)
    # an interruption at the final rename: the old state stays current, no temporary file left
    real_replace = persistence.os.replace

    def interrupted(src, dst):
        if str(dst).endswith("d.json"):
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(persistence.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        store.save("d", INFO, "ilc", STATE_B)
    monkeypatch.setattr(persistence.os, "replace", real_replace)
    assert store.load("d", INFO) == ("ilc", STATE_A)
    store.save("d", INFO, "ilc", STATE_B)  # the next save removes the leftover
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    assert store.load("d", INFO) == ("ilc", STATE_B)


@pytest.mark.parametrize("damage", ["truncate", "bitflip", "garbage"])
def test_corrupt_primary_falls_back_to_backup(tmp_path, caplog, damage):
    store = StateStore(tmp_path)
    store.save("d", INFO, "ilc", STATE_A)
    store.save("d", INFO, "ilc", STATE_B)
    primary = tmp_path / "d.json"
    text = primary.read_text()
    primary.write_bytes({"truncate": text[: len(text) // 2].encode(),
                         "bitflip": text.replace("0.5", "0.6").encode(),  # still JSON: checksum catches it
                         "garbage": b"\xff\xfe\x00"}[damage])
    with caplog.at_level(logging.WARNING, logger="hil.runtime.persistence"):
        assert store.load("d", INFO) == ("ilc", STATE_A)
    assert "corrupt" in caplog.text and "backup" in caplog.text
    # saving over a corrupt current file keeps the good backup
    store.save("d", INFO, "ilc", {"table": [9.0]})
    assert json.loads((tmp_path / "d.json.bak").read_text())["state"] == STATE_A
    (tmp_path / "d.json.bak").write_text("{")
    primary.write_text("[]")
    with pytest.raises(CorruptStateError, match="d.json.bak"):
        store.load("d", INFO)


def test_errors_name_what_is_wrong(tmp_path):
    store = StateStore(tmp_path)
    with pytest.raises(StateNotFoundError, match="'nothing'"):
        store.load("nothing", INFO)
    with pytest.raises(ParameterError, match="drive_key"):
        store.save("../escape", INFO, "ilc", STATE_A)
    with pytest.raises(ParameterError, match="state"):
        store.save("d", INFO, "ilc", {"table": [float("nan")]})
    with pytest.raises(ParameterError, match="state"):
        store.save("d", INFO, "ilc", {"table": np.zeros(3)})
    assert not list(tmp_path.iterdir())

"""``hil bench commission``: commissioning over the link, scored against the emulated drive's truth."""

import numpy as np
import pytest

from firmware_sim.model import DriveModel
from firmware_sim.preset import load_preset
from hil.bench.commission import bench_commission, score
from hil.bench.truth import truth_model


def test_truth_model_is_exact_and_scores_perfectly():
    p = load_preset("perez2008")
    m = DriveModel.from_preset(p)
    truth = truth_model("perez2008", seed=1, revolutions=64)
    f = np.arange(1, 4 * p.sectors // 2 + 1) * p.fs_hz / (4 * p.sectors)
    assert np.max(np.abs(truth.process_sensitivity(f) / m.process_sensitivity(f) - 1)) < 1e-6
    assert np.max(np.abs(truth.sensitivity(f) / m.sensitivity(f) - 1)) < 1e-6
    assert truth.source == "truth" and truth.info.preset == "perez2008"
    assert truth.rro_line_noise.shape == (p.sectors // 2 + 1,) and np.all(truth.rro_line_noise > 0)
    r = score(truth, "perez2008", seed=1)
    for key in ("r_gain_error_max", "s_gain_error_max", "r_phase_error_max_deg", "s_phase_error_max_deg"):
        for kind in ("measured", "model"):
            assert all(v < 1e-4 for v in r[key][kind].values()), (key, kind, r[key][kind])
    assert r["floor_ratio"] == pytest.approx(1.0, abs=1e-12)  # the same revolutions of the same noise
    assert r["pass"]["r_s_measured_within_1db_10deg_where_s_above_0_3"]
    assert r["pass"]["floor_within_5pct"] and r["pass"]["lines_above_10pct_nrro_detected_within_0_5pct"]
    assert sorted(round(t["period_samples"]) for t in r["periods_true"]) == [23, 134]  # the paper's periods


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_commissioning_graham2006_meets_the_acceptance_figures():
    r = bench_commission("graham2006", seed=1)
    assert "error" not in r, r
    acc = "where_s_above_0_3"
    for key in ("r", "s"):
        for kind in ("measured", "model"):
            assert r[f"{key}_gain_error_max"][kind][acc] <= 1.0, (key, kind, r[f"{key}_gain_error_max"])
            assert r[f"{key}_phase_error_max_deg"][kind][acc] <= 10.0, (key, kind, r[f"{key}_phase_error_max_deg"])
    assert abs(r["floor_ratio"] - 1) <= 0.05, (r["floor_estimate_pct"], r["floor_true_pct"])
    assert r["seconds"] <= 120.0
    assert r["pes_3sigma_max_pct"] <= r["budget_pes_3sigma_max_pct"]
    assert r["pes_abs_max_track"] < r["budget_pes_abs_max_track"]
    assert r["pass"]["all"], r["pass"]

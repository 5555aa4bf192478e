"""The paper's trends from the shipped config, on a reduced sweep (6 distances, full calibration).

The reduced sweep is experiments/paper_fig11.toml with the wall at 1.0, 1.6, ..., 4.0 m (0.6 m
steps, no extension): both t_int-max distances (paper: 1.8 m and 3.3 m) fall between two of
them. Tolerances come from the statistics of the run: the RMS over ~75 000 (flood) or ~2 400
(spots) frame-averaged points has a relative standard error of ~1/sqrt(2 n), below 1.5 %.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from runner_helpers import FIXED_NOW, PAPER

from tofeval.runner.executors import ProcessExecutor
from tofeval.runner.experiment import load_experiment
from tofeval.runner.run import run_experiment


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    exp = load_experiment(PAPER)
    sweep = exp.sweep.model_copy(update={"distance_start_m": 1.0, "distance_stop_m": 4.0,
                                         "distance_step_m": 0.6, "extend_to_m": None})
    exp = exp.model_copy(update={"sweep": sweep})
    out = tmp_path_factory.mktemp("paper")
    with ProcessExecutor(2) as pool:
        folder = run_experiment(exp, out, executor=pool, now=FIXED_NOW)
    res = json.loads((folder / "results.json").read_text())
    return exp, res


def _by_distance(res, system, key):
    s = res["systems"][system]
    return dict(zip(s["distance_m"], s[key], strict=True))


def test_integration_time_reaches_its_maximum_where_the_paper_says(paper_run):
    exp, res = paper_run
    t_max_us = exp.model.exposure.integration_time_max_s * 1e6
    flood = _by_distance(res, "flood", "integration_time_us")
    spots = _by_distance(res, "spots", "integration_time_us")
    assert flood[1.6] < t_max_us and flood[2.2] == t_max_us  # paper: ~1.8 m
    assert spots[2.8] < t_max_us and spots[3.4] == t_max_us  # paper: ~3.3 m
    assert res["summary"]["t_int_max_distance_m"] == {"flood": 2.2, "spots": 3.4}
    # below t_max, t_int grows as d^2 (exposure on target): 1.0 -> 1.6 m is a factor 2.56
    assert flood[1.6] / flood[1.0] == pytest.approx(1.6**2, rel=0.03)
    assert spots[2.8] / spots[1.0] == pytest.approx(2.8**2, rel=0.03)


def test_power_ratio_equals_the_concentration_gain(paper_run):
    _, res = paper_run
    s = res["summary"]
    g = s["concentration_gain"]
    assert 3.0 < g < 3.8  # (330 cm / 180 cm)^2 ~ 3.4 (docs/physics.md section 4)
    assert s["power_ratio"] == pytest.approx(g, rel=0.02)  # t_int ratio = G while both free
    ef, es = _by_distance(res, "flood", "energy_per_frame_j"), _by_distance(res, "spots",
                                                                           "energy_per_frame_j")
    assert ef[1.0] / es[1.0] == pytest.approx(ef[1.6] / es[1.6], rel=0.02)


def test_flood_accuracy_ends_near_three_metres_and_then_rises_fast(paper_run):
    exp, res = paper_run
    thr = exp.analysis.accuracy_threshold_m
    rms = _by_distance(res, "flood", "rmse_m")
    assert rms[1.0] < 0.6 * thr and rms[2.2] < 0.8 * thr
    assert rms[3.4] > 1.4 * thr  # beyond the limit
    assert rms[4.0] > 1.8 * rms[3.4]  # and rising fast: wrong unwrapping pairs
    gross = _by_distance(res, "flood", "gross_error_fraction")
    assert gross[1.0] == 0.0 and gross[2.2] == 0.0
    assert gross[4.0] > 2 * gross[3.4] > 0
    assert 2.2 <= res["summary"]["range_at_accuracy_m"]["flood"] <= 2.8


def test_spots_stay_within_the_papers_0p4_cm_to_4_m(paper_run):
    _, res = paper_run
    rms = _by_distance(res, "spots", "rmse_m")
    assert max(rms.values()) < 0.004  # paper: within 0.4 cm out to 400 cm
    assert all(v == 0.0 for v in _by_distance(res, "spots", "gross_error_fraction").values())
    assert res["summary"]["range_at_accuracy_m"]["spots"] == 4.0
    assert res["summary"]["range_censored"]["spots"] is True
    assert min(_by_distance(res, "spots", "valid_fraction").values()) > 0.99


def test_averaging_leaves_sigma_over_sqrt_n_where_no_wrap_fails(paper_run):
    """RMS of N-frame averages = single-frame std / sqrt(N) (no bias left by the calibration)."""
    exp, res = paper_run
    n = exp.sweep.frames_per_distance
    for system in ("flood", "spots"):
        rms = _by_distance(res, system, "rmse_m")
        std = _by_distance(res, system, "std_m")
        for d in (1.0, 1.6):
            assert rms[d] == pytest.approx(std[d] / math.sqrt(n), rel=0.08), (system, d)


def test_signed_mean_error_hides_the_wraps(paper_run):
    """Wrong pairs are rare and jump one wrap up or down: the signed mean barely moves.

    Expected pull of the mean: fraction x (up - down) x 1.5 m; the RMS of the averages, which
    squares each point's 1.5 m / N, is far above the threshold at the same distance.
    """
    exp, res = paper_run
    for system in ("flood", "spots"):
        assert np.max(np.abs(res["systems"][system]["mean_error_m"])) < 1e-3
    g = res["summary"]["gross_errors"]["flood"]
    assert g["count"] > 200
    up = g["positive"] / g["count"]
    assert 0.2 < up < 0.8  # both signs occur
    flood = res["systems"]["flood"]
    i = flood["distance_m"].index(4.0)
    pull = flood["gross_error_fraction"][i] * (2 * up - 1) * 1.5
    assert abs(flood["mean_error_m"][i] - pull) < 1e-3
    assert flood["rmse_m"][i] > 3 * exp.analysis.accuracy_threshold_m


def test_calibration_recovers_the_temperature_drift(paper_run):
    _, res = paper_run
    t = res["calibration"]["temperature"]
    assert t["k_t_m_per_c"] == pytest.approx(t["model_k_t_m_per_c"],
                                             abs=5 * t["k_stderr_m_per_c"] + 2e-5)

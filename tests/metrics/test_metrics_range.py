"""metrics.range on constructed curves with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from metrics.range import first_reaching, power_ratio_at_equal_distance, range_at_accuracy, ratio

THRESHOLD_M = 0.005
DISTANCE_M = np.round(np.arange(0.2, 4.01, 0.2), 10)


def test_linear_error_crosses_where_the_line_meets_the_threshold():
    # e(d) = k (d - 0.2): |e| = thr at d* = 0.2 + thr / k; linear interpolation is exact here.
    k = 0.002
    error = k * (DISTANCE_M - 0.2)
    crossing = 0.2 + THRESHOLD_M / k  # 2.7 m
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M) == pytest.approx(2.6)
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M, interpolate=True) == pytest.approx(
        crossing, abs=1e-12
    )
    # a negative bias leaves through -threshold
    assert range_at_accuracy(DISTANCE_M, -error, THRESHOLD_M, interpolate=True) == pytest.approx(
        crossing, abs=1e-12
    )


def test_quadratic_error_interpolation_error_is_bounded_by_curvature():
    # e = a d^2: the true crossing sqrt(thr/a); the chord lies above the convex curve, so the
    # interpolated range is short by at most h^2 e'' / (8 e') (chord error over the slope).
    a = 0.001
    error = a * DISTANCE_M**2
    true_range = np.sqrt(THRESHOLD_M / a)
    got = range_at_accuracy(DISTANCE_M, error, THRESHOLD_M, interpolate=True)
    h = 0.2
    bound = h**2 * 2 * a / 8 / (2 * a * (true_range - h))
    assert true_range - bound <= got <= true_range


def test_first_contiguous_run_only_and_nan_fails():
    error = np.full(DISTANCE_M.shape, 0.001)
    error[5] = 0.006  # fails at 1.2 m, passes again after
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M) == pytest.approx(1.0)
    error[5] = np.nan  # no measurement at 1.2 m: fails too
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M) == pytest.approx(1.0)
    # nothing to interpolate towards a NaN: the last pass
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M, interpolate=True) == pytest.approx(1.0)


def test_first_fail_gives_nan_and_all_pass_gives_the_farthest_distance():
    error = np.full(DISTANCE_M.shape, 0.001)
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M) == pytest.approx(4.0)
    assert range_at_accuracy(DISTANCE_M, error, THRESHOLD_M, interpolate=True) == pytest.approx(4.0)
    error[0] = 0.02
    assert np.isnan(range_at_accuracy(DISTANCE_M, error, THRESHOLD_M))
    error[0] = np.nan
    assert np.isnan(range_at_accuracy(DISTANCE_M, error, THRESHOLD_M, interpolate=True))


def test_threshold_is_inclusive_and_order_of_samples_does_not_matter():
    error = np.array([0.0, 0.005, 0.0051, 0.0])
    distance = np.array([1.0, 2.0, 3.0, 4.0])
    assert range_at_accuracy(distance, error, 0.005) == 2.0
    order = np.random.default_rng(20).permutation(4)
    assert range_at_accuracy(distance[order], error[order], 0.005) == 2.0
    assert range_at_accuracy(distance[order], error[order], 0.005, interpolate=True) == 2.0


def test_first_reaching_finds_where_integration_time_clamps():
    # automatic exposure: t = min(t_max, k d^2), reaching t_max at d* = sqrt(t_max / k)
    t_max_s, k = 1e-3, 1e-3 / 1.8**2
    t = np.minimum(t_max_s, k * DISTANCE_M**2)
    d_star = np.sqrt(t_max_s / k)
    got = first_reaching(DISTANCE_M, t, t_max_s)
    assert got == pytest.approx(DISTANCE_M[d_star - 1e-9 <= DISTANCE_M][0])
    assert got == pytest.approx(1.8)
    # a value a hair below the level counts, within rtol
    t[8] = t_max_s * (1 - 1e-7)  # 1.8 m
    t[7] = t_max_s * (1 - 1e-5)  # 1.6 m: not within the default rtol
    assert first_reaching(DISTANCE_M, t, t_max_s) == pytest.approx(1.8)
    assert first_reaching(DISTANCE_M, t, t_max_s, rtol=1e-4) == pytest.approx(1.6)
    assert np.isnan(first_reaching(DISTANCE_M, t, 2 * t_max_s))
    assert np.isnan(first_reaching([1.0, 2.0], [np.nan, np.nan], 0.0))


def test_ratio_is_nan_where_undefined():
    out = ratio([1.0, -2.0, 0.0, 1.0, np.inf, np.nan], [4.0, 4.0, 0.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(out, [0.25, -0.5, np.nan, np.nan, np.nan, np.nan])
    assert ratio(3.0, 2.0) == 1.5 and isinstance(ratio(3.0, 2.0), float)
    assert np.isnan(ratio(1.0, 0.0))
    assert ratio([[2.0], [4.0]], [1.0, 2.0]).shape == (2, 2)


def test_power_ratio_median_over_unclamped_distances():
    # spots need G times less exposure than flood at the same distance until flood clamps
    gain, t_max_s = 3.4, 1e-3
    k = t_max_s / 1.8**2
    t_flood = np.minimum(t_max_s, k * DISTANCE_M**2)
    t_spots = np.minimum(t_max_s, k / gain * DISTANCE_M**2)
    unclamped = (t_flood < t_max_s) & (t_spots < t_max_s)
    got = power_ratio_at_equal_distance(DISTANCE_M, t_flood, t_spots, where=unclamped)
    assert got == pytest.approx(gain, rel=1e-12)
    # without the mask the clamped distances pull the median down
    assert power_ratio_at_equal_distance(DISTANCE_M, t_flood, t_spots) < gain
    # NaN samples are skipped; shuffled input gives the same answer
    t_flood[2] = np.nan
    order = np.random.default_rng(21).permutation(DISTANCE_M.size)
    assert power_ratio_at_equal_distance(
        DISTANCE_M[order], t_flood[order], t_spots[order], where=unclamped[order]
    ) == pytest.approx(gain, rel=1e-12)
    assert np.isnan(
        power_ratio_at_equal_distance(DISTANCE_M, t_flood, t_spots, where=np.zeros(20, bool))
    )


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: range_at_accuracy([1.0, 2.0], [0.0], 0.005), "mean_error_m has shape"),
        (lambda: range_at_accuracy([1.0, 1.0], [0.0, 0.0], 0.005), "repeated values"),
        (lambda: range_at_accuracy([1.0, np.nan], [0.0, 0.0], 0.005), "must be finite"),
        (lambda: range_at_accuracy([1.0, 2.0], [0.0, 0.0], 0.0), "threshold_m=0.0"),
        (lambda: range_at_accuracy([1.0, 2.0], [0.0, 0.0], np.nan), "threshold_m=nan"),
        (lambda: range_at_accuracy([], [], 0.005), "distance_m is empty"),
        (lambda: range_at_accuracy([[1.0, 2.0]], [[0.0, 0.0]], 0.005), "distance_m has shape"),
        (lambda: first_reaching([1.0, 2.0], [0.0, 1.0], np.nan), "level=nan"),
        (lambda: first_reaching([1.0, 2.0], [0.0, 1.0], 1.0, rtol=-1), "rtol=-1"),
        (lambda: ratio([1.0, 2.0], [1.0, 2.0, 3.0]), "do not broadcast"),
        (lambda: power_ratio_at_equal_distance([1.0], [1.0], [1.0, 2.0]), "power_b has shape"),
        (lambda: power_ratio_at_equal_distance([1.0], [1.0], [1.0], where=[2]), "where must"),
        (lambda: power_ratio_at_equal_distance([1.0], [1.0], [1.0], where=[1, 0]), "where must"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()

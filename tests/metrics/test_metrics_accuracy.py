"""metrics.accuracy against analytic answers and Monte Carlo with stated errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from metrics.accuracy import (
    mean_absolute_error,
    precision,
    rmse,
    summarize_errors,
    temporal_noise,
    trueness,
    valid_fraction,
)

SIGMA_M = 0.002  # 2 mm temporal noise
BIAS_M = 0.004


def test_trueness_of_biased_gaussian_errors_within_standard_error():
    rng = np.random.default_rng(1)
    n = 5000
    errors = BIAS_M + SIGMA_M * rng.standard_normal(n)
    assert abs(trueness(errors) - BIAS_M) < 4 * SIGMA_M / np.sqrt(n)


def test_rmse_decomposes_into_bias_and_spread_exactly():
    rng = np.random.default_rng(2)
    errors = BIAS_M + SIGMA_M * rng.standard_normal(1000)
    n = errors.size
    expected = trueness(errors) ** 2 + (n - 1) / n * np.std(errors, ddof=1) ** 2
    assert rmse(errors) ** 2 == pytest.approx(expected, rel=1e-12)


def test_mean_absolute_error_of_zero_mean_gaussian():
    # E|X| = sigma sqrt(2/pi), sd|X| = sigma sqrt(1 - 2/pi)
    rng = np.random.default_rng(3)
    n = 20000
    errors = SIGMA_M * rng.standard_normal(n)
    se = SIGMA_M * np.sqrt(1 - 2 / np.pi) / np.sqrt(n)
    assert abs(mean_absolute_error(errors) - SIGMA_M * np.sqrt(2 / np.pi)) < 4 * se


def test_valid_fraction_counts_nan_and_inf_as_invalid():
    values = np.array([[1.0, np.nan, 3.0, np.inf], [-np.inf, 0.0, 0.0, 0.0]])
    assert valid_fraction(values) == 5 / 8
    assert np.isnan(valid_fraction(np.array([])))


def test_precision_matches_sigma_within_chi_square_error():
    # 200 points with different true distances (precision must ignore them), 10 repeats each.
    rng = np.random.default_rng(4)
    n_rep, n_pts = 10, 200
    true_m = rng.uniform(0.5, 3.0, n_pts)
    repeats = true_m + SIGMA_M * rng.standard_normal((n_rep, n_pts))
    dof = n_pts * (n_rep - 1)
    # s_r^2 / sigma^2 ~ chi2(dof)/dof  ->  sd(s_r / sigma) ~ 1 / sqrt(2 dof)
    assert abs(precision(repeats) / SIGMA_M - 1) < 4 / np.sqrt(2 * dof)


def test_precision_distribution_is_chi_square_over_many_trials():
    rng = np.random.default_rng(5)
    trials, n_rep, n_pts = 2000, 4, 5
    dof = n_pts * (n_rep - 1)
    samples = SIGMA_M * rng.standard_normal((trials, n_rep, n_pts))
    ratio = np.array([precision(s) ** 2 for s in samples]) / SIGMA_M**2
    # mean 1 and variance 2/dof for chi2(dof)/dof; standard errors over `trials`
    assert abs(ratio.mean() - 1) < 4 * np.sqrt(2 / dof / trials)
    # standard error of a sample variance: sqrt((mu4 - var^2) / trials), with the central
    # fourth moment of chi2(k) / k being 12 (k + 4) / k^3
    var_se = np.sqrt((12 * (dof + 4) / dof**3 - (2 / dof) ** 2) / trials)
    assert abs(ratio.var(ddof=1) - 2 / dof) < 4 * var_se
    # and the whole distribution: Kolmogorov-Smirnov against chi2(dof)/dof
    assert stats.kstest(ratio * dof, stats.chi2(dof).cdf).pvalue > 1e-3


def test_precision_along_another_axis_equals_transposed():
    rng = np.random.default_rng(6)
    repeats = rng.standard_normal((7, 30))
    assert precision(repeats.T, axis=1) == pytest.approx(precision(repeats), rel=1e-14)
    assert precision(repeats.T, axis=-1) == pytest.approx(precision(repeats), rel=1e-14)


def test_precision_pools_by_degrees_of_freedom_with_missing_repeats():
    repeats = np.array(
        [
            [1.0, 10.0, 5.0, 7.0],
            [2.0, np.nan, 6.0, np.nan],
            [4.0, 12.0, np.nan, np.nan],
            [5.0, 16.0, 9.0, np.nan],
        ]
    )
    num = den = 0.0
    for column in repeats.T:
        good = column[np.isfinite(column)]
        if good.size >= 2:
            num += (good.size - 1) * np.var(good, ddof=1)
            den += good.size - 1
    assert precision(repeats) == pytest.approx(np.sqrt(num / den), rel=1e-14)


def test_temporal_noise_matches_numpy_and_masks_short_columns():
    rng = np.random.default_rng(7)
    frames = SIGMA_M * rng.standard_normal((12, 6, 8))
    np.testing.assert_allclose(temporal_noise(frames), np.std(frames, axis=0, ddof=1), rtol=1e-12)
    frames[:11, 0, 0] = np.nan  # a single valid frame: undefined
    frames[:5, 1, 1] = np.nan
    noise = temporal_noise(frames)
    assert noise.shape == (6, 8)
    assert np.isnan(noise[0, 0])
    assert noise[1, 1] == pytest.approx(np.std(frames[5:, 1, 1], ddof=1), rel=1e-12)
    np.testing.assert_allclose(
        temporal_noise(frames, ddof=0)[2:], np.std(frames[:, 2:], axis=0), rtol=1e-12
    )


def test_summarize_errors_values():
    rng = np.random.default_rng(8)
    n = 40000
    errors = BIAS_M + SIGMA_M * rng.standard_normal(n)
    errors[:1000] = np.nan
    s = summarize_errors(errors)
    good = errors[1000:]
    assert (s["count"], s["n_total"], s["n_invalid"]) == (n - 1000, n, 1000)
    assert s["valid_fraction"] == (n - 1000) / n
    assert s["mean_m"] == pytest.approx(good.mean(), rel=1e-12)
    assert s["std_m"] == pytest.approx(good.std(ddof=1), rel=1e-12)
    assert s["rmse_m"] == pytest.approx(np.sqrt(np.mean(good**2)), rel=1e-12)
    assert s["median_m"] == pytest.approx(np.median(good), rel=1e-12)
    # p95 of |N(0, s)| is 1.95996 s; with a bias it is the 0.95 quantile of a folded normal.
    folded = stats.foldnorm(BIAS_M / SIGMA_M, scale=SIGMA_M)
    q = folded.ppf(0.95)
    se = np.sqrt(0.95 * 0.05 / good.size) / folded.pdf(q)  # standard error of a sample quantile
    assert abs(s["p95_abs_m"] - q) < 4 * se


def test_summarize_errors_of_nothing_valid():
    s = summarize_errors([np.nan, np.inf])
    assert s["count"] == 0 and s["n_invalid"] == 2 and s["valid_fraction"] == 0.0
    for key in ("mean_m", "std_m", "rmse_m", "median_m", "p95_abs_m"):
        assert np.isnan(s[key])
    one = summarize_errors([0.01])
    assert one["mean_m"] == 0.01 and np.isnan(one["std_m"])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: precision(np.ones((1, 5))), "at least 2 repeats"),
        (lambda: precision(np.ones((3, 5)), axis=2), "axis=2 is out of range"),
        (lambda: precision(1.0), "scalar"),
        (lambda: temporal_noise(np.ones(1)), "at least 2 repeats"),
        (lambda: temporal_noise(np.ones((3, 2)), ddof=-1), "ddof=-1"),
        (lambda: trueness(["a", "b"]), "errors_m="),
        (lambda: rmse([[1.0], [2.0, 3.0]]), "errors_m="),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()

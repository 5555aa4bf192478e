"""Weighted least squares with fixed offsets: degrees of freedom and the covariance scale.

Model: ``r_i = o_g(i) + k x_i + noise``, one free offset per group (a fixed-effect term) and one
dense slope, ``G`` groups of ``m`` points. With correct sigmas, chi2 follows a chi-square law of
``n - 1 - G`` degrees of freedom (each offset uses one), so ``chi2 / dof`` is 1 within
``sqrt(2 / dof)``. When the given sigmas are too small by a factor ``s``, ``Fit.cov`` is scaled by
``chi2 / dof`` (~ ``s^2``), so the slope's standard error is the true one,
``sigma_true / sqrt(sum (x - mean_g x)^2)`` (within-group spread of x).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tofeval.fit.least_squares import Term, fit_model

G, M = 500, 4  # groups and points per group
K_TRUE = 0.003


def _problem(sigma_true, rng):
    n = G * M
    group = np.repeat(np.arange(G), M)
    x = rng.uniform(-1.0, 1.0, n)
    offsets = rng.normal(0.0, 0.01, G)
    r = offsets[group] + K_TRUE * x + rng.normal(0.0, sigma_true, n)
    points = pd.DataFrame({"residual_m": r})
    terms = [Term("slope", x[:, None], None, None, ("k",)),
             Term("pixel", np.zeros((n, 0)), group.astype(np.int64), None, ())]
    return points, terms, x, group


def _within_sxx(x, group):
    mean = np.bincount(group, x) / np.bincount(group)
    return float(np.sum((x - mean[group]) ** 2))


def test_chi2_per_dof_counts_the_fixed_offsets():
    sigma = 0.002
    points, terms, _, _ = _problem(sigma, np.random.default_rng(21))
    fit = fit_model(points, np.full(len(points), sigma), terms)
    dof = G * M - 1 - G
    assert fit.dof == dof
    assert fit.chi2_per_dof == pytest.approx(1.0, abs=4 * np.sqrt(2 / dof))
    assert fit.offsets["pixel"].shape == (G,)


def test_covariance_is_scaled_when_the_given_sigmas_are_too_small():
    sigma_true, sigma_given = 0.004, 0.002
    points, terms, x, group = _problem(sigma_true, np.random.default_rng(22))
    fit = fit_model(points, np.full(len(points), sigma_given), terms)
    dof = G * M - 1 - G
    se_true = sigma_true / np.sqrt(_within_sxx(x, group))
    se_fit = float(np.sqrt(fit.cov[fit.slices["slope"], fit.slices["slope"]][0, 0]))
    # sqrt(chi2 / dof) has a relative sd of 1 / sqrt(2 dof) = 1.8 %; 4 of them
    assert se_fit == pytest.approx(se_true, rel=4 / np.sqrt(2 * dof))
    assert abs(float(fit.coef["slope"][0]) - K_TRUE) < 4 * se_true

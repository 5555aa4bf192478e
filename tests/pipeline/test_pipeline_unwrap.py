"""Dual-frequency unwrapping: exact noise-free, an oracle search, Monte Carlo gross-error rates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import c

from tofeval.errors import InputError
from tofeval.pipeline import (
    coprime_ratio,
    distance_to_phase_rad,
    gross_error_probability,
    gross_error_probability_bound,
    unambiguous_range_m,
    unwrap_two_frequency,
    wrap_phase,
)

F1, F2 = 100e6, 80e6
D = c / (2 * 20e6)  # 7.49 m


def test_unambiguous_range_and_ratio():
    assert unambiguous_range_m(100e6) == pytest.approx(c / 2e8, rel=1e-15)
    assert unambiguous_range_m([F1, F2]) == pytest.approx(D, rel=1e-15)
    assert pytest.approx(7.4948, abs=1e-4) == D
    assert unambiguous_range_m([80e6, 16e6, 120e6]) == pytest.approx(18.737, abs=1e-3)  # Kinect v2
    assert coprime_ratio(F1, F2) == (5, 4)
    assert coprime_ratio(F2, F1) == (4, 5)
    assert coprime_ratio(60e6, 80e6) == (3, 4)
    with pytest.raises(InputError) as err:
        coprime_ratio(100e6, 99.9e6)  # 1000 : 999
    assert err.value.source == "frequencies_hz" and "1000:999" in str(err.value)
    with pytest.raises(InputError):
        unambiguous_range_m([100e6, -1.0])


@pytest.mark.parametrize(("f1", "f2"), [(F1, F2), (F2, F1), (60e6, 80e6)])
def test_noise_free_unwrap_exact_over_whole_range(f1, f2):
    d_amb = unambiguous_range_m([f1, f2])
    d = np.linspace(0.0, d_amb, 100_000, endpoint=False)
    p1 = distance_to_phase_rad(d, f1, wrap=True)
    p2 = distance_to_phase_rad(d, f2, wrap=True)
    for combine in ("high", "weighted"):
        u = unwrap_two_frequency(p1, p2, f1, f2, combine=combine)
        np.testing.assert_allclose(u.distance_m, d, atol=1e-9, rtol=0)
        assert np.max(np.abs(u.residual_m)) < 1e-9
    # wrap counts (away from the exact wrap points, where either count is right)
    for n, f in ((u.n1, f1), (u.n2, f2)):
        x = d / (c / (2 * f))
        away = np.abs(x - np.round(x)) > 1e-9
        np.testing.assert_array_equal(n[away], np.floor(x[away]).astype(int))


def test_search_matches_brute_force_oracle():
    # Noisy phases: the fast nearest-member search equals minimising |d1 - d2| over all pairs.
    rng = np.random.default_rng(4)
    n = 20_000
    d = rng.uniform(0, D, n)
    p1 = wrap_phase(distance_to_phase_rad(d, F1) + rng.normal(0, 0.6, n))
    p2 = wrap_phase(distance_to_phase_rad(d, F2) + rng.normal(0, 0.6, n))
    u = unwrap_two_frequency(p1, p2, F1, F2)
    r1, r2 = c / (2 * F1), c / (2 * F2)
    n1 = np.arange(5)[:, None, None]
    n2 = np.arange(4)[None, :, None]
    gap = np.abs(r1 * (p1 / (2 * np.pi) + n1) - r2 * (p2 / (2 * np.pi) + n2))  # (5, 4, n)
    flat = gap.reshape(20, n).argmin(axis=0)
    np.testing.assert_array_equal(u.n1, flat // 4)
    np.testing.assert_array_equal(u.n2, flat % 4)
    np.testing.assert_allclose(np.abs(u.residual_m), gap.reshape(20, n).min(axis=0), atol=1e-12)


def test_nan_phase_gives_nan():
    u = unwrap_two_frequency(np.array([np.nan, 1.0]), np.array([1.0, 0.8]), F1, F2)
    assert np.isnan(u.distance_m[0]) and u.n1[0] == -1 and u.n2[0] == -1
    assert np.isfinite(u.distance_m[1])


def test_weighted_combination_variance():
    # Equal phase noise: weights f^2 give var = 1 / sum(1 / var_i), var_i = (c s / 4 pi f)^2.
    rng = np.random.default_rng(5)
    n, s = 200_000, 0.02
    d = rng.uniform(1.0, 6.0, n)
    p1 = wrap_phase(distance_to_phase_rad(d, F1) + rng.normal(0, s, n))
    p2 = wrap_phase(distance_to_phase_rad(d, F2) + rng.normal(0, s, n))
    high = unwrap_two_frequency(p1, p2, F1, F2).distance_m - d
    wtd = unwrap_two_frequency(p1, p2, F1, F2, combine="weighted").distance_m - d
    var1, var2 = ((c * s / (4 * np.pi * f)) ** 2 for f in (F1, F2))
    tol = 4 * np.sqrt(2 / n)  # 4 sigma of a variance estimate
    assert np.var(high) / var1 == pytest.approx(1, abs=tol)
    assert np.var(wtd) / (1 / (1 / var1 + 1 / var2)) == pytest.approx(1, abs=tol)


def _monte_carlo_rate(sigma_rad, n, rng, lo=0.0, hi=1.0):
    d = rng.uniform(lo * D, hi * D, n)
    p1 = wrap_phase(distance_to_phase_rad(d, F1) + rng.normal(0, sigma_rad, n))
    p2 = wrap_phase(distance_to_phase_rad(d, F2) + rng.normal(0, sigma_rad, n))
    u = unwrap_two_frequency(p1, p2, F1, F2)
    # a wrong pair is off by >= one wrap of f1 (1.5 m); noise alone is < 0.1 m here
    return int(np.count_nonzero(np.abs(u.distance_m - d) > c / (4 * F1)))


# Phase-noise sigmas spanning gross-error rates ~1e-3 .. ~0.3 over the interior of the range.
LEVELS = [0.15, 0.2, 0.3, 0.45]


def test_gross_error_rate_matches_refined_estimate_interior():
    """Interior (5 %..95 % of D): MC = refined within 3 binomial sigma, and below the bound."""
    rng = np.random.default_rng(6)
    n = 400_000
    for s in LEVELS:
        k = _monte_carlo_rate(s, n, rng, 0.05, 0.95)
        p = float(gross_error_probability(s, s, 5, 4, range_fraction=(0.05, 0.95)))
        bound = float(gross_error_probability_bound(s, s, 5, 4))
        sd = np.sqrt(n * p * (1 - p))
        assert abs(k - n * p) < 3 * sd, (s, k / n, p)
        # the missing neighbours of m = 4 and m = -3 make the refined rate lower than the bound
        assert p < bound
        if s >= 0.3:  # there the gap bound - refined exceeds 3 sigma of the MC count
            assert k < n * bound - 3 * np.sqrt(n * bound * (1 - bound)), (s, k / n, bound)


def test_gross_error_rate_whole_range_includes_range_ends():
    """Uniform over [0, D): near 0 and D a phase wraps out of the search set (rate ~ s)."""
    rng = np.random.default_rng(7)
    n = 400_000
    for s in (0.05, 0.15, 0.3):
        k = _monte_carlo_rate(s, n, rng)
        p = float(gross_error_probability(s, s, 5, 4))
        assert abs(k - n * p) < 3 * np.sqrt(n * p * (1 - p)), (s, k / n, p)


@pytest.mark.parametrize("s", [0.02, 0.05])
def test_refined_estimate_small_noise_limit_is_the_range_ends(s):
    """At small noise only the range ends fail: an analytic integral, independent of the code.

    Near d = 0 the pair is out of the search set iff e1 < -Phi1 or e2 < -Phi2 (Phi_i = 2 pi N_i u),
    near d = D symmetrically, so
    P = 2 s / 2pi [(1/N1 + 1/N2) / sqrt(2 pi) - int_0^inf Q(N1 t) Q(N2 t) dt].
    The classic figure is ~1e-22 (s = 0.05) to 1e-133 (s = 0.02).
    """
    from scipy.integrate import quad
    from scipy.stats import norm

    overlap = quad(lambda t: norm.sf(5 * t) * norm.sf(4 * t), 0, np.inf)[0]
    ends = 2 * s / (2 * np.pi) * ((1 / 5 + 1 / 4) / np.sqrt(2 * np.pi) - overlap)
    assert float(gross_error_probability(s, s, 5, 4)) == pytest.approx(ends, rel=1e-9)
    assert float(gross_error_probability_bound(s, s, 5, 4)) < 1e-20


def test_refined_estimate_properties():
    assert float(gross_error_probability(0.0, 0.0, 5, 4)) == 0.0
    # unequal noise, each role as the outer integration variable, against Monte Carlo
    rng = np.random.default_rng(8)
    n = 200_000
    for s1, s2 in ((0.1, 0.3), (0.35, 0.1), (0.0, 0.3)):
        d = rng.uniform(0, D, n)
        p1 = wrap_phase(distance_to_phase_rad(d, F1) + rng.normal(0, s1, n))
        p2 = wrap_phase(distance_to_phase_rad(d, F2) + rng.normal(0, s2, n))
        k = np.count_nonzero(np.abs(unwrap_two_frequency(p1, p2, F1, F2).distance_m - d) > 0.75)
        p = float(gross_error_probability(s1, s2, 5, 4))
        assert abs(k - n * p) < 3 * np.sqrt(n * p * (1 - p)), (s1, s2, k / n, p)
    with pytest.raises(InputError):
        gross_error_probability(-0.1, 0.1, 5, 4)
    with pytest.raises(InputError):
        gross_error_probability(0.1, 0.1, 5, 4, range_fraction=(0.5, 0.5))

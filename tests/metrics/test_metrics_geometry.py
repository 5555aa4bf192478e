"""metrics.geometry: plane and sphere fits against noiseless truth and noise statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, stats
from scipy.spatial.transform import Rotation

from metrics.geometry import (
    fit_plane,
    fit_sphere,
    flatness_error,
    point_to_plane_distances,
    sphere_probing_errors,
)

SIGMA_M = 0.001


def expected_range(n: int) -> float:
    """E[max - min] of n standard normal samples (d2(n)), by integration."""

    def integrand(x: float) -> float:
        return 1.0 - stats.norm.cdf(x) ** n - stats.norm.sf(x) ** n

    value, _ = integrate.quad(integrand, -12, 12, limit=200, points=[0.0])
    return value


def plane_points(rng, n, *, side_m=1.0, normal=(0.2, -0.1, -1.0), distance_m=2.0, sigma_m=0.0):
    """n points uniform on a square of the plane n.x + d = 0 (d > 0), Gaussian noise along n."""
    normal = np.asarray(normal, dtype=float)
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = rng.uniform(-side_m / 2, side_m / 2, size=(n, 2))
    centre = -distance_m * normal  # n.c + d = -d + d = 0
    noise = sigma_m * rng.standard_normal(n)
    return centre + uv[:, :1] * e1 + uv[:, 1:] * e2 + noise[:, None] * normal, normal, distance_m


def test_fit_plane_noiseless_tilted_plane_exact_and_oriented_to_the_camera():
    rng = np.random.default_rng(10)
    points, normal, d = plane_points(rng, 50)
    n_fit, d_fit, residuals = fit_plane(points)
    np.testing.assert_allclose(n_fit, normal, atol=1e-12)
    assert d_fit == pytest.approx(d, abs=1e-12)
    assert np.max(np.abs(residuals)) < 1e-12
    # the normal points from the plane towards the origin: the origin has a positive distance
    assert point_to_plane_distances(np.zeros((1, 3)), n_fit, d_fit)[0] > 0


def test_fit_plane_through_origin_gets_a_deterministic_sign():
    points = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    normal, d, _ = fit_plane(points)
    np.testing.assert_array_equal(normal, [0.0, 0.0, 1.0])
    assert d == 0.0
    normal_flipped, _, _ = fit_plane(points[::-1] * [1, -1, 1])
    np.testing.assert_array_equal(normal_flipped, normal)


def test_plane_fit_normal_error_and_flatness_follow_the_noise():
    # N points uniform on a square of side a, noise sigma along the normal: each tilt component
    # has variance sigma^2 / (N a^2 / 12), so E[angle^2] = 24 sigma^2 / (N a^2); angle^2 is a
    # scaled chi2(2), relative sd 1 per trial.
    rng = np.random.default_rng(11)
    trials, n, side = 400, 400, 1.0
    angles_sq = np.empty(trials)
    offsets = np.empty(trials)
    flatness = np.empty(trials)
    for i in range(trials):
        points, normal, d = plane_points(rng, n, side_m=side, sigma_m=SIGMA_M)
        n_fit, d_fit, residuals = fit_plane(points)
        angles_sq[i] = np.arctan2(np.linalg.norm(np.cross(n_fit, normal)), n_fit @ normal) ** 2
        offsets[i] = d_fit - d
        flatness[i] = flatness_error(points)
        assert flatness[i] == pytest.approx(np.ptp(residuals), rel=1e-12)
    expected_angle_sq = 24 * SIGMA_M**2 / (n * side**2)
    assert abs(angles_sq.mean() / expected_angle_sq - 1) < 4 / np.sqrt(trials)
    # the plane passes through the centroid: d is off by the mean noise, sd sigma / sqrt(N)
    # (plus the tilt times the centroid's in-plane offset, of the same order: allow 2x)
    assert abs(offsets.mean()) < 4 * SIGMA_M / np.sqrt(n * trials)
    assert offsets.std(ddof=1) < 2 * SIGMA_M / np.sqrt(n)
    # flatness F/sigma ~ range of N normals, shrunk by about 3/(2N) for the 3 fitted parameters
    d2 = expected_range(n)
    # sanity checks of the integral: d2(2) = 2 / sqrt(pi) exactly; d2(500) = 6.073 (tables)
    assert expected_range(2) == pytest.approx(2 / np.sqrt(np.pi), rel=1e-9)
    assert expected_range(500) == pytest.approx(6.073, abs=0.001)
    se = flatness.std(ddof=1) / np.sqrt(trials)
    assert abs(flatness.mean() - SIGMA_M * d2) < 4 * se + SIGMA_M * d2 * 3 / (2 * n)


def test_point_to_plane_distances_normalises_the_normal():
    points = np.array([[0.0, 0.0, 5.0], [1.0, 2.0, -1.0], [np.nan, 0.0, 0.0]])
    distances = point_to_plane_distances(points, [0.0, 0.0, 4.0], -8.0)  # z = 2
    np.testing.assert_allclose(distances[:2], [3.0, -3.0], atol=1e-15)
    assert np.isnan(distances[2])


def test_fit_plane_degenerate_inputs_give_nan():
    for pts in (np.zeros((0, 3)), np.ones((2, 3)), np.outer(np.arange(5.0), [1.0, 2.0, 3.0])):
        normal, d, residuals = fit_plane(pts)
        assert np.all(np.isnan(normal)) and np.isnan(d)
        assert residuals.shape == (len(pts),) and np.all(np.isnan(residuals))
        assert np.isnan(flatness_error(pts))


def cap_points(rng, n, *, radius_m, centre_m, half_angle_deg, sigma_m=0.0):
    """n points uniform on a spherical cap facing the camera at the origin, radial noise."""
    half = np.radians(half_angle_deg)
    cos_t = rng.uniform(np.cos(half), 1.0, n)  # uniform in area
    phi = rng.uniform(0, 2 * np.pi, n)
    sin_t = np.sqrt(1 - cos_t**2)
    axis_dirs = np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), -cos_t])  # toward -z
    r = radius_m + sigma_m * rng.standard_normal(n)
    return np.asarray(centre_m) + r[:, None] * axis_dirs, axis_dirs


def test_fit_sphere_noiseless_cap_exact():
    rng = np.random.default_rng(12)
    centre = np.array([0.1, -0.05, 1.0])
    points, _ = cap_points(rng, 300, radius_m=0.05, centre_m=centre, half_angle_deg=40)
    c, r, residuals = fit_sphere(points)
    np.testing.assert_allclose(c, centre, atol=1e-10)
    assert r == pytest.approx(0.05, abs=1e-10)
    assert np.max(np.abs(residuals)) < 1e-10


def test_sphere_probing_errors_within_noise():
    # Radius sd from the Gauss-Newton covariance at the truth: cov = sigma^2 (J^T J)^-1 with
    # rows J_i = [-u_i, -1]. P_S = 2 (r - R) has sd 2 sd_r; P_F ~ range of N normals.
    rng = np.random.default_rng(13)
    radius, centre, n, trials = 0.05, np.array([0.0, 0.02, 1.2]), 1000, 100
    size = np.empty(trials)
    form = np.empty(trials)
    predicted_sd_r = []
    for i in range(trials):
        points, dirs = cap_points(
            rng, n, radius_m=radius, centre_m=centre, half_angle_deg=70, sigma_m=SIGMA_M
        )
        result = sphere_probing_errors(points, radius_true_m=radius)
        size[i], form[i] = result["P_S"], result["P_F"]
        assert result["radius_m"] == pytest.approx(radius + result["P_S"] / 2, abs=1e-15)
        assert result["n_points"] == n
        jac = np.column_stack([-dirs, -np.ones(n)])
        predicted_sd_r.append(SIGMA_M * np.sqrt(np.linalg.inv(jac.T @ jac)[3, 3]))
    sd_size = 2 * np.mean(predicted_sd_r)
    assert abs(size.mean()) < 4 * sd_size / np.sqrt(trials)  # unbiased (the LM refinement)
    # sample sd against prediction: relative error of a sample sd is 1 / sqrt(2 (T - 1))
    assert abs(size.std(ddof=1) / sd_size - 1) < 4 / np.sqrt(2 * (trials - 1))
    d2 = expected_range(n)
    se = form.std(ddof=1) / np.sqrt(trials)
    assert abs(form.mean() - SIGMA_M * d2) < 4 * se + SIGMA_M * d2 * 4 / (2 * n)


def test_fit_sphere_keeps_residuals_aligned_with_invalid_rows():
    rng = np.random.default_rng(14)
    points, _ = cap_points(rng, 100, radius_m=0.1, centre_m=[0, 0, 1], half_angle_deg=80)
    points[[3, 50], 1] = np.nan
    _c, r, residuals = fit_sphere(points)
    assert np.isnan(residuals[[3, 50]]).all() and np.isfinite(np.delete(residuals, [3, 50])).all()
    assert r == pytest.approx(0.1, abs=1e-10)
    assert sphere_probing_errors(points)["n_points"] == 98
    assert np.isnan(sphere_probing_errors(points)["P_S"])


def test_fit_sphere_is_rotation_invariant():
    rng = np.random.default_rng(15)
    points, _ = cap_points(
        rng, 400, radius_m=0.05, centre_m=[0, 0, 1], half_angle_deg=60, sigma_m=SIGMA_M
    )
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5])
    c0, r0, _ = fit_sphere(points)
    c1, r1, _ = fit_sphere(rot.apply(points))
    assert r1 == pytest.approx(r0, abs=1e-12)
    np.testing.assert_allclose(c1, rot.apply(c0), atol=1e-12)


def test_fit_sphere_degenerate_inputs_give_nan():
    coplanar = np.column_stack([np.random.default_rng(16).uniform(size=(20, 2)), np.ones(20)])
    for pts in (np.zeros((3, 3)), coplanar, np.ones((10, 3))):
        c, r, residuals = fit_sphere(pts)
        assert np.isnan(r) and np.all(np.isnan(c)) and np.all(np.isnan(residuals))
        e = sphere_probing_errors(pts, radius_true_m=0.1)
        assert np.isnan(e["P_F"]) and np.isnan(e["P_S"]) and e["n_points"] == 0


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: fit_plane(np.ones((5, 2))), r"shape \(5, 2\), expected \(N, 3\)"),
        (lambda: fit_sphere(np.ones(3)), r"shape \(3,\)"),
        (lambda: point_to_plane_distances(np.ones((2, 3)), [0, 0, 0], 1.0), "zero length"),
        (lambda: point_to_plane_distances(np.ones((2, 3)), [0, 1], 1.0), "normal="),
        (lambda: point_to_plane_distances(np.ones((2, 3)), [0, 0, 1], np.nan), "d=nan"),
        (lambda: sphere_probing_errors(np.ones((5, 3)), radius_true_m=-1), "radius_true_m"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()

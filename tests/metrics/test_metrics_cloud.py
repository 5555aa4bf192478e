"""metrics.cloud: spacing, coverage and distances against grids and brute force; pose errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from metrics.cloud import (
    axis_angle_error_deg,
    cloud_to_reference_distances,
    coverage,
    density_per_m2,
    nearest_neighbour_spacing,
    rms,
    rotation_angle_deg,
    rotation_error_deg,
    translation_error_mm,
)

H_M = 0.005  # grid spacing


def grid(n_x: int, n_y: int, h: float = H_M, z: float | None = None) -> np.ndarray:
    xy = np.stack(np.meshgrid(np.arange(n_x) * h, np.arange(n_y) * h), axis=-1).reshape(-1, 2)
    return xy if z is None else np.column_stack([xy, np.full(len(xy), z)])


def test_spacing_of_a_grid_is_the_pitch():
    points = grid(40, 30, z=1.0)
    assert nearest_neighbour_spacing(points) == pytest.approx(H_M, rel=1e-12)
    assert nearest_neighbour_spacing(points, statistic="median") == pytest.approx(H_M, rel=1e-12)


def test_spacing_matches_brute_force_and_ignores_invalid_rows():
    rng = np.random.default_rng(30)
    points = rng.uniform(size=(300, 3))
    distances = cdist(points, points)
    np.fill_diagonal(distances, np.inf)
    nearest = distances.min(axis=1)
    with_nan = np.vstack([points, [[np.nan, 0.0, 0.0]]])
    assert nearest_neighbour_spacing(with_nan) == pytest.approx(nearest.mean(), rel=1e-12)
    assert nearest_neighbour_spacing(points, statistic="median", workers=2) == pytest.approx(
        np.median(nearest), rel=1e-12
    )
    assert np.isnan(nearest_neighbour_spacing(points[:1]))


def test_density_counts_valid_points_per_area():
    points = grid(20, 10, z=2.0)  # 200 points over (19 h) x (9 h) ... per the area given
    points[:10] = np.nan
    assert density_per_m2(points, 0.5) == pytest.approx(190 / 0.5)


def test_coverage_of_a_grid_by_itself_and_by_a_random_half():
    samples = grid(60, 60)
    assert coverage(samples, samples, 0.1 * H_M) == 1.0
    # keep each grid point with p = 0.5; with r < h/2 a sample is covered only by itself
    rng = np.random.default_rng(31)
    keep = rng.random(len(samples)) < 0.5
    got = coverage(samples, samples[keep], 0.4 * H_M)
    assert got == keep.mean()  # exactly the kept fraction
    assert abs(got - 0.5) < 4 * np.sqrt(0.25 / len(samples))  # binomial sampling error


def test_coverage_of_a_unit_square_by_a_grid_on_its_left_half():
    # points: a grid on x in [0, 0.5], y in [0, 1]; r = 1.01 h / sqrt(2) covers that strip and
    # a band beyond x = 0.5 of width between sqrt(r^2 - h^2/4) and r. Uniform samples estimate
    # the covered area with binomial error sqrt(p (1 - p) / M).
    rng = np.random.default_rng(32)
    h = 0.005
    points = grid(round(0.5 / h) + 1, round(1.0 / h) + 1, h=h)
    radius = 1.01 * h / np.sqrt(2)
    m = 40000
    samples = rng.uniform(size=(m, 2))
    got = coverage(samples, points, radius)
    low = 0.5 + np.sqrt(radius**2 - h**2 / 4)
    high = 0.5 + radius
    sigma = np.sqrt(0.25 / m)
    assert low - 4 * sigma < got < high + 4 * sigma
    # deterministic check of the left strip itself: every sample there is covered
    left = samples[samples[:, 0] <= 0.5]
    assert coverage(left, points, radius) == 1.0


def test_coverage_edge_cases():
    samples = grid(3, 3)
    assert coverage(samples, np.empty((0, 2)), 1.0) == 0.0
    assert np.isnan(coverage(np.full((2, 2), np.nan), samples, 1.0))
    # exactly at the radius counts as covered
    assert coverage([[0.0, 0.0]], [[3.0, 4.0]], 5.0) == 1.0
    assert coverage([[0.0, 0.0]], [[3.0, 4.0]], np.nextafter(5.0, 0)) == 0.0


def test_cloud_to_reference_distances_above_a_dense_plane():
    # reference: plane z = 0 sampled at pitch h; points at height z0 inside the grid: the NN
    # distance is between z0 and sqrt(z0^2 + h^2 / 2).
    rng = np.random.default_rng(33)
    reference = grid(101, 101, z=0.0)
    z0 = 0.02
    xy = rng.uniform(0.1, 0.4, size=(500, 2))
    points = np.column_stack([xy, np.full(500, z0)])
    d = cloud_to_reference_distances(points, reference)
    assert np.all(d >= z0 - 1e-15) and np.all(d <= np.sqrt(z0**2 + H_M**2 / 2) + 1e-15)
    # against brute force, with invalid rows on both sides
    points[7] = np.nan
    reference_nan = np.vstack([reference, [[np.nan, np.nan, np.nan]]])
    d = cloud_to_reference_distances(points, reference_nan, workers=2)
    brute = cdist(np.delete(points, 7, axis=0), reference).min(axis=1)
    assert np.isnan(d[7])
    np.testing.assert_allclose(np.delete(d, 7), brute, rtol=1e-12)
    assert rms(d) == pytest.approx(np.sqrt(np.mean(brute**2)), rel=1e-12)
    assert np.all(np.isnan(cloud_to_reference_distances(points, np.full((1, 3), np.nan))))


ANGLES_DEG = np.array([0.0, 1e-9, 1e-4, 0.5, 30.0, 90.0, 135.0, 179.9, 180.0])


def test_rotation_angle_of_known_rotations_including_tiny_and_half_turn():
    rng = np.random.default_rng(34)
    axes = rng.normal(size=(ANGLES_DEG.size, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    matrices = Rotation.from_rotvec(np.radians(ANGLES_DEG)[:, None] * axes).as_matrix()
    got = rotation_angle_deg(matrices)
    assert got.shape == ANGLES_DEG.shape
    np.testing.assert_allclose(got, ANGLES_DEG, rtol=1e-9, atol=1e-12)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    assert isinstance(rotation_angle_deg(matrices[4]), float)


def test_rotation_error_of_a_known_perturbation():
    rng = np.random.default_rng(35)
    true = Rotation.random(50, random_state=rng)
    delta_deg = rng.uniform(0.0, 5.0, 50)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    perturbation = Rotation.from_rotvec(np.radians(delta_deg)[:, None] * axes)
    est = perturbation * true
    got = rotation_error_deg(est.as_matrix(), true.as_matrix())
    np.testing.assert_allclose(got, delta_deg, rtol=1e-9, atol=1e-10)
    # the error is symmetric and broadcasts against a single truth
    np.testing.assert_allclose(rotation_error_deg(true.as_matrix(), est.as_matrix()), got)
    one = rotation_error_deg(est.as_matrix(), np.eye(3))
    np.testing.assert_allclose(one, est.magnitude() * 180 / np.pi, rtol=1e-9, atol=1e-10)


def test_rotation_with_nan_gives_nan_and_non_rotations_raise():
    bad = np.full((3, 3), np.nan)
    assert np.isnan(rotation_angle_deg(bad))
    stack = np.stack([np.eye(3), bad])
    np.testing.assert_array_equal(np.isnan(rotation_error_deg(stack, np.eye(3))), [False, True])
    with pytest.raises(ValueError, match="not a rotation"):
        rotation_angle_deg(2.0 * np.eye(3))
    with pytest.raises(ValueError, match="det = -1"):
        rotation_angle_deg(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 3, 3\)"):
        rotation_angle_deg(np.eye(2))
    with pytest.raises(ValueError, match="do not broadcast"):
        rotation_error_deg(np.stack([np.eye(3)] * 2), np.stack([np.eye(3)] * 3))
    # a slightly non-orthogonal matrix within atol is accepted
    nearly = np.eye(3) + 1e-8
    assert rotation_angle_deg(nearly) == pytest.approx(0.0, abs=1e-5)


def test_axis_angle_error_is_sign_invariant():
    z = np.array([0.0, 0.0, 1.0])
    assert axis_angle_error_deg(z, -z) == 0.0
    assert axis_angle_error_deg(z, [1.0, 0.0, 0.0]) == pytest.approx(90.0)
    tilt = np.radians(0.3)
    tilted = np.array([np.sin(tilt), 0.0, -np.cos(tilt)]) * 7.0  # any length, flipped sign
    assert axis_angle_error_deg(tilted, z) == pytest.approx(0.3, rel=1e-9)
    got = axis_angle_error_deg([z, -z, [0, 0, 0], [np.nan, 0, 1]], [0.0, 1.0, 1.0])
    np.testing.assert_allclose(got[:2], [45.0, 45.0])
    assert np.isnan(got[2:]).all()


def test_translation_error_mm():
    assert translation_error_mm([0.003, 0.004, 0.0], [0.0, 0.0, 0.0]) == pytest.approx(5.0)
    got = translation_error_mm([[1.0, 1.0, 1.0], [np.nan, 0.0, 0.0]], [1.0, 1.0, 1.001])
    assert got[0] == pytest.approx(1.0) and np.isnan(got[1])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: nearest_neighbour_spacing(np.ones((3, 3)), statistic="max"), "statistic="),
        (lambda: nearest_neighbour_spacing(np.ones(3)), r"shape \(3,\)"),
        (lambda: density_per_m2(np.ones((3, 3)), 0.0), "surface_area_m2=0.0"),
        (lambda: coverage(np.ones((3, 3)), np.ones((3, 2)), 1.0), "3 coordinates per point"),
        (lambda: coverage(np.ones((3, 3)), np.ones((3, 3)), -1.0), "radius_m=-1.0"),
        (lambda: cloud_to_reference_distances(np.ones((2, 2)), np.ones((2, 3))), "coordinates"),
        (lambda: axis_angle_error_deg([1.0, 0.0], [1.0, 0.0]), "axis_est has shape"),
        (lambda: translation_error_mm([1.0, 0.0, 0.0], np.ones((2, 2))), "t_true_m has shape"),
        (lambda: rotation_angle_deg(np.eye(3), atol=0), "atol=0"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()

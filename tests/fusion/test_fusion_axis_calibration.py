"""Rotation-axis calibration from a sphere (and a plane) on a simulated turntable."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from fusion_scene import Scene

import fusion as F

SIGMA_M = 0.002
TRUE_AXIS = F.RotationStage(
    [0.0, -1.0, 0.0], [0.02, 0.25, 1.5], mode="object_on_turntable"
).perturbed(tilt_deg=2.0, seed=11)


def _grid_rays(centre_dir: np.ndarray, half_deg: float, step_deg: float) -> np.ndarray:
    """A dense square ray grid (flood camera pixels) around a viewing direction."""
    u = np.deg2rad(np.arange(-half_deg, half_deg + 1e-9, step_deg))
    h0 = np.arctan2(centre_dir[0], centre_dir[2])
    v0 = np.arcsin(centre_dir[1] / np.linalg.norm(centre_dir))
    h, v = np.meshgrid(h0 + u, v0 + u)
    h, v = h.ravel(), v.ravel()
    return np.column_stack([np.cos(v) * np.sin(h), np.sin(v), np.cos(v) * np.cos(h)])


def _capture(
    mesh: o3d.geometry.TriangleMesh, rays: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    t = Scene(mesh).cast(np.zeros(3), rays)
    hit = np.isfinite(t)
    return (t[hit] + rng.normal(0.0, SIGMA_M, hit.sum()))[:, None] * rays[hit]


def _turned(mesh: o3d.geometry.TriangleMesh, angle_deg: float) -> o3d.geometry.TriangleMesh:
    """The object turned by +angle on the turntable: the inverse of the stage pose."""
    out = o3d.geometry.TriangleMesh(mesh)
    return out.transform(np.linalg.inv(TRUE_AXIS.pose(angle_deg)))


@pytest.fixture(scope="module")
def sphere_captures():
    rng = np.random.default_rng(5)
    radius = 0.05
    offset = np.cross(TRUE_AXIS.axis_direction, [0.0, 0.0, 1.0])
    centre0 = TRUE_AXIS.axis_point_m + 0.15 * offset / np.linalg.norm(offset)
    ball = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=80)
    ball.translate(centre0)
    angles = np.arange(0.0, 360.0, 30.0) + rng.normal(0.0, 0.3, 12)  # 12 captures, one turn
    rays = _grid_rays(TRUE_AXIS.axis_point_m, 9.0, 0.1)
    caps = [_capture(_turned(ball, a), rays, rng) for a in angles]
    return caps, angles, radius


def test_sphere_fit_is_exact_without_noise():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    pts = np.array([0.1, -0.2, 1.3]) + 0.07 * d[d[:, 2] < 0.2]  # a cap only
    centre, radius, rms = F.fit_sphere(pts)
    np.testing.assert_allclose(centre, [0.1, -0.2, 1.3], atol=1e-10)
    assert radius == pytest.approx(0.07, abs=1e-10) and rms < 1e-10


def test_circle_fit_is_exact_without_noise():
    stage = F.RotationStage([0.3, 1.0, 0.1], [0.1, 0.0, 1.0])
    c0 = stage.axis_point_m + np.array([0.2, 0.0, 0.05])
    pts = np.array([F.transform(c0[None], t)[0] for t in stage.poses(np.arange(0, 300, 37.0))])
    centre, normal, radius, rms, _ = F.fit_circle_3d(pts)
    assert abs(abs(normal @ stage.axis_direction) - 1.0) < 1e-12
    d = centre - stage.axis_point_m
    assert np.linalg.norm(d - (d @ stage.axis_direction) * stage.axis_direction) < 1e-9
    assert rms < 1e-10 and radius > 0


def test_axis_from_sphere_on_turntable(sphere_captures):
    caps, angles, radius = sphere_captures
    assert min(c.shape[0] for c in caps) > 500  # the visible cap of the ball in every capture
    calib = F.axis_from_sphere_captures(caps, radius_m=radius, angles_deg=angles)
    # stated tolerance 0.1 deg: the fit's own 1-sigma prediction is about 0.02 deg
    # (0.1 mm centre noise from ~900 points of 2 mm noise, 12 centres on a 15 cm circle)
    err_deg = calib.stage.axis_angle_to_deg(TRUE_AXIS)
    assert calib.axis_sigma_deg < 0.05
    assert err_deg < 0.1
    assert err_deg < 5 * calib.axis_sigma_deg
    assert TRUE_AXIS.axis_distance_to_m(calib.stage) < 1e-3
    assert calib.radius_m == pytest.approx(0.15, abs=1e-3)
    # the sphere fits are noise-limited: RMS residual = range noise x |cos(incidence)| <= 2 mm
    assert np.all(calib.target_rms_m < SIGMA_M)
    # the turn angles are measured too (relative to capture 0)
    np.testing.assert_allclose(calib.angles_deg, angles - angles[0], atol=0.1)


def test_axis_sign_follows_the_nominal_angles(sphere_captures):
    caps, angles, radius = sphere_captures
    a = F.axis_from_sphere_captures(caps, radius_m=radius, angles_deg=angles).stage.axis_direction
    b = F.axis_from_sphere_captures(caps[::-1], radius_m=radius, angles_deg=angles[::-1]).stage
    assert a @ TRUE_AXIS.axis_direction > 0.99
    assert b.axis_direction @ TRUE_AXIS.axis_direction > 0.99  # same sense: angles reversed too


def test_axis_from_planes():
    rng = np.random.default_rng(3)
    board = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.01)
    board.translate([-0.2, -0.2, -0.005])
    # a board leaning back by 40 deg, 5 cm in front of the axis: its normal sweeps a cone
    board.rotate(
        o3d.geometry.get_rotation_matrix_from_axis_angle([np.deg2rad(40.0), 0.0, 0.0]), [0, 0, 0]
    )
    board.translate(TRUE_AXIS.axis_point_m + np.array([0.0, 0.0, -0.05]))
    angles = np.linspace(-50.0, 50.0, 9)
    rays = _grid_rays(TRUE_AXIS.axis_point_m, 10.0, 0.25)
    caps = [_capture(_turned(board, a), rays, rng) for a in angles]
    calib = F.axis_from_planes(caps, angles_deg=angles)
    # the normals of ~2500-point planes are good to ~0.01 deg; 9 of them on a 40 deg cone
    # give the axis to a few hundredths of a degree: stated tolerance 0.1 deg
    assert calib.stage.axis_angle_to_deg(TRUE_AXIS) < 0.1
    # the point perpendicular to the axis: error ~ (offset noise) / sin(cone) ~ 0.1 mm
    assert TRUE_AXIS.axis_distance_to_m(calib.stage) < 1e-3
    np.testing.assert_allclose(calib.angles_deg, angles - angles[0], atol=0.2)


def test_plane_perpendicular_to_axis_cannot_calibrate():
    """A plane whose normal is the axis (the turntable top) never moves: nothing to fit."""
    normals = np.tile(TRUE_AXIS.axis_direction, (5, 1))
    with pytest.raises(ValueError, match="not determined"):
        F.axis_from_plane_normals(normals)

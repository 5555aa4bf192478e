"""The Cramer-Rao bound of a turntable angle (metrics.rotation_angle_crb_deg), checked twice
without its own formula: the range derivative by finite differences of Open3D ray casts of the
turned mesh, and the bound's meaning, by Monte Carlo: the maximum-likelihood angle (Gauss-Newton
on the ray-cast ranges of the exact mesh) from noisy ranges scatters by the bound.

Tolerances: the finite difference (a step of 2e-3 rad: the casts are float32) agrees to 1.6e-4
relative (measured for steps of 5e-4 to 4e-3 rad); 5e-4 allowed. Monte Carlo: 300 draws give
the sample standard deviation to 1 / sqrt(2 x 300) = 4.1 % (one sigma); 15 % allowed (3.7
sigma). Measured: scatter 0.0750 deg, bound 0.0809 deg; the bound without the incidence cosine
would be 0.133 deg.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from metrics.cloud import rotation_angle_crb_deg

AXIS = np.array([0.0, -0.906, -0.423])  # a turntable's axis seen from 25 deg above
AXIS /= np.linalg.norm(AXIS)
CENTRE = np.array([0.0, 0.0, 0.9])
SIGMA = 0.002


def _mesh() -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.12, 0.14)
    box.translate([-0.1, -0.06, -0.07])
    box.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle([0.3, 0.5, 0.1]), [0, 0, 0])
    ball = o3d.geometry.TriangleMesh.create_sphere(0.05, 60)
    ball.translate([0.08, -0.05, 0.02])
    mesh = box + ball
    mesh.translate(CENTRE)
    return mesh


def _turned(mesh, theta: float):
    rot = o3d.geometry.get_rotation_matrix_from_axis_angle(AXIS * theta)
    return o3d.geometry.TriangleMesh(mesh).rotate(rot, CENTRE)


def _cast(mesh, rays):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    hit = scene.cast_rays(o3d.core.Tensor(
        np.hstack([np.zeros_like(rays), rays]).astype(np.float32)))
    t = hit["t_hit"].numpy().astype(np.float64)
    return np.where(np.isfinite(t), t, np.nan), hit["primitive_normals"].numpy().astype(np.float64)


def _rays() -> np.ndarray:
    h, v = np.meshgrid(np.radians(np.linspace(-8, 8, 24)), np.radians(np.linspace(-6, 6, 18)))
    r = np.column_stack([np.sin(h.ravel()), np.sin(v.ravel()), np.ones(h.size)])
    return r / np.linalg.norm(r, axis=1)[:, None]


@pytest.fixture(scope="module")
def geometry():
    mesh = _mesh()
    rays = _rays()
    t, n = _cast(mesh, rays)
    # rays whose hit stays on one face for the finite difference and the Monte Carlo's steps
    eps = 2e-3  # float32 ray casts: t to ~1e-7 relative, so a step this large
    tp, n_p = _cast(_turned(mesh, eps), rays)
    tm, n_m = _cast(_turned(mesh, -eps), rays)
    same = (np.abs(np.einsum("ij,ij->i", n_p, n)) > 0.999) & (
        np.abs(np.einsum("ij,ij->i", n_m, n)) > 0.999)
    ok = np.isfinite(t) & np.isfinite(tp) & np.isfinite(tm) & same
    # keep rays well inside their face (a draw's ML step must not cross an edge either)
    return mesh, rays[ok], t[ok], n[ok], (tp[ok] - tm[ok]) / (2 * eps)


def test_the_range_derivative_is_that_of_the_turned_mesh(geometry):
    _, rays, t, n, dt_numeric = geometry
    assert rays.shape[0] > 200
    crb = rotation_angle_crb_deg(rays, t, n, AXIS, CENTRE, SIGMA)
    numeric = np.degrees(SIGMA / np.sqrt(np.sum(dt_numeric**2)))
    assert crb == pytest.approx(numeric, rel=5e-4)


def test_the_maximum_likelihood_angle_scatters_by_the_bound(geometry):
    mesh, rays, t, n, dt = geometry
    crb = rotation_angle_crb_deg(rays, t, n, AXIS, CENTRE, SIGMA)
    rng = np.random.default_rng(7)
    estimates = []
    for _ in range(300):
        measured = t + rng.normal(0.0, SIGMA, t.shape)
        theta = 0.0
        for _ in range(3):  # Gauss-Newton on the exact mesh's ranges (converges in 2)
            model, _ = _cast(_turned(mesh, theta), rays)
            good = np.isfinite(model)
            theta += np.sum(dt[good] * (measured[good] - model[good])) / np.sum(dt[good] ** 2)
        estimates.append(theta)
    scatter = np.degrees(np.std(estimates, ddof=1))
    assert scatter == pytest.approx(crb, rel=0.15), (scatter, crb)
    # a bound without the incidence cosine (dt = n . (a x z) alone) is clearly other
    wrong = np.degrees(SIGMA / np.sqrt(np.sum(np.einsum(
        "ij,ij->i", n, np.cross(AXIS, rays * t[:, None] - CENTRE)) ** 2)))
    assert abs(wrong / scatter - 1) > 0.2


def test_a_surface_of_revolution_gives_no_information():
    ball = o3d.geometry.TriangleMesh.create_sphere(0.1, 80)
    ball.translate(CENTRE)
    rays = _rays()
    t, _ = _cast(ball, rays)
    z = rays * t[:, None]
    normals = (z - CENTRE) / np.linalg.norm(z - CENTRE, axis=1)[:, None]  # the exact sphere's
    assert rotation_angle_crb_deg(rays, t, normals, AXIS, CENTRE, SIGMA) > 1e5


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="rays"):
        rotation_angle_crb_deg(np.ones((3, 2)), np.ones(3), np.ones((3, 3)), AXIS, CENTRE, 0.1)
    with pytest.raises(ValueError, match="axis_direction"):
        rotation_angle_crb_deg(np.ones((3, 3)), np.ones(3), np.ones((3, 3)), [0, 0, 0], CENTRE,
                               0.1)
    with pytest.raises(ValueError, match="sigma_m"):
        rotation_angle_crb_deg(np.ones((3, 3)), np.ones(3), np.ones((3, 3)), AXIS, CENTRE, -1.0)
    assert np.isnan(rotation_angle_crb_deg(np.ones((2, 3)), [np.nan, np.nan], np.ones((2, 3)),
                                           AXIS, CENTRE, 0.1))

"""Synthetic scenes and sparse spot captures for the fusion tests (Open3D ray casting).

Camera frame: OpenCV (x right, y down, z forward), metres. A DOE-like spot lattice of
``n_h x n_v`` rays at ``pitch_deg`` spacing in angle (azimuth h, elevation v), rotated in the
(h, v) plane by ``lattice_rotation_deg`` so that a pan about the vertical axis interleaves the
spots of successive captures in two dimensions. Ranges are radial distances along each ray
with Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray


def _box(size, centre, yaw_deg=0.0) -> o3d.geometry.TriangleMesh:
    w, h, d = size
    mesh = o3d.geometry.TriangleMesh.create_box(w, h, d)
    mesh.translate([-w / 2, -h / 2, -d / 2])
    rot = o3d.geometry.get_rotation_matrix_from_axis_angle([0.0, np.deg2rad(yaw_deg), 0.0])
    mesh.rotate(rot, center=[0.0, 0.0, 0.0])
    mesh.translate(centre)
    return mesh


def room_corner_scene() -> o3d.geometry.TriangleMesh:
    """Two walls in a corner ~3 m ahead, a floor 1.2 m below the camera, two boxes, a ball."""
    corner = np.array([0.2, 0.0, 3.2])
    parts = []
    for yaw in (40.0, -50.0):  # wall planes through the corner, seen obliquely
        a = np.deg2rad(yaw)
        along = np.array([np.cos(a), 0.0, -np.sin(a)])
        centre = corner + 2.5 * along * (1 if yaw > 0 else -1)
        parts.append(
            _box((5.0, 3.0, 0.05), centre + 0.025 * np.array([np.sin(a), 0, np.cos(a)]), yaw)
        )
    parts.append(_box((8.0, 0.05, 8.0), [0.0, 1.225, 3.0]))  # floor (y down)
    parts.append(_box((0.6, 0.7, 0.5), [-0.7, 1.2 - 0.35, 2.2], 25.0))
    parts.append(_box((0.4, 1.0, 0.4), [0.9, 1.2 - 0.5, 2.6], -15.0))
    ball = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=60)
    ball.translate([0.1, 0.5, 2.0])
    parts.append(ball)
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    mesh.compute_vertex_normals()
    return mesh


def spot_directions(
    n_h: int = 60, n_v: int = 45, pitch_deg: float = 1.0, lattice_rotation_deg: float = 0.0
) -> NDArray[np.float64]:
    """Unit ray directions (n_h * n_v, 3) of the spot lattice in the camera frame."""
    i, j = np.meshgrid(
        np.arange(n_h) - (n_h - 1) / 2, np.arange(n_v) - (n_v - 1) / 2, indexing="xy"
    )
    g = np.deg2rad(pitch_deg) * np.column_stack([i.ravel(), j.ravel()])
    c, s = np.cos(np.deg2rad(lattice_rotation_deg)), np.sin(np.deg2rad(lattice_rotation_deg))
    h = c * g[:, 0] - s * g[:, 1]
    v = s * g[:, 0] + c * g[:, 1]
    return np.column_stack([np.cos(v) * np.sin(h), np.sin(v), np.cos(v) * np.cos(h)])


class Scene:
    """A ray-castable mesh with distance queries."""

    def __init__(self, mesh: o3d.geometry.TriangleMesh) -> None:
        self.mesh = mesh
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def cast(
        self, origins: NDArray[np.float64], directions: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        rays = np.hstack([np.broadcast_to(origins, directions.shape), directions]).astype(
            np.float32
        )
        return self._rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)

    def distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return (
            self._rc.compute_distance(o3d.core.Tensor(points.astype(np.float32)))
            .numpy()
            .astype(np.float64)
        )


@dataclass
class Captures:
    clouds: list[NDArray[np.float64]]  # each in its own camera frame (m)
    true_poses: NDArray[np.float64]  # (n, 4, 4) capture -> reference frame


def spot_captures(
    scene: Scene,
    poses: NDArray[np.float64],
    directions: NDArray[np.float64],
    *,
    sigma_m: float,
    rng: np.random.Generator,
    max_range_m: float = 8.0,
) -> list[NDArray[np.float64]]:
    """One sparse capture per pose: radial ranges with Gaussian noise along each spot ray."""
    clouds = []
    for pose in poses:
        d_ref = directions @ pose[:3, :3].T
        t = scene.cast(pose[:3, 3], d_ref)
        hit = np.isfinite(t) & (t < max_range_m)
        r = t[hit] + rng.normal(0.0, sigma_m, hit.sum())
        clouds.append(r[:, None] * directions[hit])
    return clouds

"""Scenes and ground truth: planes (analytic) and triangle meshes (Open3D ray casting).

A scene answers one question: where does a ray first hit it? ``cast(origins, directions)``
returns the hit distance along each unit direction, the unit normal there (facing the ray) and
the hit's albedo scale. Everything is in the camera frame, metres.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics
from tofeval.errors import InputError


@dataclass(frozen=True)
class Hits:
    """Ray hits: ``t`` (N,) distance along the unit ray (inf: no hit), ``normal`` (N, 3)."""

    t: NDArray[np.float64]
    normal: NDArray[np.float64]

    @property
    def hit(self) -> NDArray[np.bool_]:
        return np.isfinite(self.t)


class Scene(abc.ABC):
    """Base class: anything that can be ray cast."""

    @abc.abstractmethod
    def cast(self, origins: ArrayLike, directions: ArrayLike) -> Hits:
        """First hit of each unit ray: distance ``t`` (inf: none) and the normal facing the ray."""


@dataclass(frozen=True)
class Plane(Scene):
    """The plane ``n . x = distance_m``; n is the optical axis tilted about camera x then y.

    ``distance_m`` is the perpendicular distance from the camera centre (measurement format).
    """

    distance_m: float
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.distance_m) and self.distance_m > 0):
            msg = f"{self.distance_m=} must be positive and finite"
            raise ValueError(msg)

    @property
    def normal(self) -> NDArray[np.float64]:
        """Unit normal pointing away from the camera (+z for no tilt)."""
        ax, ay = math.radians(self.tilt_x_deg), math.radians(self.tilt_y_deg)
        rx = np.array([[1, 0, 0],
                       [0, math.cos(ax), -math.sin(ax)],
                       [0, math.sin(ax), math.cos(ax)]])
        ry = np.array([[math.cos(ay), 0, math.sin(ay)],
                       [0, 1, 0],
                       [-math.sin(ay), 0, math.cos(ay)]])
        return ry @ rx @ np.array([0.0, 0.0, 1.0])

    def cast(self, origins: ArrayLike, directions: ArrayLike) -> Hits:
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        o, d = np.broadcast_arrays(o, d)
        n = self.normal
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.distance_m - o @ n) / den
        t = np.where((t > 0) & np.isfinite(t), t, np.inf)
        normal = np.broadcast_to(-n, d.shape).copy()  # facing the camera
        return Hits(t, normal)


def read_triangle_mesh(path: str | Path, field: str):
    """An Open3D ``TriangleMesh`` read from a file, or one line naming the file and ``field``:
    missing, unreadable, a PLY header declaring more than the file holds (Open3D allocates what
    it declares), no triangle (an empty file or a point cloud), non-finite vertices, triangles
    naming missing vertices."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(p, field, "mesh file not found")
    if p.suffix.lower() == ".ply":
        from fusion.io import CloudFileError, check_ply_size

        try:
            check_ply_size(p)
        except CloudFileError as e:
            raise InputError(p, field, e.reason) from None
        except OSError as e:
            raise InputError(p, field, f"unreadable file ({e.strerror or e})") from None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(p))  # (a point cloud: a warning, said below)
    if len(mesh.triangles) == 0:
        what = (f"{len(mesh.vertices)} vertices and no triangle (a point cloud, not a mesh)"
                if len(mesh.vertices) else "no triangle could be read (empty or not a mesh: "
                "PLY/OBJ/STL expected)")
        raise InputError(p, field, what)
    verts = np.asarray(mesh.vertices)
    if not np.isfinite(verts).all():
        raise InputError(p, field, "has non-finite vertex coordinates")
    tris = np.asarray(mesh.triangles)
    if tris.min() < 0 or tris.max() >= len(verts):
        raise InputError(p, field, "has triangles that name missing vertices")
    return mesh


class Mesh(Scene):
    """A triangle mesh cast with Open3D's ``RaycastingScene`` (float32 inside: ~1e-7 relative)."""

    def __init__(self, mesh) -> None:  # open3d.geometry.TriangleMesh
        import open3d as o3d

        if len(mesh.triangles) == 0:
            msg = "mesh has no triangles"
            raise ValueError(msg)
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    @classmethod
    def from_file(cls, path: str | Path) -> Mesh:
        return cls(read_triangle_mesh(path, "scene"))

    def cast(self, origins: ArrayLike, directions: ArrayLike) -> Hits:
        import open3d as o3d

        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        o, d = np.broadcast_arrays(o, d)
        shape = d.shape[:-1]
        rays = np.concatenate([o.reshape(-1, 3), d.reshape(-1, 3)], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        # Face the normal toward the ray origin (meshes may be wound either way).
        flip = np.einsum("ij,ij->i", normal, d.reshape(-1, 3)) > 0
        normal[flip] *= -1.0
        t[~np.isfinite(t)] = np.inf
        return Hits(t.reshape(shape), normal.reshape(*shape, 3))


@dataclass(frozen=True)
class GroundTruth:
    """Per-pixel truth: ``radial_m`` (H, W) (NaN: nothing seen), ``points`` and ``normals``
    (H, W, 3)."""

    radial_m: NDArray[np.float64]
    points: NDArray[np.float64]
    normals: NDArray[np.float64]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.radial_m)


def ground_truth(scene: Scene, intrinsics: Intrinsics) -> GroundTruth:
    """Cast every pixel's ray from the camera centre."""
    rays = intrinsics.pixel_rays
    hits = scene.cast(np.zeros(3), rays.reshape(-1, 3))
    t = np.where(hits.hit, hits.t, np.nan).reshape(intrinsics.shape)
    points = t[..., None] * rays
    return GroundTruth(t, points, hits.normal.reshape(*intrinsics.shape, 3))


def scene_from_spec(spec: str, *, distance_m: float | None, tilt_x_deg: float = 0.0,
                    tilt_y_deg: float = 0.0, base: Path | None = None,
                    source: object = "scene") -> Scene:
    """``"plane"`` with a distance, or a path to a mesh (relative to ``base``)."""
    if spec == "plane":
        if distance_m is None or not math.isfinite(distance_m) or distance_m <= 0:
            raise InputError(source, "distance_m",
                             f"{distance_m!r}: a plane needs a positive distance")
        return Plane(float(distance_m), float(tilt_x_deg), float(tilt_y_deg))
    path = Path(spec) if base is None else base / spec
    return Mesh.from_file(path)

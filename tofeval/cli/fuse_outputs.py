"""What ``tofeval fuse`` adds beside its cloud: the score against a true mesh (``--truth``) and a
surface mesh of the fused cloud (``--mesh``).

- :func:`read_truth_mesh`: a triangle mesh file, refused in one line naming it when missing,
  unreadable, empty or without triangles (a point cloud);
- :func:`truth_figures`: the fused points' distances to that mesh through Open3D's
  ``RaycastingScene`` (unsigned; signed: negative inside a closed mesh), summarised by
  :func:`metrics.accuracy.summarize_errors` and :func:`metrics.cloud.rms`, and the fraction
  within a tolerance;
- :func:`surface_mesh` and :func:`write_mesh`: Poisson or ball-pivoting reconstruction of the
  fused cloud (its normals face the camera) and an atomic PLY writer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tofeval.errors import InputError

MESH_METHODS = ("poisson", "ball_pivoting")
#: fuse --truth-tolerance-mm's default: a point within it of the true surface counts as on it
DEFAULT_TRUTH_TOLERANCE_MM = 5.0
#: Poisson's octree depth (2^9 cells across the cloud: 1 mm over half a metre) and the share of
#: its vertices, the least supported by points, dropped: Poisson closes the surface across
#: regions no capture saw, and those vertices have the lowest density
POISSON_DEPTH = 9
POISSON_TRIM_QUANTILE = 0.05
#: ball-pivoting radii, in median nearest-neighbour spacings of the fused cloud
BALL_RADII_SPACINGS = (1.5, 3.0, 6.0)


def mesh_path(out: Path, mesh_out: Path | None) -> Path:
    """``--mesh-out``, else ``<out stem>.mesh.ply`` beside the fused cloud."""
    return mesh_out if mesh_out is not None else out.with_name(f"{out.stem}.mesh.ply")


def read_truth_mesh(path: Path):
    """The triangle mesh of ``--truth`` (Open3D legacy ``TriangleMesh``), or one line naming
    the file: not found, unreadable, a header declaring more than the file holds, no triangle
    (an empty file or a point cloud), non-finite vertices."""
    from tofeval.sim.scene import read_triangle_mesh

    if path.is_file() and path.suffix.lower() not in (".ply", ".obj", ".stl", ".off", ".gltf",
                                                        ".glb"):
        raise InputError(path, "--truth", "a mesh is read from .ply, .obj, .stl, .off or .gltf")
    return read_triangle_mesh(path, "--truth")


def mesh_distances(points: np.ndarray, mesh) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned and signed distances (m) from each point to the mesh (Open3D's
    ``RaycastingScene``, float32 inside: 0.1 um at a metre). The sign is negative inside the
    mesh, by ray parity: meaningful for a closed mesh only."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    q = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3))
    signed = scene.compute_signed_distance(q).numpy().astype(np.float64)
    return np.abs(signed), signed  # one query: the signed distance's size is the distance


def truth_figures(points: np.ndarray, mesh, path: Path, tolerance_m: float) -> dict[str, Any]:
    """The report's ``"truth"``: the fused cloud against the true mesh."""
    from metrics.accuracy import summarize_errors
    from metrics.cloud import rms

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    unsigned, signed = mesh_distances(pts, mesh)
    s = summarize_errors(signed)
    u = unsigned[np.isfinite(unsigned)]
    closed = bool(mesh.is_watertight())
    return {
        "mesh": str(path),
        "mesh_closed": closed,
        "points": int(u.size),
        "unsigned_median_m": float(np.median(u)) if u.size else None,
        "unsigned_rms_m": rms(u) if u.size else None,
        "unsigned_p95_m": float(np.percentile(u, 95)) if u.size else None,
        "signed_mean_m": s["mean_m"] if closed else None,
        "signed_median_m": s["median_m"] if closed else None,
        "tolerance_m": float(tolerance_m),
        "fraction_within_tolerance": float(np.mean(u <= tolerance_m)) if u.size else None,
    }


TRUTH_EXPLAINED = (
    "the fused cloud against the --truth mesh (in the reference frame: capture 0's camera "
    "frame), distances by Open3D's RaycastingScene: unsigned_* the distance to the nearest "
    "triangle (median, RMS, 95th percentile), fraction_within_tolerance the share of points "
    "within tolerance_m of the surface; signed_* the same with the sign of the side (negative "
    "inside), given only for a closed (watertight) mesh: a bias of the whole cloud, such as a "
    "range offset, shows there and not in the unsigned figures")


def surface_mesh(points: np.ndarray, normals: np.ndarray, method: str):
    """A triangle mesh of an oriented cloud (points with finite normals only) and its
    parameters for the report."""
    import open3d as o3d

    from fusion.quality import median_nn_spacing_m

    ok = np.isfinite(points).all(axis=1) & np.isfinite(normals).all(axis=1)
    pts, nrm = points[ok], normals[ok]
    if pts.shape[0] < 4:
        raise InputError("--mesh", None, f"{pts.shape[0]} fused points with a normal: too few "
                         "for a surface")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    if method == "poisson":
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
                pcd, depth=POISSON_DEPTH)
        density = np.asarray(density)
        if density.size:
            mesh.remove_vertices_by_mask(density < np.quantile(density, POISSON_TRIM_QUANTILE))
        params = {"depth": POISSON_DEPTH, "trimmed_density_quantile": POISSON_TRIM_QUANTILE}
    else:
        spacing = median_nn_spacing_m(pts)
        radii = [float(k * spacing) for k in BALL_RADII_SPACINGS]
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            pcd, o3d.utility.DoubleVector(radii))
        params = {"radii_m": radii}
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise InputError("--mesh", None, f"{method} made no triangle from {pts.shape[0]} points")
    mesh.compute_vertex_normals()
    return mesh, {"method": method, "points_used": int(pts.shape[0]), **params}


def write_mesh(path: Path, mesh, *, overwrite: bool) -> Path:
    """The mesh as binary PLY, atomically (:func:`tofeval.io.atomic_write`)."""
    import open3d as o3d

    from tofeval.io import atomic_write

    def write(tmp: Path) -> None:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            msg = f"Open3D could not write {tmp}"
            raise OSError(msg)
        # 3 float32 per vertex and a count byte + 3 int32 per face, at least
        need = 12 * len(mesh.vertices) + 13 * len(mesh.triangles)
        if tmp.stat().st_size <= need:
            msg = f"Open3D wrote {tmp.stat().st_size} of more than {need} bytes: disk full?"
            raise OSError(msg)

    return atomic_write(path, write, overwrite=overwrite)

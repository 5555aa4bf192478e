"""Merge registered captures: transform, concatenate, voxel-average duplicates, remove outliers.

Pure computation (no file I/O; writing a PLY file lives in :mod:`fusion.io`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray

from ._checks import as_clouds, as_pose, as_poses

__all__ = ["MergeInfo", "merge", "to_open3d", "transform", "voxel_average"]


def transform(points: ArrayLike, pose: ArrayLike, /) -> NDArray[np.float64]:
    """Apply a rigid 4x4 transform to points.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m. Non-finite rows stay non-finite.
    pose : array_like of shape (4, 4)
        Rigid transform ``x -> R x + t``.

    Returns
    -------
    ndarray of shape (N, 3)
        Transformed points (a new array).

    Examples
    --------
    >>> t = np.eye(4); t[:3, 3] = [1.0, 2.0, 3.0]
    >>> transform([[0.0, 0.0, 0.0]], t)
    array([[1., 2., 3.]])
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        msg = f"points must have shape (N, 3), got {pts.shape}"
        raise ValueError(msg)
    t = as_pose(pose, "pose")
    return pts @ t[:3, :3].T + t[:3, 3]


def to_open3d(points: ArrayLike, /, *, normals: ArrayLike | None = None) -> o3d.geometry.PointCloud:
    """Wrap an (N, 3) array (and optional (N, 3) normals) as an ``open3d.geometry.PointCloud``."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        msg = f"points must have shape (N, 3), got {pts.shape}"
        raise ValueError(msg)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts)))
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            msg = f"normals must have the shape of points {pts.shape}, got {nrm.shape}"
            raise ValueError(msg)
        cloud.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(nrm))
    return cloud


def voxel_average(
    points: ArrayLike, /, *, voxel_m: float
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Average the points that fall into the same cubic voxel.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m; rows with a non-finite coordinate (spots without signal) are left out.
    voxel_m : float
        Voxel edge in m (> 0). Voxels are aligned on the origin: voxel index ``floor(x / voxel_m)``.

    Returns
    -------
    averaged : ndarray of shape (M, 3)
        Mean of the points in each occupied voxel, in order of first occurrence.
    counts : ndarray of shape (M,)
        Number of input points averaged into each output point.

    Examples
    --------
    >>> pts = [[0.01, 0.02, 1.05], [0.03, 0.04, 1.05], [0.51, 0.0, 1.05], [np.nan, 0.0, 1.0]]
    >>> avg, counts = voxel_average(pts, voxel_m=0.1)  # the NaN row is left out
    >>> np.round(avg, 9).tolist(), counts.tolist()
    ([[0.02, 0.03, 1.05], [0.51, 0.0, 1.05]], [2, 1])
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        msg = f"points must have shape (N, 3), got {pts.shape}"
        raise ValueError(msg)
    if not (np.isfinite(voxel_m) and voxel_m > 0):
        msg = f"voxel_m must be a finite length > 0 in m, got {voxel_m!r}"
        raise ValueError(msg)
    pts = pts[np.isfinite(pts).all(axis=1)]
    averaged, counts, _ = _voxel_average(pts, voxel_m)
    return averaged, counts


def _voxel_average(
    pts: NDArray[np.float64], voxel_m: float
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Voxel means, counts and the index of each voxel's first input point (sorted)."""
    if pts.shape[0] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return pts.reshape(0, 3), empty, empty
    keys = np.floor(pts / voxel_m).astype(np.int64)
    _, first, inverse, counts = np.unique(
        keys, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, pts)
    order = np.argsort(first, kind="stable")
    return (sums / counts[:, None])[order], counts[order].astype(np.int64), first[order]


@dataclass(frozen=True, eq=False)
class MergeInfo:
    """What :func:`merge` did, with counts at each step.

    Attributes
    ----------
    n_input : int
        Finite input points over all captures.
    n_nonfinite : int
        Non-finite input rows dropped (spots without signal).
    n_after_voxel : int
        Points after voxel averaging (equal to ``n_input`` without voxel averaging).
    n_outliers : int
        Points removed by the statistical outlier filter.
    n_output : int
        Points returned.
    counts : ndarray of shape (n_output,)
        Number of input points averaged into each returned point.
    capture_index : ndarray of shape (n_output,)
        Capture of each returned point (the first capture in its voxel when several merged).
    """

    n_input: int
    n_nonfinite: int
    n_after_voxel: int
    n_outliers: int
    n_output: int
    counts: NDArray[np.int64]
    capture_index: NDArray[np.int64]


def merge(
    clouds: Sequence[ArrayLike],
    poses: ArrayLike | object,
    /,
    *,
    voxel_m: float | None,
    outlier_nb: int = 20,
    outlier_std: float = 2.0,
    allow_unconverged: bool = False,
) -> tuple[NDArray[np.float64], MergeInfo]:
    """Fuse registered captures into one cloud in the reference frame.

    Parameters
    ----------
    clouds : sequence of array_like of shape (N_i, 3)
        Captures, each in its own camera frame, in m. Non-finite rows (no signal) are dropped; a
        capture with no finite point is an error.
    poses : array_like of shape (n, 4, 4) or RegistrationResult
        Pose of each capture (capture frame -> reference frame). A registration result is
        accepted directly; if it did not converge, merging is refused unless
        ``allow_unconverged=True`` (never a silently wrong fused cloud).
    voxel_m : float or None
        Edge of the voxels in which duplicate points are averaged (m). ``None`` keeps every point.
        Choose it below the spacing of distinct spots and near the depth noise: points closer than
        that are measurements of the same surface spot.
    outlier_nb : int
        Neighbours used by Open3D's statistical outlier removal; 0 switches the filter off.
    outlier_std : float
        A point is removed when its mean distance to its ``outlier_nb`` neighbours exceeds the
        mean over all points by more than ``outlier_std`` standard deviations.
    allow_unconverged : bool
        Merge a non-converged registration result anyway.

    Returns
    -------
    points : ndarray of shape (M, 3)
        Fused cloud in the reference frame, in m.
    info : MergeInfo
        Counts and per-point bookkeeping.
    """
    if hasattr(poses, "converged") and hasattr(poses, "poses"):
        if not poses.converged and not allow_unconverged:
            msg = (
                "poses: the registration did not converge "
                f"({getattr(poses, 'message', '')}); pass allow_unconverged=True to merge anyway"
            )
            raise ValueError(msg)
        poses = poses.poses
    raw = list(clouds)
    n_nonfinite = sum(
        int((~np.isfinite(np.asarray(c, dtype=np.float64)).all(axis=-1)).sum()) for c in raw
    )
    checked = as_clouds(raw, "clouds")
    pose_arr = as_poses(poses, "poses", len(checked))
    if voxel_m is not None and not (np.isfinite(voxel_m) and voxel_m > 0):
        msg = f"voxel_m must be None or a finite length > 0 in m, got {voxel_m!r}"
        raise ValueError(msg)
    if not (isinstance(outlier_nb, int | np.integer) and outlier_nb >= 0):
        msg = f"outlier_nb must be an integer >= 0, got {outlier_nb!r}"
        raise ValueError(msg)
    if not (np.isfinite(outlier_std) and outlier_std > 0):
        msg = f"outlier_std must be finite and > 0, got {outlier_std!r}"
        raise ValueError(msg)

    pts = np.concatenate([transform(c, t) for c, t in zip(checked, pose_arr, strict=True)])
    capture = np.concatenate(
        [np.full(c.shape[0], i, dtype=np.int64) for i, c in enumerate(checked)]
    )
    n_input = pts.shape[0]
    if voxel_m is None:
        counts = np.ones(n_input, dtype=np.int64)
    else:
        pts, counts, first = _voxel_average(pts, voxel_m)
        capture = capture[first]
    n_after_voxel = pts.shape[0]
    if outlier_nb > 0 and n_after_voxel > outlier_nb:
        _, kept = to_open3d(pts).remove_statistical_outlier(
            nb_neighbors=int(outlier_nb), std_ratio=float(outlier_std)
        )
        kept = np.asarray(kept, dtype=np.int64)
        pts, counts, capture = pts[kept], counts[kept], capture[kept]
    info = MergeInfo(
        n_input=n_input,
        n_nonfinite=n_nonfinite,
        n_after_voxel=n_after_voxel,
        n_outliers=n_after_voxel - pts.shape[0],
        n_output=pts.shape[0],
        counts=counts,
        capture_index=capture,
    )
    return pts, info

"""Input checks shared by the fusion modules (private).

``fusion`` is a leaf package: it never imports ``tofeval``, so bad input raises the built-in
``ValueError`` (or ``TypeError``) with a message that names the argument and shows the value.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["as_angles", "as_cloud", "as_clouds", "as_pose", "as_poses", "as_unit_vector"]


def _show(value: object) -> str:
    """Short text of a value for an error message."""
    text = np.array2string(np.asarray(value), threshold=8, precision=6)
    return text if len(text) < 120 else text[:117] + "..."


def as_cloud(points: ArrayLike, name: str, *, drop_nonfinite: bool = True) -> NDArray[np.float64]:
    """Return ``points`` as a float64 array of shape (N, 3) with its non-finite rows removed.

    Raises ``ValueError`` naming ``name`` when the shape is wrong or no finite point is left (an
    empty or all-NaN capture cannot be registered or merged).
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f"{name} must have shape (N, 3), got {arr.shape}"
        raise ValueError(msg)
    if drop_nonfinite:
        arr = arr[np.isfinite(arr).all(axis=1)]
    if arr.shape[0] == 0:
        msg = f"{name} has no finite point (shape {np.shape(points)}): an empty or all-NaN capture"
        raise ValueError(msg)
    return arr


def as_clouds(clouds: Sequence[ArrayLike], name: str = "clouds") -> list[NDArray[np.float64]]:
    """Check a non-empty sequence of (N_i, 3) clouds; non-finite rows are dropped."""
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        msg = f"{name} must be a sequence of (N_i, 3) arrays, got one array of shape {clouds.shape}"
        raise ValueError(msg)
    clouds = list(clouds)
    if len(clouds) == 0:
        msg = f"{name} is empty: give at least one capture"
        raise ValueError(msg)
    return [as_cloud(c, f"{name}[{i}]") for i, c in enumerate(clouds)]


def as_pose(pose: ArrayLike, name: str, *, atol: float = 1e-6) -> NDArray[np.float64]:
    """Check a 4x4 rigid transform: finite, orthonormal rotation with det +1, last row 0 0 0 1."""
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        msg = f"{name} must be a 4x4 matrix, got shape {arr.shape}"
        raise ValueError(msg)
    if not np.isfinite(arr).all():
        msg = f"{name} contains non-finite values: {_show(arr)}"
        raise ValueError(msg)
    rot = arr[:3, :3]
    if (
        not np.allclose(rot @ rot.T, np.eye(3), atol=atol)
        or np.linalg.det(rot) < 0
        or not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    ):
        msg = f"{name} is not a rigid transform (rotation, last row 0 0 0 1): {_show(arr)}"
        raise ValueError(msg)
    return arr


def as_poses(poses: ArrayLike, name: str, n: int | None = None) -> NDArray[np.float64]:
    """Check a sequence of rigid 4x4 transforms; return an array of shape (n, 4, 4)."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        msg = f"{name} must be a sequence of 4x4 matrices, got shape {arr.shape}"
        raise ValueError(msg)
    if n is not None and arr.shape[0] != n:
        msg = f"{name} has {arr.shape[0]} poses but there are {n} captures"
        raise ValueError(msg)
    for i in range(arr.shape[0]):
        as_pose(arr[i], f"{name}[{i}]")
    return arr


def as_angles(angles_deg: ArrayLike, name: str, n: int | None = None) -> NDArray[np.float64]:
    """Check finite stage angles in degrees; return a 1-D float64 array."""
    arr = np.atleast_1d(np.asarray(angles_deg, dtype=np.float64))
    if arr.ndim != 1:
        msg = f"{name} must be one-dimensional, got shape {arr.shape}"
        raise ValueError(msg)
    if not np.isfinite(arr).all():
        msg = f"{name} contains non-finite angles: {_show(arr)}"
        raise ValueError(msg)
    if n is not None and arr.shape[0] != n:
        msg = f"{name} has {arr.shape[0]} angles but there are {n} captures"
        raise ValueError(msg)
    return arr


def as_unit_vector(vector: ArrayLike, name: str) -> NDArray[np.float64]:
    """Check a finite, non-zero 3-vector; return it normalised to unit length."""
    arr = np.asarray(vector, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        msg = f"{name} must be a finite 3-vector, got {_show(arr)}"
        raise ValueError(msg)
    norm = float(np.linalg.norm(arr))
    if norm < 1e-12:
        msg = f"{name} must be non-zero, got {_show(arr)}"
        raise ValueError(msg)
    return arr / norm

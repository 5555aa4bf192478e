"""Files at the edge of the fusion package: read point clouds, write PLY atomically."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray

from .merge import to_open3d

__all__ = ["read_points", "write_ply"]


def _umask() -> int:
    """The process's umask, read without changing it where the OS allows."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_ply(
    path: str | os.PathLike[str],
    points: ArrayLike,
    /,
    *,
    normals: ArrayLike | None = None,
    binary: bool = True,
) -> Path:
    """Write points (and optional normals) to a PLY file, atomically.

    The cloud is written to a temporary file in the destination directory and moved onto
    ``path`` with ``os.replace``, so a reader never sees a half-written file and an existing file
    is only replaced by a complete one. The file gets the mode ``0o666 & ~umask``.

    Parameters
    ----------
    path : str or path-like
        Destination; must end in ``.ply``. Its directory must exist.
    points : array_like of shape (N, 3)
        Points in m (float64 is written as double).
    normals : array_like of shape (N, 3), optional
        Unit normals.
    binary : bool
        Binary little-endian PLY (default) or ASCII.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    dest = Path(path)
    if dest.suffix.lower() != ".ply":
        msg = f"path must end in .ply, got {str(dest)!r}"
        raise ValueError(msg)
    if not dest.parent.is_dir():
        msg = f"path: directory {str(dest.parent)!r} does not exist"
        raise ValueError(msg)
    cloud = to_open3d(points, normals=normals)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.stem}.", suffix=".ply")
    os.close(fd)
    try:
        ok = o3d.io.write_point_cloud(tmp, cloud, write_ascii=not binary)
        if not ok:
            msg = f"Open3D could not write {tmp!r}"
            raise OSError(msg)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600: the mode of any new file
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return dest


def read_points(path: str | os.PathLike[str], /) -> NDArray[np.float64]:
    """Read the xyz coordinates of a point-cloud file that Open3D reads (PCD, PLY, XYZ, ...).

    Returns
    -------
    ndarray of shape (N, 3)
        Points as stored (m for the files of this project).
    """
    src = Path(path)
    if not src.is_file():
        msg = f"path: no such file {str(src)!r}"
        raise ValueError(msg)
    cloud = o3d.io.read_point_cloud(str(src))
    pts = np.asarray(cloud.points, dtype=np.float64)
    if pts.shape[0] == 0:
        msg = f"path: {str(src)!r} holds no point (unreadable or empty)"
        raise ValueError(msg)
    return pts.copy()

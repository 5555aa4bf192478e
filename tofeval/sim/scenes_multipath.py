"""Scene builders for multipath studies: triangle meshes in the camera frame (Open3D).

Camera frame (OpenCV): x to the right, y DOWN, z forward along the optical axis; metres. Every
builder returns a ``tofeval.sim.scene.Mesh`` (Open3D ``RaycastingScene`` inside) made of a few large
planar rectangles, so that the ground truth is exact and the geometry easy to reason about.

- ``floor_and_wall``: the robot-vacuum case: the camera a few cm above a floor, looking
  horizontally at a wall that stands on the floor (the paper's applications).
- ``corner``: a concave 90 degree corner between two vertical walls, its edge on the optical
  axis, each wall at 45 degrees to the view direction.
- ``build_scene(kind, **params)``: by name, for experiment configs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tofeval.errors import InputError
from tofeval.sim.scene import Mesh

SCENE_KINDS = ("floor_and_wall", "corner")


def _mesh(quads: list[ArrayLike]) -> Mesh:
    import open3d as o3d

    verts, tris = [], []
    for q in quads:
        q = np.asarray(q, dtype=np.float64)
        base = len(verts)
        verts.extend(q)
        tris += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(verts)),
                                     o3d.utility.Vector3iVector(np.asarray(tris, dtype=np.int32)))
    mesh.compute_triangle_normals()
    return Mesh(mesh)


def _positive(**values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v > 0):
            raise InputError("scene", name, f"{v!r} must be positive and finite")


def floor_and_wall(*, wall_distance_m: float = 1.0, camera_height_m: float = 0.05,
                   wall_height_m: float = 1.5, width_m: float = 6.0,
                   floor_behind_m: float = 0.2) -> Mesh:
    """A floor ``camera_height_m`` below the camera and a wall ``wall_distance_m`` ahead.

    Parameters
    ----------
    wall_distance_m : float
        Perpendicular distance from the camera centre to the wall (m).
    camera_height_m : float
        Height of the camera centre above the floor (m); robot vacuums: 3-10 cm.
    wall_height_m : float
        Height of the wall above the floor (m).
    width_m : float
        Width of floor and wall, centred on the optical axis (m).
    floor_behind_m : float
        How far the floor extends behind the camera (m).

    Returns
    -------
    Mesh
        Floor ``y = camera_height_m`` for ``z`` in ``[-floor_behind_m, wall_distance_m]``; wall
        ``z = wall_distance_m`` for ``y`` in ``[camera_height_m - wall_height_m,
        camera_height_m]``.

    Examples
    --------
    >>> s = floor_and_wall(wall_distance_m=2.0, camera_height_m=0.05)
    >>> hit = s.cast(np.zeros(3), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0]]) / [[1], [2 ** 0.5]])
    >>> np.round(hit.t, 4).tolist()  # straight ahead: the wall; 45 deg down: the floor
    [2.0, 0.0707]
    """
    _positive(wall_distance_m=wall_distance_m, camera_height_m=camera_height_m,
              wall_height_m=wall_height_m, width_m=width_m)
    if not (math.isfinite(floor_behind_m) and floor_behind_m >= 0):
        raise InputError("scene", "floor_behind_m", f"{floor_behind_m!r} must be >= 0")
    hw, d, h = width_m / 2, wall_distance_m, camera_height_m
    top = h - wall_height_m
    floor = [[-hw, h, -floor_behind_m], [hw, h, -floor_behind_m], [hw, h, d], [-hw, h, d]]
    wall = [[-hw, top, d], [hw, top, d], [hw, h, d], [-hw, h, d]]
    return _mesh([floor, wall])


def corner(*, distance_m: float = 1.0, wall_length_m: float = 3.0,
           height_m: float = 3.0) -> Mesh:
    """A concave 90 degree corner: two vertical walls meeting on the optical axis.

    Parameters
    ----------
    distance_m : float
        Distance from the camera centre to the corner edge along the optical axis (m).
    wall_length_m : float
        Horizontal length of each wall from the edge (m).
    height_m : float
        Height of the walls, centred on the camera (m).

    Returns
    -------
    Mesh
        Walls from the edge ``x = 0, z = distance_m`` towards ``(-a, distance_m - a)`` and
        ``(+a, distance_m - a)``, ``a = wall_length_m / sqrt(2)``.

    Examples
    --------
    >>> s = corner(distance_m=1.5)
    >>> float(np.round(s.cast(np.zeros(3), np.array([[0.0, 0.0, 1.0]])).t[0], 4))
    1.5
    """
    _positive(distance_m=distance_m, wall_length_m=wall_length_m, height_m=height_m)
    a = wall_length_m / math.sqrt(2.0)
    y0, y1 = -height_m / 2, height_m / 2
    d = distance_m
    left = [[0.0, y0, d], [-a, y0, d - a], [-a, y1, d - a], [0.0, y1, d]]
    right = [[0.0, y0, d], [0.0, y1, d], [a, y1, d - a], [a, y0, d - a]]
    return _mesh([left, right])


def build_scene(kind: str, /, **params: Any) -> Mesh:
    """A scene by name (``SCENE_KINDS``) with its keyword parameters.

    Raises
    ------
    InputError
        Unknown kind (the message lists the known ones) or bad parameters.
    """
    builders = {"floor_and_wall": floor_and_wall, "corner": corner}
    if kind not in builders:
        raise InputError("scene", "kind", f"{kind!r} is not one of {', '.join(SCENE_KINDS)}")
    try:
        return builders[kind](**params)
    except TypeError as e:
        raise InputError("scene", kind, f"bad parameters: {e}") from None


__all__ = ["SCENE_KINDS", "build_scene", "corner", "floor_and_wall"]

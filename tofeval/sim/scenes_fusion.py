"""Scenes for rotation-stage fusion: a furnished room corner (pan) and an object on a turntable.

Frames: every mesh here is in the *reference* camera frame, the camera frame of capture 0
(OpenCV: x right, y DOWN, z forward; metres). A capture ``i`` with pose ``T_i`` (capture frame ->
reference frame, as in :mod:`fusion.stage`) sees the scene ``T_i^-1 . mesh``
(:func:`scene_in_capture_frame`), whether the camera pans on the stage or the object turns on a
turntable: the stage's ``mode`` is in the pose.

- :func:`room_corner` : two walls meeting in a corner about 3 m ahead, a floor 1.2 m below the
  camera, two boxes and a ball (depth steps, oblique planes and a curved surface, so that every
  stage parameter shows in point-to-plane distances).
- :func:`turntable_object` : an asymmetric "figurine" (plinth, box, ball, cone) standing on a
  turntable disc, and the turntable's axis, seen from a camera looking down at it.
- :func:`interleaved_pan` : the stage axis and step that make a spot lattice of pitch ``p``
  interleave in two dimensions over ``n^2`` captures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.sim.scene import Mesh

__all__ = [
    "InterleavedPan",
    "TurntableScene",
    "interleaved_pan",
    "room_corner",
    "scene_in_capture_frame",
    "turntable_object",
]


def _positive(**values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v > 0):
            msg = f"{name}={v!r} must be positive and finite"
            raise ValueError(msg)


def _box(size_m: ArrayLike, centre_m: ArrayLike, yaw_deg: float = 0.0):
    """An Open3D box of ``size_m`` (x, y, z) centred on ``centre_m``, turned by ``yaw_deg``
    about y."""
    import open3d as o3d

    w, h, d = (float(s) for s in size_m)
    mesh = o3d.geometry.TriangleMesh.create_box(w, h, d)
    mesh.translate([-w / 2, -h / 2, -d / 2])
    rot = o3d.geometry.get_rotation_matrix_from_axis_angle([0.0, math.radians(yaw_deg), 0.0])
    mesh.rotate(rot, center=[0.0, 0.0, 0.0])
    mesh.translate(np.asarray(centre_m, dtype=np.float64))
    return mesh


def _join(parts):
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    return mesh


def room_corner(*, corner_distance_m: float = 3.2, floor_drop_m: float = 1.2,
                objects: bool = True) -> Mesh:
    """A room corner ahead of the camera, with two boxes and a ball on the floor.

    Parameters
    ----------
    corner_distance_m : float
        Distance from the camera centre to the vertical corner edge (m); the edge stands 0.2 m to
        the right of the optical axis. The walls make 40 and 50 degrees with the view direction.
    floor_drop_m : float
        Height of the camera above the floor (m); the floor is the plane ``y = floor_drop_m``.
    objects : bool
        Add a 0.6 x 0.7 x 0.5 m box, a 0.4 x 1.0 x 0.4 m column and a 0.3 m ball.

    Returns
    -------
    Mesh
        The room in the reference camera frame.

    Examples
    --------
    >>> s = room_corner(objects=False)
    >>> hit = s.cast(np.zeros(3), np.array([[0.0, 1.0, 1.0]]) / 2 ** 0.5)  # 45 deg down
    >>> round(float(hit.t[0]) / 2 ** 0.5, 6)  # meets the floor 1.2 m below the camera
    1.2
    """
    _positive(corner_distance_m=corner_distance_m, floor_drop_m=floor_drop_m)
    import open3d as o3d

    corner = np.array([0.2, 0.0, corner_distance_m])
    parts = []
    for yaw in (40.0, -50.0):  # wall planes through the corner edge, seen obliquely
        a = math.radians(yaw)
        along = np.array([math.cos(a), 0.0, -math.sin(a)])
        outward = np.array([math.sin(a), 0.0, math.cos(a)])
        centre = corner + 2.5 * along * (1 if yaw > 0 else -1) + 0.025 * outward
        parts.append(_box((5.0, 3.0, 0.05), centre, yaw))
    parts.append(_box((8.0, 0.05, 8.0), [0.0, floor_drop_m + 0.025, 3.0]))  # floor (y down)
    if objects:
        f = floor_drop_m
        parts.append(_box((0.6, 0.7, 0.5), [-0.7, f - 0.35, 0.7 * corner_distance_m], 25.0))
        parts.append(_box((0.4, 1.0, 0.4), [0.9, f - 0.5, 0.8 * corner_distance_m], -15.0))
        ball = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=60)
        ball.translate([0.1, f - 0.7, 0.62 * corner_distance_m])
        parts.append(ball)
    return Mesh(_join(parts))


@dataclass(frozen=True, eq=False)
class TurntableScene:
    """An object on a turntable, in the reference camera frame.

    Attributes
    ----------
    mesh : Mesh
        The object and the turntable disc at stage angle 0.
    axis_direction : ndarray of shape (3,)
        The turntable's axis (unit, pointing up, away from the floor).
    axis_point_m : ndarray of shape (3,)
        The centre of the turntable's top face (m), a point of the axis.
    """

    mesh: Mesh
    axis_direction: NDArray[np.float64]
    axis_point_m: NDArray[np.float64]


def turntable_object(*, distance_m: float = 0.9, elevation_deg: float = 25.0,
                     disc_radius_m: float = 0.2) -> TurntableScene:
    """An asymmetric object on a turntable disc, seen from above at ``elevation_deg``.

    The object (built in a local frame with y up and the axis on y): a 0.24 x 0.06 x 0.16 m
    plinth, a 0.12 x 0.18 x 0.08 m box standing off-centre on it, a ball of radius 0.05 m and a
    cone, so that no rotation about the axis maps it onto itself (a turntable scan of a solid of
    revolution cannot measure the stage angles). The disc (radius ``disc_radius_m``, 1 cm thick)
    turns with the object.

    Parameters
    ----------
    distance_m : float
        Distance from the camera centre to the disc centre (m).
    elevation_deg : float
        How far the camera looks down onto the disc (deg, 0: horizontal view).
    disc_radius_m : float
        Turntable radius (m).

    Returns
    -------
    TurntableScene
        Mesh and axis in the reference camera frame; the disc centre is on the optical axis.

    Examples
    --------
    >>> t = turntable_object(distance_m=1.0, elevation_deg=30.0)
    >>> np.round(t.axis_point_m, 9) + 0.0
    array([0., 0., 1.])
    >>> round(float(np.degrees(np.arccos(-t.axis_direction[1]))), 9)  # the axis leans back 30 deg
    30.0
    """
    _positive(distance_m=distance_m, disc_radius_m=disc_radius_m)
    if not (math.isfinite(elevation_deg) and 0.0 <= elevation_deg < 90.0):
        msg = f"elevation_deg={elevation_deg!r} must be in [0, 90)"
        raise ValueError(msg)
    import open3d as o3d

    disc = o3d.geometry.TriangleMesh.create_cylinder(radius=disc_radius_m, height=0.01,
                                                      resolution=72)
    disc.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle([-math.pi / 2, 0.0, 0.0]),
                center=[0.0, 0.0, 0.0])  # Open3D cylinders stand on z: turn onto y
    disc.translate([0.0, -0.005, 0.0])
    plinth = _box((0.24, 0.06, 0.16), [0.0, 0.03, 0.0], 0.0)
    tower = _box((0.12, 0.18, 0.08), [-0.05, 0.06 + 0.09, -0.02], 20.0)
    ball = o3d.geometry.TriangleMesh.create_sphere(radius=0.05, resolution=40)
    ball.translate([0.07, 0.06 + 0.05, 0.04])
    cone = o3d.geometry.TriangleMesh.create_cone(radius=0.04, height=0.1, resolution=40)
    cone.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle([-math.pi / 2, 0.0, 0.0]),
                center=[0.0, 0.0, 0.0])
    cone.translate([-0.05, 0.24, -0.02])
    local = _join([disc, plinth, tower, ball, cone])
    # local (y up) -> camera (y down, looking down by elevation at the disc centre)
    e = math.radians(elevation_deg)
    flip = np.diag([1.0, -1.0, -1.0])  # y up -> y down, keeping a right-handed frame
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(e), -math.sin(e)],
                     [0.0, math.sin(e), math.cos(e)]])  # world up -> (0, -cos e, -sin e)
    rot = tilt @ flip
    centre = np.array([0.0, 0.0, distance_m])
    local.rotate(rot, center=[0.0, 0.0, 0.0])
    local.translate(centre)
    local.compute_triangle_normals()
    local.compute_vertex_normals()
    axis = rot @ np.array([0.0, 1.0, 0.0])
    return TurntableScene(Mesh(local), axis / np.linalg.norm(axis), centre)


@dataclass(frozen=True)
class InterleavedPan:
    """Stage geometry that sweeps a spot lattice over the scene without repeating a position.

    Attributes
    ----------
    axis_direction : ndarray of shape (3,)
        Nominal pan axis in the camera frame: the camera's y axis rolled by ``roll_deg`` about z.
    step_deg : float
        Stage step between captures (deg).
    roll_deg : float
        Angle between the pan axis and the lattice's columns, ``atan(1 / n)``.
    n_captures : int
        ``n^2``, the captures of one full interleave.
    """

    axis_direction: NDArray[np.float64]
    step_deg: float
    roll_deg: float
    n_captures: int


def interleaved_pan(pitch_x_deg: float, pitch_y_deg: float, /, *, n: int,
                    whole_pitches: int = 0) -> InterleavedPan:
    """The pan that interleaves a ``pitch_x x pitch_y`` spot lattice on an ``n x n`` sub-lattice.

    Each step moves the lattice (near the image centre) by ``(m + 1/n, 1/n^2)`` of a pitch in
    (column, row), ``m = whole_pitches``, so captures ``k = n j + i`` sit at offsets
    ``(i/n, j/n + i/n^2)`` pitches modulo the lattice: all ``n^2`` offsets differ and fill the
    lattice cell evenly. The motion is perpendicular to the axis, hence the roll of the axis
    against the lattice columns by ``atan(pitch_y / (n (n m + 1) pitch_x))``. Whole pitches make
    the pan longer (``n^2 (m + 1/n)`` pitches in all), which determines the axis better from
    the same captures, at the cost of a smaller field that every capture sees.

    Parameters
    ----------
    pitch_x_deg, pitch_y_deg : float
        Lattice pitch between columns and rows (deg).
    n : int
        Interleave factor (>= 1); ``n = 1`` is a pan by whole pitches (every capture repeats the
        first one's spot positions on a flat far scene).
    whole_pitches : int
        Whole lattice pitches added to every step (>= 0).

    Returns
    -------
    InterleavedPan

    Examples
    --------
    >>> p = interleaved_pan(1.0, 1.0, n=6)
    >>> round(p.roll_deg, 6), round(p.step_deg, 6), p.n_captures
    (9.462322, 0.168966, 36)
    >>> round(interleaved_pan(1.0, 1.0, n=6, whole_pitches=1).step_deg, 6)
    1.166997
    """
    _positive(pitch_x_deg=pitch_x_deg, pitch_y_deg=pitch_y_deg)
    if int(n) != n or n < 1:
        msg = f"n={n!r} must be an integer >= 1"
        raise ValueError(msg)
    if int(whole_pitches) != whole_pitches or whole_pitches < 0:
        msg = f"whole_pitches={whole_pitches!r} must be an integer >= 0"
        raise ValueError(msg)
    dx = pitch_x_deg * (whole_pitches + 1.0 / n)
    dy = pitch_y_deg / n**2
    beta = math.atan2(dy, dx)
    axis = np.array([-math.sin(beta), math.cos(beta), 0.0])
    return InterleavedPan(axis, math.hypot(dx, dy), math.degrees(beta), int(n) ** 2)


def scene_in_capture_frame(scene: Mesh, pose: ArrayLike, /) -> Mesh:
    """The scene as capture ``i`` sees it: ``T^-1 . mesh`` for its pose ``T`` (4 x 4).

    Parameters
    ----------
    scene : Mesh
        Scene in the reference camera frame.
    pose : array_like of shape (4, 4)
        Rigid transform from the capture's camera frame into the reference frame.

    Returns
    -------
    Mesh
        A new mesh in the capture's camera frame (the input is not changed).
    """
    import copy

    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4) or not np.isfinite(t).all():
        msg = f"pose must be a finite 4 x 4 transform, got shape {t.shape}"
        raise ValueError(msg)
    mesh = copy.deepcopy(scene.mesh)
    mesh.transform(np.linalg.inv(t))
    return Mesh(mesh)

"""Point-cloud figures for fusion: spacing, density, coverage, distances and pose errors.

Points are ``ndarray of shape (N, D)`` (``D = 3`` for clouds, 2 works for planar tests) in m; a row
with a non-finite coordinate is an invalid point and is left out. Neighbour searches use
``scipy.spatial.cKDTree``; ``workers`` is passed to its queries (``-1``: all cores).

Rotations are ``ndarray of shape (..., 3, 3)`` proper rotation matrices acting on column vectors
(``x_new = R @ x``); a matrix with a non-finite entry (a failed registration) gives NaN, a finite
matrix that is not a rotation raises ``ValueError``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from metrics._checks import (
    FloatArray,
    as_float_array,
    as_points,
    broadcast_pair,
    positive_scalar,
    rms_or_nan,
    scalar_or_array,
    valid_rows,
)

__all__ = [
    "axis_angle_error_deg",
    "cloud_to_reference_distances",
    "coverage",
    "density_per_m2",
    "nearest_neighbour_spacing",
    "rms",
    "rotation_angle_crb_deg",
    "rotation_angle_deg",
    "rotation_error_deg",
    "translation_error_mm",
]


def _valid_cloud(points: ArrayLike, name: str) -> FloatArray:
    cloud = as_points(points, name, dim=None)
    return cloud[valid_rows(cloud)]


def _same_width(a: FloatArray, b: FloatArray, name_a: str, name_b: str) -> None:
    if a.shape[1] != b.shape[1]:
        msg = f"{name_a} has {a.shape[1]} coordinates per point but {name_b} has {b.shape[1]}"
        raise ValueError(msg)


def nearest_neighbour_spacing(
    points: ArrayLike,
    /,
    *,
    statistic: Literal["mean", "median"] = "mean",
    workers: int = 1,
) -> float:
    """Mean (or median) distance from each valid point to its nearest other point.

    Parameters
    ----------
    points : array_like of shape (N, D)
        Points in m; invalid rows are excluded.
    statistic : {"mean", "median"}, optional
        How the nearest-neighbour distances are summarised (default "mean").
    workers : int, optional
        Threads for the k-d tree query.

    Returns
    -------
    float
        Spacing in m; NaN with fewer than 2 valid points. Coincident points count with distance 0.

    Examples
    --------
    >>> g = np.stack(np.meshgrid(np.arange(4.0), np.arange(3.0)), axis=-1).reshape(-1, 2)
    >>> round(nearest_neighbour_spacing(0.01 * g), 12)
    0.01
    """
    if statistic not in ("mean", "median"):
        msg = f"statistic={statistic!r} must be 'mean' or 'median'"
        raise ValueError(msg)
    cloud = _valid_cloud(points, "points")
    if len(cloud) < 2:
        return float("nan")
    distances, _ = cKDTree(cloud).query(cloud, k=2, workers=workers)
    nearest = distances[:, 1]
    return float(np.mean(nearest) if statistic == "mean" else np.median(nearest))


def density_per_m2(points: ArrayLike, surface_area_m2: float, /) -> float:
    """Number of valid points per square metre of surface.

    Parameters
    ----------
    points : array_like of shape (N, D)
        Points; invalid rows are not counted.
    surface_area_m2 : float
        Area of the surface the points sample, in m^2 (> 0).

    Examples
    --------
    >>> density_per_m2(np.zeros((50, 3)), 0.25)
    200.0
    """
    area = positive_scalar(surface_area_m2, "surface_area_m2")
    return float(len(_valid_cloud(points, "points")) / area)


def coverage(
    surface_samples: ArrayLike,
    points: ArrayLike,
    radius_m: float,
    /,
    *,
    workers: int = 1,
) -> float:
    """Fraction of surface samples that have a point within ``radius_m``.

    Parameters
    ----------
    surface_samples : array_like of shape (M, D)
        A dense, uniform sampling of the true surface, in m (invalid rows excluded).
    points : array_like of shape (N, D)
        The measured cloud, in m (invalid rows excluded).
    radius_m : float
        Coverage radius in m (> 0); a sample at distance exactly ``radius_m`` is covered.
    workers : int, optional
        Threads for the k-d tree query.

    Returns
    -------
    float
        Covered fraction in [0, 1]; 0 for an empty cloud; NaN without valid surface samples.

    Notes
    -----
    With uniform surface samples, the result estimates the covered fraction of the surface
    area with binomial standard error ``sqrt(p (1 - p) / M)``.

    Examples
    --------
    >>> grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    >>> coverage(grid, grid[grid[:, 0] < 5], 0.4)
    0.5
    """
    radius = positive_scalar(radius_m, "radius_m")
    samples = _valid_cloud(surface_samples, "surface_samples")
    cloud = _valid_cloud(points, "points")
    _same_width(samples, cloud, "surface_samples", "points")
    if len(samples) == 0:
        return float("nan")
    if len(cloud) == 0:
        return 0.0
    distances, _ = cKDTree(cloud).query(
        samples, k=1, distance_upper_bound=float(np.nextafter(radius, np.inf)), workers=workers
    )
    return float(np.count_nonzero(distances <= radius) / len(samples))


def cloud_to_reference_distances(
    points: ArrayLike, reference_points: ArrayLike, /, *, workers: int = 1
) -> FloatArray:
    """Distance from every point to its nearest reference point.

    With a reference sampled much more densely than the error to be measured (spacing ``h``, so
    the sampling adds at most about ``h / 2``), this is the cloud-to-surface accuracy.

    Parameters
    ----------
    points : array_like of shape (N, D)
        Measured points in m.
    reference_points : array_like of shape (M, D)
        Dense sampling of the true surface in m; invalid rows are excluded.
    workers : int, optional
        Threads for the k-d tree query.

    Returns
    -------
    ndarray of shape (N,)
        Unsigned distances in m; NaN for invalid rows of ``points``, all NaN when no reference
        point is valid.

    Examples
    --------
    >>> cloud_to_reference_distances([[0.0, 0.0, 1.0], [np.nan, 0, 0]], [[0.0, 0.0, 0.0]])
    array([ 1., nan])
    """
    cloud = as_points(points, "points", dim=None)
    reference = _valid_cloud(reference_points, "reference_points")
    _same_width(cloud, reference, "points", "reference_points")
    out = np.full(len(cloud), np.nan)
    good = valid_rows(cloud)
    if len(reference) and np.any(good):
        out[good], _ = cKDTree(reference).query(cloud[good], k=1, workers=workers)
    return out


def rms(x: ArrayLike, /) -> float:
    """Root mean square of the finite entries of ``x`` (NaN when there are none).

    The same statistic as :func:`metrics.accuracy.rmse`, named for distances rather than errors.

    Examples
    --------
    >>> rms([1.0, -1.0, np.nan])
    1.0
    """
    return rms_or_nan(as_float_array(x, "x"))


def _rotations(R: ArrayLike, name: str, atol: float) -> tuple[FloatArray, np.ndarray]:
    """Check a stack of rotation matrices; return it and the mask of finite matrices."""
    matrices = as_float_array(R, name)
    if matrices.ndim < 2 or matrices.shape[-2:] != (3, 3):
        msg = f"{name} has shape {matrices.shape}, expected (..., 3, 3)"
        raise ValueError(msg)
    finite = np.all(np.isfinite(matrices), axis=(-2, -1))
    checked = np.where(finite[..., None, None], matrices, np.eye(3))
    gram = np.swapaxes(checked, -2, -1) @ checked
    orthogonality = np.max(np.abs(gram - np.eye(3)), axis=(-2, -1))
    determinant = np.linalg.det(checked)
    bad = (orthogonality > atol) | (determinant <= 0)
    if np.any(bad):
        index = np.argwhere(np.atleast_1d(bad))[0]
        msg = (
            f"{name} is not a rotation at index {tuple(index.tolist())}: "
            f"max|R^T R - I| = {np.atleast_1d(orthogonality)[tuple(index)]:.3g} (atol={atol}), "
            f"det = {np.atleast_1d(determinant)[tuple(index)]:.6g}"
        )
        raise ValueError(msg)
    return checked, finite


def _angle_of(matrices: FloatArray) -> FloatArray:
    """Rotation angle in rad, accurate at small and large angles (atan2 of sin and cos)."""
    skew = np.stack(
        [
            matrices[..., 2, 1] - matrices[..., 1, 2],
            matrices[..., 0, 2] - matrices[..., 2, 0],
            matrices[..., 1, 0] - matrices[..., 0, 1],
        ],
        axis=-1,
    )
    two_sin = np.linalg.norm(skew, axis=-1)
    two_cos = np.trace(matrices, axis1=-2, axis2=-1) - 1.0
    return np.arctan2(two_sin, two_cos)


def rotation_angle_deg(R: ArrayLike, /, *, atol: float = 1e-6) -> float | FloatArray:
    """Angle of a rotation matrix (the magnitude of its axis-angle vector), in degrees.

    Parameters
    ----------
    R : array_like of shape (..., 3, 3)
        Rotation matrices.
    atol : float, optional
        Tolerance on ``max|R^T R - I|`` for accepting a matrix as a rotation.

    Returns
    -------
    float or ndarray of shape R.shape[:-2]
        Angle in [0, 180] degrees; NaN for a matrix with non-finite entries.

    Notes
    -----
    ``theta = atan2(|vee(R - R^T)|, trace(R) - 1)``, accurate to machine precision at all angles
    (``arccos((trace - 1) / 2)`` loses half the digits near 0).

    Examples
    --------
    >>> c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    >>> round(rotation_angle_deg([[c, -s, 0], [s, c, 0], [0, 0, 1]]), 12)
    30.0
    """
    tolerance = positive_scalar(atol, "atol")
    matrices, finite = _rotations(R, "R", tolerance)
    angle = np.degrees(_angle_of(matrices))
    return scalar_or_array(np.where(finite, angle, np.nan))


def rotation_error_deg(
    R_est: ArrayLike, R_true: ArrayLike, /, *, atol: float = 1e-6
) -> float | FloatArray:
    """Angle of the rotation ``R_est @ R_true.T`` between an estimate and the truth, in degrees.

    Inputs broadcast over their leading axes. See :func:`rotation_angle_deg`.

    Examples
    --------
    >>> c, s = np.cos(np.radians(2)), np.sin(np.radians(2))
    >>> round(rotation_error_deg([[1, 0, 0], [0, c, -s], [0, s, c]], np.eye(3)), 12)
    2.0
    """
    tolerance = positive_scalar(atol, "atol")
    est, finite_est = _rotations(R_est, "R_est", tolerance)
    true, finite_true = _rotations(R_true, "R_true", tolerance)
    try:
        relative = est @ np.swapaxes(true, -2, -1)
    except ValueError:
        msg = f"R_est of shape {est.shape} and R_true of shape {true.shape} do not broadcast"
        raise ValueError(msg) from None
    angle = np.degrees(_angle_of(relative))
    return scalar_or_array(np.where(finite_est & finite_true, angle, np.nan))


def _vectors(value: ArrayLike, name: str) -> FloatArray:
    vectors = as_float_array(value, name)
    if vectors.ndim < 1 or vectors.shape[-1] != 3:
        msg = f"{name} has shape {vectors.shape}, expected (..., 3)"
        raise ValueError(msg)
    return vectors


def axis_angle_error_deg(axis_est: ArrayLike, axis_true: ArrayLike, /) -> float | FloatArray:
    """Angle between two rotation axes, ignoring their sign, in degrees.

    An axis and its negative describe the same line (a rotation by ``+theta`` about ``a`` is one
    by ``-theta`` about ``-a``), so the result lies in [0, 90].

    Parameters
    ----------
    axis_est, axis_true : array_like of shape (..., 3)
        Axis directions, any non-zero length; they broadcast.

    Returns
    -------
    float or ndarray
        Angle in degrees; NaN for a zero-length or non-finite axis.

    Examples
    --------
    >>> round(axis_angle_error_deg([0, 0, -1], [0, 1, 1]), 9)
    45.0
    """
    a, b = broadcast_pair(
        _vectors(axis_est, "axis_est"), _vectors(axis_true, "axis_true"), "axis_est", "axis_true"
    )
    with np.errstate(invalid="ignore"):
        cross = np.linalg.norm(np.cross(a, b), axis=-1)
        dot = np.abs(np.sum(a * b, axis=-1))
        angle = np.degrees(np.arctan2(cross, dot))
    defined = (
        np.all(np.isfinite(a), axis=-1)
        & np.all(np.isfinite(b), axis=-1)
        & (np.linalg.norm(np.where(np.isfinite(a), a, 0.0), axis=-1) > 0)
        & (np.linalg.norm(np.where(np.isfinite(b), b, 0.0), axis=-1) > 0)
    )
    return scalar_or_array(np.where(defined, angle, np.nan))


def translation_error_mm(t_est_m: ArrayLike, t_true_m: ArrayLike, /) -> float | FloatArray:
    """Euclidean distance between estimated and true translations, in millimetres.

    Parameters
    ----------
    t_est_m, t_true_m : array_like of shape (..., 3)
        Translations in m; they broadcast. Non-finite entries give NaN.

    Examples
    --------
    >>> round(translation_error_mm([0.003, 0.004, 0.0], [0, 0, 0]), 9)
    5.0
    """
    a, b = broadcast_pair(
        _vectors(t_est_m, "t_est_m"), _vectors(t_true_m, "t_true_m"), "t_est_m", "t_true_m"
    )
    return scalar_or_array(1000.0 * np.linalg.norm(a - b, axis=-1))


def rotation_angle_crb_deg(
    rays: ArrayLike,
    ranges_m: ArrayLike,
    normals: ArrayLike,
    axis_direction: ArrayLike,
    axis_point_m: ArrayLike,
    sigma_m: ArrayLike,
    /,
) -> float:
    """Cramer-Rao bound of a rotation angle about a known axis, from ranges to a known surface.

    A sensor at the origin measures the range ``t_k`` along each unit ray ``r_k`` to a surface
    with unit normal ``n_k`` at the hit point ``z_k = t_k r_k``, with independent Gaussian noise
    of ``sigma_k`` along the ray. Turning the surface by ``d theta`` about the axis (direction
    ``a``, through ``p``) moves the hit point's surface by ``a x (z_k - p) d theta``, so its range
    changes by ``dt_k / d theta = n_k . (a x (z_k - p)) / (n_k . r_k)``. The Fisher information of
    the angle is ``sum (dt_k / d theta)^2 / sigma_k^2``, and no unbiased estimator from these
    ranges places the angle better than ``1 / sqrt(information)``: the bound of a registration
    that knew the surface exactly (a real one, which estimates the surface from the same noisy
    points, does worse). Rays that graze the surface (``n . r`` near 0) carry the largest terms,
    and a real registration can use them least: leave out the hits that a sampled surface does
    not resolve (the study drops those more than 5 sigma from the mesh).

    Parameters
    ----------
    rays : array_like of shape (N, 3)
        Unit viewing directions from the sensor at the origin.
    ranges_m : array_like of shape (N,)
        Distance to the surface along each ray (m); non-finite rows (no surface) are left out.
    normals : array_like of shape (N, 3)
        Surface normals at the hit points (either sign).
    axis_direction : array_like of shape (3,)
        Rotation axis direction (any non-zero length).
    axis_point_m : array_like of shape (3,)
        A point on the axis (m).
    sigma_m : float or array_like of shape (N,)
        Range noise standard deviation along each ray (m, > 0).

    Returns
    -------
    float
        The bound in degrees; ``inf`` when the ranges say nothing about the angle (a surface of
        revolution about the axis), NaN without a valid ray.

    Examples
    --------
    A plane facing the sensor, turned about a line on it: each ray's range changes by its
    lateral offset from the line over the ray's cosine, ``dt / d theta = x / cos h`` at
    ``x = d tan h``.

    >>> d, h = 1.0, np.radians([-10.0, 10.0])
    >>> rays = np.column_stack([np.sin(h), 0 * h, np.cos(h)])
    >>> t = d / np.cos(h)
    >>> crb = rotation_angle_crb_deg(rays, t, [[0, 0, -1]] * 2, [0, 1, 0], [0, 0, d], 0.001)
    >>> expected = np.degrees(0.001 / np.sqrt(2 * (d * np.tan(h[1]) / np.cos(h[1])) ** 2))
    >>> bool(np.isclose(crb, expected, rtol=1e-12))
    True
    """
    r = as_float_array(rays, "rays")
    if r.ndim != 2 or r.shape[1] != 3:
        msg = f"rays has shape {r.shape}, expected (N, 3)"
        raise ValueError(msg)
    t = as_float_array(ranges_m, "ranges_m")
    n = as_float_array(normals, "normals")
    if t.shape != (r.shape[0],) or n.shape != r.shape:
        msg = (f"ranges_m {t.shape} and normals {n.shape} must match rays {r.shape}: (N,) and "
               "(N, 3)")
        raise ValueError(msg)
    a = _vectors(axis_direction, "axis_direction").reshape(3)
    p = _vectors(axis_point_m, "axis_point_m").reshape(3)
    norm = float(np.linalg.norm(a))
    if not (np.isfinite(a).all() and norm > 0 and np.isfinite(p).all()):
        msg = "axis_direction must be a finite non-zero vector and axis_point_m finite"
        raise ValueError(msg)
    sigma = np.broadcast_to(as_float_array(sigma_m, "sigma_m"), t.shape)
    if not (np.all(sigma[np.isfinite(sigma)] > 0)):
        msg = "sigma_m must be > 0"
        raise ValueError(msg)
    z = r * t[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        dt = np.einsum("ij,ij->i", n, np.cross(a / norm, z - p)) / np.einsum("ij,ij->i", n, r)
        terms = (dt / sigma) ** 2
    ok = np.isfinite(terms)
    if not ok.any():
        return float("nan")
    info = float(np.sum(terms[ok]))
    return float(np.degrees(1.0 / np.sqrt(info))) if info > 0 else float("inf")

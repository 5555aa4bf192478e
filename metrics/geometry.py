"""Form and size figures of measured shapes, after VDI/VDE 2634 Part 2.

The guideline rates an optical 3-D measuring system by probing test bodies:

* **flatness measurement error** ``F``: the range (max - min) of the signed distances of the
  measured points of a plane from the least-squares (total least squares) plane;
* **probing error, form** ``P_F``: the range of the radial distances of the points measured on a
  sphere from the least-squares sphere;
* **probing error, size** ``P_S``: the fitted diameter minus the calibrated diameter.

Points are ``ndarray of shape (N, 3)`` in m (x, y, z in any right-handed frame, usually the
camera frame). A row with a non-finite coordinate is an invalid point: it is left out of the fit
and gets a NaN residual, so that residuals stay aligned with the input rows. A fit that is
undefined (too few valid points, collinear or coplanar points) returns NaN, not an exception.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from metrics._checks import FloatArray, as_float_array, as_points, finite_scalar, valid_rows

__all__ = [
    "fit_plane",
    "fit_sphere",
    "flatness_error",
    "point_to_plane_distances",
    "sphere_probing_errors",
]

_EPS = np.finfo(np.float64).eps


def _rank_tolerance(singular_values: FloatArray, n_rows: int) -> float:
    return float(max(n_rows, 3) * _EPS * singular_values[0])


def _fit_input(
    points: ArrayLike,
) -> tuple[FloatArray, NDArray[np.bool_], tuple[FloatArray, float, FloatArray]]:
    """Checked points, their valid rows, and the all-NaN ``(vector, scalar, residuals)`` result."""
    xyz = as_points(points, "points")
    return xyz, valid_rows(xyz), (np.full(3, np.nan), float("nan"), np.full(len(xyz), np.nan))


def fit_plane(points: ArrayLike, /) -> tuple[FloatArray, float, FloatArray]:
    """Total-least-squares plane through the valid points.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m; rows with a non-finite coordinate are excluded.

    Returns
    -------
    normal : ndarray of shape (3,)
        Unit normal ``n`` of the plane ``n . x + d = 0``.
    d : float
        Offset in m. The normal is oriented so that ``d >= 0``, i.e. it points from the plane
        towards the origin (towards the camera for points in the camera frame); for a plane
        through the origin its largest-magnitude component is made positive.
    residuals : ndarray of shape (N,)
        Signed distances ``n . x + d`` in m, positive on the side the normal points to; NaN for
        invalid rows.

    All outputs are NaN when fewer than 3 valid points remain or the points are collinear.

    Notes
    -----
    The plane passes through the centroid of the valid points and its normal is the right
    singular vector of the centred points with the smallest singular value: this minimises the
    sum of squared *orthogonal* distances (total least squares), as VDI/VDE 2634-2 asks.

    Examples
    --------
    >>> normal, d, res = fit_plane([[0, 0, 2], [1, 0, 2], [0, 1, 2], [1, 1, 2]])
    >>> normal, d
    (array([ 0.,  0., -1.]), 2.0)
    """
    xyz, good, nan_out = _fit_input(points)
    if np.count_nonzero(good) < 3:
        return nan_out
    used = xyz[good]
    centroid = used.mean(axis=0)
    _, singular, vt = np.linalg.svd(used - centroid, full_matrices=False)
    if singular[1] <= _rank_tolerance(singular, len(used)):
        return nan_out
    normal = vt[2] / np.linalg.norm(vt[2])
    d = -float(normal @ centroid)
    scale = float(np.abs(used).max())
    if abs(d) <= 16 * _EPS * scale:
        if normal[np.argmax(np.abs(normal))] < 0:
            normal = -normal
        d = -float(normal @ centroid)
    elif d < 0:
        normal, d = -normal, -d
    normal = normal + 0.0  # turn -0.0 into 0.0
    residuals = np.full(len(xyz), np.nan)
    residuals[good] = used @ normal + d
    return normal, d, residuals


def point_to_plane_distances(points: ArrayLike, normal: ArrayLike, d: float, /) -> FloatArray:
    """Signed distances of points from the plane ``normal . x + d = 0``.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m; rows with a non-finite coordinate give NaN.
    normal : array_like of shape (3,)
        Plane normal, any non-zero length (it is normalised, and ``d`` with it).
    d : float
        Plane offset in m for the given ``normal``.

    Returns
    -------
    ndarray of shape (N,)
        Distances in m, positive on the side ``normal`` points to.

    Examples
    --------
    >>> point_to_plane_distances([[0, 0, 3.0]], [0, 0, 2.0], -4.0)
    array([1.])
    """
    xyz = as_points(points, "points")
    n = as_float_array(normal, "normal")
    if n.shape != (3,) or not np.all(np.isfinite(n)):
        msg = f"normal={n!r} must be a finite vector of shape (3,)"
        raise ValueError(msg)
    length = float(np.linalg.norm(n))
    if length == 0.0:
        msg = f"normal={n!r} has zero length"
        raise ValueError(msg)
    offset = finite_scalar(d, "d")
    with np.errstate(invalid="ignore"):
        distances = (xyz @ n + offset) / length
    distances[~valid_rows(xyz)] = np.nan
    return distances


def flatness_error(points: ArrayLike, /) -> float:
    """Flatness measurement error ``F = max(residual) - min(residual)`` of the TLS plane fit.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points measured on a plane, in m; invalid rows are excluded.

    Returns
    -------
    float
        ``F`` in m; NaN when the plane is undefined (see :func:`fit_plane`).

    Notes
    -----
    For ``N`` points with Gaussian noise ``sigma`` normal to the plane, ``F / sigma`` follows the
    distribution of the range of ``N`` standard normal samples (its mean is the control-chart
    constant ``d2(N)``, 6.07 for ``N = 500``), shrunk very slightly by the 3 fitted parameters.

    Examples
    --------
    >>> pts = [[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0], [1, 1, 1.0], [0.5, 0.5, 1.1]]
    >>> round(flatness_error(pts), 12)
    0.1
    """
    _, d, residuals = fit_plane(points)
    if not np.isfinite(d):
        return float("nan")
    good = residuals[np.isfinite(residuals)]
    return float(good.max() - good.min())


def _algebraic_sphere(used: FloatArray) -> tuple[FloatArray, float] | None:
    """Linear (Kasa) sphere fit; ``None`` when the points do not define a sphere."""
    origin = used.mean(axis=0)
    local = used - origin
    scale = float(np.sqrt(np.mean(np.sum(local**2, axis=1))))
    if scale == 0.0:
        return None
    local = local / scale
    design = np.column_stack([2.0 * local, np.ones(len(local))])
    target = np.sum(local**2, axis=1)
    singular = np.linalg.svd(design, compute_uv=False)
    if singular[-1] <= 1e3 * _rank_tolerance(singular, len(design)):
        return None
    solution, *_ = np.linalg.lstsq(design, target, rcond=None)
    centre_local = solution[:3]
    radius_sq = solution[3] + float(centre_local @ centre_local)
    if radius_sq > 0:
        radius_local = float(np.sqrt(radius_sq))
    else:
        radius_local = float(np.mean(np.linalg.norm(local - centre_local, axis=1)))
    return origin + scale * centre_local, scale * radius_local


def fit_sphere(points: ArrayLike, /) -> tuple[FloatArray, float, FloatArray]:
    """Least-squares (geometric) sphere through the valid points.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m on (part of) a sphere; rows with a non-finite coordinate are excluded. A cap
        seen from one side, as a camera sees it, is fine.

    Returns
    -------
    centre : ndarray of shape (3,)
        Centre in m.
    radius : float
        Radius in m.
    residuals : ndarray of shape (N,)
        Signed radial residuals ``|x - centre| - radius`` in m (positive outside); NaN for
        invalid rows.

    All outputs are NaN when fewer than 4 valid points remain or they are coplanar.

    Notes
    -----
    The algebraic fit ``|x|^2 = 2 c . x + (r^2 - |c|^2)`` (linear in ``c`` and
    ``r^2 - |c|^2``, solved on centred and scaled points) gives the start; it is refined by
    ``scipy.optimize.least_squares`` (Levenberg-Marquardt, analytic Jacobian) on the geometric
    residuals, which is the least-squares sphere that VDI/VDE 2634-2 specifies. The algebraic fit
    alone is biased for small caps with noise; the refinement removes that bias.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> u = rng.normal(size=(50, 3))
    >>> pts = [1.0, 2.0, 3.0] + 0.5 * u / np.linalg.norm(u, axis=1, keepdims=True)
    >>> centre, radius, res = fit_sphere(pts)
    >>> np.allclose(centre, [1, 2, 3]), round(radius, 12)
    (True, 0.5)
    """
    xyz, good, nan_out = _fit_input(points)
    if np.count_nonzero(good) < 4:
        return nan_out
    used = xyz[good]
    start = _algebraic_sphere(used)
    if start is None:
        return nan_out
    centre0, radius0 = start

    def residual(params: FloatArray) -> FloatArray:
        return np.linalg.norm(used - params[:3], axis=1) - params[3]

    def jacobian(params: FloatArray) -> FloatArray:
        offset = used - params[:3]
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        unit = np.divide(offset, distance, out=np.zeros_like(offset), where=distance > 0)
        return np.column_stack([-unit, -np.ones(len(used))])

    fit = least_squares(
        residual,
        np.concatenate([centre0, [radius0]]),
        jac=jacobian,
        method="lm",
        xtol=1e-14,
        ftol=1e-14,
        gtol=1e-14,
    )
    centre = fit.x[:3].copy()
    radius = abs(float(fit.x[3]))
    residuals = np.full(len(xyz), np.nan)
    residuals[good] = np.linalg.norm(used - centre, axis=1) - radius
    return centre, radius, residuals


def sphere_probing_errors(
    points: ArrayLike, /, *, radius_true_m: float | None = None
) -> dict[str, float | int | FloatArray]:
    """VDI/VDE 2634-2 probing errors of points measured on a calibrated sphere.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points in m measured on the sphere; invalid rows are excluded.
    radius_true_m : float, optional
        Calibrated radius in m. Without it ``P_S`` is NaN.

    Returns
    -------
    dict
        ``P_F`` (form error: range of the radial residuals, m), ``P_S`` (size error: fitted
        diameter minus true diameter, m), ``radius_m``, ``centre_m`` (ndarray of shape (3,)),
        ``n_points`` (valid points used). NaN entries when the sphere is undefined.

    Examples
    --------
    >>> u = np.eye(3)
    >>> pts = np.vstack([u, -u]) * 0.1
    >>> e = sphere_probing_errors(pts, radius_true_m=0.1)
    >>> abs(e["P_F"]) < 1e-12, abs(e["P_S"]) < 1e-12, e["n_points"]
    (True, True, 6)
    """
    if radius_true_m is not None:
        radius_true_m = finite_scalar(radius_true_m, "radius_true_m")
        if radius_true_m <= 0:
            msg = f"radius_true_m={radius_true_m!r} must be > 0"
            raise ValueError(msg)
    centre, radius, residuals = fit_sphere(points)
    good = residuals[np.isfinite(residuals)]
    form = float(good.max() - good.min()) if np.isfinite(radius) else float("nan")
    size = 2.0 * (radius - radius_true_m) if radius_true_m is not None else float("nan")
    return {
        "P_F": form,
        "P_S": float(size),
        "radius_m": float(radius),
        "centre_m": centre,
        "n_points": int(good.size),
    }

"""Rotation-axis calibration from captures of a target: a sphere or a plane on the stage.

Sphere (recommended)
    Fit a sphere to each capture; the centres lie on a circle about the axis. The circle's plane
    normal is the axis direction, its centre a point of the axis, and the centres' azimuths about
    the axis measure the stage angles.
Plane
    A plane rotating about the axis keeps the angle between its normal and the axis, so the normals
    lie on a cone about the axis: the axis is the direction orthogonal to all differences of
    normals (the smallest principal direction of the normals). With plane offsets ``d_i`` (plane
    ``n_i . x = d_i``) the axis point follows from ``d_i = n_i . p + h`` (``h`` the constant
    distance from the axis to the plane). What planes cannot determine:

    - the position along the axis (neither can a sphere; any point of the line is equivalent);
    - anything at all if the plane is perpendicular to the axis (normal parallel to it: the
      normal never moves), and the axis point only poorly when the normal is nearly parallel
      (its precision scales as 1 / sin(angle between normal and axis));
    - the direction from fewer than three distinct normals (two leave a one-parameter family);
    - the rotation of the plane about its own normal and translations within it, so the stage
      angles are measured only through the normal's azimuth about the axis;
    - the sign of the axis (rotation sense) unless the nominal angles are given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from ._checks import as_angles, as_cloud, as_unit_vector
from .stage import Mode, RotationStage, perpendicular_basis

__all__ = [
    "AxisCalibration",
    "axis_from_plane_normals",
    "axis_from_planes",
    "axis_from_sphere_captures",
    "axis_from_sphere_centres",
    "fit_circle_3d",
    "fit_plane",
    "fit_sphere",
]


def fit_sphere(
    points: ArrayLike, /, *, radius_m: float | None = None
) -> tuple[NDArray[np.float64], float, float]:
    """Least-squares sphere through points (algebraic start, geometric refinement).

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points on (part of) a sphere, in m. Non-finite rows are ignored.
    radius_m : float, optional
        Known radius; then only the centre is fitted (better conditioned for a small visible cap).

    Returns
    -------
    centre : ndarray of shape (3,)
        Sphere centre in m.
    radius : float
        Radius in m (``radius_m`` when given).
    rms_m : float
        RMS of the radial residuals.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> d = rng.normal(size=(200, 3)); d /= np.linalg.norm(d, axis=1)[:, None]
    >>> c, r, _ = fit_sphere(np.array([1.0, 2.0, 3.0]) + 0.5 * d)
    >>> np.round(c, 9) + 0.0, round(r, 9)
    (array([1., 2., 3.]), 0.5)
    """
    pts = as_cloud(points, "points")
    if pts.shape[0] < 4:
        msg = f"points must hold at least 4 finite points to fit a sphere, got {pts.shape[0]}"
        raise ValueError(msg)
    a = np.column_stack([2.0 * pts, np.ones(pts.shape[0])])
    b = np.sum(pts**2, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre0 = sol[:3]
    if radius_m is not None:
        if not (np.isfinite(radius_m) and radius_m > 0):
            msg = f"radius_m must be finite and > 0, got {radius_m!r}"
            raise ValueError(msg)
        fit = least_squares(lambda c: np.linalg.norm(pts - c, axis=1) - radius_m, centre0)
        centre, radius = fit.x, float(radius_m)
    else:
        r0 = float(np.sqrt(max(sol[3] + centre0 @ centre0, 0.0)))
        fit = least_squares(
            lambda q: np.linalg.norm(pts - q[:3], axis=1) - q[3], np.append(centre0, r0)
        )
        centre, radius = fit.x[:3], float(fit.x[3])
    rms = float(np.sqrt(np.mean(fit.fun**2)))
    return centre, radius, rms


def fit_plane(
    points: ArrayLike, /, *, inlier_sigmas: float | None = 3.0
) -> tuple[NDArray[np.float64], float, float]:
    """Least-squares plane ``n . x = d`` through points, the normal turned towards the origin.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        Points of a plane target, in m (non-finite rows ignored).
    inlier_sigmas : float or None
        Refit on the points within this many robust sigmas (1.4826 x median absolute residual)
        until the inlier set settles, so that the target's edges and a stray background point do
        not tilt the plane; ``None`` for a plain total-least-squares fit.

    Returns
    -------
    normal : ndarray of shape (3,)
        Unit normal with ``d <= 0`` (it points towards the camera at the origin).
    offset_m : float
        ``d`` in m.
    rms_m : float
        RMS distance of the inlier points to the plane.
    """
    pts = as_cloud(points, "points")
    if pts.shape[0] < 3:
        msg = f"points must hold at least 3 finite points to fit a plane, got {pts.shape[0]}"
        raise ValueError(msg)
    keep = np.ones(pts.shape[0], dtype=bool)
    for _ in range(10):
        centre = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - centre, full_matrices=False)
        normal = vt[2]
        resid = (pts - centre) @ normal
        if inlier_sigmas is None:
            break
        sigma = 1.4826 * float(np.median(np.abs(resid[keep])))
        new = np.abs(resid) <= inlier_sigmas * max(sigma, 1e-12)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    d = float(normal @ centre)
    if d > 0:
        normal, d = -normal, -d
    rms = float(np.sqrt(np.mean(resid[keep] ** 2)))
    return normal, d, rms


def fit_circle_3d(
    points: ArrayLike, /
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float, NDArray[np.float64]]:
    """Geometric least-squares circle in 3-D.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        At least 3 points on a circle (more, and spread around it, for a precise normal).

    Returns
    -------
    centre : ndarray of shape (3,)
        Circle centre in m.
    normal : ndarray of shape (3,)
        Unit normal of the circle's plane (sign arbitrary).
    radius : float
        Radius in m.
    rms_m : float
        RMS of the residuals (in-plane radial and out-of-plane, pooled).
    covariance : ndarray of shape (6, 6)
        Covariance of (normal tilt about u1 and u2 in rad, centre shift along u1, u2, normal in m,
        radius in m) from the residual variance and the Jacobian; ``u1, u2`` are perpendicular to
        the normal.
    """
    pts = as_cloud(points, "points")
    if pts.shape[0] < 3:
        msg = f"points must hold at least 3 finite points to fit a circle, got {pts.shape[0]}"
        raise ValueError(msg)
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    n0 = vt[2]
    u1, u2 = perpendicular_basis(n0)
    xy = np.column_stack([(pts - mean) @ u1, (pts - mean) @ u2])
    a = np.column_stack([2.0 * xy, np.ones(xy.shape[0])])
    sol, *_ = np.linalg.lstsq(a, np.sum(xy**2, axis=1), rcond=None)
    c0 = mean + sol[0] * u1 + sol[1] * u2
    r0 = float(np.sqrt(max(sol[2] + sol[0] ** 2 + sol[1] ** 2, 0.0)))

    def unpack(q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        nrm = n0 + q[0] * u1 + q[1] * u2
        nrm = nrm / np.linalg.norm(nrm)
        centre = c0 + q[2] * u1 + q[3] * u2 + q[4] * n0
        return nrm, centre, q[5]

    def resid(q: NDArray[np.float64]) -> NDArray[np.float64]:
        nrm, centre, r = unpack(q)
        d = pts - centre
        h = d @ nrm
        rho = np.linalg.norm(d - h[:, None] * nrm, axis=1)
        return np.concatenate([rho - r, h])

    fit = least_squares(resid, np.array([0.0, 0.0, 0.0, 0.0, 0.0, r0]), x_scale="jac")
    normal, centre, radius = unpack(fit.x)
    dof = max(fit.fun.size - 6, 1)
    var = float(fit.fun @ fit.fun) / dof
    jtj = fit.jac.T @ fit.jac
    cov = var * np.linalg.pinv(jtj)
    rms = float(np.sqrt(np.mean(fit.fun**2)))
    return centre, normal, float(radius), rms, cov


@dataclass(frozen=True, eq=False)
class AxisCalibration:
    """A calibrated rotation axis.

    Attributes
    ----------
    stage : RotationStage
        Axis direction and axis point (and the mode used to orient the axis).
    angles_deg : ndarray of shape (n,)
        Stage angles measured from the target, relative to capture 0, in degrees (positive in the
        stage's convention when the nominal angles were given to fix the axis sign).
    radius_m : float
        Radius of the sphere-centre circle (sphere case) or NaN.
    rms_m : float
        RMS residual of the axis fit (circle fit, or plane offsets), in m.
    axis_sigma_deg : float
        1-sigma uncertainty of the axis direction (RMS of the two tilt components), in degrees,
        from the circle fit's covariance (NaN for planes: not estimated).
    point_sigma_m : float
        1-sigma uncertainty of the axis point perpendicular to the axis (RMS of two components).
    target_rms_m : ndarray of shape (n,)
        RMS residual of the per-capture sphere or plane fits (NaN where not fitted here).
    """

    stage: RotationStage
    angles_deg: NDArray[np.float64]
    radius_m: float
    rms_m: float
    axis_sigma_deg: float
    point_sigma_m: float
    target_rms_m: NDArray[np.float64]


def _azimuths_deg(vectors: NDArray[np.float64], axis: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unwrapped azimuth (deg) of each vector about the axis, relative to the first."""
    u1, u2 = perpendicular_basis(axis)
    az = np.arctan2(vectors @ u2, vectors @ u1)
    az = np.unwrap(az - az[0])
    return np.rad2deg(az)


def _orient(
    axis: NDArray[np.float64],
    vectors: NDArray[np.float64],
    angles_deg: NDArray[np.float64] | None,
    mode: Mode,
    axis_hint: ArrayLike | None,
) -> NDArray[np.float64]:
    """Turn the axis so that measured azimuths grow like the stage angles (or agree with a hint)."""
    if angles_deg is not None:
        measured = _azimuths_deg(vectors, axis)
        # object_on_turntable: the target turns by +theta in the camera frame;
        # camera_on_stage: the camera turns, so the target turns by -theta in the capture frame.
        expected = (angles_deg - angles_deg[0]) * (1.0 if mode == "object_on_turntable" else -1.0)
        if float(measured @ expected) < 0:
            axis = -axis
    elif axis_hint is not None and float(axis @ as_unit_vector(axis_hint, "axis_hint")) < 0:
        axis = -axis
    return axis


def _stage_angles(
    vectors: NDArray[np.float64], axis: NDArray[np.float64], mode: Mode
) -> NDArray[np.float64]:
    az = _azimuths_deg(vectors, axis)
    return az if mode == "object_on_turntable" else -az


def axis_from_sphere_centres(
    centres_m: ArrayLike,
    /,
    *,
    angles_deg: ArrayLike | None = None,
    mode: Mode = "object_on_turntable",
    axis_hint: ArrayLike | None = None,
) -> AxisCalibration:
    """Rotation axis from the trajectory of a sphere's centre (one centre per capture).

    Parameters
    ----------
    centres_m : array_like of shape (n, 3)
        Sphere centres in the camera frame, in m (n >= 3, spread over the turn).
    angles_deg : array_like of shape (n,), optional
        Nominal stage angles; they fix the sign of the axis (rotation sense).
    mode : {"camera_on_stage", "object_on_turntable"}
        Who rotates (fixes how the target moves in the camera frame).
    axis_hint : array_like of shape (3,), optional
        Without angles: turn the axis to agree with this direction.

    Returns
    -------
    AxisCalibration
    """
    centres = as_cloud(centres_m, "centres_m", drop_nonfinite=False)
    if not np.isfinite(centres).all():
        msg = "centres_m contains non-finite values"
        raise ValueError(msg)
    if centres.shape[0] < 3:
        msg = f"centres_m must hold at least 3 centres, got {centres.shape[0]}"
        raise ValueError(msg)
    angles = None if angles_deg is None else as_angles(angles_deg, "angles_deg", centres.shape[0])
    centre, normal, radius, rms, cov = fit_circle_3d(centres)
    axis = _orient(normal, centres - centre, angles, mode, axis_hint)
    stage = RotationStage(axis, centre, mode)
    return AxisCalibration(
        stage=stage,
        angles_deg=_stage_angles(centres - centre, stage.axis_direction, mode),
        radius_m=radius,
        rms_m=rms,
        axis_sigma_deg=float(np.rad2deg(np.sqrt(cov[0, 0] + cov[1, 1]))),
        point_sigma_m=float(np.sqrt(cov[2, 2] + cov[3, 3])),
        target_rms_m=np.full(centres.shape[0], np.nan),
    )


def axis_from_sphere_captures(
    captures: Sequence[ArrayLike],
    /,
    *,
    radius_m: float | None = None,
    angles_deg: ArrayLike | None = None,
    mode: Mode = "object_on_turntable",
    axis_hint: ArrayLike | None = None,
) -> AxisCalibration:
    """Rotation axis from captures of a sphere on the stage (a sphere per capture, then a circle).

    Parameters
    ----------
    captures : sequence of array_like of shape (N_i, 3)
        Points of the sphere in each capture (camera frame, m); segment them first.
    radius_m : float, optional
        Known sphere radius (recommended for a small visible cap).
    angles_deg, mode, axis_hint
        See :func:`axis_from_sphere_centres`.

    Returns
    -------
    AxisCalibration
        ``target_rms_m`` holds each sphere fit's RMS residual.
    """
    captures = list(captures)
    if len(captures) < 3:
        msg = f"captures must hold at least 3 captures, got {len(captures)}"
        raise ValueError(msg)
    fits = [
        fit_sphere(as_cloud(c, f"captures[{i}]"), radius_m=radius_m) for i, c in enumerate(captures)
    ]
    centres = np.stack([f[0] for f in fits])
    calib = axis_from_sphere_centres(centres, angles_deg=angles_deg, mode=mode, axis_hint=axis_hint)
    return AxisCalibration(**{**calib.__dict__, "target_rms_m": np.array([f[2] for f in fits])})


def axis_from_plane_normals(
    normals: ArrayLike,
    /,
    *,
    angles_deg: ArrayLike | None = None,
    mode: Mode = "object_on_turntable",
    axis_hint: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Axis direction from the normals of a plane seen at several stage angles.

    Parameters
    ----------
    normals : array_like of shape (n, 3)
        Consistently oriented unit normals (n >= 3 distinct), camera frame.
    angles_deg, mode, axis_hint
        Fix the sign of the axis, as in :func:`axis_from_sphere_centres`.

    Returns
    -------
    ndarray of shape (3,)
        Unit axis direction: the direction orthogonal to all normal differences.
    """
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.ndim != 2 or nrm.shape[1] != 3 or nrm.shape[0] < 3 or not np.isfinite(nrm).all():
        msg = f"normals must be a finite array of shape (n >= 3, 3), got shape {nrm.shape}"
        raise ValueError(msg)
    nrm = nrm / np.linalg.norm(nrm, axis=1)[:, None]
    diffs = nrm - nrm.mean(axis=0)
    _, sv, vt = np.linalg.svd(diffs, full_matrices=False)
    if sv[1] < 1e-9:
        msg = (
            "normals: fewer than three distinct normals (or a normal parallel to the axis): "
            "the axis direction is not determined"
        )
        raise ValueError(msg)
    angles = None if angles_deg is None else as_angles(angles_deg, "angles_deg", nrm.shape[0])
    return _orient(vt[2], nrm, angles, mode, axis_hint)


def axis_from_planes(
    captures: Sequence[ArrayLike],
    /,
    *,
    angles_deg: ArrayLike | None = None,
    mode: Mode = "object_on_turntable",
    axis_hint: ArrayLike | None = None,
) -> AxisCalibration:
    """Rotation axis (direction and point) from captures of a plane target on the stage.

    Parameters
    ----------
    captures : sequence of array_like of shape (N_i, 3)
        Points of the plane in each capture (camera frame, m), n >= 3 captures.
    angles_deg, mode, axis_hint
        Fix the sign of the axis, as in :func:`axis_from_sphere_centres`.

    Returns
    -------
    AxisCalibration
        ``radius_m`` is NaN; ``rms_m`` is the RMS residual of ``d_i = n_i . p + h``. See the module
        docstring for what a plane cannot determine.
    """
    captures = list(captures)
    if len(captures) < 3:
        msg = f"captures must hold at least 3 captures, got {len(captures)}"
        raise ValueError(msg)
    fits = [fit_plane(as_cloud(c, f"captures[{i}]")) for i, c in enumerate(captures)]
    nrm = np.stack([f[0] for f in fits])
    d = np.array([f[1] for f in fits])
    axis = axis_from_plane_normals(nrm, angles_deg=angles_deg, mode=mode, axis_hint=axis_hint)
    u1, u2 = perpendicular_basis(axis)
    design = np.column_stack([nrm @ u1, nrm @ u2, np.ones(nrm.shape[0])])
    sol, *_ = np.linalg.lstsq(design, d, rcond=None)
    resid = d - design @ sol
    dof = max(d.size - 3, 1)
    var = float(resid @ resid) / dof
    cov = var * np.linalg.pinv(design.T @ design)
    point = sol[0] * u1 + sol[1] * u2
    in_plane = nrm - (nrm @ axis)[:, None] * axis
    stage = RotationStage(axis, point, mode)
    return AxisCalibration(
        stage=stage,
        angles_deg=_stage_angles(in_plane, axis, mode),
        radius_m=float("nan"),
        rms_m=float(np.sqrt(np.mean(resid**2))),
        axis_sigma_deg=float("nan"),
        point_sigma_m=float(np.sqrt(cov[0, 0] + cov[1, 1])),
        target_rms_m=np.array([f[2] for f in fits]),
    )

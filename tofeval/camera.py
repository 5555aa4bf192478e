"""Pinhole camera with OpenCV distortion: pixel rays, projection, radial distance versus z.

Pixel convention: ``u`` is the column and ``v`` the row, integer values at pixel centres (OpenCV).
Arrays over the sensor are indexed ``[row, col]``. A *radial* distance runs along the pixel's unit
ray from the camera centre; ``z`` is the coordinate along the optical axis. ``z = radial * ray_z``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``distortion`` in OpenCV order ``[k1, k2, p1, p2, k3]``.

    Examples
    --------
    A 4 x 3 sensor with focal lengths of 2 px and the principal point at its centre:

    >>> cam = Intrinsics(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
    >>> cam.shape, cam.pixel_rays.shape
    ((3, 4), (3, 4, 3))
    >>> np.round(cam.pixel_rays[1, 0], 6).tolist()  # row 1, column 0: x / z = (0 - 1.5) / 2
    [-0.6, 0.0, 0.8]
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            msg = f"{self.width=} and {self.height=} must be positive"
            raise ValueError(msg)
        if not (self.fx > 0 and self.fy > 0):
            msg = f"{self.fx=} and {self.fy=} must be positive"
            raise ValueError(msg)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the shape of an image over the sensor."""
        return (self.height, self.width)

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The 3 x 3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> NDArray[np.float64]:
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist_coeffs != 0.0))

    def rectified(self) -> Intrinsics:
        """The same camera matrix without lens distortion (the grid of
        :func:`rectified_radial`)."""
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy,
                          (0.0,) * 5)

    @cached_property
    def pixel_rays(self) -> NDArray[np.float64]:
        """Unit ray through every pixel centre, ``ndarray of shape (H, W, 3)`` (cached)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        rays = self.rays_at(u.ravel(), v.ravel()).reshape(self.height, self.width, 3)
        rays.setflags(write=False)
        return rays

    def rays_at(self, u: ArrayLike, v: ArrayLike) -> NDArray[np.float64]:
        """Unit rays through sub-pixel positions ``(u, v)`` (column, row); shape ``(..., 3)``.

        Examples
        --------
        >>> cam = Intrinsics(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
        >>> np.round(cam.rays_at([1.5, 3.5], [1.0, 1.0]), 6).tolist()  # centre; 45 deg right
        [[0.0, 0.0, 1.0], [0.707107, 0.0, 0.707107]]
        """
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        shape = np.broadcast_shapes(u.shape, v.shape)
        uv = np.stack(np.broadcast_arrays(u, v), axis=-1).reshape(-1, 1, 2)
        if self.has_distortion and uv.size:
            xy = cv2.undistortPoints(
                uv, self.matrix, self.dist_coeffs, None, None, None, _UNDISTORT_CRITERIA
            ).reshape(-1, 2)
        else:
            xy = np.column_stack(
                [(uv[:, 0, 0] - self.cx) / self.fx, (uv[:, 0, 1] - self.cy) / self.fy]
            )
        rays = np.column_stack([xy, np.ones(len(xy))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays.reshape(*shape, 3)

    def rays_interpolated(self, u: ArrayLike, v: ArrayLike) -> NDArray[np.float64]:
        """Unit rays at ``(u, v)`` from the cached pixel-centre rays (:attr:`pixel_rays`),
        interpolated biquadratically on the 3 x 3 pixel centres nearest each position and
        normalised: no iterative undistortion per point (that costs ~3 us a point). Within
        the image its error grows as the cube of the pixel's angle: at f = 229 px 1.6e-8 rad
        (k1 = -0.16) and 7.6e-8 rad (k1 = -0.3), at f = 48 px 1.5e-7 rad (tested against
        :meth:`rays_at`); shape ``(N, 3)``."""
        u = np.asarray(u, dtype=np.float64).ravel()
        v = np.asarray(v, dtype=np.float64).ravel()
        w, h = self.width, self.height
        cu = np.clip(np.rint(u), 1, max(w - 2, 1)).astype(np.intp)
        cv = np.clip(np.rint(v), 1, max(h - 2, 1)).astype(np.intp)
        lu, lv = lagrange3(u - cu), lagrange3(v - cv)
        grid = self.pixel_rays
        out = np.zeros((len(u), 3))
        for a in range(3):
            rr = np.clip(cv + (a - 1), 0, h - 1)
            for b in range(3):
                out += (lv[:, a] * lu[:, b])[:, None] * grid[rr, np.clip(cu + (b - 1), 0, w - 1)]
        out /= np.linalg.norm(out, axis=1)[:, None]
        return out

    def project(self, points: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Project camera-frame points ``(..., 3)`` to ``(u, v)``; points with z <= 0 give NaN.

        Examples
        --------
        >>> cam = Intrinsics(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
        >>> u, v = cam.project([[1.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
        >>> u.tolist(), v.tolist()
        ([3.5, nan], [1.0, nan])
        """
        p = np.asarray(points, dtype=np.float64)
        shape = p.shape[:-1]
        flat = p.reshape(-1, 3)
        u = np.full(len(flat), np.nan)
        v = np.full(len(flat), np.nan)
        ok = np.isfinite(flat).all(axis=1) & (flat[:, 2] > 0)
        if ok.any():
            if self.has_distortion:
                uv, _ = cv2.projectPoints(
                    flat[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.matrix,
                    self.dist_coeffs,
                )
                uv = uv.reshape(-1, 2)
            else:
                q = flat[ok]
                uv = np.column_stack(
                    [self.fx * q[:, 0] / q[:, 2] + self.cx, self.fy * q[:, 1] / q[:, 2] + self.cy]
                )
            u[ok], v[ok] = uv[:, 0], uv[:, 1]
        return u.reshape(shape), v.reshape(shape)

    def to_open3d(self):  # -> open3d.camera.PinholeCameraIntrinsic (lazy import keeps core light)
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(
            self.width, self.height, self.fx, self.fy, self.cx, self.cy
        )


def rectified_radial(radial_m: ArrayLike, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """The range image ``(H, W)`` of a camera with lens distortion resampled onto the pinhole
    grid of the same camera matrix and no distortion (``intrinsics.rectified()``).

    Every pixel of the pinhole grid takes the range of the distorted pixel that sees its ray
    (OpenCV's undistortion map, nearest pixel: a range is never mixed across a depth edge), so
    that a consumer that knows only the pinhole part of the intrinsics (Open3D's
    ``create_from_depth_image``) rebuilds each point within a pixel's footprint. Pixels whose
    ray no pixel of the sensor sees are NaN.
    """
    r = np.asarray(radial_m, dtype=np.float32)
    if not intrinsics.has_distortion:
        return r.astype(np.float64)
    map_x, map_y = cv2.initUndistortRectifyMap(
        intrinsics.matrix, intrinsics.dist_coeffs, None, intrinsics.matrix,
        (intrinsics.width, intrinsics.height), cv2.CV_32FC1)
    out = cv2.remap(r, map_x, map_y, interpolation=cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    return out.astype(np.float64)


def radial_to_points(radial_m: ArrayLike, rays: ArrayLike) -> NDArray[np.float64]:
    """3D points ``radial * ray`` from radial distances ``(...)`` and unit rays ``(..., 3)``.

    Examples
    --------
    >>> radial_to_points([2.0], [[0.6, 0.0, 0.8]]).tolist()
    [[1.2, 0.0, 1.6]]
    """
    return np.asarray(radial_m, dtype=np.float64)[..., None] * np.asarray(rays, dtype=np.float64)


def radial_to_z(radial_m: ArrayLike, rays: ArrayLike) -> NDArray[np.float64]:
    """z coordinate of points at radial distance along unit rays: ``radial * ray_z``.

    Examples
    --------
    >>> float(radial_to_z(2.0, [0.6, 0.0, 0.8]))  # 2 m along a ray 36.9 deg off the axis
    1.6
    """
    return np.asarray(radial_m, dtype=np.float64) * np.asarray(rays, dtype=np.float64)[..., 2]


def z_to_radial(z_m: ArrayLike, rays: ArrayLike) -> NDArray[np.float64]:
    """Radial distance of points with optical-axis coordinate ``z`` on unit rays: ``z / ray_z``.

    Examples
    --------
    >>> float(z_to_radial(1.6, [0.6, 0.0, 0.8]))  # the inverse of radial_to_z
    2.0
    """
    return np.asarray(z_m, dtype=np.float64) / np.asarray(rays, dtype=np.float64)[..., 2]


def bistatic_t(path_m, ray_dot_e_m, ee_m2):
    """The range ``t`` (m) along a unit ray ``r`` of the point ``x = t r`` whose light path
    ``|x - e| + |x|`` is ``path_m``, from ``r . e`` (m) and ``e . e`` (m^2).

    The one copy of the bistatic rule: ``t = (L^2 - e.e) / (2 (L - r.e))`` (square
    ``|x - e| = L - t`` and solve for ``t``). Works on floats and arrays alike; the pipeline's
    compiled kernels compile this same function (``tofeval.pipeline.kernel_math``).

    >>> bistatic_t(2.0, 0.0, 0.0)        # no offset: half the path
    1.0
    >>> bistatic_t(2.0, 0.0, 0.01)  # emitter 10 cm off, perpendicular to the ray: (4 - 0.01) / 4
    0.9975
    """
    return (path_m * path_m - ee_m2) / (2.0 * (path_m - ray_dot_e_m))


def bistatic_range(
    path_m: ArrayLike, rays: ArrayLike, emitter_offset_m: ArrayLike
) -> NDArray[np.float64]:
    """Radial distance t of the point ``x = t * ray`` whose light path ``|x - e| + |x|`` is
    ``path`` (:func:`bistatic_t` for rays ``(..., 3)`` and one emitter offset ``e``, m).

    With ``e = 0`` it reduces to ``t = L / 2``. NaN path gives NaN.

    Examples
    --------
    >>> rays = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> bistatic_range([2.0, 2.0], rays, (0.0, 0.0, 0.0)).tolist()
    [1.0, 1.0]
    >>> np.round(bistatic_range([2.0, 2.0], rays, (0.1, 0.0, 0.0)), 6).tolist()  # 10 cm offset
    [0.9975, 1.028351]
    """
    L = np.asarray(path_m, dtype=np.float64)
    r = np.asarray(rays, dtype=np.float64)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    ee = float(e @ e)
    if ee == 0.0:
        return L / 2.0
    return bistatic_t(L, r @ e, ee)


def spot_light_origin(centre_px: ArrayLike, pixel_px: ArrayLike, sigma_px: ArrayLike,
                      footprint_weight: ArrayLike, half_width_px: float = 0.5
                      ) -> NDArray[np.float64]:
    """Image position of the surface point a pixel's share of a Gaussian spot comes from.

    One image axis at a time (call it for ``u`` and for ``v``). A spot's image is a Gaussian of
    sigma ``s`` centred at ``c``: its footprint on the surface (sigma ``s_f`` once imaged)
    blurred by the lens (sigma ``s_l``), ``s^2 = s_f^2 + s_l^2``. Light that lands at image
    position ``x`` left, on average, the surface point imaged at ``c + w (x - c)`` with
    ``w = s_f^2 / s^2`` (``footprint_weight``; both are Gaussians, so this is the mean of the
    source given where the light landed): with a sharp lens (w = 1) a pixel sees its own surface
    point, with a point-like footprint (w = 0) every pixel sees the spot's centre. Over the
    pixel ``[p - h, p + h]`` (h = 0.5; 1.5 for a 3 x 3 sum) the light lands on average at
    ``c + s (phi(a) - phi(b)) / (Phi(b) - Phi(a))``, ``a, b = (p -+ h - c) / s``; for a path
    that is linear across the spot that is exactly where the pixel's phase comes from.

    Examples
    --------
    >>> float(spot_light_origin(10.3, 10, 1.0, 0.0))  # point-like footprint: the centre
    10.3
    >>> round(float(spot_light_origin(10.3, 10, 1.0, 1.0)), 4)  # sharp lens: in the pixel
    10.0241
    >>> round(float(spot_light_origin(10.0, 10, 1.0, 1.0)), 12)  # centred: the pixel's centre
    10.0
    """
    c = np.asarray(centre_px, dtype=np.float64)
    p = np.asarray(pixel_px, dtype=np.float64)
    s = np.asarray(sigma_px, dtype=np.float64)
    w = np.asarray(footprint_weight, dtype=np.float64)
    safe = np.where(s > 0, s, 1.0)
    a = (p - half_width_px - c) / safe
    b = (p + half_width_px - c) / safe
    landed = c + safe * truncated_normal_mean(a, b)
    landed = np.where(s > 0, landed, np.clip(c, p - half_width_px, p + half_width_px))
    return c + w * (landed - c)


def truncated_normal_mean(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Mean of a standard normal variable restricted to ``[a, b]`` (``a < b``), in every tail.

    ``(phi(a) - phi(b)) / (Phi(b) - Phi(a))``. An interval above 0 (or, mirrored, below) is
    taken with the scaled complementary error function ``erfcx``: there the differences of
    ``Phi`` near 1 and of densities near 0 would lose their digits or underflow (a pixel 40
    sigma from a spot's centre still gets ``a + 1/a`` to first order, not the pixel's edge).

    Examples
    --------
    >>> round(float(truncated_normal_mean(-1.0, 1.0)), 12)
    0.0
    >>> round(float(truncated_normal_mean(40.0, 41.0)), 6)  # ~ a + 1 / a
    40.024969
    """
    from scipy.special import erfcx, ndtr

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    # mirror intervals that lie mostly below 0: then lo >= -hi, and lo > 0 is the upper tail
    sign = np.where(a + b < 0, -1.0, 1.0)
    lo = np.where(sign < 0, -b, a)
    hi = np.where(sign < 0, -a, b)
    tail = lo > 0
    # straddling 0: the plain ratio (no cancellation)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        plain = (np.exp(-0.5 * lo * lo) - np.exp(-0.5 * hi * hi)) / (
            np.sqrt(2.0 * np.pi) * (ndtr(hi) - ndtr(lo)))
        # upper tail: phi(x) = e^(-x^2/2) / sqrt(2 pi), 1 - Phi(x) = erfcx(x / sqrt 2)
        # e^(-x^2/2) / 2, both divided by e^(-lo^2/2)
        r = np.exp(-0.5 * (hi - lo) * (hi + lo))
        upper = (1.0 - r) / (np.sqrt(2.0 * np.pi) * 0.5 * (
            erfcx(lo / np.sqrt(2.0)) - erfcx(hi / np.sqrt(2.0)) * r))
    return sign * np.where(tail, upper, plain)


def lagrange3(t: ArrayLike) -> NDArray[np.float64]:
    """Weights ``(..., 3)`` of the nodes -1, 0, 1 of the quadratic interpolation at ``t``."""
    t = np.asarray(t, dtype=np.float64)
    return np.stack([0.5 * t * (t - 1.0), 1.0 - t * t, 0.5 * t * (t + 1.0)], axis=-1)

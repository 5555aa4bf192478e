"""``tofeval.camera.Intrinsics`` against the pinhole and OpenCV distortion equations written out.

The other tests use ``fx == fy`` (or nearly: 228.7 / 228.8) and radial distortion only, so a
mix-up of the two focal lengths or of the tangential coefficients ``p1, p2`` would pass them
(rays and projection would still be each other's inverse). Here both are checked against the
equations (OpenCV order ``[k1, k2, p1, p2, k3]``):

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy
"""

from __future__ import annotations

import numpy as np

from tofeval.camera import Intrinsics

K1, K2, P1, P2, K3 = -0.12, 0.03, 0.004, -0.0025, 0.002


def _normalised_grid():
    x, y = np.meshgrid(np.linspace(-0.4, 0.4, 9), np.linspace(-0.3, 0.3, 7))
    return x.ravel(), y.ravel()


def test_pinhole_rays_use_fx_for_columns_and_fy_for_rows():
    cam = Intrinsics(width=64, height=48, fx=200.0, fy=150.0, cx=31.5, cy=23.0)
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    expected = np.stack([(u - 31.5) / 200.0, (v - 23.0) / 150.0, np.ones_like(u)], axis=-1)
    expected /= np.linalg.norm(expected, axis=-1, keepdims=True)
    np.testing.assert_allclose(cam.pixel_rays, expected, atol=1e-15, rtol=0)
    pu, pv = cam.project(expected)
    np.testing.assert_allclose(pu, u, atol=1e-9)
    np.testing.assert_allclose(pv, v, atol=1e-9)


def test_distortion_follows_the_opencv_equations_with_tangential_terms():
    fx, fy, cx, cy = 210.0, 190.0, 40.0, 30.0
    cam = Intrinsics(width=80, height=60, fx=fx, fy=fy, cx=cx, cy=cy,
                     distortion=(K1, K2, P1, P2, K3))
    x, y = _normalised_grid()
    r2 = x * x + y * y
    radial = 1 + K1 * r2 + K2 * r2**2 + K3 * r2**3
    xd = x * radial + 2 * P1 * x * y + P2 * (r2 + 2 * x * x)
    yd = y * radial + P1 * (r2 + 2 * y * y) + 2 * P2 * x * y
    u_exp, v_exp = fx * xd + cx, fy * yd + cy
    pts = np.column_stack([x, y, np.ones_like(x)]) * 1.7  # any depth along the ray
    u, v = cam.project(pts)
    np.testing.assert_allclose(u, u_exp, atol=1e-9, rtol=0)
    np.testing.assert_allclose(v, v_exp, atol=1e-9, rtol=0)
    # and back: the ray through the distorted pixel is the undistorted direction
    rays = cam.rays_at(u_exp, v_exp)
    expected = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, expected, atol=1e-9, rtol=0)


def test_interpolated_rays_agree_with_the_exact_undistortion():
    """``rays_interpolated`` (biquadratic on the cached pixel-centre rays) against ``rays_at``
    (iterative undistortion) over the whole image of a strongly distorted lens: below 1e-7 rad
    (measured 1.6e-8 at k1 = -0.16, 7.6e-8 at k1 = -0.3), where a bilinear interpolation would
    be off by ~1e-6."""
    import numpy as np

    from tofeval.camera import Intrinsics

    for dist in [(-0.16, 0.05, 0.001, 0.0, 0.0), (-0.3, 0.1, 0.002, -0.001, -0.01)]:
        cam = Intrinsics(320, 240, 228.7, 228.7, 159.5, 119.5, dist)
        rng = np.random.default_rng(0)
        u, v = rng.random(5000) * 319, rng.random(5000) * 239
        err = np.linalg.norm(cam.rays_interpolated(u, v) - cam.rays_at(u, v), axis=1)
        assert err.max() < 1e-7, (dist, err.max())

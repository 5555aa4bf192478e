"""Which surface point each pixel of a spot's image sees (docs/physics.md section 5.1).

A spot's image is a Gaussian of sigma ``s`` (footprint ``s_f`` blurred by the lens ``s_l``).
Light landing at image position ``x`` left the surface at the point imaged at
``c + w (x - c)``, ``w = s_f^2 / s^2``; a pixel's phase is that of the light-weighted mean of
those points. The expected paths here come from a brute-force integral of the Gaussian over each
pixel (a 2001-point trapezoid per axis), the exact unprojection (no linearised ray) and the plane's
own ray cast, not from the functions under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tofeval.camera import spot_light_origin
from tofeval.config import CameraConfig, LightConfig, SpotsConfig, TofConfig
from tofeval.sim.light import spot_returns, spot_truth
from tofeval.sim.scene import Plane

E = np.array([0.02, -0.01, 0.0])


def _landed_mean(c: float, p: int, s: float, h: float = 0.5) -> float:
    x = np.linspace(p - h, p + h, 2001)
    g = np.exp(-0.5 * ((x - c) / s) ** 2)
    return float(np.trapezoid(x * g, x) / np.trapezoid(g, x))


@pytest.mark.parametrize(("c", "p", "s", "h"), [(10.3, 10, 1.0, 0.5), (10.3, 11, 0.7, 0.5),
                                                (4.9, 3, 1.2, 0.5), (7.45, 7, 1.1, 1.5)])
def test_light_origin_is_the_mean_landing_point_scaled_by_the_footprint_share(c, p, s, h):
    landed = _landed_mean(c, p, s, h)
    for w in (0.0, 0.37, 1.0):
        got = float(spot_light_origin(c, p, s, w, h))
        assert got == pytest.approx(c + w * (landed - c), abs=1e-6)


@pytest.mark.parametrize("p", [3, 8, 12, 40, -3, -8, -40])
def test_light_origin_far_in_the_tails_is_the_truncated_mean(p):
    # where the differences of Phi near 1 and of the density near 0 cancel or underflow: the
    # truncated normal's mean from scipy's own truncnorm
    from scipy.stats import truncnorm

    expected = truncnorm.mean(p - 0.5, p + 0.5)
    assert float(spot_light_origin(0.0, p, 1.0, 1.0)) == pytest.approx(expected, abs=1e-9)


def _setup(psf_px: float, tilt=(25.0, -20.0)):
    cam = CameraConfig(width_px=160, height_px=120, fx_px=110.0, fy_px=110.0, cx_px=79.5,
                       cy_px=59.5, distortion=(-0.12, 0.03, 0.0, 0.0, 0.0), psf_sigma_px=psf_px)
    # a sparse lattice (pitch ~40 px, windows at most 29 px wide): each pixel's spot is the
    # nearest centre
    spots = SpotsConfig(rows=3, cols=3, pitch_x_deg=20.0, pitch_y_deg=20.0, divergence_deg=0.5)
    cfg = TofConfig(camera=cam, light=LightConfig(kind="spots", spots=spots,
                                                  emitter_offset_m=tuple(E)))
    intr = cam.intrinsics()
    scene = Plane(0.9, *tilt)
    st = spot_truth(light_cfg=cfg.light, camera_cfg=cam, intrinsics=intr, scene=scene,
                    emitter_offset_m=E, reflectivity=0.5)
    ret = spot_returns(st, intrinsics=intr, electrons_per_w=1e15, emitter_offset_m=E)
    return st, ret, intr, scene, cam


def _owner(st, ret, intr):
    """The spot of each return: the nearest visible centre (windows never reach halfway)."""
    w = intr.width
    col, row = ret.pixel % w, ret.pixel // w
    vis = np.flatnonzero(st.visible)
    d2 = (col[:, None] - st.u[vis][None, :]) ** 2 + (row[:, None] - st.v[vis][None, :]) ** 2
    return vis[np.argmin(d2, axis=1)]


def _expected_paths(st, ret, intr, scene):
    """Brute force: the mean landing point over each pixel, the footprint share, the exact ray
    and the plane's hit."""
    w = intr.width
    col, row = ret.pixel % w, ret.pixel // w
    own = _owner(st, ret, intr)
    s, fw = st.sigma_px[own], st.footprint_weight[own]
    u0, v0 = st.u[own], st.v[own]
    qu = np.array([a + f * (_landed_mean(a, c, sg) - a)
                   for a, c, sg, f in zip(u0, col, s, fw, strict=True)])
    qv = np.array([a + f * (_landed_mean(a, r, sg) - a)
                   for a, r, sg, f in zip(v0, row, s, fw, strict=True)])
    rays = intr.rays_at(qu, qv)
    y = scene.cast(np.zeros(3), rays).t[:, None] * rays
    return np.linalg.norm(y - E, axis=1) + np.linalg.norm(y, axis=1)


@pytest.mark.parametrize("psf_px", [0.0, 0.5, 3.0])
def test_each_pixel_sees_the_surface_point_its_light_comes_from(psf_px):
    st, ret, intr, scene, cam = _setup(psf_px)
    expected = _expected_paths(st, ret, intr, scene)
    bright = ret.electrons > 1e-3 * ret.electrons.max()  # the pixels that carry the light
    own = _owner(st, ret, intr)
    col, row = ret.pixel % intr.width, ret.pixel // intr.width
    near = np.hypot(col - st.u[own], row - st.v[own]) <= 2.0
    # the simulator interpolates each spot's path biquadratically from pixel centres 2 px apart
    # (error ~ offset^3; here largest in the corner of a k1 = -0.12 lens on a plane tilted
    # 25/-20 deg: 1.9e-5 m within 2 px of the centre, 5.0e-5 m out to 4 px), against the
    # millimetres of the effect itself (the next test)
    np.testing.assert_allclose(ret.path_m[near], expected[near], atol=3e-5)
    np.testing.assert_allclose(ret.path_m[bright], expected[bright], atol=8e-5)
    # the footprint share follows from the divergence and the lens blur
    s_f = math.radians(0.5) * cam.fx_px * (st.path_m - st.radial_m) / st.radial_m
    vis = st.visible
    np.testing.assert_allclose(st.footprint_weight[vis],
                               s_f[vis] ** 2 / (s_f[vis] ** 2 + psf_px**2), rtol=1e-9)


def test_a_sharp_lens_makes_the_peak_pixel_see_a_path_other_than_the_centre():
    """The effect the pipeline must follow: mm, not um, on a tilted plane off axis."""
    st, ret, intr, _, _ = _setup(0.0)
    centre = st.path_m[_owner(st, ret, intr)]
    peak = ret.electrons > 0.5 * ret.electrons.max()
    assert np.max(np.abs(ret.path_m - centre)[peak]) > 1e-3
    # a point-like footprint (all of the width from the lens): every pixel sees the centre
    st0, ret0, intr0, _, _ = _setup(50.0)
    assert st0.footprint_weight[st0.visible].max() < 1e-3
    near = np.abs(ret0.path_m - st0.path_m[_owner(st0, ret0, intr0)])
    assert np.max(near[ret0.electrons > 0.5 * ret0.electrons.max()]) < 2e-4  # w * 12 px * mm/px

"""Where the projector's spots land and what they return, with a LARGE emitter baseline.

docs/physics.md section 4 and ``tofeval.sim.light``: a grating order ``d`` cast from the emitter
``e`` hits the plane ``z = Z`` at ``x = e + t_e d`` and is seen from the camera at ``r_c = |x|``;
its returned power at the aperture is

    P = rho P_j / pi * cos(theta_out) * A_ap cos(theta_field) / r_c^2 * T * FF

(``theta_out`` between the surface normal and the way back to the camera, ``theta_field`` the
camera's field angle; all of the beam lands), its image sigma is
``sqrt((div * t_e / r_c * f_px)^2 + psf^2)`` pixels and its path ``t_e + r_c``. With the emitter
at the camera centre ``t_e = r_c`` and, on the optical axis, every cosine is 1, which is what the
radiometry tests use; an emitter 0.3 m off the axis separates all of these factors.
"""

from __future__ import annotations

import math

import numpy as np

from tofeval.config import LightConfig, SpotsConfig, TofConfig
from tofeval.sim.light import spot_truth
from tofeval.sim.scene import Plane

Z = 1.0
E = np.array([0.3, -0.1, 0.0])
PITCH_DEG = 10.0


def test_spot_power_size_and_path_with_a_large_baseline():
    spots = SpotsConfig(rows=3, cols=3, pitch_x_deg=PITCH_DEG, pitch_y_deg=PITCH_DEG,
                        divergence_deg=0.5)
    cfg = TofConfig(light=LightConfig(kind="spots", spots=spots, emitter_offset_m=tuple(E)))
    cam, lc = cfg.camera, cfg.light
    intr = cam.intrinsics()
    rho = 0.8
    st = spot_truth(light_cfg=lc, camera_cfg=cam, intrinsics=intr, scene=Plane(Z),
                    emitter_offset_m=E, reflectivity=rho)
    # the grating orders, written out: sines spaced by sin(pitch), row-major
    s = math.sin(math.radians(PITCH_DEG))
    gx, gy = np.meshgrid(np.array([-1, 0, 1]) * s, np.array([-1, 0, 1]) * s)
    d = np.column_stack([gx.ravel(), gy.ravel(), np.sqrt(1 - gx.ravel() ** 2 - gy.ravel() ** 2)])
    t_e = (Z - E[2]) / d[:, 2]
    x = E + t_e[:, None] * d
    r_c = np.linalg.norm(x, axis=1)
    cos_back = x[:, 2] / r_c  # normal -z against the way back -x / r_c; equals cos(field) here
    p_j = spots.doe_efficiency * lc.optical_power_w / 9
    power = (rho * p_j / math.pi * cos_back * cam.aperture_area_m2 * cos_back / r_c**2
             * cam.lens_transmission * cam.fill_factor)
    sigma = np.hypot(math.radians(0.5) * t_e / r_c * cam.fx_px, cam.psf_sigma_px)
    assert st.visible.all()
    np.testing.assert_allclose(st.points, x, atol=1e-12)
    np.testing.assert_allclose(st.path_m, t_e + r_c, rtol=1e-12)
    np.testing.assert_allclose(st.power_w, power, rtol=1e-9)
    np.testing.assert_allclose(st.sigma_px, sigma, rtol=1e-9)
    np.testing.assert_allclose(st.u, cam.fx_px * x[:, 0] / x[:, 2] + cam.cx_px, atol=1e-9)
    np.testing.assert_allclose(st.v, cam.fy_px * x[:, 1] / x[:, 2] + cam.cy_px, atol=1e-9)
    # the factors differ from 1 by several percent: the test separates them
    assert np.min(t_e / r_c) < 0.97 and np.min(cos_back) < 0.96

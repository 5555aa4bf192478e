"""Radiometry against closed forms (docs/physics.md section 4)."""

import math

import numpy as np
from scipy.constants import c, h

from tests.sim.conftest import small_config
from tofeval.conditions import Conditions
from tofeval.config import TofConfig
from tofeval.sim.simulate import Simulator

PARALLAX_OFF = ()


def _amp(sim, cond):
    amp, spots = sim.amplitude_dn(cond)
    return amp, spots


def test_flood_centre_pixel_matches_closed_form():
    cfg = small_config("flood", effects=PARALLAX_OFF, width=49, height=37)
    sim = Simulator(cfg)
    cond = Conditions(distance_m=1.5, reflectivity=0.5, integration_time_s=500e-6)
    amp, _ = _amp(sim, cond)
    cam, lc, s = cfg.camera, cfg.light, cfg.sensor
    e = lc.flood.efficiency * lc.optical_power_w / lc.flood.solid_angle_sr / 1.5**2
    radiance = 0.5 * e / math.pi
    omega_pix = 1.0 / (cam.fx_px * cam.fy_px)  # centre pixel of a pinhole camera
    p_pix = radiance * cam.aperture_area_m2 * omega_pix * cam.lens_transmission * cam.fill_factor
    n_e = p_pix * 500e-6 * s.quantum_efficiency * lc.wavelength_m / (h * c)
    expected_dn = s.demodulation_contrast * n_e / 2 / s.adc_gain_e_per_dn
    centre = amp[0, 18, 24]
    assert abs(centre / expected_dn - 1) < 1e-3


def test_flood_falls_as_inverse_square_and_cos7_on_a_wall():
    # uniform radiant intensity on a wall: irradiance ~ cos^3, camera etendue ~ cos^4
    cfg = small_config("flood", effects=PARALLAX_OFF, width=49, height=37)
    sim = Simulator(cfg)
    a1, _ = _amp(sim, Conditions(distance_m=1.0))
    a2, _ = _amp(sim, Conditions(distance_m=2.0))
    assert np.allclose(a1[0, 18, 24] / a2[0, 18, 24], 4.0, rtol=1e-12)
    rays = sim.intrinsics.pixel_rays
    cos = rays[..., 2]
    ratio = a1[0] / a1[0, 18, 24]
    inside = np.isfinite(ratio) & (ratio > 0)
    # pixel solid angle by finite differences: second-order accurate, ~1e-4 at the edge
    # cos^7 holds for the pixel centre; the square spans a range
    assert np.allclose(ratio[inside], cos[inside] ** 7, rtol=2e-3)


def test_equal_optical_power_and_spot_energy_conservation():
    cfg = small_config("spots", effects=PARALLAX_OFF, width=160, height=120,
                       spots={"rows": 5, "cols": 7, "pitch_x_deg": 8.0, "pitch_y_deg": 8.0})
    sim = Simulator(cfg)
    cond = Conditions(distance_m=1.0)
    ctx = sim.context(cond, np.random.default_rng(0))
    returns, spots = sim.direct_returns(ctx)
    inside = spots.in_image(sim.intrinsics, margin_px=6)
    per_spot = np.zeros(len(spots.u))
    # electrons rendered per spot = its aperture power x electrons per watt (erf sums to 1)
    for j in np.flatnonzero(inside):
        u0, v0 = spots.u[j], spots.v[j]
        pix = returns.pixel
        rr, cc = pix // 160, pix % 160
        near = (np.abs(cc - u0) < 6) & (np.abs(rr - v0) < 6)
        per_spot[j] = returns.electrons[near].sum()
    expected = spots.power_w[inside] * ctx.electrons_per_w
    assert np.allclose(per_spot[inside], expected, rtol=1e-6)
    # the spot's returned power: rho P_j cos(out) / pi * A_ap cos(field) / r^2 (all of the beam
    # lands)
    centre = np.argmin(np.hypot(spots.u - 79.5, spots.v - 59.5) + np.where(inside, 0, 1e9))
    lc, cam = cfg.light, cfg.camera
    x = spots.points[centre]
    r = np.linalg.norm(x)
    cos = x[2] / r
    p_j = lc.spots.doe_efficiency * lc.optical_power_w / 35
    exp_p = (0.8 * p_j / math.pi * cos * cam.aperture_area_m2 * cos / r**2
             * cam.lens_transmission * cam.fill_factor)
    assert abs(spots.power_w[centre] / exp_p - 1) < 1e-9


def test_spot_image_moves_as_f_b_over_z():
    cfg = TofConfig()  # default camera and lattice, emitter 2 cm along x
    with_px = Simulator(cfg)
    no_px = Simulator(cfg, effects=[])
    fx = cfg.camera.fx_px
    b = cfg.light.emitter_offset_m[0]
    for z in (0.2, 0.5, 1.0, 2.0, 4.0):
        s1 = with_px.context(Conditions(distance_m=z), np.random.default_rng(0))
        s0 = no_px.context(Conditions(distance_m=z), np.random.default_rng(0))
        _, sp1 = with_px.direct_returns(s1)
        _, sp0 = no_px.direct_returns(s0)
        du = sp1.u - sp0.u
        ok = np.isfinite(du)
        assert ok.sum() > 2000
        np.testing.assert_allclose(du[ok], fx * b / z, atol=1e-9 * fx / z + 1e-9)
        np.testing.assert_allclose(sp1.v[ok], sp0.v[ok], atol=1e-9)

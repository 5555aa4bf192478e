"""The spot pipeline puts each range on the ray of the surface point its pixel saw.

docs/physics.md section 5.1: the representative pixel of a spot sees the surface point imaged at
``q = c + w (x_bar - c)``, not the spot's centre ``c``; off axis on a tilted plane the two paths
differ by millimetres. A noise-free simulated frame (no effect enabled: no noise, no wobble) is
processed, and the error of each point along its own ray is measured against the plane: with
the rays of ``q`` it is a small fraction of a millimetre, with the rays of ``c`` (what the
pipeline did before) it reaches millimetres.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tofeval.conditions import Conditions
from tofeval.config import CameraConfig, EffectsConfig, LightConfig, SpotsConfig, TofConfig
from tofeval.device import Device
from tofeval.pipeline.frame import process_frame, radial_errors
from tofeval.pipeline.spot_mode import spot_image_variance_px2
from tofeval.sim.scene import Plane
from tofeval.sim.simulate import Simulator

TILT = (20.0, -25.0)


def _frame(psf_px: float, divergence_deg: float = 0.25):
    cam = CameraConfig(psf_sigma_px=psf_px)
    spots = SpotsConfig(rows=15, cols=20, pitch_x_deg=3.5, pitch_y_deg=3.5,
                        divergence_deg=divergence_deg)
    cfg = TofConfig(camera=cam, light=LightConfig(kind="spots", spots=spots),
                    effects=EffectsConfig(enabled=()))
    sim = Simulator(cfg)
    cond = Conditions(distance_m=1.0, tilt_x_deg=TILT[0], tilt_y_deg=TILT[1])
    raw = sim.frame(cond, seed=0).raw
    return cfg, Device.from_config(cfg), raw, Plane(1.0, *TILT)


@pytest.mark.parametrize("psf_px", [0.0, 0.5, 1.0])
def test_spot_ranges_lie_on_the_surface(psf_px):
    cfg, device, raw, scene = _frame(psf_px)
    res = process_frame(raw, device, config=cfg.pipeline)
    ok = res.valid
    assert ok.sum() > 200
    err = radial_errors(res, device, scene)[ok]
    # the old rays (the spot's centre) for the same measured path (no emitter offset: t = L/2)
    rays_c = device.intrinsics.rays_at(res.u, res.v)
    truth_c = scene.cast(np.zeros(3), rays_c).t
    err_c = (res.radial_m - truth_c)[ok]
    assert np.max(np.abs(err_c)) > 1e-3  # what the centre's ray gets wrong: millimetres
    # left: the sub-pixel position's own bias (a 3-point log-parabola on a pixel-integrated
    # Gaussian, <= 1e-3 px) times (1 - w), the sigma estimate's 0.007 px^2 (times d w / d s^2
    # ~ 0.2 / px^2 and the ~0.3 px to the pixel) and the simulator's own interpolation of the
    # path (a few um): ~5e-4 px of position at ~9 mm/px of path here, 5 um; measured <= 3 um,
    # against 3-6 mm along the centre's ray
    assert np.max(np.abs(err)) < 8e-6, np.max(np.abs(err))
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.sqrt(np.mean(err_c**2))


def test_the_pipeline_reads_the_spot_width_from_the_image():
    cfg, device, raw, _ = _frame(0.5)
    res = process_frame(raw, device, config=cfg.pipeline)
    amp = np.hypot(raw[0, 0] - raw[0, 2], raw[0, 1] - raw[0, 3]) / 2  # 100 MHz amplitude image
    s2 = spot_image_variance_px2(amp, res.row, res.col, res.valid)
    s_f = math.radians(0.25) * cfg.camera.fx_px  # footprint sigma on axis (t_e / r_c = 1)
    # the footprint grows off axis and on the tilted plane by a few percent
    assert s2 == pytest.approx(s_f**2 + 0.5**2, rel=0.1)


def _landed_mean(c: float, p: int, s: float) -> float:
    x = np.linspace(p - 0.5, p + 0.5, 2001)
    g = np.exp(-0.5 * ((x - c) / s) ** 2)
    return float(np.trapezoid(x * g, x) / np.trapezoid(g, x))


@pytest.mark.parametrize("psf_px", [0.0, 3.0])
def test_the_ray_moves_from_the_centre_by_the_footprint_share(psf_px):
    """``q - c = w (x_bar - c)``: through a sharp lens all the way to where the light lands in
    the pixel, through a blur of 3 px a tenth of it (w = s_f^2 / (s_f^2 + psf^2))."""
    cfg, device, raw, _ = _frame(psf_px)
    res = process_frame(raw, device, config=cfg.pipeline)
    ok = np.flatnonzero(res.valid & (np.abs(res.u - res.col) > 0.2))
    s_f = math.radians(0.25) * cfg.camera.fx_px
    s = math.hypot(s_f, psf_px)
    w = s_f**2 / s**2
    expected = np.array([w * (_landed_mean(res.u[k], res.col[k], s) - res.u[k]) for k in ok])
    got = (res.ray_u - res.u)[ok]
    # the footprint grows by a few percent off axis and on the tilted plane: 10 % of the shift
    np.testing.assert_allclose(got, expected, atol=0.1 * np.max(np.abs(expected)))
    assert np.max(np.abs(expected)) > (0.25 if psf_px == 0 else 0.02)

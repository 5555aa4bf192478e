"""lens_scatter: a normalised halo, light conserved, dim pixels pulled toward bright ones."""

import numpy as np
import pytest
from multipath_helpers import small_config
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.conditions import Conditions
from tofeval.effects import REGISTRY
from tofeval.effects import lens_scatter as ls
from tofeval.effects.lens_scatter import LensScatter, LensScatterParams, scatter_image
from tofeval.sim.forward import Phasors
from tofeval.sim.simulate import Simulator


def test_registered_and_validated():
    assert REGISTRY["lens_scatter"] is LensScatter
    with pytest.raises(ValueError, match="sum"):
        LensScatterParams(fraction=0.7, components=((0.5, 3.0),))


@pytest.mark.parametrize("sigma", [2.0, 12.0])  # the OpenCV and the FFT path
def test_point_spread_is_the_gaussian_halo(sigma):
    h, w = 161, 181
    img = np.zeros((h, w))
    img[80, 90] = 1.0
    out = scatter_image(img, terms=((0.05, sigma),))
    # light conserved (the halo stays on the sensor here: 80 px > 6 sigma)
    assert out.sum() == pytest.approx(1.0, abs=1e-12)
    # the pixel keeps 95 % plus the halo's own centre; the halo is the sampled Gaussian of
    # radius ceil(4 sigma), normalised to 1
    rad = int(np.ceil(4 * sigma))
    g = np.exp(-0.5 * (np.arange(-rad, rad + 1) / sigma) ** 2)
    g /= g.sum()
    want = np.zeros((h, w))
    want[80 - rad:81 + rad, 90 - rad:91 + rad] = 0.05 * np.outer(g, g)
    want[80, 90] += 0.95
    assert np.allclose(out, want, rtol=1e-9, atol=1e-15)


def test_fft_and_separable_filter_agree():
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 1, (3, 48, 64))
    a = scatter_image(img, terms=((0.1, 5.0),))  # separable (sigma <= 6)
    old = ls._FFT_ABOVE_PX
    try:
        ls._FFT_ABOVE_PX = 1.0  # force the FFT
        b = scatter_image(img, terms=((0.1, 5.0),))
    finally:
        ls._FFT_ABOVE_PX = old
    assert np.allclose(a, b, rtol=0, atol=1e-12)


def test_light_leaving_the_sensor_is_lost():
    img = np.ones((40, 40))
    out = scatter_image(img, terms=((0.2, 20.0),))
    assert out.sum() < img.sum()
    assert out[20, 20] < 1.0  # even the centre loses what its halo throws off the sensor


def test_dim_pixels_pulled_toward_bright_ones():
    # a bright disc (phase 1.0) on a dim background (phase 2.0): after the halo, the
    # background's phase moves toward 1.0, by Im(H e^{-i phi}) / |Z| to first order
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    bright = (yy - 60) ** 2 + (xx - 80) ** 2 < 15**2
    amp = np.where(bright, 1000.0, 10.0)
    phase = np.where(bright, 1.0, 2.0)
    z = (amp * np.exp(1j * phase))[None]
    eff = LensScatter({"fraction": 0.01, "sigma_px": 25.0})
    out = eff.phasors(Phasors({1: z.copy()}, np.abs(z[0])), None).harmonic[1]
    d_phase = np.angle(out[0] / z[0])
    ring = (~bright) & ((yy - 60) ** 2 + (xx - 80) ** 2 < 40**2)
    assert np.all(d_phase[ring] < 0)  # toward 1.0 rad
    halo = out[0] - 0.99 * z[0]  # what the halo brought
    first_order = np.imag(halo * np.exp(-1j * phase)) / (0.99 * amp)
    # first order in q = |H| / |Z|: the relative difference is of order q
    q = np.abs(halo[ring]) / (0.99 * amp[ring])
    rel = np.abs(d_phase[ring] - first_order[ring]) / np.abs(first_order[ring])
    assert np.all(rel <= 2 * q)
    assert np.abs(d_phase[bright]).max() < 0.1 * np.abs(d_phase[ring]).min()


def test_basis_recovers_a_constant_halo():
    import pandas as pd

    rng = np.random.default_rng(0)
    n = 500
    f = np.repeat([100e6, 80e6], n // 2)
    amp = rng.uniform(50, 2000, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    h = {100e6: 3.0 - 2.0j, 80e6: -1.0 + 4.0j}  # halo phasor (DN, I + iQ)
    z = 2 * amp * np.exp(1j * phi)
    hz = np.array([h[x] for x in f])
    bias = SPEED_OF_LIGHT / (4 * np.pi * f) * np.angle((z + hz) / z)
    pts = pd.DataFrame({"frequency_hz": f, "amplitude_dn": amp, "phase_rad": phi})
    eff = LensScatter()
    b = eff.basis(pts)
    coef, *_ = np.linalg.lstsq(b, bias, rcond=None)
    p = eff.parameters_from_fit(coef)
    # first order in |H| / |Z| (< 4 %): the fit is within that of the truth
    assert p["halo_im_100000000hz_dn"] == pytest.approx(-2.0, rel=0.05)
    assert p["halo_re_100000000hz_dn"] == pytest.approx(3.0, rel=0.05)
    assert p["halo_im_80000000hz_dn"] == pytest.approx(4.0, rel=0.05)
    assert p["halo_re_80000000hz_dn"] == pytest.approx(-1.0, rel=0.1)


def test_in_the_simulator_spot_mode_lights_the_gaps():
    # spots on a plane: without scatter the between-spot pixels get (almost) nothing;
    # with it they carry about fraction x mean spot signal
    cfg0 = small_config("spots", effects=("parallax",), width=80, height=60)
    cfg1 = small_config("spots", effects=("parallax", "lens_scatter"), width=80, height=60,
                        params={"lens_scatter": {"fraction": 0.05, "sigma_px": 20.0}})
    cond = Conditions(distance_m=1.0, integration_time_s=3e-4)
    e0 = Simulator(cfg0).signal(cond)[1].electrons
    e1 = Simulator(cfg1).signal(cond)[1].electrons
    gaps = e0 < 1e-6 * e0.max()
    assert gaps.sum() > 0.3 * e0.size
    centre = np.zeros_like(gaps)
    centre[15:45, 20:60] = True
    mean_signal = e0.mean()
    assert np.median(e1[gaps & centre]) == pytest.approx(0.05 * mean_signal, rel=0.3)
    assert e1.sum() <= e0.sum() * (1 + 1e-12)

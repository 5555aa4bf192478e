"""Spot selection on Gaussian-blob lattices: completeness, plateaus, borders, sub-pixel bias."""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_synth import gaussian_blobs, lattice_centres, raw_from_phase

from tofeval.errors import InputError
from tofeval.pipeline import select_spots, spot_phasor, spot_saturated

SHAPE = (96, 128)
PITCH = 6
OPTS = dict(sigma_px=1.0, threshold_dn=20.0, window_px=3)


def _match(spots, uv):
    """Index of the true blob nearest each detection, and the position errors."""
    dist = np.hypot(spots.u[:, None] - uv[None, :, 0], spots.v[:, None] - uv[None, :, 1])
    j = dist.argmin(axis=1)
    return j, spots.u - uv[j, 0], spots.v - uv[j, 1]


# Measured maximum centroid error (px) on this lattice (pitch 6 px, offsets uniform in +-0.5 px,
# noise-free, 300 blobs), per sigma: (r = 1, r = 2, gaussian). The centroid's truncated window
# pulls towards the pixel centre; at pitch 6 the r = 2 window also reaches the neighbours' tails.
MAX_ERROR_PX = {0.8: (0.12, 0.02, 1e-3), 1.0: (0.16, 0.07, 1e-3), 1.5: (0.28, 0.32, 0.03)}


@pytest.mark.parametrize("sigma", sorted(MAX_ERROR_PX))
def test_lattice_every_blob_once_and_subpixel_error(sigma):
    rng = np.random.default_rng(10 + int(10 * sigma))
    uv = lattice_centres(SHAPE, PITCH, 4, rng)
    img, owner = gaussian_blobs(SHAPE, uv, sigma, 500.0)
    errors = {}
    for key, sub, r in (("c1", "centroid", 1), ("c2", "centroid", 2), ("g", "gaussian", 1)):
        s = select_spots(img, **OPTS, subpixel=sub, centroid_radius_px=r)
        j, eu, ev = _match(s, uv)
        assert len(s) == len(uv)  # nothing else found
        assert np.array_equal(np.sort(j), np.arange(len(uv)))  # every blob exactly once
        assert np.array_equal(owner[s.rows, s.cols], j)  # the pixel lies on its own blob
        # the representative is the nearest pixel; at sigma 1.5 the neighbours' tails may shift
        # the filtered maximum by one pixel
        reach = np.sqrt(0.5) if sigma <= 1.0 else np.sqrt(1.5**2 + 0.5**2)
        assert np.all(np.hypot(s.rows - uv[j, 1], s.cols - uv[j, 0]) <= reach + 1e-9)
        errors[key] = np.abs(np.concatenate([eu, ev]))
        assert abs(np.mean(eu)) < 0.02 and abs(np.mean(ev)) < 0.02  # no net shift
    for key, limit in zip(("c1", "c2", "g"), MAX_ERROR_PX[sigma], strict=True):
        assert errors[key].max() < limit, (key, errors[key].max())
    if sigma <= 1.0:  # the brief's target: within ~0.05 px at sigma ~1 px (r = 2; isolated 0.04)
        assert np.sqrt(np.mean(errors["c2"] ** 2)) < 0.03


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_symmetric_blob_on_pixel_centre_is_exact(radius):
    yy, xx = np.mgrid[0:21, 0:21]
    img = 300 * np.exp(-((xx - 10) ** 2 + (yy - 8) ** 2) / 2.4) + 7 * ((xx - 10) ** 2 < 3)
    s = select_spots(img, **OPTS, subpixel="centroid", centroid_radius_px=radius)
    assert (s.rows.tolist(), s.cols.tolist()) == ([8], [10])
    assert s.u[0] == pytest.approx(10.0, abs=1e-12) and s.v[0] == pytest.approx(8.0, abs=1e-12)


def test_isolated_blob_centroid_bias_against_offset():
    """Isolated point-sampled blob, sigma 1 px, offsets over the whole pixel: documented bias."""
    worst = {1: 0.0, 2: 0.0}
    yy, xx = np.mgrid[0:15, 0:15]
    for du in np.linspace(-0.5, 0.5, 11):
        for dv in np.linspace(-0.5, 0.5, 11):
            img = 500 * np.exp(-((xx - 7 - du) ** 2 + (yy - 7 - dv) ** 2) / 2)
            for r in worst:
                s = select_spots(img, **OPTS, subpixel="centroid", centroid_radius_px=r)
                assert len(s) == 1
                err = max(abs(s.u[0] - 7 - du), abs(s.v[0] - 7 - dv))
                worst[r] = max(worst[r], err)
            g = select_spots(img, **OPTS, subpixel="gaussian")
            assert g.u[0] == pytest.approx(7 + du, abs=1e-5)
            assert g.v[0] == pytest.approx(7 + dv, abs=1e-5)
    assert 0.14 < worst[1] < 0.17  # r = 1: 0.16 px
    assert 0.03 < worst[2] < 0.05  # r = 2: 0.04 px


def test_blob_between_two_pixels_gives_one_detection():
    yy, xx = np.mgrid[0:15, 0:16]
    img = 400 * np.exp(-((xx - 7.5) ** 2 + (yy - 7.0) ** 2) / 2)  # exact tie of cols 7 and 8
    for sub in ("none", "centroid", "gaussian"):
        s = select_spots(img, **OPTS, subpixel=sub)
        assert len(s) == 1 and s.rows[0] == 7 and s.cols[0] in (7, 8)
        if sub != "none":
            assert s.u[0] == pytest.approx(7.5, abs=0.1 if sub == "centroid" else 1e-9)
            assert s.v[0] == pytest.approx(7.0, abs=1e-12)
    # a clipped flat top (3 x 2 plateau) is also one spot, at the plateau's middle row
    flat = np.minimum(img * 1.5, 0.9 * img.max() * 1.5)
    s = select_spots(flat, sigma_px=0.0, threshold_dn=20, window_px=3)
    assert len(s) == 1 and s.rows[0] == 7


def test_border_rejection_as_documented():
    h, w = 20, 30
    uv = np.array([[4.0, 0.0], [15.0, 1.0], [0.0, 10.0], [29.0, 12.0], [20.0, 18.0], [5.0, 10.0]])
    img, _ = gaussian_blobs((h, w), uv, 1.0, 500.0)
    s = select_spots(img, **OPTS, border_px=1)
    found = sorted(zip(s.rows.tolist(), s.cols.tolist(), strict=True))
    assert found == [(1, 15), (10, 5), (18, 20)]  # rows 0 / cols 0, 29 rejected; row 1 kept
    # the window shrinks symmetrically at the edge: a blob centred on row 1 stays exact in v
    assert s.v[s.rows == 1][0] == pytest.approx(1.0, abs=1e-12)
    s0 = select_spots(img, **OPTS, border_px=0)
    assert len(s0) == 6
    edge = s0.rows == 0
    assert s0.v[edge][0] == 0.0  # no room for a window across the edge: no sub-pixel shift
    assert len(select_spots(img, **OPTS, border_px=2)) == 1  # rows 1 and 18 of 20 now too close


def test_threshold_window_nan_and_options():
    uv = lattice_centres((40, 40), 6, 4, np.random.default_rng(3))
    img, _ = gaussian_blobs((40, 40), uv, 1.0, 100.0)
    assert len(select_spots(img, sigma_px=1.0, threshold_dn=1e4, window_px=3)) == 0
    # an even window is widened to the next odd size: 4 behaves as 5
    a = select_spots(img, sigma_px=1.0, threshold_dn=20, window_px=4)
    b = select_spots(img, sigma_px=1.0, threshold_dn=20, window_px=5)
    np.testing.assert_array_equal(a.rows, b.rows)
    bad = img.copy()
    bad[:, :10] = np.nan
    s = select_spots(bad, **OPTS)
    assert len(s) > 0 and np.all(s.cols >= 10)
    assert np.isnan(bad).sum() == 400  # input untouched
    with pytest.raises(InputError):
        select_spots(np.zeros((2, 3, 4)), **OPTS)
    with pytest.raises(InputError):
        select_spots(img, **OPTS, subpixel="parabola")


def test_spot_phasor_peak_and_sum3x3():
    rng = np.random.default_rng(11)
    phase = rng.uniform(0, 2 * np.pi, (2, 9, 9))
    amp = rng.uniform(10, 100, (2, 9, 9))
    raw = raw_from_phase(phase, amp, 500.0)
    rows, cols = np.array([4, 0]), np.array([4, 8])
    z = spot_phasor(raw, rows, cols, mode="peak")
    np.testing.assert_allclose(z, 2 * amp[:, rows, cols] * np.exp(1j * phase[:, rows, cols]))
    zs = spot_phasor(raw, rows, cols, mode="sum3x3")
    ref = 2 * amp * np.exp(1j * phase)
    np.testing.assert_allclose(zs[:, 0], ref[:, 3:6, 3:6].sum(axis=(1, 2)))
    np.testing.assert_allclose(zs[:, 1], ref[:, 0:2, 7:9].sum(axis=(1, 2)))  # clipped at the corner
    # one surface (same phase): amplitudes add
    same = raw_from_phase(np.full((1, 9, 9), 1.2), amp[:1], 0.0)
    zz = spot_phasor(same, [4], [4], mode="sum3x3")
    assert np.abs(zz[0, 0]) / 2 == pytest.approx(amp[0, 3:6, 3:6].sum())
    assert np.angle(zz[0, 0]) == pytest.approx(1.2)
    sat = raw.copy()
    sat[1, 3, 3, 5] = 4095
    assert spot_saturated(sat, rows, cols, full_scale_dn=4095, mode="peak").tolist() == [
        False,
        False,
    ]
    assert spot_saturated(sat, rows, cols, full_scale_dn=4095, mode="sum3x3").tolist() == [
        True,
        False,
    ]
    with pytest.raises(InputError):
        spot_phasor(raw, [9], [0])

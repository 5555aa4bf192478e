"""Temperature and wobble corrections and their least-squares fits, against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

from tofeval.errors import InputError
from tofeval.pipeline import (
    TemperatureModel,
    WobbleTable,
    fit_temperature,
    fit_wobble_table,
    phase_to_distance_m,
    wrap_phase,
    wrap_signed,
)

TWO_PI = 2 * np.pi
TEMPS = np.arange(10.0, 71.0, 5.0)  # the paper's incubator: 10 to 70 degC in 5 degC steps


def test_temperature_model_distance_and_phase_agree():
    m = TemperatureModel(0.014, 25.0)
    assert float(m.correct_distance(1.0, 35.0)) == pytest.approx(1.0 - 0.14, abs=1e-15)
    for f in (80e6, 100e6):
        # the phase offset is the same drift expressed at that frequency
        assert float(phase_to_distance_m(m.phase_offset_rad(f, 45.0), f)) == pytest.approx(0.28)
    per_pixel = TemperatureModel(np.array([[0.01, 0.02]]), 20.0)
    np.testing.assert_allclose(per_pixel.correct_distance(np.ones((1, 2)), 30.0), [[0.9, 0.8]])
    np.testing.assert_allclose(per_pixel.drift_m(30.0, rows=[0], cols=[1]), [0.2])


def test_fit_temperature_global_recovers_k_within_noise():
    """Noise 1 mm per capture: sigma_k = 1 mm / sqrt(sum (T - mean)^2) = 1.48e-5 m/degC."""
    rng = np.random.default_rng(30)
    k_true, sigma = 0.0142, 1e-3
    sigma_k = sigma / np.sqrt(np.sum((TEMPS - TEMPS.mean()) ** 2))
    ks, errs = [], []
    for _ in range(200):
        d = 1.0 + k_true * (TEMPS - 25.0) + rng.normal(0, sigma, TEMPS.size)
        fit = fit_temperature(TEMPS, d, t_ref_c=25.0)
        ks.append(fit.k_t_m_per_c)
        errs.append(fit.k_stderr)
    ks = np.asarray(ks)
    assert abs(ks.mean() - k_true) < 4 * sigma_k / np.sqrt(200)  # unbiased
    assert np.std(ks) == pytest.approx(sigma_k, rel=0.25)  # 200 draws: 5 % sd of an sd, 5 sigma
    assert np.median(errs) == pytest.approx(sigma_k, rel=0.15)  # stderr estimates the spread
    one = fit_temperature(TEMPS, 1.0 + k_true * (TEMPS - 25.0), t_ref_c=25.0)
    assert one.k_t_m_per_c == pytest.approx(k_true, abs=1e-15)
    assert one.intercept_m == pytest.approx(1.0, abs=1e-14)
    assert one.residual_rms_m < 1e-14
    assert one.model().correct_distance(1.0 + k_true * 40.0, 65.0) == pytest.approx(1.0)


def test_fit_temperature_over_pixels_mean_and_per_pixel():
    rng = np.random.default_rng(31)
    k_map = rng.uniform(0.010, 0.016, (4, 5))
    offset = rng.uniform(-0.05, 0.05, (4, 5))  # per-pixel offsets (FPPN-like)
    d = 2.0 + offset[None] + k_map[None] * (TEMPS[:, None, None] - 40.0)
    d = d + rng.normal(0, 1e-4, d.shape)
    d[-3:, 0, 0] = np.nan  # one pixel lost at the three warmest captures
    d[:, 1, 1] = np.nan  # a pixel without any signal
    glob = fit_temperature(TEMPS, d, t_ref_c=40.0)
    some = np.isfinite(d).any(axis=0)
    sigma_k = 1e-4 / np.sqrt(np.sum((TEMPS - TEMPS.mean()) ** 2))
    # pooled within-pixel fit: the Sxx-weighted mean of the pixel slopes (the gappy pixel has
    # 10 temperatures: Sxx 2062.5 instead of 4550), within 5 sigma of that mean's noise
    w = np.where(np.isfinite(d[-1]), 4550.0, 2062.5)[some]
    k_expected = np.average(k_map[some], weights=w)
    tol = 5 * 1e-4 / np.sqrt(w.sum())
    assert glob.k_t_m_per_c == pytest.approx(k_expected, abs=tol)
    # intercept: each pixel moved to t_ref with the common slope; the gappy pixel's mean T is
    # 32.5 not 40, adding (k_00 - k) * 7.5 / 19 <= 3e-3 * 7.5 / 19 m
    assert glob.intercept_m == pytest.approx(2.0 + offset[some].mean(), abs=1.2e-3)
    # the plain per-temperature mean (no centring) jumps where the pixel mix changes
    naive = np.polyfit(TEMPS, np.nanmean(d.reshape(13, -1), axis=1), 1)[0]
    assert abs(naive - k_expected) > 3 * tol
    per = fit_temperature(TEMPS, d, t_ref_c=40.0, per_pixel=True)
    assert per.k_t_m_per_c.shape == (4, 5)
    good = np.isfinite(per.k_t_m_per_c)
    assert not good[1, 1] and good.sum() == 19
    # 5 sigma; the gappy pixel's Sxx is smaller (10 temperatures)
    assert np.max(np.abs(per.k_t_m_per_c[good] - k_map[good])) < 5 * sigma_k * np.sqrt(
        4550 / 2062.5
    )
    assert per.n_points[0, 0] == 10 and per.n_points[1, 1] == 0
    np.testing.assert_allclose(per.intercept_m[good], 2.0 + offset[good], atol=5e-4)
    with pytest.raises(InputError):
        fit_temperature(TEMPS, d[:5])


def _wobble_sweep(shape, rng, a4=0.05, a8=0.01, n_steps=24):
    """Measured and true phase of a 24-step delay sweep; e(phi_true), per-pixel start and phase."""
    phi0 = rng.uniform(0, TWO_PI, shape)
    p4 = rng.uniform(0, TWO_PI, shape)  # per-pixel wobble phase offset

    def err(x):
        return a4 * np.sin(4 * x + p4) + a8 * np.sin(8 * x)

    true = wrap_phase(phi0[None] + TWO_PI * np.arange(n_steps)[:, None, None] / n_steps)
    meas = wrap_phase(true + err(true))
    return meas[None], true[None], err


def _residual_pp(table, err, shape, n=720):
    """Worst over pixels of the residual peak-to-peak after correction / the wobble's own."""
    t = np.linspace(0, TWO_PI, n, endpoint=False)
    worst = 0.0
    for r in range(shape[0]):
        for c in range(shape[1]):
            e = err(t[:, None, None])[:, r, c]
            meas = wrap_phase(t + e)
            rows, cols = np.full(n, r), np.full(n, c)
            resid = wrap_signed(table.correct(meas, 0, rows, cols) - t)
            worst = max(worst, np.ptp(resid) / np.ptp(e))
    return worst


def test_wobble_fit_methods_residual_peak_to_peak():
    shape = (3, 4)
    meas, true, err = _wobble_sweep(shape, np.random.default_rng(32))
    res = {}
    for method, n_nodes, interp in (
        ("fourier", 96, "cubic"),
        ("fourier", 48, "cubic"),
        ("fourier", 96, "linear"),
        ("fourier_measured", 96, "cubic"),
        ("linear", 96, "linear"),
    ):
        tab = fit_wobble_table(
            meas, true, frequencies_hz=[100e6], method=method, n_nodes=n_nodes, interpolation=interp
        )
        assert tab.error_rad.shape == (1, n_nodes, 3, 4) and tab.error_rad.dtype == np.float32
        res[(method, n_nodes, interp)] = _residual_pp(tab, err, shape)
    # measured (worst of 12 pixels with random wobble phase): 0.3 %, 2.9 %, 1.9 %, 9.6 %, 20 %
    assert res[("fourier", 96, "cubic")] < 0.005  # the default: well under 1 %
    assert res[("fourier", 48, "cubic")] < 0.04
    assert res[("fourier", 96, "linear")] < 0.03
    assert res[("fourier_measured", 96, "cubic")] < 0.12  # the aliased harmonics 12, 16
    # the paper's linear interpolation between 24 nodes: above the 13 % of a pure sin 4phi
    assert 0.13 < res[("linear", 96, "linear")] < 0.25


def test_pure_fourth_harmonic_linear_interpolation_leaves_13_percent():
    """The analytic figure in the docstring: 2 (1 - cos(pi / 6)) / 2 = 13.4 % of the p-p."""
    shape = (1, 2)
    meas, true, err = _wobble_sweep(shape, np.random.default_rng(33), a4=0.005, a8=0.0)
    tab = fit_wobble_table(
        meas, true, frequencies_hz=[100e6], method="linear", n_nodes=960, interpolation="linear"
    )
    # small amplitude: nodes nearly uniform in measured phase; fine grid: no resampling loss
    assert _residual_pp(tab, err, shape, n=2880) == pytest.approx(1 - np.cos(np.pi / 6), rel=0.05)
    tab = fit_wobble_table(meas, true, frequencies_hz=[100e6])
    assert _residual_pp(tab, err, shape) < 1e-3


def test_wobble_nan_nodes_coverage_and_empty_pixels():
    shape = (2, 3)
    meas, true, err = _wobble_sweep(shape, np.random.default_rng(34))
    meas[0, 5:10, 0, 1] = np.nan  # a gap of 5 steps: 19 left >= 17 unknowns
    meas[0, :, 1, 2] = np.nan  # no signal at all
    meas[0, :10, 1, 0] = np.nan  # 14 nodes: too few for order 8 (17 unknowns)
    tab = fit_wobble_table(meas, true, frequencies_hz=[100e6])
    n = tab.error_rad.shape[1]
    # coverage counts the table nodes the sweep supports: every one where no step is missing
    assert tab.n_steps == n
    assert tab.coverage[0, 0] == tab.coverage[0, 2] == tab.coverage[1, 1] == n
    assert 0 < tab.coverage[0, 1] < n  # the gap's nodes are NaN, not the series' guess
    assert tab.coverage[1, 0] == tab.coverage[1, 2] == 0
    np.testing.assert_array_equal(tab.thin, [[False, True, False], [True, False, True]])
    assert np.all(np.isnan(tab.error_rad[0, :, 1, 2])) and np.all(
        np.isnan(tab.error_rad[0, :, 1, 0])
    )
    assert np.isnan(tab.correct(np.array([1.0]), 0, [1], [2])[0])  # no table: NaN, not a guess
    # the pixel with the gap: NaN at every node farther than one sweep step from its data, and
    # where it has a table it corrects to < 5 % of the peak-to-peak
    node_phase = TWO_PI * np.arange(n) / n
    step = TWO_PI / 24

    def distance_to_data(pixel):
        m = meas[0][:, pixel[0], pixel[1]]
        m = m[np.isfinite(m)]
        return np.abs(wrap_signed(node_phase[:, None] - m[None])).min(axis=1)

    far = distance_to_data((0, 1)) > 1.01 * step
    assert far.any() and np.isnan(tab.error_rad[0, far, 0, 1]).all()
    t = np.linspace(0, TWO_PI, 360, endpoint=False)
    e = err(t[:, None, None])[:, 0, 1]
    resid = wrap_signed(
        tab.correct(wrap_phase(t + e), 0, np.zeros(360, int), np.ones(360, int)) - t
    )
    assert np.isfinite(resid).sum() > 0.3 * resid.size
    assert np.nanmax(resid) - np.nanmin(resid) < 0.05 * np.ptp(e)
    # the linear method needs only 2 nodes: it keeps every node within half a step of the
    # pixel's 14 steps and none farther than one step from them
    lin = fit_wobble_table(meas, true, frequencies_hz=[100e6], method="linear")
    kept = np.isfinite(lin.error_rad[0, :, 1, 0])
    d = distance_to_data((1, 0))
    assert kept[d < 0.5 * step].all() and not kept[d > 1.01 * step].any()


def test_wobble_full_frame_equals_sparse_and_interpolation_is_exact_at_nodes():
    rng = np.random.default_rng(35)
    err = rng.normal(0, 0.03, (2, 16, 3, 4)).astype(np.float32)
    phase = rng.uniform(0, TWO_PI, (3, 4))
    for interp in ("cubic", "linear"):
        tab = WobbleTable((100e6, 80e6), err, interpolation=interp)
        full = tab.correct(phase, 1)
        rows, cols = np.nonzero(np.ones((3, 4), bool))
        np.testing.assert_array_equal(full.ravel(), tab.correct(phase.ravel(), 1, rows, cols))
        nodes = np.full((3, 4), TWO_PI * 5 / 16)
        np.testing.assert_allclose(tab.error_at(nodes, 0), err[0, 5], atol=1e-7)
        assert np.isnan(tab.error_at(np.full((3, 4), np.nan), 0)).all()
    with pytest.raises(InputError):
        WobbleTable((100e6,), err)  # two tables, one frequency
    with pytest.raises(InputError):
        tab.correct(np.zeros((2, 2)), 0)
    with pytest.raises(InputError):
        fit_wobble_table(
            np.zeros((1, 24, 2, 2)), np.zeros((1, 24, 2, 2)), frequencies_hz=[1e8], harmonics=12
        )

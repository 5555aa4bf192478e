"""Demodulation, distance conversion, saturation: exact round trips against the equations."""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_synth import raw_from_phase
from scipy.constants import c

from tofeval.errors import InputError
from tofeval.pipeline import (
    amplitude_image,
    demodulate,
    demodulate_at,
    distance_to_phase_rad,
    phase_to_distance_m,
    saturated_mask,
    wrap_phase,
)

TWO_PI = 2 * np.pi


def _phases_with_edges(rng, shape):
    phase = rng.uniform(0, TWO_PI, shape)
    edges = np.array(
        [0.0, 1e-12, 1e-9, np.pi, TWO_PI - 1e-9, TWO_PI - 1e-12, np.nextafter(TWO_PI, 0)]
    )
    phase.ravel()[: edges.size] = edges
    return phase


@pytest.mark.parametrize("offset", [0.0, 1234.5])
def test_demodulate_round_trip_exact(offset):
    rng = np.random.default_rng(0)
    phase = _phases_with_edges(rng, (2, 30, 40))
    amp = rng.uniform(1.0, 2000.0, phase.shape)
    raw = raw_from_phase(phase, amp, offset)
    dm = demodulate(raw)
    assert dm.phase_rad.shape == (2, 30, 40)
    assert np.all((dm.phase_rad >= 0) & (dm.phase_rad < TWO_PI))
    # circular difference (2pi - 1e-15 may come back as 0); float64 rounding of the samples is
    # ~eps (B + A) per sample, i.e. ~eps (B + A) / A in phase
    dphi = np.angle(np.exp(1j * (dm.phase_rad - phase)))
    assert np.all(np.abs(dphi) <= 1e-14 * (offset + amp) / amp)
    np.testing.assert_allclose(dm.amplitude, amp, rtol=1e-12)
    np.testing.assert_allclose(dm.offset, offset, atol=1e-9)
    np.testing.assert_allclose(dm.i, 2 * amp * np.cos(phase), atol=1e-9)
    np.testing.assert_allclose(dm.q, 2 * amp * np.sin(phase), atol=1e-9)


def test_phase_exactly_at_zero_and_wrap_guard():
    # atan2 of a tiny negative Q gives -tiny; mod 2pi would round to exactly 2pi: must map to 0.
    raw = np.zeros((4, 1, 3))
    raw[0] = 1.0  # I = 1
    raw[3, 0, :] = [0.0, 1e-300, 1e-17]  # Q = -S4
    ph = demodulate(raw).phase_rad
    assert np.all(ph < TWO_PI) and np.all(ph >= 0)
    assert ph[0, 0] == 0.0
    assert float(wrap_phase(-1e-17)) == 0.0 and float(wrap_phase(TWO_PI)) == 0.0


def test_amplitude_image_matches_demodulate():
    rng = np.random.default_rng(1)
    phase = rng.uniform(0, TWO_PI, (2, 24, 32))
    raw = np.round(raw_from_phase(phase, rng.uniform(5, 1500, phase.shape), 2000.0))
    ref = demodulate(raw).amplitude
    for r in (raw.astype(np.uint16), raw.astype(np.float32), raw):
        one = amplitude_image(r[1])
        assert one.dtype == np.float32 and one.shape == (24, 32)
        np.testing.assert_allclose(one, ref[1], rtol=1e-6, atol=1e-3)  # float32 rounding
        both = amplitude_image(r)
        np.testing.assert_allclose(both, ref, rtol=1e-6, atol=1e-3)


def test_demodulate_at_equals_full_frame():
    rng = np.random.default_rng(2)
    raw = raw_from_phase(rng.uniform(0, TWO_PI, (2, 10, 12)), 100.0, 50.0)
    rows = np.array([0, 3, 9, 5])
    cols = np.array([0, 11, 4, 5])
    full = demodulate(raw)
    sparse = demodulate_at(raw, rows, cols)
    assert sparse.phase_rad.shape == (2, 4)
    np.testing.assert_array_equal(sparse.phase_rad, full.phase_rad[:, rows, cols])
    np.testing.assert_array_equal(sparse.amplitude, full.amplitude[:, rows, cols])


def test_distance_phase_exact_many_distances():
    d = np.linspace(0.0, 1.4989, 100_001)
    for f in (20e6, 80e6, 100e6):
        phase = distance_to_phase_rad(d, f)
        np.testing.assert_allclose(phase_to_distance_m(phase, f), d, atol=1e-9, rtol=0)
        np.testing.assert_allclose(phase, 4 * np.pi * f * d / c, rtol=1e-15)
    # unambiguous ranges of docs/physics.md section 2
    assert phase_to_distance_m(TWO_PI, 100e6) == pytest.approx(1.499, abs=5e-4)
    assert phase_to_distance_m(TWO_PI, 80e6) == pytest.approx(1.874, abs=5e-4)
    wrapped = distance_to_phase_rad(2.0, 100e6, wrap=True)
    assert 0 <= wrapped < TWO_PI
    assert phase_to_distance_m(wrapped, 100e6) == pytest.approx(2.0 - c / 2e8, abs=1e-12)


def test_saturated_mask():
    raw = np.full((2, 4, 3, 3), 100.0)
    raw[1, 2, 0, 1] = 4095
    raw[0, 0, 2, 2] = 4094.9
    raw[0, 1, 1, 1] = np.nan
    m = saturated_mask(raw, 4095)
    expected = np.zeros((3, 3), bool)
    expected[0, 1] = True
    np.testing.assert_array_equal(m, expected)


def test_nan_in_nan_out_no_crash():
    raw = raw_from_phase(np.full((1, 4, 5), 1.0), 10.0, 20.0)
    raw[0, 2, 1, 3] = np.nan
    dm = demodulate(raw)
    bad = np.isnan(dm.phase_rad) & np.isnan(dm.amplitude)
    assert bad[0, 1, 3] and bad.sum() == 1
    assert np.isnan(amplitude_image(raw[0])[1, 3])
    assert np.isnan(demodulate_at(raw, [1], [3]).phase_rad[0, 0])
    assert np.isnan(phase_to_distance_m(np.nan, 1e8))
    assert np.isnan(wrap_phase(np.nan))


@pytest.mark.parametrize("shape", [(3, 4), (2, 3, 4, 4), (5, 4, 4)])
def test_bad_sample_axis_is_input_error(shape):
    with pytest.raises(InputError, match="shape"):
        demodulate(np.zeros(shape))
    with pytest.raises(InputError):
        saturated_mask(np.zeros(shape), 1.0)

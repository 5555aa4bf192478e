"""NaN through every public array function of tofeval.pipeline: NaN or invalid out, no crash."""

from __future__ import annotations

import numpy as np

from tofeval import pipeline as P
from tofeval.camera import Intrinsics

NAN = np.nan


def test_nan_through_every_public_function():
    raw = np.full((2, 4, 6, 7), NAN)
    phase = np.full((6, 7), NAN)
    assert np.isnan(P.demodulate(raw).phase_rad).all()
    assert np.isnan(P.demodulate_at(raw, [1], [2]).amplitude).all()
    assert np.isnan(P.amplitude_image(raw[0])).all()
    assert np.isnan(P.phase_from_iq(NAN, 1.0)) and np.isnan(P.wrap_phase(NAN))
    assert np.isnan(P.wrap_signed(NAN))
    assert np.isnan(P.phase_to_distance_m(NAN, 1e8)) and np.isnan(P.distance_to_phase_rad(NAN, 1e8))
    assert not P.saturated_mask(raw, 4095).any()
    assert len(P.select_spots(phase, sigma_px=1, threshold_dn=1, window_px=3)) == 0
    assert np.isnan(P.spot_phasor(raw, [2], [3], mode="sum3x3")).all()
    assert not P.spot_saturated(raw, [2], [3], full_scale_dn=1.0).any()
    u = P.unwrap_two_frequency(phase, phase, 100e6, 80e6)
    assert np.isnan(u.distance_m).all() and np.isnan(u.residual_m).all() and (u.n1 == -1).all()
    t = P.TemperatureModel(0.01, 25.0)
    assert np.isnan(t.correct_distance(NAN, 30.0)) and np.isnan(t.correct_distance(1.0, NAN))
    fit = P.fit_temperature(np.arange(5.0), np.full(5, NAN))
    assert np.isnan(fit.k_t_m_per_c) and np.isnan(fit.intercept_m)
    tab = P.fit_wobble_table(
        np.full((2, 24, 6, 7), NAN), np.zeros((2, 24, 6, 7)), frequencies_hz=[100e6, 80e6]
    )
    assert np.isnan(tab.error_rad).all() and (tab.coverage == 0).all()
    assert np.isnan(tab.correct(np.zeros((6, 7)), 0)).all()
    k = Intrinsics(7, 6, 5.0, 5.0, 3.0, 2.5)
    flood = P.process_flood(raw, intrinsics=k, frequencies_hz=(100e6, 80e6))
    assert not flood.valid.any() and np.isnan(flood.xyz).all()
    spots = P.process_spots(raw, intrinsics=k, frequencies_hz=(100e6, 80e6))
    assert len(spots) == 0

"""The flood pipeline's temperature correction against the analytic drift.

A module at temperature T measures every half path ``d`` as ``d + k_T (T - T_ref)`` (the paper's
eq. 9, signed), at every frequency: the light path grows by ``2 k_T (T - T_ref)``. Frames built
from that equation alone (no simulator) at 10-70 degC, with a global and a per-pixel ``k_T``:
corrected, the range is the plane's exact bistatic range; uncorrected, with the emitter at the
lens, it is off by exactly ``k_T (T - T_ref)``. Noise-free, so the tolerance is float rounding
(1e-6 m; the phases pass through float64 arithmetic only).
"""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_synth import bistatic_path, path_phase, plane_range, raw_from_phase

from tofeval.camera import Intrinsics
from tofeval.pipeline import Calibration, TemperatureModel, process_flood

FREQS = (100e6, 80e6)
NORMAL = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
PLANE_M = 1.3
T_REF_C = 25.0
K = Intrinsics(48, 36, 45.0, 45.0, 23.5, 17.5)


def drifted_frame(emitter, k_t, temperature_c):
    rays = K.pixel_rays
    t = plane_range(rays, NORMAL, PLANE_M)
    path = bistatic_path(t[..., None] * rays, emitter) + 2 * k_t * (temperature_c - T_REF_C)
    phase = np.stack([path_phase(path, f) for f in FREQS])
    return raw_from_phase(phase, 400.0, 900.0), t


def per_pixel_k():
    rows, cols = np.mgrid[0:K.height, 0:K.width]
    return 0.004 + 0.002 * cols / K.width + 0.001 * rows / K.height  # m/degC, a smooth map


@pytest.mark.parametrize("kind", ["global", "per_pixel"])
@pytest.mark.parametrize("temperature_c", [10.0, 25.0, 40.0, 70.0])
def test_corrected_range_is_the_plane_at_every_temperature(kind, temperature_c):
    emitter = np.array([0.02, 0.0, 0.0])
    k_t = 0.005 if kind == "global" else per_pixel_k()
    raw, t = drifted_frame(emitter, k_t, temperature_c)
    cal = Calibration(temperature=TemperatureModel(k_t, T_REF_C))
    out = process_flood(raw, intrinsics=K, frequencies_hz=FREQS, emitter_offset_m=emitter,
                        calibration=cal, temperature_c=temperature_c)
    assert out.valid.all()
    np.testing.assert_allclose(out.radial_m, t, atol=1e-6, rtol=0)


@pytest.mark.parametrize("temperature_c", [10.0, 40.0, 70.0])
def test_uncorrected_range_carries_the_drift(temperature_c):
    k_t = per_pixel_k()
    raw, t = drifted_frame(np.zeros(3), k_t, temperature_c)
    out = process_flood(raw, intrinsics=K, frequencies_hz=FREQS)
    np.testing.assert_allclose(out.radial_m - t, k_t * (temperature_c - T_REF_C), atol=1e-6,
                               rtol=0)
    # the wrong sign of the correction doubles the error instead of removing it
    cal = Calibration(temperature=TemperatureModel(-k_t, T_REF_C))
    wrong = process_flood(raw, intrinsics=K, frequencies_hz=FREQS, calibration=cal,
                          temperature_c=temperature_c)
    np.testing.assert_allclose(wrong.radial_m - t, 2 * k_t * (temperature_c - T_REF_C),
                               atol=1e-6, rtol=0)

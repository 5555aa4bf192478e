"""Three or more modulation frequencies: unwrapping, both pipelines, compare and diagnose.

Frames are built from the equations alone (``pipeline_synth``): ``S_k = B + A cos(phi -
theta_k)``, ``phi = 2 pi f L / c`` with ``L`` the bistatic light path to a plane. Answers:

- noise-free phases of distances anywhere in the combined range ``c / (2 gcd)`` unwrap exactly
  (to float rounding), for 100/80/60 MHz (7.49 m) and a Kinect-like 120/80/16 MHz (18.7 m);
- with phase noise, the gross-error rate is 0 where the nearest wrong candidate is over 8 sigma
  of the disagreement away, and the distance error is the highest frequency's noise;
- the flood and spot pipelines return the plane's range at every pixel / spot;
- a three-frequency set with a hidden temperature drift is diagnosed and corrected by compare.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pipeline_synth import bistatic_path, path_phase, plane_range, raw_from_phase
from scipy.constants import c

from tofeval.camera import Intrinsics
from tofeval.errors import InputError
from tofeval.pipeline import process_flood, process_spots
from tofeval.pipeline.multi_frequency import candidate_count, unwrap_multi_frequency

F3 = (100e6, 80e6, 60e6)
KINECT = (120e6, 80e6, 16e6)


@pytest.mark.parametrize("freqs", [F3, KINECT])
def test_noise_free_phases_unwrap_exactly_over_the_whole_range(freqs):
    g = np.gcd.reduce([round(f) for f in freqs])
    d_max = c / (2 * g)
    assert candidate_count(freqs) == round(max(freqs) / g)
    d = np.linspace(0.0, d_max, 20001)[:-1] + 1e-4
    phases = np.stack([np.mod(4 * np.pi * f * d / c, 2 * np.pi) for f in freqs])
    un = unwrap_multi_frequency(phases, freqs)
    np.testing.assert_allclose(un.distance_m, d, atol=1e-9)
    assert np.max(un.residual_m) < 1e-9
    for j, f in enumerate(freqs):  # the wrap counts are the distance's
        np.testing.assert_array_equal(un.counts[j], np.floor(d / (c / (2 * f)) + 1e-12))


def test_phase_noise_gives_no_gross_error_and_the_highest_frequency_noise():
    rng = np.random.default_rng(2)
    sigma = 0.01  # rad at each frequency: 0.024 mm .. 0.04 mm of distance
    d = rng.uniform(0.05, 7.4, 200_000)
    phases = np.stack([4 * np.pi * f * d / c + sigma * rng.standard_normal(d.size) for f in F3])
    un = unwrap_multi_frequency(phases, F3)
    err = un.distance_m - d
    assert np.max(np.abs(err)) < 10 * sigma * c / (4 * np.pi * 100e6)  # no wrap error at all
    # 'high': the 100 MHz distance, its noise c sigma / (4 pi f): 2 % Monte Carlo error
    assert np.std(err) == pytest.approx(sigma * c / (4 * np.pi * 100e6), rel=0.02)
    w = unwrap_multi_frequency(phases, F3, combine="weighted")
    # inverse-variance weights f^2 over 100, 80, 60 MHz: sigma_d^2 = 1 / sum(1 / s_j^2)
    s = np.array([sigma * c / (4 * np.pi * f) for f in F3])
    assert np.std(w.distance_m - d) == pytest.approx(np.sum(s**-2) ** -0.5, rel=0.02)


def test_nan_phases_and_bad_frequencies():
    un = unwrap_multi_frequency(np.array([[np.nan, 1.0], [0.5, 1.0], [0.5, 1.0]]), F3)
    assert np.isnan(un.distance_m[0]) and np.all(un.counts[:, 0] == -1)
    assert np.isfinite(un.distance_m[1])
    with pytest.raises(InputError, match="greatest common divisor"):
        candidate_count((100e6, 80e6, 60.000001e6))


def _plane_frame(freqs, intr, e, *, amplitude=400.0, offset=200.0, distance=3.2):
    rays = intr.pixel_rays
    t = plane_range(rays, (0.0, 0.0, 1.0), distance)
    path = bistatic_path(t[..., None] * rays, e)
    raw = np.stack([raw_from_phase(path_phase(path, f), amplitude, offset) for f in freqs])
    return raw, t


def test_flood_pipeline_with_three_frequencies_returns_the_plane():
    intr = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)
    e = (0.02, 0.0, 0.0)
    raw, t = _plane_frame(F3, intr, e)  # 3.2 m: beyond 100 and 80 MHz's own ranges
    res = process_flood(raw, intrinsics=intr, frequencies_hz=F3, emitter_offset_m=e)
    assert res.valid.all()
    assert res.amplitude_dn.shape == (3, 30, 40) and res.phase_rad.shape == (3, 30, 40)
    # float32 phases: 4e-7 rad, 0.1 um at 100 MHz
    np.testing.assert_allclose(res.radial_m, t, atol=2e-6)
    with pytest.raises(InputError, match="one- or two-frequency"):
        process_flood(raw, intrinsics=intr, frequencies_hz=F3, emitter_offset_m=e,
                      calibration=object())


def test_spot_pipeline_with_three_frequencies_returns_the_plane():
    from pipeline_synth import gaussian_blobs

    intr = Intrinsics(48, 36, 36.0, 36.0, 23.5, 17.5)
    e = (0.0, 0.0, 0.0)
    centres = [(u + 0.3, v + 0.2) for u in range(6, 44, 8) for v in range(6, 32, 8)]
    img, _ = gaussian_blobs(intr.shape, centres, 1.0, 1.0)
    rays = intr.pixel_rays
    t = plane_range(rays, (0.0, 0.0, 1.0), 2.9)
    path = bistatic_path(t[..., None] * rays, e)
    raw = np.stack([raw_from_phase(path_phase(path, f), 800.0 * img, 100.0) for f in F3])
    cloud = process_spots(raw, intrinsics=intr, frequencies_hz=F3, emitter_offset_m=e)
    assert cloud.valid.sum() == len(centres)
    # the range is the peak pixel's light path (2.9 m: beyond 100 and 80 MHz's own ranges)
    np.testing.assert_allclose(cloud.radial_m, t[cloud.row, cloud.col], atol=1e-9)


def test_a_three_frequency_set_is_compared_and_diagnosed(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from fit_battery import design, model, scaled

    from tofeval.fit.compare import compare
    from tofeval.fit.diagnose import diagnose
    from tofeval.sets.simulate import SetConfig, simulate_set

    m = model("flood", ["noise", "temperature_drift"],
              {"temperature_drift": scaled("temperature_drift", 0.002)})  # 2 mm/degC
    m = m.model_copy(update={"sensor": m.sensor.model_copy(update={"frequencies_hz": F3})})
    cfg = SetConfig(model=m, design=design(0, n_conditions=8, repeats=2),
                    declared_emitter_offset_m=(0.0, 0.0, 0.0))
    mset = simulate_set(cfg, tmp_path / "s")
    assert mset.camera.frequencies_hz == F3
    d = diagnose(mset, effects="noise")
    assert d.verdict == "missing_effect" and d.ranking[0].effect == "temperature_drift"
    assert sorted(d.comparison.points["frequency_hz"].unique()) == sorted(F3)
    after = compare(mset, effects=["noise", "temperature_drift"], points=d.comparison.points,
                    noise=d.comparison.noise)
    assert after.residual_rms_m < 1.05 * after.noise_floor_m
    k = after.parameters["temperature_drift"]
    assert k["k_t_m_per_c"] == pytest.approx(scaled("temperature_drift", 0.002)["k_t_m_per_c"],
                                             rel=0.02)

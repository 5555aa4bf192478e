"""The orchestrators on synthetic raw frames of a tilted plane, from the exact bistatic path."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from pipeline_synth import (
    bistatic_path,
    gaussian_blobs,
    lattice_centres,
    path_phase,
    plane_range,
    raw_from_phase,
)

from tofeval.camera import Intrinsics, bistatic_range
from tofeval.errors import InputError
from tofeval.pipeline import (
    Calibration,
    PipelineConfig,
    TemperatureModel,
    WobbleTable,
    fit_wobble_table,
    process_flood,
    process_spots,
    wrap_phase,
)
from tofeval.pipeline import flood_mode as flood_module
from tofeval.pipeline import spot_mode as process_module

FREQS = (100e6, 80e6)
NORMAL = np.array([0.25, -0.15, 1.0]) / np.linalg.norm([0.25, -0.15, 1.0])
PLANE_M = 4.0  # ranges 4 .. 6.2 m: beyond the 1.5 m wrap of 100 MHz, inside 7.49 m
EMITTER = np.array([0.03, -0.012, 0.004])


def _flood_frame(k, emitter, amplitude=300.0):
    rays = k.pixel_rays
    t = plane_range(rays, NORMAL, PLANE_M)
    path = bistatic_path(t[..., None] * rays, emitter)
    phase = np.stack([path_phase(path, f) for f in FREQS])
    return raw_from_phase(phase, amplitude, 1000.0), t, path


@pytest.mark.parametrize("emitter", [np.zeros(3), EMITTER])
def test_flood_recovers_plane_range_exactly(emitter):
    k = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    raw, t, _ = _flood_frame(k, emitter)
    assert t.min() > 3.9 and t.max() < 7.0
    for combine in ("high", "weighted"):
        out = process_flood(
            raw,
            intrinsics=k,
            frequencies_hz=FREQS,
            emitter_offset_m=emitter,
            config=PipelineConfig(unwrap_combine=combine),
        )
        assert out.valid.all()
        np.testing.assert_allclose(out.radial_m, t, atol=1e-6, rtol=0)
        np.testing.assert_allclose(out.xyz, t[..., None] * k.pixel_rays, atol=1e-6, rtol=0)
        # the points are formed from the range when read: the same bits as t * ray
        np.testing.assert_array_equal(out.xyz, out.radial_m[..., None] * k.pixel_rays)
        np.testing.assert_array_equal(out.z_m, out.xyz[..., 2])
        assert np.max(np.abs(out.unwrap_residual_m)) < 1e-8
    assert len(np.asarray(out.to_open3d().points)) == 64 * 48


def test_flood_single_frequency_and_invalid_pixels():
    k = Intrinsics(20, 10, 20.0, 20.0, 9.5, 4.5)
    t = plane_range(k.pixel_rays, [0, 0, 1], 1.2)  # 1.2 .. 1.45 m, inside 1.499 m
    raw = raw_from_phase(path_phase(2 * t, 100e6)[None], 100.0, 500.0)
    raw[0, :, 0, 0] = 500.0  # no modulation: amplitude 0
    raw[0, 1, 5, 5] = 4095.0  # one saturated sample
    out = process_flood(raw, intrinsics=k, frequencies_hz=[100e6], full_scale_dn=4095)
    assert not out.valid[0, 0] and np.isnan(out.radial_m[0, 0]) and np.isnan(out.xyz[0, 0]).all()
    assert not out.valid[5, 5]
    assert out.valid.sum() == 200 - 2
    np.testing.assert_allclose(out.radial_m[out.valid], t[out.valid], atol=1e-6)
    assert np.isnan(out.unwrap_residual_m).all()
    keep = process_flood(
        raw,
        intrinsics=k,
        frequencies_hz=[100e6],
        full_scale_dn=4095,
        config=PipelineConfig(reject_saturated=False),
    )
    assert keep.valid[5, 5]


#: every pixel of these blobs sees the spot's centre: a point-like footprint, all of the blob's
#: width from the lens (docs/physics.md section 5.1), which the pipeline is told
LENS_BLUR = {"psf_sigma_px": 1.0}


def _spot_frame(k, emitter, *, pitch=12, sigma=1.0, peak=600.0, seed=40, integer=False):
    """Blobs at sub-pixel centres; every pixel of a blob carries the phase of its centre's path
    (what a point-like footprint blurred by a lens of ``sigma`` gives: pass ``LENS_BLUR``)."""
    rng = np.random.default_rng(seed)
    uv = lattice_centres(k.shape, pitch, 6, rng)
    if integer:
        uv = np.round(uv)
    img, owner = gaussian_blobs(k.shape, uv, sigma, peak)
    rays = k.rays_at(uv[:, 0], uv[:, 1])
    t = plane_range(rays, NORMAL, PLANE_M)
    pts = t[:, None] * rays
    path = bistatic_path(pts, emitter)
    phase = np.stack([path_phase(path, f)[np.maximum(owner, 0)] for f in FREQS])
    raw = raw_from_phase(phase, img, 800.0)
    return raw, uv, pts, path


def _match(cloud, uv):
    d = np.hypot(cloud.u[:, None] - uv[None, :, 0], cloud.v[:, None] - uv[None, :, 1])
    return d.argmin(axis=1)


@pytest.mark.parametrize("emitter", [np.zeros(3), EMITTER])
def test_spots_recover_plane_points_exactly(emitter):
    k = Intrinsics(120, 96, 90.0, 90.0, 59.5, 47.5)
    raw, uv, pts, _ = _spot_frame(k, emitter)
    cfg = PipelineConfig(subpixel="gaussian")  # exact sub-pixel centre for a Gaussian blob
    cloud = process_spots(
        raw, intrinsics=k, frequencies_hz=FREQS, emitter_offset_m=emitter, config=cfg,
        **LENS_BLUR,
    )
    j = _match(cloud, uv)
    assert len(cloud) == len(uv) and np.array_equal(np.sort(j), np.arange(len(uv)))
    assert cloud.valid.all()
    np.testing.assert_allclose(cloud.u, uv[j, 0], atol=1e-6)
    np.testing.assert_allclose(cloud.radial_m, np.linalg.norm(pts[j], axis=1), atol=1e-6, rtol=0)
    np.testing.assert_allclose(cloud.xyz, pts[j], atol=1e-6, rtol=0)
    frame = cloud.to_frame()
    assert len(frame) == len(uv) and {"x_m", "radial_m", "amplitude_dn_1", "phase_rad_0"} <= set(
        frame.columns
    )
    assert len(np.asarray(cloud.to_open3d().points)) == int(cloud.valid.sum())


@pytest.mark.parametrize("mode", ["peak", "sum3x3"])
def test_spots_default_centroid_range_is_exact_along_its_ray(mode):
    """The range is exact along the ray of the ESTIMATED centre; the point is off only laterally."""
    k = Intrinsics(120, 96, 90.0, 90.0, 59.5, 47.5)
    raw, uv, pts, path = _spot_frame(k, EMITTER, pitch=6, seed=41)
    cloud = process_spots(
        raw,
        intrinsics=k,
        frequencies_hz=FREQS,
        emitter_offset_m=EMITTER,
        config=PipelineConfig(spot_phasor=mode),
        **LENS_BLUR,
    )
    j = _match(cloud, uv)
    assert len(cloud) == len(uv) and cloud.valid.all()
    rays = k.rays_at(cloud.u, cloud.v)
    np.testing.assert_allclose(cloud.radial_m, bistatic_range(path[j], rays, EMITTER), atol=1e-6)
    # lateral: the centroid (r = 2) error is < 0.07 px on this lattice, i.e. < 0.07 / fx rad
    lateral = np.linalg.norm(cloud.xyz - pts[j], axis=1)
    assert np.max(lateral) < 0.07 / 90.0 * 5.0 * 1.5


def test_spots_with_calibration_temperature_and_wobble():
    k = Intrinsics(72, 60, 54.0, 54.0, 35.5, 29.5)
    raw_clean, uv, pts, _path = _spot_frame(k, EMITTER, integer=True, seed=42)
    kt, t_ref, temp = 0.014, 25.0, 47.0
    a4, a8 = 0.05, 0.01
    h, w = k.shape
    p4 = np.random.default_rng(43).uniform(0, 2 * np.pi, (h, w))  # per-pixel wobble phase

    def wobble(x):
        return a4 * np.sin(4 * x + p4) + a8 * np.sin(8 * x)

    # the raw frame: phase_true + temperature drift, then the wobble of that phase
    rng = np.random.default_rng(44)
    dm_true = np.stack(
        [
            np.angle((raw_clean[f, 0] - raw_clean[f, 2]) + 1j * (raw_clean[f, 1] - raw_clean[f, 3]))
            for f in range(2)
        ]
    )
    amp = 0.5 * np.abs(
        (raw_clean[:, 0] - raw_clean[:, 2]) + 1j * (raw_clean[:, 1] - raw_clean[:, 3])
    )
    drift = np.array([4 * np.pi * f * kt * (temp - t_ref) / 299792458.0 for f in FREQS])
    shifted = wrap_phase(dm_true + drift[:, None, None])
    raw = raw_from_phase(wrap_phase(shifted + wobble(shifted)), amp, 800.0)
    # wobble tables from a synthetic 24-step sweep of the same per-pixel wobble
    start = rng.uniform(0, 2 * np.pi, (2, h, w))
    true_sweep = wrap_phase(start[:, None] + 2 * np.pi * np.arange(24)[None, :, None, None] / 24)
    table = fit_wobble_table(
        wrap_phase(true_sweep + wobble(true_sweep)), true_sweep, frequencies_hz=FREQS
    )
    cal = Calibration(TemperatureModel(kt, t_ref), table, {})
    kwargs = dict(
        intrinsics=k,
        frequencies_hz=FREQS,
        emitter_offset_m=EMITTER,
        config=PipelineConfig(subpixel="none"),
    )
    plain = process_spots(raw, **kwargs)
    fixed = process_spots(raw, **kwargs, calibration=cal, temperature_c=temp)
    j = _match(fixed, uv)
    truth = np.linalg.norm(pts[j], axis=1)
    err_plain = plain.radial_m - truth
    err_fixed = fixed.radial_m - truth
    assert np.median(err_plain) == pytest.approx(kt * (temp - t_ref), rel=0.1)  # 0.31 m drift
    # wobble p-p at 100 MHz: ~0.12 rad * c / (4 pi f) = 28 mm; the table leaves 0.5 % of it
    scale = 299792458.0 / (4 * np.pi * 100e6)
    assert np.max(np.abs(err_fixed)) < 0.005 * 0.12 * scale
    only_t = process_spots(
        raw, **kwargs, calibration=Calibration(TemperatureModel(kt, t_ref)), temperature_c=temp
    )
    assert np.ptp(only_t.radial_m - truth) > 0.5 * 0.1 * scale  # the wobble is really there


def test_spot_validity_rules():
    k = Intrinsics(120, 96, 90.0, 90.0, 59.5, 47.5)
    raw, uv, _pts, _ = _spot_frame(k, np.zeros(3), integer=True, seed=45)
    rows, cols = uv[:, 1].astype(int), uv[:, 0].astype(int)
    raw = raw.copy()
    # spot 0: saturated sample; spot 1: dim at 80 MHz only; spot 2: 80 MHz phase off by 0.3 rad
    raw[0, 2, rows[0], cols[0]] = 4095.0
    for s in range(4):
        raw[1, s, rows[1], cols[1]] = 800.0 + 0.01 * (raw[1, s, rows[1], cols[1]] - 800.0)
    i, q = raw[1, 0] - raw[1, 2], raw[1, 1] - raw[1, 3]
    a = 0.5 * np.hypot(i[rows[2], cols[2]], q[rows[2], cols[2]])
    ph = np.arctan2(q[rows[2], cols[2]], i[rows[2], cols[2]]) + 0.3
    for s in range(4):
        raw[1, s, rows[2], cols[2]] = 800.0 + a * np.cos(ph - s * np.pi / 2)
    cfg = PipelineConfig(subpixel="none", max_unwrap_residual_m=0.05)
    cloud = process_spots(raw, intrinsics=k, frequencies_hz=FREQS, config=cfg, full_scale_dn=4095)
    j = _match(cloud, uv)
    bad = {int(np.flatnonzero(j == s)[0]) for s in (0, 1, 2)}
    assert set(np.flatnonzero(~cloud.valid).tolist()) == bad
    assert abs(cloud.unwrap_residual_m[np.flatnonzero(j == 2)[0]]) == pytest.approx(
        0.3 * 299792458.0 / (4 * np.pi * 80e6), rel=1e-3
    )
    relaxed = process_spots(
        raw,
        intrinsics=k,
        frequencies_hz=FREQS,
        full_scale_dn=4095,
        config=PipelineConfig(subpixel="none", reject_saturated=False),
    )
    assert not relaxed.valid[np.flatnonzero(j == 1)[0]]  # still too dim at 80 MHz
    assert relaxed.valid.sum() == len(uv) - 1


def test_spot_amplitude_source_sum_and_no_spots():
    k = Intrinsics(60, 48, 50.0, 50.0, 29.5, 23.5)
    raw, _uv, _, _ = _spot_frame(k, np.zeros(3), seed=46)
    a = process_spots(raw, intrinsics=k, frequencies_hz=FREQS)
    b = process_spots(
        raw, intrinsics=k, frequencies_hz=FREQS, config=PipelineConfig(spot_amplitude="sum")
    )
    np.testing.assert_array_equal(a.row, b.row)
    dark = np.full_like(raw, 800.0)
    empty = process_spots(dark, intrinsics=k, frequencies_hz=FREQS)
    assert len(empty) == 0 and empty.xyz.shape == (0, 3) and len(empty.to_frame()) == 0


def test_boundary_checks():
    k = Intrinsics(20, 10, 20.0, 20.0, 9.5, 4.5)
    good = np.zeros((2, 4, 10, 20))
    for bad_shape in [(2, 4, 10, 21), (1, 4, 10, 20), (2, 3, 10, 20), (4, 10, 20)]:
        for fn in (process_spots, process_flood):
            with pytest.raises(InputError) as err:
                fn(np.zeros(bad_shape), intrinsics=k, frequencies_hz=FREQS)
            assert (err.value.source, err.value.field) == ("raw", "shape")
            assert str(bad_shape).replace(" ", "") in str(err.value).replace(" ", "")
    with pytest.raises(InputError, match="frequencies"):  # any number, but all positive
        process_flood(np.zeros((3, 4, 10, 20)), intrinsics=k, frequencies_hz=(1e8, -8e7, 6e7))
    with pytest.raises(InputError, match="frequencies"):
        process_spots(np.zeros((0, 4, 10, 20)), intrinsics=k, frequencies_hz=())
    with pytest.raises(InputError, match="emitter"):
        process_flood(good, intrinsics=k, frequencies_hz=FREQS, emitter_offset_m=(0, 0))
    wob = WobbleTable((100e6, 60e6), np.zeros((2, 8, 10, 20), np.float32))
    with pytest.raises(InputError, match="wobble"):
        process_flood(good, intrinsics=k, frequencies_hz=FREQS, calibration=Calibration(wobble=wob))
    wob = WobbleTable(FREQS, np.zeros((2, 8, 9, 20), np.float32))
    with pytest.raises(InputError, match="wobble"):
        process_spots(good, intrinsics=k, frequencies_hz=FREQS, calibration=Calibration(wobble=wob))
    with pytest.raises(InputError, match="temperature_c"):
        process_flood(
            good,
            intrinsics=k,
            frequencies_hz=FREQS,
            calibration=Calibration(temperature=TemperatureModel(0.01, 25.0)),
        )


def test_nan_raw_gives_invalid_points_not_errors():
    k = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    raw, _t, _ = _flood_frame(k, np.zeros(3))
    raw[:, 2, 10:12, 20:25] = np.nan
    out = process_flood(raw, intrinsics=k, frequencies_hz=FREQS)
    assert (~out.valid).sum() == 10 and np.isnan(out.radial_m[10:12, 20:25]).all()
    k2 = Intrinsics(120, 96, 90.0, 90.0, 59.5, 47.5)
    sraw, _uv, _, _ = _spot_frame(k2, np.zeros(3), seed=47)
    sraw[:, :, :, :30] = np.nan
    cloud = process_spots(sraw, intrinsics=k2, frequencies_hz=FREQS)
    assert len(cloud) > 0 and np.all(cloud.col >= 30)


def test_every_config_field_is_used():
    """Each PipelineConfig field is read by the orchestrators (no silently dead option)."""
    source = inspect.getsource(process_module) + inspect.getsource(flood_module)
    for name in PipelineConfig.model_fields:
        assert f"config.{name}" in source, name

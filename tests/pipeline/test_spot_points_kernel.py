"""The fused per-spot kernel against the numpy path of ``process_spots`` it replaces.

``tofeval.pipeline.spot_mode._fused_spot_cloud`` (numba, :mod:`tofeval.pipeline.spot_points_kernel`)
and ``_numpy_spot_cloud`` (whole-array numpy, the path kept for ``spot_phasor='sum3x3'``) run
the same floating-point operations in the same order, except ``atan2`` (the kernel's polynomial,
within 1e-15 rad of ``numpy.arctan2``) and the log of the log-parabola (numpy's SIMD log and
libm's may differ by one unit in the last place). So: the spots (rows, cols) and the validity
are identical; ``u, v`` within 1e-12 px; phases within 1e-13 rad (a few units of 2 pi's last
place, after the wobble and temperature corrections); ranges and points within 1e-12 m (the
brief's limit is 1e-9 m); amplitudes identical (the same gather).
"""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_synth import bistatic_path, gaussian_blobs, lattice_centres, path_phase, plane_range

import tofeval.pipeline.spot_mode as process_module
from tofeval.camera import Intrinsics
from tofeval.pipeline import (
    Calibration,
    GlobalWobbleTable,
    PipelineConfig,
    TemperatureModel,
    WobbleTable,
    process_spots,
    wrap_signed,
)

TWO_PI = 2 * np.pi
FREQS = (100e6, 80e6)
EMITTER = np.array([0.02, -0.004, 0.003])
THETA = np.arange(4) * np.pi / 2


def spot_frame(shape, rng, *, n_freq=2, dtype=np.uint16, nan=False, distortion=None,
               plateaus=False):  # fmt: skip
    """Spots of sigma 1 px on a 6 px lattice on a tilted plane 1.7 .. 3.3 m away (beyond the
    1.5 m ambiguity: the unwrapping matters), offset 700 DN, noise 2 DN; saturated samples in
    the second frequency; ``nan``: a NaN patch in the first; ``plateaus``: some spots clipped
    flat (touching candidates)."""
    h, w = shape
    k = Intrinsics(w, h, 0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2,
                   distortion or (0.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
    normal = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    t = plane_range(k.pixel_rays, normal, 2.5)
    path = bistatic_path(t[..., None] * k.pixel_rays, EMITTER)
    phase = np.stack([path_phase(path, f) for f in FREQS[:n_freq]])
    # spots reach the image edge (border rejections) and one sits in a corner
    uv = np.vstack([lattice_centres(shape, 6, 0, rng), [[0.2, 0.3], [w - 1.2, h - 0.8]]])
    amp, _ = gaussian_blobs(shape, uv, 1.0, 300.0, radius_px=4)
    if plateaus:
        amp = np.minimum(amp, 200.0)
    raw = 700.0 + amp[None, None] * np.cos(phase[:, None] - THETA[None, :, None, None])
    raw = raw + rng.normal(0.0, 2.0, raw.shape)
    raw[-1, 1, ::7, ::9] = 4095.0
    if nan:  # in the frequency that does not find the spots: spots there have a NaN phase
        raw[-1, 2, 3:9, 4:15] = np.nan
    if np.dtype(dtype).kind in "iu":
        raw = np.clip(np.rint(raw), 0, 4095)
    return raw.astype(dtype), k


def calibration(shape, rng, *, kind, interpolation, n_freq, per_pixel_k=False):
    """Wobble (a per-pixel table, or the global table plus offsets) and temperature; NaN table
    entries at a few pixels (no calibration there)."""
    k_t = 0.014 + (0.002 * rng.standard_normal(shape) if per_pixel_k else 0.0)
    temperature = TemperatureModel(k_t, 25.0)
    if kind == "none":
        return None
    if kind == "temperature":
        return Calibration(temperature=temperature)
    if kind == "global":
        table = 0.04 * np.sin(4 * TWO_PI * np.arange(96) / 96 + np.arange(n_freq)[:, None])
        offset = 0.1 * rng.standard_normal((n_freq, *shape))
        offset[:, 10:14, 20:30] = np.nan
        wob = GlobalWobbleTable(FREQS[:n_freq], table, offset, interpolation=interpolation)
    else:
        err = (0.04 * np.sin(4 * TWO_PI * np.arange(96) / 96)[None, :, None, None]
               + 0.004 * rng.standard_normal((n_freq, 96, *shape))).astype(np.float32)  # fmt: skip
        err[:, :, 10:14, 20:30] = np.nan
        wob = WobbleTable(FREQS[:n_freq], err, interpolation=interpolation)
    return Calibration(temperature=temperature, wobble=wob)


CASES = {
    "uint16, per-pixel cubic": dict(),
    "uint16, per-pixel linear, weighted, residual limit": dict(
        interpolation="linear", config=dict(unwrap_combine="weighted", max_unwrap_residual_m=0.02)
    ),
    "float32, global cubic, per-pixel k": dict(dtype=np.float32, kind="global", per_pixel_k=True),
    "float64 NaN, global linear (OpenCV spot path)": dict(
        dtype=np.float64, nan=True, kind="global", interpolation="linear"
    ),
    "one frequency, per-pixel cubic, no emitter": dict(n_freq=1, emitter=np.zeros(3)),
    "one frequency, global, weighted": dict(
        n_freq=1, kind="global", config=dict(unwrap_combine="weighted")
    ),
    "temperature only, centroid": dict(kind="temperature", config=dict(subpixel="centroid")),
    "no calibration, subpixel none, sum of frequencies": dict(
        kind="none", config=dict(subpixel="none", spot_amplitude="sum")
    ),
    "distortion": dict(distortion=(0.05, -0.01, 0.001, 0.0, 0.0)),
    "plateaus, border 3, no saturation test": dict(
        plateaus=True, config=dict(border_px=3, reject_saturated=False)
    ),
    "sigma 0.5 (OpenCV spot path), big-endian": dict(
        config=dict(gaussian_sigma_px=0.5), byteorder=True
    ),
    "int16, window 5, no full scale": dict(
        dtype=np.int16, full_scale=None, config=dict(max_filter_window_px=5)
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_spot_kernel_equals_the_numpy_path(case, monkeypatch):
    opts = CASES[case]
    rng = np.random.default_rng(sum(map(ord, case)))
    shape = (45, 62)
    n_freq = opts.get("n_freq", 2)
    raw, k = spot_frame(shape, rng, n_freq=n_freq, dtype=opts.get("dtype", np.uint16),
                        nan=opts.get("nan", False), distortion=opts.get("distortion"),
                        plateaus=opts.get("plateaus", False))  # fmt: skip
    if opts.get("byteorder"):
        raw = raw.astype(raw.dtype.newbyteorder())
    cal = calibration(shape, rng, kind=opts.get("kind", "table"), n_freq=n_freq,
                      interpolation=opts.get("interpolation", "cubic"),
                      per_pixel_k=opts.get("per_pixel_k", False))  # fmt: skip
    kw = dict(
        intrinsics=k,
        frequencies_hz=FREQS[:n_freq],
        emitter_offset_m=opts.get("emitter", EMITTER),
        calibration=cal,
        temperature_c=38.0,
        config=PipelineConfig(**opts.get("config", {})),
        full_scale_dn=opts.get("full_scale", 4095.0),
    )
    fused = process_spots(raw, **kw)
    monkeypatch.setattr(process_module, "_fused_spot_cloud", lambda *a, **o: None)
    plain = process_spots(raw, **kw)
    assert len(fused) > 40 and 20 < fused.valid.sum() < len(fused)
    for name in ("row", "col", "valid", "amplitude_dn"):
        np.testing.assert_array_equal(getattr(fused, name), getattr(plain, name), err_msg=name)
    assert fused.row.dtype == plain.row.dtype and fused.xyz.shape == plain.xyz.shape
    np.testing.assert_allclose(fused.u, plain.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fused.v, plain.v, rtol=0, atol=1e-12)
    assert np.array_equal(np.isnan(fused.phase_rad), np.isnan(plain.phase_rad))
    both = np.isfinite(plain.phase_rad)
    assert np.max(np.abs(wrap_signed(fused.phase_rad - plain.phase_rad)[both])) <= 1e-13
    for name in ("radial_m", "xyz", "unwrap_residual_m"):
        a, b = getattr(fused, name), getattr(plain, name)
        # NaN where a phase is NaN (no signal, no table): the same entries in both
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, equal_nan=True, err_msg=name)
    if opts.get("nan"):  # the NaN patch reached spots: NaN phase, invalid
        patch = (fused.row >= 3) & (fused.row < 9) & (fused.col >= 4) & (fused.col < 15)
        assert patch.any() and np.isnan(fused.phase_rad[-1, patch]).all()
        assert not fused.valid[patch].any()
    if cal is not None and cal.wobble is not None:  # spots without a table: NaN, invalid
        no_table = (fused.row >= 10) & (fused.row < 14) & (fused.col >= 20) & (fused.col < 30)
        assert no_table.any() and np.isnan(fused.radial_m[no_table]).all()

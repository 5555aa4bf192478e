"""The one-pass spot kernel against the OpenCV path it replaces, bit for bit.

``tofeval.pipeline.spot_kernel.spot_candidates`` must give the amplitude image of
``amplitude_image`` (summed over frequencies, non-finite values as 0) and the candidates of
``cv2.GaussianBlur`` -> ``cv2.dilate`` -> ``cv2.compare`` exactly: spot selection is a chain of
comparisons, so one unit in the last place of a filtered value can move a spot (a plateau of
equal values, a value at the threshold). ``peak_phasors`` must give numpy's gather of the spot
samples exactly. ``process_spots`` with the kernels must equal ``process_spots`` without them.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import tofeval.pipeline.spot_mode as process_module
from tofeval.camera import Intrinsics
from tofeval.errors import InputError
from tofeval.pipeline import PipelineConfig, amplitude_image, process_spots
from tofeval.pipeline.spot_kernel import blur_kernel, peak_phasors, spot_candidates
from tofeval.pipeline.spots import _candidates_touch


def opencv_candidates(raw, freq_index, *, sigma_px, threshold_dn, window_px):
    """The OpenCV path of ``spots._select_spots`` (amplitude image to candidate mask)."""
    with np.errstate(over="ignore", invalid="ignore"):  # inf and NaN samples
        a = amplitude_image(raw[freq_index[0]])
        for k in freq_index[1:]:
            a += amplitude_image(raw[k])
    a = np.where(np.isfinite(a), a, np.float32(0.0))
    filt = (
        cv2.GaussianBlur(a, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
        if sigma_px > 0
        else a
    )
    win = window_px | 1
    bound = cv2.dilate(filt, np.ones((win, win), np.uint8))
    np.maximum(bound, np.float32(threshold_dn), out=bound)
    return a, cv2.compare(filt, bound, cv2.CMP_GE)


def random_frame(rng, shape, dtype, *, ties=False, bad=False):
    raw = rng.normal(400.0, 150.0, (2, 4, *shape))
    if ties:  # a coarse grid of values: equal neighbours and flat tops after the blur
        raw = np.round(raw / 128.0) * 128.0
    if np.dtype(dtype).kind in "iu":
        info = np.iinfo(dtype)
        raw = np.clip(np.rint(raw), max(info.min, 0), min(info.max, 4095))
    raw = raw.astype(dtype)
    if bad:
        raw[1, 2, shape[0] // 2, shape[1] // 3] = np.nan
        raw[0, 0, -1, -1] = np.inf
        raw[1, 1, 0, 0] = 3e38  # finite samples, but I^2 overflows float32: A = inf
    return raw


SHAPES = [(1, 1), (1, 7), (9, 1), (2, 3), (5, 5), (13, 8), (16, 16), (23, 41), (40, 57)]


@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.int16, np.uint8])
def test_candidates_and_amplitude_equal_the_opencv_path_bit_for_bit(dtype):
    rng = np.random.default_rng(np.dtype(dtype).num)
    n_cases = 0
    for trial in range(60):
        shape = SHAPES[trial % len(SHAPES)]
        sigma = [0.0, 0.75, 1.0, 1.3, 2.0, 3.1][trial % 6]
        window = [1, 3, 4, 5, 7][trial % 5]
        freq_index = ((1,), (0, 1))[trial % 2]
        raw = random_frame(
            rng, shape, dtype, ties=trial % 3 == 0, bad=dtype == np.float32 and trial % 4 == 1
        )
        with np.errstate(over="ignore", invalid="ignore"):
            a = amplitude_image(raw[freq_index[-1]])
        typical = float(np.median(a[np.isfinite(a)])) if np.isfinite(a).any() else 100.0
        threshold = float(rng.uniform(0.0, 2.0)) * typical
        opts = dict(sigma_px=sigma, threshold_dn=threshold, window_px=window)
        want_a, want_mask = opencv_candidates(raw, freq_index, **opts)
        got = spot_candidates(raw, freq_index, **opts)
        assert got is not None
        a, flat, touch = got
        np.testing.assert_array_equal(a.view(np.uint32), want_a.view(np.uint32))
        want_flat = np.flatnonzero(want_mask)
        np.testing.assert_array_equal(flat, want_flat)
        rows, cols = np.divmod(want_flat, shape[1])
        assert touch == (len(rows) > 0 and _candidates_touch(want_flat, want_mask, rows, cols))
        n_cases += len(want_flat) > 0
    assert n_cases > 45


def test_spot_images_with_plateaus_and_touching_candidates():
    """Gaussian spots on a lattice, quantised (flat tops of 2 x 2 and 1 x 3 pixels)."""
    h, w = 64, 80
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w))
    for v0 in np.arange(3.0, h, 6.0):
        for u0 in np.arange(3.0, w, 6.0):
            img += 300.0 * np.exp(-((xx - u0 - 0.5) ** 2 + (yy - v0) ** 2) / 2.0)
    img = np.round(img / 30.0) * 30.0
    raw = np.zeros((1, 4, h, w), dtype=np.float32)
    raw[0, 0] = 500.0 + img  # I / 2 = A, Q = 0
    raw[0, 2] = 500.0 - img
    raw[0, 1] = raw[0, 3] = 500.0
    for sigma, window in ((0.0, 3), (1.0, 3), (0.8, 5)):
        opts = dict(sigma_px=sigma, threshold_dn=20.0, window_px=window)
        want_a, want_mask = opencv_candidates(raw, (0,), **opts)
        a, flat, touch = spot_candidates(raw, (0,), **opts)
        np.testing.assert_array_equal(a, want_a)
        np.testing.assert_array_equal(flat, np.flatnonzero(want_mask))
        assert len(flat) > 100
        if sigma == 0.0:
            assert touch  # the flat tops are candidates side by side


@pytest.mark.parametrize("threads", [2, 3])
def test_bands_of_rows_give_the_same_candidates(threads):
    """Threads split the rows into bands; plateaus that straddle a band edge still touch."""
    rng = np.random.default_rng(threads)
    h, w = 100, 37
    raw = random_frame(rng, (h, w), np.float32, ties=True)
    edges = np.linspace(0, h, threads + 1).astype(int)[1:-1]
    for t in edges:  # a flat top across each band edge
        top = (slice(None), slice(None), slice(t - 1, t + 1), slice(10, 12))
        raw[top] = np.array([3000.0, 100.0, 0.0, 100.0])[:, None, None]  # A = 1500
    for sigma, window in ((0.0, 3), (1.0, 3), (1.5, 5)):
        opts = dict(sigma_px=sigma, threshold_dn=150.0, window_px=window)
        one = spot_candidates(raw, (0, 1), **opts, threads=1)
        many = spot_candidates(raw, (0, 1), **opts, threads=threads)
        np.testing.assert_array_equal(many[0], one[0])
        np.testing.assert_array_equal(many[1], one[1])
        assert many[2] == one[2]
        _want_a, want_mask = opencv_candidates(raw, (0, 1), **opts)
        np.testing.assert_array_equal(many[1], np.flatnonzero(want_mask))
        if sigma == 0.0:
            assert many[2] and all(want_mask[t - 1 : t + 1, 10:12].all() for t in edges)


def test_short_gaussians_and_other_dtypes_keep_the_opencv_path():
    assert blur_kernel(0.5) is None and blur_kernel(0.56) is None  # 5 taps: OpenCV's small filter
    assert len(blur_kernel(0.6)) == 7 and len(blur_kernel(1.0)) == 9 and len(blur_kernel(0.0)) == 1
    opts = dict(threshold_dn=1.0, window_px=3)
    raw = np.ones((1, 4, 6, 7))
    assert spot_candidates(raw, (0,), sigma_px=1.0, **opts) is None  # float64: OpenCV converts
    assert spot_candidates(raw.astype(np.float32), (0,), sigma_px=0.5, **opts) is None
    strided = np.ones((1, 4, 7, 6), dtype=np.float32).transpose(0, 1, 3, 2)
    assert spot_candidates(strided, (0,), sigma_px=1.0, **opts) is None


@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.float64, np.int32])
def test_peak_phasors_equal_the_numpy_gather(dtype):
    rng = np.random.default_rng(3)
    h, w = 17, 23
    raw = random_frame(rng, (h, w), dtype)
    full_scale = 700.3 if np.dtype(dtype).kind == "f" else 700.0
    raw[:, :, 4, 5:7] = 400
    if dtype == np.float32:  # between float32(700.3) and 700.3: saturated in float32 (numpy)
        raw[1, 3, 4, 5] = np.nextafter(np.float32(700.3), np.float32(0.0))
        assert raw[1, 3, 4, 5] < 700.3 and np.float32(raw[1, 3, 4, 5]) < np.float32(full_scale)
        raw[1, 3, 4, 6] = np.float32(700.3)
        assert float(raw[1, 3, 4, 6]) < 700.3  # in float64; numpy compares in float32
    flat = rng.choice(h * w, 60, replace=False)
    flat = np.concatenate([flat, [4 * w + 5, 4 * w + 6]])
    rows, cols = np.divmod(flat, w)
    s = raw[:, :, rows, cols]
    i = np.subtract(s[:, 0], s[:, 2], dtype=np.float64)
    q = np.subtract(s[:, 1], s[:, 3], dtype=np.float64)
    amp = np.sqrt(i * i + q * q) * 0.5
    sat = np.any(s >= full_scale, axis=(0, 1))
    got = peak_phasors(raw, flat, full_scale_dn=full_scale)
    for x, y in zip(got, (i, q, amp, sat), strict=True):
        np.testing.assert_array_equal(x, y)
    assert 0 < sat.sum() < len(flat)
    if dtype == np.float32:
        assert sat[-1] and not sat[-2]
    assert peak_phasors(raw, flat, full_scale_dn=None)[3] is None
    assert peak_phasors(np.asfortranarray(raw), flat, full_scale_dn=full_scale) is None
    swapped = raw.astype(raw.dtype.newbyteorder())  # numba reads native byte order only
    assert peak_phasors(swapped, flat, full_scale_dn=full_scale) is None
    assert spot_candidates(swapped, (1,), sigma_px=1.0, threshold_dn=1.0, window_px=3) is None


@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.int16])
@pytest.mark.parametrize("threads", [1, 3])
def test_candidate_records_equal_the_numpy_gather(dtype, threads):
    """The phasor records the spot kernel gathers at its candidates (every frequency, the
    saturation test in numpy's promoted dtype) equal numpy's gather, for any band split."""
    rng = np.random.default_rng(5 + threads)
    h, w = 70, 29
    raw = random_frame(rng, (h, w), dtype)
    full_scale = 700.3 if np.dtype(dtype).kind == "f" else 700
    opts = dict(sigma_px=1.0, threshold_dn=150.0, window_px=3, threads=threads)
    _, flat, _ = spot_candidates(raw, (1,), **opts)
    if dtype == np.float32:  # float32(700.3) < 700.3: saturated in float32 (numpy) only
        r, c = divmod(int(flat[3]), w)
        raw[0, 2, r, c] = np.float32(700.3)
    for level in (full_scale, None):
        _a, flat2, _touch, rec = spot_candidates(raw, (1,), **opts, gather=True,
                                                 full_scale_dn=level)  # fmt: skip
        np.testing.assert_array_equal(flat2, flat)
        rows, cols = np.divmod(flat, w)
        s = raw[:, :, rows, cols]
        i = np.subtract(s[:, 0], s[:, 2], dtype=np.float64)
        q = np.subtract(s[:, 1], s[:, 3], dtype=np.float64)
        np.testing.assert_array_equal(rec[:, 0::3][:, :2], i.T)
        np.testing.assert_array_equal(rec[:, 1::3], q.T)
        np.testing.assert_array_equal(rec[:, 2::3], (np.sqrt(i * i + q * q) * 0.5).T)
        sat = np.any(s >= full_scale, axis=(0, 1)) if level is not None else np.zeros(len(flat))
        np.testing.assert_array_equal(rec[:, 6], sat)
        assert level is None or 0 < sat.sum() < len(flat)
        if dtype == np.float32 and level is not None:
            assert rec[3, 6] == 1.0
    assert len(flat) > 50


CONFIGS = {
    "default": {},
    "sum, centroid, window 5": dict(
        spot_amplitude="sum", subpixel="centroid", max_filter_window_px=5
    ),
    "no blur, sum3x3": dict(gaussian_sigma_px=0.0, spot_phasor="sum3x3", subpixel="none"),
    "sigma 0.5 (OpenCV path)": dict(gaussian_sigma_px=0.5),
}


@pytest.mark.parametrize("case", sorted(CONFIGS))
@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_process_spots_with_and_without_the_kernels_are_identical(case, dtype, monkeypatch):
    rng = np.random.default_rng(11)
    h, w = 48, 64
    k = Intrinsics(w, h, 50.0, 50.0, (w - 1) / 2, (h - 1) / 2, (0.0, 0.0, 0.0, 0.0, 0.0))
    yy, xx = np.mgrid[0:h, 0:w]
    amp = np.zeros((h, w))
    for v0 in np.arange(2.0, h, 5.0):
        for u0 in np.arange(2.0, w, 5.0):
            amp += 250.0 * np.exp(-((xx - u0 - rng.uniform(-1, 1)) ** 2 + (yy - v0) ** 2) / 2.0)
    phase = np.stack([np.full((h, w), 1.0), np.full((h, w), 2.0)]) + 0.01 * xx
    theta = np.arange(4) * np.pi / 2
    raw = 600.0 + amp[None, None] * np.cos(phase[:, None] - theta[None, :, None, None])
    raw = raw + rng.normal(0.0, 2.0, raw.shape)
    raw[1, 1, 2::10, ::3] = 4095.0  # saturates some spots
    raw = np.clip(np.rint(raw), 0, 4095).astype(dtype)
    kw = dict(
        intrinsics=k,
        frequencies_hz=(100e6, 80e6),
        emitter_offset_m=(0.02, 0.0, 0.0),
        config=PipelineConfig(**CONFIGS[case]),
        full_scale_dn=4095.0,
    )
    fast = process_spots(raw, **kw)
    if case == "default":  # a big-endian frame (numpy paths) gives the same points
        swapped = process_spots(raw.astype(raw.dtype.newbyteorder()), **kw)
        np.testing.assert_array_equal(swapped.xyz, fast.xyz)
    two = process_spots(raw, **kw, threads=2)
    for name in ("row", "col", "u", "v", "xyz", "valid"):
        np.testing.assert_array_equal(getattr(two, name), getattr(fast, name), err_msg=name)
    monkeypatch.setattr(process_module, "spot_candidates", lambda *a, **o: None)
    monkeypatch.setattr(process_module, "peak_phasors", lambda *a, **o: None)
    plain = process_spots(raw, **kw)
    assert len(fast) > 50 and fast.valid.sum() > 30 and (~fast.valid).sum() > 0
    for name in ("row", "col", "u", "v", "xyz", "radial_m", "amplitude_dn", "phase_rad", "valid"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(plain, name), err_msg=name)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2"])
def test_process_spots_refuses_a_bad_thread_count(threads):
    k = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5, (0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="threads"):
        process_spots(np.zeros((1, 4, 6, 8)), intrinsics=k, frequencies_hz=[1e8], threads=threads)

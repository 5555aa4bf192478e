"""Oracles for the fast paths of tofeval.pipeline (issue 8): each against a plain implementation.

The plain implementations below are the straightforward forms the pipeline had before it was
made fast (whole-array float64 arithmetic, ``np.take_along_axis`` table reads, ``searchsorted``
unwrapping, a boolean candidate image, ``Intrinsics.rays_at`` and ``bistatic_range``). Speed
must not change results beyond floating-point rounding; the tolerances say which rounding:

- float64 rounding: 1e-12 (phases, m) for everything computed in float64;
- the wobble table is stored in float32 and its cubic is evaluated in float32: the error read is
  within ``1e-6 * max|table|`` of the float64 formula (the coefficients reach ``12 max|p|`` in
  sum, times float32 epsilon 6e-8); in a distance that is ``1e-6 max|table| c / (4 pi f)``;
- discrete decisions (spots found, wrap counts, validity) are identical.
"""

from __future__ import annotations

import pickle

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
from scipy.constants import c

from tofeval.camera import Intrinsics, bistatic_range, spot_light_origin
from tofeval.pipeline import (
    Calibration,
    PipelineConfig,
    TemperatureModel,
    WobbleTable,
    amplitude_image,
    coprime_ratio,
    process_flood,
    process_spots,
    select_spots,
    unwrap_two_frequency,
    wrap_phase,
    wrap_signed,
)
from tofeval.pipeline import flood_kernel as flood_kernel_module
from tofeval.pipeline.corrections import GlobalWobbleTable
from tofeval.pipeline.phasor import wrap_atan2
from tofeval.pipeline.spot_mode import spot_image_variance_px2
from tofeval.pipeline.unwrap import _search_set, _wrap_counts

TWO_PI = 2 * np.pi
FREQS = (100e6, 80e6)
EMITTER = np.array([0.02, -0.004, 0.003])


# ---------------------------------------------------------------------------------------------
# plain implementations (the oracles)


def plain_wrap_counts(p1, p2, n1, n2):
    m_sorted, k1_of, k2_of = _search_set(n1, n2)
    t = -(n2 * p1 - n1 * p2) / TWO_PI
    hi = np.clip(np.searchsorted(m_sorted, t), 1, len(m_sorted) - 1)
    lo = hi - 1
    pick = np.where(np.abs(t - m_sorted[lo]) <= np.abs(m_sorted[hi] - t), lo, hi)
    return k1_of[pick], k2_of[pick]


def plain_error(table, phase, interpolation):
    """Float64 periodic read of per-pixel tables ``(n, H, W)`` at phases ``(H, W)``."""
    n = table.shape[0]
    finite = np.isfinite(phase)
    pos = np.where(finite, wrap_phase(phase), 0.0) * (n / TWO_PI)
    k = np.minimum(np.floor(pos).astype(np.intp), n - 1)
    f = pos - k

    def node(j):
        return np.take_along_axis(table, ((k + j) % n)[None], axis=0)[0].astype(np.float64)

    p0, p1, p2, p3 = node(-1), node(0), node(1), node(2)
    if interpolation == "linear":
        err = p1 + f * (p2 - p1)
    else:
        err = p1 + 0.5 * f * (
            p2 - p0 + f * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + f * (3.0 * (p1 - p2) + p3 - p0))
        )
    return np.where(finite, err, np.nan)


def plain_distances(phase, amplitude, freqs, config):
    if len(freqs) == 1:
        d = phase[0] * (c / (4 * np.pi * freqs[0]))
        return d, np.full(d.shape, np.nan)
    n1r, n2r = coprime_ratio(freqs[0], freqs[1])
    p1, p2 = phase
    n1, n2 = plain_wrap_counts(
        np.where(np.isfinite(p1), p1, 0), np.where(np.isfinite(p2), p2, 0), n1r, n2r
    )
    d1 = c / (2 * freqs[0]) * (p1 / TWO_PI + n1)
    d2 = c / (2 * freqs[1]) * (p2 / TWO_PI + n2)
    if config.unwrap_combine == "high":
        d = d1
    else:
        w1, w2 = amplitude[0] ** 2 * freqs[0] ** 2, amplitude[1] ** 2 * freqs[1] ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            d = (w1 * d1 + w2 * d2) / (w1 + w2)
    return d, d1 - d2


def plain_correct(phase, freqs, calibration, temperature_c, rows=None, cols=None):
    """Per frequency: wobble at the measured phase (own table), then temperature."""
    out = phase.copy()
    for k, f in enumerate(freqs):
        p = phase[k]
        if calibration.wobble is not None:
            tab = _plain_tables(calibration.wobble)[k]
            if rows is None:
                e = plain_error(tab, p, calibration.wobble.interpolation)
            else:
                e = plain_error(
                    tab[:, rows, cols][:, None, :], p[None, :], calibration.wobble.interpolation
                )[0]
            p = wrap_phase(p - e)
        if calibration.temperature is not None:
            p = wrap_phase(
                p - calibration.temperature.phase_offset_rad(f, temperature_c, rows, cols)
            )
        out[k] = p
    return out


def _plain_tables(wobble):
    """Per-pixel tables ``(n_freq, n_nodes, H, W)``: a global table plus offsets in float64."""
    if isinstance(wobble, GlobalWobbleTable):
        return wobble.offset_rad[:, None].astype(np.float64) + wobble.table_rad[:, :, None, None]
    return np.asarray(wobble.error_rad)


def plain_valid(amplitude, residual, radial, saturated, config):
    with np.errstate(invalid="ignore"):
        valid = np.all(amplitude >= config.amplitude_threshold_dn, axis=0)
        valid &= np.isfinite(radial) & (radial > 0)
        if config.max_unwrap_residual_m is not None:
            valid &= ~(np.abs(residual) > config.max_unwrap_residual_m)
    return valid & ~saturated if saturated is not None else valid


def plain_flood(raw, k, freqs, emitter, calibration, temperature_c, config, full_scale_dn):
    s = np.asarray(raw, dtype=np.float64)
    i, q = s[:, 0] - s[:, 2], s[:, 1] - s[:, 3]
    amplitude = 0.5 * np.hypot(i, q)
    phase = wrap_phase(np.arctan2(q, i))
    if calibration is not None:
        phase = plain_correct(phase, freqs, calibration, temperature_c)
    d, residual = plain_distances(phase, amplitude, freqs, config)
    radial = bistatic_range(2 * d, k.pixel_rays, emitter)
    sat = np.any(s >= full_scale_dn, axis=(0, 1)) if full_scale_dn is not None else None
    valid = plain_valid(amplitude, residual, radial, sat, config)
    return np.where(valid, radial, np.nan), phase, amplitude, residual, valid


def plain_spots(raw, k, freqs, emitter, calibration, temperature_c, config, full_scale_dn):
    """Per-spot processing after the spot selection (tested on its own below)."""
    hi = int(np.argmax(freqs))
    spots = select_spots(
        amplitude_image(raw[hi]),
        sigma_px=config.gaussian_sigma_px,
        threshold_dn=config.amplitude_threshold_dn,
        window_px=config.max_filter_window_px,
        border_px=config.border_px,
        subpixel=config.subpixel,
        centroid_radius_px=config.centroid_radius_px,
    )
    s = np.asarray(raw, dtype=np.float64)[:, :, spots.rows, spots.cols]
    i, q = s[:, 0] - s[:, 2], s[:, 1] - s[:, 3]
    amplitude = 0.5 * np.hypot(i, q)
    phase = wrap_phase(np.arctan2(q, i))
    if calibration is not None:
        phase = plain_correct(phase, freqs, calibration, temperature_c, spots.rows, spots.cols)
    d, residual = plain_distances(phase, amplitude, freqs, config)
    rays = k.rays_at(spots.u, spots.v).reshape(-1, 3)
    radial = bistatic_range(2 * d, rays, emitter)
    sat = np.any(s >= full_scale_dn, axis=(0, 1)) if full_scale_dn is not None else None
    valid = plain_valid(amplitude, residual, radial, sat, config)
    return spots, radial, phase, amplitude, residual, valid


def plain_select(a, *, sigma_px, threshold_dn, window_px, border_px):
    """Candidates from a boolean image, plateaus by connected components (the original)."""
    import cv2

    a = np.where(np.isfinite(a), a, 0).astype(np.float32)
    filt = cv2.GaussianBlur(a, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE) if sigma_px else a
    win = window_px | 1
    cand = (filt >= cv2.dilate(filt, np.ones((win, win), np.uint8))) & (
        filt >= np.float32(threshold_dn)
    )
    _, labels = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
    rows, cols = np.nonzero(cand)
    keep = []
    for lab in np.unique(labels[rows, cols]):
        j = np.flatnonzero(labels[rows, cols] == lab)
        mid_r, mid_c = rows[j].mean(), cols[j].mean()
        dist2 = (rows[j] - mid_r) ** 2 + (cols[j] - mid_c) ** 2
        order = np.lexsort((dist2, -a[rows[j], cols[j]]))
        keep.append(j[order[0]])
    keep = np.sort(np.asarray(keep, dtype=np.intp))
    rows, cols = rows[keep], cols[keep]
    h, w = a.shape
    ok = (rows >= border_px) & (rows < h - border_px) & (cols >= border_px) & (cols < w - border_px)
    return rows[ok], cols[ok]


# ---------------------------------------------------------------------------------------------
# building blocks


@pytest.mark.parametrize("ratio", [(5, 4), (4, 3), (3, 2), (2, 1), (1, 1), (7, 5), (4, 5), (11, 7)])
def test_unwrap_lookup_table_equals_searchsorted_at_every_decision_edge(ratio):
    """Phases that put the search target on every midpoint and cell edge, nudged by 0..+-12 ulp,
    and random phases: the look-up table picks exactly the pair ``searchsorted`` picks."""
    n1, n2 = ratio
    rng = np.random.default_rng(sum(ratio))
    p1 = rng.uniform(0, TWO_PI, 20000)
    p2 = rng.uniform(0, TWO_PI, 20000)
    a, b = plain_wrap_counts(p1, p2, n1, n2), _wrap_counts(p1, p2, n1, n2)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    m = _search_set(n1, n2)[0]
    t = np.arange(2 * m[0] - 3, 2 * m[-1] + 4) / 2.0  # every multiple of 1/2 around the set
    q1 = rng.uniform(0, TWO_PI, (len(t), 20))
    q2 = (t[:, None] * TWO_PI + n2 * q1) / n1
    inside = (q2 >= 0) & (q2 < TWO_PI)
    q1, q2 = q1[inside], q2[inside]
    for ulps in range(-12, 13):
        r2 = q2 + ulps * np.spacing(q2)
        a, b = plain_wrap_counts(q1, r2, n1, n2), _wrap_counts(q1, r2, n1, n2)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), ulps
    # the public function as well, with NaN
    u = unwrap_two_frequency(np.array([np.nan, 1.0]), np.array([0.5, np.nan]), 5e7 * n1, 5e7 * n2)
    assert u.n1.tolist() == [-1, -1] and np.isnan(u.distance_m).all()


def test_wrap_of_atan2_equals_wrap_phase():
    rng = np.random.default_rng(2)
    i = np.concatenate(
        [
            rng.normal(0, 300, 5000),
            rng.integers(-4095, 4096, 5000).astype(float),
            [1.0, -1.0, 0.0, 0.0, 1e300, -1.0],
        ]
    )
    q = np.concatenate(
        [
            rng.normal(0, 300, 5000),
            rng.integers(-4095, 4096, 5000).astype(float),
            [0.0, 0.0, 0.0, -1e-300, -1e-20, -1e-300],
        ]
    )
    expected = wrap_phase(np.arctan2(q, i))
    got = wrap_atan2(np.arctan2(q, i))
    np.testing.assert_array_equal(got, expected)  # (-0.0 == 0.0)
    assert got.min() >= 0 and got.max() < TWO_PI
    ints = wrap_atan2(np.arctan2(q[5000:10000], i[5000:10000]), tiny_negative=False)
    np.testing.assert_array_equal(ints, expected[5000:10000])


def test_amplitude_image_is_deterministic_and_correctly_rounded():
    """cv2.magnitude gave a different last bit depending on the buffers' alignment; ours is the
    float32 rounding of the exact amplitude (integer samples: exact (S1 - S3) / 2 etc.)."""
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 4096, (4, 48, 64)).astype(np.uint16)
    ref = 0.5 * np.hypot(raw[0] - raw[2].astype(float), raw[1] - raw[3].astype(float))
    first = amplitude_image(raw)
    for offset in (2, 4, 8, 16, 24, 34):
        buf = np.empty(raw.nbytes + 128, np.uint8)
        start = (-buf.ctypes.data) % 64 + offset
        moved = buf[start : start + raw.nbytes].view(np.uint16).reshape(raw.shape)
        moved[...] = raw
        np.testing.assert_array_equal(amplitude_image(moved), first)
    # one float32 rounding of I^2 + Q^2 and one of the root: within 1 ulp of the exact value
    np.testing.assert_allclose(first, ref, rtol=np.finfo(np.float32).eps, atol=0)
    assert first.dtype == np.float32


@pytest.mark.parametrize("interpolation", ["cubic", "linear"])
@pytest.mark.parametrize("n_nodes", [4, 7, 96])
def test_wobble_table_reads_match_the_float64_formula(interpolation, n_nodes):
    rng = np.random.default_rng(n_nodes)
    h, w = 6, 9
    err = (0.05 * rng.standard_normal((2, n_nodes, h, w))).astype(np.float32)
    err[1, 3, 2, 4] = np.nan  # a pixel without a full table
    tab = WobbleTable(FREQS, err, interpolation=interpolation)
    np.testing.assert_array_equal(tab.error_rad, err)
    assert not tab.error_rad.flags.writeable
    nodes = TWO_PI * np.arange(n_nodes) / n_nodes
    phase = rng.uniform(0, TWO_PI, (2, h, w))
    phase[:, 0, : n_nodes if n_nodes < w else w] = nodes[:w]  # exactly on nodes
    phase[:, 1, 0] = np.nextafter(TWO_PI, 0)
    phase[:, 1, 1] = 0.0
    tol = 1e-6 * 0.05 * 5  # 1e-6 of max|table| (about 5 sigma of the normal entries)
    for f in range(2):
        expected = plain_error(err[f], phase[f], interpolation)
        full = tab.error_at(phase[f], f)
        np.testing.assert_allclose(full, expected, atol=tol, rtol=0)
        assert np.array_equal(np.isnan(full), np.isnan(expected))
        rows, cols = np.array([0, 5, 2, 2, 1]), np.array([0, 8, 4, 3, 1])
        sparse = tab.error_at(phase[f, rows, cols], f, rows, cols)
        np.testing.assert_allclose(sparse, expected[rows, cols], atol=tol, rtol=0)
        assert np.array_equal(np.isnan(sparse), np.isnan(expected[rows, cols]))
        np.testing.assert_allclose(
            tab.error_at(phase[f, -1, -2], f, -1, -2), expected[-1, -2], atol=tol
        )  # negative indices, as numpy
    both = tab.error_flat(
        np.where(np.isfinite(phase), phase, 0).reshape(2, -1), None, slice(0, h * w)
    )
    for f in range(2):
        np.testing.assert_allclose(
            both[f], plain_error(err[f], phase[f], interpolation).ravel(), atol=tol, rtol=0
        )
    with pytest.raises(IndexError):
        tab.error_at(np.zeros(1), 0, [h], [0])
    # pickled once (the padded tables), not twice; the copy reads the same
    blob = pickle.dumps(tab)
    assert len(blob) < 1.2 * err.nbytes * (n_nodes + 4) / n_nodes + 2000
    back = pickle.loads(blob)
    np.testing.assert_array_equal(back.error_rad, err)
    assert back.interpolation == interpolation and not back.error_rad.flags.writeable
    np.testing.assert_array_equal(back.error_at(phase[1], 1), tab.error_at(phase[1], 1))


def _spot_image(shape, rng):
    uv = lattice_centres(shape, 6, 3, rng)
    img, _ = gaussian_blobs(shape, uv, 1.0, 300.0, radius_px=4)
    return img


@pytest.mark.parametrize("case", ["noisy", "plateaus", "edges", "sigma0"])
def test_spot_candidates_and_plateaus_match_the_boolean_image_reference(case):
    rng = np.random.default_rng(len(case))
    shape = (40, 52)
    img = _spot_image(shape, rng)
    opts = dict(sigma_px=1.0, threshold_dn=20.0, window_px=3, border_px=1)
    if case == "noisy":
        img = img + rng.normal(0, 3, shape)
    elif case == "plateaus":  # flat tops of 2 x 2, 1 x 3 and L-shaped pixels, and a clipped spot
        img = np.round(img / 40) * 40
        img[10:12, 10:12] = 500.0
        img[20, 30:33] = 450.0
        img[30:32, 40] = img[31, 41] = 470.0
    elif case == "edges":
        img[0, 5] = img[-1, 7] = img[12, 0] = img[15, -1] = 900.0
        opts["border_px"] = 0
    else:
        img = np.round(img / 25) * 25  # many equal neighbours, no blur
        opts.update(sigma_px=0.0, window_px=4)
    rows, cols = plain_select(img, **opts)
    got = select_spots(img, **opts, subpixel="gaussian")
    assert len(rows) > 20
    np.testing.assert_array_equal(got.rows, rows)
    np.testing.assert_array_equal(got.cols, cols)


# ---------------------------------------------------------------------------------------------
# the orchestrators


def _calibration(shape, rng, *, interpolation="cubic", per_pixel=False, n_freq=2, kind="table"):
    if kind == "global":  # one table per frequency, an offset per pixel and frequency
        table = 0.04 * np.sin(4 * TWO_PI * np.arange(96) / 96 + np.arange(n_freq)[:, None])
        wob = GlobalWobbleTable(FREQS[:n_freq], table, 0.1 * rng.standard_normal((n_freq, *shape)),
                                interpolation=interpolation)  # fmt: skip
        return Calibration(temperature=TemperatureModel(0.014, 25.0), wobble=wob)
    err = (
        0.04 * np.sin(4 * TWO_PI * np.arange(96) / 96)[None, :, None, None]
        + 0.004 * rng.standard_normal((n_freq, 96, *shape))
    ).astype(np.float32)
    k_t = 0.014 + (0.002 * rng.standard_normal(shape) if per_pixel else 0.0)
    return Calibration(
        temperature=TemperatureModel(k_t, 25.0),
        wobble=WobbleTable(FREQS[:n_freq], err, interpolation=interpolation),
    )


def _distance_tol(calibration, freqs):
    if calibration is None or calibration.wobble is None:
        return 1e-12
    table_max = float(np.nanmax(np.abs(_plain_tables(calibration.wobble))))
    return 1e-12 + 1e-6 * table_max * c / (4 * np.pi * min(freqs))


FLOOD_CASES = {
    "uint16": dict(),
    "float64 NaN saturated": dict(dtype=np.float64, nan=True),
    "one frequency": dict(n_freq=1),
    "per-pixel k, linear, weighted": dict(
        per_pixel=True,
        interpolation="linear",
        config=dict(unwrap_combine="weighted", max_unwrap_residual_m=0.03),
    ),
    "no calibration, e = 0": dict(calibration=False, emitter=np.zeros(3)),
    "global table, float64 NaN": dict(kind="global", dtype=np.float64, nan=True),
    "global table, per-pixel k, weighted": dict(
        kind="global", per_pixel=True, config=dict(unwrap_combine="weighted")
    ),
    "global table, linear, one frequency": dict(kind="global", interpolation="linear", n_freq=1),
    "float32, distortion": dict(dtype=np.float32, distortion=(0.05, -0.01, 0.001, 0.0, 0.0)),
}


def _frame(shape, rng, *, kind, n_freq=2, dtype=np.uint16, nan=False, distortion=None):
    h, w = shape
    k = Intrinsics(
        w, h, 0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2, distortion or (0.0, 0.0, 0.0, 0.0, 0.0)
    )
    t = plane_range(k.pixel_rays, [0.2, -0.1, 1.0] / np.linalg.norm([0.2, -0.1, 1.0]), 2.5)
    path = bistatic_path(t[..., None] * k.pixel_rays, EMITTER)
    phase = np.stack([path_phase(path, f) for f in FREQS[:n_freq]])
    amp = 300.0 if kind == "flood" else _spot_image(shape, rng)
    raw = raw_from_phase(phase, amp, 700.0) + rng.normal(0, 2.0, (n_freq, 4, h, w))
    raw[-1, 1, ::7, ::9] = 4095.0  # saturated samples (not in the spot-finding frequency)
    if nan:
        raw[0, 2, 3:5, 4:9] = np.nan
    if np.dtype(dtype).kind in "iu":
        raw = np.clip(np.rint(raw), 0, 4095)
    return raw.astype(dtype), k


@pytest.mark.parametrize("case", sorted(FLOOD_CASES))
def test_process_flood_matches_the_plain_pipeline(case, monkeypatch):
    opts = FLOOD_CASES[case]
    rng = np.random.default_rng(len(case))
    shape = (30, 41)  # 1230 pixels: with 256-pixel blocks the last block is partial
    n_freq = opts.get("n_freq", 2)
    raw, k = _frame(
        shape,
        rng,
        kind="flood",
        n_freq=n_freq,
        dtype=opts.get("dtype", np.uint16),
        nan=opts.get("nan", False),
        distortion=opts.get("distortion"),
    )
    cal = (
        None
        if opts.get("calibration") is False
        else _calibration(
            shape,
            rng,
            interpolation=opts.get("interpolation", "cubic"),
            per_pixel=opts.get("per_pixel", False),
            n_freq=n_freq,
            kind=opts.get("kind", "table"),
        )
    )
    cfg = PipelineConfig(**opts.get("config", {}))
    e = opts.get("emitter", EMITTER)
    freqs = FREQS[:n_freq]
    kw = dict(
        intrinsics=k,
        frequencies_hz=freqs,
        emitter_offset_m=e,
        calibration=cal,
        temperature_c=41.0,
        config=cfg,
        full_scale_dn=4095.0,
    )
    # blocks of 256 pixels and parallel chunks of 512: the last of each is partial
    monkeypatch.setattr(flood_kernel_module, "BLOCK_PX", 256)
    monkeypatch.setattr(flood_kernel_module, "CHUNK_PX", 512)
    out = process_flood(raw, **kw, threads=1)
    radial, phase, amplitude, residual, valid = plain_flood(
        raw, k, freqs, e, cal, 41.0, cfg, 4095.0
    )
    tol = _distance_tol(cal, freqs)
    assert valid.sum() > 0.8 * valid.size
    np.testing.assert_array_equal(out.valid, valid)
    np.testing.assert_allclose(out.radial_m, radial, atol=tol, rtol=0)
    np.testing.assert_allclose(out.xyz, radial[..., None] * k.pixel_rays, atol=tol, rtol=0)
    phase_tol = 1e-12 if cal is None else 1e-6 * float(np.nanmax(np.abs(_plain_tables(cal.wobble))))
    # the phase, amplitude and residual images are stored in float32 (computed in float64): one
    # rounding more, half an ulp at 2 pi for a phase, one ulp relative for the others
    f32_phase = 0.5 * float(np.spacing(np.float32(TWO_PI)))
    f32_eps = float(np.finfo(np.float32).eps)
    # modulo 2 pi: a phase within rounding of 0 may come out just below 2 pi on either side
    assert np.array_equal(np.isnan(out.phase_rad), np.isnan(phase))
    both = np.isfinite(phase)
    assert np.max(np.abs(wrap_signed(out.phase_rad - phase)[both])) <= phase_tol + f32_phase
    np.testing.assert_allclose(out.amplitude_dn, amplitude, rtol=f32_eps, atol=0)
    np.testing.assert_allclose(out.unwrap_residual_m, residual, atol=2 * tol, rtol=f32_eps)
    # neither the block size nor the threads change anything (blocks of 100 pixels start inside
    # a 16-pixel tile of the per-pixel tables)
    for block, threads in ((1 << 15, 1), (256, 2), (256, 3), (100, 2)):
        monkeypatch.setattr(flood_kernel_module, "BLOCK_PX", block)
        again = process_flood(raw, **kw, threads=threads)
        for name in ("radial_m", "xyz", "phase_rad", "amplitude_dn", "unwrap_residual_m", "valid"):
            np.testing.assert_array_equal(getattr(again, name), getattr(out, name))


SPOT_CASES = {
    "uint16": dict(),
    "float64 NaN": dict(dtype=np.float64, nan=True),
    "one frequency, no emitter": dict(n_freq=1, emitter=np.zeros(3)),
    "per-pixel k, linear, weighted, centroid": dict(
        per_pixel=True,
        interpolation="linear",
        config=dict(unwrap_combine="weighted", subpixel="centroid"),
    ),
    "distortion": dict(distortion=(0.05, -0.01, 0.001, 0.0, 0.0)),
}


@pytest.mark.parametrize("case", sorted(SPOT_CASES))
def test_process_spots_matches_the_plain_pipeline(case):
    opts = SPOT_CASES[case]
    rng = np.random.default_rng(10 + len(case))
    shape = (42, 60)
    n_freq = opts.get("n_freq", 2)
    raw, k = _frame(
        shape,
        rng,
        kind="spots",
        n_freq=n_freq,
        dtype=opts.get("dtype", np.uint16),
        nan=opts.get("nan", False),
        distortion=opts.get("distortion"),
    )
    cal = _calibration(
        shape,
        rng,
        interpolation=opts.get("interpolation", "cubic"),
        per_pixel=opts.get("per_pixel", False),
        n_freq=n_freq,
    )
    cfg = PipelineConfig(**opts.get("config", {}))
    e = opts.get("emitter", EMITTER)
    freqs = FREQS[:n_freq]
    kw = dict(
        intrinsics=k,
        frequencies_hz=freqs,
        emitter_offset_m=e,
        calibration=cal,
        temperature_c=33.0,
        config=cfg,
        full_scale_dn=4095.0,
    )
    out = process_spots(raw, **kw)
    spots, radial, phase, amplitude, residual, valid = plain_spots(
        raw, k, freqs, e, cal, 33.0, cfg, 4095.0
    )
    assert len(out) == len(spots) > 40 and valid.sum() > 30
    np.testing.assert_array_equal(out.row, spots.rows)
    np.testing.assert_array_equal(out.col, spots.cols)
    np.testing.assert_array_equal(out.u, spots.u)
    np.testing.assert_array_equal(out.v, spots.v)
    np.testing.assert_array_equal(out.valid, valid)
    tol = _distance_tol(cal, freqs)
    # the plain path's measured path |x - e| + |x| ...
    rays0 = k.rays_at(spots.u, spots.v).reshape(-1, 3)
    e_m = np.asarray(e, dtype=np.float64)
    path = radial + np.linalg.norm(radial[:, None] * rays0 - e_m, axis=1)
    np.testing.assert_allclose(
        np.linalg.norm(out.xyz - e_m, axis=1) + np.linalg.norm(out.xyz, axis=1), path,
        atol=2 * tol, rtol=0)
    # ... along the ray of the surface point the spot pixel saw (its rule:
    # tests/pipeline/test_spot_surface_rays.py; with distortion interpolated from the pixel
    # centres' rays: its error grows as 1 / f^3, 1.5e-7 rad at this camera's f = 48 px)
    rays = k.rays_at(out.ray_u, out.ray_v).reshape(-1, 3)
    np.testing.assert_allclose(out.xyz / out.radial_m[:, None], rays, atol=4e-7, rtol=0)
    # the ray's image position: the spot rule on this frame's own width (the plain path's spots)
    amp = amplitude_image(raw[int(np.argmax(freqs))])  # the spot-finding image
    s2 = spot_image_variance_px2(amp, out.row, out.col, out.valid)
    want = spot_light_origin(out.u, out.col, np.sqrt(s2), 1.0)  # no lens blur given: w = 1
    both = np.isfinite(want) & out.valid
    np.testing.assert_allclose(out.ray_u[both], want[both], atol=1e-9)
    phase_tol = 1e-6 * float(np.nanmax(np.abs(cal.wobble.error_rad)))
    assert np.array_equal(np.isnan(out.phase_rad), np.isnan(phase))
    both = np.isfinite(phase)
    assert np.max(np.abs(wrap_signed(out.phase_rad - phase)[both])) <= phase_tol
    np.testing.assert_allclose(out.amplitude_dn, amplitude, rtol=1e-15, atol=0)
    np.testing.assert_allclose(out.unwrap_residual_m, residual, atol=2 * tol, rtol=0)


def test_non_contiguous_raw_is_accepted():
    rng = np.random.default_rng(7)
    raw, k = _frame((20, 24), rng, kind="flood")
    strided = np.asfortranarray(raw)
    kw = dict(intrinsics=k, frequencies_hz=FREQS, emitter_offset_m=EMITTER)
    a, b = process_flood(raw, **kw), process_flood(strided, **kw)
    np.testing.assert_array_equal(a.radial_m, b.radial_m)
    raw_s, k = _frame((42, 60), rng, kind="spots")
    a, b = (
        process_spots(raw_s, intrinsics=k, frequencies_hz=FREQS),
        process_spots(np.asfortranarray(raw_s), intrinsics=k, frequencies_hz=FREQS),
    )
    np.testing.assert_array_equal(a.xyz, b.xyz)

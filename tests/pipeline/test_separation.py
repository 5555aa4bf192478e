"""Direct/global separation in spot mode: exact on synthetic fields, halves the multipath bias
at spots in both scenes, never worse than noise on a multipath-free plane."""

import numpy as np
import pytest
from multipath_helpers import small_config

from tofeval.errors import InputError
from tofeval.pipeline.separation import (
    between_spot_mask,
    estimate_global,
    phasor_image,
    ranges_from_phasors,
    separate,
    spot_pitch_px,
)


def _raw_from_phasor(z):
    """(F, H, W) complex I + iQ -> raw (F, 4, H, W) with S_k = B + A cos(phi - theta_k)."""
    a = np.abs(z) / 2
    phi = np.angle(z)
    th = np.arange(4) * np.pi / 2
    return 100.0 + a[:, None] * np.cos(phi[:, None] - th[None, :, None, None])


def _lattice(h=90, w=120, pitch=15, sigma=1.0):
    rows, cols = np.meshgrid(np.arange(pitch // 2, h, pitch), np.arange(pitch // 2, w, pitch),
                             indexing="ij")
    rows, cols = rows.ravel(), cols.ravel()
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w))
    for r, c in zip(rows, cols, strict=True):
        img += np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * sigma**2))
    return rows, cols, img, yy, xx


@pytest.mark.parametrize("estimator", ["plane", "median", "mean"])
def test_uniform_global_is_removed_exactly(estimator):
    rows, cols, img, _, _ = _lattice()
    direct_phase = 0.3 + 0.002 * cols  # each spot its own distance
    spot_field = np.zeros(img.shape, complex)
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    for r, c, p in zip(rows, cols, direct_phase, strict=True):
        spot_field += 400 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / 2.0) * np.exp(1j * p)
    g = 12.0 * np.exp(2.1j)
    z = np.stack([spot_field + g, spot_field * np.exp(0.5j) + g * np.exp(0.4j)])
    s = separate(_raw_from_phasor(z), rows, cols, estimator=estimator)
    want = np.stack([400 * np.exp(1j * direct_phase), 400 * np.exp(1j * (direct_phase + 0.5))])
    # the spot tails at >= 6 px are < 1e-7 of the peak: exact to that
    assert np.allclose(s.direct, want, rtol=0, atol=1e-4)
    assert np.all(s.estimate.n_pixels > 50)
    assert s.estimate.pitch_px == pytest.approx(15.0)


def test_plane_estimator_follows_a_gradient():
    # a global field linear in (row, col): the plane fit is exact, the median is not
    rows, cols, img, yy, xx = _lattice()
    spot = np.zeros(img.shape, complex)
    for r, c in zip(rows, cols, strict=True):
        spot += 300 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / 2.0)
    g = (5.0 + 0.2 * xx + 0.1 * yy) * np.exp(1.5j) + 0.3j * xx
    z = (spot + g)[None]
    s = separate(_raw_from_phasor(z), rows, cols, estimator="plane", exclusion_px=5,
                 radius_px=16)
    inner = (rows > 10) & (rows < 80) & (cols > 10) & (cols < 110)
    assert np.allclose(s.direct[0][inner], 300.0, atol=1e-6)
    m = separate(_raw_from_phasor(z), rows, cols, estimator="median", exclusion_px=5,
                 radius_px=16)
    assert np.abs(m.direct[0][inner] - 300.0).max() < 5.0  # the median is only near


def test_global_ratio_is_the_diagnosis_channel():
    rows, cols, img, _, _ = _lattice()
    z = (200 * img + 4.0 * np.exp(1j))[None].astype(complex)
    s = separate(_raw_from_phasor(z), rows, cols)
    assert np.allclose(s.global_ratio, 4.0 * np.exp(1j) / s.measured, rtol=1e-9)


def test_between_mask_and_pitch():
    m = between_spot_mask((20, 30), [10], [15], exclusion_px=4.0)
    yy, xx = np.mgrid[0:20, 0:30]
    assert np.array_equal(m, (yy - 10) ** 2 + (xx - 15) ** 2 > 16)
    assert spot_pitch_px([0, 0, 10], [0, 7, 0]) == pytest.approx(7.0)
    assert np.isnan(spot_pitch_px([3], [4]))


def test_nan_and_bad_input():
    rows, cols, img, _, _ = _lattice()
    raw = _raw_from_phasor((300 * img + 5.0)[None].astype(complex))
    raw[:, :, :40, :] = np.nan  # half the frame lost
    s = separate(raw, rows, cols)
    assert np.all(np.isnan(s.direct[:, rows < 40]))
    assert np.all(np.isfinite(s.direct[:, rows > 50]))
    with pytest.raises(InputError, match="raw"):
        phasor_image(np.zeros((2, 3, 4, 4)))
    with pytest.raises(InputError, match="estimator"):
        estimate_global(raw, rows, cols, estimator="mode")
    with pytest.raises(InputError, match="range"):
        estimate_global(raw, [500], [3], exclusion_px=2, radius_px=5)
    with pytest.raises(InputError, match="exclusion_px"):
        estimate_global(raw, [45], [60])  # one spot: no pitch to scale the radii


def test_ranges_from_phasors_inverts_the_forward_model():
    from scipy.constants import c

    from tofeval.camera import Intrinsics

    intr = Intrinsics(64, 48, 45.7, 45.8, 31.5, 23.5)
    u, v = np.array([10.2, 31.5, 50.0]), np.array([5.0, 23.5, 40.7])
    t = np.array([0.8, 2.5, 4.1])
    e = np.array([0.02, 0.0, 0.0])
    rays = intr.rays_at(u, v)
    path = np.linalg.norm(t[:, None] * rays - e, axis=1) + t
    f = np.array([100e6, 80e6])
    z = 50 * np.exp(1j * 2 * np.pi * f[:, None] * path[None] / c)
    got = ranges_from_phasors(z, u, v, intrinsics=intr, frequencies_hz=f, emitter_offset_m=e)
    assert np.allclose(got, t, atol=1e-9)


# ---- in the forward model ---------------------------------------------------------------------


def _spot_errors(cfg, scene, *, noise_seed=None, frames=1):
    """Range error at the spots before and after separation, minus the error the same spots
    have without multipath (noise-free): what is left is multipath (and noise)."""
    from tofeval.conditions import Conditions
    from tofeval.pipeline.phasor import amplitude_image
    from tofeval.pipeline.spots import select_spots
    from tofeval.sim.simulate import Simulator

    def without(names):
        return cfg.model_copy(update={"effects": cfg.effects.model_copy(update={
            "enabled": tuple(n for n in cfg.effects.enabled if n not in names)})})

    cond = Conditions(distance_m=1.0, integration_time_s=2e-4, scene="mesh")
    sim = Simulator(cfg)
    raw0 = Simulator(without(("noise",))).frame(cond, scene=scene).raw
    raw_d = Simulator(without(("noise", "multipath"))).frame(cond, scene=scene).raw
    amp = amplitude_image(raw0[0].astype(np.float32))
    pc = cfg.pipeline  # the pipeline's spot selection: its amplitude threshold makes validity
    sp = select_spots(amp, sigma_px=pc.gaussian_sigma_px, threshold_dn=pc.amplitude_threshold_dn,
                      window_px=5, subpixel="centroid", centroid_radius_px=2)
    rays = sim.intrinsics.rays_at(sp.u, sp.v)
    truth = scene.cast(np.zeros(3), rays).t
    kw = dict(intrinsics=sim.intrinsics, frequencies_hz=cfg.sensor.frequencies_hz,
              emitter_offset_m=np.asarray(cfg.light.emitter_offset_m))
    direct = ranges_from_phasors(separate(raw_d, sp.rows, sp.cols).measured, sp.u, sp.v, **kw)
    raws = [raw0] if noise_seed is None else [sim.frame(cond, scene=scene, seed=noise_seed + k).raw
                                              for k in range(frames)]
    before, after = [], []
    for raw in raws:
        s = separate(raw, sp.rows, sp.cols)
        before.append(ranges_from_phasors(s.measured, sp.u, sp.v, **kw) - direct)
        after.append(ranges_from_phasors(s.direct, sp.u, sp.v, **kw) - direct)
    assert np.nanmedian(np.abs(direct - truth)) < 1e-3  # (spot position vs ray: small)
    # a spot straddling a depth edge (floor/wall) mixes two direct depths: that is the
    # flying-pixel effect, not multipath, and no global-light estimate can undo it
    mixed = ~(np.abs(direct - truth) < 5e-3)
    b, a = np.array(before), np.array(after)
    b[:, mixed] = np.nan
    a[:, mixed] = np.nan
    return b, a


@pytest.mark.parametrize("scene_name", ["corner_scene", "floor_scene"])
def test_separation_halves_the_multipath_bias(scene_name, request):
    scene = request.getfixturevalue(scene_name)
    cfg = small_config("spots", width=80, height=60)
    b, a = _spot_errors(cfg, scene)
    mb, ma = np.nanmean(np.abs(b)), np.nanmean(np.abs(a))
    assert mb > 1e-4  # there is multipath to remove (0.2 - 2 mm here)
    assert ma <= 0.5 * mb


def test_multipath_free_plane_is_not_made_worse():
    # a plane (no multipath), noise on: the per-spot bias over 8 frames after separation stays
    # within twice the noise of that bias; the noise itself grows by less than 10 %
    from tofeval.sim.scene import Plane

    cfg = small_config("spots", effects=("noise", "parallax"), width=80, height=60)
    b, a = _spot_errors(cfg, Plane(1.0), noise_seed=10, frames=8)
    n = b.shape[0]
    bias_b, bias_a = b.mean(axis=0), a.mean(axis=0)
    sd_b, sd_a = b.std(axis=0, ddof=1), a.std(axis=0, ddof=1)
    floor = np.sqrt(np.mean((sd_b**2 + sd_a**2) / n))
    rms_b, rms_a = np.sqrt(np.mean(bias_b**2)), np.sqrt(np.mean(bias_a**2))
    assert rms_a - rms_b <= 2 * floor
    assert np.median(sd_a) <= 1.1 * np.median(sd_b)

"""The one-bounce multipath effect: radiometry by hand, oracle agreement, visibility, signatures."""

import math

import numpy as np
import pytest
from multipath_helpers import context_for, small_config
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.conditions import Conditions
from tofeval.effects import REGISTRY, build_effects
from tofeval.effects.multipath import (
    Multipath,
    Sources,
    _polygon_form_factor,
    flood_sources,
    indirect_reference,
    indirect_returns,
    sources_for,
    spot_sources,
    two_path_bias_m,
)
from tofeval.sim.forward import MULTIPATH
from tofeval.sim.scene import GroundTruth, Plane
from tofeval.sim.sensor import aggregate
from tofeval.sim.simulate import Simulator


def _kw(ctx, scene):
    return dict(scene=scene, etendue_m2sr=ctx.etendue_m2sr, electrons_per_w=ctx.electrons_per_w,
                reflectivity=0.8, frequencies_hz=ctx.frequencies_hz)


def test_registered():
    assert REGISTRY["multipath"] is Multipath
    (eff,) = build_effects(["multipath"], {"multipath": {"grid_step_px": 4}})
    assert eff.params.grid_step_px == 4


def test_flood_sources_carry_the_emitted_power():
    # A wide plane catches the whole field of illumination: the samples' power sums to eta P,
    # their solid angles (exact per grid cell) to the FoI's solid angle.
    cfg = small_config("flood")
    src = flood_sources(Plane(1.0), light_cfg=cfg.light, emitter_offset_m=np.zeros(3),
                        samples=(12, 16))
    fc = cfg.light.flood
    assert len(src) == 12 * 16
    assert src.power_w.sum() == pytest.approx(fc.efficiency * cfg.light.optical_power_w, rel=1e-12)
    # footprints tile the lit rectangle of the plane z = 1: tan(35 deg) x tan(27.5 deg) x 4
    lit = 4 * math.tan(math.radians(fc.fov_h_deg / 2)) * math.tan(math.radians(fc.fov_v_deg / 2))
    assert src.area_m2.sum() == pytest.approx(lit, rel=1e-9)


def test_spot_sources_power_and_footprint():
    cfg = small_config("spots")
    src = spot_sources(Plane(2.0), light_cfg=cfg.light, emitter_offset_m=np.zeros(3))
    sc = cfg.light.spots
    assert len(src) == sc.rows * sc.cols
    assert np.allclose(src.power_w, sc.doe_efficiency * cfg.light.optical_power_w / len(src))
    # centre spots: footprint 2 pi (sigma t)^2 / cos(incidence)
    t = src.path_m
    cos_inc = src.points[:, 2] / np.linalg.norm(src.points, axis=1)
    want = 2 * np.pi * math.radians(sc.divergence_deg) ** 2 * t**2 / cos_inc
    assert np.allclose(src.area_m2, want, rtol=1e-9)


def _square(h, a):
    return np.array([[[-a, -a, h], [a, -a, h], [a, a, h], [-a, a, h]]], dtype=np.float64)


@pytest.mark.parametrize(("h", "a"), [(1.0, 0.05), (0.1, 0.3), (0.01, 1.0)])
def test_polygon_form_factor_parallel_square(h, a):
    # differential area at the origin facing +z, a centred parallel square of half side a at
    # height h: F = (4/pi) A/sqrt(1+A^2) atan(A/sqrt(1+A^2)), A = a/h (Howell's catalogue)
    big_a = a / h
    want = 4 / np.pi * big_a / math.sqrt(1 + big_a**2) * math.atan(big_a / math.sqrt(1 + big_a**2))
    got = _polygon_form_factor(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), _square(h, a))
    assert got[0] == pytest.approx(want, rel=1e-10)


def test_polygon_form_factor_clips_the_horizon():
    # a square standing on the receiver's horizon, half above it: against a dense quadrature of
    # cos(theta_x) cos(theta_y) / (pi r^2) over the visible half
    quad = np.array([[[0.2, -0.1, -0.1], [0.2, 0.1, -0.1], [0.2, 0.1, 0.1], [0.2, -0.1, 0.1]]])
    n = np.array([[0.0, 0.0, 1.0]])  # horizon: z = 0 cuts the square in two
    got = _polygon_form_factor(np.zeros((1, 3)), n, quad)[0]
    m = 1200
    y, z = np.meshgrid((np.arange(m) + 0.5) / m * 0.2 - 0.1,
                       (np.arange(m // 2) + 0.5) / (m // 2) * 0.1)
    r2 = 0.2**2 + y**2 + z**2
    cos_x = z / np.sqrt(r2)
    cos_y = 0.2 / np.sqrt(r2)
    want = np.sum(cos_x * cos_y / (np.pi * r2)) * (0.2 / m) * (0.1 / (m // 2))
    assert got == pytest.approx(want, rel=1e-4)


def test_single_spot_radiometry_by_hand(floor_scene):
    # One spot on the wall lights the floor; every pixel on the floor gets
    # rho^2/pi * etendue * e_per_w * (Phi/pi) cos_y cos_x / (r^2 + a/pi), path |y-e| + |x-y| + |x|.
    cfg = small_config("spots")
    _sim, ctx = context_for(cfg, floor_scene)
    e = ctx.emitter_offset_m
    src = spot_sources(floor_scene, light_cfg=cfg.light, emitter_offset_m=e,
                       directions=np.array([[0.0, 0.0, 1.0]]))
    assert len(src) == 1 and src.points[0, 2] == pytest.approx(1.0, abs=1e-6)
    z, el = indirect_reference(ctx.truth, src, **_kw(ctx, floor_scene))
    x, n = ctx.truth.points, ctx.truth.normals
    y, ny = src.points[0], src.normals[0]
    d = y - x
    r2 = np.sum(d * d, axis=-1)
    r = np.sqrt(r2)
    cos_x = np.sum(n * d, axis=-1) / r
    cos_y = -(d @ ny) / r
    on = (cos_x > 0) & (cos_y > 0) & ctx.truth.valid
    want = np.where(on, 0.8**2 / np.pi * ctx.etendue_m2sr * ctx.electrons_per_w
                    * src.power_w[0] / np.pi * cos_x * cos_y / (r2 + src.area_m2[0] / np.pi), 0.0)
    # (the spot's own footprint is a near-field patch: pixels within 4 patch sizes of it use the
    # polygon form factor, which this hand formula does not; there are none on the floor here)
    assert on.sum() > 500
    assert np.allclose(el, want, rtol=1e-9, atol=0)
    path = src.path_m[0] + r + ctx.truth.radial_m
    phase = 2 * np.pi * ctx.frequencies_hz[:, None, None] * path / SPEED_OF_LIGHT
    assert np.allclose(z, want * np.exp(1j * phase), rtol=1e-9, atol=1e-12 * want.max())


def test_occluder_blocks_the_light():
    # two facing plates with a third plate between them: no light from one to the other
    import open3d as o3d

    from tofeval.sim.scene import Mesh

    def plate(zc, half):
        v = np.array([[-half, -half, zc], [half, -half, zc], [half, half, zc], [-half, half, zc]])
        return v

    def mesh_of(plates):
        verts, tris = [], []
        for p in plates:
            b = len(verts)
            verts.extend(p)
            tris += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(verts)),
                                      o3d.utility.Vector3iVector(np.array(tris, np.int32)))
        return Mesh(m)

    # receivers on z = 0 facing +z, sources on z = 1 facing -z
    xs = np.linspace(-0.2, 0.2, 5)
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx, gy, np.zeros_like(gx)], axis=-1)
    normals = np.broadcast_to([0.0, 0.0, 1.0], pts.shape).copy()
    truth = GroundTruth(np.ones(pts.shape[:-1]), pts, normals)
    sp = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    src = Sources(sp, np.tile([0.0, 0.0, -1.0], (2, 1)), np.ones(2),
                  np.tile(sp[:, None, :], (1, 4, 1)) + 1e-3 * np.array(
                      [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]), np.full(2, 4e-6),
                  np.ones(2), np.full((2, 2), -1))
    kw = dict(etendue_m2sr=np.ones(pts.shape[:-1]), electrons_per_w=1.0, reflectivity=1.0,
              frequencies_hz=[100e6])
    open_scene = mesh_of([plate(0.0, 1.0), plate(1.0, 1.0)])
    closed = mesh_of([plate(0.0, 1.0), plate(1.0, 1.0), plate(0.5, 2.0)])
    _, e_open = indirect_reference(truth, src, scene=open_scene, **kw)
    _, e_closed = indirect_reference(truth, src, scene=closed, **kw)
    _, e_novis = indirect_reference(truth, src, scene=closed, visibility=False, **kw)
    assert np.all(e_open > 0)
    assert np.all(e_closed == 0)
    assert np.allclose(e_novis, e_open)
    # and the fast path agrees
    ret, _ = indirect_returns(truth, src, scene=closed, grid_step_px=2, **kw)
    assert ret.electrons.sum() == 0 or len(ret) == 0


@pytest.mark.parametrize("kind", ["flood", "spots"])
def test_fast_path_matches_brute_force_in_a_corner(kind, corner_scene):
    # the oracle: noise-free, ray-cast multipath on the coarse grid with interpolation
    # and the source tree, against every sample at every pixel: within 2 % of the indirect
    # phasor at every pixel and both frequencies
    cfg = small_config(kind)
    _, ctx = context_for(cfg, corner_scene)
    src = sources_for(ctx, flood_samples=(24, 32))
    kw = _kw(ctx, corner_scene)
    z_ref, _ = indirect_reference(ctx.truth, src, **kw)
    ret, stats = indirect_returns(ctx.truth, src, grid_step_px=8, **kw)
    z = aggregate(ret, ctx.shape, ctx.frequencies_hz, [1]).harmonic[1]
    v = ctx.truth.valid & (np.abs(z_ref[0]) > 0)
    rel = np.abs(z - z_ref)[:, v] / np.abs(z_ref)[:, v]
    assert v.sum() > 0.9 * v.size
    assert rel.max() < 0.02
    assert np.linalg.norm((z - z_ref)[:, v]) / np.linalg.norm(z_ref[:, v]) < 0.01
    # and it did interpolate most pixels
    assert stats.n_interpolated_px > 0.5 * v.sum()
    assert np.all(ret.kind == MULTIPATH)


def _noise_free_errors(cfg, scene, distance_m=1.0):
    cond = Conditions(distance_m=distance_m, integration_time_s=3e-4, scene="mesh")
    with_mp = Simulator(cfg).signal(cond, scene=scene)[1]
    cfg0 = cfg.model_copy(update={"effects": cfg.effects.model_copy(update={
        "enabled": tuple(n for n in cfg.effects.enabled if n != "multipath"), "params": {}})})
    direct = Simulator(cfg0).signal(cond, scene=scene)[1]
    f = np.asarray(cfg.sensor.frequencies_hz)[:, None, None]
    z1, z0 = with_mp.harmonic[1], direct.harmonic[1]
    ok = np.abs(z0[0]) > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        err = SPEED_OF_LIGHT / (4 * np.pi * f) * np.angle(z1 / z0)
    return err, ok, with_mp, direct


def test_corner_bias_is_positive_and_differs_between_frequencies(corner_scene):
    cfg = small_config("flood")
    err, ok, _, _ = _noise_free_errors(cfg, corner_scene)
    e100, e80 = err[0][ok], err[1][ok]
    # concave geometry: every indirect path is longer than the direct one -> positive bias
    assert np.all(e100 > 0) and np.all(e80 > 0)
    assert 1e-3 < e100.mean() < 0.1
    # the indirect light's phase lag differs in the two frequencies' units: so does the bias
    assert np.mean(np.abs(e100 - e80)) > 1e-4


def test_plane_has_no_multipath():
    cfg = small_config("flood")
    cond = Conditions(distance_m=1.0, integration_time_s=3e-4)
    a = Simulator(cfg).signal(cond)[1]
    cfg0 = small_config("flood", effects=("parallax",))
    b = Simulator(cfg0).signal(cond)[1]
    assert np.array_equal(a.harmonic[1], b.harmonic[1])


def test_two_path_bias_is_exact():
    # a second return (a = 0.2, +1.0 m) on a plane: the phase error at each frequency is the
    # closed form atan2(a sin th, 1 + a cos th)
    params = {"multipath": {"model": "two_path", "relative_amplitude": 0.2, "extra_path_m": 1.0}}
    cfg = small_config("flood", effects=("parallax", "multipath"), params=params)
    cond = Conditions(distance_m=1.2, integration_time_s=3e-4)
    z1 = Simulator(cfg).signal(cond)[1].harmonic[1]
    z0 = Simulator(small_config("flood", effects=("parallax",))).signal(cond)[1].harmonic[1]
    ok = np.abs(z0[0]) > 0
    f = np.asarray(cfg.sensor.frequencies_hz)
    for k in range(2):
        got = SPEED_OF_LIGHT / (4 * np.pi * f[k]) * np.angle(z1[k][ok] / z0[k][ok])
        want = two_path_bias_m(f[k], relative_amplitude=0.2, extra_path_m=1.0)
        assert np.allclose(got, want, atol=1e-12)
    assert abs(two_path_bias_m(f[0], relative_amplitude=0.2, extra_path_m=1.0)
               - two_path_bias_m(f[1], relative_amplitude=0.2, extra_path_m=1.0)) > 1e-3


def test_indirect_light_takes_the_pixels_delay(corner_scene):
    # temperature drift delays every path of a pixel alike, the indirect ones too: the
    # multipath error does not change with temperature
    params = {"temperature_drift": {"k_t_m_per_c": 0.01}}
    cfg = small_config("flood", effects=("parallax", "temperature_drift", "multipath"),
                       params=params)
    sim = Simulator(cfg)
    z25 = sim.signal(Conditions(temperature_c=25.0, integration_time_s=3e-4, scene="m"),
                     scene=corner_scene)[1].harmonic[1]
    z45 = sim.signal(Conditions(temperature_c=45.0, integration_time_s=3e-4, scene="m"),
                     scene=corner_scene)[1].harmonic[1]
    f = np.asarray(cfg.sensor.frequencies_hz)[:, None, None]
    shift = np.angle(z45 / z25)
    want = 2 * np.pi * f * (2 * 0.01 * 20.0) / SPEED_OF_LIGHT
    ok = np.abs(z25) > 0
    assert np.allclose(np.angle(np.exp(1j * (shift - want)))[ok], 0.0, atol=1e-9)


def test_basis_columns_and_fit():
    # the signature is the forward model of the set's own scene: the ray-cast one-bounce ratio
    # rho of every point (indirect_re/_im), the albedo factor a free, bias c/(4 pi f) arg(1+a rho)
    import pandas as pd

    eff = Multipath()
    rng = np.random.default_rng(1)
    n = 400
    f = np.repeat([100e6, 80e6], n // 2)
    pts = pd.DataFrame({"frequency_hz": f, "ray_x": np.tile(rng.uniform(-0.5, 0.5, n // 2), 2),
                        "ray_y": np.tile(rng.uniform(-0.4, 0.4, n // 2), 2)})
    # planes only (no ray-cast light) and no global channel: nothing to test
    assert eff.basis(pts) is None and not eff.identifiable(pts)
    assert "scenes/" in eff.untestable_reason(pts)
    rho = 0.4 * rng.uniform(0, 1, n) * np.exp(1j * rng.uniform(-1.5, 1.5, n))
    pts["indirect_re"], pts["indirect_im"] = rho.real, rho.imag
    b = eff.basis(pts)
    assert b.shape == (n, 1) and eff.identifiable(pts)
    np.testing.assert_allclose(b[:, 0], SPEED_OF_LIGHT / (4 * np.pi * f) * rho.imag)
    a = 0.8
    want = SPEED_OF_LIGHT / (4 * np.pi * f) * np.angle(1 + a * rho)
    np.testing.assert_allclose(eff.predict(pts, [a]), want, rtol=1e-12)
    h = 1e-6
    num = (eff.predict(pts, [a + h]) - eff.predict(pts, [a - h])) / (2 * h)
    np.testing.assert_allclose(eff.basis_at(pts, [a])[:, 0], num, rtol=1e-6, atol=1e-12)
    assert eff.parameters_from_fit([a]) == {"albedo": a}
    # the spot-mode global channel adds the exact bias of a measured global phasor
    glob = 0.05 * np.exp(1j * rng.uniform(0, 2 * np.pi, n))
    spots = pts.drop(columns=["indirect_re", "indirect_im"])
    spots["global_re"], spots["global_im"] = glob.real, glob.imag
    b2 = eff.basis(spots)
    assert b2.shape == (n, 1)
    np.testing.assert_allclose(b2[:, 0], -SPEED_OF_LIGHT / (4 * np.pi * f) * np.angle(1 - glob))
    np.testing.assert_allclose(eff.predict(spots, [2.0]), 2.0 * b2[:, 0])

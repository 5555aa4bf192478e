"""Plain reference implementation of the simulator's hot path (the oracle of bench_simulator).

These are the straightforward forms the fast code in ``tofeval.sim.sensor``, ``tofeval.sim.light``,
``tofeval.effects.noise`` and ``tofeval.sim.simulate`` replaced: one ``bincount`` per harmonic,
frequency and real/imaginary part over all light paths; one complex image per harmonic for the
taps; the flood and spot radiometry recomputed for every frame; the noise drawn on whole float64
arrays. They follow the same physics and, for the noise, the same documented draw order (one
float32 standard normal per sample in raw order, then one Poisson draw per exact sample), so the
fast simulator must agree with them to floating-point rounding (noise-free parts) and sample by
sample (noisy frames; float32 arithmetic can move a value across a rounding boundary, by 1 DN).
"""

from __future__ import annotations

import numpy as np
from scipy.constants import c as SPEED_OF_LIGHT
from scipy.special import erf

from tofeval.effects.noise import Noise
from tofeval.effects.saturation import Saturation
from tofeval.sim.forward import PHASE_OFFSETS_RAD, Phasors, Returns, Taps


def flood_returns(*, light_cfg, truth, emitter_offset_m, reflectivity, etendue_m2sr,
                  electrons_per_w):
    """Direct returns of the flood illuminator, recomputed from the geometry."""
    fc = light_cfg.flood
    valid = truth.valid
    x = truth.points[valid]
    n = truth.normals[valid]
    v = x - emitter_offset_m
    r_e = np.linalg.norm(v, axis=1)
    u_e = v / r_e[:, None]
    half_h, half_v = np.radians(fc.fov_h_deg) / 2, np.radians(fc.fov_v_deg) / 2
    inside = (np.abs(np.arctan2(u_e[:, 0], u_e[:, 2])) <= half_h) & (
        np.abs(np.arctan2(u_e[:, 1], u_e[:, 2])) <= half_v) & (u_e[:, 2] > 0)
    intensity = fc.efficiency * light_cfg.optical_power_w / fc.solid_angle_sr
    cos_inc = np.clip(-np.einsum("ij,ij->i", n, u_e), 0.0, None)
    irradiance = np.where(inside, intensity * cos_inc / r_e**2, 0.0)
    power = reflectivity * irradiance / np.pi * etendue_m2sr[valid]
    pixel = np.flatnonzero(valid.ravel())
    path = r_e + truth.radial_m[valid]
    return Returns.direct(pixel, power * electrons_per_w, path)


def spot_returns(spots, *, intrinsics, electrons_per_w, max_radius_px=12,
                 emitter_offset_m=(0.0, 0.0, 0.0)):
    """Every visible spot's power over the pixels of its image (exact erf), from scratch."""
    w, h = intrinsics.width, intrinsics.height
    sel = np.flatnonzero(spots.visible & np.isfinite(spots.u) & (spots.power_w > 0))
    u0, v0, s, p = spots.u[sel], spots.v[sel], spots.sigma_px[sel], spots.power_w[sel]
    near = (u0 > -4 * s - 1) & (u0 < w + 4 * s) & (v0 > -4 * s - 1) & (v0 < h + 4 * s)
    sel, u0, v0, s, p = sel[near], u0[near], v0[near], s[near], p[near]
    if len(sel) == 0:
        return Returns.direct(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    radius = int(min(max_radius_px, np.ceil(4.0 * s.max()) + 1))
    off = np.arange(-radius, radius + 1)
    cu = np.rint(u0).astype(np.int64)
    cv = np.rint(v0).astype(np.int64)
    cols = cu[:, None] + off[None, :]
    rows = cv[:, None] + off[None, :]
    sq2 = np.sqrt(2.0) * s[:, None]
    wu = 0.5 * (erf((cols + 0.5 - u0[:, None]) / sq2) - erf((cols - 0.5 - u0[:, None]) / sq2))
    wv = 0.5 * (erf((rows + 0.5 - v0[:, None]) / sq2) - erf((rows - 0.5 - v0[:, None]) / sq2))
    weight = wv[:, :, None] * wu[:, None, :]
    inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    pix = rows[:, :, None] * w + cols[:, None, :]
    keep = inside & (weight > 0)
    electrons = (p[:, None, None] * weight)[keep] * electrons_per_w
    paths = _pixel_paths(spots, sel, u0, v0, s, rows, cols, intrinsics, emitter_offset_m)
    return Returns.direct(pix[keep], electrons, paths[keep])


def _pixel_paths(spots, sel, u0, v0, s, rows, cols, intrinsics, emitter_offset_m):
    """Each window pixel's path (docs/physics.md section 5.1), spot by spot: where the light
    lands on average in the pixel (the normal distribution's truncated mean), scaled by the
    footprint's share toward the centre; the path there from the exact paths at the nine pixel
    centres -2, 0, 2 about the spot (the tangent plane at the spot, the cached pixel rays),
    interpolated with the quadratic Lagrange polynomials of each axis, as the simulator
    documents."""
    from scipy.stats import norm

    w, h = intrinsics.width, intrinsics.height
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    k = rows.shape[1]
    out = np.empty((len(sel), k, k))
    for n, j in enumerate(sel):
        fw, x, nrm = spots.footprint_weight[j], spots.points[j], spots.normals[j]
        q = []
        for c0, cells in ((u0[n], cols[n]), (v0[n], rows[n])):
            a = (cells - 0.5 - c0) / s[n]
            b = (cells + 0.5 - c0) / s[n]
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = c0 + s[n] * (norm.pdf(a) - norm.pdf(b)) / (norm.cdf(b) - norm.cdf(a))
            mean = np.where(np.isfinite(mean), np.clip(mean, cells - 0.5, cells + 0.5),
                            np.clip(c0, cells - 0.5, cells + 0.5))
            q.append(c0 + fw * (mean - c0))
        cu = int(np.clip(round(u0[n]), min(2, w - 1), max(w - 3, 0)))
        cv = int(np.clip(round(v0[n]), min(2, h - 1), max(h - 3, 0)))
        node = np.empty((3, 3))
        good = True
        for ia, dr in enumerate((-2, 0, 2)):
            for ib, dc in enumerate((-2, 0, 2)):
                ray = intrinsics.pixel_rays[min(max(cv + dr, 0), h - 1),
                                            min(max(cu + dc, 0), w - 1)]
                t = float(nrm @ x) / float(nrm @ ray)
                good &= bool(np.isfinite(t) and t > 0 and abs(float(nrm @ ray)) > 1e-6)
                node[ia, ib] = np.linalg.norm(t * ray - e) + t
        if not good:
            out[n] = spots.path_m[j]
            continue

        def lagrange(t):
            t = np.asarray(t) / 2.0
            return np.stack([0.5 * t * (t - 1), 1 - t * t, 0.5 * t * (t + 1)], axis=-1)

        lu, lv = lagrange(q[0] - cu), lagrange(q[1] - cv)  # (k, 3)
        out[n] = lv @ node @ lu.T
    return out


def aggregate(returns, shape, frequencies_hz, orders) -> Phasors:
    """Per-pixel phasors: one bincount per harmonic, frequency and part over all paths."""
    h, w = shape
    npix = h * w
    f = np.asarray(frequencies_hz, dtype=np.float64)
    electrons = np.bincount(returns.pixel, weights=returns.electrons, minlength=npix)
    total = returns.path_m + returns.delay_m
    harmonic = {}
    for order in sorted(set(orders)):
        z = np.empty((len(f), h, w), dtype=np.complex128)
        for i, fi in enumerate(f):
            phi = (2.0 * np.pi * fi * order / SPEED_OF_LIGHT) * total
            re = np.bincount(returns.pixel, weights=returns.electrons * np.cos(phi), minlength=npix)
            im = np.bincount(returns.pixel, weights=returns.electrons * np.sin(phi), minlength=npix)
            z[i] = (re + 1j * im).reshape(h, w)
        harmonic[order] = z
    return Phasors(harmonic, electrons.reshape(h, w))


def expected_taps(phasors, offset_e, harmonics, demodulation_contrast) -> Taps:
    """Expected electrons per tap: one complex multiply per harmonic and phase offset."""
    first = next(iter(phasors.harmonic.values()))
    n_f = first.shape[0]
    mod = np.zeros((n_f, 4, *first.shape[1:]))
    for term in harmonics:
        z = phasors.harmonic[term.order]
        for f in range(n_f):  # a term may differ between frequencies (Harmonic.at)
            amplitude, phase_rad = term.at(f)
            rot = np.exp(1j * (phase_rad - term.order * PHASE_OFFSETS_RAD))
            mod[f] += amplitude * (z[f, None] * rot[:, None, None]).real
    mod *= demodulation_contrast / 2.0
    mean = (phasors.electrons + offset_e) / 2.0
    return Taps(mean + mod, mean - mod)


def signal(sim, conditions, *, rng=None):
    """The simulator's noise-free stage with the reference radiometry and sums.

    Returns ``(ctx, phasors, offset_e, harmonics)``; the effects' hooks run in the simulator's
    order (emitter, correlation, returns, common delay, phasors, background).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    cfg = sim.config
    ctx = sim.context(conditions, rng)
    refl = conditions.reflectivity
    if cfg.light.kind == "flood":
        returns = flood_returns(light_cfg=cfg.light, truth=ctx.truth,
                                emitter_offset_m=ctx.emitter_offset_m,
                                reflectivity=refl, etendue_m2sr=sim.etendue_m2sr,
                                electrons_per_w=ctx.electrons_per_w)
    else:
        from tofeval.sim.light import spot_truth

        spots = spot_truth(light_cfg=cfg.light, camera_cfg=cfg.camera, intrinsics=sim.intrinsics,
                           scene=ctx.scene, emitter_offset_m=ctx.emitter_offset_m,
                           reflectivity=refl,
                           directions=sim._spot_dirs)
        ctx.extras["spots"] = spots
        returns = spot_returns(spots, intrinsics=sim.intrinsics,
                               electrons_per_w=ctx.electrons_per_w,
                               emitter_offset_m=ctx.emitter_offset_m)
    for eff in sim.effects:
        returns = eff.returns(returns, ctx)
    common = SPEED_OF_LIGHT * conditions.delay_s  # delays common to every path, added to each
    for eff in sim.effects:
        common = eff.delay(common, ctx)
    returns = returns.with_delay(common)
    terms = sim.harmonics(ctx)
    phasors = aggregate(returns, sim.intrinsics.shape, ctx.frequencies_hz, [t.order for t in terms])
    for eff in sim.effects:
        phasors = eff.phasors(phasors, ctx)
    offset = np.full(sim.intrinsics.shape,
                     2.0 * cfg.sensor.dark_current_e_per_s * conditions.integration_time_s)
    for eff in sim.effects:
        offset = eff.background(offset, ctx)
    return ctx, phasors, offset, terms


def noisy(mean_e, rng, noise: Noise, sensor_cfg):
    """Shot and read noise of one tap array, plainly, in float64 from the same draws."""
    p = noise.params
    read = noise.read_e(sensor_cfg)
    m = np.maximum(np.asarray(mean_e, dtype=np.float64), 0.0)
    normal = rng.standard_normal(m.shape, dtype=np.float32).astype(np.float64)
    x = m + (np.sqrt(m + read**2) if p.shot else read) * normal
    lo, hi = noise.exact_interval(sensor_cfg)
    exact = (m > lo) & (m < hi)
    if exact.any():
        x[exact] = rng.poisson(m[exact]) + read * normal[exact]
    return x


def frame(sim, conditions, *, seed=0):
    """One raw frame ``(F, 4, H, W)`` (float64) by the reference path.

    Effects after the signal stage may be ``noise`` and ``saturation`` only (``single_tap`` or
    ``differential`` output).
    """
    rng = np.random.default_rng(seed)
    cfg = sim.config
    s = cfg.sensor
    _ctx, phasors, offset, terms = signal(sim, conditions, rng=rng)
    taps = expected_taps(phasors, offset, terms, s.demodulation_contrast)
    a, b = taps.a, taps.b
    full = None  # samples with a full tap (the saturation code, tofeval.sim.sensor)
    for eff in sim.effects:
        if isinstance(eff, Noise) and eff.active(s):
            a = noisy(a, rng, eff, s)
            if s.output == "differential":
                b = noisy(b, rng, eff, s)
        elif isinstance(eff, Saturation):
            full = (a >= s.full_well_e) | ((b >= s.full_well_e) & (s.output != "single_tap"))
            a, b = np.minimum(a, s.full_well_e), np.minimum(b, s.full_well_e)
    raw = a / s.adc_gain_e_per_dn if s.output == "single_tap" else (a - b) / s.adc_gain_e_per_dn
    for eff in sim.effects:
        if isinstance(eff, Noise) and eff.params.quantisation:
            raw = np.round(raw)
        elif isinstance(eff, Saturation):
            fs = s.adc_max_dn
            lo, hi = (0.0, fs) if s.output == "single_tap" else (-(fs + 1) / 2, (fs + 1) / 2 - 1)
            raw = np.clip(raw, lo, hi)
            sat = (raw >= hi) | ((raw <= lo) & (s.output != "single_tap"))
            if full is not None:
                sat |= full
            raw = np.where(sat, s.saturation_code_dn, raw)
    return raw

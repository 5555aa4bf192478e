"""Light sources and radiometry: flood illuminator and DOE spot projector at equal optical power.

Radiometry (docs/physics.md section 4). A Lambertian target of albedo rho under irradiance E has
radiance ``rho E / pi``; a pixel collects radiance times its etendue ``A_ap cos(theta) Omega_pix``
(A_ap the entrance pupil, theta the field angle, Omega_pix the pixel's solid angle: this is the
cos^4 law for a pinhole and stays right with distortion), times lens transmission and fill factor.
Electrons per sample = power * t_int * QE * lambda / (h c).

- Flood: radiant intensity ``eta P p(theta) / integral_FoI p dOmega`` inside the rectangular
  field of illumination (``p`` the emission profile, :func:`flood_profile`; uniform: ``eta P /
  Omega_FoI``); irradiance ``I cos(theta_inc) / r_e^2`` at distance r_e from the emitter.
- Spots: ``rows x cols`` grating orders at sine-spaced angles, each a Gaussian beam of angular
  sigma ``divergence`` carrying ``eta_doe P / N`` (with an envelope and a zero order:
  :func:`spot_powers_w`). The whole returned power of a spot,
  ``rho P_j cos(theta_out) A_ap cos(theta) / (pi r_c^2)``, is spread over its image:
  a Gaussian of sigma ``sqrt((div * r_e / r_c * f_px)^2 + psf^2)`` pixels (obliquity of the target
  neglected), integrated exactly over each pixel's square (erf). A pixel's path is that of the
  surface point its share of the light comes from (its own point through a sharp lens, the
  spot's centre when the lens blur dominates: :func:`spot_pixel_paths`), not the centre's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT
from scipy.constants import h as PLANCK
from scipy.special import erf

from tofeval.camera import Intrinsics, lagrange3, spot_light_origin
from tofeval.sim.forward import Returns


def electrons_per_watt(integration_time_s: float, quantum_efficiency: float,
                       wavelength_m: float) -> float:
    """Photo-electrons per W of light on a pixel over one integration time."""
    return integration_time_s * quantum_efficiency * wavelength_m / (PLANCK * SPEED_OF_LIGHT)


def pixel_solid_angle_sr(intrinsics: Intrinsics) -> NDArray[np.float64]:
    """Exact solid angle of each pixel's square, ``(H, W)``: the rays through its four corners
    span two spherical triangles (Van Oosterom and Strackee). Right with distortion too."""
    h, w = intrinsics.height, intrinsics.width
    v, u = np.mgrid[0 : h + 1, 0 : w + 1].astype(np.float64) - 0.5
    corners = intrinsics.rays_at(u.ravel(), v.ravel()).reshape(h + 1, w + 1, 3)
    a, b = corners[:-1, :-1], corners[:-1, 1:]
    c_, d = corners[1:, 1:], corners[1:, :-1]
    return _triangle_solid_angle(a, b, c_) + _triangle_solid_angle(a, c_, d)


def _triangle_solid_angle(a, b, c):
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1.0 + np.einsum("...i,...i->...", a, b) + np.einsum("...i,...i->...", b, c) \
        + np.einsum("...i,...i->...", c, a)
    return 2.0 * np.arctan2(num, den)


def pixel_etendue_m2sr(camera_cfg, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """``A_ap cos(theta) Omega_pix * transmission * fill_factor`` per pixel, ``(H, W)``."""
    cos_field = intrinsics.pixel_rays[..., 2]
    return (camera_cfg.aperture_area_m2 * cos_field * pixel_solid_angle_sr(intrinsics)
            * camera_cfg.lens_transmission * camera_cfg.fill_factor)


def flood_profile(flood_cfg, cos_theta) -> NDArray[np.float64]:
    """Relative radiant intensity of the flood at angle theta from the emitter axis (given as
    ``cos theta``): 1 (uniform), ``cos^-n theta`` (cos_power) or the table interpolated."""
    cos_theta = np.asarray(cos_theta, dtype=np.float64)
    if flood_cfg.profile == "uniform":
        return np.ones_like(cos_theta)
    if flood_cfg.profile == "cos_power":
        with np.errstate(divide="ignore"):
            return np.clip(cos_theta, 1e-12, 1.0) ** -float(flood_cfg.profile_cos_power)
    t = np.asarray(flood_cfg.profile_table, dtype=np.float64)
    theta = np.degrees(np.arccos(np.clip(cos_theta, -1.0, 1.0)))
    return np.interp(theta, t[:, 0], t[:, 1])


_PROFILE_INTEGRALS: dict = {}


def flood_profile_integral_sr(flood_cfg, n: int = 256) -> float:
    """``integral over the rectangular FoI of p dOmega`` (sr), by Gauss-Legendre quadrature in
    the tangents ``(a, b)`` of the two half angles (``dOmega = da db / (1 + a^2 + b^2)^1.5``);
    the exact solid angle for a uniform profile."""
    if flood_cfg.profile == "uniform":
        return flood_cfg.solid_angle_sr
    key = (flood_cfg, int(n))
    hit = _PROFILE_INTEGRALS.get(key)
    if hit is None:
        x, w = np.polynomial.legendre.leggauss(int(n))
        ta = np.tan(np.radians(flood_cfg.fov_h_deg) / 2)
        tb = np.tan(np.radians(flood_cfg.fov_v_deg) / 2)
        a, b = np.meshgrid(ta * x, tb * x)
        wt = np.outer(w, w) * ta * tb
        r2 = 1.0 + a * a + b * b
        hit = float(np.sum(wt * flood_profile(flood_cfg, 1.0 / np.sqrt(r2)) / r2**1.5))
        if len(_PROFILE_INTEGRALS) > 32:
            _PROFILE_INTEGRALS.clear()
        _PROFILE_INTEGRALS[key] = hit
    return hit


def flood_intensity_w_sr(light_cfg, cos_theta) -> NDArray[np.float64]:
    """Radiant intensity of the flood (W/sr) at ``cos theta`` from the emitter axis, inside
    the field: ``efficiency P p(theta) / integral p dOmega``."""
    fc = light_cfg.flood
    scale = fc.efficiency * light_cfg.optical_power_w / flood_profile_integral_sr(fc)
    return scale * flood_profile(fc, cos_theta)


def projector_directions(spots_cfg) -> NDArray[np.float64]:
    """The projector's beams: the lattice (:func:`spot_directions`), then the zero order on the
    axis when ``zero_order_fraction`` > 0."""
    dirs = spot_directions(spots_cfg)
    if spots_cfg.zero_order_fraction > 0:
        dirs = np.vstack([dirs, [[0.0, 0.0, 1.0]]])
    return dirs


def spot_powers_w(light_cfg, directions) -> NDArray[np.float64]:
    """Optical power of each beam of :func:`projector_directions` (W): the lattice shares
    ``eta_doe P (1 - f0)`` by its envelope ``cos^m(theta_j)`` (normalised to that total), the
    zero order (last) carries ``eta_doe P f0``."""
    sc = light_cfg.spots
    total = sc.doe_efficiency * light_cfg.optical_power_w
    dirs = np.asarray(directions, dtype=np.float64)
    f0 = float(sc.zero_order_fraction)
    n_lattice = len(dirs) - (1 if f0 > 0 else 0)
    if sc.envelope_cos_power > 0:
        env = np.clip(dirs[:n_lattice, 2], 0.0, 1.0) ** float(sc.envelope_cos_power)
        env = env / env.mean()
    else:
        env = np.ones(n_lattice)
    out = np.empty(len(dirs))
    out[:n_lattice] = total * (1.0 - f0) / n_lattice * env
    if f0 > 0:
        out[n_lattice:] = total * f0
    return out


def spot_directions(spots_cfg) -> NDArray[np.float64]:
    """Unit directions of the grating orders, ``(rows * cols, 3)``, row-major, centred on +z.

    Orders are equally spaced in direction sines (grating equation): ``sin(a_j) = j sin(pitch)``.
    """
    rows, cols = spots_cfg.rows, spots_cfg.cols
    sx = (np.arange(cols) - (cols - 1) / 2) * np.sin(np.radians(spots_cfg.pitch_x_deg))
    sy = (np.arange(rows) - (rows - 1) / 2) * np.sin(np.radians(spots_cfg.pitch_y_deg))
    gx, gy = np.meshgrid(sx, sy)
    gz2 = 1.0 - gx**2 - gy**2
    if np.any(gz2 <= 0):
        msg = "spot lattice reaches beyond 90 degrees: reduce rows/cols or pitch"
        raise ValueError(msg)
    return np.column_stack([gx.ravel(), gy.ravel(), np.sqrt(gz2).ravel()])


@dataclass(frozen=True)
class SpotTruth:
    """Where each spot of the lattice lands: ``points`` (N, 3) hit in the camera frame, its image
    ``u, v`` (N,), ``path_m`` (N,) emitter -> spot centre -> camera, ``sigma_px`` (N,) image size,
    ``visible`` (N,) hit something and seen by the camera, ``power_w`` (N,) at the aperture,
    ``normals`` (N, 3) of the surface at the hit, ``footprint_weight`` (N,) the share
    ``s_f^2 / s^2`` of the image's variance that is the footprint on the surface (the rest is
    the lens blur; :func:`tofeval.camera.spot_light_origin`)."""

    points: NDArray[np.float64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    path_m: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    visible: NDArray[np.bool_]
    power_w: NDArray[np.float64]
    normals: NDArray[np.float64]
    footprint_weight: NDArray[np.float64]

    def in_image(self, intrinsics: Intrinsics, margin_px: float = 0.0) -> NDArray[np.bool_]:
        w, h = intrinsics.width, intrinsics.height
        return (self.visible & (self.u >= margin_px) & (self.u <= w - 1 - margin_px)
                & (self.v >= margin_px) & (self.v <= h - 1 - margin_px))

    @property
    def radial_m(self) -> NDArray[np.float64]:
        return np.linalg.norm(self.points, axis=1)


def flood_returns(*, light_cfg, intrinsics: Intrinsics, truth, emitter_offset_m,
                  reflectivity: float, etendue_m2sr, electrons_per_w: float) -> Returns:
    """Direct returns of the flood illuminator: one path per pixel that sees the scene.

    The geometry (irradiance per unit albedo times etendue, path lengths) depends only on the
    ground truth, the emitter and the flood's optics; it is kept for the last few geometries, so
    a frame of a known geometry only scales it by albedo and integration time. ``pixel`` and
    ``path_m`` of the returns are that kept geometry, read-only (effects make new arrays).
    """
    pixel, q, path = _flood_geometry(light_cfg, truth, emitter_offset_m, etendue_m2sr)
    return Returns.direct(pixel, q * (reflectivity * electrons_per_w), path)


_FLOOD_CACHE: dict[tuple, tuple] = {}


def _flood_geometry(light_cfg, truth, emitter_offset_m, etendue_m2sr):
    """``(pixel, irradiance / pi * etendue, path)`` of the lit pixels, per unit albedo (cached)."""
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    fc = light_cfg.flood
    key = (id(truth), id(etendue_m2sr), e.tobytes(), fc, float(light_cfg.optical_power_w))
    hit = _FLOOD_CACHE.get(key)
    if hit is not None and hit[0] is truth and hit[1] is etendue_m2sr:
        return hit[2]
    valid = truth.valid.ravel()
    points = truth.points.reshape(-1, 3)
    normals = truth.normals.reshape(-1, 3)
    etendue = np.asarray(etendue_m2sr).reshape(-1)
    radial = truth.radial_m.reshape(-1)
    if valid.all():
        pixel = np.arange(len(valid))
    else:
        pixel = np.flatnonzero(valid)
        points, normals = points[pixel], normals[pixel]
        etendue, radial = etendue[pixel], radial[pixel]
    vx, vy, vz = (points[:, i] - e[i] for i in range(3))
    r_e = np.sqrt(vx * vx + vy * vy + vz * vz)
    ux, uy, uz = vx / r_e, vy / r_e, vz / r_e
    inside = _within_angle(ux, uz, np.radians(fc.fov_h_deg) / 2)
    inside &= _within_angle(uy, uz, np.radians(fc.fov_v_deg) / 2)
    inside &= uz > 0
    if fc.profile == "uniform":
        intensity = fc.efficiency * light_cfg.optical_power_w / fc.solid_angle_sr
    else:
        intensity = flood_intensity_w_sr(light_cfg, uz)
    cos_inc = normals[:, 0] * ux
    cos_inc += normals[:, 1] * uy
    cos_inc += normals[:, 2] * uz
    np.negative(cos_inc, out=cos_inc)
    np.clip(cos_inc, 0.0, None, out=cos_inc)
    irradiance = np.where(inside, intensity * cos_inc / r_e**2, 0.0)
    q = irradiance / np.pi * etendue
    path = r_e + radial
    for a in (pixel, q, path):
        a.setflags(write=False)
    if len(_FLOOD_CACHE) >= 4:
        _FLOOD_CACHE.clear()
    _FLOOD_CACHE[key] = (truth, etendue_m2sr, (pixel, q, path))
    return pixel, q, path


def _within_angle(across, along, half_rad: float):
    """``|atan2(across, along)| <= half_rad``, by a tangent comparison (atan2 only within 1e-12 of
    the edge, so the decisions are atan2's)."""
    if half_rad >= np.pi / 2:
        return np.abs(np.arctan2(across, along)) <= half_rad
    tan_h = np.tan(half_rad)
    a = np.abs(across)
    lim = tan_h * along  # along > 0 for every pixel that can be inside
    sure_in = (along > 0) & (a < lim * (1.0 - 1e-12))
    unsure = (along > 0) & ~sure_in & (a <= lim * (1.0 + 1e-12))
    if unsure.any():
        idx = np.flatnonzero(unsure)
        sure_in[idx] = np.abs(np.arctan2(across[idx], along[idx])) <= half_rad
    return sure_in


def spot_truth(*, light_cfg, camera_cfg, intrinsics: Intrinsics, scene, emitter_offset_m,
               reflectivity: float, directions=None) -> SpotTruth:
    """Cast every grating order from the emitter and follow its light back to the camera."""
    sc = light_cfg.spots
    dirs = projector_directions(sc) if directions is None else directions
    hits = scene.cast(np.broadcast_to(emitter_offset_m, dirs.shape), dirs)
    t_e = np.where(hits.hit, hits.t, np.nan)
    x = emitter_offset_m + t_e[:, None] * dirs
    r_c = np.linalg.norm(x, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        to_cam = -x / r_c[:, None]
    # Seen by the camera: nothing nearer along the camera ray to the spot.
    ok = np.isfinite(r_c) & (x[:, 2] > 0)
    visible = ok.copy()
    if ok.any():
        back = scene.cast(np.zeros(3), -to_cam[ok])
        visible[ok] = back.t >= r_c[ok] * (1 - 1e-6) - 1e-6
    u, v = intrinsics.project(np.where(visible[:, None], x, np.nan))
    cos_inc = np.clip(-np.einsum("ij,ij->i", hits.normal, dirs), 0.0, None)
    cos_out = np.clip(np.einsum("ij,ij->i", hits.normal, to_cam), 0.0, None)
    cos_field = np.where(visible, x[:, 2] / r_c, 0.0)
    p_j = spot_powers_w(light_cfg, dirs)
    with np.errstate(invalid="ignore"):
        # a beam deposits all its power whatever the incidence (the footprint grows instead);
        # a Lambertian spot then sends rho P_j cos(theta_out) / pi per steradian to the lens
        power = (reflectivity * p_j * (cos_inc > 0) / np.pi * cos_out * camera_cfg.aperture_area_m2
                 * cos_field / r_c**2 * camera_cfg.lens_transmission * camera_cfg.fill_factor)
    power = np.where(visible, power, 0.0)
    sigma_geo = np.radians(sc.divergence_deg) * t_e / r_c * intrinsics.fx
    sigma = np.sqrt(sigma_geo**2 + camera_cfg.psf_sigma_px**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        footprint = np.where(sigma > 0, sigma_geo**2 / sigma**2, 0.0)
    path = t_e + r_c
    return SpotTruth(x, u, v, path, np.where(visible, sigma, np.nan), visible, power,
                     np.asarray(hits.normal, dtype=np.float64), footprint)


def spot_returns(spots: SpotTruth, *, intrinsics: Intrinsics, electrons_per_w: float,
                 max_radius_px: int = 12, emitter_offset_m=(0.0, 0.0, 0.0)) -> Returns:
    """Render every visible spot's returned power over the pixels of its image (exact erf).

    Each pixel's path is that of the surface point its share of the light comes from
    (:func:`spot_pixel_paths`). The pixel weights depend only on where the spots land and how
    large they are; they are kept for the last geometries (``pixel`` of the returns is that kept
    array, read-only).
    """
    sel = np.flatnonzero(spots.visible & np.isfinite(spots.u) & (spots.power_w > 0))
    win = _spot_render(spots.u[sel], spots.v[sel], spots.sigma_px[sel], sel,
                       intrinsics.width, intrinsics.height, max_radius_px)
    if len(win.sel) == 0:
        return Returns.direct(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    electrons = np.repeat(spots.power_w[win.sel], win.counts) * win.weight
    electrons *= electrons_per_w
    paths = spot_pixel_paths(spots, win, intrinsics, emitter_offset_m)
    return Returns.direct(win.pixel, electrons, paths)


def spot_pixel_paths(spots: SpotTruth, win: _Windows, intrinsics: Intrinsics,
                     emitter_offset_m) -> NDArray[np.float64]:
    """The path (m) of the light each pixel of a spot's window collects.

    A pixel's share of a spot left the surface around the point imaged at
    :func:`tofeval.camera.spot_light_origin` (its own surface point for a sharp lens, the spot's
    centre for a point-like footprint): ``q = c + w (x_bar - c)`` on each axis. The path
    ``|y - e| + |y|`` of the point ``y`` seen at ``q`` on the surface's tangent plane at the
    spot's centre is computed exactly at a 3 x 3 stencil of pixel centres 2 px apart about the
    spot and interpolated biquadratically in ``q`` (the error grows as the cube of the offset:
    a few um within 4 px of the centre). A path that varies linearly over the light a pixel
    collects gives its phase exactly; the path's curvature across the light of one pixel is
    left out, and so is the spread of paths within a pixel (it lowers the amplitude, not the
    phase).
    """
    sel = win.sel
    n = len(sel)
    x = spots.points[sel]
    nrm = spots.normals[sel]
    fw = spots.footprint_weight[sel]
    u0, v0 = spots.u[sel], spots.v[sel]
    w, h = intrinsics.width, intrinsics.height
    # stencil: pixel centres (exact cached rays) about the nearest pixel, kept in the image
    nu = np.clip(np.rint(u0), min(2, w - 1), max(w - 3, 0)).astype(np.int64)
    nv = np.clip(np.rint(v0), min(2, h - 1), max(h - 3, 0)).astype(np.int64)
    off = np.array([-2, 0, 2])
    gu = np.clip(nu[:, None] + off, 0, w - 1)
    gv = np.clip(nv[:, None] + off, 0, h - 1)
    rays = intrinsics.pixel_rays[gv[:, :, None], gu[:, None, :]]  # (n, 3 rows, 3 cols, 3)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    nx = (nrm * x).sum(axis=1)
    nr = (rays * nrm[:, None, None, :]).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = nx[:, None, None] / nr
    ok = (np.isfinite(t) & (t > 0) & (np.abs(nr) > 1e-6)).all(axis=(1, 2))
    t = np.where(ok[:, None, None], t, 0.0)
    y = t[..., None] * rays
    node_path = np.linalg.norm(y - e, axis=-1) + t  # (n, 3, 3)
    # each window column's (row's) image position q, relative to the stencil's centre
    tu = (u0 - nu)[:, None] + fw[:, None] * win.landed_u  # (n, k)
    tv = (v0 - nv)[:, None] + fw[:, None] * win.landed_v
    lu, lv = lagrange3(tu / 2.0), lagrange3(tv / 2.0)  # (n, k, 3)
    window = np.matmul(lv, np.matmul(node_path, lu.transpose(0, 2, 1))).reshape(n, -1)
    window = np.where(ok[:, None], window, spots.path_m[sel][:, None])
    flat = window.reshape(-1)
    return flat if win.kept is None else flat[win.kept]


@dataclass(frozen=True)
class _Windows:
    """The pixels of the spots' images: ``sel`` (the spots drawn), ``counts`` (pixels per spot),
    ``pixel`` and ``weight`` (flat, spot by spot), ``landed_u`` / ``landed_v`` ``(n, k)``: on
    each window column (row), where the light lands on average within the pixel, relative to
    the spot's centre (``x_bar - c`` of :func:`tofeval.camera.spot_light_origin`, w = 1);
    ``kept``: the entries of the full ``n x k x k`` windows that lie in the image (None: all)."""

    sel: NDArray[np.intp]
    counts: NDArray[np.intp]
    pixel: NDArray[np.int64]
    weight: NDArray[np.float64]
    landed_u: NDArray[np.float64]
    landed_v: NDArray[np.float64]
    kept: NDArray[np.intp] | None


_SPOT_CACHE: dict[tuple, _Windows] = {}


def _spot_render(u0, v0, s, sel, w: int, h: int, max_radius_px: int) -> _Windows:
    """The windows of the spots in ``sel`` near the image (cached)."""
    key = (u0.tobytes(), v0.tobytes(), s.tobytes(), sel.tobytes(), w, h, int(max_radius_px))
    hit = _SPOT_CACHE.get(key)
    if hit is not None:
        return hit
    near = (u0 > -4 * s - 1) & (u0 < w + 4 * s) & (v0 > -4 * s - 1) & (v0 < h + 4 * s)
    sel, u0, v0, s = sel[near], u0[near], v0[near], s[near]
    if len(sel) == 0:
        z = np.zeros((0, 0))
        return _Windows(sel, np.zeros(0, np.intp), np.zeros(0, np.int64), np.zeros(0), z, z, None)
    radius = int(min(max_radius_px, np.ceil(4.0 * s.max()) + 1))
    off = np.arange(-radius, radius + 1)
    k = len(off)
    cu = np.rint(u0).astype(np.int64)
    cv = np.rint(v0).astype(np.int64)
    cols = cu[:, None] + off[None, :]  # (n, k)
    rows = cv[:, None] + off[None, :]
    sq2 = np.sqrt(2.0) * s[:, None]
    wu = 0.5 * (erf((cols + 0.5 - u0[:, None]) / sq2) - erf((cols - 0.5 - u0[:, None]) / sq2))
    wv = 0.5 * (erf((rows + 0.5 - v0[:, None]) / sq2) - erf((rows - 0.5 - v0[:, None]) / sq2))
    landed_u = spot_light_origin(u0[:, None], cols, s[:, None], 1.0) - u0[:, None]
    landed_v = spot_light_origin(v0[:, None], rows, s[:, None], 1.0) - v0[:, None]
    # a weight wv * wu is > 0 exactly when both are (nonzero erf differences are >= 1e-17)
    keep_r = (rows >= 0) & (rows < h) & (wv > 0)
    keep_c = (cols >= 0) & (cols < w) & (wu > 0)
    weight = (wv[:, :, None] * wu[:, None, :]).reshape(-1)
    pixel = (rows[:, :, None] * w + cols[:, None, :]).reshape(-1)
    kept = None
    if keep_r.all() and keep_c.all():
        counts = np.full(len(sel), k * k, dtype=np.intp)
    else:
        keep = (keep_r[:, :, None] & keep_c[:, None, :]).reshape(len(sel), -1)
        counts = keep.sum(axis=1)
        kept = np.flatnonzero(keep)
        weight, pixel = weight[kept], pixel[kept]
    for a in (sel, counts, pixel, weight, landed_u, landed_v, kept):
        if a is not None:
            a.setflags(write=False)
    if len(_SPOT_CACHE) >= 2:
        _SPOT_CACHE.clear()
    win = _Windows(sel, counts, pixel, weight, landed_u, landed_v, kept)
    _SPOT_CACHE[key] = win
    return win

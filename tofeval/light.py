"""Light sources and radiometry: flood illuminator and DOE spot projector at equal optical power.

Radiometry (physics.md section 4). A Lambertian target of albedo rho under irradiance E has
radiance ``rho E / pi``; a pixel collects radiance times its etendue ``A_ap cos(theta) Omega_pix``
(A_ap the entrance pupil, theta the field angle, Omega_pix the pixel's solid angle: this is the
cos^4 law for a pinhole and stays right with distortion), times lens transmission and fill factor.
Electrons per sample = power * t_int * QE * lambda / (h c).

- Flood: radiant intensity ``eta P / Omega_FoI`` inside the rectangular field of illumination;
  irradiance ``I cos(theta_inc) / r_e^2`` at distance r_e from the emitter.
- Spots: ``rows x cols`` grating orders at sine-spaced angles, each a Gaussian beam of angular
  sigma ``divergence`` carrying ``eta_doe P / N``. The whole returned power of a spot,
  ``rho P_j cos(theta_inc) cos(theta_out) A_ap cos(theta) / (pi r_c^2)``, is spread over its image:
  a Gaussian of sigma ``sqrt((div * r_e / r_c * f_px)^2 + psf^2)`` pixels (obliquity of the target
  neglected), integrated exactly over each pixel's square (erf).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT
from scipy.constants import h as PLANCK
from scipy.special import erf

from tofeval.camera import Intrinsics
from tofeval.forward import Returns


def electrons_per_watt(integration_time_s: float, quantum_efficiency: float, wavelength_m: float) -> float:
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
    ``u, v`` (N,), ``path_m`` (N,) emitter -> spot -> camera, ``sigma_px`` (N,) image size,
    ``visible`` (N,) hit something and seen by the camera, ``power_w`` (N,) at the aperture."""

    points: NDArray[np.float64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    path_m: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    visible: NDArray[np.bool_]
    power_w: NDArray[np.float64]

    def in_image(self, intrinsics: Intrinsics, margin_px: float = 0.0) -> NDArray[np.bool_]:
        w, h = intrinsics.width, intrinsics.height
        return (self.visible & (self.u >= margin_px) & (self.u <= w - 1 - margin_px)
                & (self.v >= margin_px) & (self.v <= h - 1 - margin_px))

    @property
    def radial_m(self) -> NDArray[np.float64]:
        return np.linalg.norm(self.points, axis=1)


def flood_returns(*, light_cfg, intrinsics: Intrinsics, truth, emitter_m, reflectivity: float,
                  etendue_m2sr, electrons_per_w: float) -> Returns:
    """Direct returns of the flood illuminator: one path per pixel that sees the scene."""
    fc = light_cfg.flood
    valid = truth.valid
    x = truth.points[valid]
    n = truth.normals[valid]
    v = x - emitter_m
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


def spot_truth(*, light_cfg, camera_cfg, intrinsics: Intrinsics, scene, emitter_m,
               reflectivity: float, directions=None) -> SpotTruth:
    """Cast every grating order from the emitter and follow its light back to the camera."""
    sc = light_cfg.spots
    dirs = spot_directions(sc) if directions is None else directions
    n_spots = len(dirs)
    hits = scene.cast(np.broadcast_to(emitter_m, dirs.shape), dirs)
    t_e = np.where(hits.hit, hits.t, np.nan)
    x = emitter_m + t_e[:, None] * dirs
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
    p_j = sc.doe_efficiency * light_cfg.optical_power_w / n_spots
    with np.errstate(invalid="ignore"):
        power = (reflectivity * p_j * cos_inc / np.pi * cos_out * camera_cfg.aperture_area_m2
                 * cos_field / r_c**2 * camera_cfg.lens_transmission * camera_cfg.fill_factor)
    power = np.where(visible, power, 0.0)
    sigma_geo = np.radians(sc.divergence_deg) * t_e / r_c * intrinsics.fx
    sigma = np.sqrt(sigma_geo**2 + camera_cfg.psf_sigma_px**2)
    path = t_e + r_c
    return SpotTruth(x, u, v, path, np.where(visible, sigma, np.nan), visible, power)


def spot_returns(spots: SpotTruth, *, intrinsics: Intrinsics, electrons_per_w: float,
                 max_radius_px: int = 12) -> Returns:
    """Render every visible spot's returned power over the pixels of its image (exact erf)."""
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
    cols = cu[:, None] + off[None, :]  # (n, k)
    rows = cv[:, None] + off[None, :]
    sq2 = np.sqrt(2.0) * s[:, None]
    wu = 0.5 * (erf((cols + 0.5 - u0[:, None]) / sq2) - erf((cols - 0.5 - u0[:, None]) / sq2))
    wv = 0.5 * (erf((rows + 0.5 - v0[:, None]) / sq2) - erf((rows - 0.5 - v0[:, None]) / sq2))
    weight = wv[:, :, None] * wu[:, None, :]  # (n, k, k)
    inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    pix = rows[:, :, None] * w + cols[:, None, :]
    keep = inside & (weight > 0)
    n_idx = np.broadcast_to(np.arange(len(sel))[:, None, None], keep.shape)[keep]
    electrons = (p[:, None, None] * weight)[keep] * electrons_per_w
    return Returns.direct(pix[keep], electrons, spots.path_m[sel][n_idx])

"""Second, independent first-principles measurement-set generator for a phase (AMCW) ToF camera.

This module is an INDEPENDENT reference: it was written from first principles using only
``/work/shared/docs/physics.md`` (physics, conventions and errata, read in full),
``docs/measurement-format.md`` (the measurement-set contract ``tofeval.measurements/1``, written
exactly as it says) and the command line's ``--help`` texts and ``tofeval dump-config`` (effect
names). No source code of the toolkit (``tofeval/``, ``fusion/``, ``metrics/``, ``experiments/``,
``tests/`` outside ``tests/references/``) was read while writing it, and it imports nothing from
the toolkit (numpy, OpenCV and the standard library only). Its camera is deliberately NOT the
toolkit's default: 160 x 120 px, its own intrinsics and OpenCV lens distortion, an emitter offset
in x and y, its own ADC (gain, black level, 14 bits, full well) and THREE modulation frequencies.

Conventions (SI unless a name says otherwise)
---------------------------------------------
* Camera frame: x right (column u grows), y down (row v grows), z along the optical axis. Pixel
  centres at integer (u, v) (OpenCV); images indexed ``[row, col]``. The ray of a pixel is
  ``cv2.undistortPoints`` of its centre (criteria: iterated to 1e-14) -> ``(x, y, 1)``
  normalised.
* Plane scene (``scene = plane``): ``{X : z = distance_m}`` (no tilt is used by this generator).
* Mesh scene (``scene = scenes/<name>.ply``): an ASCII PLY triangle mesh in camera coordinates
  (m): a floor ``y = +floor_height_m`` (below the camera, y is down) from ``z = floor_z0_m`` to the
  wall, and a wall ``z = wall_distance_m``; both Lambertian with albedo ``reflectivity`` (the
  format has one albedo column; both surfaces use it).
* Measured "distance" ``d`` (m) = half the light path + electronic delays:
  ``d = (|X - e| + |X|) / 2 + delay_m``, phase ``phi = 4 pi f d / c`` (rad) (physics.md sec. 2,
  bistatic path with the emitter at ``e``).
* Samples: ``S_k = B + A * corr(phi - theta_k)``, ``theta_k = 0, 90, 180, 270 deg`` stored in that
  order on axis 1 of ``raw`` (the format's default, no ``tap_phases_deg`` key). ``corr`` is the
  normalised correlation waveform, ``cos`` when wobble is off.

Radiometry
----------
* Flood: the emitter radiates ``I0 = eta_flood * P / Omega_FoI`` (W/sr) uniformly inside a
  rectangular field of illumination (half-angles a = ``foi_half_x_deg``, b = ``foi_half_y_deg``
  of the angles atan(x/z), atan(y/z)), ``Omega_FoI = 4 asin(sin(a) sin(b))`` (sr), with a soft
  edge: ``I = I0 * s(ang_x - a) s(ang_y - b)``, ``s(t) = (1 - tanh(t / foi_edge_deg)) / 2``.
  Irradiance ``E = I0 cos(theta_i) / |X - e|^2`` (W/m^2).
* Spots (DOE lattice): ``rows x cols`` Gaussian beams on a lattice of direction sines with pitch
  ``spot_pitch_sin``; each beam carries ``eta_doe * P / N`` (W) with the radiant intensity
  ``I_j(psi) = P_j / (2 pi sigma_b^2) exp(-psi^2 / (2 sigma_b^2))`` (W/sr), ``psi`` (rad) the
  angle from the beam axis (small-angle). A pixel integrates over its area: its irradiance is
  the mean over 3 x 3 sub-pixel points and its phasor the irradiance-weighted mean of the
  sub-points' phasors (their own path lengths).
* Lambertian radiance ``L = rho E / pi`` (W/m^2/sr). Camera equation: pixel irradiance
  ``E_pix = pi L / (4 N^2) cos^4(alpha)``; pixel power ``P_pix = E_pix p^2 eta_rx`` (W);
  photo-electron rate ``R = P_pix QE lambda / (h c)`` (e-/s).
* Ambient ``ambient_w_m2`` on the target goes the same way and adds unmodulated electrons.
* Per raw sample of exposure ``t_int`` (``integration_time_us``): ``Ne = R t_int`` electrons,
  the sample's tap collects half: ``B = (Ne_sig + Ne_amb) / 2 + dark_e_per_s t_int`` and
  ``A = C_d Ne_sig / 2`` (electrons), C_d the demodulation contrast.

Noise and ADC
-------------
``S_k`` (e-) ~ Poisson(B + A corr(.)) + Normal(0, read_noise_e), clipped at ``full_well_e``;
``DN = rint(S / gain_e_per_dn + black_level_dn)`` clipped to ``[0, 2^bits - 1]``;
``full_scale_dn = 2^bits - 1`` in camera.json. Predicted phase noise (physics.md sec. 3):
``sigma_phi = sqrt(v) / (sqrt(2) A_dn)``, ``v = (B + read^2) / g^2 + 1/12`` (DN^2);
``sigma_d = c / (4 pi f) sigma_phi`` (m).

Effects this generator can hide (each adds a delay in metres to ``d`` unless said otherwise)
--------------------------------------------------------------------------------------------
* ``temperature_drift``: ``k_t_m_per_c * (T - t_ref_c)`` (physics.md sec. 6), global.
* ``wobble``: a non-sinusoidal drive: ``corr(psi) = [cos psi + a3 cos(3 psi + p3) +
  a5 cos(5 psi + p5)] / 1`` (a_n dimensionless, p_n rad). With four samples the 3rd and 5th
  harmonics alias onto the fundamental: the measured phasor is
  ``I + iQ = 2A [e^{i phi} + a3 e^{-i(3 phi + p3)} + a5 e^{i(5 phi + p5)}]``, so the phase error
  ``arg(1 + a3 e^{-i(4 phi + p3)} + a5 e^{i(4 phi + p5)})`` is periodic with period ``d_amb / 4``.
* ``intensity_bias``: ``k_i_m_per_decade * log10(A_dn / a_ref_dn)``, ``A_dn`` the pixel's
  noise-free fundamental amplitude (DN); the same at every frequency.
* ``integration_time_offset``: ``k_tint_m_per_ms * (t_int_ms - tint_ref_ms)``.
* ``fppn``: a fixed per-pixel DELAY map (m, the same metres at every frequency):
  ``row[v] + col[u] + (g0 + gx (u - cx) + gy (v - cy)) + pixel[v, u]``: row-driver term
  (Gaussian, sigma ``fppn_row_m``), column-readout term (``fppn_col_m``), a smooth clock-tree
  gradient (a plane: ``fppn_grad_x_m_per_px``, ``fppn_grad_y_m_per_px``, ``g0`` set so the map
  has zero mean) and independent per-pixel noise (``fppn_pixel_m``). The row and column terms
  are drawn, then made zero-mean and free of a linear trend, so the three parts are separable.
  Fixed by ``fppn_seed`` for the camera.
* ``multipath``: mesh scene only: the complex phasor sum of the direct return and the one-bounce
  light ``emitter -> Y (other surface) -> X (seen surface) -> pixel``, by direct numeric
  integration over the other surface (midpoint rule in sinh-mapped coordinates centred on the
  foot of X, see ``one_bounce_irradiance``):
  ``E_ind(X) = sum_Y rho L_Y cos(t_Y) cos(t_X) / |X - Y|^2 dA_Y exp(-i 2 pi f (|Y - e| +
  |X - Y|) / c)``, ``L_Y = rho E_dir(Y) / pi``; the pixel's phasor is
  ``rho / pi [E_dir(X) exp(-i 2 pi f (|X - e| + |X|) / c) + E_ind(X) exp(-i 2 pi f |X| / c)]``
  times the camera factor. Floor -> floor and wall -> wall bounces are zero (planes); the two
  planes form a concave corner, so every point of one sees the whole other (no occlusion).
  The multipath-free reference of the same scene is the direct term alone.
* ``material`` (hidden name ``material``): a subsurface delay per material label
  (``material_delays_m``, m), written in the ``material`` column.
* ``laser_current`` (UNCATALOGUED: no catalog effect models it): ``k_laser_m_per_ma *
  (laser_current_ma - laser_ref_ma)``; the current is a bench column drawn per condition.

Extra logged columns a bench writes (undocumented by the format, kept as conditions by readers):
``timestamp_s`` (per condition by default, so that repeats stay repeats; ``timestamp_per_frame``
gives every frame its own time), ``laser_current_ma`` (uniform 260-340 mA per condition),
``humidity_pct`` (40, 45 or 50 % per condition), ``operator`` (text, random per condition).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

C_M_PER_S = 299_792_458.0
H_J_S = 6.626_070_15e-34
TAPS_RAD = np.deg2rad([0.0, 90.0, 180.0, 270.0])


@dataclass(frozen=True)
class Camera2:
    """The second camera: optics, illumination, sensor and ADC (units in the names)."""

    width: int = 160
    height: int = 120
    fx: float = 118.4  # px
    fy: float = 118.9  # px
    cx: float = 79.2  # px
    cy: float = 60.7  # px
    distortion: tuple = (-0.18, 0.05, 0.0012, -0.0009, -0.008)  # OpenCV k1 k2 p1 p2 k3
    emitter_offset_m: tuple = (0.015, -0.008, 0.0)
    optical_power_w: float = 0.8
    wavelength_m: float = 940e-9
    flood_efficiency: float = 0.9
    foi_half_x_deg: float = 42.0
    foi_half_y_deg: float = 34.0
    foi_edge_deg: float = 1.5  # the diffuser's soft edge (tanh roll-off width)
    spot_rows: int = 17
    spot_cols: int = 23
    spot_pitch_sin: float = 0.05  # lattice pitch in direction sines (~2.9 deg, ~6 px)
    spot_sigma_rad: float = 0.009  # Gaussian beam sigma (~0.52 deg, image sigma ~1.1 px)
    doe_efficiency: float = 0.8
    pixel_pitch_m: float = 15e-6
    f_number: float = 1.2
    rx_efficiency: float = 0.85  # lens + filter transmission x fill factor
    quantum_efficiency: float = 0.35
    demodulation_contrast: float = 0.8
    dark_e_per_s: float = 2.0e4
    read_noise_e: float = 12.0
    gain_e_per_dn: float = 6.5
    black_level_dn: float = 64.0
    adc_bits: int = 14
    full_well_e: float = 95_000.0

    @property
    def full_scale_dn(self) -> int:
        return 2 ** self.adc_bits - 1

    @property
    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Effects2:
    """Parameters of every effect this generator can hide (used only when hidden)."""

    k_t_m_per_c: float = 0.004
    t_ref_c: float = 25.0
    wobble_a3: float = 0.035
    wobble_p3_rad: float = 0.3
    wobble_a5: float = 0.012
    wobble_p5_rad: float = -0.5
    k_i_m_per_decade: float = 0.012
    a_ref_dn: float = 200.0
    k_tint_m_per_ms: float = 0.015
    tint_ref_ms: float = 0.4
    fppn_row_m: float = 0.006
    fppn_col_m: float = 0.005
    fppn_grad_x_m_per_px: float = 1.0e-4  # 16 mm across the 160 columns
    fppn_grad_y_m_per_px: float = -0.8e-4
    fppn_pixel_m: float = 0.003
    fppn_seed: int = 4242
    material_delays_m: tuple = (("matte_paper", 0.0), ("pvc_foam", 0.008), ("wax", 0.018))
    k_laser_m_per_ma: float = 1.5e-4  # 0.15 mm per mA
    laser_ref_ma: float = 300.0
    mp_grid: tuple = (16, 16)  # one-bounce quadrature nodes per point (along x, from the corner)


HIDEABLE = ("temperature_drift", "wobble", "intensity_bias", "integration_time_offset", "fppn",
            "multipath", "material", "laser_current")


# ----------------------------------------------------------------------------------- geometry


def pixel_rays(cam: Camera2, sub: int = 1) -> np.ndarray:
    """Unit rays (H, W, sub*sub, 3) of sub x sub points inside every pixel (sub=1: the centre)."""
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    ou, ov = np.meshgrid(offs, offs)
    uu = (u[..., None] + ou.ravel()).ravel()
    vv = (v[..., None] + ov.ravel()).ravel()
    pts = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    xy = cv2.undistortPoints(pts, cam.camera_matrix, np.asarray(cam.distortion, float),
                             None, None, None, crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(cam.height, cam.width, sub * sub, 3)


def foi_solid_angle_sr(cam: Camera2) -> float:
    """Solid angle (sr) of the rectangular field of illumination |tan x| <= tx, |tan y| <= ty."""
    a, b = math.radians(cam.foi_half_x_deg), math.radians(cam.foi_half_y_deg)
    return 4.0 * math.asin(math.sin(a) * math.sin(b))


def flood_irradiance_w_m2(cam: Camera2, x_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Direct flood irradiance (W/m^2) at points x_m (..., 3) of a surface with unit normal."""
    e = np.asarray(cam.emitter_offset_m, float)
    xe = x_m - e
    le = np.linalg.norm(xe, axis=-1)
    i0 = cam.flood_efficiency * cam.optical_power_w / foi_solid_angle_sr(cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        ang_x = np.degrees(np.arctan2(np.abs(xe[..., 0]), xe[..., 2]))
        ang_y = np.degrees(np.arctan2(np.abs(xe[..., 1]), xe[..., 2]))
        edge = cam.foi_edge_deg
        inside = (0.25 * (1 - np.tanh((ang_x - cam.foi_half_x_deg) / edge))
                  * (1 - np.tanh((ang_y - cam.foi_half_y_deg) / edge)))
        cos_i = np.abs(xe @ normal) / le
        return np.where(xe[..., 2] > 0, i0 * inside * cos_i / le**2, 0.0)


def spot_irradiance_w_m2(cam: Camera2, x_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Irradiance (W/m^2) of the DOE lattice of Gaussian beams at points x_m (..., 3)."""
    e = np.asarray(cam.emitter_offset_m, float)
    xe = x_m - e
    le = np.linalg.norm(xe, axis=-1)
    w = xe / le[..., None]
    n_spots = cam.spot_rows * cam.spot_cols
    p_j = cam.doe_efficiency * cam.optical_power_w / n_spots
    peak = p_j / (2 * math.pi * cam.spot_sigma_rad**2)  # W/sr on the beam axis
    jc = np.rint(w[..., 0] / cam.spot_pitch_sin)
    jr = np.rint(w[..., 1] / cam.spot_pitch_sin)
    hc, hr = (cam.spot_cols - 1) / 2, (cam.spot_rows - 1) / 2
    intensity = np.zeros(le.shape)
    for dc, dr in itertools.product((-1, 0, 1), repeat=2):
        c_, r_ = jc + dc, jr + dr
        ok = (np.abs(c_) <= hc) & (np.abs(r_) <= hr)
        sx, sy = c_ * cam.spot_pitch_sin, r_ * cam.spot_pitch_sin
        d = np.stack([sx, sy, np.sqrt(np.maximum(1 - sx**2 - sy**2, 0))], -1)
        psi = np.linalg.norm(w - d, axis=-1)  # chord ~ angle (small)
        intensity += np.where(ok, peak * np.exp(-0.5 * (psi / cam.spot_sigma_rad) ** 2), 0.0)
    cos_i = np.abs(xe @ normal) / le
    return intensity * cos_i / le**2


def electrons_per_s_per_w_m2_sr(cam: Camera2, cos_alpha: np.ndarray) -> np.ndarray:
    """Photo-electron rate (e-/s) of a pixel per unit scene radiance (W/m^2/sr)."""
    photon_j = H_J_S * C_M_PER_S / cam.wavelength_m
    return (math.pi / (4 * cam.f_number**2) * cos_alpha**4 * cam.pixel_pitch_m**2
            * cam.rx_efficiency * cam.quantum_efficiency / photon_j)


# ----------------------------------------------------------------------------------- effects


def correlation(psi_rad: np.ndarray, a3: float = 0.0, p3_rad: float = 0.0, a5: float = 0.0,
                p5_rad: float = 0.0) -> np.ndarray:
    """Normalised correlation (dimensionless) with a 3rd and 5th harmonic."""
    return np.cos(psi_rad) + a3 * np.cos(3 * psi_rad + p3_rad) + a5 * np.cos(5 * psi_rad + p5_rad)


def wobble_phase_error_rad(phi_rad, a3, p3_rad, a5, p5_rad):
    """Analytic 4-sample phase error (rad) of the harmonic correlation (see module docstring)."""
    z = 1 + a3 * np.exp(-1j * (4 * phi_rad + p3_rad)) + a5 * np.exp(1j * (4 * phi_rad + p5_rad))
    return np.angle(z)


def _detrended(values: np.ndarray) -> np.ndarray:
    """values minus their least-squares line over the index (zero mean, zero slope)."""
    t = np.arange(len(values), dtype=float)
    return values - np.polyval(np.polyfit(t, values, 1), t)


def fppn_parts_m(cam: Camera2, fx: Effects2) -> dict:
    """The FPPN delay map's parts (m), each (H, W): row, col, gradient, pixel, total."""
    rng = np.random.default_rng(fx.fppn_seed)
    row = _detrended(rng.standard_normal(cam.height) * fx.fppn_row_m)
    col = _detrended(rng.standard_normal(cam.width) * fx.fppn_col_m)
    pix = rng.standard_normal((cam.height, cam.width)) * fx.fppn_pixel_m
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    grad = fx.fppn_grad_x_m_per_px * (u - cam.cx) + fx.fppn_grad_y_m_per_px * (v - cam.cy)
    grad -= grad.mean()
    parts = dict(row=np.broadcast_to(row[:, None], pix.shape).copy(),
                 col=np.broadcast_to(col[None, :], pix.shape).copy(), gradient=grad, pixel=pix)
    parts["total"] = parts["row"] + parts["col"] + parts["gradient"] + parts["pixel"]
    return parts


def global_delay_m(cond: dict, hidden: tuple, fx: Effects2) -> float:
    """Sum of the global (per-frame) hidden delays (m) for the capture's conditions."""
    d = 0.0
    if "temperature_drift" in hidden:
        d += fx.k_t_m_per_c * (cond["temperature_c"] - fx.t_ref_c)
    if "integration_time_offset" in hidden:
        d += fx.k_tint_m_per_ms * (cond["integration_time_us"] * 1e-3 - fx.tint_ref_ms)
    if "material" in hidden:
        d += dict(fx.material_delays_m)[cond["material"]]
    if "laser_current" in hidden:
        d += fx.k_laser_m_per_ma * (cond["laser_current_ma"] - fx.laser_ref_ma)
    return d


def intensity_delay_m(amplitude_dn: np.ndarray, fx: Effects2) -> np.ndarray:
    """Amplitude-dependent readout delay (m): k * log10(A_dn / A_ref)."""
    return fx.k_i_m_per_decade * np.log10(np.maximum(amplitude_dn, 1e-3) / fx.a_ref_dn)


# ----------------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Corner:
    """Floor (y = floor_height_m) + wall (z = wall_distance_m), x in +-half_width_m."""

    wall_distance_m: float
    floor_height_m: float = 0.30
    floor_z0_m: float = 0.05
    wall_top_y_m: float = -1.4
    half_width_m: float = 1.6

    def surfaces(self):
        """[(name, origin, axis_a, axis_b, normal)] rectangles origin + s a + t b, s,t in [0,1]."""
        hw, h, d = self.half_width_m, self.floor_height_m, self.wall_distance_m
        floor = ("floor", np.array([-hw, h, self.floor_z0_m]), np.array([2 * hw, 0, 0.0]),
                 np.array([0, 0, d - self.floor_z0_m]), np.array([0, -1.0, 0]))
        wall = ("wall", np.array([-hw, self.wall_top_y_m, d]), np.array([2 * hw, 0, 0.0]),
                np.array([0, h - self.wall_top_y_m, 0]), np.array([0, 0, -1.0]))
        return [floor, wall]

    def write_ply(self, path: str, n: int = 8) -> None:
        """ASCII PLY: each rectangle as an n x n grid of quads, two triangles each."""
        verts, faces = [], []
        for _, o, a, b, _nrm in self.surfaces():
            base = len(verts)
            for i, j in itertools.product(range(n + 1), range(n + 1)):
                verts.append(o + a * i / n + b * j / n)
            for i, j in itertools.product(range(n), range(n)):
                k = base + i * (n + 1) + j
                faces.append((k, k + n + 1, k + n + 2))
                faces.append((k, k + n + 2, k + 1))
        with open(path, "w") as fh:
            fh.write("ply\nformat ascii 1.0\n")
            fh.write(f"element vertex {len(verts)}\nproperty float x\nproperty float y\n"
                     f"property float z\nelement face {len(faces)}\n"
                     "property list uchar int vertex_indices\nend_header\n")
            for p in verts:
                fh.write(f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n")
            for f in faces:
                fh.write(f"3 {f[0]} {f[1]} {f[2]}\n")


def corner_hits(corner: Corner, rays: np.ndarray):
    """Nearest hit of every ray on the corner: (range_m, surface index or -1, points, normals)."""
    shape = rays.shape[:-1]
    best = np.full(shape, np.inf)
    idx = np.full(shape, -1)
    for k, (_, o, a, b, nrm) in enumerate(corner.surfaces()):
        den = rays @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (o @ nrm) / den
        p = rays * t[..., None]
        rel = p - o
        s = rel @ a / (a @ a)
        q = rel @ b / (b @ b)
        ok = (t > 0) & (s >= 0) & (s <= 1) & (q >= 0) & (q <= 1) & np.isfinite(t)
        better = ok & (t < best)
        best = np.where(better, t, best)
        idx = np.where(better, k, idx)
    normals = np.stack([s_[4] for s_ in corner.surfaces()])[np.maximum(idx, 0)]
    r = np.where(idx >= 0, best, np.nan)
    return r, idx, rays * r[..., None], normals


def one_bounce_irradiance(cam: Camera2, corner: Corner, rho: float, x_m: np.ndarray,
                          surf_idx: np.ndarray, freqs_hz, grid=(24, 24)) -> np.ndarray:
    """Indirect irradiance phasor (W/m^2, complex, (n_freq, N)) at points x_m (N, 3) lying on
    surface surf_idx (N,; 0 floor, 1 wall), from the OTHER surface; the phase is that of the
    path emitter -> Y -> X (the caller adds the X -> camera leg). f = 0 gives the DC part.

    Direct numeric integration, per point X, in coordinates adapted to X: on the other surface
    Y = (x, w) with w (m) the distance from the corner line; with h (m) the distance of X from
    the corner line, x = x_X + h sinh(alpha), w = h sinh(beta), dA = h^2 cosh(alpha)
    cosh(beta) dalpha dbeta, midpoint rule with grid = (n_alpha, n_beta) over the surface's
    whole extent. The 1/|X - Y|^2 kernel varies on the scale h, which this mapping resolves for
    every X (a fixed grid does not, near the corner)."""
    e = np.asarray(cam.emitter_offset_m, float)
    hw, hf, dw = corner.half_width_m, corner.floor_height_m, corner.wall_distance_m
    k = 2 * np.pi * np.asarray(freqs_hz, float) / C_M_PER_S  # rad/m
    out = np.zeros((len(k), len(x_m)), complex)
    na, nb = grid
    qa = (np.arange(na) + 0.5) / na
    qb = (np.arange(nb) + 0.5) / nb
    for si in (0, 1):
        sel = np.nonzero(surf_idx == si)[0]
        for c0 in range(0, len(sel), 1024):
            ii = sel[c0:c0 + 1024]
            x = x_m[ii]
            if si == 0:  # X on the floor, Y on the wall: Y = (x, hf - w, dw)
                h = np.maximum(dw - x[:, 2], 1e-5)
                w_max = hf - corner.wall_top_y_m
                nx, ny = np.array([0, -1.0, 0]), np.array([0, 0, -1.0])
            else:  # X on the wall, Y on the floor: Y = (x, hf, dw - w)
                h = np.maximum(hf - x[:, 1], 1e-5)
                w_max = dw - corner.floor_z0_m
                nx, ny = np.array([0, 0, -1.0]), np.array([0, -1.0, 0])
            a0 = np.arcsinh((-hw - x[:, 0]) / h)
            a1 = np.arcsinh((hw - x[:, 0]) / h)
            b1 = np.arcsinh(w_max / h)
            al = a0[:, None] + (a1 - a0)[:, None] * qa[None]  # (n, na)
            be = b1[:, None] * qb[None]  # (n, nb)
            yx = x[:, 0:1] + h[:, None] * np.sinh(al)  # (n, na)
            yw = h[:, None] * np.sinh(be)  # (n, nb)
            jac = (h[:, None, None] ** 2 * np.cosh(al)[:, :, None] * np.cosh(be)[:, None, :]
                   * ((a1 - a0) / na)[:, None, None] * (b1 / nb)[:, None, None])
            ys = np.empty((len(ii), na, nb, 3))
            ys[..., 0] = yx[:, :, None]
            if si == 0:
                ys[..., 1] = hf - yw[:, None, :]
                ys[..., 2] = dw
            else:
                ys[..., 1] = hf
                ys[..., 2] = dw - yw[:, None, :]
            ys = ys.reshape(len(ii), -1, 3)
            e_y = flood_irradiance_w_m2(cam, ys, ny)  # W/m^2
            l_y = rho * e_y / np.pi  # W/m^2/sr
            dxy = ys - x[:, None]
            r2 = np.einsum("ijk,ijk->ij", dxy, dxy)
            r = np.sqrt(r2)
            cos_x = np.clip(dxy @ nx / r, 0, None)
            cos_y = np.clip(-(dxy @ ny) / r, 0, None)
            wgt = l_y * cos_x * cos_y / r2 * jac.reshape(len(ii), -1)  # W/m^2 per sample
            path = np.linalg.norm(ys - e, axis=-1) + r
            for fi, kk in enumerate(k):
                out[fi, ii] = (np.sum(wgt * np.exp(-1j * kk * path), axis=1) if kk != 0
                               else np.sum(wgt, axis=1))
    return out


# ----------------------------------------------------------------------------------- frames


@dataclass
class Condition:
    """The noise-free expectation of one condition (all repeats share it)."""

    cond: dict
    b_e: np.ndarray  # (H, W) offset per sample, e-
    phasor_e: np.ndarray  # (n_freq, H, W) complex: A e^{i phi} in e- (phi includes delays)
    true_half_path_m: np.ndarray  # (H, W) (|X-e|+|X|)/2, nan where no surface
    range_m: np.ndarray  # (H, W) |X|
    delay_m: np.ndarray  # (n_freq, H, W) the hidden delays (multipath excluded)
    amplitude_dn: np.ndarray  # (H, W) noise-free direct amplitude, DN
    extra: dict = field(default_factory=dict)


def condition_expectation(cam: Camera2, fx: Effects2, cond: dict, hidden: tuple, freqs,
                          illumination: str, rays_c, rays_s, corner: Corner | None = None,
                          fppn: np.ndarray | None = None) -> Condition:
    """Noise-free B (e-) and fundamental phasor (e-) per pixel and frequency for one condition."""
    e = np.asarray(cam.emitter_offset_m, float)
    rho = float(cond["reflectivity"])
    t_int_s = float(cond["integration_time_us"]) * 1e-6
    cos_alpha = rays_c[..., 2]
    k_rate = electrons_per_s_per_w_m2_sr(cam, cos_alpha)
    irr = flood_irradiance_w_m2 if illumination == "flood" else spot_irradiance_w_m2
    if corner is None:
        nrm = np.array([0.0, 0.0, 1.0])
        r = float(cond["distance_m"]) / rays_c[..., 2]
        x = rays_c * r[..., None]
        xs = rays_s * (float(cond["distance_m"]) / rays_s[..., 2])[..., None]
        e_sub = irr(cam, xs, nrm)  # (H, W, n_sub) W/m^2
        e_dir = e_sub.mean(axis=-1)
        half_sub = 0.5 * (np.linalg.norm(xs - e, axis=-1) + np.linalg.norm(xs, axis=-1))
        idx = np.zeros(r.shape, int)
    else:
        r, idx, x, _normals = corner_hits(corner, rays_c)
        e_dir = np.zeros(r.shape)
        for k_, (_, _o, _a, _b, nrm) in enumerate(corner.surfaces()):
            m = idx == k_
            e_dir[m] = irr(cam, x[m], nrm)
    valid = np.isfinite(r)
    half = np.where(valid, 0.5 * (np.linalg.norm(np.nan_to_num(x) - e, axis=-1) + r), np.nan)
    rate_sig = np.where(valid, rho * e_dir / np.pi * k_rate, 0.0)
    rate_amb = np.where(valid, rho * float(cond.get("ambient_w_m2", 0.0)) / np.pi * k_rate, 0.0)
    ne_sig = rate_sig * t_int_s
    b_e = 0.5 * (ne_sig + rate_amb * t_int_s) + cam.dark_e_per_s * t_int_s
    a_e = cam.demodulation_contrast * 0.5 * ne_sig
    a_dn = a_e / cam.gain_e_per_dn
    delay = np.full(r.shape, global_delay_m(cond, hidden, fx))
    if "fppn" in hidden:
        delay = delay + fppn
    if "intensity_bias" in hidden:
        delay = delay + intensity_delay_m(a_dn, fx)
    f = np.asarray(freqs, float)[:, None, None]
    d = np.nan_to_num(half)[None] + delay[None]
    phasor = a_e[None] * np.exp(1j * 4 * np.pi * f * d / C_M_PER_S)
    if corner is None and rays_s.shape[-2] > 1:
        # the pixel integrates the phasor over its area: irradiance-weighted mean over the
        # sub-pixel points (matters for spots, whose irradiance varies across a pixel)
        wgt = e_sub / np.maximum(e_sub.sum(axis=-1, keepdims=True), 1e-300)
        rot = np.exp(1j * 4 * np.pi * f[..., None] * (half_sub - np.nan_to_num(half)[..., None])
                     [None] / C_M_PER_S)
        phasor = phasor * np.sum(wgt[None] * rot, axis=-1)
    extra = {}
    if corner is not None and "multipath" in hidden:
        sel = np.nonzero(valid.ravel())[0]
        both = one_bounce_irradiance(cam, corner, rho, x.reshape(-1, 3)[sel],
                                     idx.ravel()[sel], (*freqs, 0.0), fx.mp_grid)
        ind, ind_dc = both[:-1], both[-1].real  # modulated phasors, unmodulated (f = 0) part
        rng_ = r.ravel()[sel]
        leg = np.exp(-1j * 2 * np.pi * np.asarray(freqs, float)[:, None] * rng_[None] / C_M_PER_S)
        # indirect electrons: the same chain as the direct light (rho/pi E k_rate t_int)
        ne_per_w_m2 = rho / np.pi * k_rate.ravel()[sel] * t_int_s
        ind_e = ind * leg * (0.5 * cam.demodulation_contrast * ne_per_w_m2)[None]
        # the phasor convention here is A e^{+i phi}: conjugate the e^{-i k path} sums
        ph = phasor.reshape(len(freqs), -1)
        ph[:, sel] += np.conj(ind_e)
        phasor = ph.reshape(phasor.shape)
        bb = b_e.ravel().copy()
        bb[sel] += 0.5 * ne_per_w_m2 * ind_dc
        b_e = bb.reshape(b_e.shape)
        extra["indirect_fraction"] = np.abs(ind_e) / np.maximum(np.abs(a_e.ravel()[sel]), 1e-30)
    return Condition(cond=cond, b_e=b_e, phasor_e=phasor, true_half_path_m=half, range_m=r,
                     delay_m=np.broadcast_to(delay[None], phasor.shape).copy(),
                     amplitude_dn=a_dn, extra=extra)


def expected_samples_e(cam: Camera2, c: Condition, harmonics: tuple | None) -> np.ndarray:
    """Noise-free samples (n_freq, 4, H, W) in electrons: B + A corr(phi - theta_k)."""
    a = np.abs(c.phasor_e)[:, None]
    phi = np.angle(c.phasor_e)[:, None]
    psi = phi - TAPS_RAD[None, :, None, None]
    corr = correlation(psi, *harmonics) if harmonics else np.cos(psi)
    return c.b_e[None, None] + a * corr


def adc_dn(cam: Camera2, samples_e: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shot (Poisson) + read (Gaussian) noise, full-well clip, ADC (gain, black level, bits)."""
    s = rng.poisson(np.clip(samples_e, 0, None)).astype(float)
    s += rng.normal(0.0, cam.read_noise_e, s.shape)
    s = np.clip(s, None, cam.full_well_e)
    dn = np.rint(s / cam.gain_e_per_dn + cam.black_level_dn)
    return np.clip(dn, 0, cam.full_scale_dn).astype(np.uint16)


def decode(raw_dn: np.ndarray, freqs_hz) -> tuple[np.ndarray, np.ndarray]:
    """(wrapped distance c phi / (4 pi f) in m, amplitude in DN), each (n_freq, H, W)."""
    raw = raw_dn.astype(float)
    i = raw[:, 0] - raw[:, 2]
    q = raw[:, 1] - raw[:, 3]
    phi = np.mod(np.arctan2(q, i), 2 * np.pi)
    f = np.asarray(freqs_hz, float)[:, None, None]
    return C_M_PER_S * phi / (4 * np.pi * f), np.hypot(i, q) / 2


def predicted_sigma_d_m(cam: Camera2, c: Condition, freqs_hz) -> np.ndarray:
    """physics.md sec. 3 (+ read noise, quantisation): sigma_d (m), (n_freq, H, W)."""
    g = cam.gain_e_per_dn
    v = (c.b_e + cam.read_noise_e**2) / g**2 + 1 / 12
    a_dn = np.abs(c.phasor_e) / g
    f = np.asarray(freqs_hz, float)[:, None, None]
    with np.errstate(divide="ignore"):
        return C_M_PER_S / (4 * np.pi * f) * np.sqrt(v)[None] / (np.sqrt(2) * a_dn)


# ----------------------------------------------------------------------------------- sets


def _fmt(x) -> str:
    return f"{x:.6g}" if isinstance(x, float) else str(x)


def make_set(out_dir: str, *, illumination: str = "flood",
             frequencies_hz=(100e6, 80e6, 60e6), hidden=(), distances_m=(0.6, 0.9, 1.2, 1.5, 1.8),
             temperatures_c=(25.0,), exposures=((0.8, 400.0),), materials=("matte_paper",),
             repeats: int = 2, seed: int = 0, scene: str = "plane",
             camera: Camera2 | None = None, effects: Effects2 | None = None,
             timestamp_per_frame: bool = False, keep_conditions: bool = False) -> dict:
    """Write a measurement set (camera.json, captures.csv, frames/, scenes/) and return its truth.

    Conditions are the product distances x temperatures x exposures (reflectivity,
    integration_time_us) x materials; each has ``repeats`` frames. ``scene='corner'`` uses the
    floor + wall mesh with the wall at each distance. ``hidden``: names from HIDEABLE.
    """
    cam = camera or Camera2()
    fx = effects or Effects2()
    hidden = tuple(hidden)
    for h in hidden:
        if h not in HIDEABLE:
            raise ValueError(f"unknown hidden effect {h!r}")
    if illumination not in ("flood", "spots"):
        raise ValueError("illumination must be flood or spots")
    os.makedirs(os.path.join(out_dir, "frames"), exist_ok=True)
    rng = np.random.default_rng(seed)
    freqs = tuple(float(f) for f in frequencies_hz)
    rays_c = pixel_rays(cam, 1)[..., 0, :]
    rays_s = pixel_rays(cam, 3 if illumination == "spots" else 1)
    fppn = fppn_parts_m(cam, fx)["total"] if "fppn" in hidden else None
    harmonics = ((fx.wobble_a3, fx.wobble_p3_rad, fx.wobble_a5, fx.wobble_p5_rad)
                 if "wobble" in hidden else None)
    cam_json = {
        "format": "tofeval.measurements/1", "width": cam.width, "height": cam.height,
        "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
        "distortion": list(cam.distortion), "frequencies_hz": list(freqs),
        "illumination": illumination, "emitter_offset_m": list(cam.emitter_offset_m),
        "full_scale_dn": cam.full_scale_dn,
    }
    with open(os.path.join(out_dir, "camera.json"), "w") as fh:
        json.dump(cam_json, fh, indent=2)
    rows, conds = [], []
    t_clock = 1.7e9
    operators = ("ana", "bo")
    for ci, (dist, temp, (rho, tint), mat) in enumerate(
            itertools.product(distances_m, temperatures_c, exposures, materials)):
        cond = dict(distance_m=float(dist), temperature_c=float(temp),
                    integration_time_us=float(tint), reflectivity=float(rho), ambient_w_m2=0.0,
                    material=mat,
                    laser_current_ma=round(float(rng.uniform(260.0, 340.0)), 2),
                    humidity_pct=float(rng.choice([40.0, 45.0, 50.0])),
                    operator=operators[int(rng.integers(2))])
        corner = None
        if scene == "corner":
            corner = Corner(wall_distance_m=float(dist))
            os.makedirs(os.path.join(out_dir, "scenes"), exist_ok=True)
            scene_rel = f"scenes/corner_{ci:03d}.ply"
            corner.write_ply(os.path.join(out_dir, scene_rel))
        else:
            scene_rel = "plane"
        c = condition_expectation(cam, fx, cond, hidden, freqs, illumination, rays_c, rays_s,
                                  corner, fppn)
        mean_e = expected_samples_e(cam, c, harmonics)
        t_clock += 60.0
        for rep in range(repeats):
            cid = f"c{ci:03d}_r{rep}"
            raw = adc_dn(cam, mean_e, rng)
            np.savez_compressed(os.path.join(out_dir, "frames", f"{cid}.npz"), raw=raw)
            row = dict(capture_id=cid, file=f"frames/{cid}.npz", scene=scene_rel,
                       distance_m="" if corner is not None else _fmt(float(dist)),
                       temperature_c=_fmt(cond["temperature_c"]),
                       integration_time_us=_fmt(cond["integration_time_us"]),
                       reflectivity=_fmt(cond["reflectivity"]), ambient_w_m2="0", frame=rep,
                       material=mat,
                       timestamp_s=_fmt(t_clock + (2.0 * rep if timestamp_per_frame else 0.0)),
                       laser_current_ma=_fmt(cond["laser_current_ma"]),
                       humidity_pct=_fmt(cond["humidity_pct"]), operator=cond["operator"])
            rows.append(row)
        if keep_conditions:
            conds.append(c)
    with open(os.path.join(out_dir, "captures.csv"), "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    truth = {h: _truth_params(h, fx) for h in hidden}
    return dict(path=out_dir, illumination=illumination, frequencies_hz=freqs, hidden=hidden,
                truth=truth, n_frames=len(rows), camera=asdict(cam), conditions=conds,
                rays=rays_c if keep_conditions else None, scene=scene)


def _truth_params(name: str, fx: Effects2) -> dict:
    d = asdict(fx)
    keys = {
        "temperature_drift": ("k_t_m_per_c", "t_ref_c"),
        "wobble": ("wobble_a3", "wobble_p3_rad", "wobble_a5", "wobble_p5_rad"),
        "intensity_bias": ("k_i_m_per_decade", "a_ref_dn"),
        "integration_time_offset": ("k_tint_m_per_ms", "tint_ref_ms"),
        "fppn": ("fppn_row_m", "fppn_col_m", "fppn_grad_x_m_per_px", "fppn_grad_y_m_per_px",
                 "fppn_pixel_m", "fppn_seed"),
        "multipath": ("mp_grid",),
        "material": ("material_delays_m",),
        "laser_current": ("k_laser_m_per_ma", "laser_ref_ma"),
    }[name]
    return {k: d[k] for k in keys}

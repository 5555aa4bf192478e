"""Tests of the second independent generator (second_simulator.py) against analytic answers, and
of `tofeval process` (command line only) on its no-effect sets.

Written from /work/shared/docs/physics.md and docs/measurement-format.md; no toolkit source read.

Tolerances (each from the noise it has to absorb)
--------------------------------------------------
* Rays: re-projecting the undistorted rays with cv2.projectPoints must give the pixel centres
  to 1e-6 px (the iteration converged).
* Noise: the per-pixel variance of the decoded distance over M = 24 noisy draws, averaged over
  the image, against physics.md sec. 3 (+ read noise, quantisation): the relative MC scatter of a
  variance from M draws is sqrt(2 / (M - 1)) = 0.23 per pixel, / sqrt(19200) over the image
  (0.2 %); neighbouring pixels are independent; 3 % admits the second-order term
  var = s^2 (1 + s^2) (s ~ 0.02 rad: 0.04 %) with a wide margin.
* Wobble: noise-free samples: the decoded phase error equals the analytic alias formula to 1e-9
  rad; it is periodic in distance with d_amb / 4.
* FPPN: from N frames the mean delay map has noise sigma_m = sqrt(mean(sigma_d^2) / N) per
  pixel; the row (column) estimate averages W (H) pixels whose non-row part is per-pixel FPPN +
  noise: its error RMS is sqrt((sigma_pix^2 + sigma_m^2) / W); asserted <= 2x that (+ the column
  term's leak, zero by construction: the parts are made zero-mean and trend-free). The
  gradient's slope error is ~ sigma / (sqrt(N_px) * std(u)) ~ 1e-7 m/px; asserted to 5 %.
  The per-pixel part: RMS(estimate - truth) within 15 % of sigma_m.
* One bounce: doubling the quadrature changes the multipath bias by < 1 mm (per-pixel noise
  ~5 mm), and the sinh-mapped quadrature agrees with an independent brute-force uniform grid
  (1200 x 600 cells) at points away from the corner to 0.5 %.
* process: the median radial error of a no-effect frame is 0 within 1 mm (the median of ~19200
  points of ~5 mm noise scatters by ~0.05 mm; 1 mm leaves room for the emitter-offset and
  lens-distortion handling to be wrong only by less than that), and our own check of the cloud:
  the mean z of the central points equals the plane distance within 1 mm.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import second_simulator as ss
from cli_helpers import run_pooled

REPO = Path(__file__).resolve().parents[2]
CAM = ss.Camera2()


def _cli(*args, timeout=300):
    return run_pooled(*args, cwd=REPO, timeout=timeout)


def _rows(root: Path) -> list[dict]:
    with (root / "captures.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def rays():
    return ss.pixel_rays(CAM)[..., 0, :]


def _cond(dist, **kw):
    c = dict(distance_m=dist, temperature_c=25.0, integration_time_us=400.0, reflectivity=0.8,
             material="matte_paper", laser_current_ma=300.0)
    c.update(kw)
    return c


def test_rays_reproject_to_pixel_centres(rays):
    pts, _ = cv2.projectPoints(rays.reshape(-1, 3), np.zeros(3), np.zeros(3), CAM.camera_matrix,
                               np.asarray(CAM.distortion, float))
    u, v = np.meshgrid(np.arange(CAM.width, dtype=float), np.arange(CAM.height, dtype=float))
    err = np.abs(pts.reshape(CAM.height, CAM.width, 2) - np.stack([u, v], -1))
    assert err.max() < 1e-6, err.max()


def test_written_set_follows_the_format(tmp_path):
    d = ss.make_set(str(tmp_path / "s"), scene="corner", distances_m=(1.2,), repeats=2,
                    hidden=("multipath",), frequencies_hz=(100e6, 80e6))
    root = Path(d["path"])
    cam = json.loads((root / "camera.json").read_text())
    assert cam["format"] == "tofeval.measurements/1"
    assert (cam["width"], cam["height"]) == (160, 120)
    assert len(cam["distortion"]) == 5 and cam["illumination"] == "flood"
    assert cam["full_scale_dn"] == 2 ** 14 - 1 and "tap_phases_deg" not in cam
    rows = _rows(root)
    assert len(rows) == 2
    for col in ("capture_id", "file", "scene", "distance_m", "temperature_c",
                "integration_time_us", "reflectivity", "frame", "material", "timestamp_s",
                "laser_current_ma", "humidity_pct", "operator"):
        assert col in rows[0], col
    assert rows[0]["scene"].startswith("scenes/") and (root / rows[0]["scene"]).exists()
    assert rows[0]["distance_m"] == ""
    assert rows[0]["timestamp_s"] == rows[1]["timestamp_s"]  # repeats stay repeats
    raw = np.load(root / rows[0]["file"])["raw"]
    assert raw.shape == (2, 4, 120, 160) and raw.dtype == np.uint16
    assert raw.max() < cam["full_scale_dn"]
    head = (root / rows[0]["scene"]).read_text().splitlines()[:12]
    assert head[0] == "ply" and any(h.startswith("element face") for h in head)


def test_noise_matches_shot_read_quantisation_formula(rays):
    freqs = (100e6, 60e6)
    c = ss.condition_expectation(CAM, ss.Effects2(), _cond(1.2), (), freqs, "flood", rays,
                                 rays[..., None, :])
    mean_e = ss.expected_samples_e(CAM, c, None)
    rng = np.random.default_rng(3)
    d = np.stack([ss.decode(ss.adc_dn(CAM, mean_e, rng), freqs)[0] for _ in range(24)])
    f = np.asarray(freqs)[:, None, None]
    damb = ss.C_M_PER_S / (2 * f)
    ref = d[0]
    dd = np.mod(d - ref + damb / 2, damb) - damb / 2  # unwrap around the first draw
    var = dd.var(axis=0, ddof=1)
    pred = ss.predicted_sigma_d_m(CAM, c, freqs) ** 2
    ratio = var.mean(axis=(1, 2)) / pred.mean(axis=(1, 2))
    print("MC / predicted variance per frequency:", ratio,
          "sigma_d mm:", np.sqrt(pred.mean(axis=(1, 2))) * 1e3)
    assert np.all(np.abs(ratio - 1) < 0.03), ratio


def test_wobble_is_the_analytic_harmonic_alias(rays):
    fx = ss.Effects2()
    freqs = (100e6,)
    h = (fx.wobble_a3, fx.wobble_p3_rad, fx.wobble_a5, fx.wobble_p5_rad)
    errs = []
    for dist in (1.0, 1.0 + ss.C_M_PER_S / (2 * 100e6) / 4):
        c = ss.condition_expectation(CAM, fx, _cond(dist), ("wobble",), freqs, "flood", rays,
                                     rays[..., None, :])
        s_wob = ss.expected_samples_e(CAM, c, h)
        i = s_wob[:, 0] - s_wob[:, 2]
        q = s_wob[:, 1] - s_wob[:, 3]
        phi_true = np.angle(c.phasor_e)
        err = np.angle(np.exp(1j * (np.arctan2(q, i) - phi_true)))
        pred = ss.wobble_phase_error_rad(phi_true, *h)
        assert np.max(np.abs(err - pred)) < 1e-9
        errs.append(err)
    # the plane a quarter of d_amb further: at the centre pixel (half path grows by ~d_amb / 4:
    # phi + pi / 2, 4 phi + 2 pi) the same error: the period is d_amb / 4
    v0, u0 = round(CAM.cy), round(CAM.cx)
    assert abs(errs[0][0, v0, u0] - errs[1][0, v0, u0]) < 2e-3
    phi = np.linspace(0, 2 * np.pi, 721)
    pp_m = np.ptp(ss.wobble_phase_error_rad(phi, *h)) * ss.C_M_PER_S / (4 * np.pi * 100e6)
    print(f"wobble peak-to-peak at 100 MHz: {pp_m * 1e3:.1f} mm")
    assert 0.005 < pp_m < 0.05


def test_fppn_parts_recovered_by_own_estimator(tmp_path):
    freqs = (100e6, 80e6)
    d = ss.make_set(str(tmp_path / "fppn"), hidden=("fppn",), distances_m=(0.7, 1.0, 1.3),
                    repeats=3, frequencies_hz=freqs, keep_conditions=True, seed=11)
    root = Path(d["path"])
    rows = _rows(root)
    damb = ss.C_M_PER_S / (2 * freqs[0])
    delays, sig2 = [], []
    for row in rows:
        ci = int(row["capture_id"][1:4])
        c = d["conditions"][ci]
        meas = ss.decode(np.load(root / row["file"])["raw"], freqs)[0][0]
        delta = np.mod(meas - c.true_half_path_m + damb / 2, damb) - damb / 2
        delays.append(delta)
        sig2.append(ss.predicted_sigma_d_m(CAM, c, freqs)[0] ** 2)
    m = np.mean(delays, axis=0)
    sigma_m = float(np.sqrt(np.mean(sig2) / len(rows)))
    # own estimator: plane fit -> gradient, row / column means of the rest -> row / col terms
    u, v = np.meshgrid(np.arange(CAM.width, dtype=float), np.arange(CAM.height, dtype=float))
    a = np.stack([np.ones(u.size), u.ravel() - CAM.cx, v.ravel() - CAM.cy], 1)
    coef = np.linalg.lstsq(a, m.ravel(), rcond=None)[0]
    grad = (a @ coef).reshape(m.shape)
    rest = m - grad
    row = rest.mean(axis=1, keepdims=True)
    col = rest.mean(axis=0, keepdims=True)
    pix = rest - row - col
    truth = ss.fppn_parts_m(CAM, ss.Effects2())
    fx = ss.Effects2()
    print(f"sigma_m {sigma_m * 1e3:.2f} mm, slopes {coef[1:]} (true "
          f"{fx.fppn_grad_x_m_per_px}, {fx.fppn_grad_y_m_per_px}), offset {coef[0] * 1e3:.2f} mm")
    assert abs(coef[1] / fx.fppn_grad_x_m_per_px - 1) < 0.05
    assert abs(coef[2] / fx.fppn_grad_y_m_per_px - 1) < 0.05
    assert abs(coef[0]) < 5 * sigma_m / np.sqrt(m.size) + 1e-4
    e_row = np.sqrt(np.mean((row[:, 0] - truth["row"][:, 0]) ** 2))
    e_col = np.sqrt(np.mean((col[0] - truth["col"][0]) ** 2))
    tol_row = 2 * np.sqrt((fx.fppn_pixel_m ** 2 + sigma_m ** 2) / CAM.width)
    tol_col = 2 * np.sqrt((fx.fppn_pixel_m ** 2 + sigma_m ** 2) / CAM.height)
    print(f"row err {e_row * 1e3:.3f} mm (tol {tol_row * 1e3:.3f}), col err {e_col * 1e3:.3f} "
          f"mm (tol {tol_col * 1e3:.3f})")
    assert e_row < tol_row and e_col < tol_col
    e_pix = np.sqrt(np.mean((pix - truth["pixel"]) ** 2))
    assert abs(e_pix / sigma_m - 1) < 0.15, (e_pix, sigma_m)


def test_one_bounce_integral_converges(rays):
    corner = ss.Corner(1.3)
    freqs = (100e6, 80e6)
    sub = rays[::6, ::6]
    r, idx, x, _ = ss.corner_hits(corner, sub)
    ok = idx >= 0
    pts, sidx = x[ok], idx[ok]
    normals = np.where((sidx == 0)[:, None], [0, -1.0, 0], [0, 0, -1.0])
    e_dir = np.array([ss.flood_irradiance_w_m2(CAM, p[None], nrm)[0]
                      for p, nrm in zip(pts, normals, strict=True)])
    ph_dir = e_dir * np.exp(-1j * 2 * np.pi * np.asarray(freqs)[:, None] * (
        np.linalg.norm(pts - np.asarray(CAM.emitter_offset_m), axis=1) + r[ok]) / ss.C_M_PER_S)
    bias = {}
    for n in (8, 16, 32):
        ind = ss.one_bounce_irradiance(CAM, corner, 0.8, pts, sidx, freqs, (n, n))
        tot = ph_dir + ind * np.exp(-1j * 2 * np.pi * np.asarray(freqs)[:, None] * r[ok]
                                    / ss.C_M_PER_S)
        dphi = -np.angle(tot / ph_dir)
        bias[n] = ss.C_M_PER_S * dphi / (4 * np.pi * np.asarray(freqs)[:, None])
    ch1 = np.max(np.abs(bias[16] - bias[8]))
    ch2 = np.max(np.abs(bias[32] - bias[16]))
    print(f"multipath bias median {np.median(bias[32]) * 1e3:.2f} mm, max "
          f"{np.max(bias[32]) * 1e3:.1f} mm; max change 8->16: {ch1 * 1e3:.3f} mm, "
          f"16->32: {ch2 * 1e3:.3f} mm")
    assert ch2 < 1e-3 and ch2 < ch1
    assert np.median(bias[32]) > 0  # multipath lengthens the path


def test_one_bounce_against_brute_force_uniform_grid():
    corner = ss.Corner(1.3)
    pts = np.array([[0.1, 0.3, 0.7], [-0.4, 0.3, 1.0], [0.3, -0.3, 1.3], [-0.2, 0.0, 1.3]])
    sidx = np.array([0, 0, 1, 1])
    mapped = ss.one_bounce_irradiance(CAM, corner, 0.8, pts, sidx, (0.0, 100e6), (48, 48))
    hw, hf, dw = corner.half_width_m, corner.floor_height_m, corner.wall_distance_m
    e = np.asarray(CAM.emitter_offset_m)
    k = 2 * np.pi * 100e6 / ss.C_M_PER_S
    for p, s, got in zip(pts, sidx, mapped.T, strict=True):
        na, nb = 1200, 600
        xs = -hw + (np.arange(na) + 0.5) * 2 * hw / na
        if s == 0:  # other = wall
            ws = (np.arange(nb) + 0.5) * (hf - corner.wall_top_y_m) / nb
            yy = np.stack(np.broadcast_arrays(xs[:, None], hf - ws[None], dw), -1).reshape(-1, 3)
            da = 2 * hw / na * (hf - corner.wall_top_y_m) / nb
            nx, ny = np.array([0, -1.0, 0]), np.array([0, 0, -1.0])
        else:
            ws = (np.arange(nb) + 0.5) * (dw - corner.floor_z0_m) / nb
            yy = np.stack(np.broadcast_arrays(xs[:, None], hf, dw - ws[None]), -1).reshape(-1, 3)
            da = 2 * hw / na * (dw - corner.floor_z0_m) / nb
            nx, ny = np.array([0, 0, -1.0]), np.array([0, -1.0, 0])
        ly = 0.8 * ss.flood_irradiance_w_m2(CAM, yy, ny) / np.pi
        dv = yy - p
        r = np.linalg.norm(dv, axis=1)
        w = ly * np.clip(dv @ nx / r, 0, None) * np.clip(-(dv @ ny) / r, 0, None) / r**2 * da
        ref = np.array([w.sum(), np.sum(w * np.exp(-1j * k * (np.linalg.norm(yy - e, axis=1)
                                                              + r)))])
        rel = np.abs(got - ref) / np.abs(ref[0])
        print(p, "mapped", got, "brute", ref, "rel", rel)
        assert np.all(rel < 5e-3), rel


PROCESS_CASES = [
    pytest.param((100e6, 80e6), (0.9, 1.6), id="two_freq"),
    pytest.param((60e6,), (1.6,), id="one_freq_60MHz"),
    pytest.param((100e6, 80e6, 60e6), (1.6,), id="three_freq"),
]


@pytest.mark.parametrize(("freqs", "distances"), PROCESS_CASES)
def test_process_no_effect_set_gives_true_distance(tmp_path, freqs, distances):
    import open3d as o3d

    d = ss.make_set(str(tmp_path / "s"), frequencies_hz=freqs, distances_m=distances,
                    repeats=1, seed=5)
    root = Path(d["path"])
    rows = _rows(root)
    for row in rows:
        dist = float(row["distance_m"])
        ply, js = tmp_path / f"{row['capture_id']}.ply", tmp_path / f"{row['capture_id']}.json"
        proc = _cli("process", root / row["file"], "--camera", root, "--out", ply, "--json", js)
        assert proc.returncode == 0, proc.stderr[-800:]
        ev = json.loads(js.read_text())["error_vs_set_scene"]
        pts = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
        central = pts[np.hypot(pts[:, 0], pts[:, 1]) < 0.3 * dist]
        print(freqs, dist, ev, "own mean z - D (mm):", (central[:, 2].mean() - dist) * 1e3,
              len(central))
        assert ev["n_points"] > 0.95 * CAM.width * CAM.height
        assert abs(ev["median_m"]) < 1e-3, ev
        assert abs(central[:, 2].mean() - dist) < 1e-3

"""Normals of organised (image-grid) clouds: ``fusion.quality.grid_normals`` and ``tofeval
process`` on a flood frame (issue 21: PCA of 16 neighbours gave 11 % finite normals, 19 deg off,
in 3.1 s on a VGA wall).

The truth is exact: a plane's normal. The tolerances follow from the noise: a least-squares
plane over n points of spread lambda_mid has a slope error sigma / sqrt(n lambda_mid) per axis;
the windows are sized for 1 deg per axis, so the angle (two axes, Rayleigh) stays within 3 deg
for 99.9 % of the pixels of a plane; 95 % within 3 deg leaves room for the image border.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion.quality import grid_normals, grid_range_noise_m

W, H, F = 640, 480, 457.4  # the VGA camera of the defect (fx = fy, principal point centred)


def _rays() -> np.ndarray:
    u, v = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
    d = np.stack([u / F, v / F, np.ones_like(u, dtype=float)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _plane_grid(normal, distance_m, sigma_m, seed=0):
    """An organised cloud of the plane n . x = d (n away from the camera) with Gaussian range
    noise along each ray."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    rays = _rays()
    t = distance_m / (rays @ n)
    t = t + np.random.default_rng(seed).normal(0.0, sigma_m, t.shape)
    return rays * t[..., None]


def _angles_deg(normals, truth_towards_camera):
    return np.degrees(np.arccos(np.clip(normals @ np.asarray(truth_towards_camera), -1, 1)))


def _tilted(tx_deg, ty_deg):
    ax, ay = np.radians(tx_deg), np.radians(ty_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx @ [0.0, 0.0, 1.0]  # as tofeval.sim.scene.Plane.normal


@pytest.mark.parametrize(("tx", "ty"), [(0.0, 0.0), (30.0, 0.0), (-20.0, 35.0)])
def test_a_noisy_plane_gets_its_normal_at_every_pixel(tx, ty):
    """3 mm range noise at 1 m (the defect's wall), the plane facing the camera or tilted: every
    pixel gets a normal, 99 % of them within 3 deg of the truth, none reversed."""
    n = _tilted(tx, ty)
    pts = _plane_grid(n, 1.0, 0.003)
    assert grid_range_noise_m(pts, np.ones((H, W), bool)) == pytest.approx(0.003, rel=0.05)
    got = grid_normals(pts)
    assert np.isfinite(got).all()
    ang = _angles_deg(got, -n)
    assert (ang < 3.0).mean() >= 0.99, np.percentile(ang, [50, 95, 99])
    assert np.median(ang) < 1.5
    assert (np.einsum("ijk,ijk->ij", got, pts) < 0).all()  # toward the camera


def test_a_depth_step_is_nan_only_beside_it_and_never_blends_the_two_sides():
    """Two walls, 1.0 m left and 1.3 m right of column 320, both facing the camera: NaN only
    within a few pixels of the step; every finite normal within 3 deg of -z (a window across
    the step would lean by tens of degrees; the band is where only windows of 9 pixels or less
    stay on one side, too few for a normal within 3 deg per axis at this noise)."""
    pts = _plane_grid([0, 0, 1], 1.0, 0.003, seed=1)
    pts[:, 320:] *= 1.3
    got = grid_normals(pts)
    finite = np.isfinite(got).all(axis=2)
    cols = np.nonzero(~finite)[1]
    assert cols.size and np.abs(cols - 319.5).max() < 10, np.unique(cols)
    assert finite.mean() > 0.97
    ang = _angles_deg(got[finite], [0, 0, -1])
    assert np.percentile(ang, 99.5) < 3.0, np.percentile(ang, [50, 99, 99.9, 100])


def test_invalid_pixels_stay_nan_and_holes_do_not_break_their_neighbours():
    pts = _plane_grid([0, 0, 1], 1.0, 0.003, seed=2)
    valid = np.random.default_rng(3).random((H, W)) > 0.3  # 30 % of pixels missing
    got = grid_normals(pts, valid)
    assert np.isnan(got[~valid]).all()
    assert np.isfinite(got[valid]).all()
    assert (_angles_deg(got[valid], [0, 0, -1]) < 3.0).mean() > 0.99


def test_process_flood_wall_normals(tmp_path, monkeypatch, capsys):
    """``tofeval simulate`` + ``tofeval process`` of a VGA flood frame of a wall at 1 m (range
    noise 2.5 mm at the centre, 5-7 mm at the corners): a normal at >= 99 % of the valid points
    (PCA of 16 neighbours: 11 %), >= 95 % of the valid points within 3 deg of -z (PCA: 0.2 %)."""
    import json

    import open3d as o3d
    from cli_helpers import run

    cfg = tmp_path / "vga.toml"
    cfg.write_text(f'[camera]\nwidth_px = {W}\nheight_px = {H}\nfx_px = {F}\nfy_px = {F}\n'
                   f'cx_px = {(W - 1) / 2}\ncy_px = {(H - 1) / 2}\n[light]\nkind = "flood"\n'
                   '[effects]\nenabled = ["noise", "ambient_light", "saturation", "parallax"]\n',
                   encoding="utf-8")
    raw, ply, js = tmp_path / "wall.npz", tmp_path / "wall.ply", tmp_path / "wall.json"
    code, _, err = run(monkeypatch, capsys, "simulate", "-c", cfg, "--distance", "1", "-o", raw)
    assert code == 0, err
    code, _, err = run(monkeypatch, capsys, "process", raw, "-c", cfg, "-o", ply, "--json", js)
    assert code == 0, err
    info = json.loads(js.read_text(encoding="utf-8"))
    normals = o3d.t.io.read_point_cloud(str(ply)).point.normals.numpy().astype(float)
    assert normals.shape[0] == info["n_valid"] > 0.9 * W * H
    finite = np.isfinite(normals).all(axis=1)
    assert info["n_normals"] == int(finite.sum()) >= 0.99 * info["n_valid"]
    ang = _angles_deg(normals[finite], [0, 0, -1])
    assert (ang < 3.0).sum() >= 0.95 * info["n_valid"], np.percentile(ang, [50, 95, 99])

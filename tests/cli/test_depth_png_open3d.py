"""``tofeval process --depth-png``: Open3D rebuilds the cloud from the depth PNG and the intrinsics
JSON written beside it, also for a lens with distortion (Open3D's depth images know only the
pinhole part of a camera).

A flood frame of a tilted wall through a lens with k1 = -0.16 (a real ToF lens's barrel
distortion): the depth image is resampled onto the pinhole grid, so every point Open3D rebuilds
lies within one pixel's footprint (range / fx) of a point of the PLY, plus the PNG's 1 mm
quantisation, and on the wall. Read as if it were pinhole, the distorted image put the field's
edge points several pixels off, and off the tilted wall: the second check failed on that code."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from cli_helpers import run
from scipy.spatial import cKDTree

from metrics import fit_plane

MODEL = """
[camera]
width_px = 64
height_px = 48
fx_px = 45.7
fy_px = 45.8
cx_px = 31.5
cy_px = 23.5
distortion = [{k1}, 0.03, 0.0, 0.0, 0.0]
[light]
kind = "flood"
optical_power_w = 4.0
[effects]
enabled = ["noise"]
"""


def rebuilt_and_ply(tmp_path, monkeypatch, capsys, k1):
    (tmp_path / "model.toml").write_text(MODEL.format(k1=k1), encoding="utf-8")
    frame, ply, png = tmp_path / "f.npz", tmp_path / "p.ply", tmp_path / "z.png"
    code, _, err = run(monkeypatch, capsys, "simulate", "--config", tmp_path / "model.toml",
                       "--distance", "1.2", "--tilt-x", "15", "--out", frame)
    assert code == 0, err
    code, _, err = run(monkeypatch, capsys, "process", frame, "--config",
                       tmp_path / "model.toml", "--out", ply, "--depth-png", png)
    assert code == 0, err
    intr = o3d.io.read_pinhole_camera_intrinsic(str(png.with_suffix(".json")))
    assert (intr.width, intr.height) == (64, 48)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.io.read_image(str(png)), intr, depth_scale=1000.0, depth_trunc=100.0)
    meta = json.loads(png.with_suffix(".json").read_text())
    return (np.asarray(cloud.points), np.asarray(o3d.io.read_point_cloud(str(ply)).points),
            meta, intr)


@pytest.mark.parametrize("k1", [0.0, -0.16])
def test_open3d_rebuilds_the_cloud_within_a_pixels_footprint(tmp_path, monkeypatch, capsys, k1):
    rebuilt, ply, meta, intr = rebuilt_and_ply(tmp_path, monkeypatch, capsys, k1)
    assert len(ply) > 0.8 * 64 * 48  # the distorted field is wider: its corners are darker
    assert len(rebuilt) > 0.85 * len(ply)  # the pinhole grid's corners see past the sensor
    fx = intr.intrinsic_matrix[0][0]
    footprint = np.linalg.norm(rebuilt, axis=1) / fx  # one pixel's width at the point's range
    # every rebuilt point is a point of the cloud moved by at most a pixel's footprint ...
    dist, _ = cKDTree(ply).query(rebuilt)
    assert np.all(dist <= footprint + 1e-3), np.max(dist - footprint)
    # ... and on the wall: its distance to the cloud's plane within the cloud's own scatter
    # (4 sigma) plus a footprint along the 15 deg tilt and the 1 mm quantisation; a point read
    # through the wrong ray lands off the tilted wall by (lateral error) x sin(15 deg)
    normal, d, residual = fit_plane(ply)
    sigma = np.std(residual)
    off = np.abs(rebuilt @ normal + d)
    assert np.all(off <= 4 * sigma + footprint * np.sin(np.deg2rad(15)) + 1e-3), (
        np.max(off), sigma)
    assert meta["distortion_opencv"] == [0.0] * 5
    if k1:
        assert meta["rectified_from_distortion_opencv"][0] == k1

"""Reviewer defects of ``tofeval fuse``: truncated PLY files, implausible angle corrections, and
the accuracy and density figures of story 5.

Tolerances:

- angle check: a Gaussian encoder error exceeds 5 sigma with a chance of 5.7e-7 per capture, so
  200 simulated stages of 36 captures (7200 corrections) flag none (expected 0.004 false alarms);
  a misread angle (radians: corrections of up to 45 deg; a swap: 1.34 deg = 6.7 sigma) is
  always flagged.
- accuracy without ground truth: the RMS distance to a plane fitted by k = 16 neighbours adds
  the plane's error at the point, sigma^2 (1 + r^2 / <r^2>) / k with r the point's offset from
  the neighbours' centroid: a factor sqrt(1 + 1/k)..sqrt(1 + 3/k) = 1.03..1.09 on the RMS; the RMS
  of N points carries a relative Monte-Carlo error of 1/sqrt(2N) (1 % at 5000 points).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_cli_fuse import _one_line, _plane_captures, fuse, pan_captures

from fusion.io import CloudFileError, read_points, write_ply
from fusion.quality import (
    check_angle_corrections,
    surface_rms,
    surface_rms_leave_one_out,
)

K = 16
PLANE_FIT_LOW, PLANE_FIT_HIGH = np.sqrt(1 + 1 / K), np.sqrt(1 + 3 / K)


# ---- defect 1: a truncated PLY is refused in one line, nothing written ------------------------


def _fuse_refused(tmp_path, folder, capfd):
    """``tofeval fuse`` of ``folder`` (three captures) that must exit 2: (result, its one error
    line, what reached the C-level stdout/stderr)."""
    angles = tmp_path / "angles.csv"
    angles.write_text("angle_deg\n0\n1\n2\n", encoding="utf-8")
    capfd.readouterr()
    res = fuse(folder, angles, "--out", tmp_path / "f.ply")
    fd = capfd.readouterr()
    assert res.returncode == 2, res.output
    return res, _one_line(res), fd


def _truncate(path, n_bytes):
    data = path.read_bytes()
    path.write_bytes(data[:n_bytes])


def test_truncated_binary_ply_is_one_line_exit_2_nothing_written(tmp_path, capfd):
    folder = _plane_captures(tmp_path)
    bad = folder / "c01.ply"
    header_end = bad.read_bytes().index(b"end_header\n") + len(b"end_header\n")
    _truncate(bad, header_end + 24 * 100 + 7)  # 100 whole vertices of 400 and a part of one
    res, line, fd = _fuse_refused(tmp_path, folder, capfd)
    assert "c01.ply: points: truncated or unreadable PLY" in line
    assert "100 of the header's 400 vertex rows" in line
    assert res.stderr.strip().splitlines() == [line]
    assert fd.err == "" and fd.out == "", fd  # no RPly / Open3D message on the C-level stderr
    assert not (tmp_path / "f.ply").exists() and not (tmp_path / "f.json").exists()


@pytest.mark.parametrize(("content", "why"), [
    (b"", "empty file"),
    (b"hello world\n", "no 'ply' magic"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", "no 'end_header'"),
])
def test_empty_or_text_ply_is_the_only_line(tmp_path, capfd, content, why):
    folder = _plane_captures(tmp_path)
    (folder / "c02.ply").write_bytes(content)
    res, line, fd = _fuse_refused(tmp_path, folder, capfd)
    assert "c02.ply: points: truncated or unreadable PLY" in line and why in line
    assert res.stderr.strip().splitlines() == [line]
    assert fd.err == "", fd.err
    assert not (tmp_path / "f.ply").exists()


def test_read_points_checks_the_body_against_the_header(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3))
    binary = write_ply(tmp_path / "b.ply", pts)
    ascii_ = write_ply(tmp_path / "a.ply", pts, binary=False)
    np.testing.assert_array_equal(read_points(binary), pts)
    # Open3D writes ASCII as %g: 6 significant digits, half a unit of the last is <= 5e-6
    np.testing.assert_allclose(read_points(ascii_), pts, rtol=5e-6, atol=0)
    _truncate(binary, binary.stat().st_size - 1)  # one byte short: the last vertex is incomplete
    with pytest.raises(CloudFileError, match="49 of the header's 50 vertex rows"):
        read_points(binary)
    lines = ascii_.read_text().splitlines()
    ascii_.write_text("\n".join(lines[:-3]) + "\n")
    with pytest.raises(CloudFileError, match="47 of the header's 50 vertex rows"):
        read_points(ascii_)
    empty = tmp_path / "e.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                     "property float y\nproperty float z\nend_header\n")
    assert read_points(empty, allow_empty=True).shape == (0, 3)
    with pytest.raises(ValueError, match="0 vertices"):
        read_points(empty)


# ---- defect 2: fitted angle corrections beyond the encoder prior are flagged ------------------


def test_encoder_noise_is_never_flagged():
    rng = np.random.default_rng(11)
    true = np.arange(36) * 1.342
    for _ in range(200):
        nominal = true + rng.normal(0.0, 0.2, true.shape)
        fitted = true - true[0] + nominal[0] + rng.normal(0.0, 0.01, true.shape)  # capture 0 held
        check = check_angle_corrections(nominal, fitted, 0.2)
        assert check.ok and check.cause is None, check.corrections_deg


def test_radians_and_swapped_angles_are_flagged_with_their_cause():
    rng = np.random.default_rng(12)
    true = np.arange(36) * 1.342
    enc = true + rng.normal(0.0, 0.2, true.shape)
    fitted = true - true[0] + enc[0]
    rad = check_angle_corrections(np.deg2rad(enc), fitted, 0.2)
    assert rad.cause == "radians" and len(rad.flagged) >= 30 and "radians" in rad.hint
    assert rad.max_sigma > 100
    swapped = enc.copy()
    swapped[[10, 11]] = enc[[11, 10]]
    order = check_angle_corrections(swapped, fitted, 0.2)
    assert order.flagged == [10, 11] and order.cause == "order" and order.reordered == [10, 11]
    # a single wild angle fits neither pattern: flagged, no cause claimed
    wild = enc.copy()
    wild[5] += 3.0
    other = check_angle_corrections(wild, fitted, 0.2)
    assert other.flagged == [5] and other.cause is None


def _pan_folder(tmp_path, pan, k, angles_deg):
    setup, clouds = pan
    return pan_captures(tmp_path, setup, clouds, k, angles_deg)


def test_cli_warns_on_swapped_angles(tmp_path, pan):
    setup, _ = pan
    k = 6
    nominal = setup.nominal_deg[:k].copy()
    nominal[[2, 3]] = nominal[[3, 2]]  # 1.34 deg apart: 6.7 sigma of the 0.2 deg encoder
    folder, angles = _pan_folder(tmp_path, pan, k, nominal)
    out = tmp_path / "fused.ply"
    res = fuse(folder, angles, "--out", out)
    assert res.returncode == 0, res.output
    warn = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1, res.stderr
    assert "cap02.ply, cap03.ply" in warn[0] and "order" in warn[0], warn
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    chk = report["angle_check"]
    assert chk["flagged"] is True and chk["likely_cause"] == "order"
    assert chk["flagged_captures"] == ["cap02.ply", "cap03.ply"]
    assert chk["prior_sigma_deg"] == 0.2


# ---- defect 3: accuracy and density of one capture against the fused cloud --------------------


def test_surface_rms_estimates_the_noise_of_captures_and_of_the_averaged_cloud():
    """A plane sampled on the same 8 mm grid by m = 4 captures, noise sigma along the normal:
    one capture's figure is sigma, the voxel-averaged fused cloud's sigma / sqrt(m)."""
    from fusion.merge import merge

    rng = np.random.default_rng(5)
    sigma, m, voxel = 0.5e-3, 4, 0.008
    g = np.arange(75) * voxel + voxel / 2  # one grid point at the centre of each voxel
    xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    z0 = 125 * voxel + voxel / 2  # 1 m, a voxel centre: the noise (8 sigma) never leaves it
    clouds = [np.column_stack([xy, z0 + rng.normal(0.0, sigma, len(xy))]) for _ in range(m)]
    poses = np.repeat(np.eye(4)[None], m, axis=0)
    loo = surface_rms_leave_one_out(clouds, poses, k=K)
    n = loo.n_points.min()
    assert n > 4000
    se = 3.0 / np.sqrt(2.0 * n)
    for r in loo.rms_m:
        assert sigma * PLANE_FIT_LOW * (1 - se) <= r <= sigma * PLANE_FIT_HIGH * (1 + se), r
    fused, _ = merge(clouds, poses, voxel_m=voxel, outlier_nb=0)  # each voxel: m points
    assert fused.shape[0] == len(xy)
    own = surface_rms(fused, k=K)
    expect = sigma / np.sqrt(m)
    se = 3.0 / np.sqrt(2.0 * own.n_points[0])
    assert expect * PLANE_FIT_LOW * (1 - se) <= own.rms_m[0] <= expect * PLANE_FIT_HIGH * (1 + se)


def test_cli_reports_and_prints_accuracy_and_density(tmp_path, pan):
    """The 36 pipeline captures of the issue: the one-capture accuracy figures (no ground truth)
    against each capture's true distances to the room's mesh, placed with its true pose (the
    fitted poses are within 0.03 deg of them, test_pan_end_to_end)."""
    import open3d as o3d

    setup, clouds = pan
    k = len(clouds)
    folder, angles = _pan_folder(tmp_path, pan, k, setup.nominal_deg[:k])
    out = tmp_path / "fused.ply"
    res = fuse(folder, angles, "--out", out)
    assert res.returncode == 0, res.output
    assert not [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")], res.stderr
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    acc, dens = report["accuracy"], report["density"]
    for key in ("spacing_m", "inlier_rmse_m", "points", "poses"):  # existing keys kept
        assert key in report
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(setup.scene.mesh))
    true_rms, true_robust = [], []
    for c, t in zip(clouds[:k], setup.true_poses[:k], strict=True):
        placed = (c @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        d = scene.compute_distance(o3d.core.Tensor(placed)).numpy().astype(np.float64)
        true_rms.append(float(np.sqrt(np.mean(d**2))))
        true_robust.append(float(np.median(d) / 0.6745))
    n = min(acc["per_capture_points_used"])
    assert n > 1000
    se = 3.0 / np.sqrt(2.0 * n)
    ratio = acc["one_capture_rms_to_others_m"] / float(np.median(true_rms))
    robust = acc["one_capture_robust_sigma_m"] / float(np.median(true_robust))
    assert PLANE_FIT_LOW * (1 - se) <= ratio <= PLANE_FIT_HIGH * (1 + se), (ratio, robust)
    assert PLANE_FIT_LOW * (1 - se) <= robust <= PLANE_FIT_HIGH * (1 + se), (ratio, robust)
    # spots of different captures never share a voxel: the fused points keep their own noise
    assert acc["fused_rms_to_own_surface_m"] == pytest.approx(
        acc["one_capture_rms_to_others_m"], rel=0.15)
    assert dens["fused_median_nn_spacing_m"] < dens["one_capture_median_nn_spacing_m"]
    assert "accuracy.one_capture_rms_to_others_m" in report["figures_explained"]
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("wrote ")]
    assert len(line) == 1
    assert f"{acc['one_capture_rms_to_others_m'] * 1e3:.1f} mm one capture" in line[0]
    assert f"{dens['fused_median_nn_spacing_m'] * 1e3:.1f} mm fused" in line[0]

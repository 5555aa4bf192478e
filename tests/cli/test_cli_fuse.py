"""``tofeval fuse`` refusals (one line, exit 2) and a successful fuse of pipeline captures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_in_process

ROOT = Path(__file__).resolve().parents[2]


def fuse(*args):
    """``tofeval fuse ...`` in this process, from the repository's root."""
    return run_in_process("fuse", *args, cwd=ROOT)


def _one_line(proc):
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("tofeval: error:")]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def _write_ply(path, pts):
    import open3d as o3d

    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))


def pan_captures(tmp_path, setup, clouds, k, angles_deg=None):
    """The first ``k`` pan captures as PLY files and their nominal stage (or ``angles_deg``)
    as an angles JSON."""
    folder = tmp_path / "caps"
    folder.mkdir()
    for i in range(k):
        _write_ply(folder / f"cap{i:02d}.ply", clouds[i])
    stage = setup.nominal_stage
    angles = tmp_path / "angles.json"
    angles.write_text(json.dumps({
        "angles_deg": list(map(float, setup.nominal_deg[:k] if angles_deg is None
                               else angles_deg)), "mode": "camera_on_stage",
        "axis_direction": stage.axis_direction.tolist(),
        "axis_point_m": stage.axis_point_m.tolist()}), encoding="utf-8")
    return folder, angles


def _plane_captures(tmp_path, n=3):
    rng = np.random.default_rng(0)
    folder = tmp_path / "caps"
    folder.mkdir()
    for i in range(n):
        xy = rng.uniform(-1, 1, (400, 2))
        _write_ply(folder / f"c{i:02d}.ply", np.column_stack([xy, np.full(400, 2.0)]))
    return folder


def test_count_mismatch_is_one_line_exit_2(tmp_path):
    folder = _plane_captures(tmp_path)
    angles = tmp_path / "angles.csv"
    angles.write_text("angle_deg\n0\n1\n", encoding="utf-8")
    res = fuse(folder, angles, "--out", tmp_path / "f.ply")
    assert res.returncode == 2, res.output
    assert "2 angles for 3 captures" in _one_line(res)
    assert not (tmp_path / "f.ply").exists()


def test_all_nan_capture_is_refused(tmp_path):
    folder = _plane_captures(tmp_path)
    (folder / "c01.ply").unlink()
    _write_ply(folder / "c01.ply", np.full((10, 3), np.nan))
    angles = tmp_path / "angles.json"
    angles.write_text(json.dumps({"angles_deg": [0, 1, 2]}), encoding="utf-8")
    res = fuse(folder, angles, "--out", tmp_path / "f.ply")
    assert res.returncode == 2, res.output
    line = _one_line(res)
    assert "c01.ply" in line and "no finite point" in line


def test_unconverged_registration_writes_nothing(tmp_path):
    """Tiny random clouds far apart: too few correspondences, a warning and exit 2."""
    rng = np.random.default_rng(1)
    folder = tmp_path / "caps"
    folder.mkdir()
    for i in range(3):
        # NumPy broadcast add, not a list concatenation
        _write_ply(folder / f"c{i}.ply", rng.uniform(-5, 5, (30, 3)) + [0, 0, 10])  # noqa: RUF005
    angles = tmp_path / "angles.csv"
    angles.write_text("file,angle_deg\nc2.ply,2\nc0.ply,0\nc1.ply,1\n", encoding="utf-8")
    out = tmp_path / "f.ply"
    res = fuse(folder, angles, "--out", out)
    assert res.returncode == 3, res.output
    assert "did not converge" in _one_line(res)
    assert "warning:" in res.stderr  # the figures, before the refusal
    assert not out.exists()
    # the JSON report is still written: converged false, the figures and a hint
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["converged"] is False and "--allow-unconverged" in report["hint"]
    assert report["captures"] == ["c0.ply", "c1.ply", "c2.ply"] and report["message"]
    assert report["axis_estimate"]["candidates"], report["axis_estimate"]


def test_help_states_the_angle_sign_convention():
    res = fuse("--help")
    assert res.returncode == 0, res.output
    text = " ".join(res.stdout.split())
    assert "right-handed about the axis direction" in text
    assert "the object turns by +angle" in text and "the camera turns by +angle" in text


def test_successful_fuse_writes_cloud_report_and_picture(tmp_path, pan):
    """6 pipeline captures of the pan -> PLY + JSON report + PNG, every figure checked."""
    import matplotlib.image

    setup, clouds = pan
    k = 6
    folder, angles = pan_captures(tmp_path, setup, clouds, k)
    out, png = tmp_path / "fused.ply", tmp_path / "fused.png"
    res = fuse(folder, angles, "--out", out, "--picture", png)
    assert res.returncode == 0, res.output
    import open3d as o3d

    fused = np.asarray(o3d.io.read_point_cloud(str(out)).points)
    n_in = sum(c.shape[0] for c in clouds[:k])
    # spots of different captures never share a 1 mm voxel; the outlier filter drops a few %
    assert 0.9 * n_in <= fused.shape[0] <= n_in
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["converged"] is True and report["backend"] == "stage_constrained"
    assert report["points"]["input"] == n_in and report["points"]["fused"] == fused.shape[0]
    err = np.asarray(report["fitted_angles_deg"]) - report["fitted_angles_deg"][0] \
        - setup.true_rel_deg[:k]
    prior = np.abs(setup.nominal_deg[:k] - setup.true_rel_deg[:k]).max()
    # CRB ~0.01 deg here; measured 0.01
    assert prior > 0.2 and np.abs(err).max() < 0.05, (prior, err)
    assert report["fitted_axis"]["tilt_from_nominal_deg"] > 0.1  # the 0.5 deg misalignment
    # the fused cloud lies where capture 0 sees it: its points, in capture 0's frame
    np.testing.assert_allclose(np.median(fused, axis=0), np.median(clouds[0], axis=0), atol=0.3)
    assert report["spacing_m"]["fused"] < 0.5 * report["spacing_m"]["one_capture_median"]
    img = matplotlib.image.imread(png)[..., :3]
    assert img.shape[0] > 100 and (np.abs(img - 1.0).sum(axis=2) > 0.25).mean() > 0.01


# ---- real data: PCL's Stanford-bunny pair, with only what a user knows ------------------------

BUNNY = ROOT / "tests" / "data" / "pcl-bunny"


def _stanford_bun0_to_bun4():
    """Stanford's own alignment (bun.conf; see tests/fusion/test_fusion_bunny.py)."""
    from scipy.spatial.transform import Rotation

    t = np.array([-0.0520211, -0.000383981, -0.0109223])
    rot = Rotation.from_quat([0.00548449, -0.294635, -0.0038555, 0.955586]).as_matrix()
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ t
    return out


@pytest.mark.parametrize(("backend", "angle_deg", "extra"), [
    ("stage", 45.0, []),                       # no axis: direction, sense and point from the data
    ("stage", 45.0, ["--axis", "0,1,0"]),      # the wrong sense given
    ("stage", 55.0, []),                       # the label 10 deg further off (20.6 deg in all)
    ("stage", 45.0, ["--normals", "fused"]),   # normals from both scans at the current poses
    ("open3d", 45.0, []),
    ("open3d", 55.0, ["--axis", "0,1,0"]),
])
def test_bunny_pair_through_the_command_line(tmp_path, backend, angle_deg, extra):
    """``tofeval fuse`` with its defaults plus the mode and the angles (and a bad prior).

    The scans are labelled 0 and 45 deg, the turntable turned 34.3 deg (a 10.7 deg label error
    already). Measured: rotation 0.24 deg (stage) / 0.14 deg (open3d) and translation 0.7 /
    0.2 mm from Stanford's alignment, whatever the prior; bounds 0.5 deg and 2 mm (the issue's
    figures for stage-consistent views; the scans hold ~400 points each and PCL's own idealised
    reference differs from Stanford's by 0.8 deg).
    """
    from scipy.spatial.transform import Rotation

    folder = tmp_path / "scans"
    folder.mkdir()
    for name in ("bun0.pcd", "bun4.pcd"):
        (folder / name).write_bytes((BUNNY / name).read_bytes())
    angles = tmp_path / "angles.csv"
    angles.write_text(f"angle_deg\n0\n{angle_deg}\n", encoding="utf-8")
    out = tmp_path / "fused.ply"
    res = fuse(folder, angles, "--mode", "object_on_turntable", "--backend", backend,
               "--out", out, *extra)
    assert res.returncode == 0, res.output
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["converged"] is True
    assert report["correspondences"] == "nearest"  # not camera frames: chosen automatically
    poses = np.asarray(report["poses"])
    bun0_to_bun4 = np.linalg.inv(poses[1]) @ poses[0]
    truth = _stanford_bun0_to_bun4()
    rot_err = np.rad2deg(Rotation.from_matrix(bun0_to_bun4[:3, :3] @ truth[:3, :3].T)
                         .magnitude())
    trans_err = np.linalg.norm(bun0_to_bun4[:3, 3] - truth[:3, 3])
    assert rot_err < 0.5 and trans_err < 2e-3, (rot_err, trans_err)
    # the sense found: the object turned +34.3 deg about the upward axis (-y in these scans)
    assert np.dot(report["fitted_axis"]["direction"], [0.0, -1.0, 0.0]) > 0.99
    assert report["fitted_angles_deg"][1] - report["fitted_angles_deg"][0] == \
        pytest.approx(34.3, abs=0.5)
    assert report["axis_estimate"]["source"] == "data"
    assert report["normals"] == ("fused" if "--normals" in extra else "capture")
    if "--axis" in extra:  # the wrong prior is named as such
        assert report["axis_estimate"]["prior_within_tolerance"] is False
        assert "the given axis was not kept" in res.stderr
    if backend == "stage":
        sigma = report["fitted_axis"]["direction_sigma_deg"]
        assert sigma is not None and 0 < sigma < 2.0


def test_a_view_that_cannot_be_registered_is_named_and_left_out(tmp_path, pan):
    """Six pan captures and a seventh that saw something else (a wall 20 m away, which no other
    capture sees): with --allow-partial the six are fused, the seventh is named as failed in the
    warnings and the report, and none of its points reaches the cloud (without the flag: the
    report only, exit 3, tests/cli/test_fuse_outputs.py)."""
    setup, clouds = pan
    k = 6
    step = float(setup.nominal_deg[1] - setup.nominal_deg[0])
    folder, angles = pan_captures(tmp_path, setup, clouds, k,
                                  [*setup.nominal_deg[:k], setup.nominal_deg[k - 1] + step])
    rng = np.random.default_rng(2)
    _write_ply(folder / "cap06.ply",
               np.column_stack([rng.uniform(-5, 5, (500, 2)), np.full(500, 20.0)]))
    out = tmp_path / "fused.ply"
    res = fuse(folder, angles, "--out", out, "--allow-partial")
    assert res.returncode == 0, res.output
    failed = [ln for ln in res.stderr.splitlines() if "could not be registered" in ln]
    assert len(failed) == 1 and "cap06.ply" in failed[0], res.stderr
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["converged"] is True and report["failed_views"] == ["cap06.ply"]
    status = {v["file"]: v["status"] for v in report["views"]}
    assert status.pop("cap06.ply") == "failed"
    assert set(status.values()) == {"stage_consistent"}, report["views"]
    assert report["points"]["input"] == sum(c.shape[0] for c in clouds[:k])
    import open3d as o3d

    fused = o3d.t.io.read_point_cloud(str(out))
    assert int(fused.point["capture_index"].numpy().max()) == k - 1
    assert np.asarray(fused.point.positions.numpy())[:, 2].max() < 15.0


def test_fused_normals_are_the_stage_back_ends(tmp_path):
    res = fuse(tmp_path / "none", tmp_path / "none.csv", "--backend", "open3d", "--normals",
               "fused", "--out", tmp_path / "f.ply")
    assert res.returncode == 2 and "--normals" in res.stderr
    assert "\n" not in res.stderr.strip() and not list(tmp_path.iterdir())

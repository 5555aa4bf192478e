"""Captures a user can make and score (issue 21, items 5 and 6), through the command line:
``tofeval simulate --stage-angle/--stage-axis/--stage-centre`` or ``--pose``, ``tofeval fuse
--truth MESH``, ``--mesh poisson|ball_pivoting``, ``--allow-partial``, and the fused and
``process`` PLY files read back by a second reader (plyfile, a test-only dependency).

The captures: the fusion study's asymmetric turntable object (``turntable_object``, 0.9 m,
seen from 25 deg above) written as a mesh file, two flood frames of a 160 x 120 camera at stage
angles 0 and 23.7 deg. Their range noise (3.8 mm RMS to the surface per capture, about 1600
points on a 0.2 m object) bounds the relative angle to about 3.8 mm / (0.1 m sqrt(1600)) =
0.05 deg (one sigma); 0.25 deg is five of those.
"""

from __future__ import annotations

import json
import types
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_in_process

ROOT = Path(__file__).resolve().parents[2]
TRUE_ANGLE_DEG = 23.7
NOMINAL_DEG = 22.0  # the encoder's: 1.7 deg off, so the angle is measured, not copied
CAMERA = """[camera]
width_px = 160
height_px = 120
fx_px = 114.35
fy_px = 114.4
cx_px = 79.5
cy_px = 59.5
[light]
kind = "flood"
[effects]
enabled = ["noise", "ambient_light", "saturation", "parallax"]
"""


def cli(*args):
    """``tofeval ARGS`` in this process, from the repository's root."""
    return run_in_process(*args, cwd=ROOT)


def one_line(proc) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("tofeval: error:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def _vec(v) -> str:
    return ",".join(f"{x:.12g}" for x in v)


@pytest.fixture(scope="module")
def turntable(tmp_path_factory):
    """Mesh, config, two raw captures (and their processed clouds), one fuse with --truth and
    --mesh poisson."""
    import open3d as o3d

    from tofeval.sim.scenes_fusion import turntable_object

    tmp = tmp_path_factory.mktemp("turntable")
    tt = turntable_object(distance_m=0.9, elevation_deg=25.0)
    mesh = tmp / "object.ply"
    o3d.io.write_triangle_mesh(str(mesh), tt.mesh.mesh)
    cfg = tmp / "camera.toml"
    cfg.write_text(CAMERA, encoding="utf-8")
    raw, clouds = tmp / "raw", tmp / "clouds"
    raw.mkdir()
    clouds.mkdir()
    for i, angle in enumerate((0.0, TRUE_ANGLE_DEG)):
        res = cli("simulate", "-c", cfg, "--scene", mesh, "-o", raw / f"c{i}.npz", "--seed",
                  i + 1, "--stage-angle", angle, f"--stage-axis={_vec(tt.axis_direction)}",
                  f"--stage-centre={_vec(tt.axis_point_m)}", "--stage-mode",
                  "object_on_turntable")
        assert res.returncode == 0, res.output
        res = cli("process", raw / f"c{i}.npz", "-c", cfg, "-o", clouds / f"c{i}.ply")
        assert res.returncode == 0, res.output
    angles = tmp / "angles.json"
    angles.write_text(json.dumps({"angles_deg": [0.0, NOMINAL_DEG], "angle_sigma_deg": 1.0,
                                  "mode": "object_on_turntable"}), encoding="utf-8")
    out = tmp / "fused.ply"
    res = cli("fuse", raw, angles, "-c", cfg, "-o", out, "--truth", mesh, "--mesh", "poisson")
    assert res.returncode == 0, res.output
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    return types.SimpleNamespace(tmp=tmp, tt=tt, mesh=mesh, cfg=cfg, raw=raw, clouds=clouds,
                                 angles=angles, out=out, report=report)


def test_stage_angle_captures_fused_recover_the_relative_angle(turntable):
    """Two frames simulated 23.7 deg apart on a turntable, the encoder saying 22 deg, no axis
    given: fuse finds the axis and its sense from the data and the angle within 0.25 deg."""
    r = turntable.report
    assert r["converged"] is True and r["failed_views"] == [], r["views"]
    rel = r["fitted_angles_deg"][1] - r["fitted_angles_deg"][0]
    assert abs(rel - TRUE_ANGLE_DEG) < 0.25, rel
    tilt = np.degrees(np.arccos(np.clip(np.dot(r["fitted_axis"]["direction"],
                                               turntable.tt.axis_direction), -1, 1)))
    assert tilt < 2.0, r["fitted_axis"]  # the right sense: a reversed axis is 180 deg off


def test_truth_scores_the_fused_cloud_against_the_mesh(turntable):
    """The report's "truth": unsigned distances of the fused cloud to the object's mesh. The
    fused points are voxel averages of captures with 3.8 mm RMS noise (2.5 mm RMS about the
    fused surface): |N(0, 2.5 mm)| has the median 1.7 mm and the 95th percentile 4.9 mm, so
    a registration 1 deg off (5 mm at the object's 0.15 m radius) fails these bounds."""
    t = turntable.report["truth"]
    assert t["mesh"] == str(turntable.mesh) and t["points"] == turntable.report["points"]["fused"]
    assert t["unsigned_median_m"] < 0.0025, t
    assert t["unsigned_rms_m"] < 0.004, t
    assert t["unsigned_p95_m"] < 0.007, t
    assert t["tolerance_m"] == 0.005 and t["fraction_within_tolerance"] > 0.95, t
    assert "truth" in turntable.report["figures_explained"]


def test_truth_figures_against_a_known_offset():
    """Points 3 mm outside a closed box (and 3 mm inside): unsigned median 3 mm, signed +-3 mm."""
    import open3d as o3d

    from tofeval.cli.fuse_outputs import truth_figures

    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.2)
    rng = np.random.default_rng(0)
    face = np.column_stack([rng.uniform(0.02, 0.18, (500, 2)), np.full(500, 0.2)])  # top face
    for offset in (0.003, -0.003):
        t = truth_figures(face + np.array([0.0, 0.0, offset]), box, Path("box.ply"), 0.005)
        assert t["mesh_closed"] is True
        assert t["unsigned_median_m"] == pytest.approx(0.003, abs=1e-6)
        assert t["unsigned_rms_m"] == pytest.approx(0.003, abs=1e-6)
        assert t["signed_median_m"] == pytest.approx(offset, abs=1e-6)
        assert t["fraction_within_tolerance"] == 1.0
    t = truth_figures(face + np.array([0.0, 0.0, 0.01]), box, Path("box.ply"), 0.005)
    assert t["fraction_within_tolerance"] == 0.0


def test_poisson_mesh_is_written_beside_the_cloud_and_lies_on_the_object(turntable):
    import open3d as o3d

    from tofeval.cli.fuse_outputs import mesh_distances, read_truth_mesh

    path = turntable.out.with_name("fused.mesh.ply")
    m = turntable.report["mesh"]
    assert m["method"] == "poisson" and m["path"] == str(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) == m["triangles"] > 1000
    # the surface follows the object: half its vertices within 2 mm of the true mesh
    unsigned, _ = mesh_distances(np.asarray(mesh.vertices), read_truth_mesh(turntable.mesh))
    assert np.median(unsigned) < 0.002, np.percentile(unsigned, [50, 90])
    assert not list(path.parent.glob(".fused.mesh*"))  # no temporary left


def test_ball_pivoting_mesh_at_the_given_path(turntable):
    out, mesh_out = turntable.tmp / "bp.ply", turntable.tmp / "meshes" / "bp_surface.ply"
    res = cli("fuse", turntable.raw, turntable.angles, "-c", turntable.cfg, "-o", out,
              "--mesh", "ball_pivoting", "--mesh-out", mesh_out)
    assert res.returncode == 0, res.output
    import open3d as o3d

    from tofeval.cli.fuse_outputs import mesh_distances, read_truth_mesh

    mesh = o3d.io.read_triangle_mesh(str(mesh_out))
    assert len(mesh.triangles) > 500
    unsigned, _ = mesh_distances(np.asarray(mesh.vertices), read_truth_mesh(turntable.mesh))
    assert np.median(unsigned) < 0.0025  # vertices are fused points: their own accuracy
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["mesh"]["method"] == "ball_pivoting" and "truth" not in report
    # the mesh exists already: refused before any work, nothing replaced
    res = cli("fuse", turntable.raw, turntable.angles, "-c", turntable.cfg, "-o",
              turntable.tmp / "bp2.ply", "--mesh", "ball_pivoting", "--mesh-out", mesh_out)
    assert res.returncode == 2 and str(mesh_out) in one_line(res)


@pytest.mark.parametrize(("content", "why"), [
    (None, "not found"),
    (b"", "empty"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "no triangle"),
    (b"solid nothing\nendsolid nothing\n", "no triangle"),
])
def test_a_bad_truth_mesh_is_one_line_naming_it(tmp_path, content, why):
    mesh = tmp_path / ("bad.stl" if content and content.startswith(b"solid") else "bad.ply")
    if content is not None:
        mesh.write_bytes(content)
    caps = tmp_path / "caps"
    caps.mkdir()
    (caps / "a.ply").write_bytes(b"")  # never read: the mesh is checked first
    angles = tmp_path / "a.csv"
    angles.write_text("angle_deg\n0\n", encoding="utf-8")
    res = cli("fuse", caps, angles, "-o", tmp_path / "f.ply", "--truth", mesh)
    assert res.returncode == 2, res.output
    line = one_line(res)
    assert str(mesh) in line and "--truth" in line and why in line, line
    assert not (tmp_path / "f.ply").exists() and not (tmp_path / "f.json").exists()


def test_a_failed_view_writes_the_report_only_unless_allow_partial(turntable, tmp_path):
    """The two turntable clouds and a third that saw something else (a wall 20 m away): without
    --allow-partial the report names it, no cloud is written, exit 3; with it, the other two
    views' cloud is written and the report still names it."""
    import open3d as o3d

    caps = tmp_path / "caps"
    caps.mkdir()
    for i in (0, 1):
        (caps / f"c{i}.ply").write_bytes((turntable.clouds / f"c{i}.ply").read_bytes())
    rng = np.random.default_rng(2)
    wall = np.column_stack([rng.uniform(-5, 5, (500, 2)), np.full(500, 20.0)])
    o3d.io.write_point_cloud(str(caps / "c2.ply"),
                             o3d.geometry.PointCloud(o3d.utility.Vector3dVector(wall)))
    angles = tmp_path / "angles.json"
    angles.write_text(json.dumps({"angles_deg": [0.0, NOMINAL_DEG, 2 * NOMINAL_DEG],
                                  "angle_sigma_deg": 1.0, "mode": "object_on_turntable"}),
                      encoding="utf-8")
    out = tmp_path / "fused.ply"
    res = cli("fuse", caps, angles, "-o", out)
    assert res.returncode == 3, res.output
    line = one_line(res)
    assert "c2.ply" in line and "--allow-partial" in line and "no cloud written" in line
    assert not out.exists()
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["failed_views"] == ["c2.ply"] and report["partial"] is True
    assert report["cloud_written"] is False and "--allow-partial" in report["hint"]
    res = cli("fuse", caps, angles, "-o", out, "--allow-partial", "--overwrite")
    assert res.returncode == 0, res.output
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert report["failed_views"] == ["c2.ply"] and report["cloud_written"] is True
    fused = o3d.t.io.read_point_cloud(str(out))
    assert set(np.unique(fused.point["capture_index"].numpy())) == {0, 1}
    assert fused.point.positions.numpy()[:, 2].max() < 5.0


def _plyfile_vertices(path):
    from plyfile import PlyData

    return PlyData.read(str(path))["vertex"].data


def test_fused_and_processed_ply_read_back_by_plyfile_as_by_open3d(turntable):
    """A second reader: float32 x, y, z and normals, int32 capture index and merge count (the
    fused cloud), float32 amplitude (process), every value as Open3D's tensor reader gives."""
    import open3d as o3d

    fused = _plyfile_vertices(turntable.out)
    names = fused.dtype.names
    assert {"x", "y", "z", "nx", "ny", "nz", "capture_index", "count"} <= set(names), names
    for k in ("x", "y", "z", "nx", "ny", "nz"):
        assert fused.dtype[k] == np.float32, (k, fused.dtype[k])
    assert fused.dtype["capture_index"] == np.int32 and fused.dtype["count"] == np.int32
    o3 = o3d.t.io.read_point_cloud(str(turntable.out)).point
    xyz = np.column_stack([fused["x"], fused["y"], fused["z"]])
    np.testing.assert_array_equal(xyz, o3.positions.numpy())
    np.testing.assert_array_equal(np.column_stack([fused["nx"], fused["ny"], fused["nz"]]),
                                  o3.normals.numpy())
    np.testing.assert_array_equal(fused["capture_index"], o3["capture_index"].numpy().ravel())
    np.testing.assert_array_equal(fused["count"], o3["count"].numpy().ravel())
    assert set(np.unique(fused["capture_index"])) == {0, 1} and fused["count"].min() >= 1
    assert len(xyz) == turntable.report["points"]["fused"]
    n = np.column_stack([fused["nx"], fused["ny"], fused["nz"]]).astype(float)
    good = np.isfinite(n).all(axis=1)
    assert good.mean() > 0.8 and np.allclose(np.linalg.norm(n[good], axis=1), 1, atol=1e-5)
    processed = _plyfile_vertices(turntable.clouds / "c0.ply")
    for k in ("x", "y", "z", "nx", "ny", "nz", "amplitude"):
        assert processed.dtype[k] == np.float32, (k, processed.dtype)
    p3 = o3d.t.io.read_point_cloud(str(turntable.clouds / "c0.ply")).point
    np.testing.assert_array_equal(
        np.column_stack([processed["x"], processed["y"], processed["z"]]), p3.positions.numpy())
    np.testing.assert_array_equal(
        np.column_stack([processed["nx"], processed["ny"], processed["nz"]]), p3.normals.numpy())
    np.testing.assert_array_equal(processed["amplitude"], p3["amplitude"].numpy().ravel())


def test_fused_normals_face_the_camera_of_their_own_capture(turntable):
    """Each fused point's normal faces the centre of the camera that saw it (its pose's
    translation in the reference frame), not only capture 0's."""
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(turntable.out)).point
    pts = pc.positions.numpy().astype(float)
    n = pc.normals.numpy().astype(float)
    idx = pc["capture_index"].numpy().ravel()
    centres = np.asarray(turntable.report["poses"])[idx, :3, 3]
    good = np.isfinite(n).all(axis=1)
    assert good.mean() > 0.8
    assert (np.einsum("ij,ij->i", n[good], centres[good] - pts[good]) > 0).all()


def test_normals_facing_turns_each_point_to_its_own_viewpoint():
    """A sphere seen from both sides (cameras at -z and +z, each point by the one that sees it):
    every normal points outward."""
    from fusion.quality import normals_facing

    rng = np.random.default_rng(0)
    p = rng.normal(size=(1000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p = p[np.abs(p[:, 2]) > 0.4]  # a camera 3 radii away sees the caps beyond |z| = 1/3
    cams = np.where(p[:, 2:] < 0, [0.0, 0.0, -3.0], [0.0, 0.0, 3.0])
    got = normals_facing(-p, p, cams)  # all inward to start with
    np.testing.assert_array_equal(got, p)
    assert np.isnan(normals_facing([[np.nan] * 3], [[0.0, 0, 1]], [0.0, 0, 0])).all()


# ---- simulate's stage pose ------------------------------------------------------------------

TINY = """[camera]
width_px = 24
height_px = 18
fx_px = 17.15
fy_px = 17.16
cx_px = 11.5
cy_px = 8.5
[light]
kind = "flood"
[effects]
enabled = ["noise"]
"""


def _raw(path):
    from tofeval.io import load_raw

    raw, meta = load_raw(path)
    return raw, meta


def test_a_plane_on_a_turntable_is_the_plane_turned_right_handed(tmp_path):
    """The wall at 1 m turned +30 deg about +y (y down, so counter-clockwise seen from below)
    through (0, 0, 1): its normal (away from the camera) becomes Ry(30) z = (0.5, 0, 0.866),
    at 0.866 m; the frame records that plane and its stage pose."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY, encoding="utf-8")
    out = tmp_path / "p.npz"
    res = cli("simulate", "-c", cfg, "--distance", "1", "-o", out, "--stage-angle", "30",
              "--stage-axis", "0,1,0", "--stage-mode", "object_on_turntable")
    assert res.returncode == 0, res.output
    _, meta = _raw(out)
    cond = meta["conditions"]
    assert cond["distance_m"] == pytest.approx(np.cos(np.radians(30)), abs=1e-9)
    assert cond["tilt_y_deg"] == pytest.approx(30.0, abs=1e-9)
    assert cond["tilt_x_deg"] == pytest.approx(0.0, abs=1e-9)
    assert meta["stage"]["axis_point_m"] == [0.0, 0.0, 1.0]  # the default: the plane's centre
    # the pan of the camera by -30 deg sees the same plane (who turns flips the sign)
    pan = tmp_path / "pan.npz"
    res = cli("simulate", "-c", cfg, "--distance", "1", "-o", pan, "--stage-angle", "-30",
              "--stage-axis", "0,1,0", "--stage-centre", "0,0,1")
    assert res.returncode == 0, res.output
    np.testing.assert_array_equal(_raw(pan)[0], _raw(out)[0])


@pytest.mark.parametrize("suffix", [".txt", ".npy", ".json"])
def test_pose_file_gives_the_frame_of_the_same_stage_pose(tmp_path, suffix):
    from fusion.stage import RotationStage

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY, encoding="utf-8")
    axis, centre = np.array([0.0, -0.8, -0.6]), np.array([0.02, 0.0, 0.9])
    staged = tmp_path / "staged.npz"
    res = cli("simulate", "-c", cfg, "--distance", "0.9", "--tilt-x", "10", "-o", staged,
              "--stage-angle", "12.5", f"--stage-axis={_vec(axis)}",
              f"--stage-centre={_vec(centre)}", "--stage-mode", "object_on_turntable")
    assert res.returncode == 0, res.output
    pose = RotationStage(axis, centre, "object_on_turntable").pose(12.5)
    f = tmp_path / f"pose{suffix}"
    if suffix == ".txt":
        np.savetxt(f, pose)
    elif suffix == ".npy":
        np.save(f, pose)
    else:
        f.write_text(json.dumps({"pose": pose.tolist()}), encoding="utf-8")
    posed = tmp_path / "posed.npz"
    res = cli("simulate", "-c", cfg, "--distance", "0.9", "--tilt-x", "10", "-o", posed,
              "--pose", f)
    assert res.returncode == 0, res.output
    np.testing.assert_allclose(_raw(posed)[0], _raw(staged)[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(_raw(posed)[1]["stage"]["pose"], pose, atol=1e-12)


@pytest.mark.parametrize(("args", "option", "why"), [
    (["--stage-angle", "10", "--stage-axis", "0,2,0"], "--stage-axis", "not a unit vector"),
    (["--stage-angle", "10", "--stage-axis", "0,1"], "--stage-axis", "three"),
    (["--stage-angle", "10"], "--stage-axis", "is needed"),
    (["--stage-axis", "0,1,0"], "--stage-angle", "is needed"),
    (["--stage-angle", "10", "--stage-axis", "0,1,0", "--pose", "p.txt"], "--pose", "not both"),
    (["--pose", "missing.txt"], "missing.txt", "not found"),
])
def test_bad_stage_options_are_one_line(tmp_path, args, option, why):
    (tmp_path / "p.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", encoding="utf-8")
    args = [str(tmp_path / a) if a.endswith(".txt") else a for a in args]
    out = tmp_path / "f.npz"
    res = cli("simulate", "-o", out, *args)
    assert res.returncode == 2, res.output
    line = one_line(res)
    assert option in line and why in line, line
    assert not out.exists()


def test_a_pose_that_is_not_rigid_is_refused_naming_the_file(tmp_path):
    f = tmp_path / "scaled.txt"
    np.savetxt(f, np.diag([2.0, 1.0, 1.0, 1.0]))
    res = cli("simulate", "-o", tmp_path / "f.npz", "--pose", f)
    assert res.returncode == 2 and str(f) in one_line(res), res.output


def test_help_of_simulate_states_the_sign_convention():
    res = cli("simulate", "--help")
    text = " ".join(res.stdout.split())
    assert "right-handed" in text and "the camera turns by +angle" in text
    assert "the scene turns by +angle" in text and "tofeval fuse" in text

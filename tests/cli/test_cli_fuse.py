"""``tofeval fuse`` refusals (one line, exit 2) and a successful fuse of pipeline captures."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def fuse(*args):
    """``tofeval fuse ...`` through the console entry point ``tofeval.cli.main.main``, in this
    process
    (one-line errors and exit codes as in a shell; a child interpreter would add 4 s per call)."""
    import contextlib
    import io
    import os
    import types

    from tofeval.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    argv, cwd = sys.argv, os.getcwd()
    code = 0
    try:
        sys.argv = ["tofeval", "fuse", *map(str, args)]
        os.chdir(ROOT)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = argv
        os.chdir(cwd)
    proc = types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
    proc.output = proc.stdout + proc.stderr
    return proc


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

"""Merge and PLY output: exact cases, an oracle for voxel averaging, bookkeeping, atomic writes."""

from __future__ import annotations

import os
from collections import defaultdict

import numpy as np
import open3d as o3d
import pytest

import fusion as F
from fusion.registration import RegistrationResult


def _pose(angle_deg: float, t: list[float]) -> np.ndarray:
    pose = F.RotationStage([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]).pose(angle_deg)
    pose[:3, 3] = t
    return pose


def test_transform_by_hand_and_nan_rows():
    pts = np.array([[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    out = F.transform(pts, _pose(90.0, [0.0, 0.0, 2.0]))
    np.testing.assert_allclose(out[0], [0.0, 1.0, 2.0], atol=1e-15)
    assert np.isnan(out[1]).all()
    with pytest.raises(ValueError, match="rigid"):
        F.transform(pts, np.diag([2.0, 1.0, 1.0, 1.0]))


def test_voxel_average_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (3000, 3))
    avg, counts = F.voxel_average(pts, voxel_m=0.01)
    groups: dict[tuple[int, ...], list[np.ndarray]] = defaultdict(list)
    for p in pts:
        groups[tuple(np.floor(p / 0.01).astype(int))].append(p)
    assert avg.shape[0] == len(groups) == counts.size and counts.sum() == pts.shape[0]
    expected = {k: (np.mean(v, axis=0), len(v)) for k, v in groups.items()}
    for a, c in zip(avg, counts, strict=True):
        mean, n = expected[tuple(np.floor(a / 0.01).astype(int))]
        np.testing.assert_allclose(a, mean, atol=1e-15)
        assert c == n


def test_merge_averages_duplicates_and_keeps_bookkeeping():
    rng = np.random.default_rng(1)
    base = rng.uniform(-1.0, 1.0, (500, 3))  # sparse: ~1 point per 16 cm^3, voxels of 1 mm
    pose = _pose(30.0, [0.1, -0.2, 0.3])
    # the same surface points seen by a second capture from another pose, plus tiny noise
    second = F.transform(base, np.linalg.inv(pose)) + rng.normal(0.0, 1e-5, base.shape)
    second[7] = np.nan  # a spot without signal
    fused, info = F.merge([base, second], [np.eye(4), pose], voxel_m=0.001, outlier_nb=0)
    assert info.n_nonfinite == 1 and info.n_input == 999
    # a duplicate pair falls into one 1 mm voxel unless a voxel face passes between its points:
    # probability 3 x E|delta| / voxel = 3 x sqrt(2/pi) x 1e-5 m / 1 mm = 2.4 % per pair, so
    # 12 +- 3.5 of the 499 pairs split (bound at 4 sigma above)
    assert 500 <= info.n_after_voxel <= 527
    assert info.counts.sum() == 999 and set(np.unique(info.counts)) <= {1, 2}
    assert info.capture_index.shape == (fused.shape[0],)
    merged = info.counts == 2
    assert np.all(
        info.capture_index[merged] == 0
    )  # a merged point is named after its first capture
    assert fused.shape[0] == info.n_output == info.n_after_voxel


def test_merge_removes_an_outlier():
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(0, 1, 2000), rng.uniform(0, 1, 2000), np.zeros(2000)])
    stray = np.array([[0.5, 0.5, 0.4]])
    fused, info = F.merge([plane, stray], np.broadcast_to(np.eye(4), (2, 4, 4)), voxel_m=None)
    assert info.n_outliers >= 1
    assert not np.any(np.all(np.isclose(fused, stray), axis=1))
    assert info.n_after_voxel == info.n_input == 2001


def test_merge_bad_input():
    good = np.zeros((5, 3)) + np.arange(5)[:, None]
    with pytest.raises(ValueError, match=r"clouds\[1\] has no finite point"):
        F.merge(
            [good, np.full((4, 3), np.nan)], np.broadcast_to(np.eye(4), (2, 4, 4)), voxel_m=0.01
        )
    with pytest.raises(ValueError, match=r"clouds\[1\] has no finite point"):
        F.merge([good, np.zeros((0, 3))], np.broadcast_to(np.eye(4), (2, 4, 4)), voxel_m=0.01)
    with pytest.raises(ValueError, match="poses has 1 poses but there are 2 captures"):
        F.merge([good, good], [np.eye(4)], voxel_m=0.01)
    with pytest.raises(ValueError, match="voxel_m"):
        F.merge([good], [np.eye(4)], voxel_m=-1.0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        F.merge([np.zeros((4, 2))], [np.eye(4)], voxel_m=0.01)


def test_merge_refuses_a_registration_that_did_not_converge():
    good = np.random.default_rng(3).uniform(0, 1, (50, 3))
    result = RegistrationResult(
        poses=np.broadcast_to(np.eye(4), (2, 4, 4)).copy(),
        converged=False,
        fitness=0.0,
        inlier_rmse_m=float("nan"),
        iterations=1,
        time_s=0.0,
        backend="test",
        message="no overlap",
    )
    with pytest.raises(ValueError, match="did not converge"):
        F.merge([good, good], result, voxel_m=0.01)
    fused, _ = F.merge([good, good], result, voxel_m=0.01, outlier_nb=0, allow_unconverged=True)
    assert fused.shape[0] == 50


def test_write_ply_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(300, 3))
    path = F.write_ply(tmp_path / "fused.ply", pts)
    back = F.read_points(path)
    np.testing.assert_allclose(back, pts, rtol=0, atol=1e-12)  # doubles in, doubles out
    assert os.listdir(tmp_path) == ["fused.ply"]  # no temporary left behind
    ascii_path = F.write_ply(tmp_path / "fused_ascii.ply", pts[:5], binary=False)
    assert ascii_path.read_text().startswith("ply")


def test_write_ply_failure_keeps_the_old_file(tmp_path, monkeypatch):
    path = F.write_ply(tmp_path / "fused.ply", np.zeros((3, 3)))
    before = path.read_bytes()
    monkeypatch.setattr(o3d.io, "write_point_cloud", lambda *a, **k: False)
    with pytest.raises(OSError, match="could not write"):
        F.write_ply(path, np.ones((4, 3)))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["fused.ply"]


def test_write_ply_bad_paths(tmp_path):
    with pytest.raises(ValueError, match=r"\.ply"):
        F.write_ply(tmp_path / "fused.pcd", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="does not exist"):
        F.write_ply(tmp_path / "missing" / "fused.ply", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="no such file"):
        F.read_points(tmp_path / "absent.ply")

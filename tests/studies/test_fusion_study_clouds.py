"""The fusion_rotation study writes its fused clouds into its results folder (issue 21, item 5):
``clouds/fused_<case>_<backend>.ply``, the very clouds its figures measure, written atomically.

A small turntable run (4 captures 30 deg apart, the stage back-end only) of the experiment's
own settings: about 8 s.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    from tofeval.runner.experiment import load_experiment
    from tofeval.runner.run import run_experiment

    tmp = tmp_path_factory.mktemp("fr")
    text = (ROOT / "experiments" / "fusion_rotation.toml").read_text(encoding="utf-8")
    changes = [("[fusion.pan]\n", "[fusion.pan]\nenabled = false\n"),
               ("step_deg = 10.0 ", "step_deg = 30.0 "),
               ('backends = ["stage_constrained", "open3d_multiway"]',
                'backends = ["stage_constrained"]'),
               ("surface_samples = 60000", "surface_samples = 2000"),
               ("task_files = true", "task_files = false")]
    for old, new in changes:
        assert old in text, old
        text = text.replace(old, new, 1)
    text, n = re.subn(r"(\[fusion\.turntable\][^\[]*?)n_captures = 36\ncounts = \[[^\]]*\]",
                      r"\1n_captures = 4\ncounts = [4]", text, flags=re.S)
    assert n == 1
    path = tmp / "fr.toml"
    path.write_text(text, encoding="utf-8")
    cfg = load_experiment(path)
    folder = run_experiment(cfg, tmp / "out")
    return cfg, folder


def test_the_fused_clouds_are_in_the_results_folder(small_run):
    import open3d as o3d

    from tofeval.cli.fuse_outputs import mesh_distances
    from tofeval.studies.fusion_rotation import case_setup

    cfg, folder = small_run
    clouds = folder / "clouds"
    names = sorted(p.name for p in clouds.iterdir())
    # no temporary file left beside them (each written atomically)
    assert names == ["fused_turntable_stage_constrained.ply", "fused_turntable_true_poses.ply"]
    results = json.loads((folder / "results.json").read_text(encoding="utf-8"))
    setup = case_setup(cfg.fusion, cfg.model, "turntable", cfg.experiment.seed)
    for name in names:
        pc = o3d.t.io.read_point_cloud(str(clouds / name)).point
        pts = pc.positions.numpy().astype(np.float64)
        assert results["clouds"][name]["points"] == len(pts) > 500
        assert set(np.unique(pc["capture_index"].numpy())) == set(range(4))
        assert pc["count"].numpy().min() >= 1
        # normals face the camera of their own capture (views up to 90 deg round the object:
        # toward capture 0's camera alone, a third of those of the last view point inward)
        n = pc.normals.numpy().astype(np.float64)
        good = np.isfinite(n).all(axis=1)
        assert n.shape == pts.shape and good.mean() > 0.8
        idx = pc["capture_index"].numpy().ravel()
        centres = setup.true_poses[idx, :3, 3]
        facing = np.einsum("ij,ij->i", n[good], centres[good] - pts[good]) > 0
        assert facing.mean() > 0.99, facing.mean()
        # the clouds lie on the object in the reference frame; the registered one is the cloud
        # whose RMS distance to the mesh the study reports (float32 positions: 0.1 um)
        d, _ = mesh_distances(pts, setup.scene.mesh)
        rms = float(np.sqrt(np.mean(d**2)))
        assert rms < 0.005, (name, rms)
        if "stage_constrained" in name:
            want = results["cases"]["turntable"]["stage_constrained"]["fused_rms_m"]
            assert rms == pytest.approx(want, rel=1e-3, abs=1e-6)


def test_the_report_gives_the_angles_information_bound(small_run):
    """The Cramer-Rao bound of every capture's angle (metrics.rotation_angle_crb_deg, tested
    against ray casts and Monte Carlo in tests/metrics) is in the angle table, and the case's
    summary and report sentence are computed from exactly those figures."""
    import pandas as pd

    cfg, folder = small_run
    results = json.loads((folder / "results.json").read_text(encoding="utf-8"))
    case = results["cases"]["turntable"]
    angles = pd.read_csv(folder / "angle_errors.csv")
    crb = angles[angles["backend"] == "stage_constrained"].sort_values("capture")["crb_deg"]
    assert np.isnan(crb.iloc[0]) and np.isfinite(crb.iloc[1:]).all()  # capture 0: the reference
    vals = crb.iloc[1:].to_numpy()
    assert case["angle_crb_median_deg"] == pytest.approx(np.median(vals), rel=1e-9)
    assert case["angle_crb_max_deg"] == pytest.approx(vals.max(), rel=1e-9)
    enc = cfg.fusion.turntable.errors.angle_noise_deg
    bound = np.sqrt(np.mean(1.0 / (1.0 / vals**2 + 1.0 / enc**2)))
    assert case["angle_bound_rms_deg"] == pytest.approx(bound, rel=1e-9)
    # ~280 spots of ~2.4 mm on a 25 cm object: tenths of a degree, below the encoder's sigma
    assert 0.02 < case["angle_crb_median_deg"] < 0.5
    assert 1e-3 < case["range_sigma_m"] < 5e-3
    reg = case["stage_constrained"]
    errs = angles[angles["backend"] == "stage_constrained"].sort_values("capture")["error_deg"]
    free = float(np.sqrt(np.mean(errs.iloc[1:].to_numpy() ** 2)))  # capture 0: the reference
    assert reg["angle_error_rms_free_deg"] == pytest.approx(free, rel=1e-9)
    assert reg["angle_rms_over_bound"] == pytest.approx(free / bound, rel=1e-9)
    report = (folder / "report.md").read_text(encoding="utf-8")
    assert f"median {case['angle_crb_median_deg']:.4f} deg" in report
    assert f"({reg['angle_rms_over_bound']:.2f} x the bound)" in report


def test_the_bound_summary_of_uninformative_captures_and_a_perfect_encoder():
    from tofeval.studies.fusion_rotation import _bound_summary

    # a capture that tells nothing of its angle counts with the encoder's sigma
    s = _bound_summary([0.1, float("inf"), float("nan")], 0.2, 0.002)
    assert s["angle_crb_uninformative"] == 1 and s["angle_crb_max_deg"] is None
    post = [1 / np.sqrt(1 / 0.1**2 + 1 / 0.2**2), 0.2]
    assert s["angle_bound_rms_deg"] == pytest.approx(np.sqrt(np.mean(np.square(post))))
    # a perfect encoder: nothing to estimate
    assert _bound_summary([0.1, 0.3], 0.0, 0.002)["angle_bound_rms_deg"] == 0.0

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

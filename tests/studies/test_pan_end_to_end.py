"""The issue's main case on pipeline captures: 36 sparse captures, 0.2 deg angle noise,
misaligned axis.

Tolerances and where they come from:

- angles: the issue asks for every angle within 0.02 deg. These captures carry about 2300
  valid spots each with 4.4 mm RMS range noise (3-6 mm with the spot's amplitude). The
  Cramer-Rao bound of each angle, with the surfaces unknown (two walls and the floor fitted
  jointly with the stage), is 0.005-0.009 deg (0.0073 deg RMS), so the largest of 35 errors is
  expected near 2.5-3 sigma: 0.02-0.025 deg. The spot positions are not biased (measured against
  the simulator's exact spot images: 0.0003 % scale over the field, noise-free error < 0.005 px);
  with exact ranges the angles come out within 0.001 deg. With 16 anchors per residual the
  back-end comes close to that bound: max 0.015 deg (RMS 0.007) on these captures, 0.012-0.030
  deg over five noise realisations (with the former 4 anchors: 0.02-0.039 deg and an axis off
  by 0.12-0.2 deg, an error growing along the pan because each capture was tied only to its
  neighbours in the interleave).
  Bounds: max 0.03 deg (3.7 sigma of the bound), RMS 0.012 deg (1.6 x the bound).
- fused accuracy: the RMS distance of the fused points to the mesh must not exceed one
  capture's (median over captures) by more than 5 % (the RMS over ~2000 points has a relative
  Monte-Carlo error of ~2 %, the outlier filter only removes points).
- density: the issue's 0.9 x the number of captures in the region every capture sees (the
  interleaved pan puts no two spots on the same place there).
- time: the issue's 30 s, on CPU time (the machine is shared).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from fusion.registration import FusionWarning, Open3DMultiway
from fusion.stage_constrained import StageConstrained


@pytest.fixture(scope="module")
def stage_result(pan, experiment):
    from tofeval.studies.fusion_rotation import make_backend

    setup, clouds = pan
    reg = make_backend("stage_constrained", experiment.fusion.registration, "camera_on_stage",
                       anchors_per_point=experiment.fusion.pan.anchors_per_point)
    assert isinstance(reg, StageConstrained)
    return reg.register(clouds, stage=setup.nominal_stage, angles_deg=setup.nominal_deg)


def test_captures_are_sparse_pipeline_clouds(pan):
    setup, clouds = pan
    assert len(clouds) == 36
    counts = [c.shape[0] for c in clouds]
    assert min(counts) > 1500  # "a few thousand spots each" of the 2700-spot lattice
    assert max(counts) <= 45 * 60
    prior_err = setup.nominal_deg - setup.true_rel_deg
    assert np.abs(prior_err).max() > 0.3  # the test would be empty with a good encoder
    assert setup.true_stage.axis_angle_to_deg(setup.nominal_stage) == pytest.approx(0.5, abs=1e-9)


def test_stage_constrained_recovers_angles_and_axis(pan, stage_result):
    setup, _ = pan
    res = stage_result
    assert res.converged, res.message
    err = res.angles_deg - res.angles_deg[0] - setup.true_rel_deg
    # the target: every angle within 0.02 deg (4 frames per stop: 1.8 mm range noise;
    # 5 other noise seeds gave a worst error of 0.0085-0.0185 deg, RMS 0.003-0.009)
    assert np.abs(err).max() < 0.02, np.round(err, 4)
    assert np.sqrt(np.mean(err**2)) < 0.01
    # axis: bound 0.006-0.013 deg and 0.1-0.4 mm; measured 0.033 deg and 0.6 mm (of 0.5 deg, 3 mm)
    assert res.stage.axis_angle_to_deg(setup.true_stage) < 0.1
    assert setup.true_stage.axis_distance_to_m(res.stage) < 1.5e-3
    assert res.cpu_time_s < 30.0


def test_fused_accuracy_and_density_gain(pan, stage_result, experiment):
    from tofeval.studies.fusion_rotation import _Truth, fused_figures

    setup, clouds = pan
    truth = _Truth(setup, experiment.model.camera.intrinsics(), experiment.fusion)
    single = np.median([np.sqrt(np.mean(truth.distance(c @ t[:3, :3].T + t[:3, 3]) ** 2))
                        for c, t in zip(clouds, setup.true_poses, strict=True)])
    got = fused_figures(truth, clouds, stage_result.poses, experiment.fusion)
    assert got["fused_rms_m"] <= 1.05 * single, (got["fused_rms_m"], single)
    assert got["single_region_points"] > 200
    assert got["density_gain"] >= 0.9 * 36
    assert got["density_gain"] <= 36 * 1.02  # merging cannot invent points
    assert got["fused_spacing_m"] < 0.5 * np.median(
        [np.mean(np.sort(np.linalg.norm(c[:, None] - c[None, :200], axis=2), axis=0)[1])
         for c in clouds[:1]])
    # coverage grows with the captures: one capture covers far less of the region's surface
    one = fused_figures(truth, clouds[:1], setup.true_poses[:1], experiment.fusion)
    assert got["coverage"] > 2.0 * one["coverage"]


def test_open3d_baseline_is_finite_and_rigid(pan):
    setup, clouds = pan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FusionWarning)  # recorded, not required
        res = Open3DMultiway().register(clouds[:12], stage=setup.nominal_stage,
                                        angles_deg=setup.nominal_deg[:12])
    rot = res.poses[:, :3, :3]
    assert np.isfinite(res.poses).all()
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot),
                               np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)

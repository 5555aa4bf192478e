"""An object on a turntable seen from all sides (coverage), 12 sparse captures, misaligned axis.

Tolerances: the Cramer-Rao bound of each angle against a perfect model is 0.015-0.03 deg here
(about 1100 spots of 2 mm noise on a 30 cm object). The measured errors are larger, 0.1-0.2 deg,
and change with the normal and correspondence settings: with 1 cm between spots, the small
curved parts (a 5 cm cylinder, an 8 cm ball) and the box edges bias the point-to-plane
residuals. The bound below (0.3 deg, a quarter of the 1.2 deg prior error) is that measured
figure with a margin, not a noise-limited tolerance; the axis, which all captures share, comes out
far better (0.02-0.06 deg measured, bound 0.1 deg).
"""

from __future__ import annotations

import warnings

import numpy as np
import open3d as o3d
import pytest
from fusion_scene import Scene, _box, spot_captures, spot_directions

import fusion as F

AXIS_POINT = np.array([0.0, 0.0, 1.2])


def _object() -> o3d.geometry.TriangleMesh:
    parts = [
        _box((0.3, 0.25, 0.2), AXIS_POINT + np.array([0.02, 0.1, 0.0]), 20.0),
        _box((0.1, 0.3, 0.1), AXIS_POINT + np.array([-0.1, -0.15, 0.05]), -10.0),
    ]
    ball = o3d.geometry.TriangleMesh.create_sphere(0.08, 40)
    ball.translate(AXIS_POINT + np.array([0.08, -0.1, -0.06]))
    cyl = o3d.geometry.TriangleMesh.create_cylinder(0.05, 0.2, 40)
    cyl.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle([np.pi / 2, 0, 0]), [0, 0, 0])
    cyl.translate(AXIS_POINT + np.array([-0.05, 0.05, 0.1]))
    mesh = parts[0]
    for p in [*parts[1:], ball, cyl]:
        mesh += p
    return mesh


@pytest.fixture(scope="module")
def turntable():
    rng = np.random.default_rng(3)
    mesh = _object()
    nominal_stage = F.RotationStage([0.0, -1.0, 0.0], AXIS_POINT, mode="object_on_turntable")
    true_stage = nominal_stage.perturbed(tilt_deg=1.0, shift_m=0.005, seed=4)
    nominal = np.arange(12) * 30.0
    true = F.noisy_angles(nominal, sigma_deg=0.5, seed=5)
    rel = true - true[0]
    dirs = spot_directions(60, 45, 0.5, 9.46)  # 30 x 22 deg, ~1 cm between spots at 1.2 m
    clouds = []
    for angle in rel:  # the object turned by +angle in front of the fixed camera
        turned = o3d.geometry.TriangleMesh(mesh).transform(np.linalg.inv(true_stage.pose(angle)))
        clouds += spot_captures(Scene(turned), np.eye(4)[None], dirs, sigma_m=0.002, rng=rng)
    return Scene(mesh), clouds, nominal_stage, true_stage, nominal, rel


def _angle_errors(poses, rel, hint):
    fit = F.fit_stage_to_poses(poses, mode="object_on_turntable", axis_hint=hint)
    err = (fit.angles_deg - fit.angles_deg[0] - rel + 180.0) % 360.0 - 180.0
    return err, fit.stage


def test_turntable_stage_constrained(turntable):
    scene, clouds, nominal_stage, true_stage, nominal, rel = turntable
    prior_err = np.abs(nominal - rel).max()
    assert prior_err > 1.0
    res = F.StageConstrained().register(clouds, stage=nominal_stage, angles_deg=nominal)
    assert res.converged, res.message
    err = (res.angles_deg - rel + 180.0) % 360.0 - 180.0
    assert np.abs(err).max() < 0.3
    assert res.stage.axis_angle_to_deg(true_stage) < 0.1
    assert true_stage.axis_distance_to_m(res.stage) < 1e-3
    fused, _ = F.merge(clouds, res, voxel_m=0.001)
    assert np.sqrt(np.mean(scene.distance(fused) ** 2)) < 0.002


def test_turntable_open3d_baseline_with_loop_closure(turntable):
    """The baseline around a full turn: recorded, bounded by the prior (0.36 deg measured)."""
    _, clouds, nominal_stage, _, nominal, rel = turntable
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", F.FusionWarning)
        res = F.Open3DMultiway(neighbours=2, loop_closure=True).register(
            clouds, stage=nominal_stage, angles_deg=nominal
        )
    assert np.isfinite(res.poses).all()
    assert any(j < i for i, j in res.details["pair_fitness"])  # a wrap-around (loop) edge exists
    err, _ = _angle_errors(res.poses, rel, nominal_stage.axis_direction)
    assert np.abs(err).max() < np.abs(nominal - rel).max()


def test_study_turntable_converges_and_reports_its_information_limit(experiment):
    """The experiment's 36 pipeline captures of its turntable (the study's own noise streams).

    The angles wander inside their own uncertainty (moves of 0.1-0.2 mm for 30 iterations at a
    1.3 mm residual sigma): the back-end must call that a limit cycle, not run out of
    iterations. The formal standard error of one angle from these captures alone is 0.26 deg
    (median; the tests' pan: 0.003 deg, matching its real errors). What no registration can
    beat: the Cramer-Rao bound of each angle against the exact mesh, median 0.129 deg (largest
    0.27), and with the encoder's 0.2 deg as a prior an RMS error of 0.111 deg; so no estimator
    places these angles to 0.02 deg. Measured: RMS 0.226 deg (2.0 x that bound), worst 0.51
    deg, against the encoder's 0.66 deg. Bounds: the bound above 0.05 deg (the captures' own
    information, not the back-end's), the RMS within 3 x it (the back-end's efficiency).
    """
    from tofeval.runner.run import task_seed
    from tofeval.studies import fusion_rotation as fr

    model, study, seed = experiment.model, experiment.fusion, experiment.experiment.seed
    setup = fr.case_setup(study, model, "turntable", seed)
    t_int = fr.locked_exposure(model, study, "turntable", seed)
    n = study.turntable.n_captures
    clouds = [fr.simulate_capture(model, study, "turntable", i, seed=seed,
                                  integration_time_s=t_int,
                                  noise_seed=np.random.default_rng(task_seed(seed, "captures", i)))
              for i in range(n)]
    reg = fr.make_backend("stage_constrained", study.registration, "object_on_turntable",
                          anchors_per_point=study.turntable.anchors_per_point)
    res = reg.register(clouds, stage=setup.nominal_stage, angles_deg=setup.nominal_deg)
    assert res.converged, res.message
    assert res.iterations < reg.max_outer_iterations
    err = (res.angles_deg - res.angles_deg[0] - setup.true_rel_deg + 180.0) % 360.0 - 180.0
    prior = np.abs(setup.nominal_deg - setup.true_rel_deg).max()
    assert np.abs(err).max() < 0.75 * prior, (err, prior)
    formal = np.median([v for v in res.details["uncertainty"]["angle_sigma_deg"][1:]])
    assert 0.1 < formal < 0.5, formal
    crb, _ = fr._Truth(setup, model.camera.intrinsics(), study).angle_bounds(clouds)
    assert np.median(crb[1:]) > 0.05, crb
    enc = study.turntable.errors.angle_noise_deg
    bound = np.sqrt(np.mean(1.0 / (1.0 / crb[1:] ** 2 + 1.0 / enc**2)))
    assert np.sqrt(np.mean(err[1:] ** 2)) < 3.0 * bound, (err, bound)

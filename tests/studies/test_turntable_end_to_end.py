"""An object on a turntable, 18 pipeline captures 20 deg apart: converge from the prior, cover it.

Honest targets. Each capture holds ~280 spots (18 mm apart at 0.9 m) of a 25 cm object with
2.6 mm range noise: the Cramer-Rao bound of each angle against the exact mesh is 0.10-0.23 deg
(median 0.14; measured for the experiment's 36 captures), as large as the encoder's 0.2 deg, so
no registration can recover the angles much better than the encoder. What the captures do
measure is the shared axis (bound 0.006 deg, 0.04 mm) and the surface. Targets: convergence from
the nominal stage (the back-end holds the angles near the prior where the data are weak),
angles no worse than the encoder, the axis closer than its 0.5 deg / 3 mm prior error, the
coverage of the true poses. Measured here: angle RMS 0.18 deg (encoder 0.27), axis 0.21 deg and
2.2 mm, coverage 0.934 (true poses 0.930), fused RMS 1.83 mm against 1.47 mm for one capture
(the axis error shows; with the experiment's 36 captures: 1.53 against 1.48 mm, axis 0.10 deg
and 0.9 mm). Bounds: those figures with margins (fused RMS 1.4 x one capture).
"""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def turntable(experiment):
    from tofeval.studies import fusion_rotation as fr
    from tofeval.studies.fusion_rotation import FusionStudyConfig

    data = experiment.fusion.model_dump()
    data["turntable"] |= {"n_captures": 18, "step_deg": 20.0, "counts": [18]}
    study = FusionStudyConfig.model_validate(data)
    model, seed = experiment.model, experiment.experiment.seed
    setup = fr.case_setup(study, model, "turntable", seed)
    t_int = fr.locked_exposure(model, study, "turntable", seed)
    clouds = [fr.simulate_capture(model, study, "turntable", i, seed=seed,
                                  integration_time_s=t_int,
                                  noise_seed=np.random.default_rng([seed, 100 + i]))
              for i in range(18)]
    return study, setup, clouds


def test_turntable_converges_from_the_prior_and_covers_the_object(turntable, experiment):
    from tofeval.studies.fusion_rotation import _angle_errors, _Truth, fused_figures, make_backend

    study, setup, clouds = turntable
    assert min(c.shape[0] for c in clouds) > 150
    reg = make_backend("stage_constrained", study.registration, "object_on_turntable",
                       anchors_per_point=study.turntable.anchors_per_point)
    res = reg.register(clouds, stage=setup.nominal_stage, angles_deg=setup.nominal_deg)
    assert res.converged, res.message
    # converged is checked against a residual the back-end did not optimise: the captures
    # agree better than at the prior (leave-one-out surface RMS, no ground truth)
    assert res.details["agreement_rms_m"] < res.details["prior_agreement_rms_m"]
    err, stage = _angle_errors(res, setup, 18)
    prior = setup.nominal_deg - setup.true_rel_deg
    # what the registration must reach, not what the prior already has: a back-end that
    # returns the prior fails every one of these (measured: angles 0.67 x the encoder's RMS,
    # axis direction 0.42 x and position 0.73 x the prior's errors)
    assert np.sqrt(np.mean(err**2)) <= 0.85 * np.sqrt(np.mean(prior**2)), (err, prior)
    prior_tilt = setup.nominal_stage.axis_angle_to_deg(setup.true_stage)
    prior_shift = setup.true_stage.axis_distance_to_m(setup.nominal_stage)
    assert stage.axis_angle_to_deg(setup.true_stage) <= 0.6 * prior_tilt
    assert setup.true_stage.axis_distance_to_m(stage) <= 0.9 * prior_shift
    truth = _Truth(setup, experiment.model.camera.intrinsics(), study)
    got = fused_figures(truth, clouds, res.poses, study)
    ideal = fused_figures(truth, clouds, setup.true_poses, study)
    single = np.median([np.sqrt(np.mean(truth.distance(c @ t[:3, :3].T + t[:3, 3]) ** 2))
                        for c, t in zip(clouds, setup.true_poses, strict=True)])
    assert got["fused_rms_m"] <= 1.4 * single, (got["fused_rms_m"], single)
    assert got["coverage"] >= 0.97 * ideal["coverage"], (got["coverage"], ideal["coverage"])
    one = fused_figures(truth, clouds[:1], setup.true_poses[:1], study)
    assert got["coverage"] > 1.5 * one["coverage"]  # seen from all sides

"""The spot positions that the fusion relies on: pipeline (u, v) and xyz against the exact spots.

Issue 4's pan once showed angle errors growing with the pan angle, like a 0.14 % scale error of
the spot directions, and a sub-pixel centroid bias was suspected. Measured here, noise-free (only
saturation and the emitter offset switched on): the simulator knows where every spot lands (its
3-D point, projected with the camera model), the spot pipeline finds it from the raw frame.
Analytic expectation: the log-parabola estimator is exact for a point-sampled Gaussian and
within 1e-3 px of a pixel-integrated one of sigma >= 0.8 px (``spots.select_spots``); the
lattice's neighbour tails at 4.6 px pitch add a few 1e-3 px. A 0.14 % scale is 0.14 px at
100 px from the centre; the bounds below are 100x below that. (What the pan's angle errors really
came from: the registration, see ``test_pan_end_to_end.py``.)
"""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_synth import seen_surface_points, truth_subset
from scipy.spatial import cKDTree


@pytest.mark.parametrize("tilt_y_deg", [0.0, 30.0])
def test_spot_positions_are_unbiased_over_the_field(tilt_y_deg):
    from tofeval.conditions import Conditions
    from tofeval.config import TofConfig
    from tofeval.device import Device
    from tofeval.pipeline.frame import process_frame
    from tofeval.sim.scene import Plane
    from tofeval.sim.simulate import Simulator, auto_exposure

    cfg = TofConfig.model_validate({"light": {"kind": "spots"},
                                    "effects": {"enabled": ["saturation", "parallax"]}})
    sim = Simulator(cfg)
    scene = Plane(2.0, 0.0, tilt_y_deg)
    cond = Conditions(distance_m=2.0, tilt_y_deg=tilt_y_deg,
                      integration_time_s=cfg.exposure.integration_time_max_s)
    _, cond = auto_exposure(sim, cond, scene=scene)
    frame = sim.frame(cond, seed=1, scene=scene)
    res = process_frame(frame.raw, Device.from_config(cfg), config=cfg.pipeline)
    intr = cfg.camera.intrinsics()
    truth = frame.spots
    inside = truth.in_image(intr, 3)
    dist, j = cKDTree(np.column_stack([truth.u[inside], truth.v[inside]])).query(
        np.column_stack([res.u, res.v]))
    found = res.valid & (dist < 1.0)
    assert found.sum() > 0.7 * inside.sum()  # the tilted wall leaves the field on one side
    tu, tv = truth.u[inside][j[found]], truth.v[inside][j[found]]
    du, dv = res.u[found] - tu, res.v[found] - tv
    x, y = tu - intr.cx, tv - intr.cy
    r = np.hypot(x, y)
    radial = (du * x + dv * y) / np.maximum(r, 1e-9)
    far = r > 20
    scale = np.sum(radial[far] * r[far]) / np.sum(r[far] ** 2)  # least squares: radial = s r
    assert abs(scale) < 1.4e-5, scale  # measured -2e-6 (0.0002 %)
    assert abs(du.mean()) < 2e-3 and abs(dv.mean()) < 2e-3
    assert np.abs(np.r_[du, dv]).max() < 0.02  # measured 0.005 px
    # the points: on the surface point the peak pixel sees (docs/physics.md section 5.1; range
    # exact noise-free, the ray's error that of (u, v) and of the spot width read off the image)
    k = np.flatnonzero(inside)[j[found]]
    seen = seen_surface_points(truth_subset(truth, k), res.row[found], res.col[found], intr,
                               scene)
    err = np.linalg.norm(res.xyz[found] - seen, axis=1)
    assert np.sqrt(np.mean(err**2)) < 1e-4, np.sqrt(np.mean(err**2))

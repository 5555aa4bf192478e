"""Normals from the fused model (``StageConstrained(normals="fused")``, issue 21 item 3): the bias
that a sparse capture's own normals leave on a small curved object, removed.

The scene: the fusion study's turntable object (plinth, box, ball of 5 cm, cone; tofeval.sim's
``turntable_object``) at 0.9 m, 36 views 10 deg apart on a misaligned stage (0.5 deg tilt, 3 mm
shift, 0.2 deg encoder noise), spots 1.15 deg apart (18 mm on the object), ranges *without
noise*: every angle error left is the back-end's own bias. A capture's own normals come from 8
spots within 45 mm, which on the ball and the cone tilt by up to ~10 deg where the patch is
lopsided; a point-to-plane residual with that normal is off by the tilt times the spots'
tangential offset. The fused model (all views at the current poses) puts ~6-16 points within
12 mm of each spot.

Measured on this scene: own normals RMS 0.100 deg, worst 0.196 deg; fused normals RMS 0.0006
deg, worst 0.0014 deg (on the study's noise-free pipeline captures of the same object: own
0.078 / 0.153, fused 0.0039 / 0.0129, the mesh's exact normals 0.0026 / 0.0053). Bounds: the
fused worst below the issue's 0.02 deg; the own normals' RMS above 0.03 deg (the bias the fused
ones remove, so that a back-end that ignores ``normals`` fails). Planted and caught: fused
normals not turned back into each capture's frame; fused normals fitted once, at the prior.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from fusion_scene import Scene, spot_captures, spot_directions

import fusion as F


@pytest.fixture(scope="module")
def noise_free_turntable():
    from tofeval.sim.scenes_fusion import turntable_object

    tt = turntable_object(distance_m=0.9, elevation_deg=25.0)
    mesh = tt.mesh.mesh
    nominal = F.RotationStage(tt.axis_direction, tt.axis_point_m, mode="object_on_turntable")
    true = nominal.perturbed(tilt_deg=0.5, shift_m=0.003, seed=4)
    nominal_deg = np.arange(36) * 10.0
    rel = F.noisy_angles(nominal_deg, sigma_deg=0.2, seed=5)
    rel = rel - rel[0]
    dirs = spot_directions(60, 45, 1.15, 0.0)
    rng = np.random.default_rng(0)
    clouds = []
    for angle in rel:  # the object turned by +angle in front of the fixed camera
        turned = o3d.geometry.TriangleMesh(mesh).transform(np.linalg.inv(true.pose(angle)))
        clouds += spot_captures(Scene(turned), np.eye(4)[None], dirs, sigma_m=1e-9, rng=rng)
    return clouds, nominal, true, nominal_deg, rel


def _errors(res, rel):
    return ((res.angles_deg - res.angles_deg[0] - rel + 180.0) % 360.0 - 180.0)[1:]


def _register(data, normals: str):
    clouds, nominal, _, nominal_deg, _ = data
    reg = F.StageConstrained(mode="object_on_turntable", loss="cauchy", anchors_per_point=4,
                             angle_sigma_deg=0.2, normals=normals)
    res = reg.register(clouds, stage=nominal, angles_deg=nominal_deg)
    assert res.converged, res.message
    return res


def test_fused_normals_remove_the_bias_of_a_captures_own(noise_free_turntable):
    rel = noise_free_turntable[4]
    assert min(c.shape[0] for c in noise_free_turntable[0]) > 150
    own = _errors(_register(noise_free_turntable, "capture"), rel)
    fused_res = _register(noise_free_turntable, "fused")
    fused = _errors(fused_res, rel)
    assert np.sqrt(np.mean(own**2)) > 0.03, own
    assert np.abs(fused).max() < 0.02, fused
    assert fused_res.details["normals"] == "fused"
    true = noise_free_turntable[2]
    assert fused_res.stage.axis_angle_to_deg(true) < 0.05


def test_normals_option_is_checked():
    with pytest.raises(ValueError, match="normals"):
        F.StageConstrained(normals="mesh")

"""Real data: the two Stanford-bunny turntable scans of PCL's registration tests.

PCL's reference transform (bun0 -> bun4) is a rotation of exactly 0.6 rad (34.38 deg) about the
y axis, with no tilt; the scans are labelled 45 deg apart. Every registration below starts from
the nominal 45 deg stage prior: a rotation about the vertical (y) axis through the centroid of
bun0 (the axis point of a turntable is not known a priori; PCL's transform puts it about 5 cm
from that centroid).

Measured (see the report): with the axis held vertical, the model PCL's transform assumes, the
stage-constrained registration lands within 0.0091 of it per entry. Registrations free to tilt
the axis (6-dof ICP, or the stage with a free axis direction) agree with PCL's angle about y to
0.1-0.2 deg but find a 0.9-1.6 deg tilt of the axis, which PCL's idealised transform does not
have; those differ from it by 0.013-0.018 in the two tilt entries, so they are checked to 0.02
(PCL's own test accepts 0.1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import fusion as F

DATA = Path(__file__).resolve().parents[1] / "data" / "pcl-bunny"
PCL_BUN0_TO_BUN4 = np.array(
    [
        [0.825336, 0.000000, -0.564642, 0.037267],
        [0.000000, 1.000000, 0.000000, 0.000000],
        [0.564642, 0.000000, 0.825336, 0.038325],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


@pytest.fixture(scope="module")
def bunny():
    bun0 = F.read_points(DATA / "bun0.pcd")
    bun4 = F.read_points(DATA / "bun4.pcd")
    # bun4 is bun0's object turned on the turntable; +45 deg about -y maps onto PCL's sign
    stage = F.RotationStage([0.0, -1.0, 0.0], bun0.mean(axis=0), mode="object_on_turntable")
    return bun0, bun4, stage


def _y_angle_deg(t: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(t[:3, :3]).as_rotvec()[1]))


def test_data_as_described(bunny):
    bun0, bun4, stage = bunny
    assert bun0.shape == (397, 3) and bun4.shape == (361, 3)
    # the prior is far from PCL's transform (about 10 deg): the test is not trivial
    prior = np.linalg.inv(stage.pose(45.0))
    assert np.abs(prior - PCL_BUN0_TO_BUN4).max() > 0.1
    assert _y_angle_deg(PCL_BUN0_TO_BUN4) == pytest.approx(-np.rad2deg(0.6), abs=1e-3)


def test_stage_with_vertical_axis_recovers_pcl_transform(bunny):
    bun0, bun4, stage = bunny
    # the Stanford scans are not in camera frames centred on the sensor: pick the 3-D nearest
    # correspondences, not the ray-based ones meant for ToF captures
    reg = F.StageConstrained(fit_axis_direction=False, selection="nearest")
    res = reg.register([bun0, bun4], stage=stage, angles_deg=[0.0, 45.0])
    assert res.converged, res.message
    bun0_to_bun4 = np.linalg.inv(res.poses[1])
    assert np.abs(bun0_to_bun4 - PCL_BUN0_TO_BUN4).max() < 0.01
    assert res.angles_deg[1] == pytest.approx(np.rad2deg(0.6), abs=0.7)


def test_free_axis_registrations_agree_with_pcl_angle(bunny):
    bun0, bun4, stage = bunny
    res = F.StageConstrained(selection="nearest").register(
        [bun0, bun4], stage=stage, angles_deg=[0.0, 45.0]
    )
    assert res.converged, res.message
    stage_t = np.linalg.inv(res.poses[1])
    pair = F.register_pair(bun0, bun4, np.linalg.inv(stage.pose(45.0)))
    assert pair.converged, pair.message
    for t in (stage_t, pair.transformation):
        assert np.abs(t - PCL_BUN0_TO_BUN4).max() < 0.02
        assert _y_angle_deg(t) == pytest.approx(_y_angle_deg(PCL_BUN0_TO_BUN4), abs=0.3)
        np.testing.assert_allclose(t[:3, 3], PCL_BUN0_TO_BUN4[:3, 3], atol=2e-3)
    # the free axis is tilted from y by about 1.5 deg; PCL's transform has none
    assert 0.5 < res.stage.axis_angle_to_deg(stage) < 3.0

"""Rotation stage: pose conventions with hand-computable cases, round trips, simulation helpers."""

from __future__ import annotations

import numpy as np
import pytest

import fusion as F


def test_pan_convention_by_hand():
    """Camera on the stage, axis = +y (down in OpenCV) 5 cm behind the camera, turned +90 deg."""
    stage = F.RotationStage([0.0, 1.0, 0.0], [0.0, 0.0, -0.05])
    pose = stage.pose(90.0)
    np.testing.assert_allclose(pose[:3, :3] @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-15)
    # the camera centre swings around the axis: from (0, 0, 0) to (0.05, 0, -0.05)
    np.testing.assert_allclose(pose @ [0.0, 0.0, 0.0, 1.0], [0.05, 0.0, -0.05, 1.0], atol=1e-15)
    # a point 1 m ahead of the turned camera is 1 m along +x from its centre
    np.testing.assert_allclose(
        F.transform([[0.0, 0.0, 1.0]], pose), [[1.05, 0.0, -0.05]], atol=1e-15
    )


def test_turntable_is_the_inverse_turn():
    cam = F.RotationStage([0.1, 1.0, 0.2], [0.3, 0.0, 1.2])
    obj = F.RotationStage(cam.axis_direction, cam.axis_point_m, mode="object_on_turntable")
    for angle in (-170.0, -3.0, 17.5, 123.0):
        np.testing.assert_allclose(obj.pose(angle), np.linalg.inv(cam.pose(angle)), atol=1e-13)
        np.testing.assert_allclose(obj.pose(angle), cam.pose(-angle), atol=1e-13)


def test_group_properties_and_axis_points():
    stage = F.RotationStage([0.3, -1.0, 0.2], [0.5, 2.0, 1.0])
    np.testing.assert_allclose(stage.pose(0.0), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(stage.pose(30.0) @ stage.pose(45.0), stage.pose(75.0), atol=1e-13)
    # points of the axis do not move, wherever along it
    on_axis = stage.axis_point_m + np.outer([-2.0, 0.0, 3.0], stage.axis_direction)
    np.testing.assert_allclose(F.transform(on_axis, stage.pose(77.0)), on_axis, atol=1e-13)
    # the stored axis point is the one closest to the origin; any other gives the same poses
    assert abs(stage.axis_point_m @ stage.axis_direction) < 1e-15
    other = F.RotationStage(stage.axis_direction, on_axis[2])
    np.testing.assert_allclose(other.pose(33.0), stage.pose(33.0), atol=1e-13)


def test_perturbed_is_exact_and_reproducible():
    stage = F.RotationStage([0.0, 1.0, 0.0], [0.03, 0.0, -0.05])
    bad = stage.perturbed(tilt_deg=0.5, shift_m=0.003, seed=4)
    assert bad.axis_angle_to_deg(stage) == pytest.approx(0.5, abs=1e-10)
    assert bad.axis_distance_to_m(stage) == pytest.approx(0.003, abs=1e-12)
    again = stage.perturbed(tilt_deg=0.5, shift_m=0.003, seed=4)
    np.testing.assert_array_equal(again.axis_direction, bad.axis_direction)
    assert bad.mode == stage.mode


def test_noisy_angles_statistics():
    nominal = np.zeros(20_000)
    noisy = F.noisy_angles(nominal, sigma_deg=0.2, seed=1)
    # Monte-Carlo errors: mean 0.2 / sqrt(N) = 0.0014 deg, std 0.2 / sqrt(2N) = 0.001 deg (4 sigma)
    assert abs(noisy.mean()) < 0.006
    assert noisy.std() == pytest.approx(0.2, abs=0.004)
    np.testing.assert_array_equal(F.noisy_angles([1.0, 2.0], sigma_deg=0.0, seed=0), [1.0, 2.0])


@pytest.mark.parametrize("mode", ["camera_on_stage", "object_on_turntable"])
def test_fit_stage_to_poses_round_trip(mode):
    stage = F.RotationStage([0.05, 1.0, -0.1], [0.02, 0.0, -0.04], mode=mode)
    angles = np.array([0.0, 5.0, 12.5, -30.0, 170.0])
    fit = F.fit_stage_to_poses(stage.poses(angles), mode=mode, axis_hint=[0.0, 1.0, 0.0])
    np.testing.assert_allclose(fit.angles_deg, angles, atol=1e-9)
    assert fit.stage.axis_angle_to_deg(stage) < 1e-9
    assert fit.stage.axis_distance_to_m(stage) < 1e-12
    assert fit.rotation_rms_deg < 1e-9 and fit.translation_rms_m < 1e-12


def test_fit_stage_angles_wrap_to_half_turn():
    stage = F.RotationStage([0.0, 1.0, 0.0], [0.0, 0.0, 0.0])
    fit = F.fit_stage_to_poses(stage.poses([0.0, 90.0, 190.0]), axis_hint=[0.0, 1.0, 0.0])
    np.testing.assert_allclose(fit.angles_deg, [0.0, 90.0, -170.0], atol=1e-9)


def test_fit_stage_needs_rotation():
    with pytest.raises(ValueError, match="no pose rotates"):
        F.fit_stage_to_poses(np.broadcast_to(np.eye(4), (3, 4, 4)))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"axis_direction": [0.0, 0.0, 0.0], "axis_point_m": [0.0, 0.0, 0.0]}, "axis_direction"),
        ({"axis_direction": [0.0, 1.0, np.nan], "axis_point_m": [0.0, 0.0, 0.0]}, "axis_direction"),
        ({"axis_direction": [0.0, 1.0, 0.0], "axis_point_m": [0.0, np.nan, 0.0]}, "axis_point_m"),
        ({"axis_direction": [0.0, 1.0, 0.0], "axis_point_m": [0.0, 0.0]}, "axis_point_m"),
        (
            {"axis_direction": [0.0, 1.0, 0.0], "axis_point_m": [0.0, 0.0, 0.0], "mode": "pan"},
            "mode",
        ),
    ],
)
def test_stage_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        F.RotationStage(**kwargs)


def test_poses_bad_angles():
    stage = F.RotationStage([0.0, 1.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="angles_deg"):
        stage.poses([0.0, np.nan])
    with pytest.raises(ValueError, match="sigma_deg"):
        F.noisy_angles([0.0], sigma_deg=-1.0)

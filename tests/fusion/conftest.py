"""Shared synthetic data for the fusion tests (built once per session)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from fusion_scene import Scene, room_corner_scene, spot_captures, spot_directions
from numpy.typing import NDArray

import fusion as F

SIGMA_M = 0.002  # range noise of one spot (radial, along the ray)
N_CAPTURES = 36
STEP_DEG = 1.0  # pan step; the lattice is rotated so that successive captures interleave
LATTICE_ROTATION_DEG = float(np.rad2deg(np.arctan(1 / 6)))
ANGLE_NOISE_DEG = 0.2
AXIS_TILT_DEG = 0.5
AXIS_SHIFT_M = 0.003


@dataclass
class PanData:
    scene: Scene
    clouds: list[NDArray[np.float64]]
    nominal_stage: F.RotationStage
    true_stage: F.RotationStage
    nominal_deg: NDArray[np.float64]
    true_rel_deg: NDArray[np.float64]  # true angles relative to capture 0 (the reference frame)
    true_poses: NDArray[np.float64]


@pytest.fixture(scope="session")
def pan_data() -> PanData:
    """36 sparse spot captures of a room corner from a camera panning on a misaligned stage.

    60 x 45 spots at 1 deg pitch (lattice rotated by atan(1/6)), 2 mm range noise, encoder
    angles 0, 1, ..., 35 deg with 0.2 deg errors, axis tilted 0.5 deg and moved 3 mm from its
    nominal position (vertical, 5 cm behind and 3 cm beside the camera centre).
    """
    seed = 7
    rng = np.random.default_rng(seed)
    scene = Scene(room_corner_scene())
    directions = spot_directions(60, 45, 1.0, LATTICE_ROTATION_DEG)
    nominal_stage = F.RotationStage([0.0, 1.0, 0.0], [0.03, 0.0, -0.05])
    true_stage = nominal_stage.perturbed(
        tilt_deg=AXIS_TILT_DEG, shift_m=AXIS_SHIFT_M, seed=seed + 1
    )
    nominal = np.arange(N_CAPTURES) * STEP_DEG
    true_angles = F.noisy_angles(nominal, sigma_deg=ANGLE_NOISE_DEG, seed=seed + 2)
    rel = true_angles - true_angles[0]
    true_poses = true_stage.poses(rel)
    clouds = spot_captures(scene, true_poses, directions, sigma_m=SIGMA_M, rng=rng)
    return PanData(scene, clouds, nominal_stage, true_stage, nominal, rel, true_poses)

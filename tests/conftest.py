"""Fixtures shared across test folders (the folders mirror the packages; a fixture that several
of them use lives here, its helpers in the ``*_helpers`` modules beside this file)."""

from fusion_study_fixtures import experiment, pan
from multipath_helpers import corner_scene, floor_scene
from runner_helpers import tiny

__all__ = ["corner_scene", "experiment", "floor_scene", "pan", "tiny"]

"""Shared small cameras and scenes for the multipath tests (fast: 64 x 48 or 80 x 60 pixels)."""

import numpy as np
import pytest

from tofeval.config import CameraConfig, EffectsConfig, LightConfig, SpotsConfig, TofConfig


def small_config(kind="flood", effects=("parallax", "multipath"), *, width=64, height=48,
                 sparse=True, params=None, **light):
    """The default optics scaled to a small sensor; a sparse lattice (8 x 10 spots, 6.9 deg)."""
    cam = CameraConfig(width_px=width, height_px=height, fx_px=228.7 * width / 320,
                       fy_px=228.8 * width / 320, cx_px=(width - 1) / 2, cy_px=(height - 1) / 2)
    if sparse:
        light.setdefault("spots", SpotsConfig(rows=8, cols=10, pitch_x_deg=6.9, pitch_y_deg=6.9))
    return TofConfig(camera=cam, light=LightConfig(kind=kind, **light),
                     effects=EffectsConfig(enabled=tuple(effects), params=params or {}))


@pytest.fixture(scope="session")
def corner_scene():
    from tofeval.sim.scenes_multipath import corner

    return corner(distance_m=1.0)


@pytest.fixture(scope="session")
def floor_scene():
    from tofeval.sim.scenes_multipath import floor_and_wall

    return floor_and_wall(wall_distance_m=1.0, camera_height_m=0.05)


def context_for(config, scene, *, distance_m=1.0, reflectivity=0.8, integration_time_s=3e-4):
    from tofeval.conditions import Conditions
    from tofeval.sim.simulate import Simulator

    sim = Simulator(config)
    cond = Conditions(distance_m=distance_m, reflectivity=reflectivity,
                      integration_time_s=integration_time_s, scene="mesh")
    return sim, sim.context(cond, np.random.default_rng(0), scene=scene)

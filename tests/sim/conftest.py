import numpy as np
import pytest

from tofeval.config import CameraConfig, EffectsConfig, LightConfig, TofConfig


def small_config(kind="flood", effects=("noise",), *, width=48, height=36, **light):
    """A small camera (same optics scaled to 48 x 36 pixels) for fast Monte Carlo."""
    cam = CameraConfig(width_px=width, height_px=height, fx_px=228.7 * width / 320,
                       fy_px=228.8 * width / 320, cx_px=(width - 1) / 2, cy_px=(height - 1) / 2)
    return TofConfig(camera=cam, light=LightConfig(kind=kind, **light),
                     effects=EffectsConfig(enabled=tuple(effects)))


def demodulate(raw):
    i = raw[:, 0] - raw[:, 2]
    q = raw[:, 1] - raw[:, 3]
    return np.mod(np.arctan2(q, i), 2 * np.pi), np.hypot(i, q) / 2, raw.mean(axis=1)


@pytest.fixture
def small():
    return small_config

"""``screen`` drops points whose single-frame PHASE noise exceeds the limit.

A distance noise ``sigma_d`` at modulation frequency ``f`` is a phase noise
``sigma_phi = 4 pi f sigma_d / c`` (``d = c phi / (4 pi f)``, half the light path). Points just
below and just above 0.5 rad at 100 and 20 MHz are kept and dropped accordingly.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.constants import c

from tofeval.fit.noise_floor import NoiseFloor, screen


def test_screen_converts_distance_noise_to_phase_noise_with_4_pi_f_over_c():
    f = np.array([100e6, 100e6, 20e6, 20e6, 100e6])
    sigma_rad = np.array([0.45, 0.55, 0.45, 0.55, 0.2])
    sigma_m = sigma_rad * c / (4 * np.pi * f)
    points = pd.DataFrame({"frequency_hz": f, "tag": np.arange(5)})
    noise = NoiseFloor(sigma_m=sigma_m, source="repeats", cells=np.arange(5), n_cells=5,
                       within_dof=10, curve=pd.DataFrame(), group_factor=pd.DataFrame())
    kept, kept_noise = screen(points, noise, max_phase_noise_rad=0.5)
    assert kept["tag"].tolist() == [0, 2, 4]
    np.testing.assert_array_equal(kept_noise.sigma_m, sigma_m[[0, 2, 4]])
    assert kept_noise.n_cells == 3

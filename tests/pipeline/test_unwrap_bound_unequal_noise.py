"""The classic gross-error bound with UNEQUAL phase noise at the two frequencies.

``gross_error_probability_bound`` is ``2 Q(pi / sqrt(N2^2 s1^2 + N1^2 s2^2))``: the search decides
on ``eps = (N2 e1 - N1 e2) / 2pi``, so the noise of frequency 1 enters with the weight N2 and that
of frequency 2 with N1. The existing tests only use ``s1 == s2``, where swapping the weights makes
no difference; here the two noises differ by a factor of ~4 and the bound is checked against a
Monte Carlo run of the unwrapper itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import c

from tofeval.pipeline import (
    distance_to_phase_rad,
    gross_error_probability_bound,
    unwrap_two_frequency,
    wrap_phase,
)

F1, F2 = 100e6, 80e6  # 5 : 4
D = c / (2 * 20e6)


@pytest.mark.parametrize(("s1", "s2"), [(0.3, 0.08), (0.08, 0.3)])
def test_bound_weights_each_frequency_noise_by_the_other_ratio_integer(s1, s2):
    rng = np.random.default_rng(11)
    n = 200_000
    d = rng.uniform(0.05 * D, 0.95 * D, n)  # the interior: no wrap out of the search set
    p1 = wrap_phase(distance_to_phase_rad(d, F1) + rng.normal(0, s1, n))
    p2 = wrap_phase(distance_to_phase_rad(d, F2) + rng.normal(0, s2, n))
    u = unwrap_two_frequency(p1, p2, F1, F2)
    k = np.count_nonzero(np.abs(u.distance_m - d) > c / (4 * F1))  # off by >= one wrap
    bound = float(gross_error_probability_bound(s1, s2, 5, 4))
    sd = np.sqrt(n * bound * (1 - bound))
    # The classic figure is exact where both neighbours m +- 1 of the true pair exist; the pairs
    # m = 4 and m = -3 (10 % of the range) lack one, which lowers the true rate by at most 10 %
    # (about 5 % at this noise). Swapping the weights changes the bound by a factor of ~3.
    assert 0.9 * n * bound - 3 * sd < k < n * bound + 3 * sd, (k / n, bound)

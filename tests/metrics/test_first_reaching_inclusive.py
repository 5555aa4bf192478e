"""``first_reaching``: a value reaches the level when ``value >= level - rtol |level|``.

The inequality is inclusive: with ``rtol=0`` a curve clamped EXACTLY at the level (an automatic
exposure at its maximum integration time) reaches it at the first clamped distance.
"""

from __future__ import annotations

import math

from metrics.range import first_reaching


def test_exactly_at_the_level_reaches_with_zero_tolerance():
    d = [1.0, 2.0, 3.0, 4.0]
    t_int = [1e-4, 4e-4, 1e-3, 1e-3]  # clamped at t_max = 1 ms from 3 m on
    assert first_reaching(d, t_int, 1e-3, rtol=0.0) == 3.0
    assert first_reaching(d[::-1], t_int[::-1], 1e-3, rtol=0.0) == 3.0  # any order
    assert math.isnan(first_reaching(d, [1e-4, 4e-4, 9e-4, 9.99e-4], 1e-3, rtol=0.0))

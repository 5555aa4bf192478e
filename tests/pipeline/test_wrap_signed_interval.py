"""``wrap_signed`` maps phase differences to the half-open interval ``(-pi, pi]`` (its contract)."""

from __future__ import annotations

import numpy as np

from tofeval.pipeline import wrap_signed


def test_both_ends_of_the_interval():
    x = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 1.0, -1.0, 2 * np.pi + 0.5])
    out = wrap_signed(x)
    # -pi is outside (-pi, pi] and maps to +pi; +pi stays
    np.testing.assert_array_equal(out[:4], np.pi)
    np.testing.assert_allclose(out[4:], [0.0, 1.0, -1.0, 0.5], atol=1e-15)
    assert np.all((out > -np.pi) & (out <= np.pi))

"""A residual bin fails when its weighted mean is more than THREE standard errors from zero.

With sigma 1 for every point, a bin of ``n`` points has standard error ``1 / sqrt(n)``. Bins whose
residuals are all equal to ``z / sqrt(n)`` have a mean of exactly ``z`` standard errors: at
``|z| = 2.5`` they pass, at ``|z| = 3.5`` they fail (both signs).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tofeval.fit.binning import residual_bins


def test_the_failing_line_is_at_three_standard_errors():
    n = 25
    levels = {10.0: 2.5, 20.0: -2.5, 30.0: 3.5, 40.0: -3.5, 50.0: 2.99, 60.0: 3.01}
    temps = np.repeat(list(levels), n)
    r = np.repeat([z / np.sqrt(n) for z in levels.values()], n)
    pts = pd.DataFrame({"temperature_c": temps, "frequency_hz": 100e6})
    bins = residual_bins(pts, r, np.ones(len(r)), variables=["temperature_c"]).set_index("bin")
    assert len(bins) == len(levels)
    for t, z in levels.items():
        row = bins.loc[str(t)]
        assert row["standard_error_m"] == pytest.approx(1 / np.sqrt(n), rel=1e-12)
        assert row["z"] == pytest.approx(z, rel=1e-9)
        assert bool(row["failing"]) == (abs(z) > 3.0), (t, z)

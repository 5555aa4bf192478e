"""``summarize_errors``' ``p95_abs_m`` is the 95th percentile of ``|error|``, not of the error.

For zero-mean Gaussian errors of sigma ``s``, ``|error|`` is half-normal: its 95th percentile is
``1.95996 s`` (the two-sided 95 % point), where the signed errors' is ``1.64485 s``. The existing
test has a bias of two sigma, where almost no error is negative and the two coincide.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from metrics.accuracy import summarize_errors


def test_p95_of_absolute_zero_mean_errors_is_the_two_sided_point():
    rng = np.random.default_rng(12)
    s, n = 0.002, 40_000
    errors = s * rng.standard_normal(n)
    q = stats.halfnorm.ppf(0.95, scale=s)  # 1.95996 s
    se = np.sqrt(0.95 * 0.05 / n) / stats.halfnorm.pdf(q, scale=s)  # sample quantile's sd
    assert abs(summarize_errors(errors)["p95_abs_m"] - q) < 4 * se
    # deterministic: |[-3, -2, -1, 0, 1]| sorted is [0, 1, 1, 2, 3]; position 0.95 * 4 = 3.8
    assert summarize_errors([-3.0, -2.0, -1.0, 0.0, 1.0])["p95_abs_m"] == pytest.approx(2.8)

"""The diagnosis's global goodness-of-fit test, on a residual that only it can see.

A clean flood set (noise only, 12 conditions x 2 repeats) gets an excess that no catalog effect
has: an offset per (pixel, frequency, condition), constant over the repeats (so the within-repeat
noise floor does not contain it), of 0.25 noise sigma. It is spread over ~18 000 cells: a
candidate with k parameters can take about k / 18 000 of it, so no candidate's own test is
significant, while the between-condition chi^2 of ~18 000 cells carries an excess of about
0.25^2 x 2 x 18 000 / sqrt(2 x 18 000) ~ 12 standard deviations. The verdict must be
``unexplained`` (not ``consistent``), and it must come from the global test.
"""

from __future__ import annotations

import numpy as np
import pytest
from fit_battery import make_set

from tofeval.effects import REGISTRY
from tofeval.fit.compare import resolve_effects
from tofeval.fit.diagnose import diagnose_points
from tofeval.fit.noise_floor import noise_floor
from tofeval.fit.points import points_table


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    mset = make_set(tmp_path_factory.mktemp("global") / "s", n_conditions=12, repeats=2)
    points = points_table(mset)
    return points, noise_floor(points)


def test_a_spread_excess_is_unexplained_by_the_global_test_alone(clean):
    points, noise = clean
    assert noise.source == "repeats"
    rng = np.random.default_rng(5)
    cell = points.groupby(["row", "col", "frequency_index", "repeat_group"]).ngroup().to_numpy()
    spread = points.copy()
    spread["residual_m"] += 0.25 * noise.sigma_m * rng.normal(0.0, 1.0, cell.max() + 1)[cell]
    model = resolve_effects("noise")
    candidates = resolve_effects([n for n in REGISTRY if n not in ("noise", "multipath")])
    d = diagnose_points(spread, noise, model, candidates)
    assert d.p_global < d.alpha, (d.p_global, d.alpha)
    tested = [s for s in d.ranking if s.rankable and s.identifiable and s.k > 0]
    assert tested and all(s.p_value >= d.alpha for s in tested), [
        (s.effect, s.p_value) for s in tested]
    assert d.verdict == "unexplained", d.message
    # the same set without the excess is consistent (the level holds a correct model)
    assert diagnose_points(points, noise, model, candidates).verdict == "consistent"

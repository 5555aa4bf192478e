"""Every column a bench logs is a condition the residual may depend on (issue 20, item 2).

A flood set is simulated with a per-capture internal delay (captures.csv ``delay_ns``, which the
pipeline removes as a known delay). The file is then rewritten as a bench would log it: the
delay is no longer declared (``delay_ns`` = 0) but it follows an undocumented column,
``laser_current_ma`` (a bias no catalog effect models), beside other undocumented columns that
carry nothing (a humidity with empty cells, an operator's label, a timestamp). The residual
then depends on the laser current and nothing else: ``depends_on`` must rank it first, the
verdict must be ``unexplained`` (no catalog effect has a per-capture offset following an
unknown column), and the binned residuals must show the laser current.
"""

from __future__ import annotations

import csv

import numpy as np
import pandas as pd
import pytest
from fit_battery import make_set

from tofeval.fit.binning import bin_codes, residual_bins, varying_variables
from tofeval.fit.diagnose import diagnose
from tofeval.fit.points import logged_values, points_table
from tofeval.sets.format import read_set

DELAYS_NS = (0.0, 0.04, 0.08, 0.12)  # 0..18 mm of half path: several noise sigmas per capture


@pytest.fixture(scope="module")
def logged_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("logged") / "s"
    make_set(root, n_conditions=16, repeats=2, delay_ns=DELAYS_NS)
    path = root / "captures.csv"
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    rng = np.random.default_rng(3)
    for i, row in enumerate(rows):
        row["laser_current_ma"] = f"{400.0 + 1000.0 * float(row['delay_ns']):.3f}"
        row["delay_ns"] = "0"
        row["humidity_pct"] = "" if i % 5 == 0 else f"{rng.uniform(30, 60):.1f}"
        row["operator"] = ("ana", "ben")[int(rng.integers(2))]
        row["timestamp_s"] = f"{1.7e9 + 37.0 * i:.1f}"
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root


def test_logged_values_are_numbers_only_when_every_filled_cell_is_one():
    v = logged_values(pd.Series(["1.5", " 2", "", "3e-1"]))
    np.testing.assert_array_equal(v[[0, 1, 3]], [1.5, 2.0, 0.3])
    assert np.isnan(v[2])
    cat = logged_values(pd.Series(["ana", "1", "ana", ""]))
    assert isinstance(cat, pd.Categorical) and list(cat) == ["ana", "1", "ana", ""]
    assert isinstance(logged_values(pd.Series(["1", "inf"])), pd.Categorical)


def test_every_logged_column_reaches_the_points_and_the_variables(logged_set):
    pts = points_table(read_set(logged_set), max_points_per_frame=600)
    assert pts.attrs["logged_columns"] == ("laser_current_ma", "humidity_pct", "operator",
                                           "timestamp_s")
    assert pts["laser_current_ma"].dtype == np.float64
    assert isinstance(pts["operator"].dtype, pd.CategoricalDtype)
    assert pts["humidity_pct"].isna().any()  # empty cells kept as missing, not as 0
    variables = varying_variables(pts)
    for name in pts.attrs["logged_columns"]:
        assert name in variables
    codes, bins = bin_codes(pts, "humidity_pct")
    assert bins[-1][0] == "(empty)"
    assert np.all(codes[pts["humidity_pct"].isna().to_numpy()] == len(bins) - 1)
    assert set(residual_bins(pts, pts["residual_m"], np.full(len(pts), 1e-3))["variable"]) \
        >= {"laser_current_ma", "operator", "timestamp_s"}


def test_an_uncatalogued_bias_is_found_on_its_logged_column(logged_set):
    d = diagnose(logged_set, effects="noise")
    assert d.verdict == "unexplained", d.message
    assert d.depends_on[0][0] == "laser_current_ma", d.depends_on[:4]
    scores = dict(d.depends_on)
    # the label carries nothing: a random split of 16 conditions into two takes ~1/15 of the
    # between-condition excess by chance. The laser current takes what the fit's offset and
    # scale per frequency leave of the per-capture bias (their part along distance is not a
    # function of the current), well ahead of every other column.
    assert scores["laser_current_ma"] > 0.6, d.depends_on
    assert scores["laser_current_ma"] > 1.5 * d.depends_on[1][1], d.depends_on
    assert scores["operator"] < 0.25, d.depends_on

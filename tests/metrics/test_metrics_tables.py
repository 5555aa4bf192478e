"""metrics.tables on simulated sweeps with known bias, noise and invalid fraction."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from metrics.tables import compare_systems, per_distance_table

DISTANCES_M = np.array([0.5, 1.0, 2.0, 3.0])


def sweep(rng, n_per=400, invalid=0.1):
    """Long table: bias 1 mm/m, noise 1 mm + 1 mm/m, a fraction of invalid points."""
    rows = []
    for d in DISTANCES_M:
        err = 0.001 * d + (0.001 + 0.001 * d) * rng.standard_normal(n_per)
        err[: int(invalid * n_per)] = np.nan
        rows.append(pd.DataFrame({"distance_m": d, "error_m": rng.permutation(err)}))
    return pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=1)


def test_per_distance_table_statistics():
    rng = np.random.default_rng(40)
    df = sweep(rng)
    t = per_distance_table(df)
    assert list(t.columns) == [
        "distance_m",
        "count",
        "n_total",
        "valid_fraction",
        "mean",
        "std",
        "sem",
        "rmse",
    ]
    np.testing.assert_array_equal(t["distance_m"], DISTANCES_M)
    np.testing.assert_array_equal(t["count"], 360)
    np.testing.assert_array_equal(t["n_total"], 400)
    np.testing.assert_allclose(t["valid_fraction"], 0.9)
    sigma = 0.001 + 0.001 * DISTANCES_M
    # mean within 4 standard errors of the bias; std within the chi-square error of a sd
    assert np.all(np.abs(t["mean"] - 0.001 * DISTANCES_M) < 4 * sigma / np.sqrt(360))
    assert np.all(np.abs(t["std"] / sigma - 1) < 4 / np.sqrt(2 * 359))
    np.testing.assert_allclose(t["sem"], t["std"] / np.sqrt(360), rtol=1e-12)
    np.testing.assert_allclose(
        t["rmse"] ** 2, t["mean"] ** 2 + 359 / 360 * t["std"] ** 2, rtol=1e-10
    )
    # against a direct computation for one bin
    one = df.loc[df["distance_m"] == 2.0, "error_m"].dropna()
    row = t.loc[t["distance_m"] == 2.0].iloc[0]
    assert row["mean"] == pytest.approx(one.mean(), rel=1e-12)
    assert row["std"] == pytest.approx(one.std(ddof=1), rel=1e-12)


def test_per_distance_table_with_bins_and_other_columns():
    df = pd.DataFrame(
        {
            "range": [0.1, 0.4, 0.5, 0.9, 1.0, 1.5, 7.0],
            "amp": [1.0, 3.0, np.inf, 5.0, 7.0, 2.0, 9.0],
        }
    )
    t = per_distance_table(df, by="range", value="amp", bins=[0.0, 0.5, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(t["range"], [0.25, 0.75, 1.5, 2.5])
    np.testing.assert_allclose(t["range_lo"], [0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(t["range_hi"], [0.5, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(t["n_total"], [2, 2, 2, 0])  # 1.0 goes to [1, 2); 7 dropped
    np.testing.assert_array_equal(t["count"], [2, 1, 2, 0])
    np.testing.assert_allclose(t["mean"], [2.0, 5.0, 4.5, np.nan])
    np.testing.assert_allclose(t["valid_fraction"], [1.0, 0.5, 1.0, np.nan])
    assert np.isnan(t["std"][1]) and np.isnan(t["sem"][1])  # one value: no spread
    # a key equal to the last edge lands in the last bin
    t2 = per_distance_table(df, by="range", value="amp", bins=[0.0, 7.0])
    assert t2["n_total"].tolist() == [7]


def test_per_distance_table_bad_input():
    df = pd.DataFrame({"distance_m": [1.0, np.nan], "error_m": [0.0, 0.0]})
    with pytest.raises(ValueError, match="1 NaN key"):
        per_distance_table(df)
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['err'\]"):
        per_distance_table(df, value="err")
    with pytest.raises(ValueError, match="must be a pandas DataFrame"):
        per_distance_table({"distance_m": [1.0]})
    with pytest.raises(ValueError, match="not numeric"):
        per_distance_table(pd.DataFrame({"distance_m": [1.0], "error_m": ["x"]}))
    ok = df.dropna()
    with pytest.raises(ValueError, match="strictly increasing"):
        per_distance_table(ok, bins=[1.0, 1.0])


def system_table(distance, energy, error):
    return pd.DataFrame(
        {"distance_m": distance, "energy_per_frame_j": energy, "mean_error_m": error, "tag": "x"}
    )


def test_compare_systems_joins_on_common_distances_with_ratios():
    flood = system_table([1.0, 2.0, 3.0], [3.0, 12.0, 27.0], [0.001, 0.002, 0.0])
    spots = system_table([3.0, 2.0, 4.0], [9.0, 4.0, 16.0], [0.001, 0.001, 0.002])
    t = compare_systems(flood, spots, names=("flood", "spots"))
    assert t["distance_m"].tolist() == [2.0, 3.0]
    assert list(t.columns[:4]) == [
        "distance_m",
        "energy_per_frame_j_flood",
        "energy_per_frame_j_spots",
        "energy_per_frame_j_ratio",
    ]
    np.testing.assert_allclose(t["energy_per_frame_j_ratio"], [3.0, 3.0])
    np.testing.assert_allclose(t["mean_error_m_ratio"], [2.0, 0.0])
    assert "tag_ratio" not in t.columns and t["tag_flood"].tolist() == ["x", "x"]
    outer = compare_systems(flood, spots, how="outer")
    assert outer["distance_m"].tolist() == [1.0, 2.0, 3.0, 4.0]
    assert np.isnan(outer["energy_per_frame_j_ratio"].iloc[[0, 3]]).all()
    # zero denominator: undefined, not inf
    spots.loc[1, "mean_error_m"] = 0.0
    assert np.isnan(compare_systems(flood, spots)["mean_error_m_ratio"].iloc[0])


def test_compare_systems_bad_input():
    a = system_table([1.0, 1.0], [1.0, 2.0], [0.0, 0.0])
    b = system_table([1.0], [1.0], [0.0])
    with pytest.raises(ValueError, match=r"df_a\['distance_m'\] has repeated values \[1.0\]"):
        compare_systems(a, b)
    with pytest.raises(ValueError, match="names="):
        compare_systems(b, b, names=("x", "x"))
    with pytest.raises(ValueError, match="how="):
        compare_systems(b, b, how="cross")
    with pytest.raises(ValueError, match=r"df_b lacks column\(s\) \['z_m'\]"):
        compare_systems(b.assign(z_m=1.0), b, on="z_m")
    with pytest.raises(ValueError, match="NaN key"):
        compare_systems(system_table([np.nan], [1.0], [0.0]), b)

"""Tables of error statistics per distance, and side-by-side comparison of two systems.

Inputs are long-format ``pandas.DataFrame``: one row per measured point (or per frame), a key
column such as ``distance_m`` and a value column such as ``error_m``. A non-finite value is an
invalid point: excluded from the statistics and counted in ``valid_fraction``. A NaN *key* has no
bin to go to and is bad input (``ValueError``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from metrics._checks import as_float_array, require_frame
from metrics.range import ratio

__all__ = ["compare_systems", "per_distance_table"]

STATISTICS = ("count", "n_total", "valid_fraction", "mean", "std", "sem", "rmse")


def _numeric_column(df: pd.DataFrame, column: str, name: str) -> np.ndarray:
    try:
        return df[column].to_numpy(dtype=np.float64, na_value=np.nan)
    except (TypeError, ValueError):
        msg = f"{name}[{column!r}] is not numeric (dtype {df[column].dtype})"
        raise ValueError(msg) from None


def per_distance_table(
    df: pd.DataFrame,
    /,
    *,
    by: str = "distance_m",
    value: str = "error_m",
    bins: ArrayLike | None = None,
) -> pd.DataFrame:
    """Count, mean, spread and RMSE of ``value`` for each distinct ``by`` (or each bin of it).

    Parameters
    ----------
    df : DataFrame
        Long table with columns ``by`` and ``value``.
    by : str, optional
        Key column (default ``"distance_m"``). Without ``bins`` each distinct value is a group.
    value : str, optional
        Value column (default ``"error_m"``); non-finite entries are invalid.
    bins : array_like of shape (n_bins + 1,), optional
        Increasing bin edges in the unit of ``by``: bin ``i`` holds ``edges[i] <= key <
        edges[i+1]`` (the last bin also holds ``key == edges[-1]``). Rows outside the edges are
        left out; empty bins appear with ``n_total == 0``.

    Returns
    -------
    DataFrame
        One row per group, sorted by key, with columns ``by`` (the key, or the bin centre),
        ``{by}_lo`` and ``{by}_hi`` (only with ``bins``), ``count`` (valid values), ``n_total``
        (rows), ``valid_fraction``, ``mean``, ``std`` (``ddof=1``), ``sem`` (``std /
        sqrt(count)``, the standard error of the mean), ``rmse``. Statistics are in the unit of
        ``value``; NaN where undefined (``std`` and ``sem`` need ``count >= 2``).

    Examples
    --------
    >>> df = pd.DataFrame({"distance_m": [1, 1, 1, 2, 2], "error_m": [1.0, 3.0, np.nan, 2, 2]})
    >>> t = per_distance_table(df)
    >>> t[["distance_m", "count", "n_total", "mean", "rmse"]].to_numpy().tolist()
    [[1.0, 2.0, 3.0, 2.0, 2.23606797749979], [2.0, 2.0, 2.0, 2.0, 2.0]]
    """
    frame = require_frame(df, "df", [by, value])
    keys = _numeric_column(frame, by, "df")
    values = _numeric_column(frame, value, "df")
    if np.any(np.isnan(keys)):
        msg = f"df[{by!r}] has {int(np.isnan(keys).sum())} NaN key(s); drop or fill them first"
        raise ValueError(msg)
    values = np.where(np.isfinite(values), values, np.nan)

    if bins is not None:
        edges = as_float_array(bins, "bins", ndim=1)
        if edges.size < 2 or not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
            msg = f"bins={edges!r} must hold at least 2 finite, strictly increasing edges"
            raise ValueError(msg)
        index = np.searchsorted(edges, keys, side="right") - 1
        index[keys == edges[-1]] = edges.size - 2
        inside = (index >= 0) & (index < edges.size - 1)
        group = index[inside]
        values = values[inside]
        all_groups = np.arange(edges.size - 1)
    else:
        group = keys
        all_groups = None

    series = pd.Series(values)
    grouped = series.groupby(group, sort=True)
    table = pd.DataFrame(
        {
            "count": grouped.count(),
            "n_total": grouped.size(),
            "mean": grouped.mean(),
            "std": grouped.std(ddof=1),
            "rmse": np.sqrt((series**2).groupby(group, sort=True).mean()),
        }
    )
    if all_groups is not None:
        table = table.reindex(all_groups)
        table[["count", "n_total"]] = table[["count", "n_total"]].fillna(0)
    table["count"] = table["count"].astype(np.int64)
    table["n_total"] = table["n_total"].astype(np.int64)
    count = table["count"].to_numpy(dtype=np.float64)
    total = table["n_total"].to_numpy(dtype=np.float64)
    table["valid_fraction"] = np.asarray(ratio(count, total), dtype=np.float64)
    table["sem"] = table["std"].to_numpy() / np.sqrt(np.where(count > 0, count, np.nan))
    table = table[list(STATISTICS)].reset_index(drop=True)

    if all_groups is not None:
        lo, hi = edges[:-1], edges[1:]
        front = pd.DataFrame({by: 0.5 * (lo + hi), f"{by}_lo": lo, f"{by}_hi": hi})
    else:
        front = pd.DataFrame({by: np.asarray(grouped.size().index, dtype=np.float64)})
    return pd.concat([front, table], axis=1)


def compare_systems(
    df_a: pd.DataFrame,
    df_b: pd.DataFrame,
    /,
    *,
    on: str = "distance_m",
    names: tuple[str, str] = ("a", "b"),
    how: str = "inner",
) -> pd.DataFrame:
    """Join two per-distance tables and add ``a / b`` ratios of their common numeric columns.

    Parameters
    ----------
    df_a, df_b : DataFrame
        Tables with one row per ``on`` value (e.g. from :func:`per_distance_table`, or sweep
        results with ``integration_time_us`` and ``energy_per_frame_j``).
    on : str, optional
        Key column (default ``"distance_m"``); its values must be unique and not NaN in each table.
    names : (str, str), optional
        Suffixes: column ``c`` of ``df_a`` becomes ``c_<names[0]>``, of ``df_b`` ``c_<names[1]>``.
    how : {"inner", "outer", "left", "right"}, optional
        Join type (default ``"inner"``: the common distances only).

    Returns
    -------
    DataFrame
        Sorted by ``on``: the key, then for each numeric column ``c`` present in both,
        ``c_<a>``, ``c_<b>`` and ``c_ratio = c_<a> / c_<b>`` (NaN where undefined, see
        :func:`metrics.range.ratio`), then the remaining columns of each table.

    Examples
    --------
    >>> a = pd.DataFrame({"distance_m": [1.0, 2.0], "energy_j": [3.0, 12.0]})
    >>> b = pd.DataFrame({"distance_m": [2.0, 1.0, 3.0], "energy_j": [4.0, 1.0, 9.0]})
    >>> compare_systems(a, b, names=("flood", "spots"))["energy_j_ratio"].tolist()
    [3.0, 3.0]
    """
    if how not in ("inner", "outer", "left", "right"):
        msg = f"how={how!r} must be one of 'inner', 'outer', 'left', 'right'"
        raise ValueError(msg)
    if len(names) != 2 or not all(isinstance(n, str) and n for n in names) or names[0] == names[1]:
        msg = f"names={names!r} must be two distinct non-empty strings"
        raise ValueError(msg)
    tables = []
    for label, frame in (("df_a", df_a), ("df_b", df_b)):
        frame = require_frame(frame, label, [on])
        key = frame[on]
        if key.isna().any():
            msg = f"{label}[{on!r}] has NaN key(s)"
            raise ValueError(msg)
        if key.duplicated().any():
            repeated = key[key.duplicated()].unique()[:5].tolist()
            msg = f"{label}[{on!r}] has repeated values {repeated}; aggregate them first"
            raise ValueError(msg)
        tables.append(frame)
    a, b = tables
    name_a, name_b = names
    cols_a = [c for c in a.columns if c != on]
    cols_b = [c for c in b.columns if c != on]
    common = [
        c
        for c in cols_a
        if c in cols_b
        and pd.api.types.is_numeric_dtype(a[c])
        and pd.api.types.is_numeric_dtype(b[c])
    ]
    joined = pd.merge(
        a.rename(columns={c: f"{c}_{name_a}" for c in cols_a}),
        b.rename(columns={c: f"{c}_{name_b}" for c in cols_b}),
        on=on,
        how=how,
        validate="one_to_one",
    )
    order = [on]
    for c in common:
        left = joined[f"{c}_{name_a}"].to_numpy(dtype=np.float64, na_value=np.nan)
        right = joined[f"{c}_{name_b}"].to_numpy(dtype=np.float64, na_value=np.nan)
        joined[f"{c}_ratio"] = np.asarray(ratio(left, right), dtype=np.float64)
        order += [f"{c}_{name_a}", f"{c}_{name_b}", f"{c}_ratio"]
    order += [col for col in joined.columns if col not in order]
    return joined[order].sort_values(on, kind="stable").reset_index(drop=True)

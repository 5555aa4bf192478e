"""Residuals binned against every condition a set varies; bins that fail the noise floor."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from tofeval.sets.format import CONDITION_COLUMNS

CONDITION_VARIABLES = (*CONDITION_COLUMNS, "scene")
#: the point-level variables besides the conditions
POINT_VARIABLES = ("amplitude", "frequency", "row", "col")

_FAIL_SE = 3.0  # a bin fails when |mean| > 3 standard errors
_MAX_CATEGORIES = 12  # numeric variables with at most this many values are binned per value
_N_QUANTILE_BINS = 10


def _variable_values(points: pd.DataFrame, variable: str):
    """(values, kind) of a named variable; kind: category, values, quantile, log or linear."""
    if variable == "distance_m":
        d = points["capture_distance_m"].to_numpy(np.float64)
        if np.all(np.isfinite(d)) and np.unique(d).size <= _MAX_CATEGORIES:
            return d, "values"
        return points["model_distance_m"].to_numpy(np.float64), "quantile"
    if variable == "amplitude":
        return points["amplitude_dn"].to_numpy(np.float64), "log"
    if variable == "frequency":
        return points["frequency_hz"].to_numpy(np.float64), "values"
    if variable in ("row", "col"):
        return points[variable].to_numpy(np.float64), "linear"
    col = points[variable]
    if isinstance(col.dtype, pd.CategoricalDtype):
        return col, "category"
    if col.dtype == object or pd.api.types.is_string_dtype(col.dtype):
        return col.astype(str).to_numpy(), "category"
    vals = col.to_numpy(np.float64)
    if np.unique(vals[np.isfinite(vals)]).size <= _MAX_CATEGORIES:
        return vals, "values"
    return vals, "quantile"


def condition_variables(points: pd.DataFrame, /) -> tuple[str, ...]:
    """The documented conditions, then every column the bench logged besides them."""
    logged = tuple(c for c in points.attrs.get("logged_columns", ()) if c in points.columns)
    return (*CONDITION_VARIABLES, *logged)


def varying_variables(points: pd.DataFrame, /) -> list[str]:
    """Condition variables the set varies (documented and logged columns of captures.csv), then
    amplitude, frequency (if several), row, col."""
    out = []
    for v in condition_variables(points):
        vals, _ = _variable_values(points, v)
        if pd.Series(vals).nunique(dropna=True) > 1 if not isinstance(vals, pd.Series) \
                else vals.nunique(dropna=True) > 1:
            out.append(v)
    out.append("amplitude")
    if points["frequency_hz"].nunique() > 1:
        out.append("frequency")
    out += ["row", "col"]
    return out


def numeric_values(points: pd.DataFrame, variable: str, /) -> NDArray[np.float64] | None:
    """The variable's values as numbers (amplitude as its log10), or None for categories."""
    vals, kind = _variable_values(points, variable)
    if kind == "category":
        return None
    x = np.asarray(vals, dtype=np.float64)
    return np.log10(np.maximum(x, 1e-300)) if kind == "log" else x


def bin_codes(points: pd.DataFrame, variable: str, /) -> tuple[NDArray[np.int64], list[tuple]]:
    """Bin of every row for a variable, and each bin's (label, low, high)."""
    vals, kind = _variable_values(points, variable)
    if kind == "category" and isinstance(getattr(vals, "dtype", None), pd.CategoricalDtype):
        cats = vals.cat.categories
        codes = vals.cat.codes.to_numpy(np.int64)
        used = np.unique(codes)
        remap = np.full(len(cats), -1, np.int64)
        remap[used] = np.arange(used.size)
        return remap[codes], [(str(cats[u]), float("nan"), float("nan")) for u in used]
    if kind == "category":
        codes, uniq = pd.factorize(vals, sort=True)
        return codes.astype(np.int64), [(str(u), math.nan, math.nan) for u in uniq]
    vals = np.asarray(vals, dtype=np.float64)
    missing = ~np.isfinite(vals)
    if not missing.any():
        return _numeric_bins(vals, kind)
    # a logged number left empty in some rows: those rows are a bin of their own
    codes = np.zeros(vals.size, np.int64)
    bins: list[tuple] = []
    if not missing.all():
        codes[~missing], bins = _numeric_bins(vals[~missing], kind)
    codes[missing] = len(bins)
    return codes, [*bins, ("(empty)", math.nan, math.nan)]


def _numeric_bins(vals: NDArray[np.float64], kind: str) -> tuple[NDArray[np.int64], list[tuple]]:
    if kind == "values":
        codes, uniq = pd.factorize(vals, sort=True)
        return codes.astype(np.int64), [(str(u), float(u), float(u)) for u in uniq]
    x = np.log10(np.maximum(vals, 1e-300)) if kind == "log" else vals
    if kind == "linear":
        lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
        edges = np.linspace(lo, hi + 1e-9, 9)
    else:
        edges = np.unique(np.nanquantile(x, np.linspace(0, 1, _N_QUANTILE_BINS + 1)))
    if edges.size < 2:
        edges = np.array([np.nanmin(x), np.nanmax(x) + 1e-9])
    codes = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    conv = (lambda e: float(10 ** e)) if kind == "log" else float
    bins = [(f"{conv(edges[b]):.6g}..{conv(edges[b + 1]):.6g}", conv(edges[b]), conv(edges[b + 1]))
            for b in range(edges.size - 1)]
    return codes.astype(np.int64), bins


def residual_bins(points: pd.DataFrame, residual_m: NDArray[np.float64],
                  sigma_m: NDArray[np.float64], /, *, variables: Iterable[str] | None = None,
                  per_frequency: bool = True) -> pd.DataFrame:
    """Weighted mean residual per bin of every variable, with its standard error.

    Each bin's mean is weighted by 1 / sigma^2 and its standard error is ``1 / sqrt(sum w)``
    (noise only). A bin *fails* when ``|mean| > 3`` standard errors.

    Returns
    -------
    pandas.DataFrame
        ``variable, frequency_hz (NaN: all frequencies), bin, low, high, n, mean_residual_m,
        standard_error_m, z, failing``.
    """
    r = np.asarray(residual_m, dtype=np.float64)
    w = 1.0 / np.asarray(sigma_m, dtype=np.float64) ** 2
    variables = list(varying_variables(points) if variables is None else variables)
    freqs = points["frequency_hz"].to_numpy(np.float64)
    uniq_f = np.unique(freqs)[::-1]
    rows = []
    for var in variables:
        codes, bins = bin_codes(points, var)
        splits = [(np.nan, np.ones(len(r), bool))]
        if per_frequency and var != "frequency" and uniq_f.size > 1:
            splits = [(float(f), freqs == f) for f in uniq_f]
        for f, fsel in splits:
            c = codes[fsel]
            nb = len(bins)
            sw = np.bincount(c, weights=w[fsel], minlength=nb)
            swr = np.bincount(c, weights=w[fsel] * r[fsel], minlength=nb)
            cnt = np.bincount(c, minlength=nb)
            for b in range(nb):
                if cnt[b] < 3 or sw[b] <= 0:
                    continue
                mean = swr[b] / sw[b]
                se = 1.0 / math.sqrt(sw[b])
                label, lo, hi = bins[b]
                rows.append({"variable": var, "frequency_hz": f, "bin": label, "low": lo,
                             "high": hi, "n": int(cnt[b]), "mean_residual_m": float(mean),
                             "standard_error_m": float(se), "z": float(mean / se),
                             "failing": bool(abs(mean) > _FAIL_SE * se)})
    return pd.DataFrame(rows, columns=["variable", "frequency_hz", "bin", "low", "high", "n",
                                       "mean_residual_m", "standard_error_m", "z", "failing"])


def sensor_map(points: pd.DataFrame, residual_m: NDArray[np.float64], /, *,
               tile_px: int | None = None) -> NDArray[np.float64]:
    """Mean residual (m) over the sensor in square tiles, ``(H / tile, W / tile)`` (NaN: empty)."""
    h, w = points.attrs.get("shape", (int(points["row"].max()) + 1, int(points["col"].max()) + 1))
    if tile_px is None:
        # h, w may be NumPy integers, and round() of a NumPy float may not give an int (NumPy 1.x)
        tile_px = max(1, int(round(max(h, w) / 32)))  # noqa: RUF046
    th, tw = -(-h // tile_px), -(-w // tile_px)
    idx = ((points["row"].to_numpy(np.int64) // tile_px) * tw
           + points["col"].to_numpy(np.int64) // tile_px)
    s = np.bincount(idx, weights=np.asarray(residual_m, np.float64), minlength=th * tw)
    n = np.bincount(idx, minlength=th * tw)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / n
    return np.where(n > 0, out, np.nan).reshape(th, tw)

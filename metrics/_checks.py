"""Input checks and NaN-aware reductions shared by the metrics modules (private).

Every public function of :mod:`metrics` converts its array arguments once, here, and raises
``ValueError`` with a message that names the argument and shows the offending value or shape.
A non-finite value (NaN or +-inf) in *data* marks an invalid measurement: it is excluded from
reductions, never an error. The reductions below never emit a ``RuntimeWarning``: an empty
selection returns NaN silently.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def _short(value: object) -> str:
    """A short representation of ``value`` for an error message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def as_float_array(value: ArrayLike, name: str, *, ndim: int | None = None) -> FloatArray:
    """``value`` as a float64 array (a copy is never promised; inputs are never written to)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"{name}={_short(value)} is not convertible to a float array ({exc})"
        raise ValueError(msg) from None
    if ndim is not None and array.ndim != ndim:
        msg = f"{name} has shape {array.shape}, expected {ndim} dimension(s)"
        raise ValueError(msg)
    return array


def as_points(value: ArrayLike, name: str, *, dim: int | None = 3) -> FloatArray:
    """``value`` as an ``ndarray of shape (N, dim)``; ``dim=None`` accepts any positive width."""
    points = as_float_array(value, name)
    if points.ndim != 2 or (dim is not None and points.shape[1] != dim) or points.shape[1] == 0:
        want = f"(N, {dim})" if dim is not None else "(N, D) with D >= 1"
        msg = f"{name} has shape {points.shape}, expected {want}"
        raise ValueError(msg)
    return points


def broadcast_pair(
    a: FloatArray, b: FloatArray, name_a: str, name_b: str
) -> tuple[FloatArray, FloatArray]:
    """``a`` and ``b`` broadcast against each other (read-only views)."""
    try:
        return tuple(np.broadcast_arrays(a, b))  # type: ignore[return-value]
    except ValueError:
        msg = f"{name_a} of shape {a.shape} and {name_b} of shape {b.shape} do not broadcast"
        raise ValueError(msg) from None


def require_frame(df: object, name: str, columns: Sequence[str]) -> pd.DataFrame:
    """``df`` if it is a DataFrame holding ``columns``; ``ValueError`` naming what is missing."""
    if not isinstance(df, pd.DataFrame):
        msg = f"{name} must be a pandas DataFrame; got {type(df).__name__}"
        raise ValueError(msg)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        msg = f"{name} lacks column(s) {missing}; it has {list(df.columns)}"
        raise ValueError(msg)
    return df


def valid_rows(points: FloatArray) -> NDArray[np.bool_]:
    """Rows of ``points`` whose every coordinate is finite."""
    return np.all(np.isfinite(points), axis=1)


def positive_scalar(value: object, name: str, *, allow_zero: bool = False) -> float:
    """``value`` as a finite float > 0 (or >= 0 with ``allow_zero``)."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f"{name}={_short(value)} is not a number"
        raise ValueError(msg) from None
    ok = np.isfinite(number) and (number >= 0.0 if allow_zero else number > 0.0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        msg = f"{name}={number!r} must be finite and {bound}"
        raise ValueError(msg)
    return number


def finite_scalar(value: object, name: str) -> float:
    """``value`` as a finite float."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f"{name}={_short(value)} is not a number"
        raise ValueError(msg) from None
    if not np.isfinite(number):
        msg = f"{name}={number!r} must be finite"
        raise ValueError(msg)
    return number


def finite_values(values: FloatArray) -> FloatArray:
    """The finite entries of ``values``, flattened."""
    flat = values.ravel()
    return flat[np.isfinite(flat)]


def mean_or_nan(values: FloatArray) -> float:
    """Mean of the finite entries, NaN when there are none."""
    good = finite_values(values)
    return float(np.mean(good)) if good.size else float("nan")


def rms_or_nan(values: FloatArray) -> float:
    """Root mean square of the finite entries, NaN when there are none."""
    good = finite_values(values)
    return float(np.sqrt(np.mean(np.square(good)))) if good.size else float("nan")


def std_or_nan(values: FloatArray, *, ddof: int = 1) -> float:
    """Standard deviation of the finite entries, NaN with fewer than ``ddof + 1`` of them."""
    good = finite_values(values)
    return float(np.std(good, ddof=ddof)) if good.size > ddof else float("nan")


def median_or_nan(values: FloatArray) -> float:
    """Median of the finite entries, NaN when there are none."""
    good = finite_values(values)
    return float(np.median(good)) if good.size else float("nan")


def scalar_or_array(values: FloatArray) -> float | FloatArray:
    """A Python float for a 0-d result, the array otherwise."""
    return float(values) if values.ndim == 0 else values

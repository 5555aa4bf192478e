"""Accuracy figures of a depth measurement in the vocabulary of ISO 5725-1.

* **trueness** is the closeness of the *mean* of many measurements to the true value; it is
  reported as the bias (mean error).
* **precision** is the closeness of repeated measurements to each other; under repeatability
  conditions (same camera, same scene, short interval) it is the repeatability standard deviation.
* **accuracy** combines both; the RMSE and the mean absolute error are accuracy figures.

All functions take errors or distances in metres (any unit works; results come back in the unit
of the input) and treat a non-finite value (NaN, +-inf) as an *invalid point*: it is excluded
from the statistic and reported by :func:`valid_fraction` and :func:`summarize_errors`. A
statistic over no valid value is NaN, never an exception or a warning.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from metrics._checks import (
    FloatArray,
    as_float_array,
    finite_values,
    mean_or_nan,
    median_or_nan,
    rms_or_nan,
    std_or_nan,
)

__all__ = [
    "mean_absolute_error",
    "precision",
    "rmse",
    "summarize_errors",
    "temporal_noise",
    "trueness",
    "valid_fraction",
]


def trueness(errors_m: ArrayLike, /) -> float:
    """Bias: the mean of the valid errors.

    Parameters
    ----------
    errors_m : array_like of any shape
        Measured minus true value, in m. Non-finite entries are invalid and excluded.

    Returns
    -------
    float
        Mean error in m; NaN when no entry is valid.

    Examples
    --------
    >>> trueness([0.01, 0.03, float("nan")])
    0.02
    """
    return mean_or_nan(as_float_array(errors_m, "errors_m"))


def rmse(errors_m: ArrayLike, /) -> float:
    """Root mean square of the valid errors, in the unit of ``errors_m``.

    ``rmse**2 == trueness**2 + (n - 1) / n * std**2``: it contains bias and spread.

    Examples
    --------
    >>> round(rmse([3.0, -4.0, float("nan")]) ** 2, 12)
    12.5
    """
    return rms_or_nan(as_float_array(errors_m, "errors_m"))


def mean_absolute_error(errors_m: ArrayLike, /) -> float:
    """Mean of ``|error|`` over the valid errors, in the unit of ``errors_m``.

    Examples
    --------
    >>> mean_absolute_error([-0.02, 0.04])
    0.03
    """
    return mean_or_nan(np.abs(as_float_array(errors_m, "errors_m")))


def valid_fraction(values: ArrayLike, /) -> float:
    """Fraction of the entries of ``values`` that are finite (valid points).

    Returns NaN for an empty array (a fraction of nothing is undefined).

    Examples
    --------
    >>> valid_fraction([1.0, float("nan"), 2.0, float("inf")])
    0.5
    """
    array = as_float_array(values, "values")
    if array.size == 0:
        return float("nan")
    return float(np.count_nonzero(np.isfinite(array)) / array.size)


def _per_point_variance(
    samples: FloatArray, *, axis: int, ddof: int
) -> tuple[FloatArray, FloatArray]:
    """NaN-aware variance along ``axis`` and the number of valid samples per point.

    Returns ``(variance, count)``; the variance is NaN where ``count <= ddof``.
    """
    good = np.isfinite(samples)
    count = np.count_nonzero(good, axis=axis).astype(np.float64)
    filled = np.where(good, samples, 0.0)
    mean = np.divide(
        filled.sum(axis=axis), count, out=np.full(count.shape, np.nan), where=count > 0
    )
    deviation = np.where(good, samples - np.expand_dims(mean, axis), 0.0)
    dof = count - ddof
    variance = np.divide(
        np.square(deviation).sum(axis=axis), dof, out=np.full(count.shape, np.nan), where=dof > 0
    )
    return variance, count


def _check_repeat_axis(samples: FloatArray, axis: int, name: str) -> int:
    if samples.ndim == 0:
        msg = f"{name} is a scalar; expected repeated measurements along an axis"
        raise ValueError(msg)
    if not -samples.ndim <= axis < samples.ndim:
        msg = f"axis={axis} is out of range for {name} of shape {samples.shape}"
        raise ValueError(msg)
    axis %= samples.ndim
    if samples.shape[axis] < 2:
        msg = (
            f"{name} has shape {samples.shape}: at least 2 repeats are needed along "
            f"axis={axis} to estimate a spread"
        )
        raise ValueError(msg)
    return axis


def precision(repeats_m: ArrayLike, /, *, axis: int = 0) -> float:
    """Pooled repeatability standard deviation of repeated measurements of the same points.

    Parameters
    ----------
    repeats_m : array_like
        Repeated measurements, in m; ``axis`` runs over the repeats (frames), the other axes over
        the points (e.g. ``ndarray of shape (n_frames, H, W)``). Non-finite entries are invalid.
    axis : int, optional
        The repeat axis (default 0).

    Returns
    -------
    float
        ``s_r`` in m. NaN when no point has two valid repeats.

    Raises
    ------
    ValueError
        When there are fewer than 2 repeats along ``axis``.

    Notes
    -----
    For point ``i`` with ``n_i`` valid repeats, ``s_i^2`` is the sample variance (``ddof=1``).
    The pooled variance is weighted by the degrees of freedom,
    ``s_r^2 = sum((n_i - 1) s_i^2) / sum(n_i - 1)`` over points with ``n_i >= 2``, which is the
    plain mean of the per-point variances when no value is missing (ISO 5725-2). With ``n``
    repeats of ``m`` points of true spread ``sigma``, ``s_r^2 / sigma^2`` follows
    ``chi2(m (n - 1)) / (m (n - 1))``.

    Examples
    --------
    >>> round(precision([[1.0, 10.0], [3.0, 14.0]]) ** 2, 12)  # (2 + 8) / 2
    5.0
    """
    samples = as_float_array(repeats_m, "repeats_m")
    axis = _check_repeat_axis(samples, axis, "repeats_m")
    variance, count = _per_point_variance(samples, axis=axis, ddof=1)
    dof = count - 1.0
    usable = dof > 0
    total_dof = float(dof[usable].sum())
    if total_dof == 0.0:
        return float("nan")
    return float(np.sqrt(np.sum(variance[usable] * dof[usable]) / total_dof))


def temporal_noise(frames_m: ArrayLike, /, *, ddof: int = 1) -> FloatArray:
    """Per-point standard deviation over frames (axis 0): the temporal noise map.

    Parameters
    ----------
    frames_m : array_like of shape (n_frames, ...)
        A stack of depth frames in m, e.g. ``ndarray of shape (n_frames, H, W)``.
    ddof : int, optional
        Delta degrees of freedom (default 1, the unbiased variance).

    Returns
    -------
    ndarray of shape frames_m.shape[1:]
        Standard deviation in m per point; NaN where fewer than ``ddof + 1`` frames are valid.

    Examples
    --------
    >>> temporal_noise([[0.0, 1.0], [2.0, float("nan")]])
    array([1.41421356,        nan])
    """
    samples = as_float_array(frames_m, "frames_m")
    if ddof < 0:
        msg = f"ddof={ddof} must be >= 0"
        raise ValueError(msg)
    _check_repeat_axis(samples, 0, "frames_m")
    variance, _ = _per_point_variance(samples, axis=0, ddof=ddof)
    return np.sqrt(variance)


def summarize_errors(errors_m: ArrayLike, /) -> dict[str, float | int]:
    """The usual error statistics in one dictionary.

    Parameters
    ----------
    errors_m : array_like of any shape
        Measured minus true value in m; non-finite entries are invalid.

    Returns
    -------
    dict
        ``count`` (valid values), ``n_total``, ``n_invalid``, ``valid_fraction``,
        ``mean_m`` (trueness), ``std_m`` (``ddof=1``), ``rmse_m``, ``median_m``,
        ``p95_abs_m`` (95th percentile of ``|error|``, linear interpolation). Statistics over no
        valid value are NaN (``std_m`` needs two).

    Examples
    --------
    >>> s = summarize_errors([0.001, -0.001, float("nan")])
    >>> s["count"], s["n_invalid"], s["mean_m"]
    (2, 1, 0.0)
    """
    values = as_float_array(errors_m, "errors_m")
    good = finite_values(values)
    return {
        "count": int(good.size),
        "n_total": int(values.size),
        "n_invalid": int(values.size - good.size),
        "valid_fraction": float(good.size / values.size) if values.size else float("nan"),
        "mean_m": mean_or_nan(good),
        "std_m": std_or_nan(good, ddof=1),
        "rmse_m": rms_or_nan(good),
        "median_m": median_or_nan(good),
        "p95_abs_m": float(np.percentile(np.abs(good), 95.0)) if good.size else float("nan"),
    }

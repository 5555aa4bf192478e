"""Range figures read off curves sampled over distance.

The curves are 1-D arrays sampled at set-point distances (a rail sweep, a simulated sweep):
``distance_m`` gives the abscissa, in any order; it is sorted here. Distances must be finite and
distinct. Curve values may be NaN (no valid measurement at that distance), and each function says
how it treats them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metrics._checks import (
    FloatArray,
    as_float_array,
    broadcast_pair,
    finite_scalar,
    median_or_nan,
    positive_scalar,
    scalar_or_array,
)

__all__ = [
    "first_reaching",
    "power_ratio_at_equal_distance",
    "range_at_accuracy",
    "ratio",
]


def _sorted_curve(
    distance_m: ArrayLike, values: ArrayLike, values_name: str
) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """Check a sampled curve and return it sorted by distance, with the sort order."""
    distance = as_float_array(distance_m, "distance_m", ndim=1)
    curve = as_float_array(values, values_name, ndim=1)
    if curve.shape != distance.shape:
        msg = f"{values_name} has shape {curve.shape} but distance_m has shape {distance.shape}"
        raise ValueError(msg)
    if distance.size == 0:
        msg = "distance_m is empty"
        raise ValueError(msg)
    if not np.all(np.isfinite(distance)):
        bad = distance[~np.isfinite(distance)]
        msg = f"distance_m must be finite; got {bad[:5]!r}"
        raise ValueError(msg)
    order = np.argsort(distance, kind="stable")
    distance = distance[order]
    if np.any(np.diff(distance) == 0):
        repeated = np.unique(distance[1:][np.diff(distance) == 0])
        msg = f"distance_m has repeated values {repeated[:5]!r}; aggregate them first"
        raise ValueError(msg)
    return distance, curve[order], order


def range_at_accuracy(
    distance_m: ArrayLike,
    mean_error_m: ArrayLike,
    threshold_m: float,
    /,
    *,
    interpolate: bool = False,
) -> float:
    """The largest distance up to which ``|mean error| <= threshold``, from the nearest distance.

    Parameters
    ----------
    distance_m : array_like of shape (n,)
        Set-point distances in m (any order; finite and distinct).
    mean_error_m : array_like of shape (n,)
        Mean error (bias) at each distance in m. NaN counts as failing (no valid measurement
        cannot be within accuracy).
    threshold_m : float
        The accuracy limit in m (> 0), e.g. 0.005 for "range at 0.5 cm accuracy".
    interpolate : bool, optional
        ``False`` (default): return the **last passing distance of the first contiguous passing
        run**, scanning from the nearest distance, without interpolation. A later pass after a
        failure does not extend the range. ``True``: linearly interpolate the mean error between
        that last pass and the first failure and return the distance where ``|error|`` first
        reaches the threshold; when the first failure is NaN there is nothing to interpolate
        and the last passing distance is returned.

    Returns
    -------
    float
        Range in m. NaN when the nearest distance already fails. When no distance fails the
        farthest distance is returned: the true range is then *at least* that (censored).

    Examples
    --------
    >>> d = [0.5, 1.0, 1.5, 2.0, 2.5]
    >>> e = [0.001, 0.002, 0.004, 0.008, 0.003]
    >>> range_at_accuracy(d, e, 0.005)
    1.5
    >>> range_at_accuracy(d, e, 0.005, interpolate=True)
    1.625
    """
    distance, error, _ = _sorted_curve(distance_m, mean_error_m, "mean_error_m")
    threshold = positive_scalar(threshold_m, "threshold_m")
    with np.errstate(invalid="ignore"):
        passing = np.abs(error) <= threshold  # NaN compares False: fails
    if not passing[0]:
        return float("nan")
    failing = np.flatnonzero(~passing)
    if failing.size == 0:
        return float(distance[-1])
    first_fail = int(failing[0])
    last_pass = first_fail - 1
    d0, d1 = distance[last_pass], distance[first_fail]
    e0, e1 = error[last_pass], error[first_fail]
    if not interpolate or not np.isfinite(e1):
        return float(d0)
    # e(t) = e0 + t (e1 - e0) leaves [-thr, thr] through the side of e1's sign.
    level = np.copysign(threshold, e1)
    t = (level - e0) / (e1 - e0)
    return float(d0 + np.clip(t, 0.0, 1.0) * (d1 - d0))


def first_reaching(
    distance_m: ArrayLike, values: ArrayLike, level: float, /, *, rtol: float = 1e-6
) -> float:
    """The smallest distance at which ``values`` reach ``level``.

    Used for "the distance at which the integration time reaches its maximum": an automatic
    exposure clamps at ``t_max``, and the first distance where the curve equals ``t_max`` (within
    ``rtol``) is where the camera runs out of exposure headroom.

    Parameters
    ----------
    distance_m : array_like of shape (n,)
        Distances in m (any order; finite and distinct).
    values : array_like of shape (n,)
        The curve; NaN never reaches.
    level : float
        The level (finite).
    rtol : float, optional
        Relative tolerance: a value reaches when ``value >= level - rtol * |level|``.

    Returns
    -------
    float
        Distance in m (a sample distance, not interpolated); NaN when no value reaches ``level``.

    Examples
    --------
    >>> first_reaching([1.0, 2.0, 3.0, 4.0], [1e-4, 4e-4, 1e-3, 1e-3], 1e-3)
    3.0
    """
    distance, curve, _ = _sorted_curve(distance_m, values, "values")
    target = finite_scalar(level, "level")
    tolerance = positive_scalar(rtol, "rtol", allow_zero=True)
    with np.errstate(invalid="ignore"):
        reached = np.flatnonzero(curve >= target - tolerance * abs(target))
    return float(distance[reached[0]]) if reached.size else float("nan")


def ratio(a: ArrayLike, b: ArrayLike, /) -> float | FloatArray:
    """Elementwise ``a / b``, NaN where the ratio is undefined.

    Undefined: ``b == 0`` or either operand non-finite. Inputs broadcast; a 0-d result comes back
    as a Python float.

    Examples
    --------
    >>> ratio([1.0, 1.0, 0.0, float("nan")], [2.0, 0.0, 0.0, 1.0])
    array([0.5, nan, nan, nan])
    """
    num, den = broadcast_pair(as_float_array(a, "a"), as_float_array(b, "b"), "a", "b")
    defined = np.isfinite(num) & np.isfinite(den) & (den != 0)
    out = np.divide(num, den, out=np.full(num.shape, np.nan), where=defined)
    return scalar_or_array(out)


def power_ratio_at_equal_distance(
    distance_m: ArrayLike,
    power_a: ArrayLike,
    power_b: ArrayLike,
    /,
    *,
    where: ArrayLike | None = None,
) -> float:
    """Median over the common distances of ``power_a / power_b``.

    "System B needs k times less power than A at the same distance": both curves are sampled on
    the same distances; the ratio is taken at every distance where both are valid and
    ``power_b != 0``, and the median is robust to the few distances where one of the systems is
    clamped (e.g. at maximum integration time).

    Parameters
    ----------
    distance_m : array_like of shape (n,)
        The common distances in m (finite, distinct).
    power_a, power_b : array_like of shape (n,)
        Power (or energy per frame, or integration time) of each system at each distance; NaN
        marks a missing sample.
    where : array_like of bool, shape (n,), optional
        Restrict to these distances, e.g. ``(t_a < t_max) & (t_b < t_max)`` to keep only the
        distances where neither exposure is clamped.

    Returns
    -------
    float
        Median ratio; NaN when no distance qualifies.

    Examples
    --------
    >>> d = [1.0, 2.0, 3.0]
    >>> power_ratio_at_equal_distance(d, [3.0, 12.0, 20.0], [1.0, 4.0, 20.0], where=[1, 1, 0])
    3.0
    """
    distance, a_sorted, order = _sorted_curve(distance_m, power_a, "power_a")
    b = as_float_array(power_b, "power_b", ndim=1)
    if b.shape != distance.shape:
        msg = f"power_b has shape {b.shape} but distance_m has shape {distance.shape}"
        raise ValueError(msg)
    ratios = np.asarray(ratio(a_sorted, b[order]), dtype=np.float64)
    if where is not None:
        mask = np.asarray(where)
        boolean = mask.dtype.kind == "b" or (
            mask.dtype.kind in "iu" and bool(np.all((mask == 0) | (mask == 1)))
        )
        if mask.shape != distance.shape or not boolean:
            msg = f"where must be a boolean array of shape {distance.shape}; got {mask!r}"
            raise ValueError(msg)
        ratios = ratios[mask.astype(bool)[order]]
    return median_or_nan(ratios)

"""A per-pixel pattern as a random effect: row, column and gradient structure, pixels shrunk.

A sensor's fixed pattern (FPPN: each pixel's own delay) is not thousands of unrelated numbers:
the demodulation signal reaches a pixel through its row driver and its column readout, along
a clock tree that adds a smooth gradient, and only then through the pixel itself. So the
pattern is modelled as

    o[r, c] = R[r] + C[c] + g x y + u[r, c]

(``x``, ``y`` the column and row centred and scaled to [-1, 1]: the additive ``R`` and ``C``
already hold every gradient along one axis; ``g`` the clock tree's twist), with ``R``, ``C`` and
``u`` random effects of variances ``tau_R^2``, ``tau_C^2``, ``tau_u^2``. Given each pixel's
measured offset ``m`` and its information ``w = 1 / var(m)`` (from the noise floor and the number
of points it has), the structure is fitted by weighted alternating means, each variance by the
method of moments (the spread of the estimates less their noise), and every component is
shrunk toward zero by its empirical-Bayes factor ``tau^2 / (tau^2 + v)`` (``v`` the noise variance
of that estimate). The effective number of parameters is the sum of those factors (the trace of
the smoother), a few for a pattern below the noise and the full count only when every pixel's
own offset stands well above its noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

_ITER = 50
_TOL = 1e-12


@dataclass(frozen=True)
class PatternEstimate:
    """The shrunk pattern of every label and its variance components (m, m^2); ``structure``:
    ``(centre, row effects, column effects, twist, rows, cols)`` for :meth:`predict`."""

    offset_m: NDArray[np.float64]
    k_effective: float
    row_sigma_m: float
    col_sigma_m: float
    pixel_sigma_m: float
    twist_m: float
    structure: tuple = ()

    def predict(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.float64]:
        """The pattern's structure (constant, shrunk row and column effects, twist) at pixels
        the estimate did not see: the best prediction of a pixel whose own part is unknown (its
        expectation is 0). A row or column the estimate never saw contributes 0."""
        centre, row_s, col_s, twist, n_r, n_c = self.structure
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        r_ok = (rows >= 0) & (rows < n_r)
        c_ok = (cols >= 0) & (cols < n_c)
        x = 2.0 * cols / max(n_c - 1, 1) - 1.0
        y = 2.0 * rows / max(n_r - 1, 1) - 1.0
        return (centre + np.where(r_ok, row_s[np.clip(rows, 0, n_r - 1)], 0.0)
                + np.where(c_ok, col_s[np.clip(cols, 0, n_c - 1)], 0.0) + twist * x * y)


def _means(groups: NDArray[np.int64], y: NDArray[np.float64], w: NDArray[np.float64], n: int):
    """Weighted mean of ``y`` per group and the information (sum of weights) of each mean."""
    sw = np.bincount(groups, weights=w, minlength=n)
    swy = np.bincount(groups, weights=w * y, minlength=n)
    return np.where(sw > 0, swy / np.maximum(sw, 1e-300), 0.0), sw


def _moments(est: NDArray[np.float64], info: NDArray[np.float64]) -> float:
    """Method-of-moments variance of the true values behind noisy estimates (>= 0)."""
    ok = info > 0
    if not ok.any():
        return 0.0
    e = est[ok]
    return max(float(np.mean(e * e - 1.0 / info[ok])), 0.0)


def _shrink(est, info, tau2):
    factor = np.where(info > 0, tau2 / (tau2 + 1.0 / np.maximum(info, 1e-300)), 0.0)
    return est * factor, float(factor.sum())


def structured_shrinkage(rows: NDArray[np.int64], cols: NDArray[np.int64],
                         offset_m: NDArray[np.float64], info: NDArray[np.float64],
                         ) -> PatternEstimate:
    """Row + column + twist structure and shrunk pixel parts of a per-pixel offset map.

    Parameters
    ----------
    rows, cols : ndarray of int
        The pixel of each label.
    offset_m : ndarray
        Each label's measured offset (m): the weighted mean of what the model leaves there.
    info : ndarray
        Its information, 1 / variance (1 / m^2); 0: no data (the label gets 0).
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    m = np.asarray(offset_m, dtype=np.float64)
    w = np.asarray(info, dtype=np.float64)
    w = np.where(np.isfinite(m) & np.isfinite(w), w, 0.0)
    m = np.where(w > 0, m, 0.0)
    n_r, n_c = int(rows.max()) + 1, int(cols.max()) + 1
    x = 2.0 * cols / max(n_c - 1, 1) - 1.0
    y = 2.0 * rows / max(n_r - 1, 1) - 1.0
    xy = x * y
    row_eff = np.zeros(n_r)
    col_eff = np.zeros(n_c)
    twist = 0.0
    for _ in range(_ITER):  # backfitting of the additive structure (weighted)
        before = (row_eff.copy(), col_eff.copy(), twist)
        rest = m - col_eff[cols] - twist * xy
        row_eff, row_info = _means(rows, rest, w, n_r)
        rest = m - row_eff[rows] - twist * xy
        col_eff, col_info = _means(cols, rest, w, n_c)
        rest = m - row_eff[rows] - col_eff[cols]
        den = float(np.sum(w * xy * xy))
        twist = float(np.sum(w * xy * rest)) / den if den > 0 else 0.0
        change = max(float(np.max(np.abs(row_eff - before[0]), initial=0.0)),
                     float(np.max(np.abs(col_eff - before[1]), initial=0.0)),
                     abs(twist - before[2]))
        if change < _TOL:
            break
    # the mean of the pattern is the fit's constant offset (the nuisance term): row effects
    # carry it here; the shrinkage acts on deviations from it
    centre = float(np.sum(row_info * row_eff) / max(row_info.sum(), 1e-300))
    col_centre = float(np.sum(col_info * col_eff) / max(col_info.sum(), 1e-300))
    row_dev = row_eff - centre
    col_eff = col_eff - col_centre  # what the backfitting left there is the constant's too
    centre += col_centre
    tau_r = _moments(row_dev, row_info)
    tau_c = _moments(col_eff, col_info)
    row_s, k_r = _shrink(row_dev, row_info, tau_r)
    col_s, k_c = _shrink(col_eff, col_info, tau_c)
    pixel = m - row_eff[rows] - col_eff[cols] - twist * xy
    tau_u = _moments(pixel, w)
    pix_s, k_u = _shrink(pixel, w, tau_u)
    offsets = centre + row_s[rows] + col_s[cols] + twist * xy + pix_s
    offsets = np.where(w > 0, offsets, 0.0)
    return PatternEstimate(offsets, 2.0 + k_r + k_c + k_u, float(np.sqrt(tau_r)),
                           float(np.sqrt(tau_c)), float(np.sqrt(tau_u)), twist,
                           (centre, row_s, col_s, twist, n_r, n_c))

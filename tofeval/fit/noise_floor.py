"""The noise floor: the per-point noise sigma of a set, from repeated frames or neighbours."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.errors import InputError


@dataclass(frozen=True, eq=False)
class NoiseFloor:
    """Per-point noise sigma of one frame's measured distance, and how it was estimated.

    Attributes
    ----------
    sigma_m : ndarray of shape (n,)
        Noise sigma (m) of each row of the point table.
    source : {"repeats", "neighbours"}
        From repeated frames, or (no repeats in the set) from differences of neighbouring
        points of the same frame.
    cells : ndarray of int, shape (n,)
        Cell of each row: rows of one cell measure the same thing (same condition, pixel and
        frequency) in repeated frames.
    n_cells : int
    within_dof : int
        Degrees of freedom of the within-cell deviations (0 without repeats).
    curve : pandas.DataFrame
        The pooled estimates: ``frequency_index, amplitude_dn, sigma_m, dof``.
    group_factor : pandas.DataFrame
        ``repeat_group, frequency_index, factor`` (variance ratio to the amplitude curve).
    """

    sigma_m: NDArray[np.float64]
    source: str
    cells: NDArray[np.int64]
    n_cells: int
    within_dof: int
    curve: pd.DataFrame
    group_factor: pd.DataFrame

    @property
    def rms_m(self) -> float:
        """The noise floor: RMS of the per-point sigmas (m)."""
        return float(np.sqrt(np.mean(self.sigma_m ** 2)))

    @property
    def note(self) -> str:
        if self.source == "repeats":
            return (f"noise floor from {self.within_dof} degrees of freedom of repeated frames "
                    "(within-repeat deviations, pooled by amplitude and condition)")
        return ("no repeated frames in the set: noise floor from differences of neighbouring "
                "points of the same frame (an upper estimate: point-to-point biases such as a "
                "per-pixel pattern add to it); consistency tests are less reliable")


def cell_labels(points: pd.DataFrame) -> NDArray[np.int64]:
    """Label of the (condition, pixel, frequency) cell of every row of the point table."""
    w = int(points["col"].max()) + 1
    h = int(points["row"].max()) + 1
    n_f = int(points["frequency_index"].max()) + 1
    key = ((points["repeat_group"].to_numpy(np.int64) * (h * w)
            + points["row"].to_numpy(np.int64) * w + points["col"].to_numpy(np.int64)) * n_f
           + points["frequency_index"].to_numpy(np.int64))
    codes, _ = pd.factorize(key)
    return codes.astype(np.int64)


def _trimmed_mean(values: NDArray[np.float64]) -> float:
    """Mean of squared deviations after dropping gross outliers (> 6 robust sigmas)."""
    if values.size == 0:
        return float("nan")
    robust = np.median(values) / 0.4549  # median of chi2(1) is 0.4549
    keep = values <= 36.0 * robust if robust > 0 else np.ones(values.size, bool)
    return float(np.mean(values[keep]))


def _curve(log_a: NDArray, var: NDArray, weight: NDArray, n_bins: int):
    """Pooled variance in amplitude-quantile bins: (bin centres, variances, dof)."""
    edges = np.unique(np.quantile(log_a, np.linspace(0, 1, n_bins + 1)))
    if edges.size < 2:
        return (np.array([np.median(log_a)]), np.array([_trimmed_mean(var)]),
                np.array([weight.sum()]))
    idx = np.clip(np.searchsorted(edges, log_a, side="right") - 1, 0, edges.size - 2)
    centres, variances, dofs = [], [], []
    for b in range(edges.size - 1):
        sel = idx == b
        if sel.sum() < 8:
            continue
        centres.append(float(np.median(log_a[sel])))
        variances.append(_trimmed_mean(var[sel]))
        dofs.append(float(weight[sel].sum()))
    return np.array(centres), np.array(variances), np.array(dofs)


def _interp_log(x: NDArray, xc: NDArray, yc: NDArray) -> NDArray:
    """Piecewise-linear interpolation of log variance in log amplitude, linear extrapolation
    with the end slopes (clipped to the physical range: variance ~ A^-3 .. A^+1)."""
    ly = np.log(np.maximum(yc, 1e-300))
    if xc.size == 1:
        return np.full(x.shape, yc[0])
    out = np.interp(x, xc, ly)
    s_lo = np.clip((ly[1] - ly[0]) / max(xc[1] - xc[0], 1e-12), -3.0 * np.log(10), np.log(10))
    s_hi = np.clip((ly[-1] - ly[-2]) / max(xc[-1] - xc[-2], 1e-12), -3.0 * np.log(10), np.log(10))
    lo, hi = x < xc[0], x > xc[-1]
    out[lo] = ly[0] + s_lo * (x[lo] - xc[0])
    out[hi] = ly[-1] + s_hi * (x[hi] - xc[-1])
    return np.exp(out)


def noise_floor(points: pd.DataFrame, /, *, residual: str = "residual_m") -> NoiseFloor:
    """Estimate each point's single-frame noise sigma (see the module docstring).

    Parameters
    ----------
    points : pandas.DataFrame
        A point table (:func:`points_table`).
    residual : str
        The column whose frame-to-frame scatter is the noise (measured minus ideal distance).

    Returns
    -------
    NoiseFloor
    """
    r = points[residual].to_numpy(np.float64)
    fi = points["frequency_index"].to_numpy(np.int64)
    log_a = np.log10(points["amplitude_dn"].to_numpy(np.float64))
    grp = points["repeat_group"].to_numpy(np.int64)
    cells = cell_labels(points)
    n_cells = int(cells.max()) + 1
    count = np.bincount(cells, minlength=n_cells)
    mean = np.bincount(cells, weights=r, minlength=n_cells) / np.maximum(count, 1)
    multi = count[cells] >= 2
    if multi.sum() >= 20:
        source = "repeats"
        nc = count[cells[multi]].astype(np.float64)
        var_pt = (r[multi] - mean[cells[multi]]) ** 2 * nc / (nc - 1.0)
        dof_pt = (nc - 1.0) / nc
        sel_rows = np.flatnonzero(multi)
        within_dof = int(np.sum(count[count >= 2] - 1))
    else:
        source = "neighbours"
        sel_rows, var_pt = _neighbour_pairs(points, r)
        dof_pt = np.full(var_pt.size, 0.5)
        within_dof = 0
    if var_pt.size < 8:
        raise InputError(points.attrs.get("set", "points"), "raw",
                         "too few points to estimate the noise floor (need repeated frames or "
                         "several points per frame)")
    sigma2 = np.empty(len(r))
    curve_rows = []
    n_f = int(fi.max()) + 1
    for j in range(n_f):
        sel = fi[sel_rows] == j
        if not sel.any():
            sel = np.ones(sel_rows.size, bool)
        n_bins = int(np.clip(sel.sum() // 2000, 4, 16))
        xc, yc, dc = _curve(log_a[sel_rows][sel], var_pt[sel], dof_pt[sel], n_bins)
        rows_j = fi == j
        sigma2[rows_j] = _interp_log(log_a[rows_j], xc, yc)
        curve_rows += [{"frequency_index": j, "amplitude_dn": float(10 ** x),
                        "sigma_m": float(np.sqrt(y)), "dof": float(d)}
                       for x, y, d in zip(xc, yc, dc, strict=True)]
    # condition factor: the variance ratio of each (condition, frequency) to the amplitude
    # curve, shrunk toward 1 with a prior weight of 20 degrees of freedom
    key = grp * n_f + fi
    k_sel = key[sel_rows]
    ratio_num = np.bincount(k_sel, weights=var_pt * dof_pt, minlength=int(key.max()) + 1)
    ratio_den = np.bincount(k_sel, weights=sigma2[sel_rows] * dof_pt, minlength=int(key.max()) + 1)
    dof_k = np.bincount(k_sel, weights=dof_pt, minlength=int(key.max()) + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ratio_den > 0, ratio_num / ratio_den, 1.0)
    prior = 20.0
    factor = np.clip((dof_k * ratio + prior) / (dof_k + prior), 0.05, 50.0)
    sigma2 = sigma2 * factor[key]
    sigma = np.sqrt(sigma2)
    present = np.flatnonzero(dof_k > 0)
    gf = pd.DataFrame({"repeat_group": present // n_f, "frequency_index": present % n_f,
                       "factor": factor[present], "dof": dof_k[present]})
    return NoiseFloor(sigma, source, cells, n_cells, within_dof, pd.DataFrame(curve_rows), gf)


def screen(points: pd.DataFrame, noise: NoiseFloor, /, *,
           max_phase_noise_rad: float = 0.5) -> tuple[pd.DataFrame, NoiseFloor]:
    """Drop the points too dim to measure a phase: single-frame phase noise above
    ``max_phase_noise_rad`` (there the phase error is far from Gaussian and wraps, and such
    points carry almost no weight anyway). Returns the kept rows and their noise floor."""
    f = points["frequency_hz"].to_numpy(np.float64)
    sigma_rad = noise.sigma_m * 4.0 * np.pi * f / SPEED_OF_LIGHT
    keep = np.isfinite(sigma_rad) & (sigma_rad <= max_phase_noise_rad)
    if keep.all():
        return points, noise
    if not keep.any():
        raise InputError(points.attrs.get("set", "points"), "raw",
                         f"no point with a phase noise below {max_phase_noise_rad} rad (too dim)")
    attrs = dict(points.attrs)
    kept = points[keep].reset_index(drop=True)
    kept.attrs.update(attrs)
    cells = pd.factorize(noise.cells[keep])[0].astype(np.int64)
    return kept, dataclasses.replace(noise, sigma_m=noise.sigma_m[keep], cells=cells,
                                     n_cells=int(cells.max()) + 1)


def _neighbour_pairs(points: pd.DataFrame, r: NDArray[np.float64]):
    """Rows and half squared differences to the nearest point of the same frame and frequency."""
    from scipy.spatial import cKDTree

    key = (points["capture_index"].to_numpy(np.int64) * 64
           + points["frequency_index"].to_numpy(np.int64))
    u = points["u"].to_numpy(np.float64)
    v = points["v"].to_numpy(np.float64)
    rows_out, var_out = [], []
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    for idx in np.split(order, bounds):
        if idx.size < 2:
            continue
        tree = cKDTree(np.column_stack([u[idx], v[idx]]))
        _, nn = tree.query(np.column_stack([u[idx], v[idx]]), k=2)
        j = idx[nn[:, 1]]
        first = idx < j  # each pair once
        rows_out.append(idx[first])
        var_out.append(0.5 * (r[idx[first]] - r[j[first]]) ** 2)
    if not rows_out:
        return np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(rows_out), np.concatenate(var_out)

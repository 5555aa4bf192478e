"""From a fitted model to a calibration: every fitted effect with an inverse becomes a correction
of new frames (``tofeval compare --calibration-out``, ``tofeval diagnose --calibration-out``).

Each effect term of the fit is offered to its effect's ``correction`` hook
(``tofeval.effects.base.Effect.correction``) with its fitted coefficients, their covariance and
its fitted fixed offsets; what the hook returns (an ``Inverse``) becomes:

- ``polynomial``: a :class:`tofeval.pipeline.delays.DelayCorrection` of the same polynomial,
  rows in the raw frame's frequency order (the fit indexes frequencies highest first), with its
  covariance block and the range of the covariate the fit saw (``amplitude_smooth_dn`` for
  ``amplitude_dn``: the column the signature reads). Its covariate must be each point's
  amplitude or a condition of the frame (constant within every capture): nothing else is known
  when a new frame is processed;
- ``pixel_map``: a per-pixel delay map with its uncertainty (the fixed offsets'
  ``1 / sqrt(sum w^2)``), its mean per frequency removed: with one offset per pixel the fit's
  constant offset per frequency is in the map, and no correction written here holds that
  constant (it is the camera's distance offset, compare's nuisance term, in every model);
- ``phase_series`` (the wobble): a ``GlobalWobbleTable`` of ``WOBBLE_NODES`` nodes per
  frequency, the series read at the MEASURED phase (``phi_meas = psi + w(psi)`` solved for the
  demodulator's ``psi``), zero per-pixel offsets, and each node's uncertainty
  ``sqrt(b C b) / (1 + w'(psi))``.

An effect without a hook (or whose hook returns None) is listed as not correctable with its
``reduced_by`` (the capture mode that reduces it: spot-mode direct/global separation for
multipath and lens scatter) or, failing that, its ``separating_hint``.

The constant: every polynomial is zero at its reference (the centre of its fitted span, or the
effect's ``t_ref``) and every map has zero mean, because the fit's constant offset per
frequency (compare's nuisance term) takes the rest. That constant - the camera's fixed delay
plus each effect's value at its reference - is written as one more correction, ``offset``
(kind ``constant``, per frequency, with its covariance), so that the corrected distance is the
set's own absolute scale; ``offset=False`` (``--no-offset``) leaves it out, for a calibration
to be merged with one that holds the camera's offset already (a calibrate wobble table). The
nuisance scale per frequency is never written (it is reported): a clock's scale is not a delay.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from tofeval.effects.base import GroupOffsets, Inverse
from tofeval.errors import InputError
from tofeval.fit.least_squares import fixed_offsets, user_call
from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable
from tofeval.pipeline.delays import AMPLITUDE, CameraIdentity, DelayCorrection
from tofeval.pipeline.phasor import SPEED_OF_LIGHT_M_PER_S

#: nodes per frequency of a wobble table made from a fitted series: 9.6 per period of the
#: series' highest order (40), 96 per period of its main term (order 4)
WOBBLE_NODES = 384


@dataclass
class FittedCalibration:
    """The calibration a fit gives, and what each of the model's effects became."""

    calibration: Calibration
    #: one per effect of the model: ``effect``, ``correctable``, and for a correction its
    #: ``kind``, ``covariate``, ``fitted_range``, uncertainty figures; else ``reason`` and
    #: ``reduced_by``
    entries: list[dict[str, Any]] = field(default_factory=list)
    #: what of the fit's gauge is not written: ``scale`` per frequency (raw order), and
    #: ``offset_m`` when the offset is left out
    not_written: dict[str, list[float]] = field(default_factory=dict)
    #: the constant offset per frequency (``offset_m``, ``sigma_m``, raw order; ``written``)
    offset: dict[str, Any] = field(default_factory=dict)

    @property
    def correctable(self) -> list[str]:
        return [e["effect"] for e in self.entries if e["correctable"]]

    @property
    def not_correctable(self) -> list[dict[str, Any]]:
        return [e for e in self.entries if not e["correctable"]]

    def to_json(self) -> dict[str, Any]:
        return {"corrections": [e for e in self.entries if e["correctable"]],
                "not_correctable": self.not_correctable, "offset": self.offset,
                "not_written": self.not_written}


def calibration_from_fit(comparison: Any, /, *, camera: CameraIdentity | None = None,
                         source: dict[str, Any] | None = None,
                         offset: bool = True) -> FittedCalibration:
    """Every fitted effect of ``comparison`` (:class:`tofeval.fit.compare.Comparison`) that has
    an inverse, as a calibration of new frames (see the module docstring).

    Parameters
    ----------
    comparison : Comparison
        The fitted model (its point table gives the frequencies, sensor shape and covariate
        ranges).
    camera : CameraIdentity, optional
        The camera the set was taken with (recorded in the calibration, refused for another).
    source : dict, optional
        Provenance stored with every correction (the set, the command).
    offset : bool
        Write the fit's constant offset per frequency as the correction ``offset`` (the
        default; see the module docstring).
    """
    points: pd.DataFrame = comparison.points
    fit = comparison.fit
    freqs = tuple(float(f) for f in points.attrs.get("frequencies_hz", ()))
    if not freqs:
        freqs = tuple(float(f) for f in sorted(pd.unique(points["frequency_hz"]), reverse=True))
    # the fit's frequency index (0 the highest) of each raw frequency
    fmap = dict(zip(points["frequency_hz"].to_numpy(np.float64),
                    points["frequency_index"].to_numpy(np.int64), strict=True))
    order = [int(fmap.get(f, i)) for i, f in enumerate(freqs)]
    shape = tuple(points.attrs.get("shape", (int(points["row"].max()) + 1,
                                             int(points["col"].max()) + 1)))
    weight = 1.0 / np.asarray(comparison.noise.sigma_m, dtype=np.float64)
    base_source = dict(source or {})
    base_source.setdefault("set", str(points.attrs.get("set", "")))
    base_source["model_effects"] = list(comparison.model_effects)
    delays: list[DelayCorrection] = []
    wobble = sigma = None
    entries: list[dict[str, Any]] = []
    fitted = set()
    for term in fit.terms:
        eff = term.effect
        if eff is None:
            continue
        fitted.add(eff.name)
        sl = fit.slices[term.name]
        coef = np.asarray(fit.coef[term.name], dtype=np.float64)
        cov = np.asarray(fit.cov[sl, sl], dtype=np.float64)
        offsets = None
        if term.labels is not None and term.name in fit.offsets:
            offsets = GroupOffsets(*fixed_offsets(fit, term, weight))
        inv = user_call(eff, "correction", coef, cov, offsets)
        cls = type(eff)
        src = {**base_source, "effect": eff.name,
               "class": f"{cls.__module__}:{cls.__qualname__}",
               "parameters": {k: float(v) for k, v in comparison.parameters.get(eff.name, {})
                              .items() if isinstance(v, int | float) and np.isfinite(v)}}
        if inv is None:
            entries.append(_not_correctable(eff, "its fitted bias has no inverse for a new frame"))
            continue
        if not isinstance(inv, Inverse):
            raise InputError(f"{cls.__module__}:{cls.__qualname__}", "correction",
                             f"returned {type(inv).__name__}, not tofeval.effects.Inverse "
                             "or None")
        if inv.kind == "polynomial":
            d = _polynomial(eff, inv, points, freqs, order, src)
            delays.append(d)
            entries.append(_polynomial_entry(d))
        elif inv.kind == "pixel_map":
            d = _pixel_map(eff, inv, freqs, order, shape, src)
            delays.append(d)
            entries.append(_pixel_entry(d))
        else:
            wobble, sigma, entry = _wobble(eff, inv, points, freqs, order, shape)
            entries.append(entry)
    by_name = {e.name: e for e in getattr(comparison, "effects", ())}
    for name in comparison.model_effects:
        if name in fitted:
            continue
        eff = by_name.get(name)
        if eff is not None and hasattr(eff, "untestable_reason") and not eff.identifiable(points):
            # a bias this set cannot show (multipath on planes): said, with what reduces it
            entries.append(_not_correctable(eff, str(eff.untestable_reason(points))))
        else:
            entries.append({"effect": name, "correctable": False,
                            "reason": "adds no bias to correct (variance or masks only)",
                            "reduced_by": None})
    off, off_cov, scale = _gauge(fit, order)
    for d in delays:  # a map's removed mean is the constant's too
        means = d.source.get("mean_removed_m") if d.kind == "pixel_map" else None
        if means is not None:
            off += np.asarray(means, dtype=np.float64)
            fitted = np.isfinite(d.offset_m).reshape(len(freqs), -1)
            var = np.nanmean(d.sigma_m.reshape(len(freqs), -1) ** 2, axis=1)
            off_cov += np.diag(np.where(fitted.any(axis=1), var / np.maximum(
                fitted.sum(axis=1), 1), 0.0))
    sig = np.sqrt(np.clip(np.diag(off_cov), 0.0, None))
    offset_info = {"offset_m": off.tolist(), "sigma_m": sig.tolist(), "written": bool(offset)}
    not_written = {"scale": scale.tolist()}
    if offset and delays:
        delays.append(DelayCorrection("offset", "constant", freqs, coef_m=off[:, None],
                                      cov_m2=off_cov, source={**base_source,
                                                              "effect": "offset"}))
    elif not offset:
        not_written["offset_m"] = off.tolist()
    cal = Calibration(wobble=wobble, meta={"source": "compare", **base_source},
                      delays=tuple(delays), camera=camera, wobble_sigma_rad=sigma)
    return FittedCalibration(cal, entries, not_written, offset_info)


def _gauge(fit, order: Sequence[int]):
    """The nuisance term's offset per frequency and its covariance, and its scale (raw
    order); zeros without a nuisance term (an offset the fixed effects absorbed is zero)."""
    n_f = len(order)
    term = next((t for t in fit.terms if t.effect is None and t.name == "nuisance"), None)
    if term is None:
        return np.zeros(n_f), np.zeros((n_f, n_f)), np.full(n_f, np.nan)
    names = list(term.column_names)
    beta = np.asarray(fit.coef[term.name], dtype=np.float64)
    sl = fit.slices[term.name]
    cov = np.asarray(fit.cov[sl, sl], dtype=np.float64)
    idx = [names.index(f"offset_m_f{b}") for b in order]
    scale = np.array([beta[names.index(f"scale_f{b}")] for b in order])
    return beta[idx].copy(), cov[np.ix_(idx, idx)].copy(), scale


def _not_correctable(eff: Any, reason: str) -> dict[str, Any]:
    hint = getattr(eff, "reduced_by", "") or getattr(eff, "separating_hint", "") or None
    return {"effect": eff.name, "correctable": False, "reason": reason, "reduced_by": hint}


def _reorder_blocks(cov: NDArray[np.float64], order: Sequence[int], k: int) -> NDArray:
    """The covariance of coefficient blocks (k per frequency, fit order) in raw order."""
    idx = np.concatenate([np.arange(b * k, (b + 1) * k) for b in order])
    return cov[np.ix_(idx, idx)]


def _polynomial(eff, inv: Inverse, points: pd.DataFrame, freqs, order, src) -> DelayCorrection:
    coef = np.atleast_2d(np.asarray(inv.coef, dtype=np.float64))
    n_fb, k = coef.shape
    where = f"{type(eff).__module__}:{type(eff).__qualname__}"
    if n_fb != len(freqs):
        raise InputError(where, "correction", f"a polynomial of {n_fb} frequencies for a set of "
                         f"{len(freqs)}")
    cov = np.asarray(inv.cov, dtype=np.float64) if inv.cov is not None \
        else np.zeros((coef.size, coef.size))
    name = inv.covariate
    column = "amplitude_smooth_dn" if name == AMPLITUDE and "amplitude_smooth_dn" in points \
        else name
    if column not in points:
        raise InputError(where, "correction", f"its covariate {name!r} is not a column of the "
                         "point table")
    x = points[column].to_numpy(np.float64)
    if name != AMPLITUDE:
        spread = points.groupby("capture_index", sort=False)[column].agg(["min", "max"])
        if bool(np.any(spread["max"] - spread["min"] > 1e-9 * np.maximum(
                1.0, np.abs(spread["max"])))):
            raise InputError(where, "correction", f"its covariate {name!r} varies within a "
                             "frame: a correction reads amplitude_dn or a condition of the frame")
    ok = np.isfinite(x) & ((x > 0) if inv.transform in ("log10", "ln") else True)
    rng = (float(x[ok].min()), float(x[ok].max())) if ok.any() else None
    return DelayCorrection(eff.name, "polynomial", freqs, covariate=name,
                           transform=inv.transform, centre=inv.centre,
                           half_range=inv.half_range, coef_m=coef[list(order)],
                           cov_m2=_reorder_blocks(cov, order, k), fitted_range=rng, source=src)


def _polynomial_entry(d: DelayCorrection) -> dict[str, Any]:
    lo, hi = d.fitted_range if d.fitted_range is not None else (np.nan, np.nan)
    entry: dict[str, Any] = {"effect": d.name, "correctable": True, "kind": d.kind,
                             "covariate": d.covariate, "fitted_range": None
                             if d.fitted_range is None else [lo, hi]}
    if d.fitted_range is not None:
        grid = (np.geomspace(lo, hi, 101) if d.transform != "identity" and lo > 0
                else np.linspace(lo, hi, 101))
        vals = np.array([d.bias_m(grid, f) for f in range(len(d.frequencies_hz))])
        sig = np.array([d.sigma_of(grid, f) for f in range(len(d.frequencies_hz))])
        entry["span_m"] = [float(v.max() - v.min()) for v in vals]
        entry["max_sigma_m"] = [float(s.max()) for s in sig]
    return entry


def _pixel_map(eff, inv: Inverse, freqs, order, shape, src) -> DelayCorrection:
    n_f = len(freqs)
    h, w = shape
    off = np.full((n_f, h, w), np.nan)
    sig = np.full((n_f, h, w), np.nan)
    raw_of = {b: j for j, b in enumerate(order)}
    rows = np.asarray(inv.rows, dtype=np.int64)
    cols = np.asarray(inv.cols, dtype=np.int64)
    fb = np.asarray(inv.frequency_index, dtype=np.int64)
    j = np.array([raw_of.get(int(b), -1) for b in fb], dtype=np.int64)
    ok = (j >= 0) & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    ok &= np.isfinite(inv.coef)
    off[j[ok], rows[ok], cols[ok]] = np.asarray(inv.coef, dtype=np.float64)[ok]
    s = np.asarray(inv.sigma_m, dtype=np.float64) if inv.sigma_m is not None \
        else np.full(len(rows), np.nan)
    sig[j[ok], rows[ok], cols[ok]] = s[ok]
    means = []
    for f in range(n_f):  # the constant per frequency is the camera's offset, not the pattern's
        m = float(np.nanmean(off[f])) if np.isfinite(off[f]).any() else 0.0
        off[f] -= m
        means.append(m)
    return DelayCorrection(eff.name, "pixel_map", freqs, offset_m=off, sigma_m=sig,
                           source={**src, "mean_removed_m": means})


def _pixel_entry(d: DelayCorrection) -> dict[str, Any]:
    fitted = np.isfinite(d.offset_m)
    return {"effect": d.name, "correctable": True, "kind": d.kind, "covariate": None,
            "fitted_range": None,
            "fraction_of_pixels_fitted": [float(np.mean(fitted[f])) for f in range(len(fitted))],
            "pattern_rms_m": [float(np.sqrt(np.nanmean(o ** 2))) if np.isfinite(o).any()
                              else None for o in d.offset_m],
            "median_sigma_m": [float(np.nanmedian(s)) if np.isfinite(s).any() else None
                               for s in d.sigma_m]}


def _series(orders: Sequence[int], coef: NDArray[np.float64], psi: NDArray[np.float64]):
    """``w(psi)``, ``w'(psi)`` and the basis rows ``(n, 2 L)`` of a phase series."""
    cols = np.empty((len(psi), 2 * len(orders)))
    dcols = np.empty_like(cols)
    for i, k in enumerate(orders):
        cols[:, 2 * i] = np.sin(k * psi)
        cols[:, 2 * i + 1] = np.cos(k * psi)
        dcols[:, 2 * i] = k * np.cos(k * psi)
        dcols[:, 2 * i + 1] = -k * np.sin(k * psi)
    return cols @ coef, dcols @ coef, cols


def _wobble(eff, inv: Inverse, points: pd.DataFrame, freqs, order, shape):
    coef = np.atleast_2d(np.asarray(inv.coef, dtype=np.float64))
    per = coef.shape[1]
    cov = np.asarray(inv.cov, dtype=np.float64) if inv.cov is not None \
        else np.zeros((coef.size, coef.size))
    cov = _reorder_blocks(cov, order, per)
    coef = coef[list(order)]
    nodes = 2.0 * np.pi * np.arange(WOBBLE_NODES) / WOBBLE_NODES
    table = np.empty((len(freqs), WOBBLE_NODES))
    sigma = np.empty_like(table)
    coverage = []
    for f in range(len(freqs)):
        psi = nodes.copy()
        for _ in range(100):  # phi_meas = psi + w(psi): a contraction for |w'| < 1
            w, _, _ = _series(inv.orders, coef[f], psi)
            new = nodes - w
            if float(np.max(np.abs(new - psi))) < 1e-13:
                psi = new
                break
            psi = new
        w, dw, rows = _series(inv.orders, coef[f], psi)
        table[f] = w
        block = cov[f * per:(f + 1) * per, f * per:(f + 1) * per]
        var = np.einsum("ni,ij,nj->n", rows, block, rows)
        sigma[f] = np.sqrt(np.clip(var, 0.0, None)) / np.abs(1.0 + dw)
        # the measured phases the fit saw: nodes within one 24-step spacing of a point's
        meas = points.loc[points["frequency_hz"] == freqs[f], "phase_rad"].to_numpy(np.float64)
        seen = np.zeros(WOBBLE_NODES, dtype=bool)
        if meas.size:
            pos = np.floor(np.mod(meas, 2.0 * np.pi) / (2.0 * np.pi) * WOBBLE_NODES).astype(int)
            seen[np.unique(pos) % WOBBLE_NODES] = True
            reach = WOBBLE_NODES // 24
            grown = seen.copy()
            for s in range(1, reach + 1):
                grown |= np.roll(seen, s) | np.roll(seen, -s)
            seen = grown
        coverage.append(float(np.mean(seen)))
    h, w_ = shape
    tab = GlobalWobbleTable(freqs, table.astype(np.float32), np.zeros((len(freqs), h, w_)))
    to_m = [SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * f) for f in freqs]
    entry = {"effect": eff.name, "correctable": True, "kind": "wobble_table",
             "covariate": "phase_rad", "fitted_range": None, "n_nodes": WOBBLE_NODES,
             "peak_to_peak_m": [float(np.ptp(t) * s) for t, s in zip(table, to_m, strict=True)],
             "max_sigma_m": [float(np.max(g) * s) for g, s in zip(sigma, to_m, strict=True)],
             "phase_coverage": coverage}
    return tab, sigma.astype(np.float32), entry


__all__ = ["WOBBLE_NODES", "FittedCalibration", "calibration_from_fit"]

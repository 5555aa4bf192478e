"""Figures for reports: the paper's Fig. 11 panels, error maps, x-y curves, PNG bytes.

The only module of :mod:`metrics` that imports matplotlib. Figures are built on
``matplotlib.figure.Figure`` directly, never through ``pyplot``: no global state, no GUI backend,
safe in threads and worker processes; PNG output uses the Agg renderer. Inputs are in SI units
(m, s, J); the axes show convenient units (mm, us, mJ), said in every label.
"""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from metrics._checks import as_float_array, positive_scalar, require_frame

__all__ = ["error_map_figure", "fig11_figure", "figure_to_png_bytes", "xy_figure"]

FIG11_COLUMNS = (
    "distance_m",
    "mean_error_m",
    "std_m",
    "amplitude_dn",
    "integration_time_us",
    "energy_per_frame_j",
)

_LENGTH_SCALE = {"m": 1.0, "cm": 1e2, "mm": 1e3, "um": 1e6}
_ENERGY_PREFIXES = ((1.0, "J"), (1e3, "mJ"), (1e6, "uJ"), (1e9, "nJ"))


def _check_mapping(value: object, name: str) -> None:
    if not isinstance(value, Mapping) or len(value) == 0:
        msg = f"{name} must be a non-empty dict of name -> data; got {value!r:.80}"
        raise ValueError(msg)


def _energy_scale(values: np.ndarray) -> tuple[float, str]:
    """The prefix that puts the largest finite energy in [1, 1000)."""
    finite = np.abs(values[np.isfinite(values)])
    peak = float(finite.max()) if finite.size else 1.0
    for factor, label in _ENERGY_PREFIXES:
        if peak * factor >= 1.0:
            return factor, label
    return _ENERGY_PREFIXES[-1]


_ERROR_LABELS = {"mean_error_m": "|mean error|", "mean_abs_error_m": "mean |error|",
                 "rmse_m": "RMS error"}


def fig11_figure(systems: Mapping[str, pd.DataFrame], /, *, title: str | None = None,
                 error_column: str = "mean_error_m", threshold_m: float | None = None,
                 alias_distance_m: Mapping[str, float] | None = None) -> Figure:
    """Four panels against distance, one curve per system (the layout of the paper's Fig. 11).

    Panels: (a) the depth error ``|error_column|`` (default the mean error) with a ``+- std``
    band, in mm; (b) amplitude in DN; (c) integration time in us; (d) energy per frame (prefix
    chosen from the data).

    Parameters
    ----------
    systems : dict of str to DataFrame
        Per-distance results of each system (e.g. ``{"flood": df, "spots": df}``), each with
        columns ``distance_m, mean_error_m, std_m, amplitude_dn, integration_time_us,
        energy_per_frame_j`` (SI except where the name says otherwise). Rows may come in any
        order; NaN values leave gaps.
    title : str, optional
        Figure title.
    error_column : str, optional
        The error panel (a) plots: ``mean_error_m`` (default), or another column in m such as
        ``rmse_m`` or ``mean_abs_error_m`` (the metric a study reads its range from).
    threshold_m : float, optional
        The accuracy threshold: drawn as a line in (a), whose scale is then kept to the region
        that matters (at most 10 x the threshold); errors above the scale are drawn as
        triangles at its top edge.
    alias_distance_m : dict of str to float, optional
        Per system, the distance beyond which the field's farthest points pass the unambiguous
        range (their errors are whole-range aliases, not noise): marked in (a) by a dashed line
        and left out of its scale.

    Returns
    -------
    matplotlib.figure.Figure
        A 2 x 2 figure; its axes are in ``fig.axes`` in the order (a)-(d).
    """
    _check_mapping(systems, "systems")
    columns = tuple(dict.fromkeys((*FIG11_COLUMNS, error_column)))
    for name, df in systems.items():
        require_frame(df, f"systems[{name!r}]", columns)

    curves = {
        name: {
            c: df.sort_values("distance_m")[c].to_numpy(dtype=np.float64, na_value=np.nan)
            for c in columns
        }
        for name, df in systems.items()
    }
    all_energy = np.concatenate([c["energy_per_frame_j"] for c in curves.values()])
    energy_factor, energy_unit = _energy_scale(all_energy)

    fig = Figure(figsize=(10.0, 7.5), layout="constrained")
    ax_err, ax_amp, ax_t, ax_e = fig.subplots(2, 2).ravel()
    for name, c in curves.items():
        d = c["distance_m"]
        abs_err_mm = 1e3 * np.abs(c[error_column])
        std_mm = 1e3 * c["std_m"]
        (line,) = ax_err.plot(d, abs_err_mm, marker="o", markersize=3, label=name)
        ax_err.fill_between(
            d,
            np.clip(abs_err_mm - std_mm, 0.0, None),
            abs_err_mm + std_mm,
            color=line.get_color(),
            alpha=0.2,
            linewidth=0,
        )
        ax_amp.plot(d, c["amplitude_dn"], marker="o", markersize=3, label=name)
        ax_t.plot(d, c["integration_time_us"], marker="o", markersize=3, label=name)
        ax_e.plot(d, energy_factor * c["energy_per_frame_j"], marker="o", markersize=3, label=name)
    labels = (
        (ax_err, "(a) depth error",
         f"{_ERROR_LABELS.get(error_column, error_column)} (mm), band: +- std"),
        (ax_amp, "(b) amplitude", "amplitude (DN)"),
        (ax_t, "(c) integration time", "integration time (us)"),
        (ax_e, "(d) energy per frame", f"energy per frame ({energy_unit})"),
    )
    for ax, panel, ylabel in labels:
        ax.set_title(panel)
        ax.set_xlabel("distance (m)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    _scale_error_panel(ax_err, curves, error_column, threshold_m, alias_distance_m or {})
    ax_err.legend()
    if title:
        fig.suptitle(title)
    return fig


def _scale_error_panel(ax, curves, error_column, threshold_m, alias_distance_m) -> None:
    """Panel (a) at the scale of the errors that matter: the in-range ones (before each
    system's alias distance), at most 10 x the threshold; what lies above is marked."""
    top = 0.0
    for name, c in curves.items():
        d = c["distance_m"]
        inside = d < alias_distance_m.get(name, np.inf)
        err = 1e3 * (np.abs(c[error_column]) + np.nan_to_num(c["std_m"]))
        if np.isfinite(err[inside]).any():
            top = max(top, float(np.nanmax(err[inside])))
    if threshold_m is not None:
        t_mm = 1e3 * threshold_m
        ax.axhline(t_mm, color="k", ls="--", lw=0.8, label=f"threshold {t_mm:g} mm")
        top = min(max(top, 1.5 * t_mm), 10 * t_mm)
    if not top > 0:
        ax.set_ylim(bottom=0.0)
        return
    top *= 1.1
    ax.set_ylim(0.0, top)
    for (name, c), line in zip(curves.items(), ax.get_lines(), strict=False):
        d, err = c["distance_m"], 1e3 * np.abs(c[error_column])
        over = np.isfinite(err) & (err > top)
        if over.any():
            ax.plot(d[over], np.full(over.sum(), 0.97 * top), ls="none", marker="^",
                    color=line.get_color(), label=f"{name}: above the scale")
        if name in alias_distance_m and np.isfinite(alias_distance_m[name]):
            ax.axvline(alias_distance_m[name], color=line.get_color(), ls=":", lw=1.0,
                       label=f"{name}: aliasing beyond {alias_distance_m[name]:.2f} m")


def error_map_figure(
    maps: Mapping[str, ArrayLike],
    /,
    *,
    title: str,
    unit: str = "mm",
    symmetric: bool = True,
    clip_percentile: float = 100.0,
    cmap: str | None = None,
) -> Figure:
    """Side-by-side maps with one shared colour scale and colour bar.

    Parameters
    ----------
    maps : dict of str to array_like of shape (H, W)
        Maps in m (e.g. depth error per pixel), indexed [row, col]; each may have its own shape.
        NaN (invalid pixel) is drawn grey.
    title : str
        Figure title.
    unit : {"m", "cm", "mm", "um"}, optional
        Display unit of the colour scale (default "mm"); the data are converted from m.
    symmetric : bool, optional
        ``True`` (default, for signed errors): the scale is ``[-v, v]`` with a diverging map.
        ``False`` (for spreads, amplitudes): ``[min, max]`` with a sequential map.
    clip_percentile : float, optional
        The scale spans this percentile of ``|value|`` (symmetric) or the percentile range
        ``[100 - p, p]`` over all maps together, so that a few flying pixels do not flatten the
        rest (default 100: the full range).
    cmap : str, optional
        Colour map name (default "RdBu_r" if symmetric, else "viridis").

    Returns
    -------
    matplotlib.figure.Figure
        One image axis per map, in the order of ``maps``, and a colour bar axis.
    """
    _check_mapping(maps, "maps")
    if unit not in _LENGTH_SCALE:
        msg = f"unit={unit!r} must be one of {sorted(_LENGTH_SCALE)}"
        raise ValueError(msg)
    percentile = positive_scalar(clip_percentile, "clip_percentile")
    if not 50.0 < percentile <= 100.0:
        msg = f"clip_percentile={percentile!r} must lie in (50, 100]"
        raise ValueError(msg)
    if cmap is not None and cmap not in colormaps:
        msg = f"cmap={cmap!r} is not a matplotlib colour map name"
        raise ValueError(msg)
    scale = _LENGTH_SCALE[unit]
    images = {}
    for name, m in maps.items():
        image = as_float_array(m, f"maps[{name!r}]")
        if image.ndim != 2 or 0 in image.shape:
            msg = f"maps[{name!r}] has shape {image.shape}, expected a non-empty (H, W)"
            raise ValueError(msg)
        images[name] = np.where(np.isfinite(image), scale * image, np.nan)
    finite = np.concatenate([im[np.isfinite(im)] for im in images.values()])
    if symmetric:
        vmax = float(np.percentile(np.abs(finite), percentile)) if finite.size else 1.0
        vmax = vmax if vmax > 0 else 1.0
        norm = Normalize(vmin=-vmax, vmax=vmax)
    else:
        if finite.size:
            vmin, vmax = np.percentile(finite, [100.0 - percentile, percentile])
        else:
            vmin, vmax = 0.0, 1.0
        if vmax <= vmin:
            vmin, vmax = vmin - 0.5, vmax + 0.5
        norm = Normalize(vmin=float(vmin), vmax=float(vmax))
    colour_map = colormaps[cmap or ("RdBu_r" if symmetric else "viridis")].with_extremes(bad="0.6")

    n = len(images)
    fig = Figure(figsize=(3.6 * n + 1.2, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n))
    shown = None
    for ax, (name, image) in zip(axes, images.items(), strict=True):
        shown = ax.imshow(image, cmap=colour_map, norm=norm, interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("column (px)")
        ax.set_ylabel("row (px)")
    fig.colorbar(shown, ax=list(axes), label=f"{title} ({unit})")
    fig.suptitle(title)
    return fig


def xy_figure(
    x: ArrayLike,
    ys: Mapping[str, ArrayLike],
    /,
    *,
    xlabel: str,
    ylabel: str,
    logx: bool = False,
    logy: bool = False,
    title: str | None = None,
) -> Figure:
    """One axis with a curve per entry of ``ys`` over the common abscissa ``x``.

    Parameters
    ----------
    x : array_like of shape (n,)
        Abscissa (e.g. distance in m); put the unit in ``xlabel``.
    ys : dict of str to array_like of shape (n,)
        Curves by legend name; NaN leaves a gap.
    xlabel, ylabel : str
        Axis labels, with units.
    logx, logy : bool, optional
        Logarithmic axes (non-positive values are not drawn).
    title : str, optional
        Axis title.

    Returns
    -------
    matplotlib.figure.Figure
        A figure with one axis holding one line per curve.
    """
    abscissa = as_float_array(x, "x", ndim=1)
    _check_mapping(ys, "ys")
    curves = {}
    for name, y in ys.items():
        curve = as_float_array(y, f"ys[{name!r}]", ndim=1)
        if curve.shape != abscissa.shape:
            msg = f"ys[{name!r}] has shape {curve.shape} but x has shape {abscissa.shape}"
            raise ValueError(msg)
        curves[name] = curve
    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    for name, curve in curves.items():
        ax.plot(abscissa, curve, marker="o", markersize=3, label=name)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return fig


def figure_to_png_bytes(fig: Figure, /, *, dpi: float = 100) -> bytes:
    """Render ``fig`` with Agg and return the PNG file contents.

    Examples
    --------
    >>> png = figure_to_png_bytes(xy_figure([0, 1], {"a": [0, 1]}, xlabel="x", ylabel="y"))
    >>> png[:8] == b"\\x89PNG\\r\\n\\x1a\\n"
    True
    """
    if not isinstance(fig, Figure):
        msg = f"fig must be a matplotlib Figure; got {type(fig).__name__}"
        raise ValueError(msg)
    resolution = positive_scalar(dpi, "dpi")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=resolution)
    return buffer.getvalue()

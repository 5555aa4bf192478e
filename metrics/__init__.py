"""Accuracy, geometry, range and point-cloud figures, tables and plots for depth cameras.

A leaf package: it depends on numpy, scipy, pandas and (for :mod:`metrics.plots` only)
matplotlib, and never imports ``tofeval`` or ``fusion``. Every function is pure: arrays and
DataFrames in, numbers, arrays, DataFrames or figures out. Units are SI (m) unless a name says
otherwise (``_mm``, ``_deg``, ``_us``, ``_dn``). Non-finite values mark invalid points: they are
excluded from statistics and counted; a statistic over nothing is NaN. Malformed input (wrong
shape, non-numeric, a bad option) raises ``ValueError`` naming the argument.

Modules
-------
accuracy  trueness, precision, RMSE and friends (ISO 5725 vocabulary)
geometry  plane and sphere fits, flatness and probing errors (VDI/VDE 2634-2)
range     range at accuracy, first distance reaching a level, power ratios
cloud     spacing, density, coverage, cloud-to-reference distances, pose errors
tables    per-distance statistics tables, two-system comparison
plots     matplotlib figures and PNG bytes (imported lazily on first use)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from metrics.accuracy import (
    mean_absolute_error,
    precision,
    rmse,
    summarize_errors,
    temporal_noise,
    trueness,
    valid_fraction,
)
from metrics.cloud import (
    axis_angle_error_deg,
    cloud_to_reference_distances,
    coverage,
    density_per_m2,
    nearest_neighbour_spacing,
    rms,
    rotation_angle_deg,
    rotation_error_deg,
    translation_error_mm,
)
from metrics.geometry import (
    fit_plane,
    fit_sphere,
    flatness_error,
    point_to_plane_distances,
    sphere_probing_errors,
)
from metrics.range import (
    first_reaching,
    power_ratio_at_equal_distance,
    range_at_accuracy,
    ratio,
)
from metrics.tables import compare_systems, per_distance_table

if TYPE_CHECKING:
    from metrics.plots import error_map_figure, fig11_figure, figure_to_png_bytes, xy_figure

_PLOT_FUNCTIONS = ("error_map_figure", "fig11_figure", "figure_to_png_bytes", "xy_figure")

__all__ = [
    "axis_angle_error_deg",
    "cloud_to_reference_distances",
    "compare_systems",
    "coverage",
    "density_per_m2",
    "error_map_figure",
    "fig11_figure",
    "figure_to_png_bytes",
    "first_reaching",
    "fit_plane",
    "fit_sphere",
    "flatness_error",
    "mean_absolute_error",
    "nearest_neighbour_spacing",
    "per_distance_table",
    "point_to_plane_distances",
    "power_ratio_at_equal_distance",
    "precision",
    "range_at_accuracy",
    "ratio",
    "rms",
    "rmse",
    "rotation_angle_deg",
    "rotation_error_deg",
    "sphere_probing_errors",
    "summarize_errors",
    "temporal_noise",
    "translation_error_mm",
    "trueness",
    "valid_fraction",
    "xy_figure",
]


def __getattr__(name: str) -> Any:
    """Import :mod:`metrics.plots` (and matplotlib) only when a plot function is asked for."""
    if name in _PLOT_FUNCTIONS:
        from metrics import plots

        return getattr(plots, name)
    msg = f"module 'metrics' has no attribute {name!r}"
    raise AttributeError(msg)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

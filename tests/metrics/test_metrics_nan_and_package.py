"""NaN through every public function (no exception, no warning), doctests, and leaf-package rules.

The project runs pytest with warnings as errors, so any ``RuntimeWarning`` (mean of an empty
slice, invalid value in divide) raised by a NaN input fails these tests.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import metrics

NAN = np.nan
POINTS_WITH_NAN = np.array(
    [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0], [NAN, 0.0, 1.0]]
)
ALL_NAN_POINTS = np.full((6, 3), NAN)
DIST = np.array([1.0, 2.0, 3.0])


def _fig11_df():
    return pd.DataFrame(
        {
            "distance_m": DIST,
            "mean_error_m": [0.001, NAN, 0.003],
            "std_m": [NAN, NAN, NAN],
            "amplitude_dn": [100.0, NAN, 30.0],
            "integration_time_us": [NAN, NAN, NAN],
            "energy_per_frame_j": [NAN, NAN, NAN],
        }
    )


def _is_nan(x) -> bool:
    return bool(np.all(np.isnan(np.asarray(x, dtype=float))))


# name -> (call with partly invalid input, call with only invalid input, check of the latter)
CASES = {
    "trueness": (lambda: metrics.trueness([1.0, NAN]), lambda: metrics.trueness([NAN]), _is_nan),
    "rmse": (lambda: metrics.rmse([1.0, NAN]), lambda: metrics.rmse([NAN, np.inf]), _is_nan),
    "mean_absolute_error": (
        lambda: metrics.mean_absolute_error([1.0, NAN]),
        lambda: metrics.mean_absolute_error([NAN]),
        _is_nan,
    ),
    "valid_fraction": (
        lambda: metrics.valid_fraction([1.0, NAN]),
        lambda: metrics.valid_fraction([NAN]),
        lambda r: r == 0.0,
    ),
    "precision": (
        lambda: metrics.precision([[1.0, NAN], [2.0, 3.0]]),
        lambda: metrics.precision(np.full((3, 4), NAN)),
        _is_nan,
    ),
    "temporal_noise": (
        lambda: metrics.temporal_noise([[1.0, NAN], [2.0, 3.0]]),
        lambda: metrics.temporal_noise(np.full((3, 4), NAN)),
        _is_nan,
    ),
    "summarize_errors": (
        lambda: metrics.summarize_errors([1.0, NAN]),
        lambda: metrics.summarize_errors([NAN]),
        lambda r: r["count"] == 0 and _is_nan(r["rmse_m"]),
    ),
    "fit_plane": (
        lambda: metrics.fit_plane(POINTS_WITH_NAN),
        lambda: metrics.fit_plane(ALL_NAN_POINTS),
        lambda r: _is_nan(r[0]) and _is_nan(r[1]) and _is_nan(r[2]),
    ),
    "flatness_error": (
        lambda: metrics.flatness_error(POINTS_WITH_NAN),
        lambda: metrics.flatness_error(ALL_NAN_POINTS),
        _is_nan,
    ),
    "fit_sphere": (
        lambda: metrics.fit_sphere(np.vstack([np.eye(3), -np.eye(3), [[NAN, 0, 0]]])),
        lambda: metrics.fit_sphere(ALL_NAN_POINTS),
        lambda r: _is_nan(r[0]) and _is_nan(r[1]),
    ),
    "sphere_probing_errors": (
        lambda: metrics.sphere_probing_errors(np.vstack([np.eye(3), -np.eye(3), [[NAN, 0, 0]]])),
        lambda: metrics.sphere_probing_errors(ALL_NAN_POINTS, radius_true_m=1.0),
        lambda r: _is_nan(r["P_F"]) and _is_nan(r["P_S"]) and r["n_points"] == 0,
    ),
    "point_to_plane_distances": (
        lambda: metrics.point_to_plane_distances(POINTS_WITH_NAN, [0, 0, 1], -1.0),
        lambda: metrics.point_to_plane_distances(ALL_NAN_POINTS, [0, 0, 1], -1.0),
        _is_nan,
    ),
    "range_at_accuracy": (
        lambda: metrics.range_at_accuracy(DIST, [0.0, NAN, 0.0], 0.005),
        lambda: metrics.range_at_accuracy(DIST, [NAN] * 3, 0.005, interpolate=True),
        _is_nan,
    ),
    "first_reaching": (
        lambda: metrics.first_reaching(DIST, [0.0, NAN, 1.0], 1.0),
        lambda: metrics.first_reaching(DIST, [NAN] * 3, 1.0),
        _is_nan,
    ),
    "ratio": (
        lambda: metrics.ratio([1.0, NAN], [NAN, 1.0]),
        lambda: metrics.ratio(NAN, 0.0),
        _is_nan,
    ),
    "power_ratio_at_equal_distance": (
        lambda: metrics.power_ratio_at_equal_distance(DIST, [1.0, NAN, 3.0], [1.0, 1.0, NAN]),
        lambda: metrics.power_ratio_at_equal_distance(DIST, [NAN] * 3, [1.0] * 3),
        _is_nan,
    ),
    "nearest_neighbour_spacing": (
        lambda: metrics.nearest_neighbour_spacing(POINTS_WITH_NAN),
        lambda: metrics.nearest_neighbour_spacing(ALL_NAN_POINTS),
        _is_nan,
    ),
    "density_per_m2": (
        lambda: metrics.density_per_m2(POINTS_WITH_NAN, 1.0),
        lambda: metrics.density_per_m2(ALL_NAN_POINTS, 1.0),
        lambda r: r == 0.0,
    ),
    "coverage": (
        lambda: metrics.coverage(POINTS_WITH_NAN, POINTS_WITH_NAN, 0.1),
        lambda: metrics.coverage(ALL_NAN_POINTS, POINTS_WITH_NAN, 0.1),
        _is_nan,
    ),
    "cloud_to_reference_distances": (
        lambda: metrics.cloud_to_reference_distances(POINTS_WITH_NAN, POINTS_WITH_NAN),
        lambda: metrics.cloud_to_reference_distances(ALL_NAN_POINTS, POINTS_WITH_NAN),
        _is_nan,
    ),
    "rms": (lambda: metrics.rms([NAN, 2.0]), lambda: metrics.rms([NAN]), _is_nan),
    "rotation_angle_deg": (
        lambda: metrics.rotation_angle_deg(np.stack([np.eye(3), np.full((3, 3), NAN)])),
        lambda: metrics.rotation_angle_deg(np.full((3, 3), NAN)),
        _is_nan,
    ),
    "rotation_error_deg": (
        lambda: metrics.rotation_error_deg(np.stack([np.eye(3), np.full((3, 3), NAN)]), np.eye(3)),
        lambda: metrics.rotation_error_deg(np.full((3, 3), NAN), np.eye(3)),
        _is_nan,
    ),
    "axis_angle_error_deg": (
        lambda: metrics.axis_angle_error_deg([[0, 0, 1], [NAN, 0, 1]], [0, 0, 1]),
        lambda: metrics.axis_angle_error_deg([NAN, NAN, NAN], [0, 0, 1]),
        _is_nan,
    ),
    "translation_error_mm": (
        lambda: metrics.translation_error_mm([[0, 0, 1], [NAN, 0, 1]], [0, 0, 1]),
        lambda: metrics.translation_error_mm([NAN, NAN, NAN], [0, 0, 1]),
        _is_nan,
    ),
    "per_distance_table": (
        lambda: metrics.per_distance_table(
            pd.DataFrame({"distance_m": [1.0, 1.0], "error_m": [NAN, 1.0]})
        ),
        lambda: metrics.per_distance_table(pd.DataFrame({"distance_m": [1.0], "error_m": [NAN]})),
        lambda t: t["count"].tolist() == [0] and _is_nan(t["mean"]) and _is_nan(t["rmse"]),
    ),
    "compare_systems": (
        lambda: metrics.compare_systems(
            pd.DataFrame({"distance_m": [1.0, 2.0], "e": [NAN, 1.0]}),
            pd.DataFrame({"distance_m": [1.0, 2.0], "e": [1.0, NAN]}),
        ),
        lambda: metrics.compare_systems(
            pd.DataFrame({"distance_m": [1.0], "e": [NAN]}),
            pd.DataFrame({"distance_m": [1.0], "e": [NAN]}),
        ),
        lambda t: _is_nan(t["e_ratio"]),
    ),
    "fig11_figure": (
        lambda: metrics.fig11_figure({"a": _fig11_df()}),
        lambda: metrics.fig11_figure({"a": _fig11_df().assign(mean_error_m=NAN, amplitude_dn=NAN)}),
        lambda fig: len(fig.axes) == 4,
    ),
    "error_map_figure": (
        lambda: metrics.error_map_figure({"a": [[NAN, 1.0], [0.0, 0.0]]}, title="t"),
        lambda: metrics.error_map_figure({"a": np.full((2, 2), NAN)}, title="t"),
        lambda fig: len(fig.axes) == 2,
    ),
    "xy_figure": (
        lambda: metrics.xy_figure([1.0, 2.0], {"a": [NAN, 1.0]}, xlabel="x", ylabel="y"),
        lambda: metrics.xy_figure([1.0, 2.0], {"a": [NAN, NAN]}, xlabel="x", ylabel="y"),
        lambda fig: len(fig.axes) == 1,
    ),
    "figure_to_png_bytes": (
        lambda: metrics.figure_to_png_bytes(metrics.error_map_figure({"a": [[NAN]]}, title="t")),
        lambda: metrics.figure_to_png_bytes(
            metrics.xy_figure([NAN, NAN], {"a": [NAN, NAN]}, xlabel="x", ylabel="y"), dpi=30
        ),
        lambda png: png[:4] == b"\x89PNG",
    ),
}


def test_every_public_function_has_a_nan_case():
    assert set(CASES) == set(metrics.__all__)


@pytest.mark.parametrize("name", sorted(CASES))
def test_nan_input_gives_nan_without_exceptions_or_warnings(name):
    partly, only_invalid, check = CASES[name]
    partly()
    assert check(only_invalid())


MODULES = ("accuracy", "geometry", "range", "cloud", "tables", "plots")


@pytest.mark.parametrize("module", MODULES)
def test_docstring_examples_run(module):
    result = doctest.testmod(importlib.import_module(f"metrics.{module}"))
    assert result.attempted > 0 and result.failed == 0


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _calls(path: Path) -> set[str]:
    return {
        node.func.id
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    }


def test_metrics_is_a_leaf_and_compute_modules_are_pure():
    package = Path(metrics.__file__).parent
    allowed = {"__future__", "collections", "io", "typing", "numpy", "scipy", "pandas", "metrics"}
    for path in sorted(package.glob("*.py")):
        imports = _imports(path)
        extra = imports - allowed - ({"matplotlib"} if path.name == "plots.py" else set())
        assert not extra, f"{path.name} imports {extra}"
        if path.name != "plots.py":
            assert not {"print", "open"} & _calls(path), path.name


def test_importing_metrics_does_not_load_matplotlib_tofeval_or_fusion():
    code = (
        "import sys, metrics; "
        "bad = [m for m in ('matplotlib', 'tofeval', 'fusion', 'open3d') if m in sys.modules]; "
        "print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert callable(metrics.fig11_figure)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = metrics.nope

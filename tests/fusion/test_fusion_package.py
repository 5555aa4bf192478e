"""Leaf-package rules, doctests, and NaN rows through the public functions."""

from __future__ import annotations

import ast
import doctest
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fusion as F

PACKAGE = Path(F.__file__).resolve().parent
MODULES = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")
ALLOWED_ROOTS = {"numpy", "scipy", "open3d", "fusion", "__future__"} | set(sys.stdlib_module_names)


@pytest.mark.parametrize("module", MODULES)
def test_imports_only_numpy_scipy_open3d(module):
    tree = ast.parse((PACKAGE / f"{module}.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots = {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            roots = {(node.module or "").split(".")[0]}
        else:
            continue
        assert roots <= ALLOWED_ROOTS, f"{module} imports {roots - ALLOWED_ROOTS}"


@pytest.mark.parametrize("module", [m for m in MODULES if m != "io"])
def test_compute_modules_do_no_io(module):
    tree = ast.parse((PACKAGE / f"{module}.py").read_text())
    calls = {
        n.func.id
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
    }
    assert not calls & {"print", "open", "input"}


def test_import_does_not_pull_tofeval_or_metrics():
    code = (
        "import sys, fusion; print(sorted(m for m in sys.modules"
        " if m.split('.')[0] in ('tofeval', 'metrics', 'matplotlib')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("module", MODULES)
def test_doctests(module):
    mod = importlib.import_module(f"fusion.{module}")
    result = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0


def test_nan_rows_are_ignored_by_fits():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    sphere = np.vstack([0.3 * d + [0.0, 0.0, 1.0], np.full((5, 3), np.nan)])
    centre, radius, _ = F.fit_sphere(sphere)
    np.testing.assert_allclose(centre, [0.0, 0.0, 1.0], atol=1e-12)
    assert radius == pytest.approx(0.3, abs=1e-12)
    plane = np.vstack([np.column_stack([d[:, :2], np.full(200, 2.0)]), [[np.nan] * 3]])
    normal, offset, _ = F.fit_plane(plane)
    np.testing.assert_allclose(normal, [0.0, 0.0, -1.0], atol=1e-12)
    assert offset == pytest.approx(-2.0, abs=1e-12)


@pytest.mark.parametrize(
    "call",
    [
        lambda pts: F.fit_sphere(pts),
        lambda pts: F.fit_plane(pts),
        lambda pts: F.fit_circle_3d(pts),
        lambda pts: F.axis_from_sphere_captures([pts, pts, pts]),
        lambda pts: F.register_pair(pts, pts),
        lambda pts: F.median_spacing_m([pts]),
    ],
)
def test_all_nan_input_is_a_named_error(call):
    with pytest.raises(ValueError, match="no finite point"):
        call(np.full((10, 3), np.nan))

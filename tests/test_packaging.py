"""The package's import structure: a light config import, a complete lazy pipeline namespace,
and the numba warm-up that ``make setup`` runs."""

from __future__ import annotations

import subprocess
import sys


def test_config_import_does_not_load_the_numerical_pipeline():
    code = ("import sys, tofeval.config; "
            "print(sorted(m for m in ('numba', 'tofeval.pipeline.flood_mode', 'scipy.optimize') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_every_pipeline_name_resolves_lazily():
    import tofeval.pipeline as pipeline

    assert sorted(pipeline.__all__) == sorted(pipeline._EXPORTS)
    for name in pipeline.__all__:
        value = getattr(pipeline, name)
        assert getattr(value, "__name__", name) == name
    assert set(pipeline.__all__) <= set(dir(pipeline))


def test_warm_up_runs_every_kernel_path():
    from tofeval.warmup import warm_up

    steps = warm_up()
    assert set(steps) == {"simulate flood", "process flood", "simulate spots", "process spots"}
    assert all(s >= 0 for s in steps.values())

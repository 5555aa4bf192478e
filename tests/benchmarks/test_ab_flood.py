"""``python -m benchmarks.ab_flood``: two versions of the flood kernel in one process.

The tool must find identical outputs for the same kernel, report a kernel whose outputs differ
(exit 1), and refuse what it cannot compare with one line (exit 2), in both modes: kernels
loaded from numba's disk cache (the default, as the product runs them; the tool checks that
they were) and kernels compiled in the process. Timings are not checked (tiny frames).
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
KERNEL = ROOT / "tofeval" / "pipeline" / "flood_kernel.py"


def _ab_flood():
    """The repository's ``benchmarks.ab_flood`` (see test_benchmarks_smoke for why the path)."""
    from tests.benchmarks.test_benchmarks_smoke import _benchmarks

    _benchmarks()
    return importlib.import_module("benchmarks.ab_flood")


def test_the_same_kernel_loaded_from_the_cache_gives_identical_outputs(capsys):
    ab = _ab_flood()
    assert ab.main([str(KERNEL), "--smoke", "--kinds", "per_pixel", "--threads", "1,2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and all("outputs identical" in line for line in out)


def test_a_kernel_with_other_outputs_is_reported(tmp_path, capsys):
    ab = _ab_flood()
    source = KERNEL.read_text()
    # one more metre on every unwrapped distance: the range changes, the images do not
    old = "        d1 = p1[j] * r1_2pi + pair[2 * j]\n"
    assert old in source
    changed = tmp_path / "flood_kernel_changed.py"
    changed.write_text(source.replace(old, old + "        d1 += 1.0\n"))
    argv = [str(changed), "--smoke", "--kinds", "per_pixel", "--threads", "1", "--mode", "compiled"]
    assert ab.main(argv) == 1
    out = capsys.readouterr().out
    assert "DIFFER" in out and "radial" in out
    # the report gives the size of the change: the residual d1 - d2 moved by the metre
    # (float32 image: within its rounding at a few metres)
    moved = re.search(r"residual \(max \|new - old\| ([0-9.e+-]+)", out)
    assert moved and abs(float(moved.group(1)) - 1.0) < 1e-3, out


def test_what_cannot_be_compared_is_one_line_and_exit_2(tmp_path, capsys):
    ab = _ab_flood()
    assert ab.main(["no-such-revision-x", "--smoke"]) == 2
    assert ab.main([str(tmp_path / "missing.py"), "--smoke"]) == 2
    assert ab.main([str(KERNEL), "--smoke", "--kinds", "spots"]) == 2
    assert ab.main([str(KERNEL), "--smoke", "--mode", "jit"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("ab_flood: ") for line in err)
    assert "no-such-revision-x" in err[0] and "missing.py" in err[1] and "spots" in err[2]
    assert "--mode" in err[3]

"""The diagnosis of a set holds per point row what it must and nothing per frame or per pixel:
the peak RSS of a child diagnosing 40 frames, less that of one diagnosing the first 10, stays
below the 30 extra frames' point rows times the bytes a row needs (the point table's columns,
twice: the fold-sorted copy replaces it while both exist for a moment; plus the standardised
design's float64 columns), with the allocator's slack. With a row budget (``max_rows``, issue 25:
``--max-rows``) the 40 frames keep the 10 frames' rows between them, and the peak RSS stays
where the 10 frames' was: bounded by the budget, not by the set's length.

The set is 320 x 240 with ``max_points_per_frame=256`` (~470 rows a frame), so that anything
kept per frame or per pixel stands out: one raw frame (float64) is 4.9 MB, five times the
bound's 0.9 MB per frame. Measured: 0.58 kB of RSS per extra row (1.42 kB before the copies
of the design matrix and of the table were removed; both under this bound, which is about
frames and pixels, not those copies). Time is the benchmark's (benchmarks/bench_large_set.py),
not a test's."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SET = """
seed = 1
[model.camera]
width_px = 320
height_px = 240
fx_px = 228.6
fy_px = 228.6
cx_px = 159.5
cy_px = 119.5
[model.light]
kind = "flood"
optical_power_w = 4.0
[model.effects]
enabled = ["noise", "temperature_drift"]
[design]
kind = "random"
n_conditions = 20
repeats = 2
distance_m = [0.5, 0.8, 1.1]
temperature_c = [10.0, 30.0, 50.0]
"""

CHILD = """
import json, sys
from tofeval.fit.diagnose import diagnose
rows = int(sys.argv[3]) or None
d = diagnose(sys.argv[1], effects=["noise"], max_points_per_frame=int(sys.argv[2]),
             max_rows=rows)
t = d.comparison.points
# this process's own peak: VmHWM (ru_maxrss keeps the RSS of the process that forked it, so
# from a large pytest process every child would report the parent's size)
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:")][0].split()[1]
print(json.dumps({"rss_kb": int(hwm),
                  "n_points": d.n_points, "n_frames": d.n_frames,
                  "table_bytes_per_row": float(t.memory_usage(index=False).sum()) / len(t),
                  "kept_per_frame": t.attrs["max_points_per_frame"],
                  "design_columns": d.n_design_columns}))
"""

#: glibc's heap keeps some freed pages of the many per-frame pieces resident (measured on
#: larger sets: RSS growth 1.3-1.45x the traced peak of numpy's allocations)
ALLOCATOR_SLACK = 1.5
#: point rows kept per frame: ~235 pixels of a regular grid x 2 frequencies
MAX_POINTS = 256


def _diagnose_in_child(path, max_rows: int = 0) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), str(MAX_POINTS), str(max_rows)],
                         capture_output=True,
                         text=True, check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    from tofeval.sets.simulate import load_set_config, simulate_set

    tmp = tmp_path_factory.mktemp("large_memory")
    cfg = tmp / "set.toml"
    cfg.write_text(SET, encoding="utf-8")
    big = simulate_set(load_set_config(cfg), tmp / "s40").path
    small = tmp / "s10"  # the first 10 captures of the same frames
    small.mkdir()
    (small / "camera.json").write_bytes((big / "camera.json").read_bytes())
    (small / "frames").symlink_to(big / "frames", target_is_directory=True)
    lines = (big / "captures.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    (small / "captures.csv").write_text("".join(lines[:11]), encoding="utf-8")
    return small, big


@pytest.fixture(scope="module")
def runs(sets):
    """Children diagnosing the first 10 frames and all 40, with no row budget."""
    small, big = sets
    return _diagnose_in_child(small), _diagnose_in_child(big)


def test_diagnose_memory_grows_by_its_point_rows_only(runs):
    a, b = runs
    assert (a["n_frames"], b["n_frames"]) == (10, 40)
    extra_rows = b["n_points"] - a["n_points"]
    assert extra_rows > 30 * 400  # ~235 pixels x 2 frequencies a frame
    row_bytes = 2 * b["table_bytes_per_row"] + 8 * b["design_columns"]
    bound = ALLOCATOR_SLACK * extra_rows * row_bytes
    grew = 1024 * (b["rss_kb"] - a["rss_kb"])
    assert grew < bound, (f"RSS grew {grew / 1e6:.1f} MB for {extra_rows} point rows; bound "
                          f"{bound / 1e6:.1f} MB ({row_bytes:.0f} B/row x {ALLOCATOR_SLACK})")
    # 30 raw frames (2 x 4 x 320 x 240 float64) would be 147 MB, the bound is ~27 MB
    frame_bytes = 2 * 4 * 320 * 240 * 8
    assert bound < 30 * frame_bytes / 4


def test_a_row_budget_bounds_memory_whatever_the_frames(sets, runs):
    """40 frames within the 10 frames' rows: fewer points per frame, the peak RSS of 10 frames.

    The tolerance: half of what the 30 extra frames' rows cost without the budget (measured in
    the same test); a budget that is ignored, or applied to one frame's rows only, keeps them.
    """
    _, big = sets
    a, b = runs
    c = _diagnose_in_child(big, max_rows=a["n_points"])
    assert c["n_frames"] == 40
    assert c["n_points"] <= a["n_points"]
    assert c["n_points"] > 0.5 * a["n_points"]  # the grid's coarsest step loses at most half
    assert c["kept_per_frame"] == a["n_points"] // (40 * 2) < MAX_POINTS
    unbudgeted_growth = b["rss_kb"] - a["rss_kb"]
    assert c["rss_kb"] - a["rss_kb"] < 0.5 * unbudgeted_growth, (a, b, c)

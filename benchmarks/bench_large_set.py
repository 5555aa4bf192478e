"""Large sets: ``tofeval compare`` and ``tofeval diagnose`` on 200 / 1000 / 2000 frames of
640 x 480 (flood and spots), each in a child process with its defaults (``--max-rows`` bounds the
point rows of a set): peak RSS and wall time per size, the time slope (s/frame, a linear fit over
the sizes), the RSS per point row, and whether the peak RSS stops growing with the frames once
the row budget binds.

``python -m benchmarks.bench_large_set [--max-frames 1000] [--modes flood,spots]``, or
``python -m benchmarks --only large_set`` (sizes up to ``TOFEVAL_BENCH_MAX_FRAMES``, default
2000; not part of the default run: it takes tens of minutes and ~20 GB of disk per 2000 frames).

The sets are written once by ``tofeval simulate-set`` (a random design of conditions x 2
repeats, noise and a temperature drift) into the benchmark data folder
(``TOFEVAL_BENCH_DATA``, default ``benchmarks/data``), at the largest size; each smaller size is
its first N captures (its own captures.csv, the frames folder linked), so that the sizes share
their frames. A set is reused while its config and size are the same.

Reference, in the same run: a child that reads every frame of the set (``MeasurementSet.frame``,
the floor of any pass that streams the frames) and one that only imports tofeval and opens the
set (the fixed RSS): ``*_over_read`` is the command's time over the read floor's, and
``rss_growth_*`` is measured above that fixed RSS. Timings on this shared machine move with the
other tenants: the load average is recorded.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Check, Result, machine
from tofeval.fit.points import DEFAULT_MAX_ROWS

NAME = "large_set"
SIZES = (200, 1000, 2000)
SMOKE_SIZES = (4, 8, 12)  # 160 x 120
MODES = ("flood", "spots")
ROOT = Path(__file__).resolve().parents[1]

SET_CONFIG = """seed = 0
[model.camera]
width_px = {width}
height_px = {height}
fx_px = {fx}
fy_px = {fx}
cx_px = {cx}
cy_px = {cy}
[model.light]
kind = "{mode}"
[model.effects]
enabled = ["noise", "temperature_drift"]
[design]
kind = "random"
n_conditions = {n_conditions}
repeats = 2
distance_m = [0.6, 0.9, 1.2]
temperature_c = [10.0, 30.0, 50.0]
integration_time_us = [500.0, 1000.0]
"""

#: what a command may hold per point row (spot or pixel x frequency): the table's ~48 float64
#: columns plus the diagnosis's standardised design (~80 columns), with room for the
#: transients of one candidate and the allocator's slack
ROW_BYTES_LIMIT = 3000.0
#: the largest size's peak RSS per point row over that of the smallest size at which the row
#: budget binds: memory follows the rows, not the frames
BOUNDED_RSS_RATIO = 1.15

_READ_CHILD = """
import sys, time
from tofeval.sets.format import read_set
m = read_set(sys.argv[1])
t0 = time.perf_counter()
if sys.argv[2] == "read":
    for i in range(len(m)):
        m.frame(i)
print(time.perf_counter() - t0)
"""


def data_folder() -> Path:
    return Path(os.environ.get("TOFEVAL_BENCH_DATA", ROOT / "benchmarks" / "data"))


def _config_text(mode: str, n_frames: int, width: int, height: int) -> str:
    s = width / 640
    return SET_CONFIG.format(width=width, height=height, fx=round(457.0 * s, 3),
                             cx=(width - 1) / 2, cy=(height - 1) / 2, mode=mode,
                             n_conditions=max(1, n_frames // 2))


def _tofeval(*args: str) -> list[str]:
    return [sys.executable, "-m", "tofeval.cli", *args]


def make_sets(mode: str, sizes: tuple[int, ...], *, width: int, height: int,
              folder: Path) -> dict[int, Path]:
    """The set of ``max(sizes)`` frames (simulated once, cached) and its prefixes."""
    n_max = max(sizes)
    text = _config_text(mode, n_max, width, height)
    tag = hashlib.sha256(text.encode()).hexdigest()[:10]
    base = folder / f"{mode}_{width}x{height}_{n_max}_{tag}"
    stamp = base / ".complete"
    if not stamp.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        cfg = folder / f"{base.name}.toml"
        cfg.write_text(text, encoding="utf-8")
        if base.exists():
            shutil.rmtree(base)
        subprocess.run(_tofeval("simulate-set", str(cfg), "--out", str(base), "-q"), check=True,
                       cwd=ROOT)
        stamp.write_text("ok\n", encoding="utf-8")
    out = {}
    lines = (base / "captures.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    for n in sizes:
        if n == n_max:
            out[n] = base
            continue
        sub = folder / f"{base.name}_first{n}"
        if not (sub / "captures.csv").is_file():
            sub.mkdir(parents=True, exist_ok=True)
            shutil.copy2(base / "camera.json", sub / "camera.json")
            if not (sub / "frames").exists():
                (sub / "frames").symlink_to(base / "frames", target_is_directory=True)
            (sub / "captures.csv").write_text("".join(lines[:n + 1]), encoding="utf-8")
        out[n] = sub
    return out


class _Child(subprocess.Popen):
    """A Popen that reaps its child with ``os.wait4`` and keeps the child's own peak RSS.

    Linux carries a process's peak RSS across ``fork`` + ``exec``, so a child reports at least
    the RSS this (small) process had when it started the child: fine here, where the children
    are gigabytes and this process tens of megabytes; a large parent would mask them (the
    tests read ``VmHWM`` inside the child for that reason).
    """

    peak_rss_mb = float("nan")

    def _try_wait(self, wait_flags):  # CPython's hook for waitpid
        try:
            pid, status, usage = os.wait4(self.pid, wait_flags)
        except ChildProcessError:
            pid, status = self.pid, 0
        else:
            if pid == self.pid:
                self.peak_rss_mb = usage.ru_maxrss / 1024.0  # Linux: kB
        return pid, status


def run_child(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, the child's own peak RSS in MB, its stdout)."""
    t0 = time.perf_counter()
    proc = _Child(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, text=True)
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        msg = f"{' '.join(cmd[2:5])} failed ({proc.returncode}): {err.strip()[-400:]}"
        raise RuntimeError(msg)
    return wall, proc.peak_rss_mb, out


def _fit(x, y) -> tuple[float, float]:
    """Slope and intercept of a least-squares line (a single point: the ratio through 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2:
        return float(y[0] / x[0]), 0.0
    slope, intercept = np.polyfit(x, y, 1)
    return float(slope), float(intercept)


def run(*, smoke: bool = False, max_frames: int | None = None,
        modes: tuple[str, ...] = MODES) -> Result:
    if max_frames is None:
        max_frames = int(os.environ.get("TOFEVAL_BENCH_MAX_FRAMES", max(SIZES)))
    sizes = SMOKE_SIZES if smoke else tuple(n for n in SIZES if n <= max_frames) or (max_frames,)
    width, height = (160, 120) if smoke else (640, 480)  # smaller has too few spots
    folder = data_folder() / ("smoke" if smoke else "")
    res = Result(NAME, targets={"rss_per_point_row_bytes": f"<= {ROW_BYTES_LIMIT:g}",
                                "time": "linear in frames: s/frame of the largest size <= 1.5x "
                                        "the smallest's"})
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    res.notes.append(f"sizes {list(sizes)}, modes {list(modes)}, load average at start "
                     f"{machine()['load_average_1_5_15']}")
    tmp = folder / "out"
    tmp.mkdir(parents=True, exist_ok=True)
    for mode in modes:
        t0 = time.perf_counter()
        sets = make_sets(mode, sizes, width=width, height=height, folder=folder)
        res.metrics[f"{mode}_simulate_s"] = time.perf_counter() - t0  # ~0 when cached
        rows: dict[str, list[float]] = {}
        for n, path in sets.items():
            _, base_mb, _ = run_child([sys.executable, "-c", _READ_CHILD, str(path), "open"])
            _, read_mb, out = run_child([sys.executable, "-c", _READ_CHILD, str(path), "read"])
            rows.setdefault("open_rss_mb", []).append(base_mb)
            rows.setdefault("read_s", []).append(float(out.strip().splitlines()[-1]))
            rows.setdefault("read_rss_mb", []).append(read_mb)
            for cmd in ("compare", "diagnose"):
                js = tmp / f"{mode}_{n}_{cmd}.json"
                wall, mb, _ = run_child(_tofeval(cmd, str(path), "-e", "noise", "-q", "--json",
                                                 str(js), "--overwrite"))
                doc = json.loads(js.read_text(encoding="utf-8"))
                rows.setdefault(f"{cmd}_s", []).append(wall)
                rows.setdefault(f"{cmd}_rss_mb", []).append(mb)
                rows.setdefault("n_points", []).append(float(doc["n_points"]))
                res.metrics[f"{mode}_{n}_{cmd}_s"] = wall
                res.metrics[f"{mode}_{n}_{cmd}_rss_mb"] = mb
                res.metrics[f"{mode}_{n}_{cmd}_over_read"] = wall / max(rows["read_s"][-1], 1e-9)
                print(f"[large_set] {mode} {n} frames {cmd}: {wall:.1f} s, peak RSS {mb:.0f} MB "
                      f"(read floor {rows['read_s'][-1]:.1f} s, open {base_mb:.0f} MB)",
                      flush=True)
            res.metrics[f"{mode}_{n}_read_s"] = rows["read_s"][-1]
            res.metrics[f"{mode}_{n}_open_rss_mb"] = base_mb
        ns = list(sets)
        res.metrics[f"{mode}_point_rows_per_frame"] = rows["n_points"][-1] / ns[-1]
        res.metrics[f"{mode}_read_s_per_frame"] = _fit(ns, rows["read_s"])[0]
        for k, cmd in enumerate(("compare", "diagnose")):
            n_points = rows["n_points"][k::2]  # appended per size for compare, then diagnose
            slope, intercept = _fit(ns, rows[f"{cmd}_s"])
            res.metrics[f"{mode}_{cmd}_s_per_frame"] = slope
            res.metrics[f"{mode}_{cmd}_s_fixed"] = intercept
            # bytes per point row above the fixed RSS (imports, one frame in flight), per size
            per_row = [(mb - base) * 1e6 / max(p, 1.0) for mb, base, p in
                       zip(rows[f"{cmd}_rss_mb"], rows["open_rss_mb"], n_points, strict=True)]
            for n, b, p in zip(ns, per_row, n_points, strict=True):
                res.metrics[f"{mode}_{n}_{cmd}_rss_bytes_per_point_row"] = b
                res.metrics[f"{mode}_{n}_{cmd}_point_rows"] = p
            res.metrics[f"{mode}_{cmd}_rss_bytes_per_point_row"] = max(per_row)
            # linear in frames: the largest size's time per frame within 1.5x of the
            # smallest's (a fixed start-up cost only lowers it)
            per_frame = [t / n for t, n in zip(rows[f"{cmd}_s"], ns, strict=True)]
            res.metrics[f"{mode}_{cmd}_per_frame_last_over_first"] = per_frame[-1] / per_frame[0]
            # bounded: once the budget binds (fewer rows per frame than the smallest size had),
            # the rows stay within it and the memory per row does not grow with the frames
            # (spots fill the budget to between a half and all of it: a 1-in-m subset)
            rows_per_frame = [p / n for p, n in zip(n_points, ns, strict=True)]
            bound = [i for i, r in enumerate(rows_per_frame) if r < 0.9 * rows_per_frame[0]]
            if not (bound and bound[0] < len(ns) - 1):
                res.notes.append(f"{mode} {cmd}: the row budget did not bind before the largest "
                                 "size: its checks were not made")
            if bound and bound[0] < len(ns) - 1:
                first = bound[0]
                ratio = per_row[-1] / per_row[first]
                res.metrics[f"{mode}_{cmd}_rss_per_row_largest_over_first_bounded"] = ratio
                res.metrics[f"{mode}_{cmd}_rss_largest_over_first_bounded"] = \
                    rows[f"{cmd}_rss_mb"][-1] / rows[f"{cmd}_rss_mb"][first]
                if not smoke:
                    res.checks.append(Check(
                        f"{mode} {cmd}: RSS per point row once bounded ({ns[-1]} frames over "
                        f"{ns[first]})", ratio, BOUNDED_RSS_RATIO))
                    res.checks.append(Check(
                        f"{mode} {cmd}: point rows at {ns[-1]} frames within the budget",
                        max(n_points) / DEFAULT_MAX_ROWS, 1.0 + 3.0 / np.sqrt(DEFAULT_MAX_ROWS)))
            if not smoke:
                res.checks.append(Check(f"{mode} {cmd}: RSS per point row (largest of the sizes)",
                                        max(per_row), ROW_BYTES_LIMIT, "bytes"))
                if len(ns) > 1:
                    res.checks.append(Check(
                        f"{mode} {cmd}: time linear (s/frame, largest over smallest size)",
                        res.metrics[f"{mode}_{cmd}_per_frame_last_over_first"], 1.5))
    res.notes.append(f"load average at the end {machine()['load_average_1_5_15']}")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_large_set",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--max-frames", type=int, default=max(SIZES),
                    help="largest set (sizes 200/1000/2000 up to it; default 2000)")
    ap.add_argument("--modes", default=",".join(MODES), help="flood,spots")
    ap.add_argument("--smoke", action="store_true", help="tiny sets (4/8/12 frames, 160 x 120)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results.partial.json"))
    args = ap.parse_args(argv)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    res = run(smoke=args.smoke, max_frames=args.max_frames, modes=modes)
    from tofeval.io import write_json

    doc = {"started_utc": None, "smoke": args.smoke, "machine": machine(),
           "results": {res.name: res.to_json()}}
    write_json(args.out, doc, overwrite=True)
    for c in res.checks:
        print(f"  {'ok  ' if c.ok else 'FAIL'} {c.name}: {c.value:.4g} (limit {c.limit:.4g})")
    print(f"written {args.out}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())

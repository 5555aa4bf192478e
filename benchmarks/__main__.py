"""``python -m benchmarks`` (``make bench``): run every benchmark, print a table, write JSON.

Options: ``--only spot_pipeline,simulator`` runs a subset; ``--smoke`` runs the tiny
configurations of the smoke test (oracle checks only; the timings mean nothing); ``--out PATH``
(written atomically; default ``benchmarks/results.json`` for a full run of every benchmark,
``benchmarks/results.partial.json`` with ``--only`` or ``--smoke``, so that a partial run never
replaces the record of a full one unless asked). Exit status 1 if an oracle check fails or a
benchmark raises.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import sys
import time
import traceback
from pathlib import Path

from benchmarks.common import Result, machine

#: run order: the cheap, central ones first
MODULES = ("spot_pipeline", "flood_pipeline", "simulator", "scaling", "fusion", "diagnosis",
           "executors")
#: run only when named in --only: ``large_set`` takes tens of minutes and ~10 GB of disk per
#: 1000 frames (sizes up to TOFEVAL_BENCH_MAX_FRAMES, default 2000)
OPTIONAL = ("large_set",)

#: the figure each row of the table shows: (metric, format, target key)
HEADLINE = {
    "spot_pipeline": [("ms_per_frame_1t", "{:.1f} ms"), ("ratio_to_copy", "{:.2f}x copy"),
                      ("ratio_to_copy_streaming", "streaming {:.2f}x"),
                      ("speedup_vs_reference", "{:.0f}x faster than reference")],
    "flood_pipeline": [("ms_per_frame_1t", "{:.1f} ms"), ("ratio_to_copy", "{:.2f}x copy"),
                       ("ratio_to_copy_streaming", "streaming {:.2f}x"),
                       ("ratio_to_copy_global", "global table {:.2f}x"),
                       ("ratio_to_copy_streaming_global", "streaming {:.2f}x"),
                       ("speedup_vs_reference", "{:.1f}x faster than reference")],
    "simulator": [("flood_floor_ms", "floor {:.1f} ms"), ("repeated_ratio", "repeated {:.2f}x"),
                  ("sweep_ratio", "sweep {:.2f}x")],
    "scaling": [("spots_slope", "spots slope {:.2f}"), ("flood_slope", "flood slope {:.2f}")],
    "fusion": [("stage_max_angle_error_deg", "stage {:.4f} deg"),
               ("open3d_max_angle_error_deg", "open3d {:.4f} deg"),
               ("time_ratio_stage_over_open3d", "time {:.2f}x open3d"),
               ("captures_slope", "slope {:.2f}")],
    "diagnosis": [("diagnose_s", "{:.1f} s"), ("n_frames", "{:.0f} frames")],
    "large_set": [("flood_diagnose_s_per_frame", "flood diagnose {:.3f} s/frame"),
                  ("flood_diagnose_rss_growth_mb_per_frame", "{:.2f} MB/frame"),
                  ("spots_diagnose_s_per_frame", "spots diagnose {:.3f} s/frame"),
                  ("spots_diagnose_rss_growth_mb_per_frame", "{:.2f} MB/frame")],
    "executors": [("small_local_j2_ratio", "small: local -j 2 {:.2f}x serial"),
                  ("small_dask_local_j2_ratio", "dask-local {:.2f}x"),
                  ("large_local_j2_ratio", "large: local -j 2 {:.2f}x"),
                  ("large_dask_local_j2_ratio", "dask-local {:.2f}x")],
}


def _row(res: Result) -> str:
    if res.skipped:
        return f"{res.name:<15} SKIPPED  {res.skipped}"
    figs = []
    for key, fmt in HEADLINE.get(res.name, []):
        if key in res.metrics:
            figs.append(fmt.format(res.metrics[key]))
    n_ok = sum(c.ok for c in res.checks)
    status = "ok" if res.ok else "FAIL"
    return f"{res.name:<15} {status:<5} checks {n_ok}/{len(res.checks)}  " + "; ".join(figs)


def run(names, *, smoke: bool) -> list[Result]:
    results = []
    for name in names:
        t0 = time.perf_counter()
        print(f"[{name}] running ...", flush=True)
        try:
            mod = importlib.import_module(f"benchmarks.bench_{name}")
            res = mod.run(smoke=smoke)
        except Exception as e:  # recorded; the other benchmarks still run
            res = Result(name, skipped=f"raised {type(e).__name__}: {e}")
            traceback.print_exc()
        res.metrics["benchmark_wall_s"] = time.perf_counter() - t0
        print(f"[{name}] done in {res.metrics['benchmark_wall_s']:.1f} s", flush=True)
        results.append(res)
    return results


def default_out(names, *, smoke: bool) -> Path:
    """``benchmarks/results.json`` for a full run of every benchmark, else
    ``benchmarks/results.partial.json`` (a partial run keeps the full run's record)."""
    full = not smoke and set(names) == set(MODULES)
    return Path(__file__).with_name("results.json" if full else "results.partial.json")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma list of benchmarks (default: all)")
    ap.add_argument("--smoke", action="store_true", help="tiny configurations (checks only)")
    ap.add_argument("--out", default=None,
                    help="results file (JSON, written atomically; default results.json for a "
                         "full run, results.partial.json with --only or --smoke)")  # fmt: skip
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(MODULES)
    if args.out is None:
        args.out = str(default_out(names, smoke=args.smoke))
    unknown = sorted(set(names) - set(MODULES) - set(OPTIONAL))
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; known: {', '.join(MODULES + OPTIONAL)}")
    started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    results = run(names, smoke=args.smoke)
    print()
    print("benchmark       state checks   headline figures")
    for res in results:
        print(_row(res))
        for c in res.checks:
            if not c.ok:
                print(f"    failed check: {c.name}: {c.value:.4g} (limit {c.limit:.4g} {c.unit})")
    doc = {"started_utc": started, "smoke": args.smoke, "machine": machine(),
           "results": {r.name: r.to_json() for r in results}}
    from tofeval.io import write_json

    path = write_json(args.out, doc, overwrite=True)
    print(f"\nwritten {path}")
    failed = [r.name for r in results if r.skipped or not r.ok]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

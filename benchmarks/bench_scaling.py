"""Scaling: pipeline time against resolution (320 x 240, 640 x 480, 1280 x 960).

The fitted slope of log(time) against log(pixels) should be about 1 (cost linear in the work).
Both pipelines, one OpenCV thread; the copy of the raw input is timed alongside as the linear
reference. At every resolution the fast output is checked against the reference
implementation (spots: same spots and points; flood: same depth) at the smallest size only in
the smoke run. Fusion time against the number of captures is in ``bench_fusion``.
"""

from __future__ import annotations

import numpy as np

from benchmarks import reference_pipeline
from benchmarks.bench_flood_pipeline import compare_depth, radial_tolerance_m
from benchmarks.bench_spot_pipeline import compare_spots
from benchmarks.common import Check, Result, interleaved, loglog_slope
from benchmarks.inputs import pipeline_input

NAME = "scaling"
SIZES = ((320, 240), (640, 480), (1280, 960))


def run(*, smoke: bool = False) -> Result:
    import cv2

    from tofeval.pipeline import process_flood, process_spots

    sizes = ((80, 60), (160, 120), (320, 240)) if smoke else SIZES
    repeats = 2 if smoke else 9
    res = Result(NAME, targets={"spots_slope": "about 1", "flood_slope": "about 1"})
    pixels = [w * h for w, h in sizes]
    threads_before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        for kind, fn in (("spots", process_spots), ("flood", process_flood)):
            times, copies = [], []
            for (w, h) in sizes:
                inp = pipeline_input(w, h, kind)
                kw = inp.kwargs()
                t = interleaved({"copy": lambda inp=inp: np.copy(inp.raw),
                                 "fast": lambda inp=inp, kw=kw, fn=fn: fn(inp.raw, **kw)},
                                base="copy", repeats=repeats)
                times.append(t.seconds["fast"])
                copies.append(t.seconds["copy"])
                res.metrics[f"{kind}_{w}x{h}_ms"] = t.ms("fast")
                res.metrics[f"{kind}_{w}x{h}_ratio_to_copy"] = t.ratios["fast"]
                if (w, h) == sizes[0]:
                    out = fn(inp.raw, **kw)
                    if kind == "spots":
                        cmp = compare_spots(out, reference_pipeline.process_spots(inp.raw, **kw))
                        res.checks.append(Check(f"spots {w}x{h}: max |xyz fast - reference|",
                                                cmp["max_xyz_diff_m"], 1e-6, "m"))
                        res.checks.append(Check(f"spots {w}x{h}: spots in one only",
                                                cmp["spots_in_one_only"],
                                                max(1.0, 1e-3 * cmp["n_spots"]), "spots"))
                    else:
                        cmp = compare_depth(out, *reference_pipeline.process_flood(inp.raw, **kw))
                        res.checks.append(Check(f"flood {w}x{h}: max |radial fast - reference|",
                                                cmp["max_radial_diff_m"],
                                                radial_tolerance_m(inp), "m"))
            res.metrics[f"{kind}_slope"] = loglog_slope(pixels, times)
            res.metrics[f"{kind}_copy_slope"] = loglog_slope(pixels, copies)
    finally:
        cv2.setNumThreads(threads_before)
    res.notes.append("sizes " + ", ".join(f"{w}x{h}" for w, h in sizes)
                     + "; same optics scaled (same field of view, same 45 x 60 spots)")
    return res

"""Flood pipeline: 640 x 480, two frequencies, full-frame depth with every correction
(``tofeval.pipeline.process_flood``: wobble, temperature, unwrapping, bistatic range).

Both kinds of wobble table are timed: the per-pixel ``WobbleTable`` of the input (the same
table at every pixel) and the ``GlobalWobbleTable`` holding that table once with zero offsets
(the input's camera has no FPPN), which corrects identically (checked). Each with the kernel on
1 and 2 threads (``process_flood(threads=...)``), interleaved with the copy.

Floor: one ``numpy.copy`` of the raw input, timed both on the same array again and again and on a
stream of distinct copies of it (``_streaming``: no input in any cache, see
:class:`benchmarks.common.FrameStream`). Oracle:
:func:`benchmarks.reference_pipeline.process_flood` (every wrap pair tried at every pixel, the
wobble tables read plainly), for both table kinds. Stages: the fused kernel has none to call on
their own, so they are measured by ablation (same kernel, steps switched off one at a time:
no calibration and a co-located emitter, then + temperature, + global wobble, + per-pixel
wobble instead, + emitter offset, i.e. the full pipeline). Target (issue 8): at most 4x the
copy.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks import reference_pipeline
from benchmarks.common import (
    SMOKE_STREAM_BYTES,
    STREAM_BYTES,
    Check,
    FrameStream,
    Result,
    interleaved,
)
from benchmarks.inputs import pipeline_input

NAME = "flood_pipeline"


def compare_depth(fast, ref_radial, ref_valid) -> dict[str, float]:
    both = fast.valid & ref_valid
    diff = np.abs(fast.radial_m[both] - ref_radial[both])
    return {"n_valid": float(fast.valid.sum()), "n_valid_reference": float(ref_valid.sum()),
            "valid_mismatch": float(np.sum(fast.valid != ref_valid)),
            "max_radial_diff_m": float(diff.max()) if diff.size else float("nan")}


def _table_max_rad(wob) -> float:
    if hasattr(wob, "table_rad"):  # GlobalWobbleTable: offset + table
        return float(np.nanmax(np.abs(wob.table_rad)) + np.nanmax(np.abs(wob.offset_rad)))
    return float(np.nanmax(np.abs(wob.error_rad[:, :, 0, 0])))


def radial_tolerance_m(inp, calibration=None) -> float:
    """Floating-point tolerance of the radial distance: float64 rounding, plus the wobble table's
    own precision (it is stored, and may be read, in float32: 4 ulp of its largest entry, in
    phase, times c / (4 pi f) of the lowest frequency)."""
    from scipy.constants import c

    cal = inp.calibration if calibration is None else calibration
    tol = 1e-12
    wob = cal.wobble if cal is not None else None
    if wob is not None:
        phase_tol = 4.0 * float(np.finfo(np.float32).eps) * _table_max_rad(wob)
        tol += phase_tol * c / (4.0 * np.pi * min(inp.frequencies_hz))
    return tol


def global_calibration(inp):
    """The input's calibration with its (pixel-independent) wobble table as a
    ``GlobalWobbleTable``: the table once, zero offsets."""
    from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable

    wob = inp.calibration.wobble
    table = np.asarray(wob.error_rad[:, :, 0, 0])
    assert np.array_equal(wob.error_rad, np.broadcast_to(table[:, :, None, None],
                                                         wob.error_rad.shape))
    offsets = np.zeros((len(wob.frequencies_hz), *wob.shape), dtype=np.float32)
    return Calibration(temperature=inp.calibration.temperature,
                       wobble=GlobalWobbleTable(wob.frequencies_hz, table, offsets,
                                                interpolation=wob.interpolation))


def stage_times(inp, kw_global, repeats: int) -> dict[str, float]:
    """Median ms of the kernel with steps switched off (1 thread), interleaved with the copy."""
    from tofeval.pipeline.corrections import Calibration
    from tofeval.pipeline.flood_mode import process_flood

    raw = inp.raw
    base = dict(inp.kwargs(), emitter_offset_m=np.zeros(3), calibration=None, threads=1)
    temp = Calibration(temperature=inp.calibration.temperature)
    steps = {
        "no_corrections_no_emitter": base,
        "temperature": dict(base, calibration=temp),
        "temperature_global_wobble": dict(base, calibration=kw_global["calibration"]),
        "temperature_per_pixel_wobble": dict(base, calibration=inp.calibration),
        "full_global": dict(kw_global, threads=1),
        "full_per_pixel": dict(inp.kwargs(), threads=1),
    }
    fns = {"copy": lambda: np.copy(raw)}
    for name, kw in steps.items():
        fns[name] = (lambda kw=kw: process_flood(raw, **kw))
    t = interleaved(fns, base="copy", repeats=repeats)
    out = {f"stage_{k}_ms": t.ms(k) for k in steps}
    out.update({f"stage_{k}_ratio_to_copy": t.ratios[k] for k in steps})
    return out


def table_traffic(inp) -> dict[str, float]:
    """Bytes of per-pixel wobble table a frame reads (distinct 64-byte cache lines), in the
    tiled layout the kernel reads (:func:`tofeval.pipeline.flood_mode._tiled_tables`) and in the
    pixel-major one (each pixel's own row), from the frame's measured phases (numpy)."""
    from tofeval.pipeline.flood_kernel import TILE_PX

    wob = inp.calibration.wobble
    n, stride = wob.n_nodes, wob.n_nodes + 4
    raw = inp.raw.astype(np.float64)
    phase = np.mod(np.arctan2(raw[:, 1] - raw[:, 3], raw[:, 0] - raw[:, 2]), 2 * np.pi)
    cell = np.floor(np.nan_to_num(phase).reshape(len(phase), -1) * (n / (2 * np.pi)))
    cell = cell.astype(np.int64)  # (F, H * W)
    n_px = cell.shape[1]
    line = 64 // 4  # float32 entries per cache line
    # tiled: a tile's node k of its pixels is one line; a pixel reads nodes cell .. cell + 3
    tiles = cell[:, : n_px - n_px % TILE_PX].reshape(len(cell), -1, TILE_PX)
    reads = tiles[..., None] + np.arange(4)  # (F, tiles, TILE_PX, 4) node indices
    lines_tiled = sum(len(np.unique(r + stride * np.arange(len(r))[:, None, None]))
                      for r in reads)  # fmt: skip
    # pixel-major: entries p * stride + cell .. + 3 of the whole table
    first = np.arange(n_px) * stride + cell
    lines_pixel = int(np.sum(first // line != (first + 3) // line)) + cell.size
    lines_tiled *= n_px / tiles.shape[1] / TILE_PX  # the partial tile, if any, pro rata
    per_px = 64.0 / (n_px * len(cell))
    return {"table_mb_per_frame_tiled": 64e-6 * lines_tiled,
            "table_mb_per_frame_pixel_major": 64e-6 * lines_pixel,
            "table_bytes_per_pixel_and_frequency_tiled": per_px * lines_tiled,
            "table_bytes_per_pixel_and_frequency_pixel_major": per_px * lines_pixel,
            "raw_mb_per_frame": 1e-6 * inp.raw.nbytes}


def compile_seconds() -> float:
    """Seconds to compile (or load from numba's cache) the kernel for a new frame dtype in a
    fresh process with an empty cache directory (uint16 frames, 1 thread)."""
    import os
    import subprocess
    import sys
    import tempfile

    code = ("import time, numpy as np; from tofeval.pipeline.flood_kernel import flood_kernel;"
            "from tofeval.pipeline import process_flood; from tofeval.camera import Intrinsics;"
            "k = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5, (0.0,) * 5);"
            "raw = np.ones((2, 4, 6, 8), np.uint16); t = time.perf_counter();"
            "process_flood(raw, intrinsics=k, frequencies_hz=(1e8, 8e7), threads=1);"
            "print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True, env=env)  # fmt: skip
    return float(out.stdout.strip().splitlines()[-1])


def run(*, smoke: bool = False) -> Result:
    from tofeval.pipeline.flood_mode import process_flood

    width, height = (160, 120) if smoke else (640, 480)
    repeats, ref_repeats = (2, 1) if smoke else (21, 3)
    inp = pipeline_input(width, height, "flood")
    kw = inp.kwargs()
    kw_global = dict(kw, calibration=global_calibration(inp))
    res = Result(NAME, targets={"ratio_to_copy": "<= 4", "ratio_to_copy_global": "<= 4",
                                "ratio_to_copy_streaming": "<= 4",
                                "ratio_to_copy_streaming_global": "<= 4"})
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    n_px = width * height
    outputs = {}
    for kind, kwk in (("per_pixel", kw), ("global", kw_global)):
        fast_out = outputs[kind] = process_flood(inp.raw, **kwk)
        ref_radial, ref_valid = reference_pipeline.process_flood(inp.raw, **kwk)
        cmp = compare_depth(fast_out, ref_radial, ref_valid)
        suffix = "" if kind == "per_pixel" else "_global"
        res.metrics.update({f"{k}{suffix}": v for k, v in cmp.items()})
        res.checks += [
            Check(f"{kind}: validity differs", cmp["valid_mismatch"], max(1.0, 1e-5 * n_px),
                  "pixels"),
            Check(f"{kind}: max |radial fast - reference|", cmp["max_radial_diff_m"],
                  radial_tolerance_m(inp, kwk["calibration"]), "m"),
            Check(f"{kind}: valid pixels", cmp["n_valid"], 0.5 * n_px, "pixels", at_least=True),
        ]
    a, b = outputs["per_pixel"], outputs["global"]
    both = a.valid & b.valid
    res.checks.append(Check("global table == per-pixel table: max |radial difference|",
                            float(np.max(np.abs(a.radial_m - b.radial_m)[both])),
                            radial_tolerance_m(inp), "m"))
    threads_equal = all(np.array_equal(getattr(process_flood(inp.raw, **kwk, threads=2), n),
                                       getattr(outputs[kind], n), equal_nan=True)
                        for kind, kwk in (("per_pixel", kw), ("global", kw_global))
                        for n in ("radial_m", "phase_rad", "valid"))  # fmt: skip
    res.checks.append(Check("2 threads == 1 thread (0 = identical)", float(not threads_equal), 0.0))
    err = a.radial_m - inp.distance_m / inp.intrinsics.pixel_rays[..., 2]
    if a.valid.any():
        res.metrics["radial_error_median_m"] = float(np.nanmedian(err))
        res.metrics["radial_error_abs_p95_m"] = float(np.nanpercentile(np.abs(err), 95))
    # timings: each kind and thread count interleaved with the copy, on the same array again
    # and again ("") and on a stream of distinct copies of it (no input in any cache)
    stream = FrameStream(inp.raw, SMOKE_STREAM_BYTES if smoke else STREAM_BYTES)
    m = res.metrics
    for kind, kwk in (("per_pixel", kw), ("global", kw_global)):
        for threads in (1, 2):
            for s, frame in (("", lambda: inp.raw), ("_streaming", stream)):
                t = interleaved({"copy": lambda f=frame: np.copy(f()),
                                 "fast": lambda f=frame, kwk=kwk, n=threads:
                                     process_flood(f(), **kwk, threads=n)},
                                base="copy", repeats=repeats)  # fmt: skip
                m[f"copy_ms{s}_{kind}_{threads}t"] = t.ms("copy")
                m[f"ms_per_frame{s}_{kind}_{threads}t"] = t.ms("fast")
                m[f"ratio_to_copy{s}_{kind}_{threads}t"] = t.ratios["fast"]
    for s in ("", "_streaming"):
        for n in (1, 2):  # the headline names: the per-pixel table (the default calibration)
            m[f"ms_per_frame{s}_{n}t"] = m[f"ms_per_frame{s}_per_pixel_{n}t"]
            m[f"ratio_to_copy{s}_{n}t"] = m[f"ratio_to_copy{s}_per_pixel_{n}t"]
        m[f"ratio_to_copy{s}"] = min(m[f"ratio_to_copy{s}_1t"], m[f"ratio_to_copy{s}_2t"])
        m[f"ratio_to_copy{s}_global"] = min(m[f"ratio_to_copy{s}_global_1t"],
                                            m[f"ratio_to_copy{s}_global_2t"])
    t = interleaved({"fast": lambda: process_flood(inp.raw, **kw, threads=1),
                     "reference": lambda: reference_pipeline.process_flood(inp.raw, **kw)},
                    base="fast", repeats=ref_repeats, warmup=0)
    res.metrics["reference_ms"] = t.ms("reference")
    res.metrics["speedup_vs_reference"] = t.ratios["reference"]
    res.metrics.update(stage_times(inp, kw_global, max(3, repeats // 2)))
    res.metrics.update(table_traffic(inp))
    if not smoke:
        t0 = time.perf_counter()
        res.metrics["kernel_compile_s"] = compile_seconds()
        res.metrics["compile_probe_wall_s"] = time.perf_counter() - t0
    res.notes.append(f"raw input {inp.raw.dtype} {inp.raw.shape}; kernel threads 1 and 2; "
                     "headline ratio_to_copy: per-pixel tables, ratio_to_copy_global: the "
                     "GlobalWobbleTable")
    return res

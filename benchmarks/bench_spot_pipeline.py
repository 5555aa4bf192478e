"""Spot pipeline: 640 x 480, two frequencies, raw -> 3D spot points with temperature and wobble
correction and dual-frequency unwrapping (``tofeval.pipeline.process_spots``).

Floor: one ``numpy.copy`` of the raw input (the memory bandwidth needed to read it once), on the
same array and on a stream of distinct copies (``_streaming``: the input in no cache).
Oracle: :func:`benchmarks.reference_pipeline.process_spots`, the straightforward whole-frame
``scipy.ndimage`` implementation, on the same frame. Targets (issue 8): at most 2x the copy,
at least 10x faster than the reference.
"""

from __future__ import annotations

import numpy as np

from benchmarks import reference_pipeline
from benchmarks.common import (
    SMOKE_STREAM_BYTES,
    STREAM_BYTES,
    Check,
    Result,
    interleaved,
    pipeline_timings,
)
from benchmarks.inputs import pipeline_input

NAME = "spot_pipeline"


def compare_spots(fast, ref) -> dict[str, float]:
    """Spot sets, validity and points of the fast and the reference output."""
    fk = list(zip(fast.row.tolist(), fast.col.tolist(), strict=True))
    rk = {k: i for i, k in enumerate(zip(ref.rows.tolist(), ref.cols.tolist(), strict=True))}
    ii = np.array([i for i, k in enumerate(fk) if k in rk], dtype=np.intp)
    jj = np.array([rk[fk[i]] for i in ii], dtype=np.intp)
    only = (len(fk) - len(ii)) + (len(rk) - len(ii))
    if len(ii):
        both = fast.valid[ii] & ref.valid[jj]
        dxyz = np.abs(fast.xyz[ii][both] - ref.xyz[jj][both])
        max_dxyz = float(dxyz.max()) if dxyz.size else 0.0
        max_duv = float(max(np.abs(fast.u[ii] - ref.u[jj]).max(),
                            np.abs(fast.v[ii] - ref.v[jj]).max()))
        valid_mismatch = int(np.sum(fast.valid[ii] != ref.valid[jj]))
    else:
        max_dxyz = max_duv = float("nan")
        valid_mismatch = 0
    return {"n_spots": float(len(fk)), "n_spots_reference": float(len(rk)),
            "spots_in_one_only": float(only), "valid_mismatch": float(valid_mismatch),
            "max_xyz_diff_m": max_dxyz, "max_uv_diff_px": max_duv}


def stage_times(inp, repeats: int) -> dict[str, float]:
    """Median ms of the pipeline's stages (one thread), called one by one: the spot kernel
    (candidates and the gather of their phasors; ``_without_gather``: candidates only), then the
    per-spot part as a whole (``per_spot``: border, sub-pixel, the fused kernel;
    ``per_spot_numpy``: the numpy path it replaced, kept for ``spot_phasor='sum3x3'``, with its
    own gather) and its pieces (``positions``: border and the sub-pixel neighbours with their
    logs; ``spot_points``: the fused kernel; ``peak_phasors``: the separate gather of the spot
    pixels' samples, for comparison). ``opencv_*``: the whole-frame OpenCV path that the spot
    kernel replaces (still used for a frame it does not reproduce bit for bit)."""
    from tofeval.pipeline import spot_mode as P
    from tofeval.pipeline.phasor import amplitude_image
    from tofeval.pipeline.spot_kernel import peak_phasors, spot_candidates
    from tofeval.pipeline.spots import select_spots

    cfg = inp.config
    raw = inp.raw
    freqs = tuple(inp.frequencies_hz)
    hi = int(np.argmax(freqs))
    e = np.asarray(inp.emitter_offset_m, dtype=np.float64)
    find = dict(sigma_px=cfg.gaussian_sigma_px, threshold_dn=cfg.amplitude_threshold_dn,
                window_px=cfg.max_filter_window_px)
    rest = dict(border_px=cfg.border_px, subpixel=cfg.subpixel,
                centroid_radius_px=cfg.centroid_radius_px)
    gather = dict(gather=True, full_scale_dn=inp.full_scale_dn)
    amp, cand, touch, records = spot_candidates(raw, (hi,), **find, threads=1, **gather)
    args = (raw, amp, cand, None, touch, inp.intrinsics, freqs, e, inp.calibration,
            inp.temperature_c, cfg, inp.full_scale_dn)
    captured = {}  # the arguments of the kernels in this frame
    kernels = {name: getattr(P, name) for name in ("spot_positions", "spot_points_fused")}

    def spy(name):
        def call(*a):
            captured[name] = a
            return kernels[name](*a)
        return call

    try:
        for name in kernels:
            setattr(P, name, spy(name))
        P._fused_spot_cloud(*args, records=records)
    finally:
        for name, kernel in kernels.items():
            setattr(P, name, kernel)
    positions = captured["spot_positions"]
    kept = captured["spot_points_fused"][4]

    def positions_and_logs():
        kernels["spot_positions"](*positions)
        # as process_spots takes them: the columns past the spots inside the border are
        # unwritten memory (any value)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.log(positions[-1])

    a_cv = amplitude_image(raw[hi])
    fns = {
        "copy": lambda: np.copy(raw),
        "spot_kernel": lambda: spot_candidates(raw, (hi,), **find, threads=1, **gather),
        "spot_kernel_without_gather": lambda: spot_candidates(raw, (hi,), **find, threads=1),
        "per_spot": lambda: P._fused_spot_cloud(*args, records=records),
        "per_spot_numpy": lambda: P._numpy_spot_cloud(*args),
        "positions": positions_and_logs,
        "peak_phasors": lambda: peak_phasors(raw, kept, full_scale_dn=inp.full_scale_dn),
        "spot_points": lambda: kernels["spot_points_fused"](*captured["spot_points_fused"]),
        "opencv_amplitude_image": lambda: amplitude_image(raw[hi]),
        "opencv_select_spots": lambda: select_spots(a_cv, **find, **rest),
    }
    t = interleaved(fns, base="copy", repeats=repeats)
    return {f"stage_{k}_ms": t.ms(k) for k in fns if k != "copy"}


def run(*, smoke: bool = False) -> Result:
    import cv2

    from tofeval.pipeline.spot_mode import process_spots

    width, height = (160, 120) if smoke else (640, 480)
    repeats, ref_repeats = (2, 1) if smoke else (25, 3)
    inp = pipeline_input(width, height, "spots")
    kw = inp.kwargs()
    res = Result(NAME, targets={"ratio_to_copy": "<= 2", "ratio_to_copy_streaming": "<= 2",
                                "speedup_vs_reference": ">= 10"})
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)

    fast_out = process_spots(inp.raw, **kw)
    ref_out = reference_pipeline.process_spots(inp.raw, **kw)
    cmp = compare_spots(fast_out, ref_out)
    res.metrics.update(cmp)
    n = max(cmp["n_spots"], 1.0)
    res.checks += [
        Check("spots found by one implementation only", cmp["spots_in_one_only"],
              max(1.0, 1e-3 * n), "spots"),
        Check("validity differs", cmp["valid_mismatch"], max(1.0, 1e-3 * n), "spots"),
        # both read the same samples in float64; sub-pixel positions come from float32 images
        Check("max |xyz fast - reference|", cmp["max_xyz_diff_m"], 1e-6, "m"),
        Check("spots found (both agree on them)", cmp["n_spots"], 1.0, "spots", at_least=True),
    ]
    rays = inp.intrinsics.rays_at(fast_out.u, fast_out.v).reshape(-1, 3)
    err = fast_out.radial_m - inp.distance_m / rays[:, 2]
    if fast_out.valid.any():
        res.metrics["radial_error_median_m"] = float(np.median(err[fast_out.valid]))
        res.metrics["radial_error_abs_p95_m"] = float(
            np.percentile(np.abs(err[fast_out.valid]), 95))

    def fast(raw):  # the spot kernel's threads follow the timing loop's (OpenCV) thread count
        return process_spots(raw, **kw, threads=cv2.getNumThreads())

    res.metrics.update(pipeline_timings(
        inp.raw, fast,
        lambda: reference_pipeline.process_spots(inp.raw, **kw),
        repeats=repeats, ref_repeats=ref_repeats, stages=lambda: stage_times(inp, repeats),
        stream_bytes=SMOKE_STREAM_BYTES if smoke else STREAM_BYTES))
    res.notes.append(f"raw input {inp.raw.dtype} {inp.raw.shape}, {inp.raw.nbytes / 1e6:.1f} MB; "
                     "threads 1 and 2: OpenCV's and the spot kernel's bands (numpy is "
                     "single-threaded)")
    return res

"""Flood pipeline: 640 x 480, two frequencies, full-frame depth with every correction
(``tofeval.pipeline.process_flood``: wobble per pixel, temperature, unwrapping, bistatic range).

Floor: one ``numpy.copy`` of the raw input. Oracle:
:func:`benchmarks.reference_pipeline.process_flood` (every wrap pair tried at every pixel, the
wobble tables read plainly). Target (issue 8): at most 4x the copy.
"""

from __future__ import annotations

import numpy as np

from benchmarks import reference_pipeline
from benchmarks.common import Check, Result, interleaved, pipeline_timings
from benchmarks.inputs import pipeline_input

NAME = "flood_pipeline"


def compare_depth(fast, ref_radial, ref_valid) -> dict[str, float]:
    both = fast.valid & ref_valid
    diff = np.abs(fast.radial_m[both] - ref_radial[both])
    return {"n_valid": float(fast.valid.sum()), "n_valid_reference": float(ref_valid.sum()),
            "valid_mismatch": float(np.sum(fast.valid != ref_valid)),
            "max_radial_diff_m": float(diff.max()) if diff.size else float("nan")}


def radial_tolerance_m(inp) -> float:
    """Floating-point tolerance of the radial distance: float64 rounding, plus the wobble table's
    own precision (it is stored, and may be read, in float32: 4 ulp of its largest entry, in
    phase, times c / (4 pi f) of the lowest frequency)."""
    from scipy.constants import c

    tol = 1e-12
    wob = inp.calibration.wobble if inp.calibration is not None else None
    if wob is not None:
        table_max = float(np.nanmax(np.abs(wob.error_rad[:, :, 0, 0])))
        phase_tol = 4.0 * float(np.finfo(np.float32).eps) * table_max
        tol += phase_tol * c / (4.0 * np.pi * min(inp.frequencies_hz))
    return tol


def stage_times(inp, repeats: int) -> dict[str, float]:
    """Median ms of the flood pipeline's stages, called through the public functions."""
    from tofeval.pipeline.phasor import demodulate, saturated_mask
    from tofeval.pipeline.unwrap import unwrap_two_frequency

    raw = inp.raw
    f = inp.frequencies_hz
    dm = demodulate(raw)
    wob = inp.calibration.wobble
    fns = {
        "copy": lambda: np.copy(raw),
        "demodulate": lambda: demodulate(raw),
        "wobble_correct": lambda: [wob.correct(dm.phase_rad[k], k) for k in range(len(f))],
        "saturated_mask": lambda: saturated_mask(raw, inp.full_scale_dn),
    }
    if len(f) == 2:
        fns["unwrap"] = lambda: unwrap_two_frequency(dm.phase_rad[0], dm.phase_rad[1], f[0], f[1])
    t = interleaved(fns, base="copy", repeats=repeats)
    return {f"stage_{k}_ms": t.ms(k) for k in fns if k != "copy"}


def run(*, smoke: bool = False) -> Result:
    from tofeval.pipeline.flood import process_flood

    width, height = (160, 120) if smoke else (640, 480)
    repeats, ref_repeats = (2, 1) if smoke else (9, 3)
    inp = pipeline_input(width, height, "flood")
    kw = inp.kwargs()
    res = Result(NAME, targets={"ratio_to_copy": "<= 4"})
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    fast_out = process_flood(inp.raw, **kw)
    ref_radial, ref_valid = reference_pipeline.process_flood(inp.raw, **kw)
    cmp = compare_depth(fast_out, ref_radial, ref_valid)
    res.metrics.update(cmp)
    res.checks += [
        Check("validity differs", cmp["valid_mismatch"], max(1.0, 1e-5 * width * height), "pixels"),
        Check("max |radial fast - reference|", cmp["max_radial_diff_m"], radial_tolerance_m(inp),
              "m"),
        Check("valid pixels", cmp["n_valid"], 0.5 * width * height, "pixels", at_least=True),
    ]
    err = fast_out.radial_m - inp.distance_m / inp.intrinsics.pixel_rays[..., 2]
    if fast_out.valid.any():
        res.metrics["radial_error_median_m"] = float(np.nanmedian(err))
        res.metrics["radial_error_abs_p95_m"] = float(np.nanpercentile(np.abs(err), 95))
    res.metrics.update(pipeline_timings(
        inp.raw, lambda: process_flood(inp.raw, **kw),
        lambda: reference_pipeline.process_flood(inp.raw, **kw), repeats=repeats,
        ref_repeats=ref_repeats, stages=lambda: stage_times(inp, max(2, repeats // 2))))
    res.notes.append(f"raw input {inp.raw.dtype} {inp.raw.shape}; OpenCV threads 1 and 2")
    return res

"""Diagnosis: ``tofeval.fit.diagnose`` on a simulated set of 200 frames of 320 x 240
(target < 30 s).

The set: a flood module with shot/read noise and a wobble the model does not contain (custom
harmonics 3 and 5, a few noise sigmas), 100 random conditions x 2 repeats. Timed: the whole
``diagnose(set, effects=("noise",))`` (point table through the pipeline, noise floor, every
catalog candidate fitted and scored, bootstrap calibration). Check: the verdict names the hidden
effect. There is no separate plain implementation of the diagnosis to compare with; its own
tests (tests/diagnose) hold its statistics to account, this benchmark holds its time. The set is
simulated first (its time is reported too) and written to a temporary folder.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks.common import Check, Result, camera_config

NAME = "diagnosis"
HIDDEN = {"waveform": "custom", "harmonics": ((3, 0.02, 0.3), (5, 0.008, -0.2))}


def make_set(out: Path, *, width: int, height: int, n_conditions: int, repeats: int):
    from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set

    model = camera_config(width, height, kind="flood", effects=("noise", "wobble"),
                          params={"wobble": HIDDEN})
    design = DesignConfig(kind="random", n_conditions=n_conditions, repeats=repeats, seed=0,
                          distance_m=(0.45, 0.6, 0.75, 0.9, 1.05, 1.2),
                          temperature_c=(10.0, 25.0, 40.0, 55.0),
                          integration_time_us=(500.0, 1000.0, 2000.0),
                          reflectivity=(0.5, 0.7, 0.9), ambient_w_m2=(0.0, 3.0))
    cfg = SetConfig(model=model, design=design, seed=0, declared_emitter_offset_m=(0.0, 0.0, 0.0))
    return simulate_set(cfg, out, overwrite=True)


def run(*, smoke: bool = False) -> Result:
    from tofeval.fit.diagnose import diagnose

    width, height = (40, 30) if smoke else (320, 240)
    n_conditions, repeats = (12, 2) if smoke else (100, 2)
    res = Result(NAME, targets={"diagnose_s": "< 30"})
    with tempfile.TemporaryDirectory(prefix="tofeval-bench-") as tmp:
        t0 = time.perf_counter()
        mset = make_set(Path(tmp) / "set", width=width, height=height,
                        n_conditions=n_conditions, repeats=repeats)
        res.metrics["simulate_set_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        dg = diagnose(mset, effects=("noise",))
        res.metrics["diagnose_s"] = time.perf_counter() - t0
    res.metrics["n_frames"] = float(dg.n_frames)
    res.metrics["n_points"] = float(dg.n_points)
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    top = dg.top.effect if dg.top is not None else ""
    res.notes.append(f"verdict {dg.verdict!r}, top candidate {top!r}")
    res.checks.append(Check("frames diagnosed", float(dg.n_frames), float(n_conditions * repeats),
                            "frames", at_least=True))
    res.checks.append(Check("verdict names the hidden wobble (1 = yes)",
                            float(dg.verdict == "missing_effect" and top == "wobble"), 1.0,
                            at_least=True))
    return res

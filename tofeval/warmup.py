"""Compile tofeval's numba kernels once, into numba's on-disk cache (``python -m tofeval.warmup``).

A kernel is compiled on its first call with a new type signature and cached next to its module
(``cache=True``); a fresh install would otherwise spend tens of seconds compiling inside the first
command it runs, and every parallel worker of a first run would compile the same kernels at the
same time. ``make setup`` runs this once. It runs the public paths on a tiny camera: the simulator
in both light modes (float64 and float32 frames), then both pipelines on every raw dtype a
measurement set may hold, with and without calibration.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

RAW_DTYPES = (np.uint16, np.int16, np.float32, np.float64)


def _tiny_model(kind: str):
    from tofeval.config import CameraConfig, LightConfig, SpotsConfig, TofConfig

    width, height = 64, 48
    cam = CameraConfig(width_px=width, height_px=height, fx_px=45.7, fy_px=45.8,
                       cx_px=(width - 1) / 2, cy_px=(height - 1) / 2)
    spots = SpotsConfig(rows=6, cols=8, pitch_x_deg=6.0, pitch_y_deg=6.0, divergence_deg=0.8)
    return TofConfig(camera=cam, light=LightConfig(kind=kind, spots=spots))


def _calibrations(device) -> list:
    """No calibration, and one of every correction kind (zero corrections: only the code path
    matters here)."""
    from tofeval.pipeline import corrections as corr

    h, w = device.intrinsics.shape
    n_freq = len(device.frequencies_hz)
    per_pixel = corr.WobbleTable(frequencies_hz=device.frequencies_hz,
                                 error_rad=np.zeros((n_freq, 8, h, w), dtype=np.float32))
    temperature = corr.TemperatureModel(k_t_m_per_c=0.0, t_ref_c=25.0)
    compact = corr.GlobalWobbleTable(frequencies_hz=device.frequencies_hz,
                                     table_rad=np.zeros((n_freq, 8)),
                                     offset_rad=np.zeros((n_freq, h, w)))
    tables = [per_pixel, compact]
    cals = [None, corr.Calibration(temperature=temperature)]
    cals += [corr.Calibration(wobble=t, temperature=temperature) for t in tables]
    return cals


def warm_up() -> dict[str, float]:
    """Run every kernel path once; returns seconds per step (compile time when the cache is
    cold)."""
    from tofeval.conditions import Conditions
    from tofeval.config import PipelineConfig
    from tofeval.device import Device
    from tofeval.pipeline.frame import process_frame
    from tofeval.sim.simulate import Simulator

    seconds: dict[str, float] = {}
    for kind in ("flood", "spots"):
        cfg = _tiny_model(kind)
        sim = Simulator(cfg)
        device = Device.from_config(cfg)
        cond = Conditions(distance_m=1.0, integration_time_s=500e-6)
        t0 = time.perf_counter()
        frames = [sim.frame(cond, seed=0).raw,
                  sim.frame(cond.replace(temperature_c=40.0), seed=1, dtype=np.float32).raw]
        seconds[f"simulate {kind}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        raw = np.clip(np.rint(frames[0]), 0, 4000)
        saturating = dataclasses.replace(device, full_scale_dn=4095.0)
        for dtype in RAW_DTYPES:
            for cal in _calibrations(device):
                process_frame(raw.astype(dtype), device, calibration=cal, temperature_c=25.0)
            # the saturation test (a full scale of the raw's own type) and, for spots, the
            # 3 x 3 phasor sum (the numpy path's one-pass gather)
            process_frame(raw.astype(dtype), saturating)
            if kind == "spots":
                process_frame(raw.astype(dtype), saturating,
                              config=PipelineConfig(spot_phasor="sum3x3"))
        seconds[f"process {kind}"] = time.perf_counter() - t0
    return seconds


def main() -> None:
    t0 = time.perf_counter()
    steps = warm_up()
    detail = ", ".join(f"{k} {v:.1f} s" for k, v in steps.items())
    print(f"tofeval kernels ready in {time.perf_counter() - t0:.1f} s ({detail})")


if __name__ == "__main__":
    main()

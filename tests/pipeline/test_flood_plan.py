"""``process_flood`` prepares the kernel's per-camera arguments once (``flood._plan``): a frame
of a stream then costs a look-up. The kept plan must give the results of a fresh one, follow the
frame's temperature, refuse a bad frame with the same one-line error as before, and never
outlive its calibration."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
from pipeline_synth import raw_from_phase

from tofeval.camera import Intrinsics
from tofeval.config import PipelineConfig
from tofeval.errors import InputError
from tofeval.pipeline import flood_mode as flood
from tofeval.pipeline.corrections import Calibration, TemperatureModel, WobbleTable

H, W = 12, 17
FREQS = (100e6, 80e6)


def _camera():
    return Intrinsics(W, H, 20.0, 20.0, (W - 1) / 2, (H - 1) / 2, (0.0,) * 5)


def _frame(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.2, 1.5, (2, H, W))
    return np.rint(raw_from_phase(phase, 300.0, 1000.0)).astype(np.uint16)


def _calibration(k_t=0.01) -> Calibration:
    rng = np.random.default_rng(5)
    err = rng.normal(0.0, 0.02, (2, 16, H, W)).astype(np.float32)
    return Calibration(temperature=TemperatureModel(k_t, 25.0), wobble=WobbleTable(FREQS, err))


def _run(raw, k, cal, temperature_c, **kw):
    return flood.process_flood(raw, intrinsics=k, frequencies_hz=FREQS, calibration=cal,
                               temperature_c=temperature_c, emitter_offset_m=(0.01, 0.0, 0.0),
                               full_scale_dn=4095.0, **kw)  # fmt: skip


def _same(a, b):
    for name in ("radial_m", "amplitude_dn", "phase_rad", "unwrap_residual_m", "valid"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("k_t", [0.01, "per_pixel"])
def test_a_kept_plan_gives_the_results_of_a_fresh_one_at_every_temperature(k_t, monkeypatch):
    checks = []
    check = flood.check_frame_inputs
    monkeypatch.setattr(flood, "check_frame_inputs", lambda *a: checks.append(1) or check(*a))
    k = _camera()
    k_t = np.linspace(0.005, 0.02, H * W).reshape(H, W) if k_t == "per_pixel" else k_t
    cal = _calibration(k_t)
    raw = _frame()
    first = _run(raw, k, cal, 30.0)
    assert len(checks) == 1 and len(flood._PLANS[cal]) == 1
    kept = dict(flood._PLANS[cal])
    for t in (30.0, 41.5, 30.0):  # the temperature changes the offsets, frame by frame
        out = _run(raw, k, cal, t)
        flood._PLANS.pop(cal)  # the same frame with a plan made afresh
        _same(out, _run(raw, k, cal, t))
        flood._PLANS[cal] = dict(kept)
    assert len(checks) == 1 + 3  # the kept plan's frames were not checked again
    assert not np.array_equal(_run(raw, k, cal, 41.5).phase_rad, first.phase_rad)


def test_a_bad_frame_after_a_kept_plan_gets_the_same_one_line_error():
    k = _camera()
    cal = _calibration()
    raw = _frame()
    _run(raw, k, cal, 30.0)
    with pytest.raises(InputError, match=r"^raw: shape: \(2, 4, 12, 16\) is not"):
        _run(raw[..., :16], k, cal, 30.0)
    for bad in (None, float("nan"), np.float32("inf")):
        with pytest.raises(InputError, match=r"^temperature_c: .*give the module temperature_c"):
            _run(raw, k, cal, bad)
    with pytest.raises(InputError, match=r"^emitter_offset_m: "):
        flood.process_flood(raw, intrinsics=k, frequencies_hz=FREQS, calibration=cal,
                            temperature_c=30.0, emitter_offset_m=(np.nan, 0.0, 0.0))  # fmt: skip
    with pytest.raises(InputError, match=r"^frequencies_hz: "):
        flood.process_flood(raw, intrinsics=k, frequencies_hz=(100e6, -1.0), calibration=cal,
                            temperature_c=30.0)  # fmt: skip


def test_plans_are_keyed_by_camera_options_and_level_and_go_with_their_calibration():
    k, other = _camera(), _camera()  # equal fields, another camera object
    cal = _calibration()
    raw = _frame()
    base = _run(raw, k, cal, 30.0)
    _same(base, _run(raw, other, cal, 30.0))
    strict = PipelineConfig(amplitude_threshold_dn=1e9)  # no pixel passes
    assert not _run(raw, k, cal, 30.0, config=strict).valid.any()
    assert _run(raw, k, cal, 30.0).valid.any()  # the default options' plan is still its own
    saturating = flood.process_flood(raw, intrinsics=k, frequencies_hz=FREQS, calibration=cal,
                                     temperature_c=30.0, emitter_offset_m=(0.01, 0.0, 0.0),
                                     full_scale_dn=0.0)  # fmt: skip
    assert not saturating.valid.any()
    assert len(flood._PLANS[cal]) == 4  # two cameras, the strict options, the level
    for i in range(2 * flood._PLANS_PER_CALIBRATION):  # many options: the oldest plans go
        _run(raw, k, cal, 30.0, config=PipelineConfig(amplitude_threshold_dn=float(i)))
    assert len(flood._PLANS[cal]) == flood._PLANS_PER_CALIBRATION
    gone = weakref.ref(cal)
    del cal
    gc.collect()
    assert gone() is None  # no plan keeps its calibration (or its tables) alive

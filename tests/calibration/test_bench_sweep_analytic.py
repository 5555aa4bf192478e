"""The wobble bench against a sweep built from the equations (no simulator).

A delay sweep of a plane ``z = Z``: pixel ray ``r``, point ``x = (Z / r_z) r``, light path
``L = |x - e| + |x|`` (emitter at ``e``), internal delay ``tau`` adding ``c tau`` of path, so the
true phase is ``phi = 2 pi f (L + c tau) / c`` (docs/physics.md sections 2 and 8). The measured
phase carries a wobble of the true phase, ``phi + a sin(4 phi)``.

- ``sweep_phases`` must return exactly that true phase (to float32 storage), whatever the
  emitter offset (its sign matters off the optical axis).
- ``fit_wobble``'s report gives the wobble in metres of distance, ``d = c phi / (4 pi f)``: over
  24 equal delay steps of one period, ``sin(4 phi)`` takes 6 equally spaced values 4 times, so
  the RMS about the pixel's mean is exactly ``a / sqrt(2)`` and the peak-to-peak lies in
  ``[sqrt(3) a, 2 a]``; a Fourier table of order 8 removes it entirely.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import c

from tofeval.calibration.bench import fit_wobble, sweep_phases, wobble_sweep_conditions
from tofeval.camera import Intrinsics
from tofeval.device import Device
from tofeval.sim.scene import Plane

Z = 1.0
E = np.array([0.05, 0.01, 0.0])
A_WOBBLE = 0.05  # rad
THETA = np.arange(4) * np.pi / 2


def _device(freqs):
    cam = Intrinsics(width=16, height=12, fx=12.0, fy=12.0, cx=7.5, cy=5.5)
    return Device(cam, tuple(freqs), "flood", tuple(E))


def _true_phase(device, delay_s):
    rays = device.intrinsics.pixel_rays
    x = (Z / rays[..., 2])[..., None] * rays
    path = np.linalg.norm(x - E, axis=-1) + np.linalg.norm(x, axis=-1) + c * delay_s
    f = np.asarray(device.frequencies_hz)[:, None, None]
    return 2 * np.pi * f * path / c  # (F, H, W), unwrapped


def _frames(device, conds):
    for cond in conds:
        phi = _true_phase(device, cond.delay_s)
        meas = phi + A_WOBBLE * np.sin(4 * phi)
        raw = 500.0 + 100.0 * np.cos(meas[:, None] - THETA[None, :, None, None])
        yield cond, raw


def test_sweep_phases_true_phase_is_the_bistatic_path_plus_the_delay():
    dev = _device((100e6, 80e6))
    conds = wobble_sweep_conditions(dev.frequencies_hz, steps=6, distance_m=Z)
    pm, pt = sweep_phases(_frames(dev, conds), dev, scene_for=lambda cond: Plane(Z),
                          amplitude_threshold_dn=10.0)
    assert pt.shape == (2, len(conds), 12, 16)
    for k, cond in enumerate(conds):
        phi = _true_phase(dev, cond.delay_s)
        d_true = np.angle(np.exp(1j * (pt[:, k] - phi)))
        assert np.max(np.abs(d_true)) < 2e-6  # float32 storage of phases below 2 pi
        d_meas = np.angle(np.exp(1j * (pm[:, k] - phi - A_WOBBLE * np.sin(4 * phi))))
        assert np.max(np.abs(d_meas)) < 2e-6


def test_wobble_report_is_in_metres_of_distance():
    f = 100e6
    dev = _device((f,))
    conds = wobble_sweep_conditions((f,), steps=24, distance_m=Z)
    _, report = fit_wobble(_frames(dev, conds), dev, scene_for=lambda cond: Plane(Z),
                           amplitude_threshold_dn=10.0)
    to_m = c / (4 * np.pi * f)
    assert report.rms_before_m[0] == pytest.approx(A_WOBBLE / np.sqrt(2) * to_m, rel=1e-3)
    assert np.sqrt(3) * A_WOBBLE * to_m * (1 - 1e-3) <= report.peak_to_peak_before_m[0]
    assert report.peak_to_peak_before_m[0] <= 2 * A_WOBBLE * to_m * (1 + 1e-3)
    assert report.rms_after_m[0] < 1e-3 * report.rms_before_m[0]

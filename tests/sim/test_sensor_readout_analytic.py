"""Readout of the two-tap pixel against docs/physics.md sections 2-3, in both output modes.

``single_tap``: raw = tap A / gain, ``S_k = B + A cos(phi - theta_k)``.
``differential``: raw = (tap A - tap B) / gain: the same phase, twice the amplitude, no offset.
Sample variance (electrons^2): single tap ``N_total / 2 + r^2`` on average over the four
samples (tap A holds ``N_total / 2 +- m_k``), differential ``N_total + 2 r^2`` (both taps' shot
and read noise), ``N_total`` the signal plus background electrons of the pixel; quantisation adds
``1/12`` DN^2. ``tofeval.sim.sensor.sample_variance_e2`` is that formula; here it is checked
against a Monte Carlo of the simulator.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import c

from tests.sim.conftest import demodulate, small_config
from tofeval.conditions import Conditions
from tofeval.sim.sensor import sample_variance_e2
from tofeval.sim.simulate import Simulator


def _with_output(cfg, output):
    return cfg.model_copy(update={"sensor": cfg.sensor.model_copy(update={"output": output})})


def test_differential_output_has_the_true_phase_twice_the_amplitude_and_no_offset():
    d = 0.9  # plane z = d; no parallax effect: the emitter is at the camera centre
    cfg = small_config("flood", effects=(), width=40, height=30)
    single = Simulator(cfg)
    diff = Simulator(_with_output(cfg, "differential"))
    cond = Conditions(distance_m=d)
    _, amp_s, off_s = demodulate(single.frame(cond).raw)
    ph_d, amp_d, off_d = demodulate(diff.frame(cond).raw)
    lit = amp_s > 1.0
    assert lit[0].sum() > 500
    rays = single.intrinsics.pixel_rays
    radial = d / rays[..., 2]
    freqs = np.asarray(cfg.sensor.frequencies_hz)[:, None, None]
    phase_true = np.mod(4 * np.pi * freqs * radial / c, 2 * np.pi)
    dphi = np.angle(np.exp(1j * (ph_d - phase_true)))
    assert np.max(np.abs(dphi[lit])) < 1e-9
    np.testing.assert_allclose(amp_d[lit], 2 * amp_s[lit], rtol=1e-9)
    assert np.max(np.abs(off_d)) < 1e-9 * np.max(off_s)  # B cancels in A - B


@pytest.mark.parametrize("output", ["single_tap", "differential"])
def test_sample_variance_formula_matches_monte_carlo(output):
    cfg = _with_output(small_config("flood", effects=("noise",), width=24, height=18), output)
    sim = Simulator(cfg)
    cond = Conditions(distance_m=0.9, integration_time_s=300e-6)
    n = 150
    rng = np.random.default_rng(3)
    raw = np.stack([sim.frame(cond, seed=rng).raw for _ in range(n)])  # (n, F, 4, H, W)
    var_mc = raw.var(axis=0, ddof=1).mean(axis=1)  # DN^2, mean over the four samples
    _, phasors, offset, _, _ = sim.signal(cond)
    s = cfg.sensor
    total = phasors.electrons + offset  # signal plus background electrons of the tap pair
    var_pred = sample_variance_e2(total, s) / s.adc_gain_e_per_dn**2 + 1 / 12
    lit = np.broadcast_to(phasors.electrons > 0, var_mc.shape)
    ratio = var_mc[lit] / np.broadcast_to(var_pred, var_mc.shape)[lit]
    # each entry averages 4 sample variances of n - 1 dof: relative sd sqrt(2 / (4 (n - 1)))
    # = 5.8 %; the mean over > 500 entries has < 0.3 %. 2 % allows for the Gaussian limit of
    # the shot noise (the skewness rule of the noise effect) and quantisation.
    assert ratio.size > 500
    assert ratio.mean() == pytest.approx(1.0, abs=0.02)

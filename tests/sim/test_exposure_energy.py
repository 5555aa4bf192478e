"""Optical energy of one depth frame: the emitter is on while each raw sample integrates.

A frame of ``n_samples`` raw samples (4 per modulation frequency), each integrating ``t_int``
with the emitter at optical power ``P``, costs ``E = P t_int n_samples``; at a frame rate ``r``
the average optical power is ``E r``. The studies only compare ratios of these energies (the same
``n_samples`` on both sides), so a wrong count of samples would not show there.
"""

from __future__ import annotations

import pytest

from tofeval.sim.exposure import average_power_w, energy_per_frame_j


@pytest.mark.parametrize(("power_w", "t_int_s", "n_samples"),
                         [(1.0, 500e-6, 8), (0.25, 1e-3, 4), (2.0, 100e-6, 12)])
def test_energy_is_power_times_integration_time_times_samples(power_w, t_int_s, n_samples):
    e = energy_per_frame_j(power_w, t_int_s, n_samples)
    assert e == pytest.approx(power_w * t_int_s * n_samples, rel=1e-15)
    assert average_power_w(e, 30.0) == pytest.approx(30.0 * power_w * t_int_s * n_samples,
                                                     rel=1e-15)


def test_two_frequency_frame_at_one_watt():
    # 2 frequencies x 4 phase samples x 500 us at 1 W: 4 mJ; at 30 fps, 120 mW on average
    e = energy_per_frame_j(1.0, 500e-6, 4 * 2)
    assert e == pytest.approx(4e-3, rel=1e-12)
    assert average_power_w(e, 30.0) == pytest.approx(0.12, rel=1e-12)

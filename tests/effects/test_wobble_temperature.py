"""``wobble_temperature``: the drive's rise time, and so the wobble's harmonics, follow the module
temperature (issue 22, item 5).

- The hook's 3rd and 5th harmonics at T equal those of a square drive through a first-order low
  pass of rise time ``t_r(T) = t_r0 (1 + k (T - T_ref))``, computed here from the transfer
  function alone: ``a_n = |H_n| / (n^2 |H_1|)``, ``psi_n = arg H_1^n / H_n`` with
  ``H_n = 1 / (1 + i n w tau)``, ``tau = t_r / ln 9``.
- At T_ref the simulated frame is the plain wobble's, bit for bit.
- A set whose wobble changes with temperature, diagnosed with the wobble in the model: the
  temperature-dependent wobble is the missing effect, and adding it reaches the noise floor.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fit_battery import make_set

from tofeval.conditions import Conditions
from tofeval.effects import REGISTRY, build_effects
from tofeval.fit.compare import compare
from tofeval.fit.diagnose import diagnose
from tofeval.sim.simulate import Simulator


def _analytic(n: int, f: float, rise_s: float) -> tuple[float, float]:
    tau = rise_s / math.log(9.0)
    h1 = 1.0 / (1.0 + 1j * 2 * math.pi * f * tau)
    hn = 1.0 / (1.0 + 1j * n * 2 * math.pi * f * tau)
    return abs(hn) / (n * n * abs(h1)), math.remainder(math.atan2(-hn.imag, hn.real)
                                                       - n * math.atan2(-h1.imag, h1.real),
                                                       2 * math.pi)


def _model(effects, params=None):
    from fit_battery import model

    return model("flood", effects, params or {}, width=16, height=12)


def test_the_harmonics_follow_the_rise_time_at_the_frame_temperature():
    assert "wobble_temperature" in REGISTRY
    cfg = _model(("wobble", "wobble_temperature"),
                 {"wobble": {"waveform": "low_pass"},
                  "wobble_temperature": {"rise_time_rel_per_c": 0.004, "t_ref_c": 25.0}})
    sim = Simulator(cfg)
    rise0 = cfg.light.rise_time_s
    assert cfg.light.drive_response == "first_order" and cfg.sensor.demodulation_rise_time_s == 0
    for temp in (25.0, 65.0, -5.0):
        ctx = sim.context(Conditions(temperature_c=temp), np.random.default_rng(0))
        terms = {h.order: h for h in sim.harmonics(ctx)}
        rise = rise0 * (1 + 0.004 * (temp - 25.0))
        for k, f in enumerate(cfg.sensor.frequencies_hz):
            for n in (3, 5):
                a, psi = terms[n].at(k)
                want_a, want_psi = _analytic(n, f, rise)
                assert a == pytest.approx(want_a, rel=1e-9)
                assert math.remainder(psi - want_psi, 2 * math.pi) == pytest.approx(0, abs=1e-9)


def test_at_the_reference_temperature_the_frame_is_the_plain_wobble():
    plain = Simulator(_model(("wobble",), {"wobble": {"waveform": "low_pass"}}))
    warm = Simulator(_model(("wobble", "wobble_temperature"),
                            {"wobble": {"waveform": "low_pass"}}))
    cond = Conditions(distance_m=0.9, temperature_c=25.0)
    a = plain.frame(cond, seed=3).raw
    b = warm.frame(cond, seed=3).raw
    np.testing.assert_array_equal(a, b)
    hot = warm.frame(cond.replace(temperature_c=60.0), seed=3).raw
    assert not np.array_equal(a, hot)
    (eff,) = build_effects(["wobble_temperature"])
    assert eff.rise_time_s(1e-9, 125.0) == pytest.approx(1e-9 * (1 + 0.003 * 100))


def test_a_wobble_that_moves_with_temperature_is_found_beside_the_wobble(tmp_path):
    params = {"wobble": {"waveform": "low_pass"},
              "wobble_temperature": {"rise_time_rel_per_c": 0.02}}
    mset = make_set(tmp_path / "s", {}, extra_effects=("wobble", "wobble_temperature"),
                    extra_params=params, n_conditions=16, repeats=2,
                    temperature_c=(10.0, 55.0))
    d = diagnose(mset, effects="noise,wobble")
    assert d.ranking[0].effect == "wobble_temperature", [
        (s.effect, s.explained_fraction) for s in d.ranking[:3]]
    assert d.verdict == "missing_effect", d.message
    after = compare(mset, effects=["noise", "wobble", "wobble_temperature"],
                    points=d.comparison.points, noise=d.comparison.noise)
    assert after.residual_rms_m < 1.05 * after.noise_floor_m
    assert after.residual_rms_m < d.residual_rms_m

"""The catalog effects added for the diagnosis: forward hooks against their closed forms, and the
signature methods (basis, groups, identifiable, Gauss-Newton refinement) against the forward."""

import numpy as np
import pandas as pd
import pytest
from fit_battery import model
from scipy.constants import c

from tofeval.conditions import Conditions
from tofeval.config import EffectsConfig
from tofeval.effects import REGISTRY, build_effects
from tofeval.effects.base import per_frequency, polynomial_columns
from tofeval.effects.fppn import Fppn
from tofeval.effects.parallax import Parallax
from tofeval.effects.wobble import Wobble
from tofeval.pipeline.phasor import demodulate
from tofeval.sim.simulate import Simulator


def _distance(cfg, effects, cond, params=None):
    """Noise-free radial distance (half path, wrapped) and amplitude per frequency."""
    cfg = cfg.model_copy(update={"effects": EffectsConfig(enabled=tuple(effects),
                                                          params=params or {})})
    sim = Simulator(cfg)
    frame = sim.frame(cond, seed=0)
    dm = demodulate(frame.raw)
    f = np.asarray(cfg.sensor.frequencies_hz)[:, None, None]
    return c * dm.phase_rad / (4 * np.pi * f), dm.amplitude, sim


def _wrapped_diff(a, b, f_hz):
    d_amb = c / (2 * np.asarray(f_hz))[:, None, None]
    x = a - b
    return x - d_amb * np.round(x / d_amb)


def test_catalog_holds_the_new_effects():
    for name in ("intensity_bias", "integration_time_offset", "fppn"):
        assert name in REGISTRY
        assert REGISTRY[name].name == name


def test_intensity_bias_is_k_log10_amplitude_at_every_frequency():
    cfg = model("flood", (), width=24, height=18)
    cond = Conditions(distance_m=0.8, integration_time_s=400e-6, reflectivity=0.6)
    d0, a0, _ = _distance(cfg, [], cond)
    k, ref = -0.02, 150.0
    d1, a1, _ = _distance(cfg, ["intensity_bias"], cond,
                          {"intensity_bias": {"bias_m_per_decade": k, "reference_dn": ref}})
    expected = k * np.log10(a0 / ref)
    # noise-free: exact up to float rounding; the amplitude itself is unchanged (a delay)
    diff = _wrapped_diff(d1, d0, cfg.sensor.frequencies_hz)
    np.testing.assert_allclose(diff, expected, atol=1e-9)
    np.testing.assert_allclose(a1, a0, rtol=1e-9)


def test_integration_time_offset_is_linear_in_t_int_and_global():
    cfg = model("flood", (), width=16, height=12)
    p = {"integration_time_offset": {"k_m_per_ms": 0.012, "t_ref_us": 500.0}}
    for t_us in (250.0, 500.0, 2000.0):
        cond = Conditions(distance_m=1.0, integration_time_s=t_us * 1e-6)
        d0, _, _ = _distance(cfg, [], cond)
        d1, _, _ = _distance(cfg, ["integration_time_offset"], cond, p)
        diff = _wrapped_diff(d1, d0, cfg.sensor.frequencies_hz)
        np.testing.assert_allclose(diff, 0.012 * (t_us - 500.0) * 1e-3, atol=1e-9)


def test_fppn_is_a_fixed_pattern_with_the_configured_sigmas():
    cfg = model("flood", (), width=64, height=48)
    p = {"fppn": {"sigma_m": 0.004, "row_sigma_m": 0.0, "col_sigma_m": 0.003, "pattern_seed": 7}}
    maps = []
    for dist, temp in ((0.7, 20.0), (1.3, 50.0)):
        cond = Conditions(distance_m=dist, temperature_c=temp, integration_time_s=500e-6)
        d0, _, _ = _distance(cfg, [], cond)
        d1, _, _ = _distance(cfg, ["fppn"], cond, p)
        maps.append(_wrapped_diff(d1, d0, cfg.sensor.frequencies_hz))
    # the same pattern at both distances and temperatures and both frequencies
    np.testing.assert_allclose(maps[0], maps[1], atol=1e-9)
    np.testing.assert_allclose(maps[0][0], maps[0][1], atol=1e-9)
    pattern = Fppn(p["fppn"]).pattern_m((48, 64))
    np.testing.assert_allclose(maps[0][0], pattern, atol=1e-9)
    # its statistics: 3072 pixel draws and 64 column draws: sigma within ~4 standard errors
    col_part = pattern.mean(axis=0)
    assert abs(np.std(pattern - col_part) / 0.004 - 1) < 4 / np.sqrt(2 * 3072) + 0.05
    assert abs(np.std(col_part) / np.sqrt(0.003**2 + 0.004**2 / 48) - 1) < 4 / np.sqrt(2 * 64)


def _points(n=2000, seed=0, n_freq=2):
    rng = np.random.default_rng(seed)
    f = np.where(rng.random(n) < 0.5, 100e6, 80e6) if n_freq == 2 else np.full(n, 100e6)
    return pd.DataFrame({
        "frequency_hz": f, "frequency_index": (f == 80e6).astype(int),
        "amplitude_dn": 10 ** rng.uniform(1.5, 3.5, n),
        "integration_time_us": rng.choice([250.0, 500.0, 1000.0], n),
        "temperature_c": rng.choice([10.0, 25.0, 40.0], n),
        "model_phase_rad": rng.uniform(0, 2 * np.pi, n),
        "phase_rad": rng.uniform(0, 2 * np.pi, n),
        "row": rng.integers(0, 10, n), "col": rng.integers(0, 12, n),
        "capture_index": rng.integers(0, 6, n), "repeat_group": rng.integers(0, 6, n),
    })


def test_per_frequency_and_polynomial_helpers():
    pts = _points()
    x = np.arange(len(pts), dtype=float)
    cols = per_frequency(pts, x)
    assert cols.shape == (len(pts), 2)
    fi = pts["frequency_index"].to_numpy()
    np.testing.assert_array_equal(cols[fi == 0, 0], x[fi == 0])
    np.testing.assert_array_equal(cols[fi == 0, 1], 0.0)
    np.testing.assert_array_equal(cols[:, 0] + cols[:, 1], x)
    p, centre, half = polynomial_columns(np.array([1.0, 2.0, 3.0, 2.0]), 5)
    assert p.shape == (4, 2)  # degree capped at distinct values - 1
    np.testing.assert_allclose(p[:, 0], [-1, 0, 1, 0])
    assert (centre, half) == (2.0, 1.0)


@pytest.mark.parametrize("name", ["intensity_bias", "integration_time_offset",
                                  "temperature_drift", "wobble", "parallax"])
def test_signatures_are_finite_and_named(name):
    pts = _points()
    pts["model_distance_m"] = 1.0
    for k in ("ray_x", "ray_y"):
        pts[k] = np.random.default_rng(1).uniform(-0.3, 0.3, len(pts))
    pts["ray_z"] = np.sqrt(1 - pts.ray_x**2 - pts.ray_y**2)
    (eff,) = build_effects([name])
    b = eff.basis(pts)
    assert b.ndim == 2 and b.shape[0] == len(pts) and np.all(np.isfinite(b))
    names = eff.parameters_from_fit(np.ones(b.shape[1]))
    assert names and all(np.isfinite(v) for v in names.values())


def test_fppn_groups_label_each_pixel_once_for_every_frequency():
    pts = _points()
    lab = Fppn().groups(pts)
    key = pts["row"] * 100 + pts["col"]
    # one label per pixel: a delay is the same metres at every frequency
    assert len(np.unique(lab)) == key.nunique()
    assert pts["frequency_index"].nunique() > 1
    assert pd.Series(lab).groupby(key.to_numpy()).nunique().max() == 1
    assert Fppn().identifiable(pts)
    one = pts.assign(repeat_group=0)
    assert not Fppn().identifiable(one)


def test_identifiability_needs_the_covariate_to_vary():
    pts = _points()
    (temp,) = build_effects(["temperature_drift"])
    assert temp.identifiable(pts)
    assert not temp.identifiable(pts.assign(temperature_c=25.0))
    (ib,) = build_effects(["intensity_bias"])
    pts["capture_distance_m"] = 1.0
    pts["scene"] = "plane"
    pts["tilt_x_deg"] = pts["tilt_y_deg"] = 0.0
    assert ib.identifiable(pts)
    # amplitude varying only WITH distance (one capture per distance) does not identify it
    per_cap = pts.groupby("capture_index").amplitude_dn.transform("median")
    dist_only = pts.assign(amplitude_dn=per_cap, capture_distance_m=pts["capture_index"] + 1.0)
    assert not ib.identifiable(dist_only)


def test_parallax_gauss_newton_pieces_match_the_exact_path():
    rng = np.random.default_rng(3)
    n = 500
    rays = rng.normal(size=(n, 3)) * [0.3, 0.3, 0] + [0, 0, 1]
    rays /= np.linalg.norm(rays, axis=1)[:, None]
    pts = pd.DataFrame({"ray_x": rays[:, 0], "ray_y": rays[:, 1], "ray_z": rays[:, 2],
                        "model_distance_m": rng.uniform(0.5, 2.0, n),
                        "emitter_x_m": 0.01, "emitter_y_m": 0.0, "emitter_z_m": 0.0})
    eff = Parallax()
    delta = np.array([0.03, -0.01, 0.0])
    x = pts["model_distance_m"].to_numpy()[:, None] * rays
    e0 = np.array([0.01, 0.0, 0.0])
    exact = 0.5 * (np.linalg.norm(x - e0 - delta, axis=1) - np.linalg.norm(x - e0, axis=1))
    np.testing.assert_allclose(eff.predict(pts, delta), exact, atol=1e-15)
    # the Jacobian is the derivative of predict (central differences, step 1e-6 m)
    jac = eff.basis_at(pts, delta)
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-6
        num = (eff.predict(pts, delta + h) - eff.predict(pts, delta - h)) / 2e-6
        np.testing.assert_allclose(jac[:, i], num, atol=1e-8)
    # the six-column starting basis is the second-order expansion about e0: third-order error
    lin = eff.basis(pts) @ np.array([*delta, delta[0] ** 2, delta[1] ** 2, delta[0] * delta[1]])
    assert np.max(np.abs(lin - exact)) < 2 * np.linalg.norm(delta) ** 3 / 0.5 ** 2


def test_wobble_basis_spans_the_square_wave_cyclic_error():
    # the error of the ideal square-wave correlation (docs/physics.md 7) versus the ideal phase
    cfg = model("flood", (), width=4, height=3)
    sensor = cfg.sensor.model_copy(update={"frequencies_hz": (50e6,)})
    cfg = cfg.model_copy(update={"sensor": sensor})
    d_amb = c / (2 * 50e6)
    dist = 1.0 + np.linspace(0, d_amb / 4, 97)[:-1]
    err, phase = [], []
    for z in dist:
        cond = Conditions(distance_m=z)
        d1, _, sim = _distance(cfg, ["wobble"], cond)
        truth = sim._truth(sim.scene_for(cond), cond).radial_m[1, 1]
        err.append(((d1[0, 1, 1] - truth + d_amb / 2) % d_amb) - d_amb / 2)
        phase.append(4 * np.pi * 50e6 * truth / c)
    err = np.array(err)
    pts = pd.DataFrame({"model_phase_rad": np.mod(phase, 2 * np.pi), "frequency_hz": 50e6,
                        "frequency_index": 0})
    b = Wobble().basis(pts)
    coef, *_ = np.linalg.lstsq(np.column_stack([np.ones(len(err)), b]), err, rcond=None)
    fit = np.column_stack([np.ones(len(err)), b]) @ coef
    assert np.ptp(err) > 0.05  # the ~68 mm anchor
    assert np.max(np.abs(err - fit)) < 0.005 * np.ptp(err)

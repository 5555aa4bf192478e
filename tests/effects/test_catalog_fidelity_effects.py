"""The catalog effects of issue 22 item 5 (warmup, tap_mismatch, temperature_amplitude, motion,
mixed_returns): each forward hook against its analytic answer, and their signatures."""

import numpy as np
import pandas as pd
import pytest
from fit_battery import model
from scipy.constants import c

from tofeval.conditions import Conditions
from tofeval.config import CameraConfig, EffectsConfig, TofConfig, dump_config
from tofeval.effects import REGISTRY, build_effects
from tofeval.effects.motion import Motion, subframe_times_s
from tofeval.effects.tap_mismatch import TapMismatch
from tofeval.effects.warmup import Warmup
from tofeval.pipeline.phasor import demodulate
from tofeval.sim.scene import Hits, Scene
from tofeval.sim.simulate import Simulator

NEW = ("warmup", "tap_mismatch", "temperature_amplitude", "motion", "mixed_returns")


def _with(cfg, effects, params=None):
    return cfg.model_copy(update={"effects": EffectsConfig(enabled=tuple(effects),
                                                           params=params or {})})


def _frame(cfg, effects, cond, params=None, scene=None):
    """Noise-free demodulation (no noise effect: the expected taps, unrounded)."""
    sim = Simulator(_with(cfg, effects, params))
    return demodulate(sim.frame(cond, seed=0, scene=scene).raw), sim


def _distance(cfg, effects, cond, params=None):
    dm, _ = _frame(cfg, effects, cond, params)
    f = np.asarray(cfg.sensor.frequencies_hz)[:, None, None]
    return c * dm.phase_rad / (4 * np.pi * f), dm.amplitude


def _wrapped(x, f_hz):
    d_amb = c / (2 * np.asarray(f_hz, dtype=float))[:, None, None]
    return x - d_amb * np.round(x / d_amb)


def _wrap_rad(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def test_catalog_dump_config_and_disabled_by_default():
    from typer.testing import CliRunner

    from tofeval.cli import main as cli

    res = CliRunner().invoke(cli.app, ["dump-config"])
    assert res.exit_code == 0, res.output
    text = res.output  # the catalog's names follow the effects' parameter tables
    assert "catalog effects" in text and dump_config(TofConfig()) in text.replace(
        text[text.index("# catalog effects"):text.index("\n", text.index("# catalog effects"))
             + 1], "")
    for name in NEW:
        assert REGISTRY[name].name == name
        assert name not in EffectsConfig().enabled
        assert name in text
        (eff,) = build_effects([name])
        assert eff.params == REGISTRY[name].Params()


# ---- warmup -------------------------------------------------------------------------------------

def test_warmup_delay_at_tau_is_one_minus_one_over_e_of_the_final():
    cfg = model("flood", (), width=16, height=12)
    f = cfg.sensor.frequencies_hz
    p = {"warmup": {"tau_s": 600.0, "rise_step_c": 15.0, "k_t_m_per_c": 0.004}}
    cond = Conditions(distance_m=1.0, integration_time_s=400e-6)
    d0, _ = _distance(cfg, [], cond)

    def drift(t_s, effects=("warmup",), params=p, temperature_c=25.0):
        d, _ = _distance(cfg, effects, cond.replace(time_since_power_on_s=t_s,
                                                    temperature_c=temperature_c), params)
        return _wrapped(d - d0, f)

    final = drift(600.0 * 60)
    np.testing.assert_allclose(final, 0.004 * 15.0, atol=1e-9)
    np.testing.assert_allclose(drift(600.0), (1 - np.exp(-1)) * final, atol=1e-9)
    np.testing.assert_allclose(drift(0.0), 0.0, atol=1e-9)
    np.testing.assert_allclose(_wrapped(_distance(cfg, ["warmup"], cond, p)[0] - d0, f), 0.0,
                               atol=1e-9)  # no time since power-on: no self-heating
    # with temperature_drift (k_T taken from it): k_T (T_amb + heating - T_ref) in all
    both = {"temperature_drift": {"k_t_m_per_c": 0.005, "t_ref_c": 25.0}}
    total = drift(300.0, ("temperature_drift", "warmup"), both, temperature_c=35.0)
    heating = 15.0 * (1 - np.exp(-0.5))
    np.testing.assert_allclose(total, 0.005 * (35.0 + heating - 25.0), atol=1e-9)


def test_warmup_recording_reuses_the_light_paths_bit_for_bit(monkeypatch):
    cfg = _with(model("flood", (), width=16, height=12), ("noise", "wobble", "warmup"))
    cond = Conditions(distance_m=0.7, integration_time_s=300e-6)
    sim = Simulator(cfg)
    sim.frame(cond.replace(time_since_power_on_s=10.0), seed=1)
    calls = []
    original = sim._signal_from_paths
    monkeypatch.setattr(sim, "_signal_from_paths", lambda *a: calls.append(1) or original(*a))
    kept = sim.frame(cond.replace(time_since_power_on_s=400.0), seed=2)
    assert calls  # the second frame came from the kept light paths
    fresh = Simulator(cfg).frame(cond.replace(time_since_power_on_s=400.0), seed=2)
    np.testing.assert_array_equal(kept.raw, fresh.raw)


def _warmup_points(tau_true=700.0, final=0.03, n=3000, seed=1):
    rng = np.random.default_rng(seed)
    f = np.where(rng.random(n) < 0.5, 100e6, 80e6)
    t = rng.choice(np.linspace(0, 3600, 25), n)
    pts = pd.DataFrame({"frequency_hz": f, "frequency_index": (f == 80e6).astype(int),
                        "time_since_power_on_s": t, "temperature_c": 25.0})
    return pts, final * (1 - np.exp(-t / tau_true))


def test_warmup_signature_fits_the_final_drift_and_tau():
    eff = Warmup({"tau_s": 600.0})
    pts, bias = _warmup_points()
    cols = eff.basis(pts)
    coef, *_ = np.linalg.lstsq(cols, bias, rcond=None)
    out = eff.parameters_from_fit(coef)
    assert out["final_drift_m"] == pytest.approx(0.03, rel=0.02)
    assert out["tau_s_f0"] == pytest.approx(700.0, rel=0.05)  # first order in dtau / tau = 1/6
    assert eff.identifiable(pts)
    assert not eff.identifiable(pts.drop(columns="time_since_power_on_s"))
    # the time varying only together with a logged temperature: the temperature drift's
    logged = pts.assign(temperature_c=20.0 + pts["time_since_power_on_s"] / 100.0)
    assert not eff.identifiable(logged)


def _diagnosed(folder, cfg, captures, **options):
    """Write ``captures`` (``(simulator, conditions, extra columns)``) as a set, diagnose it
    against a model of noise only."""
    from tofeval.fit.diagnose import diagnose
    from tofeval.sets.format import write_set
    from tofeval.sets.simulate import camera_info

    rows = [{**cond.to_row(), **extra, "capture_id": f"c{i:03d}", "frame": i % 2}
            for i, (_, cond, extra) in enumerate(captures)]
    mset = write_set(folder, camera_info(cfg), rows,
                     lambda i: captures[i][0].frame(captures[i][1], seed=i).raw)
    return mset, diagnose(mset, effects="noise", n_boot=500, **options)


def test_a_simulated_warm_up_recording_is_diagnosed_as_warmup(tmp_path):
    """Simulate -> write a set with the time since power-on column -> diagnose: frames at
    different times are different conditions, and warmup explains the drift with its
    parameters."""
    p = {"warmup": {"tau_s": 600.0, "rise_step_c": 15.0, "k_t_m_per_c": 0.002}}
    cfg = model("flood", ("noise", "warmup"), p, width=32, height=24)
    sim = Simulator(cfg)
    caps = [(sim, Conditions(distance_m=d, integration_time_s=500e-6,
                             time_since_power_on_s=float(t)), {})
            for t in np.linspace(0.0, 2400.0, 9) for d in (0.6, 0.9) for _ in range(2)]
    mset, dg = _diagnosed(tmp_path / "warm", cfg, caps)
    assert mset.repeat_groups().nunique() == 18
    assert dg.verdict == "missing_effect" and dg.top.effect == "warmup", dg.message
    assert dg.top.explained_fraction > 0.95
    assert dg.top.parameters["final_drift_m"] == pytest.approx(0.002 * 15.0, rel=0.01)
    assert dg.top.parameters["tau_s_f0"] == pytest.approx(600.0, rel=0.02)


def test_a_set_at_logged_velocities_is_diagnosed_as_motion(tmp_path):
    t_sub = 1e-3
    sims = {v: Simulator(model("flood", ("noise", "motion"), {"motion": {
        "velocity_m_per_s": v, "subframe_period_s": t_sub}}, width=32, height=24))
        for v in (-2.0, 0.0, 2.0)}
    caps = [(sim, Conditions(distance_m=float(d), integration_time_s=500e-6),
             {"velocity_m_per_s": v})
            for v, sim in sims.items() for d in np.linspace(0.45, 1.2, 7) for _ in range(2)]
    _, dg = _diagnosed(tmp_path / "moving", sims[0.0].config, caps, candidates="motion")
    assert dg.verdict == "missing_effect" and dg.top.effect == "motion", dg.message
    assert dg.top.explained_fraction > 0.95
    assert dg.top.parameters["subframe_period_s"] == pytest.approx(t_sub, rel=0.02)


# ---- tap_mismatch -------------------------------------------------------------------------------

def _gain_phase_error(phi, eps, b_over_a):
    """First order: a gain 1 + eps on the 0-degree sample."""
    return -(eps / 2) * np.sin(phi) * (b_over_a + np.cos(phi))


def test_tap_gain_mismatch_first_order_phase_and_amplitude_error():
    phi = np.linspace(0, 2 * np.pi, 73)
    a, b, eps = 100.0, 500.0, 1e-3
    s = b + a * np.cos(phi[None] - np.array([0, 0.5, 1, 1.5])[:, None] * np.pi)
    s[0] *= 1 + eps
    i, q = s[0] - s[2], s[1] - s[3]
    err = _wrap_rad(np.arctan2(q, i) - phi)
    expected = _gain_phase_error(phi, eps, b / a)
    # second order in eps B / A = 5e-3: below 2 % of the first-order amplitude
    assert np.max(np.abs(err - expected)) < 0.02 * np.max(np.abs(expected))
    d_amp = np.hypot(i, q) / 2 / a - 1
    assert np.max(np.abs(d_amp - (eps / 2) * np.cos(phi) * (b / a + np.cos(phi)))) < 1e-4 * 0.5


def test_tap_mismatch_in_the_simulator_matches_the_first_order_wobble():
    cfg = model("flood", (), width=8, height=6)
    eps = 2e-3
    p = {"tap_mismatch": {"prnu_sigma_rel": 0.0, "dsnu_sigma_dn": 0.0,
                          "tap_gain_rel": (eps, 0.0, 0.0, 0.0)}}
    worst, scale = 0.0, 0.0
    for d in np.linspace(0.3, 1.8, 9):
        cond = Conditions(distance_m=float(d), integration_time_s=300e-6, ambient_w_m2=2.0)
        ref, sim = _frame(cfg, [], cond)
        raw0 = sim.frame(cond, seed=0).raw
        got, _ = _frame(cfg, ["tap_mismatch"], cond, p)
        b_over_a = raw0.mean(axis=1) / ref.amplitude
        expected = _gain_phase_error(ref.phase_rad, eps, b_over_a)
        err = _wrap_rad(got.phase_rad - ref.phase_rad)
        worst = max(worst, float(np.max(np.abs(err - expected))))
        scale = max(scale, float(np.max(np.abs(expected))))
    assert scale > 1e-3  # a real test: B / A of a few
    assert worst < 0.03 * scale


def test_a_distance_sweep_with_tap_mismatch_is_diagnosed_as_it(tmp_path):
    """Named candidate (``default_candidate`` False): a sweep over the whole unambiguous range
    at two albedos recovers the gain imbalance (e2 + e4) - (e1 + e3)."""
    from tofeval.fit.diagnose import catalog_candidates

    assert "tap_mismatch" not in [c.name for c in catalog_candidates(["noise"])]
    p = {"tap_mismatch": {"prnu_sigma_rel": 0.0, "dsnu_sigma_dn": 0.0,
                          "tap_gain_rel": (0.01, 0.0, -0.005, 0.0)}}
    sim = Simulator(model("flood", ("tap_mismatch", "noise"), p, width=32, height=24))
    caps = [(sim, Conditions(distance_m=float(d), integration_time_s=500e-6, reflectivity=r),
             {}) for d in np.linspace(0.3, 2.2, 13) for r in (0.3, 0.9) for _ in range(2)]
    _, dg = _diagnosed(tmp_path / "taps", sim.config, caps, candidates="tap_mismatch")
    assert dg.verdict == "missing_effect" and dg.top.effect == "tap_mismatch", dg.message
    assert dg.top.explained_fraction > 0.95
    for j in (0, 1):
        assert dg.top.parameters[f"gain_imbalance_rel_f{j}"] == pytest.approx(-0.005, rel=0.05)


def test_tap_mismatch_maps_are_seeded_and_have_their_sigmas():
    p = {"prnu_sigma_rel": 0.01, "dsnu_sigma_dn": 3.0, "pattern_seed": 5}
    g1, o1 = TapMismatch(p).maps((48, 64))
    g2, o2 = TapMismatch(p).maps((48, 64))
    np.testing.assert_array_equal(g1, g2)
    np.testing.assert_array_equal(o1, o2)
    n = g1.size
    assert abs(np.std(g1) / 0.01 - 1) < 4 / np.sqrt(2 * n)
    assert abs(np.std(o1) / 3.0 - 1) < 4 / np.sqrt(2 * n)
    assert not np.array_equal(TapMismatch({**p, "pattern_seed": 6}).maps((48, 64))[0], g1)


# ---- temperature_amplitude ----------------------------------------------------------------------

def test_temperature_amplitude_ratio_between_two_temperatures():
    cfg = model("flood", (), width=16, height=12)
    k = -0.004
    p = {"temperature_amplitude": {"power_rel_per_c": k, "t_ref_c": 25.0}}
    cond = Conditions(distance_m=0.9, integration_time_s=400e-6)
    d10, a10 = _distance(cfg, ["temperature_amplitude"], cond.replace(temperature_c=10.0), p)
    d60, a60 = _distance(cfg, ["temperature_amplitude"], cond.replace(temperature_c=60.0), p)
    np.testing.assert_allclose(a60 / a10, (1 + k * 35.0) / (1 - k * 15.0), rtol=1e-9)
    np.testing.assert_allclose(d60, d10, atol=1e-9)  # the light, not its phase


def test_the_band_filter_passes_less_as_the_wavelength_drifts():
    # a 20 nm (FWHM) Gaussian filter centred on the emission at 25 degC, 0.07 nm/degC: at 85 degC
    # the emission is 4.2 nm off, tau = exp(-4 ln 2 (4.2 / 20)^2) = 0.8849; no power change
    cfg = model("flood", (), width=16, height=12)
    p = {"temperature_amplitude": {"power_rel_per_c": 0.0, "filter_fwhm_nm": 20.0,
                                   "wavelength_shift_nm_per_c": 0.07}}
    cond = Conditions(distance_m=0.9, integration_time_s=400e-6)
    _, a25 = _distance(cfg, ["temperature_amplitude"], cond.replace(temperature_c=25.0), p)
    _, a85 = _distance(cfg, ["temperature_amplitude"], cond.replace(temperature_c=85.0), p)
    np.testing.assert_allclose(a85 / a25, np.exp(-4 * np.log(2) * (4.2 / 20.0) ** 2), rtol=1e-9)
    assert np.exp(-4 * np.log(2) * (4.2 / 20.0) ** 2) == pytest.approx(0.8849, abs=1e-4)
    # a filter centred 3 nm below the emission: warming moves it further off, cooling closer
    (eff,) = build_effects(["temperature_amplitude"], {"temperature_amplitude": {
        "power_rel_per_c": 0.0, "filter_fwhm_nm": 20.0, "filter_offset_nm": 3.0}})
    assert eff.power_ratio(65.0) < 1.0 < eff.power_ratio(-5.0)


# ---- motion -------------------------------------------------------------------------------------

def _motion_bias_m(phi, v, t_sub, n_freq):
    """First order: v T_sub (4 j - 2 F + 2 + cos(2 phi_j) / 2), per frequency j."""
    j = np.arange(n_freq).reshape(-1, *([1] * (np.ndim(phi) - 1)))
    return v * t_sub * (4 * j - 2 * n_freq + 2 + 0.5 * np.cos(2 * phi))


def test_motion_first_order_against_numeric_integration_over_each_exposure():
    f = np.array([100e6, 80e6])
    v, t_sub, t_int = 1.0, 1e-3, 0.5e-3
    d_mid = np.linspace(0.3, 1.8, 41)
    times = subframe_times_s(2, t_sub)
    theta = np.arange(4) * np.pi / 2
    tau = np.linspace(-0.5, 0.5, 401) * t_int  # each sample integrates over its exposure
    phase = np.empty((2, d_mid.size))
    for jf, fj in enumerate(f):
        s = np.empty((4, d_mid.size))
        for k in range(4):
            d = d_mid[:, None] + v * (times[jf, k] + tau[None, :])
            s[k] = np.trapezoid(np.cos(4 * np.pi * fj * d / c - theta[k]), tau, axis=1)
        phase[jf] = np.arctan2(s[1] - s[3], s[0] - s[2])
    phi_mid = 4 * np.pi * f[:, None] * d_mid[None] / c
    measured = c / (4 * np.pi * f[:, None]) * _wrap_rad(phase - phi_mid)
    expected = _motion_bias_m(phi_mid, v, t_sub, 2)
    assert np.max(np.abs(measured - expected)) < 0.02 * v * t_sub


def test_motion_in_the_simulator_matches_the_first_order_error():
    cfg = model("flood", (), width=8, height=6)
    v, t_sub = -0.8, 1.2e-3
    p = {"motion": {"velocity_m_per_s": v, "subframe_period_s": t_sub}}
    f = np.asarray(cfg.sensor.frequencies_hz)
    for d in (0.45, 0.8, 1.3):
        cond = Conditions(distance_m=d, integration_time_s=300e-6)
        ref, _ = _frame(cfg, [], cond)
        got, _ = _frame(cfg, ["motion"], cond, p)
        measured = c / (4 * np.pi * f[:, None, None]) * _wrap_rad(got.phase_rad - ref.phase_rad)
        expected = _motion_bias_m(ref.phase_rad, v, t_sub, 2)
        assert np.max(np.abs(measured - expected)) < 0.02 * abs(v) * t_sub


def test_motion_with_harmonics_is_each_sample_taken_at_its_own_delay():
    """Exact (any waveform): sample k of frequency j is the static frame's sample under an
    internal delay of the path ``2 v t_jk`` (``delay_s`` lengthens every path alike)."""
    cfg = model("flood", (), width=8, height=6)
    v, t_sub = 0.7, 1e-3
    p = {"motion": {"velocity_m_per_s": v, "subframe_period_s": t_sub}}
    cond = Conditions(distance_m=0.9, integration_time_s=300e-6, ambient_w_m2=1.0)
    moving = Simulator(_with(cfg, ("wobble", "motion"), p)).frame(cond, seed=0).raw
    static = Simulator(_with(cfg, ("wobble",)))
    times = subframe_times_s(2, t_sub)
    for j in range(2):
        for k in range(4):
            raw = static.frame(cond.replace(delay_s=2 * v * times[j, k] / c), seed=0).raw
            np.testing.assert_allclose(moving[j, k], raw[j, k], rtol=1e-9, atol=1e-9)


def test_motion_signature_needs_a_logged_velocity():
    rng = np.random.default_rng(3)
    n = 4000
    fi = rng.integers(0, 2, n)
    pts = pd.DataFrame({"frequency_hz": np.where(fi == 0, 100e6, 80e6), "frequency_index": fi,
                        "model_phase_rad": rng.uniform(0, 2 * np.pi, n),
                        "velocity_m_per_s": rng.choice([0.0, 0.5, -1.0], n)})
    eff = Motion()
    t_sub = 0.9e-3
    phi, v = pts["model_phase_rad"].to_numpy(), pts["velocity_m_per_s"].to_numpy()
    bias = v * t_sub * (4 * fi - 2 * 2 + 2 + 0.5 * np.cos(2 * phi))
    coef, *_ = np.linalg.lstsq(eff.basis(pts), bias, rcond=None)
    assert eff.parameters_from_fit(coef)["subframe_period_s"] == pytest.approx(t_sub, rel=1e-9)
    assert eff.identifiable(pts)
    assert not eff.identifiable(pts.drop(columns="velocity_m_per_s"))


# ---- mixed_returns ------------------------------------------------------------------------------

class _Step(Scene):
    """A fronto-parallel half plane at z_near (x < x_edge) in front of a wall at z_far."""

    def __init__(self, z_near, z_far, x_edge):
        self.z_near, self.z_far, self.x_edge = z_near, z_far, x_edge

    def cast(self, origins, directions):
        d = np.asarray(directions, dtype=float).reshape(-1, 3)
        t_near = self.z_near / d[:, 2]
        near = t_near * d[:, 0] < self.x_edge
        t = np.where(near, t_near, self.z_far / d[:, 2])
        return Hits(t, np.tile([0.0, 0.0, -1.0], (len(t), 1)))


def test_mixed_pixel_phase_is_the_fraction_weighted_phasor_sum():
    width, height, fx = 17, 9, 400.0
    cam = CameraConfig(width_px=width, height_px=height, fx_px=fx, fy_px=fx,
                       cx_px=(width - 1) / 2, cy_px=(height - 1) / 2)
    cfg = model("flood", (), width=width, height=height).model_copy(update={"camera": cam})
    z1, z2, n, q = 0.8, 1.15, 4, 0.3
    c0, r0 = 8, 4  # the pixel on the optical axis; the edge at q of its width from its left
    x_edge = z1 * (c0 - 0.5 + q - cam.cx_px) / fx
    f_near = np.mean((np.arange(n) + 0.5) / n < q)  # sub-pixels left of the edge: 1 of 4
    cond = Conditions(distance_m=z1, integration_time_s=300e-6)
    params = {"mixed_returns": {"subsamples": n}}
    mixed, _ = _frame(cfg, ["mixed_returns"], cond, params, scene=_Step(z1, z2, x_edge))
    near, _ = _frame(cfg, [], cond)
    far, _ = _frame(cfg, [], cond.replace(distance_m=z2))

    def z(dm):
        return dm.amplitude[:, r0, c0] * np.exp(1j * dm.phase_rad[:, r0, c0])

    expected = np.angle(f_near * z(near) + (1 - f_near) * z(far))
    got = mixed.phase_rad[:, r0, c0]
    np.testing.assert_allclose(_wrap_rad(got - expected), 0.0, atol=2e-4)
    # a real mixture: far from both surfaces' phases
    assert np.all(np.abs(_wrap_rad(got - far.phase_rad[:, r0, c0])) > 0.05)
    # away from the edge the pixels are untouched
    plain, _ = _frame(cfg, [], cond, scene=_Step(z1, z2, x_edge))
    np.testing.assert_array_equal(mixed.phase_rad[:, :, :c0 - 1], plain.phase_rad[:, :, :c0 - 1])

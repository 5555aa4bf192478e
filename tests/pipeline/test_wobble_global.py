"""The compact wobble model: one table per frequency plus a phase offset per pixel (issue 8).

Physics: the simulator's wobble (``tofeval/effects/wobble.py``) is a function of the phase the
demodulator sees, the same at every pixel; FPPN (``fppn.py``) adds a fixed per-pixel delay to the
return. So the pixel measures ``phi_meas = psi + w(psi)`` with ``psi = phi_true + delta_px``, and
its error ``phi_meas - phi_true = delta_px + g(phi_meas)`` has one ``g`` for every pixel: the
compact model is exact for it, and fitting it on all pixels' sweep nodes averages the
calibration noise that a per-pixel series keeps.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.constants import c

from tofeval.calibration.bench import simulate_bench, sweep_phases, wobble_sweep_conditions
from tofeval.calibration.file import load_calibration, save_calibration
from tofeval.config import EffectsConfig, TofConfig
from tofeval.device import Device
from tofeval.errors import InputError
from tofeval.pipeline import Calibration, TemperatureModel, process_flood, wrap_phase, wrap_signed
from tofeval.pipeline.corrections import (
    GlobalWobbleTable,
    fit_global_wobble_table,
    fit_wobble_table,
)
from tofeval.sim.scene import Plane

TWO_PI = 2 * np.pi
FREQS = (100e6, 80e6)


def _wobble(psi):
    """A square-wave-like wobble of the seen phase: 4th and 8th harmonics (rad)."""
    return 0.05 * np.sin(4 * psi + 0.3) + 0.012 * np.sin(8 * psi - 1.1)


def _synthetic_sweep(shape, rng, *, steps=24, noise_rad=0.0):
    """Measured and true phases ``(F, steps, H, W)`` of pixels with offsets ``delta``."""
    h, w = shape
    delta = 0.2 * rng.standard_normal((len(FREQS), h, w))  # fixed per-pixel delays (rad)
    base = rng.uniform(0, TWO_PI, (len(FREQS), 1, h, w))  # the plane's range per pixel
    true = wrap_phase(base + TWO_PI * np.arange(steps)[None, :, None, None] / steps)
    psi = true + delta[:, None]
    meas = psi + _wobble(psi) + noise_rad * rng.standard_normal(psi.shape)
    return wrap_phase(meas), true, delta


def test_fit_recovers_the_global_table_and_offsets_exactly_without_noise():
    rng = np.random.default_rng(1)
    meas, true, delta = _synthetic_sweep((12, 16), rng)
    tab = fit_global_wobble_table(meas, true, frequencies_hz=FREQS, n_nodes=96)
    assert tab.table_rad.shape == (2, 96) and tab.offset_rad.shape == (2, 12, 16)
    # held-out phases: the model's error against the exact one, relative to the wobble's p-p
    psi = rng.uniform(0, TWO_PI, (2, 12, 16))
    phi = wrap_phase(psi + _wobble(psi))
    exact = wrap_signed(phi - (psi - delta))
    for k in range(2):
        resid = wrap_signed(tab.error_at(phi[k], k) - exact[k])
        # 96-node Catmull-Rom read of g (harmonics up to ~16 in the measured phase): < 0.3 %
        assert np.max(np.abs(resid)) < 0.003 * 0.124
    # the gauge: g has zero mean, the offsets carry the constant (delta + mean of w, ~ 0)
    assert np.all(np.abs(tab.table_rad.mean(axis=1)) < 1e-7)
    assert np.max(np.abs(wrap_signed(tab.offset_rad - delta))) < 1e-3


def test_global_read_equals_its_per_pixel_table_and_pickles():
    rng = np.random.default_rng(2)
    meas, true, _ = _synthetic_sweep((6, 7), rng)
    for interpolation in ("cubic", "linear"):
        tab = fit_global_wobble_table(
            meas, true, frequencies_hz=FREQS, n_nodes=48, interpolation=interpolation
        )
        per = tab.per_pixel()
        phase = rng.uniform(0, TWO_PI, (6, 7))
        phase[2, 3] = np.nan
        for k in range(2):
            a, b = tab.error_at(phase, k), per.error_at(phase, k)
            assert np.isnan(a[2, 3]) and np.isnan(b[2, 3])
            # float32 rounding of offset + node (|e| < 1): 1e-7 rad
            np.testing.assert_allclose(a, b, atol=2e-7, rtol=0)
            rows, cols = np.array([0, 5, 2]), np.array([6, 0, 1])
            np.testing.assert_array_equal(
                tab.error_at(phase[rows, cols], k, rows, cols), a[rows, cols]
            )
            flat = tab.error_flat(np.nan_to_num(phase).ravel(), k, slice(0, 42))
            ok = np.isfinite(phase.ravel())
            np.testing.assert_allclose(flat[ok], a.ravel()[ok], atol=1e-15, rtol=0)
            corrected = tab.correct(phase, k)
            np.testing.assert_allclose(
                wrap_signed(corrected - (phase - a))[np.isfinite(a)], 0, atol=1e-15
            )
        back = pickle.loads(pickle.dumps(tab))
        np.testing.assert_array_equal(back.table_rad, tab.table_rad)
        np.testing.assert_array_equal(back.offset_rad, tab.offset_rad)
        assert back.interpolation == interpolation and back.n_steps == tab.n_steps
        assert len(pickle.dumps(tab)) < 2 * (tab.offset_rad.nbytes + tab.table_rad.nbytes) + 2000


def test_no_signal_pixels_get_nan_offsets_and_bad_tables_are_refused():
    rng = np.random.default_rng(3)
    meas, true, _ = _synthetic_sweep((4, 5), rng)
    meas[:, :, 1, 2] = np.nan
    meas[:, :5, 0, 0] = np.nan
    tab = fit_global_wobble_table(meas, true, frequencies_hz=FREQS)
    assert np.isnan(tab.offset_rad[:, 1, 2]).all() and np.isfinite(tab.offset_rad[:, 0, 0]).all()
    # the shared table is covered by the other pixels: a pixel that misses 5 steps still has
    # a whole table (its offset needs one node), so it is not thin
    assert tab.coverage[1, 2] == 0 and tab.coverage[0, 0] == tab.n_steps
    assert not tab.thin[0, 0]
    assert np.isnan(tab.error_at(np.full((4, 5), 1.0), 0)[1, 2])
    with pytest.raises(InputError):
        GlobalWobbleTable(FREQS, np.full((2, 8), np.nan), np.zeros((2, 4, 5)))
    with pytest.raises(InputError):
        GlobalWobbleTable(FREQS, np.zeros((1, 8)), np.zeros((2, 4, 5)))


def test_offsets_near_pi_do_not_wrap_between_nodes():
    rng = np.random.default_rng(4)
    meas, true, delta = _synthetic_sweep((5, 6), rng)
    shift = np.pi - 0.01  # every pixel's offset near +-pi: errors straddle the wrap
    tab = fit_global_wobble_table(wrap_phase(meas + shift), true, frequencies_hz=FREQS)
    assert np.max(np.abs(wrap_signed(tab.offset_rad - (delta + shift)))) < 1e-3


def test_calibration_file_round_trip_and_old_files_still_load(tmp_path):
    rng = np.random.default_rng(5)
    meas, true, _ = _synthetic_sweep((6, 8), rng)
    tab = fit_global_wobble_table(meas, true, frequencies_hz=FREQS, n_nodes=32)
    cal = Calibration(temperature=TemperatureModel(0.01, 25.0), wobble=tab, meta={"who": "test"})
    back = load_calibration(save_calibration(tmp_path / "g.npz", cal))
    assert isinstance(back.wobble, GlobalWobbleTable)
    np.testing.assert_array_equal(back.wobble.table_rad, tab.table_rad)
    np.testing.assert_array_equal(back.wobble.offset_rad, tab.offset_rad)
    np.testing.assert_array_equal(back.wobble.coverage, tab.coverage)
    assert back.wobble.n_steps == 32 and back.meta == {"who": "test"}  # the table's nodes
    # a file written before the 'kind' key existed: per-pixel tables
    per = Calibration(wobble=tab.per_pixel())
    path = save_calibration(tmp_path / "p.npz", per)
    import json

    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["wobble"]["kind"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **arrays)
    old = load_calibration(tmp_path / "old.npz")
    np.testing.assert_array_equal(old.wobble.error_rad, per.wobble.error_rad)
    # a global file missing its offsets is refused with the key named
    arrays = dict(np.load(tmp_path / "g.npz"))
    del arrays["wobble_offset_rad"]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match="wobble_offset_rad"):
        load_calibration(tmp_path / "bad.npz")


def test_flood_pipeline_with_global_table_equals_its_per_pixel_table():
    from tofeval.camera import Intrinsics

    rng = np.random.default_rng(6)
    h, w = 20, 30
    meas, true, _ = _synthetic_sweep((h, w), rng)
    tab = fit_global_wobble_table(meas, true, frequencies_hz=FREQS)
    k = Intrinsics(w, h, 25.0, 25.0, (w - 1) / 2, (h - 1) / 2, (0.0,) * 5)
    phase = rng.uniform(0, TWO_PI, (2, h, w))
    raw = 500 + 200 * np.cos(phase[:, None] - np.arange(4)[None, :, None, None] * np.pi / 2)
    kw = dict(intrinsics=k, frequencies_hz=FREQS, emitter_offset_m=(0.02, 0, 0), temperature_c=30.0)
    temp = TemperatureModel(0.005, 25.0)
    a = process_flood(raw, calibration=Calibration(temperature=temp, wobble=tab), **kw)
    b = process_flood(raw, calibration=Calibration(temperature=temp, wobble=tab.per_pixel()), **kw)
    both = np.isfinite(wrap_signed(a.phase_rad - b.phase_rad))
    assert both.all()
    # float32 rounding of offset + node: 2e-7 rad, i.e. 2e-7 * c / (4 pi f) m; the phase images
    # are stored in float32 (half an ulp at 2 pi each: 2.4e-7 rad)
    f32_phase = 0.5 * float(np.spacing(np.float32(TWO_PI)))
    assert np.max(np.abs(wrap_signed(a.phase_rad - b.phase_rad))) < 2e-7 + 2 * f32_phase
    same = a.valid & b.valid
    assert same.sum() > 0.9 * same.size
    assert np.max(np.abs(a.radial_m - b.radial_m)[same]) < 2e-7 * c / (4 * np.pi * 80e6) + 1e-12


# ---------------------------------------------------------------------------------------------
# the simulator's wobble and FPPN: the compact model against the per-pixel one


@pytest.fixture(scope="module")
def simulated_sweeps():
    """Delay sweeps of a 48 x 36 flood camera with wobble, FPPN and noise at 1 m: a training
    sweep (24 steps per frequency), the same sweep without noise (its noise floor) and a
    held-out noise-free sweep at the half steps."""
    base = TofConfig()
    cam = base.camera
    s = 48 / cam.width_px
    cam = cam.model_copy(update={"width_px": 48, "height_px": 36, "fx_px": cam.fx_px * s,
                                 "fy_px": cam.fy_px * s, "cx_px": 23.5, "cy_px": 17.5})
    effects = ("noise", "wobble", "fppn", "parallax")
    params = {"fppn": {"sigma_m": 0.004, "col_sigma_m": 0.003, "row_sigma_m": 0.002}}

    def config(enabled):
        eff = EffectsConfig(enabled=enabled, params=params)
        return base.model_copy(update={"camera": cam, "effects": eff}).with_light("flood")

    noisy, clean = config(effects), config(tuple(e for e in effects if e != "noise"))
    device = Device.from_config(noisy)
    conds = wobble_sweep_conditions(noisy.sensor.frequencies_hz, distance_m=1.0)
    held = [cd.replace(delay_s=cd.delay_s + 0.5 / (24 * f))
            for cd, f in zip(conds, np.repeat(noisy.sensor.frequencies_hz, 24), strict=True)]

    def phases(cfg, cs, seed):
        return sweep_phases(simulate_bench(cfg, cs, seed=seed), device,
                            scene_for=lambda cd: Plane(cd.distance_m, 0.0, 0.0),
                            amplitude_threshold_dn=noisy.pipeline.amplitude_threshold_dn)

    train = phases(noisy, conds, 11)
    floor = phases(clean, conds, 11)
    test = phases(clean, held, 12)
    return noisy, train, floor, test


def _residual_rms_m(table, meas, true, freqs):
    """RMS over pixels and steps of ``corrected - true`` (m), per frequency."""
    out = []
    for k, f in enumerate(freqs):
        corr = np.stack([table.correct(meas[k, s].astype(np.float64), k)
                         for s in range(meas.shape[1])])
        err = wrap_signed(corr - true[k])
        out.append(float(np.sqrt(np.nanmean(err**2))) * c / (4 * np.pi * f))
    return np.array(out)


def test_compact_model_corrects_a_simulated_sweep_as_well_as_the_per_pixel_one(simulated_sweeps):
    cfg, (pm, pt), (pm0, _), (qm, qt) = simulated_sweeps
    freqs = tuple(float(f) for f in cfg.sensor.frequencies_hz)
    # the noise of one node (m): noisy minus noise-free phases of the same sweep
    noise_m = np.array([
        float(np.sqrt(np.nanmean(wrap_signed(pm[k] - pm0[k].astype(np.float64)) ** 2)))
        * c / (4 * np.pi * f) for k, f in enumerate(freqs)])  # fmt: skip
    assert np.all(noise_m > 2e-4)  # a calibration with real noise (> 0.2 mm per node)
    n_nodes = pm.shape[1]  # 48: both frequencies' sweeps give nodes to each table
    per_pixel = fit_wobble_table(pm, pt, frequencies_hz=freqs)
    compact = fit_global_wobble_table(pm, pt, frequencies_hz=freqs)
    before = _residual_rms_m(GlobalWobbleTable(freqs, np.zeros((2, 8)), np.zeros((2, 36, 48))),
                             qm, qt, freqs)  # fmt: skip
    r_pp = _residual_rms_m(per_pixel, qm, qt, freqs)
    r_gl = _residual_rms_m(compact, qm, qt, freqs)
    # held-out, noise-free sweep: what is left is the model error plus the calibration noise
    # frozen into the tables. Per pixel: a 17-term series through 48 noisy nodes keeps about
    # sqrt(17 / 48) of the node noise; compact: the offset is a 48-node mean, sqrt(1 / 48).
    # Measured (seeds 11, 12): node noise 4.1 / 5.2 mm; before 13.4 / 16.2 mm; per pixel
    # 2.75 / 3.39 mm (predicted 2.45 / 3.07); compact 0.64 / 0.79 mm (predicted 0.60 / 0.74).
    # Bounds: the predictions with the sampling spread of a 1728-pixel RMS (a few %) and the
    # per-pixel series' leverage above the average 17 / 48 (+-25 %).
    assert np.all(before > 2.5 * noise_m)  # wobble + FPPN well above the node noise
    assert np.all(r_gl < 1.2 * noise_m / np.sqrt(n_nodes))
    assert np.all(np.abs(r_pp / (noise_m * np.sqrt(17 / n_nodes)) - 1) < 0.25)
    assert np.all(r_gl < 0.35 * r_pp)


def test_spot_pipeline_with_global_table_equals_its_per_pixel_table():
    from pipeline_synth import gaussian_blobs, lattice_centres, raw_from_phase

    from tofeval.camera import Intrinsics
    from tofeval.pipeline import process_spots

    rng = np.random.default_rng(7)
    h, w = 36, 48
    meas, true, _ = _synthetic_sweep((h, w), rng)
    tab = fit_global_wobble_table(meas, true, frequencies_hz=FREQS)
    k = Intrinsics(w, h, 40.0, 40.0, (w - 1) / 2, (h - 1) / 2, (0.0,) * 5)
    img, _ = gaussian_blobs((h, w), lattice_centres((h, w), 6, 3, rng), 1.0, 300.0, radius_px=4)
    raw = raw_from_phase(rng.uniform(0, TWO_PI, (2, h, w)), img, 100.0)
    kw = dict(intrinsics=k, frequencies_hz=FREQS)
    a = process_spots(raw, calibration=Calibration(wobble=tab), **kw)
    b = process_spots(raw, calibration=Calibration(wobble=tab.per_pixel()), **kw)
    assert len(a) == len(b) > 30
    np.testing.assert_array_equal(a.row, b.row)
    # float32 rounding of offset + node in the per-pixel copy: 2e-7 rad
    assert np.max(np.abs(wrap_signed(a.phase_rad - b.phase_rad))) < 2e-7

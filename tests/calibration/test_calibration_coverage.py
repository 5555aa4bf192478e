"""Wobble coverage, thin tables, held-out figures and the temperature offset (user reports).

Tolerances: the sets are simulated with the 80 x 60 flood module of ``_CAMERA`` at 1 m, where the
single-frame noise is about 2.4 mm (the noise floor the repeats measure); a table node is
supported when sweep data lies within one paper step (2 pi / 24) of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import TINY_OPTICS, run_pooled

from tofeval import pipeline as P
from tofeval.camera import Intrinsics
from tofeval.pipeline.corrections import (
    SUPPORT_RADIUS_RAD,
    Calibration,
    WobbleTable,
    fit_wobble_table,
    node_support,
    wrap_phase,
)

TWO_PI = 2 * np.pi
_CAMERA = """seed = 3
[model]
seed = 3
[model.camera]
""" + TINY_OPTICS + """[model.light]
kind = "flood"
optical_power_w = 4.0
[model.effects]
enabled = ["noise", "wobble", "temperature_drift", "fppn"]
[model.effects.params.temperature_drift]
k_t_m_per_c = 0.005
t_ref_c = 25.0
"""
#: the paper's 24 steps of each frequency (100 and 80 MHz), merged: one full period of each
_FULL = sorted({round(k / 24 / f * 1e9, 6) for f in (100e6, 80e6) for k in range(24)})


def _cli(*args, cwd):
    r = run_pooled(*args, cwd=cwd, timeout=600)
    return r.returncode, r.stderr


def _set(tmp: Path, name: str, *, delays, temps=(25.0,), repeats=1, t_us=1000.0, dist=(1.0,)):
    toml = tmp / f"{name}.toml"
    toml.write_text(_CAMERA + f"""
[design]
kind = "factorial"
repeats = {repeats}
distance_m = {list(dist)}
temperature_c = {list(temps)}
integration_time_us = [{t_us}]
delay_ns = {list(delays)}
""")
    rc, err = _cli("simulate-set", toml, "--out", tmp / name, cwd=tmp)
    assert rc == 0, err
    return tmp / name


def _cam(tmp: Path) -> Path:
    p = tmp / "cam.toml"
    body = _CAMERA.split("[model]\nseed = 3\n")[1].replace("[model.", "[")
    p.write_text("seed = 3\n" + body)
    return p


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cov")
    return tmp, {
        "full": _set(tmp, "full", delays=_FULL, repeats=2),
        "narrow": _set(tmp, "narrow", delays=[round(0.1 * k, 1) for k in range(20)]),
        "temp": _set(tmp, "temp", delays=[0.0], temps=range(10, 71, 5), repeats=2),
        "cap": _set(tmp, "cap", delays=[0.0], temps=(45.0,), dist=(1.0,)),
    }


# ---- defect 1: coverage of the phase period --------------------------------------------------


def test_node_support_is_one_paper_step_around_the_data():
    grid = TWO_PI * np.arange(96) / 96
    data = np.array([[1.0], [1.5]])  # two measured phases of one pixel
    sup = node_support(data, 96)[:, 0]
    dist = np.minimum(np.abs(grid - 1.0), np.abs(grid - 1.5))
    np.testing.assert_array_equal(sup, dist <= SUPPORT_RADIUS_RAD)


def _sweep(n_steps, span, shape=(2, 3), noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    phi0 = rng.uniform(0, TWO_PI, shape)
    true = wrap_phase(phi0[None] + span * np.arange(n_steps)[:, None, None] / n_steps)
    meas = wrap_phase(true + 0.05 * np.sin(4 * true) + rng.normal(0, noise, true.shape))
    return meas[None], true[None]


def test_full_sweep_keeps_every_node_and_partial_sweep_leaves_the_rest_nan():
    # a full 24-step period with the simulator's noise (2.4 mm at 100 MHz = 0.01 rad): every
    # node is supported, so nothing changes for a valid calibration
    meas, true = _sweep(24, TWO_PI, noise=0.01)
    tab = fit_wobble_table(meas, true, frequencies_hz=[100e6])
    assert np.all(tab.coverage == 96) and not tab.thin.any()
    assert np.isfinite(tab.error_rad).all()
    # 20 steps over 19 % of the period: the nodes far from the data are NaN, never extrapolated
    meas, true = _sweep(20, 0.19 * TWO_PI)
    tab = fit_wobble_table(meas, true, frequencies_hz=[100e6], method="linear")
    sup = node_support(meas[0], 96)
    np.testing.assert_array_equal(np.isfinite(tab.error_rad[0]), sup)
    assert np.all(tab.coverage < 0.5 * 96) and tab.thin.all()


def test_narrow_and_missing_sweeps_are_refused(sets):
    tmp, s = sets
    for name in ("narrow", "temp"):
        for model in ("per_pixel", "global_offset"):
            rc, err = _cli("calibrate", "wobble", s[name], "--model", model, "--out",
                           tmp / f"{name}_{model}.npz", cwd=tmp)
            assert rc == 2, err
            assert err.count("\n") == 1 and str(s[name]) in err and "delay_ns" in err
            assert not (tmp / f"{name}_{model}.npz").exists()


# ---- defect 2: NaN nodes are invalid points, counted -----------------------------------------


def _nan_table(shape, lo, hi, n_nodes=48):
    grid = TWO_PI * np.arange(n_nodes) / n_nodes
    err = np.broadcast_to((0.02 * np.sin(4 * grid))[None, :, None, None],
                          (2, n_nodes, *shape)).copy()
    hole = (grid >= lo) & (grid <= hi)
    with_hole = err.copy()
    with_hole[0, hole] = np.nan
    return WobbleTable((100e6, 80e6), err), WobbleTable((100e6, 80e6), with_hole)


@pytest.mark.parametrize("light", ["flood", "spots"])
def test_kernels_turn_nan_nodes_into_invalid_points_and_leave_the_rest_bit_identical(light):
    h, w = 12, 16
    k = Intrinsics(w, h, 12.0, 12.0, (w - 1) / 2, (h - 1) / 2)
    phase = np.linspace(0, TWO_PI, h * w, endpoint=False).reshape(h, w)
    amp = 400.0
    if light == "spots":  # isolated bright pixels on a dim background, one per 4 x 4 cell
        amp = np.full((h, w), 1.0)
        amp[1::4, 1::4] = 400.0
    raw = np.stack([np.stack([500 + np.broadcast_to(amp, (h, w)) * np.cos(ph - t)
                              for t in np.arange(4) * np.pi / 2]) for ph in (phase, phase * 0.8)])
    full, holed = _nan_table((h, w), 2.0, 3.0)
    fn = P.process_flood if light == "flood" else P.process_spots
    kw = {"intrinsics": k, "frequencies_hz": (100e6, 80e6), "emitter_offset_m": (0, 0, 0)}
    a = fn(raw, calibration=Calibration(wobble=full), **kw)
    b = fn(raw, calibration=Calibration(wobble=holed), **kw)
    if light == "flood":  # the hole is in the 100 MHz table only
        in_hole = np.isnan(holed.error_at(phase, 0))
    else:
        in_hole = np.isnan(holed.error_at(phase[a.row, a.col], 0, a.row, a.col))
    assert in_hole.any() and (~in_hole & a.valid).any()
    assert not b.valid[in_hole].any()  # no data there: invalid, not corrected by a guess
    keep = ~in_hole
    np.testing.assert_array_equal(b.valid[keep], a.valid[keep])
    np.testing.assert_array_equal(b.radial_m[keep], a.radial_m[keep])  # bit-identical


def test_process_counts_points_dropped_for_missing_table(tmp_path):
    from tofeval.calibration.file import save_calibration
    from tofeval.io import save_raw

    h, w = 18, 24
    phase = np.linspace(0, TWO_PI, h * w, endpoint=False).reshape(h, w)
    raw = np.stack([np.stack([500 + 400 * np.cos(ph - t) for t in np.arange(4) * np.pi / 2])
                    for ph in (phase, phase * 0.8)])
    save_raw(tmp_path / "f.npz", raw, frequencies_hz=[100e6, 80e6],
             meta={"illumination": "flood", "emitter_offset_m": [0.0, 0.0, 0.0]})
    _, holed = _nan_table((h, w), 2.0, 3.0)
    save_calibration(tmp_path / "cal.npz", Calibration(wobble=holed))
    rc, err = _cli("process", "f.npz", "-c", _cam(tmp_path), "--calibration", "cal.npz",
                   "--out", "p.ply", "--summary", "s.json", cwd=tmp_path)
    assert rc == 0, err
    info = json.loads((tmp_path / "s.json").read_text())
    expected = int(np.isnan(holed.error_at(phase, 0)).sum())
    assert info["n_invalid_no_wobble_data"] == expected > 0
    assert f"{expected} dropped where the wobble table has no data" in err


# ---- defect 3: held-out figure and noise floor; temperature before/after ---------------------


def test_calibrate_wobble_prints_held_out_and_noise_floor(sets):
    tmp, s = sets
    rc, err = _cli("calibrate", "wobble", s["full"], "--model", "global_offset", "--out",
                   tmp / "wob.npz", cwd=tmp)
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "MHz" in ln]
    assert len(lines) == 2
    for ln in lines:
        held = float(ln.split("held-out rms ")[1].split(" mm")[0])
        noise = float(ln.split("noise floor ")[1].split(" mm")[0])
        # a held-out capture carries its own noise: its RMS cannot be below the noise floor
        # (0.8: the floor's own sampling error with ~400 pixels x 43 pairs is ~1 %, the
        # held-out frames differ in their amplitude across the delays)
        assert held >= 0.8 * noise and 0.5 < noise < 10
    assert "thin tables: 0 pixels" in err


# ---- defect 4: temperature without a wobble table keeps the offset ---------------------------


def test_temperature_without_wobble_table_corrects_the_capture(sets):
    tmp, s = sets
    rc, err = _cli("calibrate", "temperature", s["temp"], "--out", tmp / "t.npz", cwd=tmp)
    assert rc == 0, err
    assert "before" in err and "after" in err and "warning: no wobble table" in err
    rc, err2 = _cli("process", s["cap"] / "frames" / "f00000.npz", "-c", _cam(tmp),
                    "--calibration", tmp / "t.npz", "--temperature", "45", "--out",
                    tmp / "c.ply", "--overwrite", cwd=tmp)
    assert rc == 0, err2
    import open3d as o3d

    z = np.asarray(o3d.io.read_point_cloud(str(tmp / "c.ply")).points)[:, 2]
    # before the fix +67 mm (the intercept was dropped); what is left is the wobble, which
    # no wobble table corrects (p-p ~ 40 mm, so its mean over the image is well under 15 mm)
    assert abs(np.mean(z) - 1.0) < 0.015


# ---- defect 5: the temperature options of process --------------------------------------------


def test_process_temperature_errors_name_the_file_and_option(sets, tmp_path):
    tmp, s = sets
    if not (tmp / "t.npz").exists():
        assert _cli("calibrate", "temperature", s["temp"], "--out", tmp / "t.npz", cwd=tmp)[0] == 0
    frame = s["cap"] / "frames" / "f00000.npz"
    rc, err = _cli("process", frame, "-c", _cam(tmp), "--calibration", tmp / "t.npz",
                   "--out", tmp_path / "x.ply", cwd=tmp)
    assert rc == 2 and "--temperature" in err and str(tmp / "t.npz") in err
    rc, err = _cli("process", frame, "-c", _cam(tmp), "--calibration", tmp / "t.npz",
                   "--temperature", "nan", "--out", tmp_path / "x.ply", cwd=tmp)
    assert rc == 2 and "--temperature" in err and "not a finite number" in err

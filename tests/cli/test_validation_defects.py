"""Reviewer's defects of bad input: pickling InputError, non-finite numbers, temperatures,
outputs written before every option was checked, numeric options, and messages.

Each test pins one defect: it failed before the fix and passes after it.
"""

import math
import multiprocessing as mp
import os
import pickle
import re
import stat
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import TINY_OPTICS, run

from tofeval.cli import main as cli
from tofeval.conditions import Conditions
from tofeval.config import TofConfig, load_config
from tofeval.errors import InputError
from tofeval.runner.experiment import load_experiment

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "experiments" / "paper_fig11.toml"

MODEL = """
[camera]
""" + TINY_OPTICS + """[light]
kind = "flood"
optical_power_w = 4.0
[light.spots]
rows = 4
cols = 5
pitch_x_deg = 12.0
pitch_y_deg = 12.0
divergence_deg = 2.0
"""


def one_line_error(result, *needles):
    code, _, err = result
    assert code == 2, err
    assert "Traceback" not in err and "Warning" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """A small flood frame, a small spot frame and the camera model (24 x 18 px)."""
    d = tmp_path_factory.mktemp("frames")
    (d / "cam.toml").write_text(MODEL)
    for light in ("flood", "spots"):
        code = _main("simulate", "-c", d / "cam.toml", "--light", light, "--distance", "0.8",
                     "-o", d / f"{light}.npz")
        assert code == 0
    return d


def _main(*args) -> int:
    old = sys.argv
    sys.argv = ["tofeval", *map(str, args)]
    try:
        cli.main()
    except SystemExit as e:
        return e.code
    finally:
        sys.argv = old
    return 0


# ---- 1. InputError across processes; non-finite numbers in an experiment ----------------------


def test_input_error_survives_pickle():
    e = InputError("e.toml", "sweep.temperature_c", "must be finite")
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is InputError
    assert (back.source, back.field, back.message) == ("e.toml", "sweep.temperature_c",
                                                       "must be finite")
    assert str(back) == str(e) == "e.toml: sweep.temperature_c: must be finite"
    none = pickle.loads(pickle.dumps(InputError("--x", None, "bad")))
    assert none.field is None and str(none) == "--x: bad"


def _raise_input_error(shared, params, seed):
    raise InputError(params["file"], "sweep.temperature_c", "must be finite")


def test_input_error_crosses_a_real_process_pool():
    # a worker's bad-input error reaches the parent as itself, not as a broken pool
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        fut = pool.submit(Conditions, temperature_c=-400.0)
        with pytest.raises(InputError) as e:
            fut.result(timeout=120)
    assert e.value.field == "temperature_c" and "absolute zero" in e.value.message


def test_input_error_crosses_the_runners_process_executor():
    from tofeval.runner.executors import ProcessExecutor
    from tofeval.runner.run import task_seed

    ex = ProcessExecutor(2)
    try:
        with pytest.raises(InputError) as e:
            ex.map(_raise_input_error, None, [{"file": "e.toml"}], [task_seed(0, "s", 0)])
    finally:
        ex.close()
    assert str(e.value) == "e.toml: sweep.temperature_c: must be finite"


def _paper(tmp_path, old, new, name="e.toml"):
    text = PAPER.read_text()
    assert text.count(old) == 1, old
    p = tmp_path / name
    p.write_text(text.replace(old, new))
    return p


@pytest.mark.parametrize("executor", ["local", "serial"])
def test_run_refuses_nan_sweep_temperature_up_front(tmp_path, monkeypatch, capsys, executor):
    cfg = _paper(tmp_path, "temperature_c = 40.0 ", "temperature_c = nan ")
    out = tmp_path / "runs"
    line = one_line_error(run(monkeypatch, capsys, "run", cfg.name, "--out", out, "-q", "-x",
                              executor, cwd=tmp_path),
                          "e.toml: sweep.temperature_c: must be finite")
    assert line.startswith("tofeval: error: e.toml:")
    assert not out.exists()


@pytest.mark.parametrize(("old", "new", "field"), [
    ("distance_start_m = 0.2 ", "distance_start_m = inf ", "sweep.distance_start_m"),
    ("start_c = 10.0 ", "start_c = nan ", "calibration.temperature.start_c"),
    ("accuracy_threshold_m = 0.005", "accuracy_threshold_m = inf", "analysis.accuracy_threshold_m"),
    ("range_ratio = 2.0 ", "range_ratio = nan ", "reference.range_ratio"),
    ("optical_power_w = 1.32 ", "optical_power_w = inf ", "model.light.optical_power_w"),
    ("fx_px = 228.7 ", "fx_px = -inf ", "model.camera.fx_px"),
    ("distortion = [0.0, 0.0, 0.0, 0.0, 0.0]", "distortion = [0.0, nan, 0.0, 0.0, 0.0]",
     "model.camera.distortion"),
    ("k_t_m_per_c = 0.005 ", "k_t_m_per_c = nan ",
     "model.effects.params.temperature_drift.k_t_m_per_c"),
    ("amplitude_threshold_dn = 20.0 ", "amplitude_threshold_dn = inf ",
     "model.pipeline.amplitude_threshold_dn"),
])
def test_every_number_of_an_experiment_must_be_finite(tmp_path, old, new, field):
    cfg = _paper(tmp_path, old, new)
    with pytest.raises(InputError) as e:
        load_experiment(cfg)
    assert (e.value.source, e.value.field) == (str(cfg), field), str(e.value)
    assert "must be finite" in e.value.message


def test_a_non_finite_number_in_a_model_base_file_names_that_file(tmp_path):
    base = tmp_path / "module.toml"
    base.write_text("[light]\noptical_power_w = inf\n")
    exp = tmp_path / "e.toml"
    exp.write_text('[experiment]\nname = "x"\nkind = "paper_fig11"\n[model]\nbase = '
                   '"module.toml"\n')
    with pytest.raises(InputError) as e:
        load_experiment(exp)
    assert (e.value.source, e.value.field) == (str(base), "light.optical_power_w")


@pytest.mark.parametrize("name", ["multipath.toml", "fusion_rotation.toml"])
def test_study_kinds_refuse_non_finite_numbers_too(tmp_path, name):
    text = (ROOT / "experiments" / name).read_text()
    p = tmp_path / name
    new, n = re.subn(r"(?m)^optical_power_w = [0-9.eE+-]+", "optical_power_w = nan", text,
                     count=1)
    assert n == 1
    p.write_text(new)
    with pytest.raises(InputError) as e:
        load_experiment(p)
    assert e.value.field == "model.light.optical_power_w" and "finite" in e.value.message


# ---- 2. inf in a camera model ------------------------------------------------------------------


def _float_leaves(d, path=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _float_leaves(v, (*path, k))
        elif isinstance(v, float):
            yield (*path, k)


FLOAT_FIELDS = sorted(_float_leaves(TofConfig().model_dump(mode="json")))


def _set(d, path, value):
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_every_float_of_the_camera_model_must_be_finite(tmp_path, value):
    import tomli_w

    assert len(FLOAT_FIELDS) > 30
    for path in FLOAT_FIELDS:
        data = TofConfig().model_dump(mode="json", exclude_none=True)
        _set(data, path, value)
        p = tmp_path / "m.toml"
        p.write_text(tomli_w.dumps(data))
        with pytest.raises(InputError) as e:
            load_config(p)
        assert (e.value.source, e.value.field) == (str(p), ".".join(path)), str(e.value)
        assert "finite" in e.value.message


def test_camera_model_built_in_python_refuses_inf():
    from pydantic import ValidationError

    from tofeval.config import CameraConfig, LightConfig

    with pytest.raises(ValidationError, match="finite"):
        LightConfig(optical_power_w=math.inf)
    with pytest.raises(ValidationError, match="finite"):
        CameraConfig(cx_px=math.inf)


def test_simulate_refuses_inf_optical_power_and_writes_nothing(tmp_path, monkeypatch, capsys):
    (tmp_path / "m.toml").write_text(MODEL.replace("optical_power_w = 4.0",
                                                   "optical_power_w = inf"))
    one_line_error(run(monkeypatch, capsys, "simulate", "--config", "m.toml", "--out", "o.npz",
                       cwd=tmp_path), "m.toml: light.optical_power_w: must be finite")
    assert not (tmp_path / "o.npz").exists()


# ---- 3. temperatures -------------------------------------------------------------------------


@pytest.mark.parametrize(("value", "words"), [
    ("-400", "below absolute zero (-273.15 degC)"), ("1e6", "above 200 degC"),
    ("-273.16", "absolute zero"), ("nan", "finite"), ("inf", "finite"),
])
def test_simulate_refuses_impossible_temperatures(tmp_path, monkeypatch, capsys, frames, value,
                                                  words):
    one_line_error(run(monkeypatch, capsys, "simulate", "-c", frames / "cam.toml",
                       "--temperature", value, "--out", "s.npz", cwd=tmp_path),
                   "--temperature:", words)
    assert not (tmp_path / "s.npz").exists()


def test_process_refuses_impossible_temperature(tmp_path, monkeypatch, capsys, frames):
    one_line_error(run(monkeypatch, capsys, "process", frames / "flood.npz", "-c",
                       frames / "cam.toml", "--temperature", "-400", "--out", "r.ply",
                       cwd=tmp_path), "--temperature:", "absolute zero")
    assert not (tmp_path / "r.ply").exists()


def test_process_refuses_a_frame_recorded_below_absolute_zero(tmp_path, monkeypatch, capsys,
                                                               frames):
    import json

    with np.load(frames / "flood.npz") as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"][()]))
    meta["conditions"]["temperature_c"] = -300.0
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "cold.npz", **arrays)
    one_line_error(run(monkeypatch, capsys, "process", "cold.npz", "-c", frames / "cam.toml",
                       "--out", "r.ply", cwd=tmp_path),
                   "cold.npz: conditions.temperature_c", "absolute zero", "--temperature")
    assert not (tmp_path / "r.ply").exists()


@pytest.mark.parametrize(("old", "new", "field"), [
    ("temperature_c = 40.0 ", "temperature_c = -300.0 ", "sweep.temperature_c"),
    ("temperature_c = 40.0 ", "temperature_c = 1000.0 ", "sweep.temperature_c"),
    ("start_c = 10.0 ", "start_c = -274 ", "calibration.temperature.start_c"),
    ("stop_c = 70.0 ", "stop_c = 300.0 ", "calibration.temperature.stop_c"),
    ("t_ref_c = 25.0 ", "t_ref_c = -280.0 ", "model.effects.params.temperature_drift.t_ref_c"),
])
def test_experiment_temperatures_must_be_physical(tmp_path, old, new, field):
    cfg = _paper(tmp_path, old, new)
    with pytest.raises(InputError) as e:
        load_experiment(cfg)
    assert (e.value.source, e.value.field) == (str(cfg), field), str(e.value)
    assert "-273.15 degC" in e.value.message or "200 degC" in e.value.message


def test_temperature_limits_in_python():
    from pydantic import ValidationError

    from tofeval.runner.experiment import SweepConfig

    assert Conditions(temperature_c=-273.15).temperature_c == -273.15
    assert Conditions(temperature_c=200.0).temperature_c == 200.0
    for t in (-273.2, 200.1, math.nan):
        with pytest.raises(InputError) as e:
            Conditions(temperature_c=t)
        assert e.value.field == "temperature_c"
    with pytest.raises(ValidationError, match="absolute zero"):
        SweepConfig(temperature_c=-300.0)
    # a rate per degC and a step are no absolute temperatures: negative rates stay allowed
    cfg = TofConfig.model_validate(
        {"effects": {"params": {"temperature_drift": {"k_t_m_per_c": -0.004}}}})
    assert cfg.effects.params["temperature_drift"]["k_t_m_per_c"] == -0.004


def test_dump_config_refuses_cold_drift_reference(tmp_path, monkeypatch, capsys):
    (tmp_path / "m.toml").write_text(MODEL + "[effects.params.temperature_drift]\n"
                                     "t_ref_c = -500.0\n")
    one_line_error(run(monkeypatch, capsys, "dump-config", "-c", "m.toml", cwd=tmp_path),
                   "m.toml: effects.params.temperature_drift.t_ref_c", "absolute zero")


# ---- 4. process checks every option before writing anything -----------------------------------


def test_process_depth_png_of_a_spot_frame_writes_nothing(tmp_path, monkeypatch, capsys, frames):
    one_line_error(run(monkeypatch, capsys, "process", frames / "spots.npz", "-c",
                       frames / "cam.toml", "--out", "q7.ply", "--depth-png", "z7.png",
                       "--summary", "q7.json", cwd=tmp_path), "--depth-png", "flood")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("args", "needle"), [
    (["--out", "a.txt"], ".ply or .pcd"),
    (["--out", "a.ply", "--depth-png", "d.jpg"], ".png"),
    (["--out", "a.ply", "--summary", "a.ply"], "--out file too"),
    (["--out", "a.ply", "--depth-png", "d.png", "--summary", "d.json"], "intrinsics"),
])
def test_process_bad_outputs_are_refused_before_any_work(tmp_path, monkeypatch, capsys, frames,
                                                         args, needle):
    one_line_error(run(monkeypatch, capsys, "process", frames / "flood.npz", "-c",
                       frames / "cam.toml", *args, cwd=tmp_path), needle)
    assert list(tmp_path.iterdir()) == []


def test_process_existing_summary_refused_before_the_cloud_is_written(tmp_path, monkeypatch,
                                                                      capsys, frames):
    (tmp_path / "s.json").write_text("{}")
    one_line_error(run(monkeypatch, capsys, "process", frames / "flood.npz", "-c",
                       frames / "cam.toml", "--out", "c.ply", "--summary", "s.json",
                       cwd=tmp_path), "s.json", "exists already")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


def test_process_flood_writes_all_outputs(tmp_path, monkeypatch, capsys, frames):
    code, _, err = run(monkeypatch, capsys, "process", frames / "flood.npz", "-c",
                       frames / "cam.toml", "--out", "c.ply", "--depth-png", "d.png",
                       "--summary", "s.json", cwd=tmp_path)
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply", "d.json", "d.png", "s.json"]


# ---- 5. numeric options of compare, diagnose, calibrate ---------------------------------------


@pytest.mark.parametrize(("args", "needle"), [
    (["diagnose", "SET", "--effects", "noise", "--max-points", "-5", "--json", "x.json"],
     "--max-points: must be >= 0"),
    (["compare", "SET", "--effects", "noise", "--max-points", "-1"], "--max-points: must be >= 0"),
    (["compare", "SET", "--effects", "noise", "--max-rows", "-1"], "--max-rows: must be >= 0"),
    (["diagnose", "SET", "--max-rows", "-7", "--json", "x.json"], "--max-rows: must be >= 0"),
    (["diagnose", "SET", "--seed", "-3"], "--seed: must be >= 0"),
    (["calibrate", "wobble", "--harmonics", "-1", "--out", "w.npz"], "--harmonics: must be >= 1"),
    (["calibrate", "wobble", "--harmonics", "0", "--out", "w.npz"], "--harmonics: must be >= 1"),
    (["calibrate", "wobble", "--harmonics", "12", "--out", "w.npz"],
     "--harmonics: must be <= 11"),
    (["simulate", "--seed", "-1", "--out", "s.npz"], "--seed: must be >= 0"),
    (["demo", "--frames", "0", "--out", "res"], "--frames: must be >= 1"),
    (["demo", "--distance", "inf", "--out", "res"], "--distance: must be a positive"),
])
def test_numeric_options_are_checked(tmp_path, monkeypatch, capsys, args, needle):
    (tmp_path / "SET").mkdir()
    one_line_error(run(monkeypatch, capsys, *args, cwd=tmp_path), needle)
    assert [p.name for p in tmp_path.iterdir()] == ["SET"]


# ---- 6. messages -------------------------------------------------------------------------------


def test_unknown_kind_lists_every_kind_the_runner_runs(tmp_path, monkeypatch, capsys):
    from tofeval.runner.run import study_module

    cfg = _paper(tmp_path, 'kind = "paper_fig11"', 'kind = "paper_fig12"')
    line = one_line_error(run(monkeypatch, capsys, "run", cfg, "--out", tmp_path / "r"),
                          "experiment.kind", "'paper_fig12'")
    for kind in ("paper_fig11", "mechanism", "multipath", "fusion_rotation"):
        assert repr(kind) in line
        assert callable(study_module(kind).run)


@pytest.mark.parametrize("name", ["multipath", "fusion_rotation"])
def test_study_headers_say_tofeval_run_runs_them(name):
    text = (ROOT / "experiments" / f"{name}.toml").read_text()
    head = text.split("[experiment]")[0]
    assert f"tofeval run experiments/{name}.toml" in head
    assert "once the runner" not in head
    assert load_experiment(ROOT / "experiments" / f"{name}.toml").experiment.kind == name


def test_raw_frame_given_as_calibration_says_so(tmp_path, monkeypatch, capsys, frames):
    line = one_line_error(run(monkeypatch, capsys, "process", frames / "spots.npz", "-c",
                              frames / "cam.toml", "--calibration", frames / "flood.npz",
                              "--out", "r.ply", cwd=tmp_path), "flood.npz", "raw frame",
                          "not a calibration file")
    assert "format: missing" not in line
    assert not (tmp_path / "r.ply").exists()


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_demo_folder_has_the_umask_mode(tmp_path, monkeypatch, capsys, frames, umask):
    from tofeval.io import dir_mode

    old = os.umask(umask)
    try:
        code, _, err = run(monkeypatch, capsys, "demo", "-c", frames / "cam.toml", "--frames",
                           "2", "--out", tmp_path / "res")
        expected = dir_mode()
    finally:
        os.umask(old)
    assert code == 0, err
    (folder,) = (tmp_path / "res" / "demo").iterdir()
    assert stat.S_IMODE(folder.stat().st_mode) == expected == 0o777 & ~umask

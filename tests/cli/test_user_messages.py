"""User-facing messages and files of the command line: help text, refusals, file modes.

Each test here pins a reported defect: square brackets in --help, "overwrite=True" in CLI
messages, 0600 output files, numpy's pickle hint for a non-.npz calibration, NaN in a
simulate-set config caught late, a misleading message for an unknown effect class, output paths
checked only after the fit.
"""

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import TINY_OPTICS, run
from typer.testing import CliRunner

from tofeval.cli import main as cli
from tofeval.errors import InputError

MODEL = """
[camera]
""" + TINY_OPTICS + """[light]
kind = "flood"
optical_power_w = 4.0
"""

SET = """
seed = 1
[model.camera]
width_px = 12
height_px = 9
fx_px = 8.6
fy_px = 8.6
cx_px = 5.5
cy_px = 4.0
[model.light]
kind = "flood"
optical_power_w = 4.0
[design]
kind = "factorial"
repeats = 2
distance_m = [0.8]
"""


def one_line_error(result, *needles):
    code, _, err = result
    assert code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# ---- 1. square brackets in --help -----------------------------------------------------------


@pytest.mark.parametrize(("command", "needles"), [
    (["simulate-set"], ["[design]", "[model]"]),
    (["run"], ["[experiment] seed"]),
    (["compare"], ["[effects] enabled/params", "[pipeline] options"]),
    (["diagnose"], ["[effects]", "[pipeline]"]),
])
def test_help_keeps_square_brackets(command, needles):
    res = CliRunner().invoke(cli.app, [*command, "--help"], terminal_width=200)
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    for n in needles:
        assert n in text, res.output
    assert "--help" in text and "Usage:" in text


# ---- 2. overwrite messages name the option --------------------------------------------------


def test_library_overwrite_messages_name_the_cli_option(tmp_path):
    from tofeval.calibration.file import save_calibration
    from tofeval.pipeline.corrections import Calibration, TemperatureModel
    from tofeval.sets.format import write_set
    from tofeval.sets.simulate import camera_info, load_set_config

    cal = tmp_path / "cal.npz"
    save_calibration(cal, Calibration(temperature=TemperatureModel(0.001, 25.0)))
    with pytest.raises(InputError, match="--overwrite") as e:
        save_calibration(cal, Calibration(temperature=TemperatureModel(0.001, 25.0)))
    assert "overwrite=True" in str(e.value)  # the library's meaning kept
    (tmp_path / "set.toml").write_text(SET)
    info = camera_info(load_set_config(tmp_path / "set.toml").model)
    rows = [{"capture_id": "c0", "scene": "plane", "distance_m": 1.0}]
    frame = np.zeros(info.frame_shape, np.float32)
    write_set(tmp_path / "s", info, rows, [frame])
    with pytest.raises(InputError, match="--overwrite"):
        write_set(tmp_path / "s", info, rows, [frame])


def test_simulate_set_refuses_existing_folder_with_the_cli_option(tmp_path, monkeypatch, capsys):
    (tmp_path / "set.toml").write_text(SET)
    out = tmp_path / "s"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    line = one_line_error(run(monkeypatch, capsys, "simulate-set", tmp_path / "set.toml",
                              "--out", out), str(out), "--overwrite")
    assert "overwrite=True" not in line
    assert (out / "keep.txt").read_text() == "mine"


# ---- 3. output files and folders follow the umask -------------------------------------------


def test_process_outputs_follow_the_umask(tmp_path, monkeypatch, capsys, umask_022):
    model = tmp_path / "model.toml"
    model.write_text(MODEL)
    frame = tmp_path / "frame.npz"
    assert run(monkeypatch, capsys, "simulate", "--config", model, "--out", frame)[0] == 0
    assert run(monkeypatch, capsys, "process", frame, "--config", model, "--out",
               tmp_path / "c.ply", "--depth-png", tmp_path / "d.png", "--summary",
               tmp_path / "s.json")[0] == 0
    for name in ("frame.npz", "c.ply", "d.png", "d.json", "s.json"):
        assert mode(tmp_path / name) == 0o644, name


def test_calibration_set_and_fused_cloud_follow_the_umask(tmp_path, umask_022):
    from fusion.io import write_ply
    from tofeval.calibration.file import save_calibration
    from tofeval.pipeline.corrections import Calibration, TemperatureModel
    from tofeval.sets.simulate import load_set_config, simulate_set

    save_calibration(tmp_path / "cal.npz", Calibration(temperature=TemperatureModel(1e-3, 25.0)))
    assert mode(tmp_path / "cal.npz") == 0o644
    write_ply(tmp_path / "f.ply", np.random.default_rng(0).normal(size=(50, 3)))
    assert mode(tmp_path / "f.ply") == 0o644
    (tmp_path / "set.toml").write_text(SET)
    simulate_set(load_set_config(tmp_path / "set.toml"), tmp_path / "s")
    assert mode(tmp_path / "s") == 0o755
    assert mode(tmp_path / "s" / "frames") == 0o755
    for f in ("camera.json", "captures.csv", "frames/f00000.npz"):
        assert mode(tmp_path / "s" / f) == 0o644, f


def test_calibration_follows_another_umask(tmp_path):
    from tofeval.calibration.file import save_calibration
    from tofeval.pipeline.corrections import Calibration, TemperatureModel

    old = os.umask(0o002)
    try:
        save_calibration(tmp_path / "cal.npz", Calibration(temperature=TemperatureModel(0.0, 25)))
    finally:
        os.umask(old)
    assert mode(tmp_path / "cal.npz") == 0o664


# ---- 4. a non-.npz calibration --------------------------------------------------------------


def test_non_npz_calibration_says_so_plainly(tmp_path, monkeypatch, capsys):
    from tofeval.calibration.file import load_calibration

    toml = tmp_path / "some.toml"
    toml.write_text("[camera]\nwidth_px = 3\n")
    with pytest.raises(InputError) as e:
        load_calibration(toml)
    assert str(e.value) == f"{toml}: not a calibration file: it is not an .npz archive (no zip " \
        "header)"
    model = tmp_path / "model.toml"
    model.write_text(MODEL)
    frame = tmp_path / "frame.npz"
    assert run(monkeypatch, capsys, "simulate", "--config", model, "--out", frame)[0] == 0
    line = one_line_error(run(monkeypatch, capsys, "process", frame, "--config", model,
                              "--out", tmp_path / "c.ply", "--calibration", toml),
                          str(toml), "not an .npz archive")
    assert "pickle" not in line
    assert not (tmp_path / "c.ply").exists()


def test_pickled_member_is_named_plainly(tmp_path):
    import io
    import zipfile

    from tofeval.calibration.file import load_calibration
    from tofeval.io import load_raw

    p = tmp_path / "obj.npz"
    with zipfile.ZipFile(p, "w") as zf:
        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        zf.writestr("format.npy", buf.getvalue())
        zf.writestr("raw.npy", buf.getvalue())
    for load in (load_calibration, load_raw):
        with pytest.raises(InputError, match="pickled") as e:
            load(p)
        assert "allow_pickle" not in str(e.value) and "unsafely" not in str(e.value)
        assert str(e.value).count(str(p)) == 1


# ---- 5. NaN in a simulate-set config --------------------------------------------------------


def test_nan_in_design_is_refused_when_the_config_is_read(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "set.toml"
    cfg.write_text(SET.replace("distance_m = [0.8]", "distance_m = [0.8]\ndelay_ns = [nan]"))
    out = tmp_path / "s"
    one_line_error(run(monkeypatch, capsys, "simulate-set", cfg, "--out", out),
                   str(cfg), "design.delay_ns", "finite")
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["set.toml"]  # no temporary left either


@pytest.mark.parametrize(("edit", "field"), [
    (("distance_m = [0.8]", "distance_m = [0.8, inf]"), "design.distance_m"),
    (("distance_m = [0.8]", "distance_m = [0.8]\ntemperature_c = [-inf]"), "design.temperature_c"),
    (("distance_m = [0.8]", "distance_m = [0.8]\nreflectivity = [nan]"), "design.reflectivity"),
    (("cx_px = 5.5", "cx_px = nan"), "model.camera.cx_px"),
    (("optical_power_w = 4.0", "optical_power_w = inf"), "model.light.optical_power_w"),
    (("seed = 1", "seed = 1\ndeclared_emitter_offset_m = [0.0, nan, 0.0]"),
     "declared_emitter_offset_m"),
    (("[design]", "[model.effects]\nenabled = ['temperature_drift']\n"
      "[model.effects.params.temperature_drift]\nk_t_m_per_c = nan\n[design]"),
     "model.effects.params.temperature_drift.k_t_m_per_c"),
    (('kind = "factorial"', 'kind = "list"\ncaptures = [{delay_ns = nan}]'),
     "design.captures[0].delay_ns"),
])
def test_non_finite_numbers_of_a_set_config_are_refused(tmp_path, edit, field):
    from tofeval.sets.simulate import load_set_config

    cfg = tmp_path / "set.toml"
    text = SET.replace(*edit)
    assert text != SET
    cfg.write_text(text)
    with pytest.raises(InputError) as e:
        load_set_config(cfg)
    assert e.value.source == str(cfg) and e.value.field == field, str(e.value)


def test_finite_set_config_and_mesh_nan_distance_are_accepted(tmp_path):
    from tofeval.sets.simulate import load_set_config

    cfg = tmp_path / "set.toml"
    cfg.write_text(SET.replace('kind = "factorial"', 'kind = "list"')
                   + '[[design.captures]]\nscene = "room.ply"\ndistance_m = nan\n')
    assert load_set_config(cfg).design.kind == "list"


# ---- 6. unknown or malformed user effect ----------------------------------------------------


def test_unknown_class_of_a_user_module(tmp_path, monkeypatch, capsys):
    pkg = tmp_path / "h2lab"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "amp.py").write_text("class Other:\n    pass\n")
    line = one_line_error(run(monkeypatch, capsys, "compare", tmp_path / "noset", "--effects",
                              "noise,h2lab.amp:Nope", cwd=tmp_path),
                          "h2lab.amp:Nope", "has no class 'Nope'")
    assert "subclass" not in line
    assert line.startswith("tofeval: error: --effects: ")  # the option as typed, no ".enabled"
    one_line_error(run(monkeypatch, capsys, "compare", tmp_path / "noset", "--effects",
                       "h2lab.amp:Other", cwd=tmp_path), "is not a tofeval.effects.Effect")


@pytest.mark.parametrize("spec", ["tofeval.effects.noise:Noise:extra", "mod:", ":Cls",
                                  "a..b:Cls", "mod:Cls.inner"])
def test_malformed_effect_reference(spec):
    from tofeval.effects import effect_class

    with pytest.raises(InputError, match="malformed effect reference") as e:
        effect_class(spec)
    assert "subclass" not in str(e.value)


def test_missing_class_of_an_existing_module():
    from tofeval.effects import effect_class

    with pytest.raises(InputError, match=r"module 'tofeval\.effects\.noise' has no class 'Nope'"):
        effect_class("tofeval.effects.noise:Nope")
    assert effect_class("tofeval.effects.noise:Noise").name == "noise"


# ---- 7. output paths checked before any computation -----------------------------------------
# The set does not exist: a refusal naming the output proves it came before the set was read.


@pytest.mark.parametrize("command", ["compare", "diagnose"])
def test_compare_and_diagnose_check_outputs_first(command, tmp_path, monkeypatch, capsys):
    absent = tmp_path / "noset"
    existing = tmp_path / "existing.json"
    existing.write_text("{}")
    one_line_error(run(monkeypatch, capsys, command, absent, "--json", existing),
                   str(existing), "exists already", "--overwrite")
    assert existing.read_text() == "{}"
    one_line_error(run(monkeypatch, capsys, command, absent, "--report", tmp_path / "x.pdf"),
                   "--report", "x.pdf", "must end in .html or .md")
    (tmp_path / "afile").write_text("")
    one_line_error(run(monkeypatch, capsys, command, absent, "--json",
                       tmp_path / "afile" / "out.json"), "out.json", "not a folder")
    old = tmp_path / "old.md"
    old.write_text("old")
    one_line_error(run(monkeypatch, capsys, command, absent, "--report", old),
                   str(old), "exists already")


def test_fuse_checks_all_outputs_first(tmp_path, monkeypatch, capsys):
    (tmp_path / "afile").write_text("")
    one_line_error(run(monkeypatch, capsys, "fuse", tmp_path / "nocaptures",
                       tmp_path / "angles.csv", "--out", tmp_path / "f.ply", "--report",
                       tmp_path / "afile" / "r.json"), "r.json", "not a folder")
    assert not (tmp_path / "f.ply").exists()


def test_run_refuses_a_file_as_results_root(tmp_path, monkeypatch, capsys):
    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "results"
    out.write_text("")
    one_line_error(run(monkeypatch, capsys, "run", root / "experiments" / "paper_fig11.toml",
                       "--out", out, "-x", "serial", "-q"), str(out), "not a folder")

"""Experiment configs: the shipped files load, resolve and round-trip; bad ones fail in one line."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib

import pytest
from runner_helpers import MECHANISM, PAPER, ROOT, tiny_experiment_data

from tofeval.errors import InputError
from tofeval.runner.experiment import dump_experiment, load_experiment, parse_experiment


def test_paper_config_loads_with_the_papers_bench():
    exp = load_experiment(PAPER)
    assert exp.experiment.kind == "paper_fig11"
    d = exp.sweep.distances_m()
    assert d == [round(0.2 * k, 9) for k in range(1, 21)]  # 20 cm to 400 cm in 20 cm steps
    assert exp.sweep.extension_m() == [round(4.0 + 0.2 * k, 9) for k in range(1, 11)]
    assert exp.calibration.wobble.steps == 24 and exp.calibration.wobble.distance_m == 1.0
    assert exp.calibration.temperature.temperatures_c() == [float(t) for t in range(10, 71, 5)]
    # both modules share everything but the light source
    flood, spots = exp.system_model("flood"), exp.system_model("spots")
    assert flood.light.kind == "flood" and spots.light.kind == "spots"
    assert flood.model_copy(update={"light": spots.light}) == spots


def test_every_model_parameter_in_the_paper_config_is_commented():
    section = None
    missing = []
    for line in PAPER.read_text(encoding="utf-8").splitlines():
        head = re.match(r"^\[([^\]]+)\]", line)
        if head:
            section = head.group(1)
            continue
        key = re.match(r"^([a-z_0-9]+)\s*=", line)
        if (key and section and (section.startswith("model") or section == "sweep")
                and "#" not in line):
            missing.append(f"[{section}] {key.group(1)}")
    assert missing == []


def test_mechanism_config_runs_the_paper_module():
    mech = load_experiment(MECHANISM)
    paper = load_experiment(PAPER)
    assert mech.experiment.kind == "mechanism"
    assert mech.model == paper.model  # [model] base = "paper_fig11.toml"
    assert mech.mechanism.spot_grids[-1] == (45, 60)


@pytest.mark.parametrize("path", [PAPER, MECHANISM])
def test_resolved_config_round_trips(path):
    exp = load_experiment(path)
    again = parse_experiment(tomllib.loads(dump_experiment(exp)), "resolved")
    assert again == exp


def _bad(data_edit, tmp_path):
    data = tiny_experiment_data()
    data_edit(data)
    import tomli_w

    p = tmp_path / "bad.toml"
    p.write_text(tomli_w.dumps(data), encoding="utf-8")
    return p


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["sweep"].update(frames_per_distanse=3), "sweep.frames_per_distanse"),
    (lambda d: d["model"]["sensor"].update(adc_gain=2.0), "model.sensor.adc_gain"),
    (lambda d: d["sweep"].update(frames_per_distance=1), "sweep.frames_per_distance"),
    (lambda d: d["experiment"].update(kind="fig12"), "experiment.kind"),
    (lambda d: d["experiment"].update(name="../escape"), "experiment.name"),
    (lambda d: d["analysis"].update(accuracy_metric="median"), "analysis.accuracy_metric"),
    (lambda d: d["calibration"]["wobble"].update(pixels="some"), "calibration.wobble.pixels"),
    (lambda d: d["sweep"].update(distance_stop_m=0.1), "sweep"),
    (lambda d: d.update(mechanism={"spot_grids": [[3, 4]]}), "(top level)"),
    (lambda d: d.pop("experiment"), "experiment"),
])
def test_bad_configs_name_the_key(edit, key, tmp_path):
    p = _bad(edit, tmp_path)
    with pytest.raises(InputError) as e:
        load_experiment(p)
    assert e.value.field == key
    assert "\n" not in str(e.value)


def test_model_base_file_is_read_relative_and_overridden(tmp_path):
    (tmp_path / "module.toml").write_text("[light]\noptical_power_w = 0.5\n", encoding="utf-8")
    data = tiny_experiment_data()
    data["model"] = {"base": "module.toml", "sensor": {"read_noise_e": 7.0}}
    import tomli_w

    p = tmp_path / "exp.toml"
    p.write_text(tomli_w.dumps(data), encoding="utf-8")
    exp = load_experiment(p)
    assert exp.model.light.optical_power_w == 0.5 and exp.model.sensor.read_noise_e == 7.0
    data["model"] = {"base": "missing.toml"}
    p.write_text(tomli_w.dumps(data), encoding="utf-8")
    with pytest.raises(InputError, match="file not found"):
        load_experiment(p)


def test_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    p = _bad(lambda d: d["sweep"].update(frames_per_distanse=3), tmp_path)
    r = subprocess.run([sys.executable, "-m", "tofeval.cli", "run", str(p), "--out",
                        str(tmp_path / "out")], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "sweep.frames_per_distanse" in lines[0] and "unknown key" in lines[0]
    assert not (tmp_path / "out").exists()

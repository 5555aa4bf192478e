"""The config reference (docs/config-reference.md) is generated from the models and complete, and
an unknown key's message lists the table's valid keys."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import pytest
from pydantic import BaseModel, Field

from tofeval.cli.config_reference import REGENERATE, config_reference, table_reference
from tofeval.config import Section, SensorConfig, TofConfig, load_config
from tofeval.effects import REGISTRY
from tofeval.errors import InputError
from tofeval.runner.experiment import ExperimentConfig, load_experiment
from tofeval.sets.simulate import DesignConfig, SetConfig
from tofeval.studies.fusion_rotation import FusionExperimentConfig
from tofeval.studies.multipath import MultipathExperimentConfig

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "config-reference.md"


@pytest.fixture(scope="module")
def reference() -> str:
    return config_reference()


def _sections(text: str, level: str) -> dict[str, list[str]]:
    """Headings of ``level`` ("## ", "### ") -> the bodies under them (a heading can repeat)."""
    out: dict[str, list[str]] = {}
    parts = re.split(rf"^{level}(.+)$", text, flags=re.MULTILINE)
    for heading, body in zip(parts[1::2], parts[2::2], strict=True):
        out.setdefault(heading.strip().strip("`"), []).append(body.split("\n## ")[0])
    return out


def _file_section(reference: str, title_start: str) -> str:
    files = _sections(reference, "## ")
    (title,) = [t for t in files if t.startswith(title_start)]
    return files[title][0]


def _model_of(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    """(the model of a field's annotation, whether it is an array of tables)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, False
    for arg in get_args(annotation):
        model, _ = _model_of(arg)
        if model is not None:
            return model, getattr(annotation, "__origin__", None) in (tuple, list)
    return None, False


def _expected(model: type[BaseModel], path: tuple[str, ...] = ()):
    """(table heading, key) of every field, walking the nested models (independently of the
    generator); a camera model inside another file yields ("[model]", None)."""
    for name, info in model.model_fields.items():
        sub, array = _model_of(info.annotation)
        heading = "top level" if not path else "[" + ".".join(path) + "]"
        if sub is None:
            yield heading, name
            continue
        child = (*path, name)
        if sub is TofConfig and model is not TofConfig:
            yield "[" + ".".join(child) + "]", None
            continue
        yield from ((h.replace(f"[{'.'.join(child)}]", f"[[{'.'.join(child)}]]", 1)
                     if array else h, k) for h, k in _expected(sub, child))


def _check_documented(section: str, model: type[BaseModel]) -> int:
    tables = _sections(section, "### ")
    tables["top level"] = tables.pop("Top-level keys", [])
    n = 0
    for heading, key in _expected(model):
        assert heading in tables or (heading == "top level" and key is None), (
            f"{model.__name__}: table {heading} is not documented")
        bodies = "\n".join(tables.get(heading, []))
        if key is None:
            assert "(#camera-model-file)" in bodies, f"{heading} does not refer to the camera model"
        else:
            assert f"| `{key}` |" in bodies, f"{model.__name__}: {heading} {key} is not documented"
            n += 1
    return n


def test_doc_is_the_generated_reference(reference: str) -> None:
    assert DOC.is_file(), f"{DOC.relative_to(ROOT)} is missing: regenerate it with {REGENERATE}"
    assert DOC.read_bytes() == reference.encode("utf-8"), (
        f"docs/config-reference.md is out of date: regenerate it with {REGENERATE}")


def test_deterministic(reference: str) -> None:
    assert config_reference() == reference
    assert str(ROOT) not in reference and "/tmp" not in reference


@pytest.mark.parametrize(("title", "model"), [
    ("Camera-model file", TofConfig),
    ("Experiment file", ExperimentConfig),
    ("Multipath study file", MultipathExperimentConfig),
    ("Fusion-rotation study file", FusionExperimentConfig),
    ("Measurement-set plan", SetConfig),
])
def test_every_field_of_every_model_is_documented(reference, title, model) -> None:
    assert _check_documented(_file_section(reference, title), model) > 0


def test_design_and_effect_tables(reference: str) -> None:
    design = _sections(_file_section(reference, "Measurement-set plan"), "### ")["[design]"][0]
    for name in DesignConfig.model_fields:
        assert f"| `{name}` |" in design
    effects = _sections(_file_section(reference, "Effect parameter tables"), "### ")
    for name, cls in REGISTRY.items():
        body = effects[f"[effects.params.{name}]"][0]
        for key in cls.Params.model_fields:
            assert f"| `{key}` |" in body, f"effect {name}: {key} is not documented"
        if not cls.Params.model_fields:
            assert "No parameters" in body


def _row(section: str, key: str) -> list[str]:
    (line,) = [ln for ln in section.splitlines() if ln.startswith(f"| `{key}` |")]
    return [c.strip() for c in line.strip("|").split(" | ")]


def test_literal_choices_bounds_units_defaults(reference: str) -> None:
    sensor = _sections(_file_section(reference, "Camera-model file"), "### ")["[sensor]"][0]
    _, typ, _, default, allowed, description = _row(sensor, "output")
    assert allowed == 'one of `"single_tap"`, `"differential"`'
    assert default == '`"single_tap"`' and typ == "string"
    assert description == SensorConfig.model_fields["output"].description
    _, typ, _, default, allowed, _ = _row(sensor, "adc_bits")
    assert (typ, default, allowed) == ("integer", "`12`", ">= 1; <= 24")
    assert _row(sensor, "frequencies_hz")[2] == "Hz"
    assert _row(sensor, "adc_gain_e_per_dn")[2] == "e-/DN"
    sweep = _sections(_file_section(reference, "Experiment file"), "### ")["[sweep]"][0]
    assert "-273.15" in _row(sweep, "temperature_c")[4]
    experiment = _sections(_file_section(reference, "Experiment file"), "### ")["[experiment]"]
    assert _row(experiment[0], "name")[3] == "required"


class _Inner(Section):
    """A planted sub-table."""

    depth_mm: float = Field(2.0, ge=0.5, lt=10.0, description="how deep")


class _Planted(Section):
    """A planted model."""

    mode: Literal["fast", "exact"] = Field("exact", description="the mode")
    gain: Annotated[float, Field(gt=0, le=5)] = 1.5
    delay_us: float | None = None
    inner: _Inner = _Inner()
    items: tuple[_Inner, ...] = ()


def test_planted_model() -> None:
    text = table_reference(_Planted, ("planted",))
    assert "### `[planted]`" in text and "A planted model." in text
    assert '| `mode` | string |   | `"exact"` | one of `"fast"`, `"exact"` | the mode |' in text
    assert "| `gain` | float |   | `1.5` | > 0; <= 5 |" in text
    assert "| `delay_us` | float, optional | us | unset |" in text
    assert "### `[planted.inner]`" in text and "### `[[planted.items]]`" in text
    assert "| `depth_mm` | float | mm | `2.0` | >= 0.5; < 10.0 | how deep |" in text


def test_unknown_key_lists_the_valid_keys(tmp_path: Path) -> None:
    path = tmp_path / "model.toml"
    path.write_text("[sensor]\ngian_e_per_dn = 3.0\n", encoding="utf-8")
    with pytest.raises(InputError) as info:
        load_config(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: sensor.gian_e_per_dn: unknown key; valid keys: ")
    valid = msg.split("valid keys: ", 1)[1].split(", ")
    assert valid == sorted(SensorConfig.model_fields)
    assert {"adc_gain_e_per_dn", "adc_bits"} <= set(valid)


def test_unknown_key_of_a_nested_experiment_table(tmp_path: Path) -> None:
    path = tmp_path / "exp.toml"
    path.write_text('[experiment]\nname = "x"\nkind = "paper_fig11"\n\n'
                    "[calibration.wobble]\nstep = 4\n", encoding="utf-8")
    with pytest.raises(InputError) as info:
        load_experiment(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: calibration.wobble.step: unknown key; valid keys: ")
    assert "distance_m" in msg and "steps" in msg and "\n" not in msg


def test_unknown_key_at_the_top_level(tmp_path: Path) -> None:
    path = tmp_path / "model.toml"
    path.write_text("[sensr]\nadc_bits = 10\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"sensr: unknown key; valid keys: camera, effects, "
                       r"exposure, light, pipeline, seed, sensor$"):
        load_config(path)

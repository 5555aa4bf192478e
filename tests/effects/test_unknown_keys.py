"""An unknown key in an effect's parameter table or a design's capture lists the valid keys, in
one line naming where it was found."""

import pytest

from tofeval.effects import build_effects
from tofeval.errors import InputError
from tofeval.sets.simulate import DesignConfig, design_conditions


def test_an_unknown_effect_parameter_lists_the_effects_keys():
    with pytest.raises(InputError) as err:
        build_effects(["noise"], {"noise": {"shott": True}})
    text = str(err.value)
    assert "params.noise.shott: unknown key; valid keys:" in text
    assert "shot" in text.split("valid keys:")[1] and "read" in text and "\n" not in text


def test_an_unknown_capture_key_lists_the_capture_variables():
    with pytest.raises(InputError) as err:
        design_conditions(DesignConfig(kind="list", captures=[{"distanc_m": 1.0}]))
    text = str(err.value)
    assert "[0].distanc_m: unknown key; valid keys:" in text and "distance_m" in text

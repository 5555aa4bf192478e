"""Physical effects: the catalog of docs/physics.md section 9, each one switchable object.

Each module holds one effect: how it changes the forward model (returns, phasors, taps or raw
samples) and its signature for the fit (``tofeval.effects.base.Effect``, the plugin contract).
``build_effects(config.effects)`` turns names (built-in, or ``package.module:Class`` for a
user's own) into effect objects with their parameters. May import the root modules and the
simulator's data types (``tofeval.sim.forward``, ``tofeval.sim.scene``, ``tofeval.sim.light``).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any

from pydantic import ValidationError

from tofeval.effects.ambient import AmbientLight
from tofeval.effects.base import Effect, GroupOffsets, Inverse
from tofeval.effects.flying_pixels import FlyingPixels
from tofeval.effects.fppn import Fppn
from tofeval.effects.integration_time_offset import IntegrationTimeOffset
from tofeval.effects.intensity_bias import IntensityBias
from tofeval.effects.lens_scatter import LensScatter
from tofeval.effects.mixed_returns import MixedReturns
from tofeval.effects.motion import Motion
from tofeval.effects.multipath import Multipath
from tofeval.effects.noise import Noise
from tofeval.effects.parallax import Parallax
from tofeval.effects.saturation import Saturation
from tofeval.effects.tap_mismatch import TapMismatch
from tofeval.effects.temperature import TemperatureDrift
from tofeval.effects.temperature_amplitude import TemperatureAmplitude
from tofeval.effects.warmup import Warmup
from tofeval.effects.wobble import Wobble
from tofeval.effects.wobble_temperature import WobbleTemperature
from tofeval.errors import InputError

REGISTRY: dict[str, type[Effect]] = {
    cls.name: cls for cls in (Noise, AmbientLight, Saturation, Wobble, TemperatureDrift, Parallax,
                              IntensityBias, IntegrationTimeOffset, Fppn, Multipath, LensScatter,
                              FlyingPixels, Warmup, TapMismatch, TemperatureAmplitude, Motion,
                              MixedReturns, WobbleTemperature)
}


def register(cls: type[Effect]) -> type[Effect]:
    """Add a built-in effect class to the catalog (used by tofeval's own later effect modules)."""
    REGISTRY[cls.name] = cls
    return cls


def effect_class(name: str, *, source: object = "effects.enabled") -> type[Effect]:
    """The class for a catalog name or a ``package.module:Class`` reference."""
    if name in REGISTRY:
        return REGISTRY[name]
    if ":" not in name:
        known = ", ".join(sorted(REGISTRY))
        raise InputError(source, name,
                         f"unknown effect (built-in: {known}; or package.module:Class)")
    mod_name, _, cls_name = name.partition(":")
    if not (all(part.isidentifier() for part in mod_name.split("."))
            and cls_name.isidentifier()):
        raise InputError(source, name, "malformed effect reference: expected a catalog name or "
                         "package.module:Class (one colon, Python names)")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise InputError(source, name, f"cannot import module {mod_name!r}: {e}") from None
    if not hasattr(mod, cls_name):
        raise InputError(source, name, f"module {mod_name!r} has no class {cls_name!r}")
    cls = getattr(mod, cls_name)
    if not (isinstance(cls, type) and issubclass(cls, Effect)):
        raise InputError(source, name, f"{mod_name}.{cls_name} is not a tofeval.effects.Effect "
                         "subclass")
    return cls


def build_effects(
    names: Iterable[str], params: dict[str, dict[str, Any]] | None = None,
    *, source: object = "effects",
) -> list[Effect]:
    """Instantiate effects in the given order; ``params[name]`` holds each one's parameters."""
    params = dict(params or {})
    names = list(names)
    unused = sorted(set(params) - set(names))
    if unused:
        raise InputError(source, f"params.{unused[0]}",
                         "parameters given for an effect not enabled")
    out = []
    for name in names:
        # a command-line option (--effects) is named as the user typed it, a config's table
        # with its key
        where = source if str(source).startswith("--") else f"{source}.enabled"
        cls = effect_class(name, source=where)
        try:
            out.append(cls(params.get(name)))
        except ValidationError as e:
            first = e.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            msg = first["msg"]
            if first["type"] == "extra_forbidden":
                fields = getattr(getattr(cls, "Params", None), "model_fields", {})
                msg = "unknown key" + (f"; valid keys: {', '.join(sorted(fields))}"
                                       if fields else "")
            raise InputError(source, f"params.{name}.{loc}", msg) from None
    return out


__all__ = ["REGISTRY", "Effect", "GroupOffsets", "Inverse", "build_effects", "effect_class",
           "register"]

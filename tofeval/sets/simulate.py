"""``tofeval simulate-set CONFIG --out DIR``: a measurement set from a camera model and a plan.

The config is a TOML file with two tables (every key of both is checked, typos are errors):

- ``[model]``: a complete camera model (``tofeval.config.TofConfig``: camera, light, sensor,
  exposure, effects, pipeline, seed). Switch any effects on in ``[model.effects]``: the set then
  holds them, whether or not the camera.json says anything about them (a *hidden* effect).
- ``[design]``: which captures to take (``DesignConfig``): levels of every condition, combined as
  a full ``factorial``, a ``random`` balanced design of ``n_conditions`` conditions (each level of
  each variable equally often, the variables shuffled independently, so that their effects can be
  told apart), or an explicit ``list`` of ``[[design.captures]]`` tables; each condition is taken
  ``repeats`` times (the noise floor comes from the repeats).

``declared_emitter_offset_m`` (optional, top level) is what camera.json says about the emitter
position; by default the model's own (zero unless the model has ``parallax``). Giving
``[0, 0, 0]`` with ``parallax`` switched on hides the baseline.

The set is written through ``tofeval.sets.format.write_set`` (lazily: one frame simulated and
written at a time). Frame ``i`` uses the noise seed ``(seed, i)``.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from tofeval.config import Section, TofConfig, parse_config, read_toml
from tofeval.errors import InputError
from tofeval.progress import current
from tofeval.sets.format import CONDITION_COLUMNS

__all__ = ["DesignConfig", "SetConfig", "design_conditions", "load_set_config", "simulate_set"]

#: the capture variables a design may set (the condition columns and the scene)
CAPTURE_VARIABLES = (*CONDITION_COLUMNS[:-1], "scene", "material")


class DesignConfig(Section):
    """The capture plan: levels of each condition and how they are combined."""

    kind: Literal["factorial", "random", "list"] = Field(
        "random", description="full factorial of the levels, a random balanced design, or a list")
    n_conditions: int = Field(12, ge=1, description="random: number of distinct conditions")
    repeats: int = Field(2, ge=1, description="frames per condition (the noise floor needs >= 2)")
    distance_m: tuple[float, ...] = Field((1.0,), min_length=1, description="plane distances (m)")
    tilt_x_deg: tuple[float, ...] = (0.0,)
    tilt_y_deg: tuple[float, ...] = (0.0,)
    temperature_c: tuple[float, ...] = (25.0,)
    integration_time_us: tuple[float, ...] = Field(
        (), description="exposure per raw sample (us); empty: automatic exposure "
        "([model.exposure]) per condition")
    reflectivity: tuple[float, ...] = (0.8,)
    ambient_w_m2: tuple[float, ...] = (0.0,)
    delay_ns: tuple[float, ...] = (0.0,)
    scene: tuple[str, ...] = Field(("plane",), description="'plane' or mesh files (relative to "
                                   "the config file)")
    material: tuple[str, ...] = ("",)
    captures: tuple[dict[str, Any], ...] = Field(
        (), description="list: one table per condition (captures.csv column names)")
    seed: int = Field(0, ge=0, description="seed of the random design")

    @model_validator(mode="after")
    def _list_needs_captures(self) -> DesignConfig:
        if self.kind == "list" and not self.captures:
            msg = "kind = 'list' needs [[design.captures]] tables"
            raise ValueError(msg)
        return self


class SetConfig(Section):
    """A simulated measurement set: the camera model and the capture plan."""

    model: TofConfig = TofConfig()
    design: DesignConfig = DesignConfig()
    declared_emitter_offset_m: tuple[float, float, float] | None = Field(
        None, description="emitter position written to camera.json (default: the model's)")
    seed: int = Field(0, ge=0, description="noise seed of the set (frame i uses (seed, i))")
    compress: bool = Field(False, description="deflate the frame files")
    frame_dtype: Literal["float32", "float64"] = "float32"


def load_set_config(path: str | Path) -> SetConfig:
    """Read a simulate-set TOML file (InputError naming the dotted key on any problem, a NaN or
    an infinity included)."""
    config = parse_config(SetConfig, read_toml(path), path)
    check_finite(config, path)
    return config


NUMERIC_CAPTURE_VARIABLES = tuple(v for v in CAPTURE_VARIABLES if v not in ("scene", "material"))


def check_finite(config: SetConfig, source: object, /) -> None:
    """InputError ``(source, dotted key)`` for any NaN or infinite number of the model, the
    design, its captures or the declared emitter offset (a mesh capture may leave its
    ``distance_m`` NaN, as captures.csv does)."""
    _finite_values(config, [], source)
    for i, cap in enumerate(config.design.captures):
        for key in NUMERIC_CAPTURE_VARIABLES:
            value = cap.get(key)
            if isinstance(value, bool) or not isinstance(value, int | float | str):
                continue
            try:
                number = float(value)
            except ValueError:
                continue  # not a number: refused with the captures' own message later
            mesh = str(cap.get("scene", config.design.scene[0])) != "plane"
            if np.isnan(number) and key == "distance_m" and mesh:
                continue
            if not np.isfinite(number):
                raise InputError(source, f"design.captures[{i}].{key}",
                                 f"{value!r} is not a finite number")


def _finite_values(value: Any, where: list[str], source: object) -> None:
    if isinstance(value, BaseModel):
        for name in type(value).model_fields:
            if isinstance(value, DesignConfig) and name == "captures":
                continue  # checked per capture (a mesh's distance may be NaN)
            _finite_values(getattr(value, name), [*where, name], source)
    elif isinstance(value, dict):
        for key, item in value.items():
            _finite_values(item, [*where, str(key)], source)
    elif isinstance(value, tuple | list):
        for k, item in enumerate(value):
            if isinstance(item, float) and not np.isfinite(item) and len(value) > 1:
                raise InputError(source, ".".join(where), f"value {k + 1} of {len(value)} is "
                                 f"{item!r}; every value must be a finite number")
            _finite_values(item, where, source)
    elif isinstance(value, float) and not np.isfinite(value):
        raise InputError(source, ".".join(where), f"{value!r} is not a finite number")


def _levels(design: DesignConfig) -> dict[str, tuple]:
    lv = {v: tuple(getattr(design, v)) for v in CAPTURE_VARIABLES}
    if not lv["integration_time_us"]:
        lv["integration_time_us"] = (None,)
    return lv


def design_conditions(design: DesignConfig, /) -> list[dict[str, Any]]:
    """The distinct conditions of a plan, as captures.csv rows (without ids, files, frames)."""
    if design.kind == "list":
        out = []
        for i, cap in enumerate(design.captures):
            unknown = sorted(set(cap) - set(CAPTURE_VARIABLES))
            if unknown:
                raise InputError("design.captures", f"[{i}].{unknown[0]}",
                                 f"unknown key; valid keys: {', '.join(sorted(CAPTURE_VARIABLES))}")
            row = {v: getattr(design, v)[0] if getattr(design, v) else None
                   for v in CAPTURE_VARIABLES}
            row.update(cap)
            out.append(row)
        return out
    lv = _levels(design)
    if design.kind == "factorial":
        return [dict(zip(CAPTURE_VARIABLES, combo, strict=True))
                for combo in itertools.product(*(lv[v] for v in CAPTURE_VARIABLES))]
    rng = np.random.default_rng(design.seed)
    n = design.n_conditions
    cols = {}
    for v in CAPTURE_VARIABLES:
        levels = lv[v]
        reps = -(-n // len(levels))
        tiled = np.array(list(levels) * reps, dtype=object)[:n]
        cols[v] = tiled[rng.permutation(n)]
    return [{v: cols[v][i] for v in CAPTURE_VARIABLES} for i in range(n)]


def _conditions(row: dict[str, Any]):
    from tofeval.conditions import Conditions

    t_us = row.get("integration_time_us")
    return Conditions(
        distance_m=float(row["distance_m"]), tilt_x_deg=float(row["tilt_x_deg"]),
        tilt_y_deg=float(row["tilt_y_deg"]), temperature_c=float(row["temperature_c"]),
        integration_time_s=(1000.0 if t_us is None else float(t_us)) * 1e-6,
        reflectivity=float(row["reflectivity"]), ambient_w_m2=float(row["ambient_w_m2"]),
        delay_s=float(row["delay_ns"]) * 1e-9, scene=str(row["scene"]),
        material=str(row["material"] or ""))


def camera_info(model: TofConfig, /, *, declared_emitter_offset_m=None):
    """The camera.json of a set made with this model (``tofeval.sets.format.CameraInfo``)."""
    from tofeval.device import Device
    from tofeval.sets.format import CameraInfo

    dev = Device.from_config(model)
    cam = model.camera
    e = dev.emitter_offset_m if declared_emitter_offset_m is None else declared_emitter_offset_m
    return CameraInfo(width=cam.width_px, height=cam.height_px, fx=cam.fx_px, fy=cam.fy_px,
                      cx=cam.cx_px, cy=cam.cy_px, distortion=tuple(cam.distortion),
                      frequencies_hz=tuple(model.sensor.frequencies_hz),
                      illumination=model.light.kind, emitter_offset_m=tuple(map(float, e)),
                      full_scale_dn=dev.full_scale_dn, psf_sigma_px=dev.psf_sigma_px,
                      extra={"generator": "tofeval simulate-set"})


def simulate_set(config: SetConfig, out: str | Path, /, *, base: str | Path | None = None,
                 overwrite: bool = False):
    """Simulate every capture of the plan and write the set.

    Parameters
    ----------
    config : SetConfig
    out : path
        The set's folder (created; refused if it exists unless ``overwrite``).
    base : path, optional
        Folder that mesh scene paths are relative to (the config file's folder).
    overwrite : bool

    Returns
    -------
    MeasurementSet
        The written set, read back.
    """
    from tofeval.sets.format import write_set
    from tofeval.sim.simulate import Simulator, auto_exposure

    check_finite(config, "config")
    base = Path.cwd() if base is None else Path(base)
    model = config.model
    sim = Simulator(model, scene_base=base)
    rows, conds = [], []
    scenes: dict[str, Path] = {}
    for k, cond_row in enumerate(design_conditions(config.design)):
        try:
            cond = _conditions(cond_row)
        except (KeyError, TypeError, ValueError) as e:
            raise InputError("design", f"condition {k}", str(e)) from None
        scene_col = "plane"
        if cond.scene != "plane":
            src = base / cond.scene
            if not src.is_file():
                raise InputError("design", "scene", f"mesh file {str(src)!r} does not exist")
            scene_col = f"scenes/{src.name}"
            scenes[scene_col] = src
        if cond_row.get("integration_time_us") is None and model.exposure.auto:
            _, cond = auto_exposure(sim, cond)
        for rep in range(config.design.repeats):
            i = len(rows)
            row = cond.to_row()
            for key in ("integration_time_us", "delay_ns"):  # us <-> s round trips: 12 digits
                row[key] = float(f"{row[key]:.12g}")
            row.update({"capture_id": f"c{k:04d}_r{rep}", "file": f"frames/f{i:05d}.npz",
                        "scene": scene_col, "frame": rep})
            if cond.scene != "plane" and not np.isfinite(row["distance_m"]):
                row["distance_m"] = float("nan")
            rows.append(row)
            conds.append(cond)
    dtype = np.float32 if config.frame_dtype == "float32" else np.float64

    progress = current()
    progress.stage("simulating frames", len(rows))

    def frame(i: int):
        seed = np.random.default_rng(np.random.SeedSequence([config.seed, i]))
        raw = sim.frame(conds[i], seed=seed).raw.astype(dtype)
        progress.advance("simulating frames")
        return raw

    info = camera_info(model, declared_emitter_offset_m=config.declared_emitter_offset_m)
    return write_set(out, info, rows, frame, overwrite=overwrite, compress=config.compress,
                     scenes=scenes)

"""Experiment configs: what ``tofeval run CONFIG.toml`` sweeps, loaded from TOML.

An experiment file has these tables (every section is frozen and refuses unknown keys, so a
typo anywhere is a one-line error naming the dotted key)::

    [experiment]   name, kind (one of ``ALL_KINDS``: "paper_fig11" | "mechanism" here,
                   "multipath" | "fusion_rotation" by their study module), seed, description
    [model]        a camera model (a ``TofConfig`` table: camera, light, sensor, exposure,
                   effects, pipeline); ``base = "file.toml"`` inside it starts from that file
                   (relative to the experiment file) and the rest of the table overrides it.
                   ``model = "file.toml"`` (a string) uses the file as it is. The file may also
                   be another experiment file: its ``[model]`` is taken.
    [sweep]        the wall distances, frames averaged per distance, the module temperature
    [calibration]  the paper's Section 3.2 steps run before the sweep: wobble, temperature
    [analysis]     accuracy threshold, validity rule, gross-error size
    [outputs]      figure resolution, per-task files
    [mechanism]    (kind = "mechanism" only) the spot-projector variants to compare

Every number must be finite (``nan``, ``inf`` refused) and every temperature (a key ``*_c``)
lies between absolute zero and 200 degC (``tofeval.config.check_numbers``), in every table,
``[model]`` included. The resolved config (``dump_experiment``) spells every default out;
running it again gives the same results.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from tofeval.config import (
    FiniteSection,
    Section,
    TemperatureC,
    TofConfig,
    check_numbers,
    dump_config,
    parse_config,
    read_toml,
)
from tofeval.errors import InputError

Positive = Annotated[float, Field(gt=0)]
System = Literal["flood", "spots"]
#: the kinds validated by :class:`ExperimentConfig`
KINDS = ("paper_fig11", "mechanism")
#: every kind ``tofeval run`` runs: ``KINDS`` and those with their own study config
#: (``_STUDY_LOADERS``)
ALL_KINDS = (*KINDS, "multipath", "fusion_rotation")


def _grid(start: float, stop: float, step: float) -> list[float]:
    """``start, start + step, ... <= stop`` (inclusive, rounded to 1e-9 so 0.2 * 3 == 0.6)."""
    n = math.floor((stop - start) / step + 1e-9)
    return [round(start + k * step, 9) for k in range(n + 1)]


class StudyInfo(FiniteSection):
    """``[experiment]`` of every study: name (the results sub-folder), seed, description; each
    study's subclass adds its ``kind``."""

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$",
                      description="results go to OUT/<name>/<timestamp>/")
    seed: int = Field(0, ge=0, description="root of every task's noise stream (SeedSequence)")
    description: str = ""


class ExperimentInfo(StudyInfo):
    """Name (the results sub-folder), kind (the study that runs it), seed."""

    kind: Literal["paper_fig11", "mechanism"]


class SweepConfig(FiniteSection):
    """The wall: a plane facing the camera at each distance (paper 3.3 a-d)."""

    systems: tuple[System, ...] = Field(("flood", "spots"), min_length=1,
                                        description="light sources compared (same module)")
    distance_start_m: Positive = 0.2
    distance_stop_m: Positive = 4.0
    distance_step_m: Positive = 0.2
    extend_to_m: Positive | None = Field(
        None, description="a system still within accuracy at distance_stop_m is measured on, "
        "in the same steps, up to this distance, so that its range is measured, not censored")
    frames_per_distance: int = Field(8, ge=2, le=1000,
                                     description="frames collected and averaged per distance")
    temperature_c: TemperatureC = Field(
        25.0, description="module temperature during the sweep, degC")
    reflectivity: float = Field(0.8, ge=0, le=1, description="wall albedo (Lambertian)")
    ambient_w_m2: float = Field(0.0, ge=0, description="ambient irradiance on the wall, W/m^2")

    @model_validator(mode="after")
    def _ordered(self) -> SweepConfig:
        if self.distance_stop_m < self.distance_start_m:
            msg = "distance_stop_m must not be below distance_start_m"
            raise ValueError(msg)
        if self.extend_to_m is not None and self.extend_to_m <= self.distance_stop_m:
            msg = "extend_to_m must exceed distance_stop_m"
            raise ValueError(msg)
        if len(set(self.systems)) != len(self.systems):
            msg = f"systems listed twice: {list(self.systems)}"
            raise ValueError(msg)
        return self

    def distances_m(self) -> list[float]:
        """The paper's distances: start to stop (inclusive) in steps."""
        return _grid(self.distance_start_m, self.distance_stop_m, self.distance_step_m)

    def extension_m(self) -> list[float]:
        """Distances beyond ``distance_stop_m`` up to ``extend_to_m`` (empty without it)."""
        if self.extend_to_m is None:
            return []
        return [d for d in _grid(self.distance_start_m, self.extend_to_m, self.distance_step_m)
                if d > self.distance_stop_m + 1e-9]


class WobbleCalibrationConfig(FiniteSection):
    """Paper 3.2 step 2: wall at 100 cm, the internal delay stepped through one period."""

    enabled: bool = True
    distance_m: Positive = Field(1.0, description="calibration plane distance (paper: 100 cm)")
    steps: int = Field(24, ge=4, le=256, description="delay steps per frequency (paper: 24)")
    harmonics: int = Field(8, ge=1, le=24, description="Fourier orders of the per-pixel fit")
    n_nodes: int = Field(48, ge=4, le=1024, description="nodes of the stored table")
    method: Literal["fourier", "linear"] = "fourier"
    pixels: Literal["own", "pooled", "global_offset"] = Field(
        "own", description="'own': every pixel its own table (the paper); 'pooled': the median "
        "of the tables of every pool_stride_px-th pixel, the same table for every pixel (the "
        "wobble is a property of the waveform; a single-frame per-pixel table keeps that "
        "frame's noise as a fixed error of the pixel); 'global_offset': one table per frequency "
        "fitted over every pixel plus a phase offset per pixel (the pixel's fixed delay, FPPN), "
        "compact and fast to apply")
    pool_stride_px: int = Field(4, ge=1, le=64, description="'pooled': pixel stride of the fit")
    temperature_c: TemperatureC | None = Field(
        None, description="module temperature during the sweep; None: the drift's t_ref_c")


class TemperatureCalibrationConfig(FiniteSection):
    """Paper 3.2 step 1: the module in an incubator, 10 to 70 degC in 5 degC steps."""

    enabled: bool = True
    start_c: TemperatureC = 10.0
    stop_c: TemperatureC = 70.0
    step_c: Positive = 5.0
    distance_m: Positive = Field(1.0, description="target distance in the incubator")
    frames: int = Field(1, ge=1, le=100, description="frames per temperature")

    @model_validator(mode="after")
    def _ordered(self) -> TemperatureCalibrationConfig:
        if self.stop_c <= self.start_c:
            msg = "stop_c must exceed start_c"
            raise ValueError(msg)
        return self

    def temperatures_c(self) -> list[float]:
        return _grid(self.start_c, self.stop_c, self.step_c)


class CalibrationConfig(FiniteSection):
    """Calibrations run before the sweep, wobble first (see ``tofeval.calibration.bench``)."""

    wobble: WobbleCalibrationConfig = WobbleCalibrationConfig()
    temperature: TemperatureCalibrationConfig = TemperatureCalibrationConfig()


class AnalysisConfig(FiniteSection):
    """How frames become the per-distance figures."""

    accuracy_threshold_m: Positive = Field(0.005, description="range at this accuracy")
    accuracy_metric: Literal["mean_error", "mean_abs_error", "rmse"] = Field(
        "mean_error", description="the per-distance accuracy figure that the range is read "
        "from, over the points' frame-averaged errors: |mean| (trueness), mean of |error|, or "
        "RMS (trueness and the precision left after averaging)")
    min_valid_fraction: float = Field(
        0.5, gt=0, le=1, description="a point enters the average when valid in at least this "
        "fraction of the frames; its average uses its valid frames")
    gross_error_m: Positive = Field(
        0.25, description="|error| above this counts as a gross (unwrapping) error; reported, "
        "never removed")
    match_radius_px: Positive = Field(
        1.5, description="spots: a detection belongs to the projected spot within this radius")


METRIC_COLUMNS = {"mean_error": "mean_error_m", "mean_abs_error": "mean_abs_error_m",
                  "rmse": "rmse_m"}


class ReferenceConfig(FiniteSection):
    """What the paper states, for the report's comparison only (never used in a computation)."""

    source: str = ""
    range_at_accuracy_m: dict[System, Positive] = Field(default_factory=dict)
    range_is_lower_bound: dict[System, bool] = Field(
        default_factory=dict, description="the paper's sweep ended with the system still "
        "within accuracy: its range is at least the value given")
    t_int_max_distance_m: dict[System, Positive] = Field(default_factory=dict)
    range_ratio: Positive | None = None
    power_ratio: Positive | None = None
    amplitude_dn: dict[System, tuple[Positive, Positive]] = Field(
        default_factory=dict, description="(distance_m, amplitude_dn) pairs the paper quotes")
    error_within_m: dict[System, tuple[Positive, Positive]] = Field(
        default_factory=dict, description="(up to distance_m, error bound m) the paper quotes")
    fitted: dict[str, tuple[str, ...]] = Field(
        default_factory=dict,
        description="reference figures that model parameters were tuned to reproduce: "
        "figure key (e.g. 't_int_max_distance_m.flood') -> the tuned [model] parameters "
        "(e.g. ['light.optical_power_w']); the report labels those figures fitted, not "
        "predicted")
    agreement: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.1, description="relative band within which a figure counts as reproducing the "
        "reference (the report says 'reproduced' only inside it)")

    def figure_keys(self) -> list[str]:
        """The keys of every figure this reference states (what ``fitted`` may name)."""
        keys = [f"t_int_max_distance_m.{s}" for s in self.t_int_max_distance_m]
        keys += [f"range_at_accuracy_m.{s}" for s in self.range_at_accuracy_m]
        keys += ["range_ratio"] * (self.range_ratio is not None)
        keys += ["power_ratio"] * (self.power_ratio is not None)
        keys += [f"amplitude_dn.{s}" for s in self.amplitude_dn]
        keys += [f"error_within_m.{s}" for s in self.error_within_m]
        return keys


class OutputsConfig(FiniteSection):
    """What the results folder holds besides results.json, config and versions."""

    figure_dpi: Annotated[int, Field(ge=30, le=600)] = 110
    task_files: bool = Field(True, description="one small JSON per finished task in tasks/")


class MechanismConfig(FiniteSection):
    """Spot-projector variants: how the concentration gain G sets range and power ratios."""

    spot_grids: tuple[tuple[int, int], ...] = Field(
        ((12, 16), (22, 30), (45, 60)), min_length=1,
        description="(rows, cols) of the lattice; the pitch scales so the lattice spans the "
        "same field as the model's")
    doe_efficiencies: tuple[Annotated[float, Field(gt=0, le=1)], ...] = Field(
        (), description="extra variants: the model's lattice at these DOE efficiencies")
    refine_rounds: int = Field(
        1, ge=0, le=4, description="bisection rounds between each variant's last passing and "
        "first failing distance (each halves the range's uncertainty)")

    @model_validator(mode="after")
    def _grids(self) -> MechanismConfig:
        for rc in self.spot_grids:
            if min(rc) < 1:
                msg = f"spot_grids entry {list(rc)} must be two positive integers"
                raise ValueError(msg)
        return self


def model_value(model: TofConfig, name: str) -> Any:
    """The value of a dotted ``[model]`` parameter (``'light.spots.divergence_deg'``), or None
    when there is no such parameter."""
    value: Any = model
    for part in name.split("."):
        fields = getattr(type(value), "model_fields", None)
        if fields is None or part not in fields:
            return None
        value = getattr(value, part)
    return value


class ExperimentConfig(FiniteSection):
    """A complete experiment: the study kind, the camera model, the sweep and its analysis."""

    experiment: ExperimentInfo
    model: TofConfig = TofConfig()
    sweep: SweepConfig = SweepConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    analysis: AnalysisConfig = AnalysisConfig()
    outputs: OutputsConfig = OutputsConfig()
    reference: ReferenceConfig = ReferenceConfig()
    mechanism: MechanismConfig | None = None

    @model_validator(mode="after")
    def _kind_sections(self) -> ExperimentConfig:
        if self.experiment.kind == "mechanism" and self.mechanism is None:
            msg = "kind 'mechanism' needs a [mechanism] table"
            raise ValueError(msg)
        if self.experiment.kind != "mechanism" and self.mechanism is not None:
            msg = ("a [mechanism] table is only read by kind 'mechanism', not "
                   f"{self.experiment.kind!r}")
            raise ValueError(msg)
        known = self.reference.figure_keys()
        for key, params in self.reference.fitted.items():
            if key not in known:
                msg = (f"reference.fitted: {key!r} is not a figure of [reference] "
                       f"(figures: {', '.join(known) or 'none'})")
                raise ValueError(msg)
            for name in params:
                if model_value(self.model, name) is None:
                    msg = f"reference.fitted.{key}: {name!r} is not a [model] parameter"
                    raise ValueError(msg)
        return self

    def system_model(self, system: str) -> TofConfig:
        """The camera model with this light source (everything else shared)."""
        return self.model.with_light(system)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) \
            else v
    return out


def resolve_model(data: dict[str, Any], source: Path, depth: int = 0) -> dict[str, Any]:
    """Replace ``model = "file"`` / ``[model] base = "file"`` by the file's table, overridden.

    The file is a camera model, or an experiment file whose ``[model]`` is taken (resolved in
    turn, at most 4 files deep).
    """
    model = data.get("model")
    if isinstance(model, str):
        base_name, rest = model, {}
    elif isinstance(model, dict) and "base" in model:
        base_name, rest = model["base"], {k: v for k, v in model.items() if k != "base"}
        if not isinstance(base_name, str):
            raise InputError(source, "model.base", f"must be a file name (got {base_name!r})")
    else:
        return data
    if depth >= 4:
        raise InputError(source, "model.base", "model files nested more than 4 deep")
    path = Path(base_name)
    if not path.is_absolute():
        path = source.parent / path
    base = read_toml(path)
    check_numbers(base, path)  # an error names the base file, where the value is
    if isinstance(base.get("experiment"), dict):
        base = resolve_model({"model": base.get("model", {})}, path, depth + 1)["model"]
    if not isinstance(base, dict):
        raise InputError(path, "model", "is not a table")
    return {**data, "model": _deep_merge(base, rest)}


_resolve_model = resolve_model  # the name tofeval.cli.fuse and older code import


def load_study_config(config_cls: type[Section], path: str | Path) -> Section:
    """Read, resolve (``[model] base = "file"``) and validate a study's experiment file with its
    own config model; errors name the file and the dotted key. Every number must be finite and
    every temperature physical (:func:`tofeval.config.check_numbers`)."""
    p = Path(path)
    raw = read_toml(p)
    check_numbers(raw, p)
    data = resolve_model(raw, p)
    if not isinstance(data.get("experiment"), dict):
        raise InputError(p, "experiment", "missing table: [experiment] with name")
    return parse_config(config_cls, data, p)


def _check_kind(data: dict[str, Any], source: object) -> None:
    """An unknown ``experiment.kind`` names every kind that ``tofeval run`` runs."""
    info = data.get("experiment")
    kind = info.get("kind") if isinstance(info, dict) else None
    if kind is None:
        return  # the model's "field required"
    if kind not in ALL_KINDS:
        raise InputError(source, "experiment.kind",
                         f"{kind!r} is not one of {', '.join(map(repr, ALL_KINDS))}")


def parse_experiment(data: dict[str, Any], source: object = "experiment") -> ExperimentConfig:
    """Validate an experiment table (already parsed TOML); errors name the dotted key."""
    if not isinstance(data.get("experiment"), dict):
        raise InputError(source, "experiment", "missing table: [experiment] with name and kind")
    _check_kind(data, source)
    kind = data["experiment"].get("kind")
    if kind in _STUDY_LOADERS:
        raise InputError(source, "experiment.kind", f"{kind!r} has its own study config: load "
                         "the file with tofeval.runner.experiment.load_experiment")
    return parse_config(ExperimentConfig, data, source)


# Study kinds whose config models live with their study module (loaded on demand).
_STUDY_LOADERS = {
    "multipath": ("tofeval.studies.multipath", "load_multipath_experiment"),
    "fusion_rotation": ("tofeval.studies.fusion_rotation", "load_fusion_experiment"),
}


def load_experiment(path: str | Path):
    """Load an experiment TOML file (a model ``base`` file is read relative to it).

    ``paper_fig11`` and ``mechanism`` are validated here; the kinds of ``_STUDY_LOADERS`` by
    their own study module's loader. Before either, every number of the file (and of its model
    ``base`` files) must be finite and every temperature physical (:func:`check_numbers`).
    """
    import importlib

    p = Path(path)
    raw = read_toml(p)
    check_numbers(raw, p)
    if isinstance(raw.get("experiment"), dict):
        _check_kind(raw, p)
    kind = (raw.get("experiment", {}).get("kind") if isinstance(raw.get("experiment"), dict)
            else None)
    if kind in _STUDY_LOADERS:
        mod, fn = _STUDY_LOADERS[kind]
        return getattr(importlib.import_module(mod), fn)(p)
    data = resolve_model(raw, p)
    return parse_experiment(data, p)


def dump_experiment(config: ExperimentConfig) -> str:
    """TOML of the resolved experiment: the model in full, every default spelled out."""
    return dump_config(config, comments=False)


__all__ = [
    "ALL_KINDS",
    "KINDS",
    "METRIC_COLUMNS",
    "AnalysisConfig",
    "CalibrationConfig",
    "ExperimentConfig",
    "ExperimentInfo",
    "MechanismConfig",
    "OutputsConfig",
    "ReferenceConfig",
    "StudyInfo",
    "SweepConfig",
    "TemperatureCalibrationConfig",
    "WobbleCalibrationConfig",
    "dump_experiment",
    "load_experiment",
    "load_study_config",
    "parse_experiment",
    "resolve_model",
]

"""Model versus measurement: point table, noise floor, model fit, residuals, failing bins.

``tofeval compare SET --effects a,b``. The *model* of a capture is its ideal geometry
(the capture's scene ray cast along each point's ray: a plane from ``distance_m`` and the tilts,
or the mesh) plus the listed effects plus nuisance terms (a global offset and a scale per
frequency). The effects enter through their signature (``Effect.basis`` columns and
``Effect.groups`` fixed offsets, ``tofeval.effects.base``): the model is linear(ised) in their
parameters and fitted by weighted least squares to the measured distances of every point.

Steps, each a pure function:

1. :func:`points_table`: every frame of the set goes through the same pipeline as everything
   else (``tofeval.pipeline.frame.process_frame``, no calibration applied) and gives one row per
   point (spot or pixel) and frequency: the measured wrapped phase of THAT frequency, unwrapped
   with the model's distance (so frequency-dependent effects show and unwrapping errors cannot
   occur), the ideal distance, the residual (measured minus ideal, m of half path ~ radial) and
   every condition of the capture.
2. :func:`noise_floor`: the per-point noise sigma from the repeated frames (rows of captures.csv
   equal but ``frame``): within-repeat deviations, pooled in amplitude bins per frequency (a
   smooth curve sigma(amplitude)), times a factor per condition (ambient light and dark current
   add noise at the same amplitude). Without repeats, neighbouring points of the same frame are
   differenced instead (documented fallback: any bias that changes from one point to the next,
   such as a per-pixel pattern, inflates it).
3. :func:`fit_model`: weighted least squares with the measured sigmas (fixed effects absorbed by
   weighted demeaning, dense columns by normal equations on unit-scaled columns). The wobble's
   basis is a function of the phase the demodulator sees, which the fitted delays (temperature,
   integration time, FPPN, intensity bias, the nuisance offset and scale) move: the fit is
   repeated with that phase until it stops moving.
4. :func:`residual_bins`: the fitted residual binned against every condition the set varies,
   amplitude, frequency, row and column; a bin *fails* when its weighted mean exceeds three
   standard errors (the standard error from the noise floor).

Effects are fitted through their linear signatures only; none is refined by simulation (the
built-in bases are flexible: per-frequency Fourier series, polynomials, per-pixel offsets).
"""


from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from tofeval.effects import Effect, build_effects
from tofeval.errors import InputError
from tofeval.fit.binning import residual_bins
from tofeval.fit.least_squares import Fit, effect_terms, fit_model, nuisance_term
from tofeval.fit.noise_floor import NoiseFloor, noise_floor, screen
from tofeval.fit.points import points_table
from tofeval.fit.threads import blas_threads
from tofeval.io import plain_json


def resolve_effects(effects: Iterable[Any] | str | None, params: dict | None = None, /, *,
                    source: object = "--effects") -> list[Effect]:
    """Effect objects from names (catalog or ``package.module:Class``), objects or a comma list."""
    if effects is None:
        return []
    if isinstance(effects, str):
        effects = [e.strip() for e in effects.split(",") if e.strip()]
    effects = list(effects)
    names = [e for e in effects if isinstance(e, str)]
    built = iter(build_effects(names, {k: v for k, v in (params or {}).items() if k in names},
                               source=source))
    out = []
    for e in effects:
        if isinstance(e, Effect):
            out.append(e)
        elif isinstance(e, type) and issubclass(e, Effect):
            out.append(e())
        else:
            out.append(next(built))
    seen = set()
    for e in out:
        if e.name in seen:
            raise InputError(source, e.name, "effect listed twice")
        seen.add(e.name)
        cls = type(e)
        if not any(getattr(cls, m) is not getattr(Effect, m) for m in _EFFECT_METHODS):
            raise InputError(source, f"{cls.__module__}:{cls.__qualname__}",
                             "defines no basis, groups or forward hook: it would add nothing "
                             "to the model")
    return out


#: what an effect may define (tofeval.effects.base): one of them at least, or it does nothing
_EFFECT_METHODS = ("basis", "groups", "emitter", "correlation", "returns", "delay", "phasors",
                   "background", "taps", "raw")


@dataclass(eq=False)
class Comparison:
    """The model fitted to a set: parameters, residuals, noise floor and failing bins."""

    set_name: str
    model_effects: list[str]
    fit: Fit
    noise: NoiseFloor
    points: pd.DataFrame
    parameters: dict[str, dict[str, float]]
    uncertainties: dict[str, dict[str, float]]
    _bins: pd.DataFrame | None = None
    #: the model's effect objects, in ``model_effects`` order
    effects: tuple = ()

    @property
    def bins(self) -> pd.DataFrame:
        """Every bin of :func:`residual_bins` (computed on first use)."""
        if self._bins is None:
            self._bins = residual_bins(self.points, self.fit.residual_m, self.noise.sigma_m)
        return self._bins

    @property
    def residual_m(self) -> NDArray[np.float64]:
        return self.fit.residual_m

    @property
    def residual_rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.fit.residual_m ** 2)))

    @property
    def noise_floor_m(self) -> float:
        return self.noise.rms_m

    @property
    def chi2_per_dof(self) -> float:
        return float(self.fit.chi2_per_dof)

    @property
    def failing_bins(self) -> pd.DataFrame:
        return self.bins[self.bins["failing"]].sort_values("z", key=np.abs, ascending=False)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_frames(self) -> int:
        return int(self.points.attrs.get("n_frames", self.points["capture_index"].nunique()))

    def to_json(self) -> dict[str, Any]:
        """The ``compare --json`` document: its documented keys, then ``uncertainties``, counts."""
        fb = [plain_json(row, finite=True)
              for row in self.failing_bins.drop(columns="failing").to_dict("records")]
        return {
            "set": self.set_name,
            "model_effects": list(self.model_effects),
            "parameters": plain_json(self.parameters, finite=True),
            "residual_rms_m": self.residual_rms_m,
            "noise_floor_m": self.noise_floor_m,
            "chi2_per_dof": self.chi2_per_dof,
            "failing_bins": fb,
            "uncertainties": plain_json(self.uncertainties, finite=True),
            "n_frames": self.n_frames,
            "n_points": self.n_points,
            "noise_source": self.noise.source,
        }


def compare_points(points: pd.DataFrame, noise: NoiseFloor, effects: Sequence[Effect], /, *,
                   set_name: str | None = None) -> Comparison:
    """Fit nuisance + ``effects`` to a point table with a known noise floor."""
    terms = [nuisance_term(points), *effect_terms(points, effects)]
    with blas_threads(1):
        fit = fit_model(points, noise.sigma_m, terms)
    params, sig = fit.parameters()
    return Comparison(set_name or points.attrs.get("set", ""), [e.name for e in effects], fit,
                      noise, points, params, sig, effects=tuple(effects))


def compare(source: Any, /, *, effects: Iterable[Any] | str | None = (), params: dict | None = None,
            pipeline: Any = None, max_points_per_frame: int | None = 4096,
            points: pd.DataFrame | None = None, noise: NoiseFloor | None = None,
            calibration: Any = None, executor: Any = None,
            max_rows: int | None = None) -> Comparison:
    """Compare the model (ideal geometry + ``effects`` + nuisance) with a measurement set.

    Parameters
    ----------
    source : MeasurementSet or path
    effects : names, Effect objects, or a comma-separated string
        Built-in names (docs/physics.md section 9) or ``package.module:Class``.
    params : dict, optional
        Parameters per effect name (for effects whose signature depends on them).
    pipeline : PipelineConfig, optional
    max_points_per_frame, max_rows : int or None
        See :func:`points_table`.
    points, noise : optional
        A point table and noise floor already computed for this set (reused by ``--before``).
    calibration : Calibration, optional
        Applied to the set's frames first (:func:`points_table`): the model is then fitted to
        what the calibration leaves.
    executor : tofeval.runner.executors.Executor, optional
        Read the frames on its workers (:func:`points_table`); the same table as without it.

    Returns
    -------
    Comparison
    """
    eff = resolve_effects(effects, params)
    if points is None:
        points = points_table(source, pipeline=pipeline, max_points_per_frame=max_points_per_frame,
                              calibration=calibration, executor=executor, max_rows=max_rows)
    if noise is None:
        points, noise = screen(points, noise_floor(points))
    return compare_points(points, noise, eff)

"""The effect interface: one physical effect = one object, switchable, with typed parameters.

An effect changes the forward model through any of the hooks below (each defaults to "no
change"), and describes its *signature*: how it shows in residuals of measured minus modelled
distance, as columns of a linear(ised) design matrix over a table of measured points. The
diagnosis fits those columns to what a model leaves and ranks effects by what they explain,
without special cases per effect. A user adds an effect by subclassing ``Effect`` in their own
module and naming it as ``"package.module:Class"``; nothing in tofeval changes.

Hooks, in the order the simulator calls them (see ``tofeval.forward`` for the data types):

- ``emitter(e, ctx)``: the emitter position used for light paths (parallax);
- ``correlation(harmonics, ctx)``: the terms of the correlation waveform (wobble);
- ``returns(returns, ctx)``: add or change light paths (multipath, temperature delays);
- ``phasors(phasors, ctx)``: change per-pixel phasors (lens scatter, intensity bias, FPPN);
- ``background(offset_e, ctx)``: unmodulated electrons per sample per tap pair (ambient light);
- ``taps(taps, ctx)``: expected tap electrons -> noisy / clipped electrons (noise, saturation);
- ``raw(raw_dn, ctx)``: after the ADC's gain (quantisation, ADC clipping).

Signature (for compare / diagnose): ``basis(points)`` returns an ``(n, k)`` float array whose
columns, times unknown coefficients, model this effect's contribution to the distance residual
in metres of each point (row of ``points``, a pandas DataFrame with at least the columns
``distance_m`` (measured radial), ``frequency_hz``, ``phase_rad``, ``amplitude_dn``,
``temperature_c``, ``integration_time_us``, ``reflectivity``, ``ambient_w_m2``, ``row``, ``col``,
``ray_x``, ``ray_y``, ``ray_z``), or None when the effect adds no bias (it shows in variance or
masks). ``covariates`` names the columns that must vary for the effect to be identifiable.
``parameters_from_fit(coef)`` turns fitted coefficients back into named parameters.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from tofeval.forward import Context, Harmonic, Phasors, Returns, Taps


class NoParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Effect:
    """Base class of every physical effect. Subclasses set ``name`` and ``Params``."""

    name: ClassVar[str] = "effect"
    Params: ClassVar[type[BaseModel]] = NoParams
    #: columns of the point table that must vary for ``basis`` to be identifiable
    covariates: ClassVar[tuple[str, ...]] = ()
    #: one line: how the effect shows in residuals (physics.md section 9)
    signature: ClassVar[str] = ""

    def __init__(self, params: BaseModel | dict[str, Any] | None = None) -> None:
        if params is None:
            params = self.Params()
        elif isinstance(params, dict):
            params = self.Params(**params)
        self.params = params

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"

    # ---- forward hooks (identity by default) -------------------------------------------------
    def emitter(self, e: NDArray[np.float64], ctx: Context) -> NDArray[np.float64]:
        return e

    def correlation(self, harmonics: list[Harmonic], ctx: Context) -> list[Harmonic]:
        return harmonics

    def returns(self, returns: Returns, ctx: Context) -> Returns:
        return returns

    def phasors(self, phasors: Phasors, ctx: Context) -> Phasors:
        return phasors

    def background(self, offset_e: NDArray[np.float64], ctx: Context) -> NDArray[np.float64]:
        return offset_e

    def taps(self, taps: Taps, ctx: Context) -> Taps:
        return taps

    def raw(self, raw_dn: NDArray[np.float64], ctx: Context) -> NDArray[np.float64]:
        return raw_dn

    # ---- signature ---------------------------------------------------------------------------
    def basis(self, points: Any) -> NDArray[np.float64] | None:
        """Design columns (n, k) of this effect's distance bias, or None (no bias)."""
        return None

    def parameters_from_fit(self, coef: NDArray[np.float64]) -> dict[str, float]:
        return {f"c{i}": float(v) for i, v in enumerate(np.atleast_1d(coef))}

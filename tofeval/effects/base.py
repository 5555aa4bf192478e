"""The effect interface: one physical effect = one object, switchable, with typed parameters.

An effect changes the forward model through any of the hooks below (each defaults to "no
change"), and describes its *signature*: how it shows in residuals of measured minus modelled
distance, as columns of a linear(ised) design matrix over a table of measured points. The
diagnosis fits those columns to what a model leaves and ranks effects by what they explain,
without special cases per effect. A user adds an effect by subclassing ``Effect`` in their own
module and naming it as ``"package.module:Class"``; nothing in tofeval changes.

Hooks, in the order the simulator calls them (see ``tofeval.sim.forward`` for the data types):

- ``emitter(e, ctx)``: the emitter position used for light paths (parallax);
- ``correlation(harmonics, ctx)``: the terms of the correlation waveform (wobble);
- ``returns(returns, ctx)``: add or change light paths (multipath, per-pixel delays);
- ``delay(delay_m, ctx)``: an electronic delay common to every light path, as path length in m
  (temperature drift, integration-time offset); the simulator adds the sum (and the conditions'
  internal ``delay_s``) to every path after all ``returns`` hooks, so the paths those hooks
  see carry only their own delays. Keeping it apart lets a sweep of module temperature reuse
  the light paths;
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

Extensions used by ``tofeval.fit.compare`` / ``tofeval.fit.diagnose`` (all optional, backward
compatible: an effect that defines only ``basis`` keeps working):

- the point table also holds (``tofeval.fit.points.points_table`` documents every column):
  ``model_distance_m`` (ideal radial distance of the point, from the capture's scene),
  ``model_phase_rad`` (the ideal wrapped phase of this frequency), ``model_path_m`` (ideal light
  path emitter -> scene -> camera, including ``delay_ns``), ``emitter_x_m``, ``emitter_y_m``,
  ``emitter_z_m`` (the emitter position the set declares), ``frequency_index``, ``frame``,
  ``capture_index``, ``capture_distance_m`` (captures.csv ``distance_m``), ``delay_ns``,
  ``tilt_x_deg``, ``tilt_y_deg``, ``scene``, ``material``, ``amplitude_smooth_dn`` (amplitude
  with its noise averaged down: use it, not ``amplitude_dn``, in a basis), and image-content
  columns: ``neighbour_delta_m``, ``depth_step_m``, ``neighbour_phasor_re/_im`` (depth edges),
  ``halo<k>_re/_im`` (the frame's own light blurred at four widths: stray light). A basis must
  not be built from the measured phase of the point itself (``phase_rad``): its noise is the
  residual's, and a column that carries it "explains" noise (use ``model_phase_rad``);
- ``groups(points)`` returns integer labels ``(n,)``: one free distance offset per distinct label
  (fixed effects, e.g. one per pixel), or None. Labels < 0 mean "no offset for this point". This
  is how an effect with thousands of free offsets (a per-pixel pattern) is fitted without a
  dense column per offset. ``group_parameters(offsets_m)`` summarises the fitted offsets;
- ``identifiable(points)`` says whether the set can identify the effect at all (default: every
  column in ``covariates`` takes more than one value); effects override it where "varies" needs
  a condition held fixed (``intensity_bias``: amplitude at a fixed distance);
- ``separating_hint``: one line telling which capture separates this effect from look-alikes;
- ``delays_light`` and ``reads_demod_phase``: the demodulator's nonlinearity (the wobble) acts
  on the phase of the light it receives, which every electronic or per-pixel delay has already
  moved (temperature drift, integration-time offset, FPPN; the nuisance offset and scale too).
  A basis that depends on that phase (``reads_demod_phase``) reads the column
  ``DEMOD_PHASE_COLUMN`` (``demod_phase_rad``): during a fit it is ``model_phase_rad`` plus the
  phase of the bias the model's ``delays_light`` terms fitted, and the fit is repeated until
  that phase stops moving (:func:`tofeval.fit.least_squares.fit_model`);
- ``nonlinear`` with ``basis_at(points, coef)`` and ``predict(points, coef)``: an effect whose
  bias is not linear in its parameters (``parallax``: the emitter position; ``flying_pixels``,
  ``lens_scatter``: mixing fractions) is refined by
  Gauss-Newton: ``basis`` gives the starting linearisation, then the bias is re-linearised at
  the current parameters ``coef[:k']`` (``k'`` the number of columns ``basis_at`` returns).

Correction (``compare --calibration-out``; optional): ``correction(coef, cov, offsets)`` says how
the fitted parameters become a correction that ``tofeval process`` applies to NEW frames, as an
:class:`Inverse` (the fitted bias as a function of what a new frame carries), or None. ``coef``
and ``cov`` are the fitted coefficients of ``basis`` and their covariance; ``offsets`` the
fitted ``groups`` offsets (:class:`GroupOffsets`, None without ``groups``). Three kinds, each
with a constructor:

- :meth:`Inverse.polynomial`: per frequency, a polynomial without constant in
  ``t = (g(x) - centre) / half_range`` of one covariate ``x`` (``g``: ``identity``, ``log10``
  or ``ln``), the columns of :func:`polynomial_columns` under :func:`per_frequency`. ``x`` is
  ``amplitude_dn`` (each point's own amplitude at that frequency) or a condition of the frame
  (a captures.csv column: ``temperature_c``, ``integration_time_us``, ``ambient_w_m2``, ...);
- :meth:`Inverse.pixel_map`: one offset per (pixel, frequency), with its uncertainty;
- :meth:`Inverse.phase_series`: a Fourier series of the phase the demodulator sees (the
  wobble), turned into a table of the measured phase.

Every kind is a delay of the light (``d_cor = d_meas - bias``, per frequency, before the
unwrapping; the wobble first, at the measured phase). An effect without an inverse for a new
scene (its bias depends on the scene itself: multipath, lens scatter) returns None and says in
``reduced_by`` which capture mode reduces it instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from tofeval.sim.forward import Context, Harmonic, Phasors, Returns, Taps

#: the point-table column of the phase the demodulator sees (``reads_demod_phase``): present
#: while a fit evaluates such a basis, else the basis falls back to ``model_phase_rad``
DEMOD_PHASE_COLUMN = "demod_phase_rad"


class NoParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GroupOffsets(NamedTuple):
    """The fitted fixed offsets of an effect's ``groups``: one entry per distinct label."""

    labels: NDArray[np.int64]
    offset_m: NDArray[np.float64]
    #: standard uncertainty of each offset (m): from the weights of its own points, scaled
    #: like the fit's covariance by max(1, chi2 / dof)
    sigma_m: NDArray[np.float64]


#: transforms of a polynomial correction's covariate
TRANSFORMS = ("identity", "log10", "ln")


@dataclass(frozen=True, eq=False)
class Inverse:
    """What :meth:`Effect.correction` returns: the fitted bias as data a new frame is corrected
    with (every kind is a delay, subtracted from each frequency's phase; see the module
    docstring). Build one with :meth:`polynomial`, :meth:`pixel_map` or :meth:`phase_series`.

    Frequencies are indexed as the fit indexes them (``frequency_index``: 0 the highest).
    """

    kind: Literal["polynomial", "pixel_map", "phase_series"]
    #: polynomial: ``(n_freq, degree)`` m per unit ``t^k``; pixel_map: ``(n,)`` offsets (m);
    #: phase_series: ``(n_freq, 2 len(orders))`` rad (``sin``, ``cos`` of each order)
    coef: NDArray[np.float64]
    #: covariance of ``coef.ravel()`` (polynomial, phase_series); None for a pixel map
    cov: NDArray[np.float64] | None = None
    covariate: str = ""
    transform: str = "identity"
    centre: float = 0.0
    half_range: float = 1.0
    orders: tuple[int, ...] = ()
    rows: NDArray[np.int64] | None = None
    cols: NDArray[np.int64] | None = None
    frequency_index: NDArray[np.int64] | None = None
    sigma_m: NDArray[np.float64] | None = None

    @classmethod
    def polynomial(cls, covariate: str, coef, cov, *, centre: float, half_range: float,
                   transform: str = "identity") -> Inverse:
        """``bias_f(x) = sum_k coef[f, k - 1] t^k`` (k = 1 .. K), ``t = (g(x) - centre) /
        half_range``. ``coef`` is ``(n_freq, K)``: the fitted coefficients of
        ``per_frequency(points, polynomial_columns(g(x), K)[0])`` reshaped, and ``cov`` their
        covariance ``(n_freq K, n_freq K)`` in that order."""
        if transform not in TRANSFORMS:
            raise ValueError(f"transform {transform!r} is not one of {TRANSFORMS}")
        c = np.atleast_2d(np.asarray(coef, dtype=np.float64))
        return cls("polynomial", c, np.asarray(cov, dtype=np.float64), covariate=covariate,
                   transform=transform, centre=float(centre), half_range=float(half_range))

    @classmethod
    def pixel_map(cls, rows, cols, frequency_index, offset_m, sigma_m) -> Inverse:
        """One offset (m) and its uncertainty per (row, col, frequency_index) entry."""
        return cls("pixel_map", np.asarray(offset_m, dtype=np.float64),
                   rows=np.asarray(rows, dtype=np.int64), cols=np.asarray(cols, dtype=np.int64),
                   frequency_index=np.asarray(frequency_index, dtype=np.int64),
                   sigma_m=np.asarray(sigma_m, dtype=np.float64))

    @classmethod
    def phase_series(cls, orders, coef_rad, cov) -> Inverse:
        """``w_f(psi) = sum_i coef[f, 2i] sin(orders[i] psi) + coef[f, 2i + 1] cos(...)`` (rad),
        ``psi`` the phase the demodulator sees."""
        return cls("phase_series", np.atleast_2d(np.asarray(coef_rad, dtype=np.float64)),
                   np.asarray(cov, dtype=np.float64), orders=tuple(int(o) for o in orders))


class Effect:
    """Base class of every physical effect. Subclasses set ``name`` and ``Params``."""

    name: ClassVar[str] = "effect"
    Params: ClassVar[type[BaseModel]] = NoParams
    #: columns of the point table that must vary for ``basis`` to be identifiable
    covariates: ClassVar[tuple[str, ...]] = ()
    #: one line: how the effect shows in residuals (docs/physics.md section 9)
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

    def delay(self, delay_m: float, ctx: Context) -> float:
        return delay_m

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

    #: one line: the capture that separates this effect from look-alikes (reports)
    separating_hint: ClassVar[str] = ""
    #: False: ``diagnose`` tests it only when named (``--candidates``), not among the catalog's
    #: default candidates (an effect whose signature would enter every set's diagnosis)
    default_candidate: ClassVar[bool] = True
    #: True when ``basis`` is only a linearisation about zero: the fit then refines the
    #: parameters by Gauss-Newton with ``basis_at`` and ``predict``
    nonlinear: ClassVar[bool] = False
    #: True when the bias is a delay of the light before the demodulator (an electronic or a
    #: pixel's delay): the phase it sees moves with it
    delays_light: ClassVar[bool] = False
    #: True when ``basis`` is a function of the phase the demodulator sees
    #: (``DEMOD_PHASE_COLUMN``), not of the ideal phase alone
    reads_demod_phase: ClassVar[bool] = False

    def basis_at(self, points: Any, coef: NDArray[np.float64]) -> NDArray[np.float64]:
        """Jacobian ``(n, k')`` of the bias at the parameters ``coef[:k']`` (nonlinear effects)."""
        return self.basis(points)

    def predict(self, points: Any, coef: NDArray[np.float64]) -> NDArray[np.float64]:
        """The exact bias (m) for parameters ``coef`` (nonlinear effects; default: linear)."""
        b = self.basis(points)
        return np.zeros(len(points)) if b is None else b @ np.asarray(coef, dtype=np.float64)

    def groups(self, points: Any) -> NDArray[np.int64] | None:
        """Fixed-effect labels ``(n,)`` (one free offset per label, < 0: none), or None."""
        return None

    def group_parameters(self, offsets_m: NDArray[np.float64]) -> dict[str, float]:
        """Named summary of the fitted per-label offsets (m) of ``groups``."""
        off = np.asarray(offsets_m, dtype=np.float64)
        off = off[np.isfinite(off)]
        if off.size == 0:
            return {"n_groups": 0.0}
        rms = float(np.sqrt(np.mean((off - off.mean()) ** 2)))
        return {"n_groups": float(off.size), "rms_m": rms}

    def identifiable(self, points: Any) -> bool:
        """Can this set identify the effect? Default: every covariate takes more than one value."""
        return all(_varies(points, name) for name in self.covariates)

    #: one line, for an effect without ``correction``: the capture mode that reduces it
    reduced_by: ClassVar[str] = ""

    def correction(self, coef: NDArray[np.float64], cov: NDArray[np.float64],
                   offsets: GroupOffsets | None) -> Inverse | None:
        """The fitted bias as a correction of new frames (:class:`Inverse`), or None: no
        inverse (the default). Called after a fit, with this effect's fitted ``basis``
        coefficients, their covariance and its fitted ``groups`` offsets."""
        return None


def phases_cover(points: Any, /, *, multiple: int, min_eighths: int) -> bool:
    """Whether ``multiple`` times the ideal phase of every frequency covers at least
    ``min_eighths`` of the 8 eighths of the circle, from at least 3 distances or internal
    delays (a single plane's spread of radial distance over the image alone is confounded with
    a fixed pixel pattern): what a signature periodic in the phase needs."""
    key = "model_phase_rad" if "model_phase_rad" in points else "phase_rad"
    if key not in points:
        return False
    phase = np.asarray(points[key], dtype=np.float64)
    fi = frequency_index(points)
    ok = np.isfinite(phase)
    for j in np.unique(fi):
        sel = ok & (fi == j)
        bins = np.unique(np.floor(np.mod(multiple * phase[sel], 2 * np.pi) / (np.pi / 4)))
        if bins.size < min_eighths:
            return False
    for name in ("capture_distance_m", "delay_ns"):
        if name in points:
            d = np.asarray(points[name], dtype=np.float64)
            if np.unique(np.round(d[np.isfinite(d)], 6)).size >= 3:
                return True
    return False


def _varies(points: Any, name: str) -> bool:
    """True when column ``name`` of the point table exists and takes more than one value."""
    if name not in points:
        return False
    col = points[name]
    values = np.asarray(col)
    if values.dtype.kind in "fc":
        finite = values[np.isfinite(values)]
        if finite.size < 2:
            return False
        spread = float(finite.max() - finite.min())
        return spread > 1e-9 * max(1.0, float(np.abs(finite).max()))
    return int(col.nunique()) > 1


# ---- helpers for flexible signatures (used by the built-in effects' ``basis``) ------------------

def frequency_index(points: Any) -> NDArray[np.int64]:
    """Index of each point's modulation frequency among the table's sorted-descending ones."""
    if "frequency_index" in points:
        return np.asarray(points["frequency_index"], dtype=np.int64)
    f = np.asarray(points["frequency_hz"], dtype=np.float64)
    uniq = np.unique(f)[::-1]
    return np.searchsorted(-uniq, -f).astype(np.int64)


def per_frequency(points: Any, columns: NDArray[np.float64]) -> NDArray[np.float64]:
    """Give every frequency its own copy of ``columns`` ``(n, k)``: ``(n, k * n_freq)``.

    Column ``j * k + i`` is column ``i`` on the points of frequency ``j`` and 0 elsewhere, so the
    fitted coefficients may differ between frequencies (effects that are delays in some cameras
    and phase offsets in others).
    """
    cols = np.asarray(columns, dtype=np.float64)
    if cols.ndim == 1:
        cols = cols[:, None]
    idx = frequency_index(points)
    n_f = int(idx.max()) + 1 if idx.size else 1
    out = np.zeros((cols.shape[0], cols.shape[1] * n_f))
    for j in range(n_f):
        sel = idx == j
        out[sel, j * cols.shape[1]:(j + 1) * cols.shape[1]] = cols[sel]
    return out


def polynomial_columns(x: NDArray[np.float64],
                       degree: int) -> tuple[NDArray[np.float64], float, float]:
    """Columns ``t, t^2, ..., t^degree`` of ``t = (x - centre) / half_range`` (no constant).

    The degree is capped at (number of distinct finite values - 1). Returns the columns and the
    ``(centre, half_range)`` used, so that coefficients can be turned back into slopes.
    """
    x = np.asarray(x, dtype=np.float64)
    finite = x[np.isfinite(x)]
    if finite.size == 0:
        return np.zeros((x.size, 0)), 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) if hi > lo else 1.0
    n_unique = np.unique(np.round(finite, 12)).size
    degree = max(0, min(int(degree), n_unique - 1))
    t = np.where(np.isfinite(x), (x - centre) / half, 0.0)
    cols = (np.column_stack([t ** k for k in range(1, degree + 1)]) if degree
            else np.zeros((x.size, 0)))
    return cols, centre, half

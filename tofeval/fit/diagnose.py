"""Which physical effect does the model lack? (``tofeval diagnose SET --effects a,b``)

Every effect of the catalog (docs/physics.md section 9: ``tofeval.effects.REGISTRY``, plus any
``package.module:Class`` candidates) that the model lacks is fitted, together with the model,
to the set's point table (``tofeval.fit.compare``), and scored four ways:

- ``explained_fraction``: the fraction of the model's EXCESS residual (beyond the noise floor)
  that the candidate removes on HELD-OUT conditions: the repeat groups (conditions) are split
  into folds, the candidate is fitted on the other folds and predicts the held-out one (never a
  split by pixel: a per-pixel offset must predict conditions it has not seen);
- ``delta_bic``: ``BIC(model + candidate) - BIC(model)`` with ``BIC = chi^2 + k ln n``, chi^2
  computed with the measured noise floor (negative: the candidate is supported);
- ``p_value``: F test of the candidate's chi^2 reduction against the within-repeat noise
  variance (chi^2 test with the noise floor when the set has no repeats);
- ``identifiable``: does the set vary what the candidate needs (``Effect.identifiable``)?

Verdicts (the thresholds are calibrated per set):

- ``consistent``: neither the global test (between-condition residual against the
  within-repeat noise, an F test) nor any candidate's test is significant at the level alpha*
  chosen so that a CORRECT model is flagged in 2 % of sets (at most 5 %, with margin). alpha*
  comes from a parametric bootstrap of the whole family of test statistics under the fitted
  model with
  Gaussian noise of the measured sigmas; because every statistic is a quadratic form of the
  noise, each bootstrap draw is made exactly in the space of the design's sufficient statistics
  (``D^T e ~ N(0, D^T D)``; the rest of the between-condition chi^2 and the within chi^2 as
  independent chi^2 draws), so thousands of draws cost milliseconds. alpha* is never below the
  Bonferroni level (target rate) / (number of tests), valid under any dependence.
- ``missing_effect``: the top candidate is significant, explains at least
  ``hold_fraction`` (25 %) of the excess on held-out conditions, and clearly beats the runner-up
  (it explains something the runner-up cannot: an F test of the top given the runner-up; or the
  two explain the same but the runner-up needs over three times as many parameters).
- ``ambiguous``: the top two cannot be told apart with this set (each adds nothing significant
  given the other, similar complexity); the report names them and the capture that separates them.
- ``unexplained``: significant residual that no candidate explains; ``depends_on`` names the
  variables the residual depends on most (share of the excess residual sum of squares that a
  step function of the variable explains).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy import stats

from tofeval.effects import REGISTRY, Effect, effect_class
from tofeval.fit.binning import bin_codes, numeric_values
from tofeval.fit.compare import Comparison, compare_points, resolve_effects
from tofeval.fit.least_squares import (
    Term,
    absorb,
    column_norms,
    demod_phase_column,
    drop_absorbed,
    effect_terms,
    fe_components,
    solve_gram,
    user_call,
)
from tofeval.fit.noise_floor import NoiseFloor, noise_floor, screen
from tofeval.fit.points import points_table
from tofeval.fit.threads import blas_threads
from tofeval.progress import current

__all__ = ["CandidateScore", "Diagnosis", "catalog_candidates", "depends_on", "diagnose",
           "diagnose_points"]

VERDICTS = ("consistent", "missing_effect", "ambiguous", "unexplained")
#: the lowest attainable share of the held-out excess a random effect is granted
ATTAINABLE_FLOOR = 0.5
_PAIR_ALPHA = 0.01  # level of the pairwise "does the top add to the runner-up" tests
_COMPLEXITY_RATIO = 3.0  # a look-alike with > 3x the parameters loses on parsimony


@dataclass
class CandidateScore:
    """How well one candidate effect explains what the model leaves."""

    effect: str
    explained_fraction: float = 0.0
    delta_bic: float = 0.0
    p_value: float = 1.0
    identifiable: bool = False
    parameters: dict[str, float] = field(default_factory=dict)
    rankable: bool = True  # has a signature (a bias); noise-only effects do not
    k: int = 0  # effective number of parameters it adds
    delta_chi2: float = 0.0
    hint: str = ""
    covariates: tuple[str, ...] = ()
    #: why the set cannot test this candidate (not identifiable), or ""
    note: str = ""
    #: the share of the held-out excess that the candidate could explain at best: below 1 for a
    #: random effect (fppn) whose held-out conditions see pixels the fit never saw (their own
    #: part, of the fitted variance, no model predicts); the verdict's "nearly all" is of this
    attainable_fraction: float = 1.0

    def to_json(self) -> dict[str, Any]:
        return {"effect": self.effect,
                "explained_fraction": _finite(self.explained_fraction),
                "delta_bic": _finite(self.delta_bic),
                "p_value": _finite(self.p_value, 1.0),
                "identifiable": bool(self.identifiable),
                **({"note": self.note} if self.note else {}),
                **({"attainable_fraction": _finite(self.attainable_fraction, 1.0)}
                   if self.attainable_fraction < 1.0 else {}),
                "parameters": {k: float(v) for k, v in self.parameters.items()
                               if isinstance(v, int | float | np.floating) and math.isfinite(v)}}


def _finite(v: float, default: float = 0.0) -> float:
    v = float(v)
    return v if math.isfinite(v) else default


@dataclass
class Diagnosis:
    """The result of :func:`diagnose` (``to_json``: the documented keys of ``diagnose --json``)."""

    set_name: str
    model_effects: list[str]
    n_frames: int
    n_points: int
    noise_floor_m: float
    residual_rms_m: float
    chi2_per_dof: float
    verdict: str
    ranking: list[CandidateScore]
    depends_on: list[tuple[str, float]]
    alpha: float  # calibrated significance level
    p_global: float
    message: str
    #: top, runner-up, p(top given runner-up), p(runner-up given top)
    pair: tuple[str, str, float, float] | None = None
    comparison: Comparison | None = None
    noise_source: str = "repeats"
    n_conditions: int = 0
    n_folds: int = 0
    #: columns of the standardised design held beside the point table ([y | model | every
    #: dense candidate]): with the table's, what the diagnosis holds per point row
    n_design_columns: int = 0

    def to_json(self) -> dict[str, Any]:
        """The ``diagnose --json`` document, exactly its documented keys."""
        return {
            "set": self.set_name,
            "model_effects": list(self.model_effects),
            "n_frames": int(self.n_frames),
            "n_points": int(self.n_points),
            "noise_floor_m": float(self.noise_floor_m),
            "residual_rms_m": float(self.residual_rms_m),
            "chi2_per_dof": _finite(self.chi2_per_dof),
            "verdict": self.verdict,
            "ranking": [c.to_json() for c in self.ranking],
            "depends_on": [{"variable": v, "score": float(s)} for v, s in self.depends_on],
        }

    @property
    def top(self) -> CandidateScore | None:
        return self.ranking[0] if self.ranking else None


# ------------------------------------------------------------------------------------------------
# candidates
# ------------------------------------------------------------------------------------------------

def catalog_candidates(model_effects: Sequence[str], extra: Iterable[Any] = (), /) -> list[Effect]:
    """Every catalog effect not in the model (but those that are candidates only when named:
    ``Effect.default_candidate``), then the extra ones (names or Effect objects)."""
    # multipath and lens_scatter register themselves when imported
    for mod in ("tofeval.effects.multipath", "tofeval.effects.lens_scatter"):
        with contextlib.suppress(ImportError):
            __import__(mod)
    have = set(model_effects)
    out: list[Effect] = [cls() for name, cls in REGISTRY.items()
                         if name not in have and getattr(cls, "default_candidate", True)]
    for e in extra:
        eff = e if isinstance(e, Effect) else effect_class(e, source="--candidates")()
        if eff.name not in have and eff.name not in {c.name for c in out}:
            out.append(eff)
    return out


# ------------------------------------------------------------------------------------------------
# the engine: sufficient statistics of the standardised design
# ------------------------------------------------------------------------------------------------

class _Design:
    """Standardised, base-absorbed design ``D = [base | candidate blocks]`` and its fold Grams.

    Rows are sorted by fold, so that every fold is a contiguous slice (no copies).
    """

    def __init__(self, y, d, n_base, slices, fold_bounds):
        self.y = y
        self.d = d
        self.n_base = n_base
        self.slices = slices  # name -> slice of D's columns
        self.p = d.shape[1]
        n_folds = len(fold_bounds) - 1
        self.gram_f = np.zeros((n_folds, self.p, self.p))
        self.rhs_f = np.zeros((n_folds, self.p))
        self.ss_f = np.zeros(n_folds)
        for f in range(n_folds):
            a, b = fold_bounds[f], fold_bounds[f + 1]
            df = d[a:b]
            yf = y[a:b]
            self.gram_f[f] = df.T @ df
            self.rhs_f[f] = df.T @ yf
            self.ss_f[f] = float(yf @ yf)
        self.gram = self.gram_f.sum(axis=0)
        self.rhs = self.rhs_f.sum(axis=0)
        self.ss = float(self.ss_f.sum())

    def block(self, name: str) -> NDArray[np.float64]:
        return self.d[:, self.slices[name]]

    def cols(self, names: Sequence[str]) -> NDArray[np.intp]:
        idx = list(range(self.n_base))
        for n in names:
            sl = self.slices[n]
            idx += list(range(sl.start, sl.stop))
        return np.asarray(idx, dtype=np.intp)

    def chi2(self, names: Sequence[str]) -> tuple[float, int, NDArray[np.float64]]:
        idx = self.cols(names)
        beta, _, rank = solve_gram(self.gram[np.ix_(idx, idx)], self.rhs[idx], inverse=False)
        chi2 = self.ss - 2 * beta @ self.rhs[idx] + beta @ self.gram[np.ix_(idx, idx)] @ beta
        return float(chi2), rank, beta

    def cv_ss(self, names: Sequence[str]) -> float:
        """Held-out chi^2: each fold predicted by the fit to the other folds."""
        idx = self.cols(names)
        ix = np.ix_(idx, idx)
        total = 0.0
        for f in range(len(self.ss_f)):
            g = self.gram[ix] - self.gram_f[f][ix]
            b = self.rhs[idx] - self.rhs_f[f][idx]
            beta, _, _ = solve_gram(g, b, inverse=False)
            total += self.ss_f[f] - 2 * beta @ self.rhs_f[f][idx] + beta @ self.gram_f[f][ix] @ beta
        return float(total)


def _fold_of_groups(groups: NDArray[np.int64], n_folds: int, seed: int) -> NDArray[np.int64]:
    """Assign whole conditions (repeat groups) to folds, at random but balanced."""
    uniq = np.unique(groups)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(uniq.size)
    fold_of = np.empty(uniq.size, np.int64)
    fold_of[perm] = np.arange(uniq.size) % n_folds
    return fold_of[np.searchsorted(uniq, groups)]


def _within(e: NDArray[np.float64], cells: NDArray[np.int64]) -> tuple[float, int]:
    """Within-cell sum of squares of the standardised residual and its degrees of freedom."""
    n_c = int(cells.max()) + 1
    cnt = np.bincount(cells, minlength=n_c)
    mean = np.bincount(cells, weights=e, minlength=n_c) / np.maximum(cnt, 1)
    multi = cnt[cells] >= 2
    ss = float(np.sum((e[multi] - mean[cells[multi]]) ** 2))
    return ss, int(np.sum(cnt[cnt >= 2] - 1))


def _f_p(delta_chi2: float, k: int, within: float, df_within: int) -> float:
    if k <= 0:
        return 1.0
    if df_within <= 0:
        return float(stats.chi2.sf(max(delta_chi2, 0.0), k))
    f = (max(delta_chi2, 0.0) / k) / (within / df_within)
    return float(stats.f.sf(f, k, df_within))


# ------------------------------------------------------------------------------------------------
# depends_on
# ------------------------------------------------------------------------------------------------

def depends_on(points: pd.DataFrame, e_std: NDArray[np.float64], /, *,
               dof: float | None = None) -> list[tuple[str, float]]:
    """Which variables the residual depends on, strongest first.

    ``score`` is the share of the excess residual sum of squares (standardised, beyond its
    noise expectation) that a step function of the variable explains, less the step
    function's own noise expectation (its number of bins - 1), in [0, 1]. A variable with one
    value per condition (a captures.csv column) can only group the conditions, and b groups of
    n conditions take (b - 1) / (n - 1) of a between-condition excess by chance: its score is
    the share beyond that chance, rescaled to [0, 1] (a logged column that is random per
    condition scores near 0, not near 1). A numeric variable is also scored by a straight line
    in it (one parameter; chance 1 / (n - 1)), and keeps the better of the two: a bias linear
    in a value logged once per condition (a laser current) is found with few conditions.

    Variables: the captures.csv columns the set varies (``distance_m`` ... ``material``,
    ``scene``, ``frame`` and every column the bench logged besides them), ``amplitude``,
    ``row``, ``col``, ``frequency``.
    """
    from tofeval.fit.binning import condition_variables

    e = np.asarray(e_std, dtype=np.float64)
    n = e.size
    excess = float(e @ e) - (n if dof is None else dof)
    names = [v for v in (*condition_variables(points), "frame")
             if v in points.columns or v == "distance_m"]
    names += ["amplitude", "row", "col", "frequency"]
    cond = (pd.factorize(np.asarray(points["repeat_group"]))[0] if "repeat_group" in points
            else None)
    n_cond = 0 if cond is None else int(cond.max()) + 1
    out = []
    for var in names:
        if var == "frame" and "frame" not in points:
            continue
        try:
            codes, bins = bin_codes(points, var)
        except KeyError:
            continue
        nb = len(bins)
        if nb < 2:
            continue
        cnt = np.bincount(codes, minlength=nb)
        s = np.bincount(codes, weights=e, minlength=nb)
        ok = cnt > 0
        between = float(np.sum(s[ok] ** 2 / cnt[ok])) - (ok.sum() - 1)
        score = between / excess if excess > 0 else 0.0
        x = numeric_values(points, var)
        trend = 0.0
        if x is not None and excess > 0:  # a straight line in the variable: one parameter
            fin = np.isfinite(x)
            xc = x[fin] - np.mean(x[fin]) if fin.any() else x[fin]
            sxx = float(xc @ xc)
            if sxx > 0:
                trend = (float(e[fin] @ xc) ** 2 / sxx - 1.0) / excess
        if cond is not None and _per_condition(codes, cond, n_cond):
            # a variable that is one value per condition can only split the conditions: a
            # random split into b groups takes (b - 1) / (n_cond - 1) of an excess that lives
            # between conditions by chance, a straight line 1 / (n_cond - 1); the score is
            # what it takes beyond that
            score = _beyond_chance(score, (int(ok.sum()) - 1) / max(n_cond - 1, 1))
            trend = _beyond_chance(trend, 1.0 / max(n_cond - 1, 1))
        out.append((var, float(np.clip(max(score, trend), 0.0, 1.0))))
    out.sort(key=lambda t: -t[1])
    return out


def _beyond_chance(share: float, chance: float) -> float:
    return (share - chance) / (1.0 - chance) if chance < 1.0 else 0.0


def _per_condition(codes: NDArray[np.int64], cond: NDArray[np.int64], n_cond: int) -> bool:
    """Whether a variable's bin is the same for every point of each condition."""
    lo = np.full(n_cond, np.iinfo(np.int64).max)
    hi = np.full(n_cond, np.iinfo(np.int64).min)
    np.minimum.at(lo, cond, codes)
    np.maximum.at(hi, cond, codes)
    return bool(np.all(lo == hi))


# ------------------------------------------------------------------------------------------------
# diagnose
# ------------------------------------------------------------------------------------------------

def diagnose(source: Any, /, *, effects: Iterable[Any] | str | None = (),
             candidates: Iterable[Any] | str | None = None, params: dict | None = None,
             pipeline: Any = None, max_points_per_frame: int | None = 4096,
             points: pd.DataFrame | None = None, noise: NoiseFloor | None = None,
             executor: Any = None, max_rows: int | None = None,
             **options: Any) -> Diagnosis:
    """Rank the catalog's effects that the model lacks by what they explain in a set.

    Parameters
    ----------
    source : MeasurementSet or path
    effects : names, Effect objects or comma list
        The model's effects (besides the ideal geometry and the nuisance terms).
    candidates : names, Effect objects or comma list, optional
        Extra candidates (e.g. ``package.module:Class``) besides the built-in catalog.
    params : dict, optional
        Parameters of the model's effects, by name.
    pipeline, max_points_per_frame, points, noise, executor, max_rows
        As in :func:`tofeval.fit.compare.compare`.
    **options
        ``folds`` (5), ``n_boot`` (2000), ``seed`` (0), ``hold_fraction`` (0.25),
        ``chain_fraction`` (0.8), ``false_alarm`` (0.02): see :func:`diagnose_points`.

    Returns
    -------
    Diagnosis
    """
    model = resolve_effects(effects, params)
    if isinstance(candidates, str):
        candidates = [c.strip() for c in candidates.split(",") if c.strip()]
    cands = catalog_candidates([e.name for e in model], candidates or ())
    if points is None:
        points = points_table(source, pipeline=pipeline, max_points_per_frame=max_points_per_frame,
                              executor=executor, max_rows=max_rows)
    if noise is None:
        points, noise = screen(points, noise_floor(points))
    held = [points]  # handed over: the fold-sorted copy replaces it, not beside it
    del points
    return diagnose_points(held, noise, model, cands, **options)


def diagnose_points(points: pd.DataFrame, noise: NoiseFloor, model: Sequence[Effect],
                    candidates: Sequence[Effect], /, *, folds: int = 5, n_boot: int = 2000,
                    seed: int = 0, hold_fraction: float = 0.25, chain_fraction: float = 0.8,
                    false_alarm: float = 0.02) -> Diagnosis:
    """:func:`diagnose` on a point table and noise floor (see the module docstring).

    Parameters
    ----------
    folds : int
        Number of condition folds of the held-out scoring (at most the number of conditions).
    n_boot : int
        Parametric-bootstrap draws that calibrate the significance level.
    seed : int
        Seed of the fold assignment and of the bootstrap.
    hold_fraction : float
        Minimum held-out explained fraction of a ``missing_effect``.
    chain_fraction : float
        The top candidate, alone or with one more candidate, must explain this fraction of the
        excess on held-out conditions; else the residual is ``unexplained`` (a chance
        correlation of a catalog effect with one the catalog lacks explains only part of it).
    false_alarm : float
        Rate at which a correct model is flagged, the target of the bootstrap calibration.
        The default 2 % keeps the required limit (at most 5 %) with margin over a finite number
        of sets: measured over 100 noise-only battery sets, calibrating at 5 % flagged exactly
        5 of them.
    """
    with blas_threads(1):
        return _diagnose_points(points, noise, model, candidates, folds=folds, n_boot=n_boot,
                                seed=seed, hold_fraction=hold_fraction,
                                chain_fraction=chain_fraction, false_alarm=false_alarm)


def _diagnose_points(points, noise, model, candidates, *, folds, n_boot, seed, hold_fraction,
                     chain_fraction, false_alarm) -> Diagnosis:
    if isinstance(points, list):  # from diagnose(): the only reference, freed once sorted
        points = points.pop()
    # rows sorted by held-out fold (whole conditions), so that folds are contiguous slices
    groups = points["repeat_group"].to_numpy(np.int64)
    n = len(points)
    n_cond = int(np.unique(groups).size)
    n_folds = int(min(folds, n_cond)) if n_cond >= 3 else 1
    fold = _fold_of_groups(groups, n_folds, seed) if n_folds > 1 else np.zeros(n, np.int64)
    order = np.argsort(fold, kind="stable")
    if np.any(order != np.arange(n)):
        attrs = dict(points.attrs)
        points = points.iloc[order].reset_index(drop=True)
        points.attrs.update(attrs)
        noise = dataclasses.replace(noise, sigma_m=noise.sigma_m[order], cells=noise.cells[order])
        fold = fold[order]
    fold_of_row = fold
    fold_bounds = np.searchsorted(fold, np.arange(n_folds + 1))

    base = compare_points(points, noise, model)
    w = 1.0 / noise.sigma_m
    # the model's terms linearised at its fitted parameters, and the residual they fit
    r = base.fit.target_m
    base_terms = base.fit.terms
    base_labels = [t.labels for t in base_terms if t.labels is not None]

    # candidate signatures
    scores: dict[str, CandidateScore] = {}
    fe_terms: dict[str, Term] = {}
    cand_terms: dict[str, Term] = {}
    refined_params: dict[str, dict[str, float]] = {}
    dense_names: list[str] = []
    std_blocks: dict[str, NDArray[np.float64]] = {}
    for eff in candidates:
        sc = CandidateScore(eff.name, hint=getattr(eff, "separating_hint", ""),
                            covariates=tuple(getattr(eff, "covariates", ())))
        try:
            sc.identifiable = bool(user_call(eff, "identifiable", points))
        except (KeyError, ValueError, TypeError):
            sc.identifiable = False
        if not sc.identifiable and hasattr(eff, "untestable_reason"):
            sc.note = str(user_call(eff, "untestable_reason", points))
        scores[eff.name] = sc
        if getattr(eff, "reads_demod_phase", False) and "model_phase_rad" in points:
            # at the phase the demodulator sees: the ideal one moved by the model's delays
            with demod_phase_column(points, base.fit.delay_m):
                terms = effect_terms(points, [eff])
        else:
            terms = effect_terms(points, [eff])
        if not terms:
            sc.rankable = False
            continue
        term = terms[0]
        if eff.nonlinear and term.labels is None and term.k:
            term = _at_fitted_shape(points, noise, model, eff, term, refined_params)
        cand_terms[eff.name] = term
        if term.labels is not None:
            fe_terms[eff.name] = term
        else:
            dense_names.append(eff.name)
            # standardised at once and the raw columns dropped (they live on in ``mat`` only)
            std_blocks[eff.name] = term.columns * w[:, None]
            cand_terms[eff.name] = dataclasses.replace(term, columns=np.empty((0, term.k)))
    terms = term = None  # the last candidate's raw columns (up to a third of ``mat``'s size)

    # one standardised matrix [y | base | candidate blocks], the model's fixed effects absorbed
    widths = [1, sum(t.k for t in base_terms), *[cand_terms[nm].k for nm in dense_names]]
    mat = np.empty((n, sum(widths)))
    mat[:, 0] = r * w
    col = 1
    for t in base_terms:
        np.multiply(t.columns, w[:, None], out=mat[:, col:col + t.k])
        col += t.k
    slices = {}
    for nm in dense_names:
        k = cand_terms[nm].k
        # ``mat``'s pages are touched as its blocks are copied in and freed: one copy at a time
        mat[:, col:col + k] = std_blocks.pop(nm)
        slices[nm] = slice(col - 1, col - 1 + k)
        col += k
    if base_labels:  # in place: one matrix of n rows, not three
        norms = column_norms(mat)
        mat = drop_absorbed(norms, absorb(mat, w, base_labels, copy=False), in_place=True)
    y, d = mat[:, 0], mat[:, 1:]
    n_base = widths[1]
    xb = d[:, :n_base]
    design = _Design(y, d, n_base, slices, fold_bounds)
    dense_blocks = {nm: design.block(nm) for nm in dense_names}
    n_fe_base = sum(_n_labels(lab) for lab in base_labels)

    chi2_b, rank_b, beta_b = design.chi2([])
    e_base = y - xb @ beta_b
    within, df_within = _within(e_base, noise.cells) if noise.source == "repeats" else (0.0, 0)
    n_cells = noise.n_cells if noise.source == "repeats" else n
    cv_base = design.cv_ss([]) if n_folds > 1 else chi2_b
    excess_cv = cv_base - n if n_folds > 1 else chi2_b - (n - rank_b - n_fe_base)
    log_n = math.log(n)

    # each candidate, full data and held out
    progress = current()
    scoring = "scoring candidate effects"
    progress.stage(scoring, len(dense_blocks) + len(fe_terms))
    for name in dense_blocks:
        progress.advance(scoring)
        sc = scores[name]
        chi2_c, rank_c, beta = design.chi2([name])
        sc.k = rank_c - rank_b
        sc.delta_chi2 = chi2_b - chi2_c
        sc.delta_bic = -sc.delta_chi2 + sc.k * log_n
        sc.p_value = _f_p(sc.delta_chi2, sc.k, within, df_within)
        cv_c = design.cv_ss([name]) if n_folds > 1 else chi2_c
        sc.explained_fraction = _explained(cv_base, cv_c, excess_cv)
        sl = design.slices[name]
        sc.parameters = refined_params[name] if name in refined_params else dict(user_call(
            cand_terms[name].effect, "parameters_from_fit", beta[-(sl.stop - sl.start):]))
    for name, term in fe_terms.items():
        progress.advance(scoring)
        sc = scores[name]
        res = _fe_candidate(y, xb, w, term, base_labels, fold_of_row, n_folds,
                            term.columns * w[:, None])
        sc.k = res["k"]
        sc.delta_chi2 = chi2_b - res["chi2"]
        sc.delta_bic = -sc.delta_chi2 + sc.k * log_n
        sc.p_value = _f_p(sc.delta_chi2, sc.k, within, df_within)
        if "chi2_exact" in res:
            # a random effect's shrunk fit picks its own smoothness from the data, so its chi^2
            # does not give an exact test: test instead with exact F tests of free offsets per
            # pixel and per structure label (rows, columns: a striped pattern concentrates
            # there), Bonferroni over them
            ps = [_f_p(chi2_b - res["chi2_exact"], res["k_exact"], within, df_within)]
            for lab in getattr(term.effect, "test_labels_", ()):
                c2, kk = _fe_chi2(y, xb, w, base_labels, lab)
                ps.append(_f_p(chi2_b - c2, kk, within, df_within))
            sc.p_value = min(1.0, len(ps) * min(ps))
        sc.explained_fraction = _explained(cv_base, res["cv"], excess_cv) if n_folds > 1 else \
            _explained(chi2_b, res["chi2"], excess_cv)
        if n_folds > 1 and excess_cv > 0 and res["unpredictable"] > 0:
            # floored at a half: the pixel variance is the candidate's own fit, and a chance
            # correlation that it soaks up must not lower the verdict's bar without end
            sc.attainable_fraction = float(np.clip(1.0 - res["unpredictable"] / excess_cv,
                                                   ATTAINABLE_FLOOR, 1.0))
        sc.parameters = dict(user_call(term.effect, "group_parameters", res["offsets"]))

    # the global test and the calibrated level
    tested = [s for s in scores.values() if s.rankable and s.identifiable and s.k > 0]
    if noise.source == "repeats" and df_within > 0:
        df_between = max(n_cells - rank_b - n_fe_base, 1)
        between = max(chi2_b - within, 0.0)
        p_global = float(stats.f.sf((between / df_between) / (within / df_within),
                                    df_between, df_within))
    else:
        df_between = max(n - rank_b - n_fe_base, 1)
        p_global = float(stats.chi2.sf(chi2_b, df_between))
    alpha = _calibrate(design, tested, dense_blocks, rank_b, df_between, df_within,
                       n_boot=n_boot, seed=seed, false_alarm=false_alarm)
    p_min = min([p_global, *[s.p_value for s in tested]])
    flagged = p_min < alpha

    ranking = sorted(scores.values(), key=_rank_key)
    # the top candidate's parameters from the full fit when the screening's linear one is not
    # exact: a nonlinear effect (Gauss-Newton), or one that moves or reads the phase the
    # demodulator sees beside a model effect that reads or moves it (compare.fit_model's
    # repeated fit: a temperature drift screened beside the wobble read 17 % high). A wobble
    # beside no delay but the nuisance offset was screened at the model's phase already.
    top_eff = next((e for e in candidates if ranking and e.name == ranking[0].effect), None)
    coupled = top_eff is not None and (
        (top_eff.delays_light and any(e.reads_demod_phase for e in model))
        or (top_eff.reads_demod_phase and any(e.delays_light for e in model)))
    if top_eff is not None and top_eff.name in refined_params and not coupled:
        ranking[0].parameters = refined_params[top_eff.name]  # fitted during the screening
    elif top_eff is not None and (top_eff.nonlinear or coupled) and ranking[0].rankable \
            and ranking[0].k > 0:
        refined = compare_points(points, noise, [*model, top_eff])
        ranking[0].parameters = dict(refined.parameters.get(top_eff.name, ranking[0].parameters))
    deps = depends_on(points, e_base, dof=n - rank_b - n_fe_base)
    ctx = _Ctx(design, y, xb, w, cand_terms, dense_blocks, base_labels, fold_of_row, n_folds,
               within, df_within, cv_base, excess_cv)
    verdict, message, pair = _verdict(flagged, ranking, alpha, hold_fraction, chain_fraction,
                                      ctx, deps, p_global)
    unsettled = [s.effect for s in ranking if s.parameters.get("converged") == 0.0]
    if unsettled:  # a damped Gauss-Newton that stopped at its cap: said, never silent
        message += (f"; the forward-model fit of {', '.join(unsettled)} did not converge: "
                    "its parameters are not final")
    return Diagnosis(
        set_name=str(points.attrs.get("set", "")), model_effects=[e.name for e in model],
        n_frames=int(points.attrs.get("n_frames", points["capture_index"].nunique())),
        n_points=n, noise_floor_m=noise.rms_m, residual_rms_m=base.residual_rms_m,
        chi2_per_dof=base.chi2_per_dof, verdict=verdict, ranking=ranking, depends_on=deps,
        alpha=alpha, p_global=p_global, message=message, pair=pair, comparison=base,
        noise_source=noise.source, n_conditions=n_cond, n_folds=n_folds,
        n_design_columns=int(sum(widths)))


def _at_fitted_shape(points, noise, model, eff: Effect, term: Term,
                     refined_params: dict[str, dict[str, float]]) -> Term:
    """A nonlinear candidate screened at its fitted parameters, not only at its linearisation.

    The signature's columns (``basis``) are the bias linearised about zero parameters; an
    effect far from that point (a corner's one-bounce light: ``arg(1 + a rho)`` with
    ``|rho|`` ~ 0.5) fits only part of its own bias there. The effect is fitted to the data by
    the damped Gauss-Newton of :func:`compare_points`, and its exact bias at the fitted
    parameters joins its columns (one more column, counted in its k): the screening then sees
    the effect as the forward model predicts it. A fit that did not converge keeps the
    linearisation alone and says so in its parameters (``converged`` 0).
    """
    try:
        refined = compare_points(points, noise, [*model, eff])
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return term
    params = dict(refined.parameters.get(eff.name, {}))
    converged = bool(getattr(refined.fit, "converged", True))
    params["converged"] = 1.0 if converged else 0.0
    params["iterations"] = float(getattr(refined.fit, "iterations", 0))
    refined_params[eff.name] = params
    if not converged:
        return term
    fitted = next(t for t in refined.fit.terms if t.effect is eff)
    theta = refined.fit.coef[fitted.name]
    shape = np.asarray(user_call(eff, "predict", points, theta), dtype=np.float64)
    if not np.all(np.isfinite(shape)) or not np.any(shape):
        return term
    user_call(eff, "basis", points)  # the effect's own state back to its screening columns
    return Term(term.name, np.column_stack([term.columns, shape]), None, eff,
                (*term.column_names, "fitted_shape"))


def _n_labels(labels: NDArray[np.int64]) -> int:
    lab = np.asarray(labels)
    return int(np.unique(lab[lab >= 0]).size)


def _explained(ss_base: float, ss_cand: float, excess: float) -> float:
    if not (excess > 0):
        return 0.0
    return float((ss_base - ss_cand) / excess)


def _rank_key(s: CandidateScore):
    tier = 0 if (s.rankable and s.identifiable) else (1 if s.rankable else 2)
    return (tier, -round(s.explained_fraction, 4), s.delta_bic, s.effect)


def _fe_candidate(y, xb, w, term: Term, base_labels, fold_of_row, n_folds, extra_dense):
    """Fit base + a fixed-effect candidate (plus its dense columns): chi2, k, held-out SS."""
    labels = [*base_labels, term.labels]
    mat = np.column_stack([y, xb, extra_dense])
    norms = column_norms(mat)
    after = drop_absorbed(norms, absorb(mat, w, labels, copy=False), in_place=True)
    del mat
    ya, xa = after[:, 0], after[:, 1:]
    beta, _, rank = solve_gram(xa.T @ xa, xa.T @ ya, inverse=False)
    e = ya - xa @ beta
    chi2 = float(e @ e)
    rank_b = solve_gram(xb.T @ xb, xb.T @ y, inverse=False)[2]
    n_lab = _n_labels(term.labels)
    k = n_lab + (rank - rank_b)
    rest = y - np.column_stack([xb, extra_dense]) @ beta
    offsets = fe_components(rest, w, [term])[term.name]  # offsets in m
    shrink = getattr(term.effect, "shrink_offsets", None)
    if shrink is not None:
        # a random effect (fppn): the offsets shrunk toward their structure, scored by the
        # effective number of parameters of that smoother, not by one per label
        own = np.asarray(term.labels, dtype=np.int64)
        codes = np.full(own.shape, -1, np.int64)  # in order of appearance, as the offsets
        codes[own >= 0], uniq = pd.factorize(own[own >= 0])
        info = np.bincount(codes[codes >= 0], weights=w[codes >= 0] ** 2, minlength=uniq.size)
        offsets, k_eff = user_call(term.effect, "shrink_offsets", uniq, offsets, info)
        # the folds overwrite what the full data's estimate left on the effect: kept here
        full_components = dict(getattr(term.effect, "components_", {}))
        full_pattern = getattr(term.effect, "pattern_", None)
        e = rest - w * np.where(codes >= 0, offsets[np.maximum(codes, 0)], 0.0)
        exact = {"chi2_exact": chi2, "k_exact": int(k)}
        chi2 = float(e @ e)
        k = max(round(k_eff), 1) + (rank - rank_b)
    cv = 0.0
    unpredictable = 0.0
    predicts_unseen = shrink is not None and hasattr(term.effect, "predict_offsets")
    if n_folds > 1:
        full = np.column_stack([xb, extra_dense])
        for f in range(n_folds):
            tr, te = fold_of_row != f, fold_of_row == f
            m_tr = np.column_stack([y[tr], full[tr]])
            norms = column_norms(m_tr)
            a_tr = drop_absorbed(norms, absorb(m_tr, w[tr], [lab[tr] for lab in labels],
                                               copy=False), in_place=True)
            x_tr = a_tr[:, 1:]
            b_f, _, _ = solve_gram(x_tr.T @ x_tr, x_tr.T @ a_tr[:, 0], inverse=False)
            rest_tr = y[tr] - full[tr] @ b_f
            fe = _fe_lookup(rest_tr, w[tr], term.labels[tr], term.labels[te],
                            shrink=None if shrink is None else
                            (lambda lab, off, inf: user_call(term.effect, "shrink_offsets",
                                                             lab, off, inf)[0]),
                            unseen=None if shrink is None or not hasattr(
                                term.effect, "predict_offsets") else
                            (lambda lab: user_call(term.effect, "predict_offsets", lab)))
            pred = full[te] @ b_f + w[te] * fe
            cv += float(np.sum((y[te] - pred) ** 2))
            lab_tr = term.labels[tr]
            if predicts_unseen and (lab_tr >= 0).any():
                # held-out rows of pixels the fold never saw: their own part (variance
                # tau_u^2 of this fold's estimate, made by the lookup above) cannot be
                # predicted by any model
                lab_te = term.labels[te]
                new = (lab_te >= 0) & ~np.isin(lab_te, lab_tr[lab_tr >= 0])
                tau_u = float(term.effect.components_.get("pixel_sigma_m", 0.0))
                unpredictable += float(np.sum(w[te][new] ** 2)) * tau_u**2
    out = {"chi2": chi2, "k": int(k), "cv": cv, "offsets": offsets,
           "unpredictable": unpredictable}
    if shrink is not None:
        out.update(exact)
        term.effect.components_ = full_components  # the full data's, not the last fold's
        if full_pattern is not None:
            term.effect.pattern_ = full_pattern
    return out


def _fe_chi2(y, xb, w, base_labels, labels) -> tuple[float, int]:
    """chi^2 and the parameters it adds to the base (labels' offsets less what they absorb of
    the base's dense columns) of base + one free offset per label: an exact F test's pieces."""
    mat = np.column_stack([y, xb])
    norms = column_norms(mat)
    after = drop_absorbed(norms, absorb(mat, w, [*base_labels, labels], copy=False),
                          in_place=True)
    ya, xa = after[:, 0], after[:, 1:]
    beta, _, rank = solve_gram(xa.T @ xa, xa.T @ ya, inverse=False)
    e = ya - xa @ beta
    rank_b = solve_gram(xb.T @ xb, xb.T @ y, inverse=False)[2]
    return float(e @ e), _n_labels(labels) + rank - rank_b


def _fe_lookup(rest_std, w, labels_train, labels_test, *, shrink=None,
               unseen=None) -> NDArray[np.float64]:
    """Per-label weighted mean offset (m) of training rows, looked up for test rows (0: unseen);
    ``shrink(labels, offsets, information)`` turns the means into a random effect's estimates,
    and ``unseen(labels)`` (called after it) predicts the labels the training rows lack from
    the random effect's structure."""
    ok = labels_train >= 0
    lab = labels_train[ok]
    uniq, inv = np.unique(lab, return_inverse=True)
    num = np.bincount(inv, weights=(w[ok] * rest_std[ok]), minlength=uniq.size)
    den = np.bincount(inv, weights=w[ok] ** 2, minlength=uniq.size)
    off = np.where(den > 0, num / np.maximum(den, 1e-300), 0.0)
    if shrink is not None and uniq.size:
        off = np.asarray(shrink(uniq, off, den), dtype=np.float64)
    pos = np.searchsorted(uniq, labels_test)
    pos = np.clip(pos, 0, max(uniq.size - 1, 0))
    found = (uniq.size > 0) & (labels_test >= 0)
    found = found & (uniq[pos] == labels_test) if uniq.size else np.zeros(labels_test.shape, bool)
    out = np.where(found, off[pos] if uniq.size else 0.0, 0.0)
    new = ~found & (labels_test >= 0)
    if unseen is not None and uniq.size and new.any():
        out[new] = np.asarray(unseen(labels_test[new]), dtype=np.float64)
    return out


def _calibrate(design: _Design, tested: list[CandidateScore], dense_blocks, rank_b: int,
               df_between: int, df_within: int, *, n_boot: int, seed: int,
               false_alarm: float) -> float:
    """Significance level alpha* such that a correct model is flagged in ``false_alarm`` of sets.

    Parametric bootstrap under the fitted model (Gaussian noise of the measured sigmas): each
    draw's statistics are quadratic forms of ``v = D^T e ~ N(0, D^T D)``, drawn directly; the
    between-condition chi^2 beyond the design and the within chi^2 are independent chi^2 draws,
    fixed-effect candidates' chi^2 reductions independent chi^2(k) draws.
    """
    m = len(tested) + 1
    bonferroni = false_alarm / m
    if n_boot <= 0:
        return bonferroni
    rng = np.random.default_rng([seed, 7919])
    g = design.gram
    evals, evecs = np.linalg.eigh(g)
    evals = np.clip(evals, 0.0, None)
    z = rng.standard_normal((design.p, n_boot))
    v = evecs @ (np.sqrt(evals)[:, None] * z)  # (p, B) ~ N(0, G)

    def quad(idx):
        sub = g[np.ix_(idx, idx)]
        _, pinv, rank = solve_gram(sub, np.zeros(len(idx)))
        vv = v[idx]
        return np.sum(vv * (pinv @ vv), axis=0), rank

    t_b, _ = quad(design.cols([]))
    all_names = list(dense_blocks)
    t_all, rank_all = quad(design.cols(all_names)) if all_names else (t_b, rank_b)
    within = rng.chisquare(df_within, n_boot) if df_within > 0 else None
    rest_df = max(df_between - (rank_all - rank_b), 1)
    between = t_all - t_b + rng.chisquare(rest_df, n_boot)
    if within is not None:
        p_glob = stats.f.sf((between / df_between) / (within / df_within), df_between, df_within)
    else:
        p_glob = stats.chi2.sf(between, df_between)
    p_min = p_glob
    for s in tested:
        if s.effect in dense_blocks:
            t_c, _ = quad(design.cols([s.effect]))
            delta = np.maximum(t_c - t_b, 0.0)
        else:
            delta = rng.chisquare(max(s.k, 1), n_boot)
        if within is not None:
            p = stats.f.sf((delta / max(s.k, 1)) / (within / df_within), max(s.k, 1), df_within)
        else:
            p = stats.chi2.sf(delta, max(s.k, 1))
        p_min = np.minimum(p_min, p)
    alpha = float(np.quantile(p_min, false_alarm))
    return max(alpha, bonferroni)


@dataclass
class _Ctx:
    """What the verdict's extra fits need (the standardised, base-absorbed problem)."""

    design: _Design
    y: NDArray[np.float64]
    xb: NDArray[np.float64]
    w: NDArray[np.float64]
    terms: dict[str, Term]
    dense: dict[str, NDArray[np.float64]]
    base_labels: list
    fold_of_row: NDArray[np.int64]
    n_folds: int
    within: float
    df_within: int
    cv_base: float
    excess_cv: float

    def fit(self, names: Sequence[str]) -> tuple[float, int, float]:
        """(chi2, rank incl. fixed offsets, held-out SS) of base + the named candidates."""
        fe = [n for n in names if self.terms[n].labels is not None]
        if not fe:
            chi2, rank, _ = self.design.chi2(names)
            cv = self.design.cv_ss(names) if self.n_folds > 1 else chi2
            return chi2, rank, cv
        extra = [self.terms[n].columns * self.w[:, None] for n in fe if self.terms[n].k]
        extra += [self.dense[n] for n in names if n not in fe]
        xb = np.column_stack([self.xb, *extra]) if extra else self.xb
        labels = [*self.base_labels, *[self.terms[n].labels for n in fe[1:]]]
        res = _fe_candidate(self.y, xb, self.w, self.terms[fe[0]], labels, self.fold_of_row,
                            self.n_folds, np.zeros((len(self.y), 0)))
        rank_xb = solve_gram(xb.T @ xb, xb.T @ self.y, inverse=False)[2]
        rank = res["k"] + rank_xb + sum(_n_labels(self.terms[n].labels) for n in fe[1:])
        return res["chi2"], rank, res["cv"] if self.n_folds > 1 else res["chi2"]

    def explained(self, names: Sequence[str]) -> float:
        return _explained(self.cv_base, self.fit(names)[2], self.excess_cv)


def _pair_test(ctx: _Ctx, a: CandidateScore, b: CandidateScore) -> tuple[float, float]:
    """p(a adds to b), p(b adds to a): nested F tests with the within-repeat noise."""
    chi2_a, r_a, _ = ctx.fit([a.effect])
    chi2_b, r_b, _ = ctx.fit([b.effect])
    chi2_ab, r_ab, _ = ctx.fit([a.effect, b.effect])
    p_a_given_b = _f_p(chi2_b - chi2_ab, r_ab - r_b, ctx.within, ctx.df_within)
    p_b_given_a = _f_p(chi2_a - chi2_ab, r_ab - r_a, ctx.within, ctx.df_within)
    return p_a_given_b, p_b_given_a


def _best_partner(ctx: _Ctx, top: CandidateScore, others: list[CandidateScore]):
    """The candidate that, added to ``top``, explains most held out: (fraction, name or None)."""
    best, name = top.explained_fraction, None
    for c in others:
        if c.effect == top.effect:
            continue
        if ctx.terms[c.effect].labels is not None and ctx.terms[top.effect].labels is not None:
            continue  # two fixed-effect families: not combined here
        f = ctx.explained([top.effect, c.effect])
        if f > best:
            best, name = f, c.effect
    return best, name


def _separating(a: CandidateScore, b: CandidateScore) -> str:
    """The capture that would tell a from b: what each depends on varied with the other fixed."""
    only_a = [c for c in a.covariates if c not in b.covariates]
    only_b = [c for c in b.covariates if c not in a.covariates]
    parts = []
    if only_a and only_b:
        parts.append(f"captures that vary {', '.join(only_a)} with {', '.join(only_b)} held fixed, "
                     f"and the reverse (this set changes them together)")
    elif only_a or only_b:
        parts.append(f"captures that vary {', '.join(only_a or only_b)} alone")
    hints = [h for h in (a.hint, b.hint) if h]
    if hints:
        parts.append("for example " + "; or ".join(hints))
    return "; ".join(parts) or (f"captures where what {a.effect} depends on varies while what "
                                f"{b.effect} depends on is fixed")


def _verdict(flagged, ranking, alpha, hold_fraction, chain_fraction, ctx: _Ctx, deps, p_global):
    if not flagged:
        return ("consistent", f"residual consistent with the noise floor (every test p >= "
                f"alpha* = {alpha:.3g}; global p = {p_global:.3g})", None)
    sig = [s for s in ranking if s.rankable and s.identifiable and s.k > 0 and s.p_value < alpha]
    top_vars = ", ".join(f"{v} ({s:.2f})" for v, s in deps[:3])
    if not sig or sig[0].explained_fraction < hold_fraction:
        best = (f"; the best candidate, {sig[0].effect}, explains only "
                f"{sig[0].explained_fraction:.0%} on held-out conditions") if sig else ""
        return ("unexplained", f"significant residual that no candidate explains{best}; it "
                f"depends most on: {top_vars}", None)
    top = sig[0]
    # a real effect explains (nearly) all of the excess it can (attainable_fraction), alone or
    # with one more effect of the catalog; a chance correlation with an effect the catalog lacks
    # leaves most of it
    bar = chain_fraction * top.attainable_fraction
    if top.explained_fraction < bar:
        chain, partner = _best_partner(ctx, top, sig[1:])
        if chain < bar:
            with_p = f", {chain:.0%} together with {partner}" if partner else ""
            return ("unexplained", f"significant residual that the catalog does not explain: "
                    f"the best candidate, {top.effect}, explains {top.explained_fraction:.0%} on "
                    f"held-out conditions{with_p}; the residual depends most on: {top_vars}",
                    None)
    runner = next((s for s in sig[1:] if s.explained_fraction >= hold_fraction), None)
    if runner is None:
        return ("missing_effect", f"{top.effect} explains {top.explained_fraction:.0%} of the "
                f"excess residual on held-out conditions{_attainable(top)} (p = "
                f"{top.p_value:.2g}, delta BIC = "
                f"{top.delta_bic:.4g}); no other candidate holds{_confirm(top)}", None)
    p_ab, p_ba = _pair_test(ctx, top, runner)
    pair = (top.effect, runner.effect, p_ab, p_ba)
    ratio = max(top.k, runner.k) / max(min(top.k, runner.k), 1)
    if p_ab >= _PAIR_ALPHA and p_ba >= _PAIR_ALPHA and ratio <= _COMPLEXITY_RATIO:
        return ("ambiguous", f"{top.effect} and {runner.effect} cannot be told apart with this "
                f"set (each adds nothing significant given the other: p = {p_ab:.2g}, "
                f"{p_ba:.2g}); a capture that separates them: {_separating(top, runner)}", pair)
    why = (f"it explains what {runner.effect} cannot (p = {p_ab:.2g})" if p_ab < _PAIR_ALPHA
           else f"{runner.effect} explains no more with {runner.k} parameters against {top.k}")
    return ("missing_effect", f"{top.effect} explains {top.explained_fraction:.0%} of the excess "
            f"residual on held-out conditions{_attainable(top)} (p = {top.p_value:.2g}, "
            f"delta BIC = "
            f"{top.delta_bic:.4g}) and beats {runner.effect}: {why}{_confirm(top)}", pair)


def _attainable(top: CandidateScore) -> str:
    if top.attainable_fraction >= 1.0:
        return ""
    return (f", of the {top.attainable_fraction:.0%} it could (the held-out conditions see "
            f"pixels its fit never saw, whose own part no model predicts)")


def _confirm(top: CandidateScore) -> str:
    """The capture that would confirm a missing effect (its ``separating_hint``), if it has one."""
    return f"; a capture that would confirm it: {top.hint}" if top.hint else ""

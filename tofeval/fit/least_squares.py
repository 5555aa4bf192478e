"""Weighted least squares of effect signatures against residuals: terms, absorption of fixed
effects, the normal equations, and the fit repeated at the phase the demodulator sees.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects import Effect
from tofeval.effects.base import DEMOD_PHASE_COLUMN
from tofeval.errors import InputError


@dataclass(eq=False)
class Term:
    """One part of the model: dense columns (m per unit coefficient) and/or fixed offsets."""

    name: str
    columns: NDArray[np.float64]  # (n, k), k may be 0
    labels: NDArray[np.int64] | None = None  # fixed-effect labels (< 0: none)
    effect: Effect | None = None
    column_names: tuple[str, ...] = ()

    @property
    def k(self) -> int:
        return int(self.columns.shape[1])


def nuisance_term(points: pd.DataFrame, /) -> Term:
    """Global offset and scale per frequency: ``offset_f + scale_f * model_distance_m``."""
    fi = points["frequency_index"].to_numpy(np.int64)
    d = points["model_distance_m"].to_numpy(np.float64)
    n_f = int(fi.max()) + 1
    cols, names = [], []
    for j in range(n_f):
        sel = (fi == j).astype(np.float64)
        cols += [sel, sel * d]
        names += [f"offset_m_f{j}", f"scale_f{j}"]
    return Term("nuisance", np.column_stack(cols), None, None, tuple(names))


def user_call(effect: Effect, method: str, /, *args: Any) -> Any:
    """``effect.method(*args)``. An effect of the user's own (a class outside tofeval) that
    raises is bad input, not a bug of tofeval: its error becomes an :class:`InputError` that
    names the class and the method (one line, exit code 2 on the command line)."""
    try:
        return getattr(effect, method)(*args)
    except InputError:
        raise
    except Exception as exc:
        cls = type(effect)
        if cls.__module__.partition(".")[0] == "tofeval":
            raise
        raise InputError(f"{cls.__module__}:{cls.__qualname__}", method,
                         f"raised {type(exc).__name__}: {exc}") from exc


def effect_terms(points: pd.DataFrame, effects: Sequence[Effect], /) -> list[Term]:
    """The signature of every effect as a Term (effects without a signature are skipped)."""
    out = []
    n = len(points)
    for eff in effects:
        cols = user_call(eff, "basis", points)
        labels = user_call(eff, "groups", points)
        if cols is None and labels is None:
            continue
        cols = np.zeros((n, 0)) if cols is None else np.asarray(cols, dtype=np.float64)
        if cols.ndim == 1:
            cols = cols[:, None]
        if cols.shape[0] != n:
            raise InputError(eff.name, "basis", f"returned {cols.shape[0]} rows for {n} points")
        cols = np.where(np.isfinite(cols), cols, 0.0)
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int64)
            if labels.shape != (n,):
                raise InputError(eff.name, "groups", f"returned shape {labels.shape}, not ({n},)")
        out.append(Term(eff.name, cols, labels, eff))
    return out


def absorb(matrix: NDArray[np.float64], weight: NDArray[np.float64],
           label_sets: Sequence[NDArray[np.int64]], /, *, tol: float = 1e-10,
           max_iter: int = 200, copy: bool = True) -> NDArray[np.float64]:
    """Project out fixed effects: ``M - P M`` with P the weighted projection on the labels.

    In standardised space (rows divided by sigma) a fixed offset of label g is the column
    ``weight * [label == g]`` with ``weight = 1 / sigma``; its projection of a column y is
    ``weight * sum_g(weight y) / sum_g(weight^2)``. Several label sets are absorbed by
    alternating projections (converging to the projection on their joint span).

    Parameters
    ----------
    matrix : ndarray of shape (n,) or (n, m)
    weight : ndarray of shape (n,)
    label_sets : sequence of ndarray of int, shape (n,)
        Labels < 0 have no offset.
    copy : bool
        False: project a float64 ``matrix`` in place (no second matrix of its size; the
        projection runs over blocks of columns, each column's arithmetic unchanged).
    """
    m = np.array(matrix, dtype=np.float64, copy=True) if copy else \
        np.asarray(matrix, dtype=np.float64)
    one_d = m.ndim == 1
    if one_d:
        m = m[:, None]
    if not label_sets:
        return m[:, 0] if one_d else m
    ops = [_projector(lab, weight) for lab in label_sets]
    for it in range(max_iter if len(ops) > 1 else 1):
        change = 0.0
        for proj in ops:
            for c0 in range(0, m.shape[1], _ABSORB_BLOCK):  # temporaries of a few columns
                block = m[:, c0:c0 + _ABSORB_BLOCK]
                delta = proj(block)
                block -= delta
                change = max(change, float(np.max(np.abs(delta))) if delta.size else 0.0)
                del delta
        scale = float(np.max(np.abs(m))) if m.size else 0.0
        if len(ops) == 1 or change <= tol * max(scale, 1e-300) or it == max_iter - 1:
            break
    return m[:, 0] if one_d else m


#: columns projected together by :func:`absorb` (its temporaries: this many columns of n rows)
_ABSORB_BLOCK = 8


def _label_codes(labels: NDArray[np.int64]) -> NDArray[np.int64]:
    """Each row's fixed offset: labels numbered 0, 1, ... in order of appearance (-1: none)."""
    labels = np.asarray(labels, dtype=np.int64)
    ok = labels >= 0
    codes = np.full(labels.shape, -1, np.int64)
    if ok.any():
        codes[ok] = pd.factorize(labels[ok])[0]
    return codes


def _projector(labels: NDArray[np.int64], weight: NDArray[np.float64]):
    """The weighted projection on the fixed offsets of ``labels`` (see :func:`absorb`)."""
    codes = _label_codes(labels)
    ok = codes >= 0
    g = int(codes.max()) + 1 if ok.any() else 0
    rows = np.flatnonzero(ok)
    c_ok = codes[rows]
    w_ok = weight[rows]
    denom = np.bincount(c_ok, weights=w_ok * w_ok, minlength=g)
    inv = np.where(denom > 0, 1.0 / np.maximum(denom, 1e-300), 0.0)

    def coef(m: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((g, m.shape[1]))
        for c in range(m.shape[1]):
            out[:, c] = np.bincount(c_ok, weights=w_ok * m[rows, c], minlength=g)
        return out * inv[:, None]

    def proj(m: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.zeros_like(m)
        out[rows] = w_ok[:, None] * coef(m)[c_ok]
        return out

    proj.n_groups = g  # type: ignore[attr-defined]
    proj.coef = coef  # type: ignore[attr-defined]
    proj.codes = codes  # type: ignore[attr-defined]
    return proj


def drop_absorbed(before: NDArray[np.float64], after: NDArray[np.float64], /, *,
                  rtol: float = 1e-6, in_place: bool = False) -> NDArray[np.float64]:
    """Zero the columns that the fixed effects absorbed (norm fell below ``rtol`` of its own):
    they are collinear with the offsets (a global offset beside per-pixel offsets).

    ``before`` may be the columns' norms already (1-D, one per column of ``after``: what
    :func:`column_norms` gave before an in-place :func:`absorb`); ``in_place`` zeroes them in
    ``after`` itself instead of a copy."""
    n0 = before if before.ndim == 1 and after.ndim == 2 else column_norms(before)
    n1 = column_norms(after)
    gone = n1 <= rtol * np.maximum(n0, 1e-300)
    if gone.any():
        if not in_place:
            after = after.copy()
        after[:, gone] = 0.0
    return after


def column_norms(matrix: NDArray[np.float64], /) -> NDArray[np.float64]:
    """``np.linalg.norm(matrix, axis=0)`` over blocks of columns (no temporary of its size)."""
    if matrix.ndim == 1:
        return np.linalg.norm(matrix, axis=0)
    return np.concatenate([np.linalg.norm(matrix[:, c0:c0 + _ABSORB_BLOCK], axis=0)
                           for c0 in range(0, matrix.shape[1], _ABSORB_BLOCK)]
                          or [np.zeros(0)])


def solve_gram(gram: NDArray[np.float64], rhs: NDArray[np.float64], /, *,
               rtol: float = 1e-10, inverse: bool = True,
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Least squares from normal equations: ``(beta, inverse, rank)``.

    Columns are scaled to unit norm, then a pivoted Cholesky factorisation (LAPACK ``dpstrf``)
    keeps the columns whose remaining variance exceeds ``rtol`` (rank-deficient designs: the
    others get a zero coefficient and zero rows/columns in the inverse). ``inverse=False``
    skips the inverse (zeros are returned).
    """
    from scipy.linalg import cho_solve, lapack

    gram = np.asarray(gram, dtype=np.float64)
    rhs = np.asarray(rhs, dtype=np.float64)
    k = gram.shape[0]
    beta = np.zeros((k, *rhs.shape[1:]))
    out = np.zeros((k, k))
    if k == 0:
        return beta, out, 0
    d = np.sqrt(np.clip(np.diag(gram), 0.0, None))
    live = np.flatnonzero(d > 0)
    if live.size == 0:
        return beta, out, 0
    inv_d = 1.0 / d[live]
    g = gram[np.ix_(live, live)] * inv_d[:, None] * inv_d[None, :]
    c, piv, rank, info = lapack.dpstrf(g, lower=1, tol=rtol)
    if info < 0 or rank == 0:
        return beta, out, 0
    sel = piv[:rank] - 1
    chol = np.tril(c[:rank, :rank])
    scale = inv_d[sel]
    b = rhs[live][sel] * (scale if rhs.ndim == 1 else scale[:, None])
    x = cho_solve((chol, True), b)
    cols = live[sel]
    beta[cols] = x * (scale if rhs.ndim == 1 else scale[:, None])
    if inverse:
        inv = cho_solve((chol, True), np.eye(rank))
        out[np.ix_(cols, cols)] = inv * scale[:, None] * scale[None, :]
    return beta, out, int(rank)


@dataclass(eq=False)
class Fit:
    """A fitted model.

    Attributes
    ----------
    terms : list of Term
    coef : dict of str to ndarray
        Dense coefficients per term.
    offsets : dict of str to ndarray
        Fitted fixed offsets (m) per term with labels, one per distinct label.
    cov : ndarray
        Covariance of all dense coefficients (scaled by max(1, chi2/dof)).
    residual_m : ndarray of shape (n,)
        Measured minus model (m).
    chi2, dof : float
    rank : int
        Rank of the dense design plus the number of fixed offsets.
    """

    terms: list[Term]
    coef: dict[str, NDArray[np.float64]]
    offsets: dict[str, NDArray[np.float64]]
    cov: NDArray[np.float64]
    residual_m: NDArray[np.float64]
    chi2: float
    dof: float
    rank: int
    slices: dict[str, slice] = field(default_factory=dict)
    target_m: NDArray[np.float64] | None = None  # what the (linearised) terms fit
    #: the fitted bias (m) of the terms that delay the light (the nuisance terms and every
    #: ``Effect.delays_light``), per row: what moves the phase the demodulator sees
    delay_m: NDArray[np.float64] | None = None
    #: False when the damped Gauss-Newton of a nonlinear effect stopped at its iteration cap
    #: before its step and chi^2 settled (reported, never silent); True for linear fits
    converged: bool = True
    iterations: int = 0

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    def parameters(self) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
        """Named parameters and their standard uncertainties, per term."""
        params: dict[str, dict[str, float]] = {}
        sigmas: dict[str, dict[str, float]] = {}
        for term in self.terms:
            beta = self.coef[term.name]
            sl = self.slices[term.name]
            cov = self.cov[sl, sl]
            if term.effect is None:
                names = term.column_names
                params[term.name] = {n: float(b) for n, b in zip(names, beta, strict=True)}
                sigmas[term.name] = {n: float(np.sqrt(max(cov[i, i], 0.0)))
                                     for i, n in enumerate(names)}
                continue
            p: dict[str, float] = {}
            s: dict[str, float] = {}
            if term.k:
                p = dict(user_call(term.effect, "parameters_from_fit", beta))
                s = _propagate(term.effect, beta, cov, p)
            if term.labels is not None and term.name in self.offsets:
                p.update(user_call(term.effect, "group_parameters", self.offsets[term.name]))
            params[term.name] = p
            sigmas[term.name] = s
        return params, sigmas


def _propagate(effect: Effect, beta, cov, p0: dict[str, float]) -> dict[str, float]:
    """Standard uncertainty of each named parameter (numerical Jacobian of parameters_from_fit)."""
    names = list(p0)
    base = np.array([p0[n] for n in names], dtype=np.float64)
    k = len(beta)
    jac = np.zeros((len(names), k))
    step = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    step = np.where(step > 0, step, 1e-9 * np.maximum(np.abs(beta), 1.0))
    for i in range(k):
        b = beta.copy()
        b[i] += step[i]
        p = user_call(effect, "parameters_from_fit", b)
        jac[:, i] = (np.array([p.get(n, np.nan) for n in names]) - base) / step[i]
    var = np.einsum("ij,jk,ik->i", jac, cov, jac)
    return {n: float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("nan")
            for n, v in zip(names, var, strict=True)}


def fit_model(points: pd.DataFrame, sigma_m: NDArray[np.float64], terms: Sequence[Term], /, *,
              residual: str = "residual_m", max_iter: int = 30) -> Fit:
    """Weighted least squares of the residual on the terms (see :func:`absorb`, :func:`solve_gram`).

    Parameters
    ----------
    points : pandas.DataFrame
        The point table.
    sigma_m : ndarray of shape (n,)
        Noise sigma of each row (the weights are 1 / sigma^2).
    terms : sequence of Term
    residual : str
        The column fitted (measured minus ideal, m).

    max_iter : int
        Gauss-Newton iterations for nonlinear effects (``Effect.nonlinear``).

    Returns
    -------
    Fit
        Its ``terms`` are linearised at the fitted parameters and ``target_m`` is the residual
        they fit (the measured residual minus the nonlinear effects' exact bias plus their
        linearisation), so that other fits (the diagnosis) can extend the model linearly.
    """
    r = points[residual].to_numpy(np.float64)
    w = 1.0 / np.asarray(sigma_m, dtype=np.float64)
    terms = list(terms)
    fit = _fit_nonlinear(points, r, w, terms, max_iter)
    fit.delay_m = delay_bias_m(fit)
    demod = [i for i, t in enumerate(terms) if t.effect is not None and t.effect.reads_demod_phase]
    if not demod or "model_phase_rad" not in points:
        return fit
    # The wobble acts on the phase the demodulator receives, which the fitted delays move:
    # evaluate its basis there and fit again, until that phase stops moving. A fixed point of
    # contraction |dw/dphi| (a few %), so a few passes.
    to_rad = 4.0 * np.pi * points["frequency_hz"].to_numpy(np.float64) / SPEED_OF_LIGHT
    moved = np.zeros(len(r))
    for _ in range(DEMOD_MAX_PASSES):
        if float(np.max(np.abs((fit.delay_m - moved) * to_rad), initial=0.0)) <= DEMOD_TOL_RAD:
            break
        moved = fit.delay_m
        with demod_phase_column(points, moved):
            for i in demod:
                terms[i] = _rebuilt(points, terms[i])
        fit = _fit_nonlinear(points, r, w, terms, max_iter)
        fit.delay_m = delay_bias_m(fit)
    return fit


#: the phase the demodulator sees has converged when a pass moves it by less than this: the
#: wobble's slope |dw/dphi| is at most ~0.1 rad/rad, so the fitted wobble is then within 1e-6
#: rad (0.24 um of distance at 100 MHz) of the fixed point's, far below any noise floor
DEMOD_TOL_RAD = 1e-5
#: at most this many fits of the demodulator's phase (|dw/dphi| of a few % converges in ~5)
DEMOD_MAX_PASSES = 20


@contextlib.contextmanager
def demod_phase_column(points: pd.DataFrame, delay_m: NDArray[np.float64] | None, /):
    """``points[DEMOD_PHASE_COLUMN]`` while the block runs: the ideal phase ``model_phase_rad``
    plus the phase of ``delay_m`` (m of distance per row; None: no delay), wrapped to
    ``[0, 2 pi)``; any earlier column of that name is restored afterwards."""
    before = points[DEMOD_PHASE_COLUMN].copy() if DEMOD_PHASE_COLUMN in points else None
    phase = points["model_phase_rad"].to_numpy(np.float64)
    if delay_m is not None:
        f = points["frequency_hz"].to_numpy(np.float64)
        phase = phase + 4.0 * np.pi * f * np.asarray(delay_m, dtype=np.float64) / SPEED_OF_LIGHT
    points[DEMOD_PHASE_COLUMN] = np.mod(phase, 2.0 * np.pi)
    try:
        yield points
    finally:
        if before is None:
            del points[DEMOD_PHASE_COLUMN]
        else:
            points[DEMOD_PHASE_COLUMN] = before


def _rebuilt(points: pd.DataFrame, term: Term) -> Term:
    """``term`` with its effect's signature evaluated again on ``points``."""
    new = effect_terms(points, [term.effect])
    return new[0] if new else Term(term.name, np.zeros((len(points), 0)), None, term.effect)


def term_bias_m(fit: Fit, term: Term) -> NDArray[np.float64]:
    """The fitted bias (m) of one term at every row: its columns times its coefficients plus its
    fixed offsets."""
    n = len(fit.residual_m)
    bias = term.columns @ fit.coef[term.name] if term.k else np.zeros(n)
    if term.labels is not None and term.name in fit.offsets:
        codes = _label_codes(term.labels)
        off = fit.offsets[term.name]
        bias = bias + np.where(codes >= 0, off[np.maximum(codes, 0)], 0.0)
    return bias


def fixed_offsets(fit: Fit, term: Term, weight: NDArray[np.float64], /
                  ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """``(labels, offsets_m, sigma_m)`` of a term's fitted fixed offsets: each distinct label
    (in the order of ``fit.offsets[term.name]``), its offset and its standard uncertainty
    ``1 / sqrt(sum w^2)`` over its rows (``weight``: 1 / sigma per row), scaled like the
    covariance by ``max(1, chi2 / dof)``; the correlation with the dense terms is left out."""
    labels = np.asarray(term.labels, dtype=np.int64)
    codes = _label_codes(labels)
    ok = codes >= 0
    n = int(codes.max()) + 1 if ok.any() else 0
    first = np.full(n, -1, np.int64)
    rows = np.flatnonzero(ok)
    first[codes[rows[::-1]]] = rows[::-1]  # the first row of each code
    uniq = labels[first] if n else np.zeros(0, np.int64)
    w = np.asarray(weight, dtype=np.float64)
    info = np.bincount(codes[ok], weights=w[ok] ** 2, minlength=n)
    scale = max(1.0, fit.chi2_per_dof) if np.isfinite(fit.chi2_per_dof) else 1.0
    with np.errstate(divide="ignore"):
        sigma = np.sqrt(scale / info)
    off = np.asarray(fit.offsets.get(term.name, np.zeros(n)), dtype=np.float64)
    return uniq, off, sigma


def delay_bias_m(fit: Fit) -> NDArray[np.float64]:
    """The summed fitted bias (m) of the terms that delay the light: the nuisance terms (the
    camera's fixed delay, its clock's scale) and every ``Effect.delays_light``."""
    total = np.zeros(len(fit.residual_m))
    for term in fit.terms:
        if term.effect is None or term.effect.delays_light:
            total += term_bias_m(fit, term)
    return total


def _fit_nonlinear(points: pd.DataFrame, r: NDArray[np.float64], w: NDArray[np.float64],
                   terms: list[Term], max_iter: int) -> Fit:
    """The linear fit, then damped Gauss-Newton for the nonlinear effects (``Effect.nonlinear``).

    Each step re-linearises the nonlinear effects at the current parameters and solves the
    linear problem; a step that raises the exact chi^2 (the effects' ``predict``, not their
    linearisation) is halved until it does not (at most ``_MAX_HALVINGS`` times). The fit
    records whether it converged (a relative step below 1e-9 of the parameters, or a chi^2
    that no longer moves) and in how many iterations: never a silent stop at ``max_iter``.
    """
    fit = _fit_linear(r, w, terms)
    nl = [i for i, t in enumerate(terms) if t.effect is not None and t.effect.nonlinear and t.k]
    if not nl:
        return fit

    def exact(theta: dict[int, NDArray[np.float64]]):
        """(linearised terms at theta, residual they fit)."""
        target = r.copy()
        new_terms = list(terms)
        for i in nl:
            t = terms[i]
            jac = np.asarray(user_call(t.effect, "basis_at", points, theta[i]), dtype=np.float64)
            th = np.asarray(theta[i], dtype=np.float64)[:jac.shape[1]]
            target -= user_call(t.effect, "predict", points, th) - jac @ th
            new_terms[i] = Term(t.name, jac, t.labels, t.effect, t.column_names)
        return new_terms, target

    lin_terms = [t for i, t in enumerate(terms) if i not in nl]

    def exact_chi2(theta: dict[int, NDArray[np.float64]]) -> float:
        """chi^2 of the exact nonlinear bias at theta, the linear terms refitted."""
        target = r.copy()
        for i in nl:
            target -= user_call(terms[i].effect, "predict", points, theta[i])
        return _fit_linear(target, w, lin_terms).chi2

    theta = {i: np.asarray(fit.coef[terms[i].name], dtype=np.float64) for i in nl}
    widths = {i: np.shape(user_call(terms[i].effect, "basis_at", points, theta[i]))[1]
              for i in nl}  # k' of basis_at: the parameters Gauss-Newton refines
    theta = {i: theta[i][:widths[i]] for i in nl}
    chi2_now = exact_chi2(theta)
    converged, iterations = False, 0
    for it in range(1, max_iter + 1):
        iterations = it
        new_terms, target = exact(theta)
        trial = _fit_linear(target, w, new_terms)
        step = {i: trial.coef[terms[i].name] - theta[i][:new_terms[i].k] for i in nl}
        size = max(float(np.max(np.abs(step[i]), initial=0.0)) for i in nl)
        scale = max(float(np.max(np.abs(theta[i]), initial=0.0)) for i in nl)
        if size <= 1e-9 * max(scale, 1e-6):
            converged = True
            break
        lam, chi2_new = 1.0, math.inf
        for _ in range(_MAX_HALVINGS + 1):  # damping: halve a step that raises chi^2
            cand = {i: theta[i][:new_terms[i].k] + lam * step[i] for i in nl}
            chi2_new = exact_chi2(cand)
            if chi2_new <= chi2_now:
                break
            lam *= 0.5
        if not chi2_new <= chi2_now:  # no step along this direction lowers chi^2: a minimum
            converged = size <= 1e-6 * max(scale, 1e-6)
            break
        theta, moved, chi2_now = cand, chi2_now - chi2_new, chi2_new
        if moved <= 1e-12 * max(chi2_now, 1.0):
            converged = True
            break
    new_terms, target = exact(theta)
    fit = _fit_linear(target, w, new_terms)
    if not converged:
        # the linear fit at theta takes one more (undamped) step; keep the accepted theta
        # instead, the residual moved back along the Jacobian
        for i in nl:
            name = terms[i].name
            back = fit.coef[name] - theta[i][:new_terms[i].k]
            fit.residual_m = fit.residual_m + new_terms[i].columns @ back
            fit.coef[name] = np.asarray(theta[i][:new_terms[i].k], dtype=np.float64)
        fit.chi2 = float(np.sum((fit.residual_m * w) ** 2))
    fit.converged = converged
    fit.iterations = iterations
    return fit


_MAX_HALVINGS = 8


def _fit_linear(r: NDArray[np.float64], w: NDArray[np.float64], terms: list[Term]) -> Fit:
    slices, start = {}, 0
    for t in terms:
        slices[t.name] = slice(start, start + t.k)
        start += t.k
    x = np.column_stack([t.columns for t in terms]) if start else np.zeros((len(r), 0))
    ys = r * w
    xs = x * w[:, None]
    label_sets = [t.labels for t in terms if t.labels is not None]
    both = absorb(np.column_stack([ys, xs]), w, label_sets, copy=False)
    ya, xa = both[:, 0], both[:, 1:]
    if label_sets:
        xa = drop_absorbed(xs, xa, in_place=True)
    beta, pinv, rank = solve_gram(xa.T @ xa, xa.T @ ya)
    e = ya - xa @ beta
    chi2 = float(e @ e)
    n_fe = 0
    offsets: dict[str, NDArray[np.float64]] = {}
    if label_sets:
        # the fixed offsets, from the residual of the dense part
        rest = (ys - xs @ beta)
        comps = fe_components(rest, w, [t for t in terms if t.labels is not None])
        offsets = comps
        n_fe = sum(int(v.size) for v in comps.values())
    dof = float(len(r) - rank - n_fe)
    scale = max(1.0, chi2 / dof) if dof > 0 else 1.0
    coef = {t.name: beta[slices[t.name]] for t in terms}
    return Fit(terms, coef, offsets, pinv * scale, e / w, chi2, dof, rank + n_fe, slices, r)


def fe_components(rest: NDArray[np.float64], w: NDArray[np.float64], terms: list[Term]):
    """Offsets (m) of each fixed-effect term, by alternating weighted means of ``rest``."""
    ops = [_projector(t.labels, w) for t in terms]
    coefs = [np.zeros(op.n_groups) for op in ops]
    y = rest.copy()
    for it in range(200 if len(ops) > 1 else 1):
        change = 0.0
        for i, op in enumerate(ops):
            c = op.coef(y[:, None])[:, 0]
            coefs[i] += c
            delta = w * np.where(op.codes >= 0, c[np.maximum(op.codes, 0)], 0.0)
            y -= delta
            change = max(change, float(np.max(np.abs(delta))) if delta.size else 0.0)
        if len(ops) == 1 or change < 1e-12 or it == 199:
            break
    return {t.name: c for t, c in zip(terms, coefs, strict=True)}

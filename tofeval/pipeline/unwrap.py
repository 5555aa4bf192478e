"""Dual-frequency phase unwrapping (docs/physics.md section 8, the paper's eqs 11-13 with errata).

With ``f1 : f2 = N1 : N2`` coprime and ``g = gcd(f1, f2)`` (whole Hz), the two wrapped distances
``d_i(n_i) = r_i (phi_i / 2pi + n_i)``, ``r_i = c / (2 f_i)``, agree at the true distance for one
pair ``(n1, n2)`` in ``[0, N1) x [0, N2)``; the combined unambiguous range is
``D = c / (2 g) = N1 r1 = N2 r2`` (100 and 80 MHz: 7.49 m). The paper's eq 11 equates the phases;
it is the DISTANCES that must agree.

Search (exact, vectorised, no loop over pixels):

    d1 - d2 = D (x + m) / (N1 N2),  x = (N2 phi1 - N1 phi2) / 2pi,  m = N2 n1 - N1 n2

The map ``(n1, n2) -> m`` is one-to-one on the search set, so minimising ``|d1 - d2|`` over the
``N1 N2`` pairs is choosing the member of the set ``M = {N2 n1 - N1 n2}`` nearest to ``-x``: a
``searchsorted`` in the sorted ``M``, done here as one look-up in a table of the half-integer
cells of ``-x`` (the choice flips only at midpoints between members, which are multiples of 1/2;
tests/pipeline check it against ``searchsorted`` at every decision edge). Not every integer is in
``M`` (5:4 has 20 of the 32 integers in [-15, 16]); this makes some wrong pairs unreachable, see
:func:`gross_error_probability`. The search is not cyclic: a true distance within the noise of 0
or of ``D`` wraps one phase out of the search set and gives a gross error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr

from tofeval.errors import InputError
from tofeval.pipeline.phasor import SPEED_OF_LIGHT_M_PER_S, TWO_PI, wrap_phase

MAX_PAIRS = 400  # N1 * N2 above this: the ratio is not a usable unwrapping pair


def whole_hz(frequencies_hz: ArrayLike) -> list[int]:
    """The frequencies rounded to whole Hz (the unit of their gcd), or an InputError for none,
    a non-finite one or one below 0.5 Hz."""
    f = np.atleast_1d(np.asarray(frequencies_hz, dtype=np.float64))
    if f.ndim != 1 or f.size == 0 or not np.all(np.isfinite(f)) or np.any(f < 0.5):
        raise InputError("frequencies_hz", None, f"{f.tolist()} are not positive frequencies")
    return [round(float(x)) for x in f]


def unambiguous_range_m(frequencies_hz: ArrayLike, /) -> float:
    """Unambiguous range: ``c / (2 f)`` for one frequency, ``c / (2 gcd(f...))`` for several.

    The gcd is taken over the frequencies rounded to whole Hz.

    Examples
    --------
    >>> round(unambiguous_range_m(100e6), 4), round(unambiguous_range_m([100e6, 80e6]), 4)
    (1.499, 7.4948)
    """
    ints = whole_hz(frequencies_hz)
    if len(ints) == 1:
        return SPEED_OF_LIGHT_M_PER_S / (2.0 * float(np.atleast_1d(frequencies_hz)[0]))
    return SPEED_OF_LIGHT_M_PER_S / (2.0 * math.gcd(*ints))


def coprime_ratio(f1_hz: float, f2_hz: float, /) -> tuple[int, int]:
    """Coprime integers ``(N1, N2)`` with ``f1 : f2 = N1 : N2`` (whole Hz).

    Raises
    ------
    InputError
        ``frequencies_hz`` when ``N1 * N2 > 400``: the search would be long and its pairs too
        close together for any realistic noise.

    Examples
    --------
    >>> coprime_ratio(100e6, 80e6)
    (5, 4)
    """
    i1, i2 = whole_hz([f1_hz, f2_hz])
    g = math.gcd(i1, i2)
    n1, n2 = i1 // g, i2 // g
    if n1 * n2 > MAX_PAIRS:
        msg = (
            f"{f1_hz:g} Hz : {f2_hz:g} Hz reduces to {n1}:{n2}; N1*N2 = {n1 * n2} > {MAX_PAIRS} "
            "is not a usable unwrapping pair (choose frequencies with a small integer ratio)"
        )
        raise InputError("frequencies_hz", None, msg)
    return n1, n2


@lru_cache(maxsize=64)
def _search_set(n1: int, n2: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Sorted ``m = N2 k1 - N1 k2`` over the search set, with the ``k1`` and ``k2`` of each."""
    k1, k2 = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    m = (n2 * k1 - n1 * k2).ravel()
    order = np.argsort(m)
    return m[order], k1.ravel()[order], k2.ravel()[order]


@lru_cache(maxsize=64)
def pair_table(n1: int, n2: int) -> tuple[int, NDArray[np.int64], NDArray[np.int64]]:
    """The search as a look-up table: ``(c_min, k1, k2)`` indexed by ``ceil(2 t) - c_min``.

    Entry 0 is not a cell: NaN phases land there (counts -1, distances NaN).

    ``t = -x`` is the target of the search. For ``t`` in the half-open cell ``((c-1)/2, c/2]``
    the first member ``>= t`` is the same (members are integers), and the midpoints between
    consecutive members, where the choice flips, are multiples of 1/2: cell edges. A midpoint
    itself belongs to the lower member, as in ``|t - m_lo| <= |m_hi - t|``. Below the smallest
    member (above the largest) the cells give the end member, as the clipped search does.
    """
    m, k1_of, k2_of = _search_set(n1, n2)
    # every cell of the members' range, and at least the cells of phases in [0, 2 pi) (the
    # fast paths read the tables with take(mode="clip"), so the cells beyond are the ends)
    c = np.arange(min(2 * int(m[0]), 1 - 2 * n2), max(2 * int(m[-1]) + 1, 2 * n1) + 1)
    hi = np.clip(np.searchsorted(m, -(-c // 2)), 1, len(m) - 1)  # first member >= ceil(c / 2)
    lo = hi - 1
    pick = np.where(c <= m[lo] + m[hi], lo, hi)  # c / 2 <= midpoint
    # entry 0: NaN phases (cast to the most negative integer, or 0, then clipped): counts -1
    first = np.array([-1])
    return int(c[0]) - 1, np.concatenate([first, k1_of[pick]]), np.concatenate([first, k2_of[pick]])


def _wrap_cells(p1: NDArray[np.float64], p2: NDArray[np.float64], n1: int, n2: int) -> NDArray:
    """Index ``ceil(2 t) - c_min`` into :func:`pair_table` of phases in ``[0, 2 pi)``.

    ``2 t = (N1 phi2 - N2 phi1) / pi`` exactly as ``2 * (-(N2 phi1 - N1 phi2) / 2pi)`` rounds.
    Read the tables with ``take(mode="clip")``: out-of-range cells are the end members (as in
    the clipped search); NaN phases, cast to the most negative integer (or 0), read entry 0.
    """
    c_min = pair_table(n1, n2)[0]
    u = np.multiply(p2, n1, out=np.empty(np.broadcast_shapes(np.shape(p1), np.shape(p2))))
    u -= np.multiply(p1, n2)
    u /= np.pi
    np.ceil(u, out=u)
    u -= c_min
    with np.errstate(invalid="ignore"):  # NaN -> some integer; its distance stays NaN
        return u.astype(np.intp)


def _wrap_counts(
    p1: NDArray[np.float64], p2: NDArray[np.float64], n1: int, n2: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Chosen ``(n1, n2)`` for phases in ``[0, 2 pi)``; NaN phases give some pair (not -1)."""
    _, k1, k2 = pair_table(n1, n2)
    cell = _wrap_cells(p1, p2, n1, n2)
    return np.asarray(k1.take(cell, mode="clip")), np.asarray(k2.take(cell, mode="clip"))


@lru_cache(maxsize=64)
def pair_distance_table(
    n1: int, n2: int, r1: float, r2: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``r_i n_i`` of each cell of :func:`pair_table` (m); NaN in entry 0 (NaN phases)."""
    _, k1, k2 = pair_table(n1, n2)
    d1, d2 = k1 * r1, k2 * r2
    d1[0] = d2[0] = np.nan
    return d1, d2


@dataclass(frozen=True)
class Unwrapped:
    """Result of :func:`unwrap_two_frequency`; arrays broadcast from the phase inputs.

    Attributes
    ----------
    distance_m : ndarray of float64
        Unwrapped distance (half path, m) in ``[0, D)``; NaN where a phase is NaN.
    n1, n2 : ndarray of int64
        Wrap counts chosen for each frequency; -1 where a phase is NaN.
    residual_m : ndarray of float64
        ``d1 - d2`` (m) of the chosen pair: disagreement of the two frequencies.
    """

    distance_m: NDArray[np.float64]
    n1: NDArray[np.int64]
    n2: NDArray[np.int64]
    residual_m: NDArray[np.float64]


def unwrap_two_frequency(
    phase1_rad: ArrayLike,
    phase2_rad: ArrayLike,
    f1_hz: float,
    f2_hz: float,
    /,
    *,
    combine: Literal["high", "weighted"] = "high",
    weight1: ArrayLike | None = None,
    weight2: ArrayLike | None = None,
) -> Unwrapped:
    """Unwrap two wrapped phases of the same distance measured at two frequencies.

    Parameters
    ----------
    phase1_rad, phase2_rad : array_like
        Wrapped phases (rad), any shapes that broadcast; wrapped to ``[0, 2 pi)`` first.
    f1_hz, f2_hz : float
        Their modulation frequencies.
    combine : {'high', 'weighted'}
        'high': report the higher frequency's unwrapped distance (the paper). 'weighted':
        ``(w1 d1 + w2 d2) / (w1 + w2)``, inverse-variance weights.
    weight1, weight2 : array_like, optional
        Inverse-variance weights for 'weighted'; the pipeline passes ``A_i^2 f_i^2`` (the
        distance variance is ``~ 1 / (A^2 f^2)`` at equal noise). Default ``f_i^2`` (equal
        phase noise).

    Returns
    -------
    Unwrapped

    Examples
    --------
    >>> from tofeval.pipeline.phasor import distance_to_phase_rad
    >>> p1, p2 = (distance_to_phase_rad(5.0, f, wrap=True) for f in (100e6, 80e6))
    >>> u = unwrap_two_frequency(p1, p2, 100e6, 80e6)
    >>> round(float(u.distance_m), 9), int(u.n1), int(u.n2)
    (5.0, 3, 2)
    """
    n1_ratio, n2_ratio = coprime_ratio(f1_hz, f2_hz)
    if combine not in ("high", "weighted"):
        raise InputError("unwrap_two_frequency", "combine", f"{combine!r} is not high|weighted")
    p1, p2 = np.broadcast_arrays(wrap_phase(phase1_rad), wrap_phase(phase2_rad))
    dist, residual, cell = unwrap_wrapped(
        p1, p2, f1_hz, f2_hz, (n1_ratio, n2_ratio), combine, weight1, weight2
    )
    _, k1, k2 = pair_table(n1_ratio, n2_ratio)
    n1 = np.asarray(k1.take(cell, mode="clip"))  # -1 where a phase is NaN
    n2 = np.asarray(k2.take(cell, mode="clip"))
    return Unwrapped(distance_m=dist, n1=n1, n2=n2, residual_m=residual)


def unwrap_wrapped(p1, p2, f1_hz, f2_hz, ratio, combine, weight1=None, weight2=None):
    """:func:`unwrap_two_frequency` on phases already in ``[0, 2 pi)`` (or NaN), options checked.

    Returns ``(distance_m, residual_m, cell)``: ``cell`` indexes :func:`pair_table`
    (``mode="clip"``); a NaN phase (of either frequency) gives NaN distances.
    """
    r1 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f1_hz)
    r2 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f2_hz)
    cell = _wrap_cells(p1, p2, *ratio)
    offset1, offset2 = pair_distance_table(*ratio, r1, r2)
    d1 = np.multiply(p1, r1 / TWO_PI)  # r1 (phi1 / 2 pi + n1), to rounding
    d1 += offset1.take(cell, mode="clip")
    d2 = np.multiply(p2, r2 / TWO_PI)
    d2 += offset2.take(cell, mode="clip")
    residual = d1 - d2
    if combine == "high":
        dist = d1 if f1_hz >= f2_hz else d2
    else:
        w1 = np.asarray(f1_hz**2 if weight1 is None else weight1, dtype=np.float64)
        w2 = np.asarray(f2_hz**2 if weight2 is None else weight2, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            dist = (w1 * d1 + w2 * d2) / (w1 + w2)
    return np.asarray(dist, dtype=np.float64), residual, cell


def gross_error_probability_bound(
    sigma1_rad: ArrayLike, sigma2_rad: ArrayLike, n1: int, n2: int
) -> NDArray[np.float64]:
    """Classic estimate ``2 Q(pi / sqrt(N2^2 s1^2 + N1^2 s2^2))`` of the wrong-pair probability.

    It assumes both neighbours ``m +- 1`` of the true pair exist; see
    :func:`gross_error_probability` for the exact figure of a finite search set.
    """
    s1 = np.asarray(sigma1_rad, dtype=np.float64)
    s2 = np.asarray(sigma2_rad, dtype=np.float64)
    spread = np.sqrt(n2**2 * s1**2 + n1**2 * s2**2)
    with np.errstate(divide="ignore"):
        return 2.0 * ndtr(-np.pi / spread)


def _gaps(n1: int, n2: int) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """For m of the search set: distance to the next member above (a) and below (b), inf if none.

    Returned as ``(m_min, a, b)`` look-up arrays indexed by ``m - m_min``.
    """
    m = _search_set(n1, n2)[0]
    up = np.append(np.diff(m).astype(np.float64), np.inf)
    dn = np.insert(np.diff(m).astype(np.float64), 0, np.inf)
    a = np.full(m[-1] - m[0] + 1, np.nan)
    b = np.full(m[-1] - m[0] + 1, np.nan)
    a[m - m[0]] = up
    b[m - m[0]] = dn
    return int(m[0]), a, b


def _p_correct_cells(
    s_out: float,
    s_in: float,
    c_out: int,
    c_in: int,
    phi_out: NDArray,
    phi_in: NDArray,
    k_out: NDArray,
    k_in: NDArray,
    gap_up: NDArray,
    gap_dn: NDArray,
    n_quad: int,
) -> NDArray[np.float64]:
    """P(natural counts are (k_out, k_in) and eps in the no-error band), one value per cell.

    ``eps = (c_out e_out - c_in e_in) / 2pi`` must lie in ``(-gap_up / 2, gap_dn / 2)``; the
    outer noise ``e_out`` lies in ``[2pi k_out - phi_out, 2pi (k_out + 1) - phi_out)``, the inner
    ``e_in`` likewise. Integrated over ``e_out`` by Gauss-Legendre between break points, inner
    analytically (normal CDF).
    """
    tail = 8.5
    j_out_lo = np.maximum(TWO_PI * k_out - phi_out, -tail * s_out)
    j_out_hi = np.minimum(TWO_PI * (k_out + 1) - phi_out, tail * s_out)
    j_in_lo = TWO_PI * k_in - phi_in
    j_in_hi = TWO_PI * (k_in + 1) - phi_in
    # band for e_in given e_out: ((c_out e - pi gap_dn) / c_in, (c_out e + pi gap_up) / c_in)
    with np.errstate(invalid="ignore"):
        breaks = np.stack(
            [
                (c_in * j_in_hi - np.pi * gap_up) / c_out,
                (c_in * j_in_lo - np.pi * gap_up) / c_out,
                (c_in * j_in_hi + np.pi * gap_dn) / c_out,
                (c_in * j_in_lo + np.pi * gap_dn) / c_out,
            ],
            axis=-1,
        )
    fixed = s_out * np.array([-5.0, -3.0, -1.5, 0.0, 1.5, 3.0, 5.0])  # resolve the density
    breaks = np.concatenate(
        [
            np.where(np.isfinite(breaks), breaks, j_out_lo[:, None]),
            np.broadcast_to(fixed, (len(j_out_lo), len(fixed))),
        ],
        axis=1,
    )
    top = np.maximum(j_out_lo, j_out_hi)[:, None]
    edges = np.sort(
        np.concatenate([j_out_lo[:, None], np.clip(breaks, j_out_lo[:, None], top), top], axis=1),
        axis=1,
    )
    x, w = np.polynomial.legendre.leggauss(n_quad)
    a, b = edges[:, :-1, None], edges[:, 1:, None]  # (cells, pieces, 1)
    e = 0.5 * (a + b) + 0.5 * (b - a) * x
    wt = 0.5 * (b - a) * w
    band_lo = (c_out * e - np.pi * gap_dn[:, None, None]) / c_in
    band_hi = (c_out * e + np.pi * gap_up[:, None, None]) / c_in
    lo = np.maximum(band_lo, j_in_lo[:, None, None])
    hi = np.minimum(band_hi, j_in_hi[:, None, None])
    inner = np.where(hi > lo, ndtr(hi / s_in) - ndtr(lo / s_in), 0.0)
    dens = np.exp(-0.5 * (e / s_out) ** 2) / (s_out * np.sqrt(TWO_PI))
    return np.sum(wt * dens * inner, axis=(1, 2))


def _distance_nodes(
    s1: float, s2: float, n1: int, n2: int, lo: float, hi: float, n_quad: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Gauss-Legendre nodes and weights in ``u = d / D`` over ``[lo, hi)``, weights summing to 1.

    ``P_ok(u)`` is smooth but changes over a few noise widths around every wrap point of either
    frequency (``u = k / N_i``); the rule is split there and at ``+-1, 3, 8.5`` widths.
    """
    cuts = [lo, hi]
    for n, s in ((n1, s1), (n2, s2)):
        width = s / (TWO_PI * n)
        for k in range(n + 1):
            cuts.extend(k / n + sign * t * width for sign in (-1, 1) for t in (0.0, 1.0, 3.0, 8.5))
    cuts = np.unique(np.clip(cuts, lo, hi))
    x, w = np.polynomial.legendre.leggauss(n_quad)
    a, b = cuts[:-1, None], cuts[1:, None]
    nodes = (0.5 * (a + b) + 0.5 * (b - a) * x).ravel()
    weights = (0.5 * (b - a) * w).ravel() / (hi - lo)
    return nodes, weights


def _gross_error_probability_one(
    s1: float, s2: float, n1: int, n2: int, lo: float, hi: float, n_quad: int
) -> float:
    if s1 == 0.0 and s2 == 0.0:
        return 0.0
    m_min, gap_a, gap_b = _gaps(n1, n2)
    # Outer integration over the noise whose density is narrower than the inner CDF's step.
    swap = s1 > s2 * n1 / n2
    s_out, s_in = (s2, s1) if swap else (s1, s2)
    c_out, c_in = (n1, n2) if swap else (n2, n1)  # eps = (N2 e1 - N1 e2) / 2pi
    n_out, n_in = (n2, n1) if swap else (n1, n2)
    u, u_weight = _distance_nodes(s1, s2, n1, n2, lo, hi, n_quad)  # true distance / D
    phi_out, phi_in = TWO_PI * n_out * u, TWO_PI * n_in * u
    base_out, base_in = np.floor(n_out * u), np.floor(n_in * u)
    reach_out = 1 + math.ceil(8.5 * s_out / TWO_PI)
    reach_in = 1 + math.ceil(8.5 * s_in / TWO_PI)
    p_ok = np.zeros(len(u))
    for d_out in range(-reach_out, reach_out + 1):
        for d_in in range(-reach_in, reach_in + 1):
            k_out, k_in = base_out + d_out, base_in + d_in
            ok = (k_out >= 0) & (k_out < n_out) & (k_in >= 0) & (k_in < n_in)
            if not ok.any():
                continue
            k1, k2 = (k_in, k_out) if swap else (k_out, k_in)
            m = (n2 * k1 - n1 * k2)[ok].astype(np.intp)
            a, b = gap_a[m - m_min], gap_b[m - m_min]
            # eps band (-a/2, b/2); swapping the roles negates eps, so the band mirrors.
            g_up, g_dn = (b, a) if swap else (a, b)
            if s_out == 0.0:
                e_out_lo = TWO_PI * k_out[ok] - phi_out[ok]
                at0 = (e_out_lo <= 0) & (e_out_lo + TWO_PI > 0)
                j_in_lo = TWO_PI * k_in[ok] - phi_in[ok]
                e_lo = np.maximum(-np.pi * g_dn / c_in, j_in_lo)
                e_hi = np.minimum(np.pi * g_up / c_in, j_in_lo + TWO_PI)
                val = np.where(at0 & (e_hi > e_lo), ndtr(e_hi / s_in) - ndtr(e_lo / s_in), 0.0)
            else:
                val = _p_correct_cells(
                    s_out,
                    s_in,
                    c_out,
                    c_in,
                    phi_out[ok],
                    phi_in[ok],
                    k_out[ok],
                    k_in[ok],
                    g_up,
                    g_dn,
                    n_quad,
                )
            p_ok[ok] += val
    return float(max(0.0, 1.0 - p_ok @ u_weight))


def gross_error_probability(
    sigma1_rad: ArrayLike,
    sigma2_rad: ArrayLike,
    n1: int,
    n2: int,
    *,
    range_fraction: tuple[float, float] = (0.0, 1.0),
    n_quad: int = 8,
) -> NDArray[np.float64]:
    """Probability that :func:`unwrap_two_frequency` picks a wrong pair (a gross error).

    Exact for independent Gaussian phase noise ``s1, s2`` (rad) and a true distance uniform in
    ``[0, D)``, evaluated by quadrature.

    Parameters
    ----------
    sigma1_rad, sigma2_rad : array_like
        Phase-noise sigmas at ``f1`` and ``f2`` (broadcast together).
    n1, n2 : int
        The coprime ratio ``f1 : f2`` (:func:`coprime_ratio`).
    range_fraction : (float, float), optional
        The true distance is uniform in ``[lo D, hi D)``; default the whole combined range.
        ``(0.05, 0.95)`` leaves out the range ends (see Notes).
    n_quad : int, optional
        Gauss-Legendre nodes per smooth piece of the noise and distance integrals.

    Returns
    -------
    ndarray of float64
        Probabilities, shape of the broadcast sigmas.

    Notes
    -----
    Let ``Phi_i = 2 pi d / r_i`` be the true total phases (``N2 Phi1 = N1 Phi2``), ``e_i`` the
    noise, ``Psi_i = Phi_i + e_i`` and ``k_i = floor(Psi_i / 2pi)`` the *natural* wrap counts, so
    the measured phase is ``Psi_i - 2 pi k_i``. Then ``x = (N2 phi1 - N1 phi2) / 2pi =
    eps - m_nat`` with ``eps = (N2 e1 - N1 e2) / 2pi`` and ``m_nat = N2 k1 - N1 k2``. The search
    returns the member of ``M`` nearest to ``m_nat - eps``; it is right iff ``(k1, k2)`` lies in the
    search set and ``-a/2 < eps < b/2``, where ``a`` (``b``) is the distance from ``m_nat`` to the
    next member of ``M`` above (below), infinite if none. Hence

        P_ok(d) = sum over (k1, k2) in the set of P(e1 in J1(k1), e2 in J2(k2), -a/2 < eps < b/2),

    ``J_i(k) = [2 pi k - Phi_i, 2 pi (k + 1) - Phi_i)``, and ``P_err = 1 - mean_d P_ok(d)``. The
    inner probability over ``e2`` (given ``e1``) is a difference of normal CDFs; the outer
    integral is Gauss-Legendre between the break points where the band meets the cell edges.

    In the small-noise limit (no noise-driven change of wrap count), this reduces to
    ``sum over true pairs w * [Q(a / (2 s_eps)) + Q(b / (2 s_eps))]``, ``w`` the fraction of
    ``[0, D)`` where the pair is the true one and ``s_eps = sqrt(N2^2 s1^2 + N1^2 s2^2) / 2pi``.
    With ``a = b = 1`` everywhere this is the classic ``2 Q(pi / sqrt(...))``. For 5:4 the true
    pairs ``m = 4`` and ``m = -3`` (10 % of the range) each lack one neighbour, so the error rate is
    about 5 % below the classic figure at low noise; at high noise the range ends (a phase wrapping
    out of the search set near ``d = 0`` or ``d = D``) add errors the classic figure ignores.
    """
    s1, s2 = np.broadcast_arrays(
        np.asarray(sigma1_rad, dtype=np.float64), np.asarray(sigma2_rad, dtype=np.float64)
    )
    if np.any(~np.isfinite(s1) | ~np.isfinite(s2) | (s1 < 0) | (s2 < 0)):
        raise InputError("sigma_rad", None, "phase-noise sigmas must be finite and >= 0")
    lo, hi = (float(x) for x in range_fraction)
    if not 0.0 <= lo < hi <= 1.0:
        raise InputError("range_fraction", None, f"{range_fraction} is not 0 <= lo < hi <= 1")
    out = np.empty(s1.shape)
    for idx in np.ndindex(s1.shape):
        out[idx] = _gross_error_probability_one(
            float(s1[idx]), float(s2[idx]), int(n1), int(n2), lo, hi, n_quad
        )
    return out


__all__ = [
    "Unwrapped",
    "coprime_ratio",
    "gross_error_probability",
    "gross_error_probability_bound",
    "unambiguous_range_m",
    "unwrap_two_frequency",
]

"""Stage-constrained registration: estimate the stage's few parameters, not 6 dof per capture.

The poses of all captures are those of one :class:`~fusion.stage.RotationStage`:
``T_i = Tr(p) Rot(a, s theta_i) Tr(-p)`` with ``s = +1`` (camera on the stage) or ``-1``
(object on a turntable). The unknowns are

- the axis direction ``a`` (2 dof: a small rotation of the prior axis about two perpendicular
  directions),
- the axis point ``p`` (2 dof, perpendicular to the prior axis; a shift along the axis changes
  nothing),
- one angle correction ``delta_i`` per capture, ``theta_i = nominal_i + delta_i``, with
  ``delta_0 = 0`` fixed (the gauge: capture 0 keeps its nominal angle, so with a nominal angle of
  0 the reference frame is capture 0's frame and the other angles are relative to it).

For ``n`` captures that is ``n + 3`` parameters instead of ``6 (n - 1)``, which is what makes sparse
spot captures usable: individually they barely overlap point for point, but every capture's spots
fall on surfaces sampled densely by all the others together (the growing fused model).

Algorithm (outer iterations re-find correspondences, as ICP does):

1. Once: a normal for every point from its own capture, by PCA of its ``neighbours`` nearest
   points of that capture within ``normal_radius_m`` (default 2.5 x the capture's spot spacing, so
   that a sparse lattice still gives a two-dimensional patch). Patches that are not planar
   (smallest / middle eigenvalue above ``planarity``: edges, corners) get no normal. Normals
   fitted to the fused model would be worse: in a pan the nearest points of other captures are
   the same spot seen at neighbouring angles, a collinear "trail" without a plane, and fitting
   across captures lets the registration collapse onto such trails.
   With ``normals="fused"`` they are re-fitted instead from the fused model (every capture at
   the current poses, ``fused_normal_radius_m``, at least 6 points) while the poses still move
   by more than half the residuals' robust sigma, and then held: on a small curved object seen
   by sparse spots (a turntable) a capture's own patch is lopsided on a ball or a cone, its
   normal tilts by up to ~10 deg, and that tilt times the spots' tangential offsets biased the
   angles (noise-free study object: RMS 0.078 deg with the captures' own normals, 0.0039 with
   fused ones, 0.0026 with the mesh's exact normals; tests/fusion/test_fusion_fused_normals.py).
   Only the points whose own patch is planar keep a normal (edges stay out); a point with too
   few fused points around it, or a fused patch that is not planar, keeps its own, and every
   fused normal takes the sign of the point's own.
2. Transform all captures with the current parameters (the fused model). Every point with a
   normal (or a fixed random subset, ``max_residuals``) is a source; its anchors are the
   ``anchors_per_point`` points of *other* captures, among its 3-D nearest within the
   correspondence distance and with a normal within 45 deg of its own, that lie closest to the
   source's *ray* (``selection="ray"``: the line from its camera centre through it). A ToF range
   error moves a point along its ray, so this choice does not depend on the source's own noise;
   taking the 3-D nearest instead prefers anchors towards which the noise pushed the source and
   biased the pan angles by about 0.1 deg in tests. ``selection="nearest"`` is for data that
   are not in sensor-centred camera frames (the Stanford scans).
3. Minimise the robust cost of the residuals ``r = mean_k m_k . (T_s x - T_k y_k)`` over all
   parameters at once. ``m_k`` is the symmetric normal ``(n_s + n_k) / 2`` (Rusinkiewicz 2019:
   it cancels the curvature bias of point-to-plane on curved surfaces to second order; plain
   ``n_k`` with ``objective="point_to_plane"``), turned with the captures. Both ends of each
   residual move with their own capture's pose, so the captures are solved jointly. The cost is
   ``scipy.optimize.least_squares``'s robust cost (``loss``, scale twice the robust sigma of the
   residuals), minimised by Levenberg-Marquardt on the normal equations of the analytic, sparse
   Jacobian (see :class:`_PairProblem` and :func:`_robust_gauss_newton` for why not
   ``least_squares`` itself).
4. Stop when no point moves by more than ``tolerance_m`` between outer iterations.

A sequence of correspondence distances runs coarse to fine (each level to convergence).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .registration import Registration, RegistrationResult, median_spacing_m
from .stage import (
    Mode,
    RotationStage,
    fit_stage_to_poses,
    perpendicular_basis,
    rotation_about_axis,
)

__all__ = ["StageConstrained", "capture_normals"]

#: largest dense Jacobian (entries, 8 bytes each) before the sparse form is used: the dense
#: normal equations cost rows x parameters^2, the sparse ones rows x (entries per row)^2, so
#: the sparse form pays for large Jacobians; the limit is where both took the same time in
#: the fusion benchmark's pans (figures in benchmarks/README.md)
_DENSE_JACOBIAN_MAX = 1_000_000
#: nearest points of the fused model, and the fewest within its radius, of a fused normal
_FUSED_NEIGHBOURS = 16
_FUSED_MIN_POINTS = 6
#: pairs (and sources) per chunk of the per-pair arithmetic: its (chunk, 3) temporaries stay
#: in the L2 cache (whole-array temporaries, 9-18 MB each at 36-72 captures, made the time per
#: point grow with the points)
_CHUNK = 8192


def capture_normals(
    points: NDArray[np.float64],
    /,
    *,
    neighbours: int = 8,
    radius_m: float,
    planarity: float = 0.3,
    min_points: int = 3,
) -> NDArray[np.float64]:
    """PCA normals of one capture; NaN where the neighbourhood is too small or not planar.

    Parameters
    ----------
    points : ndarray of shape (N, 3)
        Finite points of one capture, in m.
    neighbours : int
        Nearest points (including the point itself) of the patch.
    radius_m : float
        Largest distance of a patch point; at least 3 points must lie within it.
    planarity : float
        Largest ratio of the smallest to the middle eigenvalue of the patch covariance.
    min_points : int
        Fewest patch points (at least 3) for a normal.

    Returns
    -------
    ndarray of shape (N, 3)
        Unit normals (sign arbitrary) or NaN rows.
    """
    n = points.shape[0]
    out = np.full((n, 3), np.nan)
    k = min(neighbours, n)
    if k < 3:
        return out
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius_m, workers=-1)
    use = np.isfinite(dist)
    count = use.sum(axis=1)
    idx = np.where(use, idx, 0)
    w = use / np.maximum(count, 1)[:, None]
    y = points[idx]
    centre = np.einsum("mk,mkj->mj", w, y)
    d = y - centre[:, None, :]
    cov = np.einsum("mk,mki,mkj->mij", w, d, d)
    vals, vecs = np.linalg.eigh(cov)
    with np.errstate(divide="ignore", invalid="ignore"):
        good = (
            (count >= max(3, min_points)) & (vals[:, 0] <= planarity * vals[:, 1])
            & (vals[:, 1] > 0.01 * vals[:, 2])
        )
    out[good] = vecs[good, :, 0]
    return out


def _loss_rho(z: NDArray[np.float64], loss: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Robust loss rho(z) and its derivative for z = (r / f_scale)^2 (scipy's definitions)."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "soft_l1":
        t = np.sqrt(1.0 + z)
        return 2.0 * (t - 1.0), 1.0 / t
    if loss == "huber":
        big = z > 1.0
        sz = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / sz, 1.0)
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    if loss == "arctan":
        return np.arctan(z), 1.0 / (1.0 + z**2)
    msg = f"loss must be one of linear, soft_l1, huber, cauchy, arctan; got {loss!r}"
    raise ValueError(msg)


def _robust_gauss_newton(
    fun: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    jac: Callable[[NDArray[np.float64]], sparse.csr_array],
    x0: NDArray[np.float64],
    *,
    loss: str,
    f_scale: float,
    max_iterations: int = 10,
    ftol: float = 1e-6,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Levenberg-Marquardt on the robust cost ``0.5 f^2 sum rho((r/f)^2)`` (IRLS weights).

    The same cost as ``scipy.optimize.least_squares(loss=..., f_scale=...)``, solved through the
    P x P normal equations of a *sparse* Jacobian (each residual touches two angles and the four
    axis parameters): with tens of thousands of residuals, least_squares' dense trust-region
    steps (an SVD of the full Jacobian, or LSMR iterations) took seconds each on a loaded 2-core
    machine, the sparse normal equations take milliseconds.
    """
    x = x0.copy()
    r = fun(x)

    def cost(res: NDArray[np.float64]) -> float:
        return 0.5 * f_scale**2 * float(np.sum(_loss_rho((res / f_scale) ** 2, loss)[0]))

    c = cost(r)
    mu = 1e-3
    nfev = 1
    for _ in range(max_iterations):
        j = jac(x)
        w = _loss_rho((r / f_scale) ** 2, loss)[1]
        if sparse.issparse(j):
            wj = sparse.diags_array(w) @ j
            h = np.asarray((j.T @ wj).todense())
            g = np.asarray(wj.T @ r).ravel()
        else:  # einsum, not BLAS: as fast here, and no threads spinning on a busy machine
            wj = w[:, None] * j
            h = np.einsum("ij,ik->jk", j, wj, optimize=False)
            g = np.einsum("ij,i->j", wj, r, optimize=False)
        diag = np.maximum(np.diag(h), 1e-30)
        improved = False
        for _ in range(10):
            step = -np.linalg.solve(h + mu * np.diag(diag), g)
            r_new = fun(x + step)
            nfev += 1
            c_new = cost(r_new)
            if np.isfinite(c_new) and c_new <= c:
                improved = True
                break
            mu *= 4.0
        if not improved:
            break
        c_old = c
        x, r, c = x + step, r_new, c_new
        mu = max(mu / 3.0, 1e-9)
        if c_old - c <= ftol * c_old:
            break
    return x, r, nfev


def _with_angle_prior(residuals, jacobian, model: _StageModel, scale: float):
    """Append the prior rows ``scale * delta_i`` (one per free angle) to a residual function."""
    n_ang = model.n - 1
    block = np.zeros((n_ang, model.n_par))
    block[:, model.n_axis :] = scale * np.eye(n_ang)

    def fun(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([residuals(x), scale * x[model.n_axis :]])

    def jac(x: NDArray[np.float64]):
        j = jacobian(x)
        if sparse.issparse(j):
            return sparse.vstack([j, sparse.csr_array(block)], format="csr")
        return np.vstack([j, block])

    return fun, jac


class _StageModel:
    """Parameter vector <-> poses for a stage with a fixed prior axis basis."""

    def __init__(
        self,
        stage: RotationStage,
        nominal_deg: NDArray[np.float64],
        *,
        fit_axis_direction: bool,
        fit_axis_point: bool,
    ) -> None:
        self.a0 = stage.axis_direction.copy()
        self.p0 = stage.axis_point_m.copy()
        self.u1, self.u2 = perpendicular_basis(self.a0)
        self.sign = stage.sign
        self.mode = stage.mode
        self.nominal_rad = np.deg2rad(nominal_deg)
        self.fit_dir = fit_axis_direction
        self.fit_point = fit_axis_point
        self.n = nominal_deg.size
        self.n_axis = 2 * int(fit_axis_direction) + 2 * int(fit_axis_point)
        self.n_par = self.n_axis + self.n - 1

    def unpack(
        self, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Axis direction, axis point, angles (rad) for a parameter vector."""
        i = 0
        a = self.a0
        if self.fit_dir:
            a = Rotation.from_rotvec(x[0] * self.u1 + x[1] * self.u2).apply(self.a0)
            i = 2
        p = self.p0
        if self.fit_point:
            p = self.p0 + x[i] * self.u1 + x[i + 1] * self.u2
            i += 2
        theta = self.nominal_rad + np.concatenate([[0.0], x[i:]])
        return a, p, theta

    def rigid(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Rotations (n, 3, 3) and translations (n, 3)."""
        a, p, theta = self.unpack(x)
        rot = rotation_about_axis(a, self.sign * theta)
        return rot, p - rot @ p

    def poses(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        rot, trans = self.rigid(x)
        out = np.zeros((self.n, 4, 4))
        out[:, :3, :3] = rot
        out[:, :3, 3] = trans
        out[:, 3, 3] = 1.0
        return out

    def stage(self, x: NDArray[np.float64]) -> RotationStage:
        a, p, _ = self.unpack(x)
        return RotationStage(a, p, self.mode)


def _cross(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise cross product of (M, 3) arrays (or one of them (3,)), without np.cross overhead."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def _dot(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.einsum("mj,mj->m", u, v)


class _PairProblem:
    """Point-to-plane residuals of fixed correspondences, and their sparse Jacobian.

    Residual ``m`` belongs to one source point ``x_s`` and averages its point-to-plane distances
    to a few anchors of other captures: ``r_m = mean_k n_k . (T_s x_s - T_k y_k)`` (``n_k`` the
    anchor's normal, turned with its capture). Averaging over anchors lowers the noise of the
    "model" side of each residual without a normal fitted across captures.

    All Jacobian entries are analytic. For a point ``X = p + R (x - p)`` of a capture at angle
    ``theta`` (pose rotation ``R = Rot(a, s theta)``), with ``L = (X_s - p) x n_k`` and
    ``q = u - R u`` (per capture, for ``u`` one of the two directions perpendicular to the axis):

    - angles: ``dX/dtheta = s a x (X - p)`` and ``dn/dtheta = s a x n`` give
      ``dr/dtheta_s = s a . L = -dr/dtheta_k`` (turning both ends together changes nothing);
    - axis point ``p += t u``: ``dX/dt = q``, normals do not change: ``dr/dt = n . (q_s - q_k)``;
    - axis tilt ``a -> Rot(e u) a`` (this conjugates ``R``): ``dX/de = q x (X - p)`` and
      ``dn/de = q x n``, which reduce to ``dr/de = (q_s - q_k) . L`` (exact at zero tilt from the
      prior axis, first order in that tilt otherwise: that only affects the step, not the
      solution).
    """

    def __init__(
        self,
        model: _StageModel,
        pts: NDArray[np.float64],
        normals_local: NDArray[np.float64],
        bounds: NDArray[np.int64],
        labels: NDArray[np.int64],
        src: NDArray[np.int64],
        dst: NDArray[np.int64],
        row: NDArray[np.int64],
        col: NDArray[np.int64],
        symmetric: bool,
    ) -> None:
        self.model = model
        self.pts, self.nl, self.bounds = pts, normals_local, bounds
        self.src, self.dst = src, dst
        self.ls, self.ld = labels[src], labels[dst]
        self.cs, self.cd = col[self.ls], col[self.ld]
        self.row = row
        self.n_rows = int(row.max()) + 1 if row.size else 0
        self.w = 1.0 / np.bincount(row, minlength=self.n_rows)[row]
        self.m_src, self.m_dst = self.cs >= 0, self.cd >= 0
        self.symmetric = symmetric
        self.sigma: NDArray[np.float64] | None = None  # normal sign alignment, fixed per problem

    def _terms(
        self, x: NDArray[np.float64], jacobian: bool
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Per pair its residual ``m . (X_s - X_d)`` and, with ``jacobian``, its five Jacobian
        terms ``L . a`` and, per axis-perpendicular direction ``u``, ``dq . L`` and ``dq . m``
        (``L`` the lever, ``dq = q_s - q_d``, ``q = u - R u``: see the class docstring), in
        chunks of ``_CHUNK`` pairs."""
        model = self.model
        rot, trans = model.rigid(x)
        x_all = np.empty_like(self.pts)
        n_all = np.empty_like(self.pts)
        for i in range(rot.shape[0]):
            sl = slice(self.bounds[i], self.bounds[i + 1])
            x_all[sl] = self.pts[sl] @ rot[i].T + trans[i]
            n_all[sl] = self.nl[sl] @ rot[i].T
        a, p, _ = model.unpack(x)
        qs = [u - rot @ u for u in (model.u1, model.u2)]  # per capture
        n_pairs = self.src.size
        if self.symmetric and self.sigma is None:  # fixed at the problem's first evaluation
            self.sigma = np.empty(n_pairs)
            for lo in range(0, n_pairs, _CHUNK):
                sl = slice(lo, lo + _CHUNK)
                dots = _dot(n_all[self.src[sl]], n_all[self.dst[sl]])
                self.sigma[sl] = np.where(dots < 0, -1.0, 1.0)
        residual = np.empty(n_pairs)
        terms = np.empty((n_pairs, 5)) if jacobian else None
        for lo in range(0, n_pairs, _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            xs, xd, m = x_all[self.src[sl]], x_all[self.dst[sl]], n_all[self.dst[sl]]
            e = xs - xd
            if self.symmetric:
                ns = self.sigma[sl, None] * n_all[self.src[sl]]
                m = 0.5 * (ns + m)
            residual[sl] = _dot(m, e)
            if terms is None:
                continue
            lever = _cross(xs - p, m)
            if self.symmetric:
                lever += 0.5 * _cross(ns, e)
            terms[sl, 0] = lever @ a
            for u, q in enumerate(qs):
                dq = q[self.ls[sl]] - q[self.ld[sl]]
                terms[sl, 1 + 2 * u] = _dot(dq, lever)
                terms[sl, 2 + 2 * u] = _dot(dq, m)
        return residual, terms

    def _rows(self, per_pair: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.bincount(self.row, weights=self.w * per_pair, minlength=self.n_rows)

    def residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._rows(self._terms(x, False)[0])

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64] | sparse.csr_array:
        """Jacobian: per residual the axis parameters and the angles of its captures.

        Dense (``n_rows x n_par``) up to ``_DENSE_JACOBIAN_MAX`` entries (the normal equations
        are then one product, as fast as the sparse products for up to about 20 parameters),
        sparse above it (their cost grows with the entries per row, not with the parameters).
        """
        model = self.model
        _, terms = self._terms(x, True)
        axis_cols = []
        for u in range(2):  # u1, u2
            if model.fit_dir:
                axis_cols.append((0, self._rows(terms[:, 1 + 2 * u])))
            if model.fit_point:
                axis_cols.append((1, self._rows(terms[:, 2 + 2 * u])))
        # column order: tilt u1, tilt u2, point u1, point u2 (as in _StageModel.unpack)
        ordered = [c for kind in (0, 1) for k, c in axis_cols if k == kind]
        v = model.sign * self.w * terms[:, 0]
        if self.n_rows * model.n_par <= _DENSE_JACOBIAN_MAX:
            # dense: one bincount over (row, column) cells, then the normal equations
            flat = np.concatenate([self.row[self.m_src] * model.n_par + self.cs[self.m_src],
                                   self.row[self.m_dst] * model.n_par + self.cd[self.m_dst]])
            vals = np.concatenate([v[self.m_src], -v[self.m_dst]])
            jac = np.bincount(flat, weights=vals, minlength=self.n_rows * model.n_par)
            jac = jac.reshape(self.n_rows, model.n_par)
            for k, c in enumerate(ordered):
                jac[:, k] = c
            return jac
        rows_axis = np.repeat(np.arange(self.n_rows), model.n_axis)
        cols_axis = np.tile(np.arange(model.n_axis), self.n_rows)
        vals_axis = np.column_stack(ordered).ravel() if ordered else np.zeros(0)
        rows = np.concatenate([rows_axis, self.row[self.m_src], self.row[self.m_dst]])
        cols = np.concatenate([cols_axis, self.cs[self.m_src], self.cd[self.m_dst]])
        vals = np.concatenate([vals_axis, v[self.m_src], -v[self.m_dst]])
        return sparse.csr_array((vals, (rows, cols)), shape=(self.n_rows, model.n_par))


class StageConstrained(Registration):
    """Stage-constrained registration (see the module docstring for the model and algorithm).

    Parameters
    ----------
    mode : {"camera_on_stage", "object_on_turntable"}
        Used only when no ``stage`` is passed to :meth:`register` and the stage is fitted to the
        prior poses; a given stage carries its own mode.
    fit_axis_direction, fit_axis_point : bool
        Estimate the axis direction / axis point (else hold the prior's). Hold the direction when
        it is known (a calibrated turntable) and the data are few.
    neighbours : int
        Points of a capture that make each normal's patch (k nearest).
    normal_radius_m : float, optional
        Largest patch radius; default 2.5 x the capture's median spot spacing.
    max_correspondence_m : float or sequence of float, optional
        Largest distance to a correspondence; a decreasing sequence runs coarse to fine. Default:
        twice the median spot spacing within a capture.
    max_outer_iterations : int
        Cap on correspondence updates over all levels.
    tolerance_m : float, optional
        Converged when no point moves more than this between outer iterations (m). Default:
        spacing / 300, or three moves in a row below a tenth of the data residuals' robust sigma,
        or five below a quarter of it that no longer shrink while that sigma changes by less
        than 1 % (sparse captures of small objects keep flipping a few correspondences: a limit
        cycle whose moves are far below the fit's own uncertainty).
    max_residuals : int or None
        Use at most this many source points (a fixed random subset, ``seed``); ``None`` (default)
        uses every point with a normal. Each point's range noise is information about its
        capture's angle: sub-sampling trades angle precision for speed.
    loss : {"soft_l1", "huber", "cauchy", "arctan", "linear"}
        Robust loss, with ``scipy.optimize.least_squares``'s definitions.
    min_fitness : float
        Minimum fraction of sources with a correspondence; below it the registration stops
        with ``converged=False``.
    planarity : float
        Largest ratio of smallest to middle PCA eigenvalue of a patch that still counts as a plane.
    selection : {"ray", "nearest"}
        How anchors are chosen among the candidates (module docstring, step 2). ``"ray"`` needs
        captures in camera frames with the camera centre at the origin (ToF captures).
    anchors_per_point : int
        Anchors averaged in each residual.
    objective : {"symmetric", "point_to_plane"}
        Normal of each residual: the mean of source and anchor normals, or the anchor's.
    seed : int
        Seed of the residual subsample.
    normals : {"capture", "fused"}
        Where each point's normal comes from (module docstring, step 1): its own capture (the
        default; a pan's fused model holds trails, not planes), or the fused model while the
        poses move (small curved objects seen by sparse spots, low noise).
    fused_normal_radius_m : float, optional
        Patch radius of a fused normal; default 0.67 x the capture's median spot spacing.
    angle_sigma_deg : float, optional
        Standard deviation of the prior angles (the encoder's error, deg). When given, every
        angle correction ``delta_i`` also pays ``(delta_i / angle_sigma_deg)^2`` in units of the
        data residuals' robust variance: a maximum a posteriori estimate that keeps the prior
        where the captures cannot measure an angle better than the encoder (a sparse object on a
        turntable), and changes nothing where they can (``None``, the default: no prior).

    Notes
    -----
    Measured on the 36-capture pan of the tests (2700 spots each, 2 mm noise, 0.2 deg encoder
    noise, 0.5 deg axis tilt): every angle within 0.0055 deg; over 8 other noise seeds the worst
    capture's error averaged 0.011 deg (largest 0.018 deg); about 6 s CPU. See
    ``tests/fusion/test_fusion_pan.py``.

    ``anchors_per_point`` matters on interleaved pans: a source's anchors closest to its ray
    come from the captures nearest it in the interleave, so with few anchors each capture is
    tied to a chain of neighbours and the errors add up along the pan (an angle error growing
    with the angle, with the axis rolled). On simulated pipeline captures of a room corner,
    12-16 anchors gave smaller worst angle errors than 4 and an axis several times closer to
    the truth, at more CPU time (figures in benchmarks/README.md). Small sparse objects (a
    turntable) want few, near anchors instead: far ones sit on other curved parts.
    """

    name: ClassVar[str] = "stage_constrained"

    def __init__(
        self,
        *,
        mode: Mode = "camera_on_stage",
        fit_axis_direction: bool = True,
        fit_axis_point: bool = True,
        neighbours: int = 8,
        normal_radius_m: float | None = None,
        max_correspondence_m: float | Sequence[float] | None = None,
        max_outer_iterations: int = 30,
        tolerance_m: float | None = None,
        max_residuals: int | None = None,
        loss: Literal["soft_l1", "huber", "cauchy", "arctan", "linear"] = "soft_l1",
        min_fitness: float = 0.2,
        planarity: float = 0.3,
        selection: Literal["ray", "nearest"] = "ray",
        anchors_per_point: int = 2,
        objective: Literal["symmetric", "point_to_plane"] = "symmetric",
        seed: int = 0,
        angle_sigma_deg: float | None = None,
        normals: Literal["capture", "fused"] = "capture",
        fused_normal_radius_m: float | None = None,
    ) -> None:
        if neighbours < 3:
            msg = f"neighbours must be >= 3 to fit a plane, got {neighbours!r}"
            raise ValueError(msg)
        if max_correspondence_m is not None:
            dists = np.atleast_1d(np.asarray(max_correspondence_m, dtype=np.float64))
            if (
                dists.ndim != 1
                or dists.size == 0
                or not (np.isfinite(dists).all() and (dists > 0).all())
            ):
                msg = (
                    "max_correspondence_m must be > 0 (one value or a sequence), "
                    f"got {max_correspondence_m!r}"
                )
                raise ValueError(msg)
        if normals not in ("capture", "fused"):
            msg = f"normals must be 'capture' or 'fused', got {normals!r}"
            raise ValueError(msg)
        self.normals = normals
        self.fused_normal_radius_m = fused_normal_radius_m
        for name, value in (("tolerance_m", tolerance_m), ("normal_radius_m", normal_radius_m),
                            ("fused_normal_radius_m", fused_normal_radius_m)):
            if value is not None and not (np.isfinite(value) and value > 0):
                msg = f"{name} must be None or finite and > 0, got {value!r}"
                raise ValueError(msg)
        if max_outer_iterations < 1:
            msg = f"max_outer_iterations must be >= 1, got {max_outer_iterations!r}"
            raise ValueError(msg)
        if max_residuals is not None and max_residuals < 10:
            msg = f"max_residuals must be None or >= 10, got {max_residuals!r}"
            raise ValueError(msg)
        self.mode = mode
        self.fit_axis_direction = bool(fit_axis_direction)
        self.fit_axis_point = bool(fit_axis_point)
        self.neighbours = int(neighbours)
        self.normal_radius_m = normal_radius_m
        self.max_correspondence_m = max_correspondence_m
        self.max_outer_iterations = int(max_outer_iterations)
        self.tolerance_m = tolerance_m
        self.max_residuals = max_residuals
        self.loss = loss
        self.min_fitness = float(min_fitness)
        self.planarity = float(planarity)
        if selection not in ("ray", "nearest"):
            msg = f"selection must be 'ray' or 'nearest', got {selection!r}"
            raise ValueError(msg)
        self.selection = selection
        if anchors_per_point < 1:
            msg = f"anchors_per_point must be >= 1, got {anchors_per_point!r}"
            raise ValueError(msg)
        self.anchors_per_point = int(anchors_per_point)
        if objective not in ("symmetric", "point_to_plane"):
            msg = f"objective must be 'symmetric' or 'point_to_plane', got {objective!r}"
            raise ValueError(msg)
        self.objective = objective
        self.seed = int(seed)
        finite_positive = angle_sigma_deg is None or (
            np.isfinite(angle_sigma_deg) and angle_sigma_deg > 0)
        if not finite_positive:
            msg = f"angle_sigma_deg must be None or finite and > 0, got {angle_sigma_deg!r}"
            raise ValueError(msg)
        self.angle_sigma_deg = None if angle_sigma_deg is None else float(angle_sigma_deg)

    def _register(
        self,
        clouds: list[NDArray[np.float64]],
        prior: NDArray[np.float64],
        stage: RotationStage | None,
        angles_deg: NDArray[np.float64] | None,
    ) -> RegistrationResult:
        n = len(clouds)
        if stage is None:
            fit = fit_stage_to_poses(prior, mode=self.mode)
            stage, angles_deg = fit.stage, fit.angles_deg
        assert angles_deg is not None
        model = _StageModel(
            stage,
            angles_deg,
            fit_axis_direction=self.fit_axis_direction,
            fit_axis_point=self.fit_axis_point,
        )
        spacing = median_spacing_m(clouds)
        levels = (
            [2.0 * spacing]
            if self.max_correspondence_m is None
            else [float(v) for v in np.atleast_1d(self.max_correspondence_m)]
        )
        tol = spacing / 300 if self.tolerance_m is None else float(self.tolerance_m)
        radius = 2.5 * spacing if self.normal_radius_m is None else float(self.normal_radius_m)

        pts = np.concatenate(clouds)
        normals_local = np.concatenate(
            [
                capture_normals(
                    c, neighbours=self.neighbours, radius_m=radius, planarity=self.planarity
                )
                for c in clouds
            ]
        )
        labels = np.concatenate(
            [np.full(c.shape[0], i, dtype=np.int64) for i, c in enumerate(clouds)]
        )
        bounds = np.cumsum([0] + [c.shape[0] for c in clouds])
        has_normal = np.isfinite(normals_local).all(axis=1)
        anchors = np.flatnonzero(has_normal)
        col = np.concatenate([[-1], model.n_axis + np.arange(n - 1)]).astype(np.int64)
        rng = np.random.default_rng(self.seed)
        src_all = anchors
        if self.max_residuals is not None and src_all.size > self.max_residuals:
            src_all = np.sort(rng.choice(src_all, size=int(self.max_residuals), replace=False))
        n_sources = max(src_all.size, 1)

        def transform_all(
            x: NDArray[np.float64],
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            rot, trans = model.rigid(x)
            out = np.empty_like(pts)
            nrm = np.empty_like(pts)
            for i in range(n):
                sl = slice(bounds[i], bounds[i + 1])
                out[sl] = pts[sl] @ rot[i].T + trans[i]
                nrm[sl] = normals_local[sl] @ rot[i].T
            return out, nrm

        x = np.zeros(model.n_par)
        history: list[dict[str, float]] = []
        converged = False
        stop = "reached max_outer_iterations"
        fitness = 0.0
        inlier_rmse = float("nan")
        outer = 0
        level = 0
        x_all, n_all = transform_all(x)
        with np.errstate(invalid="ignore", divide="ignore"):
            rays_local = pts / np.linalg.norm(pts, axis=1)[:, None]
        own_normal = has_normal.copy()
        own_local = normals_local.copy()
        fused_radius = (0.67 * spacing if self.fused_normal_radius_m is None
                        else float(self.fused_normal_radius_m))
        while outer < self.max_outer_iterations:
            outer += 1
            max_corr = levels[level]
            rot, centres = model.rigid(x)
            # re-fitted while the last step moved the poses by more than half the residuals'
            # robust sigma, held while it does not (a fit that settled does not cycle)
            moving = not history or history[-1]["moved_m"] > 0.5 * history[-1]["sigma_after_m"]
            if self.normals == "fused" and moving:
                fused = capture_normals(x_all, neighbours=_FUSED_NEIGHBOURS, radius_m=fused_radius,
                                        planarity=self.planarity, min_points=_FUSED_MIN_POINTS)
                refit = np.empty_like(normals_local)  # a new array: the last problem keeps its own
                for i in range(n):  # back into each capture's frame
                    sl = slice(bounds[i], bounds[i + 1])
                    refit[sl] = fused[sl] @ rot[i]
                # too few fused points around it (two dense scans) or no plane: its own normal
                no_patch = ~np.isfinite(refit).all(axis=1)
                refit[no_patch] = own_local[no_patch]
                # the sign of its own normal, so that no refit flips a pair's alignment
                flip = np.einsum("ij,ij->i", refit, own_local) < 0
                refit[flip] *= -1.0
                refit[~own_normal] = np.nan
                normals_local = refit
                has_normal = np.isfinite(normals_local).all(axis=1)
                anchors = np.flatnonzero(has_normal)
                # the same sources as before (a fixed subset), less those without a normal now
                src_all = anchors if self.max_residuals is None else src_all[has_normal[src_all]]
                n_sources = max(src_all.size, 1)
                x_all, n_all = transform_all(x)
            rays = np.empty_like(pts)
            for i in range(n):
                sl = slice(bounds[i], bounds[i + 1])
                rays[sl] = rays_local[sl] @ rot[i].T
            src, dst, row = self._correspond(
                x_all, n_all, rays, centres, labels, anchors, src_all, max_corr
            )
            fitness = (int(row.max()) + 1 if row.size else 0) / n_sources
            n_rows = int(row.max()) + 1 if row.size else 0
            if fitness < self.min_fitness or n_rows < 3 * model.n_par:
                stop = (
                    f"too few correspondences: {n_rows} for {src_all.size} sampled points "
                    f"(fitness {fitness:.3f}, minimum {self.min_fitness}; at least "
                    f"3 x {model.n_par} parameters needed) within {max_corr * 1e3:.2f} mm"
                )
                break
            problem = _PairProblem(
                model,
                pts,
                normals_local,
                bounds,
                labels,
                src,
                dst,
                row,
                col,
                symmetric=self.objective == "symmetric",
            )
            residuals, jacobian = problem.residuals, problem.jacobian

            r0 = residuals(x)
            sigma = 1.4826 * float(np.median(np.abs(r0)))
            if self.angle_sigma_deg is not None:
                residuals, jacobian = _with_angle_prior(
                    residuals, jacobian, model, sigma / np.deg2rad(self.angle_sigma_deg)
                )
            x_new, fun_new, nfev = _robust_gauss_newton(
                residuals, jacobian, x, loss=self.loss, f_scale=max(2.0 * sigma, 1e-12)
            )
            if not np.isfinite(x_new).all():
                stop = "non-finite parameters"
                break
            x_all_new, n_all = transform_all(x_new)
            moved = float(np.linalg.norm(x_all_new - x_all, axis=1).max())
            r1 = fun_new[:n_rows]  # the data residuals (prior rows, if any, follow them)
            sigma1 = 1.4826 * float(np.median(np.abs(r1)))
            inl = np.abs(r1) <= 3.0 * sigma1
            inlier_rmse = float(np.sqrt(np.mean(r1[inl] ** 2))) if inl.any() else float("nan")
            history.append(
                {
                    "max_correspondence_m": max_corr,
                    "correspondences": float(n_rows),
                    "fitness": fitness,
                    "sigma_before_m": sigma,
                    "sigma_after_m": sigma1,
                    "moved_m": moved,
                    "nfev": float(nfev),
                }
            )
            x, x_all = x_new, x_all_new
            # a limit cycle: three moves in a row below a tenth of the residuals' robust sigma
            # change the fit far less than its own uncertainty (a few correspondences flip)
            cycle = self.tolerance_m is None and len(history) >= 3 and all(
                h["moved_m"] <= 0.1 * h["sigma_after_m"] for h in history[-3:])
            # or a slower one: five moves below a quarter of the sigma, no longer shrinking,
            # while the sigma itself no longer falls (within 1 %): the angles wander inside
            # their own uncertainty (sparse turntable captures: moves of 0.1-0.2 mm for 30
            # iterations at 1.3 mm)
            if self.tolerance_m is None and not cycle and len(history) >= 5:
                last = history[-5:]
                sig = [h["sigma_after_m"] for h in last]
                moves = [h["moved_m"] for h in last]
                # not still shrinking (a converging fit's last move is its smallest)
                cycle = all(h["moved_m"] <= 0.25 * h["sigma_after_m"] for h in last) and \
                    max(sig) - min(sig) <= 0.01 * max(sig) and min(moves[:-1]) <= moves[-1]
            if moved <= tol or cycle:
                if level == len(levels) - 1:
                    converged = True
                    stop = (f"converged: largest point move {moved * 1e3:.2g} mm"
                            + (" (limit cycle of the correspondences)" if moved > tol else ""))
                    break
                level += 1
        uncertainty = (self._uncertainty(model, problem, x, sigma1) if history
                       else {"axis_direction_sigma_deg": None, "axis_point_sigma_m": None,
                             "angle_sigma_deg": [None] * n})
        message = (
            f"{stop}; {outer} outer iterations, fitness {fitness:.3f}, inlier RMSE "
            f"{inlier_rmse * 1e3:.3f} mm, {model.n_par} parameters, tolerance {tol * 1e3:.3g} mm"
        )
        return RegistrationResult(
            poses=model.poses(x),
            converged=converged,
            fitness=float(fitness),
            inlier_rmse_m=inlier_rmse,
            iterations=outer,
            time_s=0.0,
            backend=self.name,
            message=message,
            stage=model.stage(x),
            angles_deg=np.rad2deg(model.unpack(x)[2]),
            details={
                "history": history,
                "prior_stage": stage,
                "levels_m": levels,
                "spacing_m": spacing,
                "points_with_normal": int(has_normal.sum()),
                "normals": self.normals,
                "uncertainty": uncertainty,
            },
        )

    def _uncertainty(self, model: _StageModel, problem: _PairProblem, x: NDArray[np.float64],
                     sigma: float) -> dict[str, object]:
        """Formal standard errors of the fitted parameters: ``sigma^2 (J^T W J)^-1``.

        ``J`` is the data residuals' Jacobian at the solution (last correspondences), ``W`` the
        robust loss's weights and ``sigma`` the residuals' robust sigma. Neighbouring residuals
        share anchors and the surface model has its own bias, so this is a lower bound on the
        real error (a figure of the data's geometry: how well the captures constrain each
        parameter), not a guarantee.
        """
        none: dict[str, object] = {"axis_direction_sigma_deg": None, "axis_point_sigma_m": None,
                                   "angle_sigma_deg": [None] * model.n}
        try:
            j = problem.jacobian(x)
            r = problem.residuals(x)
            f_scale = max(2.0 * sigma, 1e-12)
            w = _loss_rho((r / f_scale) ** 2, self.loss)[1]
            if sparse.issparse(j):
                h = np.asarray((j.T @ (sparse.diags_array(w) @ j)).todense())
            else:
                h = np.einsum("ij,ik->jk", j, w[:, None] * j, optimize=False)
            # a capture without correspondences leaves its angle's column empty: solve for the
            # constrained parameters only, and report the others as unknown
            d = np.diag(h)
            used = d > 1e-12 * max(float(d.max()), 1e-300)
            var = np.full(d.size, np.nan)
            var[used] = sigma**2 * np.diag(np.linalg.inv(h[np.ix_(used, used)]))
        except (np.linalg.LinAlgError, ValueError):
            return none

        def sd(*k: int) -> float | None:
            v = float(np.sum(var[list(k)]))
            return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else None

        i = 0
        out = dict(none)
        if model.fit_dir:
            v = sd(0, 1)
            out["axis_direction_sigma_deg"] = None if v is None else float(np.rad2deg(v))
            i = 2
        if model.fit_point:
            out["axis_point_sigma_m"] = sd(i, i + 1)
        out["angle_sigma_deg"] = [0.0] + [None if (v := sd(model.n_axis + k)) is None
                                          else float(np.rad2deg(v)) for k in range(model.n - 1)]
        return out

    def _correspond(
        self,
        x_all: NDArray[np.float64],
        n_all: NDArray[np.float64],
        rays: NDArray[np.float64],
        centres: NDArray[np.float64],
        labels: NDArray[np.int64],
        anchors: NDArray[np.int64],
        src: NDArray[np.int64],
        max_corr: float,
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """For each source point, up to ``anchors_per_point`` anchors of other captures.

        Returns flat arrays of (source point, anchor point, residual row) for every pair; a
        source without any valid anchor gets no row. Anchors must lie within ``max_corr`` and
        have a normal within 45 deg of the source's.

        Candidates are the 3-D nearest anchors within ``max_corr``. With ``selection="ray"`` the
        chosen one is the candidate closest to the source point's *ray* (the line from its camera
        centre along its viewing direction), which does not depend on the source's range noise;
        picking the 3-D nearest instead prefers anchors towards which the noise happened to push
        the source, and biases the angles (see the module docstring).
        """
        k_min = 12 if self.selection == "ray" else 8
        k_query = min(anchors.size, max(k_min, 3 * self.anchors_per_point))
        tree = cKDTree(x_all[anchors])
        # queried in the tree's own (spatial) order, for cache locality, and put back in the
        # sources' order
        rank = np.empty(anchors.size, dtype=np.int64)
        rank[tree.indices] = np.arange(anchors.size)
        order = np.argsort(rank[np.searchsorted(anchors, src)], kind="stable")
        dist = np.empty((src.size, k_query))
        idx = np.empty((src.size, k_query), dtype=np.int64)
        d_o, i_o = tree.query(x_all[src[order]], k=k_query, distance_upper_bound=max_corr,
                              workers=-1)  # fmt: skip
        dist[order] = d_o.reshape(src.size, -1)
        idx[order] = i_o.reshape(src.size, -1)
        cos_min = np.cos(np.deg2rad(45.0))
        m = min(self.anchors_per_point, k_query)
        parts: list[tuple[NDArray[np.int64], ...]] = []
        n_rows = 0
        step = max(1, _CHUNK // k_query)  # sources per chunk: (step, k, 3) temporaries in L2
        for lo in range(0, src.size, step):
            s_c, d_c, i_c = src[lo : lo + step], dist[lo : lo + step], idx[lo : lo + step]
            valid = np.isfinite(d_c)
            cand = anchors[np.where(valid, i_c, 0)]
            valid &= labels[cand] != labels[s_c][:, None]
            cos = np.abs(np.einsum("mj,mkj->mk", n_all[s_c], n_all[cand]))
            valid &= cos >= cos_min
            if self.selection == "ray":
                rel = x_all[cand] - centres[labels[s_c]][:, None, :]
                along = np.einsum("mkj,mj->mk", rel, rays[s_c])
                score = np.einsum("mkj,mkj->mk", rel, rel) - along**2
            else:
                score = d_c
            score = np.where(valid, score, np.inf)
            best = np.argsort(score, axis=1)[:, :m]
            ok = np.isfinite(np.take_along_axis(score, best, axis=1))
            has = ok.any(axis=1)
            ok = ok[has]
            chosen = np.take_along_axis(cand[has], best[has], axis=1)
            rows = np.broadcast_to(n_rows + np.arange(ok.shape[0])[:, None], ok.shape)
            sources = np.broadcast_to(s_c[has][:, None], ok.shape)
            parts.append((sources[ok], chosen[ok], rows[ok]))
            n_rows += ok.shape[0]
        if not parts:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty
        return tuple(np.concatenate(c) for c in zip(*parts, strict=True))  # type: ignore[return-value]

"""Registration of captures: one interface, an Open3D multiway baseline, and pairwise ICP.

All poses map a capture's own frame into the reference frame (``x_ref = R x + t``), as in
:mod:`fusion.stage`. The stage-constrained back-end lives in :mod:`fusion.stage_constrained`.
"""

from __future__ import annotations

import abc
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from ._checks import as_angles, as_cloud, as_clouds, as_pose, as_poses
from .merge import to_open3d, transform
from .stage import RotationStage

__all__ = [
    "FusionWarning",
    "Open3DMultiway",
    "PairResult",
    "Registration",
    "RegistrationResult",
    "median_spacing_m",
    "register_pair",
]

_reg = o3d.pipelines.registration
Kernel = Literal["tukey", "huber", "none"]


class FusionWarning(UserWarning):
    """A registration did not converge; the result carries ``converged=False`` and the figures."""


def median_spacing_m(clouds: Sequence[ArrayLike], /) -> float:
    """Median nearest-neighbour distance within each capture, then the median over captures (m).

    For a spot capture this is the spot spacing on the surface; it sets the scale of the
    correspondence distances and normal radii when they are not given.
    """
    checked = as_clouds(clouds, "clouds")
    spacings = []
    for pts in checked:
        if pts.shape[0] < 2:
            continue
        d, _ = cKDTree(pts).query(pts, k=2)
        spacings.append(float(np.median(d[:, 1])))
    if not spacings or not np.isfinite(spacings).all() or max(spacings) <= 0:
        msg = "clouds: cannot estimate a point spacing (no capture has 2 distinct points)"
        raise ValueError(msg)
    return float(np.median(spacings))


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Outcome of registering ``n`` captures.

    Attributes
    ----------
    poses : ndarray of shape (n, 4, 4)
        Pose of every capture (capture frame -> reference frame).
    converged : bool
        False when the back-end stopped without meeting its convergence test or when too few
        correspondences were found (a :class:`FusionWarning` was then issued).
    fitness : float
        Fraction of (sampled) source points that found a correspondence at the end.
    inlier_rmse_m : float
        RMS point-to-plane distance over the inlier correspondences at the end, in m.
    iterations : int
        Outer iterations (stage back-end) or pairwise ICP runs (Open3D back-end).
    time_s : float
        Wall-clock time of the registration.
    backend : str
        Name of the back-end.
    message : str
        Why it stopped, with the figures.
    stage : RotationStage or None
        Fitted stage (stage-constrained back-end only).
    angles_deg : ndarray of shape (n,) or None
        Fitted stage angles in degrees (stage-constrained back-end only).
    details : dict
        Back-end specific figures (per-pair fitness, per-iteration history, ...).
    cpu_time_s : float
        CPU time of the registration process (all threads; on a shared machine a fairer
        measure of the cost than the wall-clock time).
    """

    poses: NDArray[np.float64]
    converged: bool
    fitness: float
    inlier_rmse_m: float
    iterations: int
    time_s: float
    backend: str
    message: str
    stage: RotationStage | None = None
    angles_deg: NDArray[np.float64] | None = None
    details: dict[str, Any] = field(default_factory=dict)
    cpu_time_s: float = float("nan")


class Registration(abc.ABC):
    """Base class of registration back-ends (strategy objects; options go to ``__init__``).

    Subclasses implement :meth:`_register`. :meth:`register` checks the input, resolves the
    prior and warns with a :class:`FusionWarning` when the result did not converge.
    """

    name: ClassVar[str] = "registration"

    def register(
        self,
        clouds: Sequence[ArrayLike],
        prior_poses: ArrayLike | None = None,
        /,
        *,
        stage: RotationStage | None = None,
        angles_deg: ArrayLike | None = None,
    ) -> RegistrationResult:
        """Register captures, starting from a prior.

        Parameters
        ----------
        clouds : sequence of array_like of shape (N_i, 3)
            Captures, each in its own camera frame, in m. Non-finite rows (spots without signal)
            are ignored; a capture with no finite point is an error.
        prior_poses : array_like of shape (n, 4, 4), optional
            Prior pose of every capture. May be omitted when ``stage`` and ``angles_deg`` are given.
        stage : RotationStage, optional
            Nominal stage; with ``angles_deg`` it defines the prior (``stage.poses(angles_deg)``).
        angles_deg : array_like of shape (n,), optional
            Nominal (encoder) stage angles in degrees.

        Returns
        -------
        RegistrationResult
        """
        checked = as_clouds(clouds, "clouds")
        n = len(checked)
        if (stage is None) != (angles_deg is None):
            msg = "stage and angles_deg must be given together"
            raise ValueError(msg)
        angles = None
        if stage is not None:
            if not isinstance(stage, RotationStage):
                msg = f"stage must be a RotationStage, got {type(stage).__name__}"
                raise TypeError(msg)
            angles = as_angles(angles_deg, "angles_deg", n)
            stage_poses = stage.poses(angles)
            if prior_poses is None:
                prior = stage_poses
            else:
                prior = as_poses(prior_poses, "prior_poses", n)
                dev = float(np.abs(prior - stage_poses).max())
                if dev > 1e-6:
                    msg = (
                        "prior_poses disagree with stage.poses(angles_deg) by up to "
                        f"{dev:.3g}; give one prior, not two different ones"
                    )
                    raise ValueError(msg)
        elif prior_poses is None:
            msg = "prior_poses is required (or give stage and angles_deg)"
            raise ValueError(msg)
        else:
            prior = as_poses(prior_poses, "prior_poses", n)
        start, cpu_start = time.perf_counter(), time.process_time()
        if len(checked) == 1:  # nothing to register: every back-end returns the prior
            result = RegistrationResult(prior.copy(), True, 1.0, 0.0, 0, 0.0, self.name,
                                        "one capture")
        else:
            result = self._register(checked, prior, stage, angles)
        result = _checked_against_prior(result, checked, prior)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        result = RegistrationResult(
            **{**result.__dict__, "time_s": elapsed, "cpu_time_s": cpu, "backend": self.name}
        )
        if not result.converged:
            warnings.warn(
                FusionWarning(f"{self.name}: not converged: {result.message}"), stacklevel=2
            )
        return result

    @abc.abstractmethod
    def _register(
        self,
        clouds: list[NDArray[np.float64]],
        prior: NDArray[np.float64],
        stage: RotationStage | None,
        angles_deg: NDArray[np.float64] | None,
    ) -> RegistrationResult:
        """Back-end work on checked input of two or more clouds; the caller fills in
        ``time_s`` and ``backend``."""


#: a converged registration must not make the captures agree less than the prior did, beyond
#: this factor on the leave-one-capture-out surface RMS (the figure's own scatter between two
#: correct registrations of the same captures is a few per cent)
PRIOR_AGREEMENT_FACTOR = 1.1


def _checked_against_prior(result: RegistrationResult, clouds: list[NDArray[np.float64]],
                           prior: NDArray[np.float64]) -> RegistrationResult:
    """A back-end's ``converged`` checked with a residual it did not optimise.

    The leave-one-capture-out surface RMS (:func:`fusion.quality.surface_rms_leave_one_out`:
    every capture's distance to the local surface of the others, no ground truth) at the result's
    poses against the same figure at the prior. A fit that calls itself converged but places
    the captures worse than the prior did (a wrong gradient, a false minimum) is reported as not
    converged. Both figures go into ``details``.
    """
    from .quality import surface_rms_leave_one_out

    if len(clouds) < 2 or not result.converged:
        return result
    # 250 points of each capture: on 12 simulated pan captures the figure at the true poses
    # scatters by +-2 % between samplings, and poses 30 % off in angle read 8.3-9.0 times it
    # (500 points: 1.1 s more CPU on the 36-capture benchmark; 8-point planes lose the contrast)
    def agreement(poses: NDArray[np.float64]) -> float:
        figure = surface_rms_leave_one_out(clouds, poses, k=16, max_points=250)
        return float(np.nanmedian(figure.robust_sigma_m))

    after, before = agreement(result.poses), agreement(prior)
    details = {**result.details, "agreement_rms_m": after, "prior_agreement_rms_m": before}
    if after <= PRIOR_AGREEMENT_FACTOR * before or not np.isfinite(before):
        return RegistrationResult(**{**result.__dict__, "details": details})
    message = (f"not converged: the captures agree less than at the prior (leave-one-out "
               f"surface RMS {after * 1e3:.3g} mm against {before * 1e3:.3g} mm); "
               f"{result.message}")
    return RegistrationResult(**{**result.__dict__, "converged": False, "message": message,
                                 "details": details})


def _kernel(kind: Kernel, scale_m: float) -> Any:
    if kind == "tukey":
        return _reg.TukeyLoss(k=scale_m)
    if kind == "huber":
        return _reg.HuberLoss(k=scale_m)
    if kind == "none":
        return _reg.L2Loss()
    msg = f"kernel must be 'tukey', 'huber' or 'none', got {kind!r}"
    raise ValueError(msg)


def _with_normals(points: NDArray[np.float64], radius_m: float) -> o3d.geometry.PointCloud:
    cloud = to_open3d(points)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
    return cloud


@dataclass(frozen=True, eq=False)
class PairResult:
    """Outcome of :func:`register_pair`.

    Attributes
    ----------
    transformation : ndarray of shape (4, 4)
        Maps source points into the target frame.
    fitness : float
        Fraction of source points with a target point within the final correspondence distance.
    inlier_rmse_m : float
        RMS distance of those correspondences, in m.
    converged : bool
        Fitness above ``min_fitness`` and the last extra ICP pass moved the source by less than
        the tolerance.
    levels : int
        Number of coarse-to-fine levels run.
    time_s : float
        Wall-clock time.
    message : str
        Figures behind ``converged``.
    """

    transformation: NDArray[np.float64]
    fitness: float
    inlier_rmse_m: float
    converged: bool
    levels: int
    time_s: float
    message: str


def register_pair(
    source: ArrayLike,
    target: ArrayLike,
    init: ArrayLike | None = None,
    /,
    *,
    voxel_sizes_m: Sequence[float | None] | None = None,
    correspondence_factor: float = 2.0,
    kernel: Kernel = "tukey",
    max_iterations: int = 60,
    min_fitness: float = 0.3,
    tolerance_m: float | None = None,
) -> PairResult:
    """Point-to-plane ICP of two clouds with a robust kernel, coarse to fine (Open3D).

    Parameters
    ----------
    source, target : array_like of shape (N, 3)
        Clouds in m; the result maps ``source`` into the frame of ``target``.
    init : array_like of shape (4, 4), optional
        Initial transform (for example from the stage prior); identity by default.
    voxel_sizes_m : sequence of float or None, optional
        Voxel size of each level (``None`` = the raw points). Default: 4, 2 and 1 times the median
        point spacing ``s`` (the last level raw).
    correspondence_factor : float
        Maximum correspondence distance of a level = factor x its voxel size (or ``s``).
    kernel : {"tukey", "huber", "none"}
        Robust kernel of the point-to-plane residual; its scale is the level's voxel size.
    max_iterations : int
        ICP iterations per level.
    min_fitness : float
        Below this final fitness the registration counts as not converged.
    tolerance_m : float, optional
        Convergence test: an extra ICP pass must move the source by less than this (default
        ``s / 20``).

    Returns
    -------
    PairResult
        A non-converged result also issues a :class:`FusionWarning`.

    Notes
    -----
    Normals are estimated on each level's cloud with a hybrid search of radius 2.5 x its
    spacing (at most 30 neighbours), so sparse clouds still get about 20 neighbours per normal.
    """
    start = time.perf_counter()
    src = as_cloud(source, "source")
    tgt = as_cloud(target, "target")
    t0 = np.eye(4) if init is None else as_pose(init, "init")
    for name, value in (
        ("correspondence_factor", correspondence_factor),
        ("min_fitness", min_fitness),
    ):
        if not (np.isfinite(value) and value > 0):
            msg = f"{name} must be finite and > 0, got {value!r}"
            raise ValueError(msg)
    spacing = median_spacing_m([src, tgt])
    levels = list(voxel_sizes_m) if voxel_sizes_m is not None else [4 * spacing, 2 * spacing, None]
    if not levels:
        msg = "voxel_sizes_m must hold at least one level"
        raise ValueError(msg)
    tol = spacing / 20 if tolerance_m is None else float(tolerance_m)
    src_o3d, tgt_o3d = to_open3d(src), to_open3d(tgt)
    transformation = t0.copy()
    criteria = _reg.ICPConvergenceCriteria(
        relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=int(max_iterations)
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for voxel in levels:
            size = spacing if voxel is None else float(voxel)
            a = src_o3d if voxel is None else src_o3d.voxel_down_sample(size)
            b = tgt_o3d if voxel is None else tgt_o3d.voxel_down_sample(size)
            b.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * size, max_nn=30))
            max_corr = correspondence_factor * size
            estimation = _reg.TransformationEstimationPointToPlane(_kernel(kernel, size))
            result = _reg.registration_icp(a, b, max_corr, transformation, estimation, criteria)
            transformation = np.asarray(result.transformation).copy()
        # convergence check: one more pass at the last level must not move the source
        check = _reg.registration_icp(a, b, max_corr, transformation, estimation, criteria)
    moved = float(
        np.abs(
            transform(src, np.asarray(check.transformation)) - transform(src, transformation)
        ).max(initial=0.0)
    )
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    converged = fitness >= min_fitness and moved <= tol
    message = (
        f"fitness {fitness:.3f} (min {min_fitness}), inlier RMSE {rmse * 1e3:.3f} mm, "
        f"extra pass moved {moved * 1e3:.4f} mm (tolerance {tol * 1e3:.4f} mm)"
    )
    if not converged:
        warnings.warn(FusionWarning(f"register_pair: not converged: {message}"), stacklevel=2)
    return PairResult(
        transformation=transformation,
        fitness=fitness,
        inlier_rmse_m=rmse,
        converged=converged,
        levels=len(levels),
        time_s=time.perf_counter() - start,
        message=message,
    )


class Open3DMultiway(Registration):
    """Open3D baseline: pairwise point-to-plane ICP, pose graph, global optimisation.

    Every capture is paired with its next ``neighbours`` captures (and, with ``loop_closure``,
    the last ones with the first ones); each pair runs point-to-plane ICP with a robust kernel from
    the prior relative pose. The pairs become edges of a ``PoseGraph``
    (successive captures as odometry edges, the others as uncertain loop-closure edges) that
    ``global_optimization`` with Levenberg-Marquardt solves, capture 0 fixed at its prior pose.

    Parameters
    ----------
    max_correspondence_m : float, optional
        ICP correspondence distance; default 1.5 x the median spot spacing (sparse captures need a
        distance of about one spacing: the nearest spot of the other capture can lie that far).
    normal_radius_m : float, optional
        Radius of the normal estimation; default 2.5 x the spacing.
    kernel : {"tukey", "huber", "none"}
        Robust kernel; its scale ``kernel_scale_m`` defaults to 0.25 x the spacing.
    neighbours : int
        How many following captures each capture is paired with.
    loop_closure : bool
        Also pair the last ``neighbours`` captures with the first ones (a full turntable turn).
    icp_iterations : int
        ICP iterations per pair.
    min_fitness : float
        Odometry edges below this ICP fitness make the result ``converged=False``.
    edge_prune_threshold, preference_loop_closure : float
        Passed to ``open3d.pipelines.registration.GlobalOptimizationOption``.
    """

    name: ClassVar[str] = "open3d_multiway"

    def __init__(
        self,
        *,
        max_correspondence_m: float | None = None,
        normal_radius_m: float | None = None,
        kernel: Kernel = "tukey",
        kernel_scale_m: float | None = None,
        neighbours: int = 3,
        loop_closure: bool = False,
        icp_iterations: int = 60,
        min_fitness: float = 0.3,
        edge_prune_threshold: float = 0.25,
        preference_loop_closure: float = 1.0,
    ) -> None:
        if neighbours < 1:
            msg = f"neighbours must be >= 1, got {neighbours!r}"
            raise ValueError(msg)
        _kernel(kernel, 1.0)
        self.max_correspondence_m = max_correspondence_m
        self.normal_radius_m = normal_radius_m
        self.kernel = kernel
        self.kernel_scale_m = kernel_scale_m
        self.neighbours = int(neighbours)
        self.loop_closure = bool(loop_closure)
        self.icp_iterations = int(icp_iterations)
        self.min_fitness = float(min_fitness)
        self.edge_prune_threshold = float(edge_prune_threshold)
        self.preference_loop_closure = float(preference_loop_closure)

    def _pairs(self, n: int) -> list[tuple[int, int]]:
        """(source, target) pairs: each capture with its next ``neighbours`` (wrapping if asked)."""
        pairs: set[tuple[int, int]] = set()
        for i in range(n):
            for step in range(1, self.neighbours + 1):
                j = i + step
                if j < n:
                    pairs.add((i, j))
                elif self.loop_closure and j % n != i and (j % n, i) not in pairs:
                    pairs.add((i, j % n))
        return sorted(pairs)

    def _register(
        self,
        clouds: list[NDArray[np.float64]],
        prior: NDArray[np.float64],
        stage: RotationStage | None,
        angles_deg: NDArray[np.float64] | None,
    ) -> RegistrationResult:
        n = len(clouds)
        spacing = median_spacing_m(clouds)
        max_corr = self.max_correspondence_m or 1.5 * spacing
        radius = self.normal_radius_m or 2.5 * spacing
        scale = self.kernel_scale_m or 0.25 * spacing
        pcs = [_with_normals(c, radius) for c in clouds]
        graph = _reg.PoseGraph()
        for pose in prior:
            graph.nodes.append(_reg.PoseGraphNode(pose.copy()))
        estimation = _reg.TransformationEstimationPointToPlane(_kernel(self.kernel, scale))
        criteria = _reg.ICPConvergenceCriteria(
            relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=self.icp_iterations
        )
        pair_fitness: dict[tuple[int, int], float] = {}
        pair_rmse: dict[tuple[int, int], float] = {}
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            for i, j in self._pairs(n):
                init = np.linalg.inv(prior[j]) @ prior[i]
                icp = _reg.registration_icp(pcs[i], pcs[j], max_corr, init, estimation, criteria)
                t_ij = np.asarray(icp.transformation).copy()
                info = _reg.get_information_matrix_from_point_clouds(pcs[i], pcs[j], max_corr, t_ij)
                graph.edges.append(_reg.PoseGraphEdge(i, j, t_ij, info, uncertain=(j != i + 1)))
                pair_fitness[(i, j)] = float(icp.fitness)
                pair_rmse[(i, j)] = float(icp.inlier_rmse)
            option = _reg.GlobalOptimizationOption(
                max_correspondence_distance=max_corr,
                edge_prune_threshold=self.edge_prune_threshold,
                preference_loop_closure=self.preference_loop_closure,
                reference_node=0,
            )
            _reg.global_optimization(
                graph,
                _reg.GlobalOptimizationLevenbergMarquardt(),
                _reg.GlobalOptimizationConvergenceCriteria(),
                option,
            )
        poses = np.stack([np.asarray(node.pose) for node in graph.nodes])
        odometry = [pair_fitness[(i, i + 1)] for i in range(n - 1)]
        finite = bool(np.isfinite(poses).all())
        converged = finite and min(odometry) >= self.min_fitness
        fitness = float(np.mean(list(pair_fitness.values())))
        rmse = float(np.sqrt(np.mean(np.square(list(pair_rmse.values())))))
        message = (
            f"{len(pair_fitness)} ICP pairs, {len(graph.edges)} edges kept, odometry fitness "
            f"min {min(odometry):.3f} (min allowed {self.min_fitness}), mean pair fitness "
            f"{fitness:.3f}, pair inlier RMSE {rmse * 1e3:.3f} mm, max correspondence "
            f"{max_corr * 1e3:.1f} mm" + ("" if finite else ", non-finite poses")
        )
        if not finite:
            poses = prior.copy()
        return RegistrationResult(
            poses=poses,
            converged=converged,
            fitness=fitness,
            inlier_rmse_m=rmse,
            iterations=len(pair_fitness),
            time_s=0.0,
            backend=self.name,
            message=message,
            details={
                "pair_fitness": pair_fitness,
                "pair_inlier_rmse_m": pair_rmse,
                "edges_kept": len(graph.edges),
                "max_correspondence_m": max_corr,
            },
        )

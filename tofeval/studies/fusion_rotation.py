"""Rotation-stage fusion study: simulated sparse spot captures, registration, merge.

Two cases, each simulated with the foundation's simulator (raw frames through the spot pipeline):

- ``pan``: the camera pans on a stage in small steps
  (:func:`tofeval.sim.scenes_fusion.interleaved_pan`) in a furnished room corner, so the spot
  lattice sweeps the scene: density.
- ``turntable``: an asymmetric object turns on a turntable in front of the fixed camera:
  coverage.

The stage is misaligned (its true axis is tilted by ``axis_tilt_deg`` and moved by
``axis_shift_m`` from the nominal one) and the encoder angles carry Gaussian errors of
``angle_noise_deg`` (capture 0 defines the reference frame, so its true angle is the nominal 0).
Both back-ends of :mod:`fusion` register the captures from the nominal stage prior; the fused
cloud is compared with the mesh.

Figures (all from :mod:`metrics.cloud` except the point-to-mesh distance, which is Open3D's
``RaycastingScene.compute_distance``):

- angle errors: fitted minus true stage angle of each capture relative to capture 0 (deg); the
  Open3D back-end's angles come from :func:`fusion.stage.fit_stage_to_poses` of its poses;
- what no registration can beat: per capture the Cramer-Rao bound of its angle against the true
  mesh at the capture's own range noise (:func:`metrics.cloud.rotation_angle_crb_deg`; the angle
  table's ``crb_deg``), their median and largest, and with the encoder's error as a prior the
  best RMS angle error (``angle_bound_rms_deg``); each back-end's RMS error over it
  (``angle_rms_over_bound``). A case whose bound is above a target cannot meet it, whatever
  the registration;
- accuracy: RMS point-to-mesh distance of the fused cloud, beside the same figure of one capture
  at its true pose (the capture's depth noise, median over captures) and of the fused cloud at the
  true poses (what a perfect registration gives);
- density (pan): the points in the *common region* (directions that every capture's image sees,
  ``region_margin_px`` inside the border) of the fused cloud over the mean of one capture's,
  the density gain; points per m^2 of surface in that region; mean nearest-neighbour spacing;
- coverage: fraction of the visible true surface (mesh samples that some capture's camera sees
  within its image; pan: within the common region) with a fused point within
  ``coverage_radius_m``.

The fused clouds (every case and back-end with all captures, and at the true poses) are written
to the results folder as ``clouds/fused_<case>_<backend>.ply`` (:func:`fused_clouds`).

``run(config, ctx) -> StudyOutput`` is the runner's entry point (``kind = "fusion_rotation"``);
``load_fusion_experiment(path)`` reads ``experiments/fusion_rotation.toml``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pandas as pd
from pydantic import Field, model_validator

from tofeval.conditions import Conditions
from tofeval.config import Section, TofConfig
from tofeval.errors import InputError
from tofeval.runner.experiment import StudyInfo, load_study_config

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Backend = Literal["stage_constrained", "open3d_multiway"]
CASES = ("pan", "turntable")


# ---- config ----------------------------------------------------------------------------------


class StageErrors(Section):
    """How the real stage differs from its nominal description."""

    angle_noise_deg: NonNegative = Field(0.2, description="sigma of the encoder angle errors")
    axis_tilt_deg: NonNegative = Field(0.5, description="true axis direction vs nominal")
    axis_shift_m: NonNegative = Field(0.003, description="true axis line vs nominal point")


class PanCase(Section):
    """The camera pans on the stage in a furnished room corner (density)."""

    enabled: bool = True
    corner_distance_m: Positive = Field(2.4, description="camera to the corner edge")
    floor_drop_m: Positive = Field(1.0, description="camera height above the floor")
    interleave: int = Field(6, ge=1, le=20, description="n: n^2 captures fill a lattice cell")
    whole_pitches: int = Field(1, ge=0, le=5, description="whole lattice pitches per step")
    lever_arm_m: tuple[float, float, float] = Field(
        (0.03, 0.0, -0.05), description="nominal axis point in the camera frame (m)")
    n_captures: int = Field(36, ge=2, le=400)
    errors: StageErrors = StageErrors()
    counts: tuple[int, ...] = Field((1, 4, 9, 16, 25, 36), min_length=1,
                                    description="fuse the first k captures for each k")
    region_margin_px: NonNegative = Field(
        12.0, description="common region: inside the image by this")
    anchors_per_point: int | None = Field(
        None, ge=1, le=24, description="stage back-end anchors per residual for this case "
        "(None: registration.stage.anchors_per_point)")
    frames_per_capture: int = Field(
        1, ge=1, le=64, description="raw frames averaged at each stage stop (sample by sample: "
        "the range noise falls as 1/sqrt(n), as with a longer exposure that cannot saturate)")


class TurntableCase(Section):
    """An object turns on a turntable in front of the fixed camera (coverage)."""

    enabled: bool = True
    distance_m: Positive = Field(0.9, description="camera to the turntable centre")
    elevation_deg: float = Field(25.0, ge=0, lt=90, description="camera looks down by this")
    step_deg: Positive = Field(10.0, description="nominal stage step")
    n_captures: int = Field(36, ge=2, le=400)
    errors: StageErrors = StageErrors()
    counts: tuple[int, ...] = Field((1, 3, 6, 12, 24, 36), min_length=1)
    anchors_per_point: int | None = Field(
        None, ge=1, le=24, description="stage back-end anchors per residual for this case "
        "(None: registration.stage.anchors_per_point)")
    frames_per_capture: int = Field(
        1, ge=1, le=64, description="raw frames averaged at each stage stop (sample by sample: "
        "the range noise falls as 1/sqrt(n), as with a longer exposure that cannot saturate)")


class StageOptions(Section):
    """``fusion.stage_constrained.StageConstrained`` options."""

    loss: Literal["soft_l1", "huber", "cauchy", "arctan", "linear"] = "cauchy"
    anchors_per_point: int = Field(16, ge=1, le=24, description=(
        "anchors of other captures averaged in each residual: enough to tie every capture to "
        "captures far from it in angle (4 leave a chain of neighbours whose errors add up)"))
    max_outer_iterations: int = Field(30, ge=1, le=200)
    angle_prior_sigma_deg: Positive | None = Field(
        None, description="encoder error assumed by the back-end (deg): a prior on the angles; "
        "None: no prior")
    normals: Literal["capture", "fused"] = Field(
        "capture", description="normals from each capture's own spots, or re-fitted from the "
        "fused model while the poses move (removes the bias of lopsided sparse patches on small "
        "curved objects; pays where the range noise is low)")


class Open3DOptions(Section):
    """``fusion.registration.Open3DMultiway`` options."""

    neighbours: int = Field(3, ge=1, le=10)
    kernel: Literal["tukey", "huber", "none"] = "tukey"


class RegistrationConfig(Section):
    backends: tuple[Backend, ...] = Field(("stage_constrained", "open3d_multiway"), min_length=1)
    baseline_all_counts: bool = Field(
        False, description="run the Open3D baseline at every count (default: the full set only)")
    stage: StageOptions = StageOptions()
    open3d: Open3DOptions = Open3DOptions()


class MergeConfig(Section):
    voxel_m: Positive | None = Field(0.001, description="duplicates within a voxel are averaged")
    outlier_nb: int = Field(20, ge=0)
    outlier_std: Positive = 2.0


class MetricsConfig(Section):
    coverage_radius_m: Positive = Field(0.01, description="a surface sample within this is covered")
    surface_samples: int = Field(60000, ge=1000, le=2_000_000, description="mesh samples")


class FusionStudyConfig(Section):
    pan: PanCase = PanCase()
    turntable: TurntableCase = TurntableCase()
    registration: RegistrationConfig = RegistrationConfig()
    merge: MergeConfig = MergeConfig()
    metrics: MetricsConfig = MetricsConfig()
    reflectivity: Annotated[float, Field(gt=0, le=1)] = Conditions.reflectivity
    temperature_c: float = Conditions.temperature_c

    @model_validator(mode="after")
    def _counts(self) -> FusionStudyConfig:
        for name in CASES:
            case = getattr(self, name)
            bad = [k for k in case.counts if not 1 <= k <= case.n_captures]
            if bad:
                msg = f"{name}.counts {bad} must lie in 1..n_captures={case.n_captures}"
                raise ValueError(msg)
        if not (self.pan.enabled or self.turntable.enabled):
            msg = "enable at least one of pan and turntable"
            raise ValueError(msg)
        return self


class FusionInfo(StudyInfo):
    kind: Literal["fusion_rotation"] = "fusion_rotation"


class FusionOutputs(Section):
    figure_dpi: Annotated[int, Field(ge=30, le=600)] = 110
    task_files: bool = Field(True, description="one JSON per finished registration task")


class FusionExperimentConfig(Section):
    """``[experiment]`` (kind "fusion_rotation"), ``[model]``, ``[fusion]``, ``[outputs]``."""

    experiment: FusionInfo
    model: TofConfig = TofConfig()
    fusion: FusionStudyConfig = FusionStudyConfig()
    outputs: FusionOutputs = FusionOutputs()

    @model_validator(mode="after")
    def _spots(self) -> FusionExperimentConfig:
        if self.model.light.kind != "spots":
            msg = "model.light.kind must be 'spots': the study fuses sparse spot captures"
            raise ValueError(msg)
        return self


def load_fusion_experiment(path: str | Path) -> FusionExperimentConfig:
    """Load ``experiments/fusion_rotation.toml``-like files (``[model] base = "file"``
    supported)."""
    return load_study_config(FusionExperimentConfig, path)


# ---- scenes, stages, truth -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CaseSetup:
    """Everything fixed about one case: scene, nominal and true stage, angles, exposure."""

    name: str
    scene: Any  # tofeval.sim.scene.Mesh, reference camera frame
    nominal_stage: Any  # fusion.stage.RotationStage
    true_stage: Any
    nominal_deg: np.ndarray
    true_rel_deg: np.ndarray  # true angles relative to capture 0
    true_poses: np.ndarray  # (n, 4, 4)


_SETUPS: dict[tuple[str, str], CaseSetup] = {}


def case_setup(study: FusionStudyConfig, model: TofConfig, name: str, seed: int) -> CaseSetup:
    """The scene, stages and true angles of a case (deterministic in ``seed``; cached)."""
    key = (name, study.model_dump_json() + model.light.model_dump_json() + str(seed))
    if key in _SETUPS:
        return _SETUPS[key]
    from fusion.stage import RotationStage
    from tofeval.sim import scenes_fusion as sf

    ss = np.random.SeedSequence(seed, spawn_key=(0xF05, CASES.index(name)))
    rng_axis, rng_angles = (np.random.default_rng(s) for s in ss.spawn(2))
    if name == "pan":
        case = study.pan
        spots = model.light.spots
        pan = sf.interleaved_pan(spots.pitch_x_deg, spots.pitch_y_deg, n=case.interleave,
                                 whole_pitches=case.whole_pitches)
        scene = sf.room_corner(corner_distance_m=case.corner_distance_m,
                               floor_drop_m=case.floor_drop_m)
        nominal = RotationStage(pan.axis_direction, np.asarray(case.lever_arm_m, float),
                                "camera_on_stage")
        step = pan.step_deg
    else:
        case = study.turntable
        tt = sf.turntable_object(distance_m=case.distance_m, elevation_deg=case.elevation_deg)
        scene = tt.mesh
        nominal = RotationStage(tt.axis_direction, tt.axis_point_m, "object_on_turntable")
        step = case.step_deg
    err = case.errors
    true_stage = nominal.perturbed(tilt_deg=err.axis_tilt_deg, shift_m=err.axis_shift_m,
                                   seed=rng_axis)
    nominal_deg = np.arange(case.n_captures) * step
    true_deg = nominal_deg + rng_angles.normal(0.0, err.angle_noise_deg, nominal_deg.shape)
    rel = true_deg - true_deg[0]
    out = CaseSetup(name, scene, nominal, true_stage, nominal_deg, rel, true_stage.poses(rel))
    if len(_SETUPS) > 8:
        _SETUPS.clear()
    _SETUPS[key] = out
    return out


@dataclass(frozen=True)
class Shared:
    model: TofConfig
    study: FusionStudyConfig
    seed: int
    integration_time_s: dict[str, float]


_SIMS: dict[str, Any] = {}


def _simulator(model: TofConfig):
    from tofeval.sim.simulate import Simulator

    key = model.model_dump_json()
    if key not in _SIMS:
        _SIMS.clear()
        _SIMS[key] = Simulator(model)
    return _SIMS[key]


def _conditions(study: FusionStudyConfig, name: str, t_int_s: float):
    from tofeval.conditions import Conditions

    return Conditions(scene=f"fusion:{name}", integration_time_s=t_int_s,
                      reflectivity=study.reflectivity, temperature_c=study.temperature_c)


def locked_exposure(model: TofConfig, study: FusionStudyConfig, name: str, seed: int) -> float:
    """Automatic integration time on capture 0, locked for the whole sweep (s)."""
    from tofeval.sim.scenes_fusion import scene_in_capture_frame
    from tofeval.sim.simulate import auto_exposure

    setup = case_setup(study, model, name, seed)
    sim = _simulator(model)
    cond = _conditions(study, name, model.exposure.integration_time_max_s)
    scene0 = scene_in_capture_frame(setup.scene, setup.true_poses[0])
    _, cond = auto_exposure(sim, cond, scene=scene0)
    return float(cond.integration_time_s)


def simulate_capture(model: TofConfig, study: FusionStudyConfig, name: str, index: int, *,
                     seed: int, integration_time_s: float,
                     noise_seed: int | np.random.Generator) -> np.ndarray:
    """One capture: raw frame(s) of the scene at the true pose -> spot pipeline -> valid points.

    The case's ``frames_per_capture`` frames are averaged sample by sample before the pipeline.

    Returns
    -------
    ndarray of shape (N, 3)
        The capture's valid spot points in its own camera frame (m).
    """
    from tofeval.device import Device
    from tofeval.pipeline.frame import process_frame
    from tofeval.sim.scenes_fusion import scene_in_capture_frame

    setup = case_setup(study, model, name, seed)
    sim = _simulator(model)
    scene = scene_in_capture_frame(setup.scene, setup.true_poses[index])
    cond = _conditions(study, name, integration_time_s)
    rng = noise_seed if isinstance(noise_seed, np.random.Generator) \
        else np.random.default_rng(noise_seed)
    n_frames = getattr(study, name).frames_per_capture
    raw = sim.frame(cond, seed=rng, scene=scene).raw
    if n_frames > 1:  # the stop's frames averaged sample by sample (one stream of noise)
        raw = raw.astype(np.float64)
        for _ in range(n_frames - 1):
            raw += sim.frame(cond, seed=rng, scene=scene).raw
        raw /= n_frames
    res = process_frame(raw, Device.from_config(model), config=model.pipeline,
                        temperature_c=study.temperature_c)
    return np.asarray(res.xyz[res.valid], dtype=np.float64)


def _capture_task(shared: Shared, params: dict[str, Any], seed: np.random.SeedSequence):
    name, index = params["case"], int(params["index"])
    return simulate_capture(shared.model, shared.study, name, index, seed=shared.seed,
                            integration_time_s=shared.integration_time_s[name],
                            noise_seed=np.random.default_rng(seed))


# ---- figures of a fused result ---------------------------------------------------------------


class _Truth:
    """Distance queries against the true mesh and the surface samples of a case (cached)."""

    def __init__(self, setup: CaseSetup, intrinsics, study: FusionStudyConfig) -> None:
        import open3d as o3d

        self.setup = setup
        self.intr = intrinsics
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(setup.scene.mesh))
        samples, self.area_per_sample_m2 = sample_surface(
            setup.scene.mesh, study.metrics.surface_samples, seed=7)
        self.margin = study.pan.region_margin_px if setup.name == "pan" else 0.0
        seen = np.zeros(len(samples), dtype=bool)
        for pose in setup.true_poses:
            seen |= self._visible(samples, pose)
        if setup.name == "pan":
            seen &= self.region(samples)
        self.samples = samples[seen]

    def _in_image(self, points: np.ndarray, pose: np.ndarray, margin: float) -> np.ndarray:
        inv = np.linalg.inv(pose)
        local = points @ inv[:3, :3].T + inv[:3, 3]
        u, v = self.intr.project(local)
        w, h = self.intr.width, self.intr.height
        with np.errstate(invalid="ignore"):
            return (u >= margin - 0.5) & (u <= w - 0.5 - margin) & (v >= margin - 0.5) \
                & (v <= h - 0.5 - margin)

    def _visible(self, samples: np.ndarray, pose: np.ndarray) -> np.ndarray:
        import open3d as o3d

        inside = self._in_image(samples, pose, 0.0)
        centre = pose[:3, 3]
        d = samples - centre
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(centre, d.shape), d / dist[:, None]]).astype(np.float32)
        t = self.rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return inside & (np.abs(t - dist) < 2e-3)

    def region(self, points: np.ndarray) -> np.ndarray:
        """Points that every capture's image sees (``margin`` inside its border)."""
        ok = np.ones(len(points), dtype=bool)
        for pose in self.setup.true_poses:
            ok &= self._in_image(points, pose, self.margin)
        return ok

    def angle_bounds(self, clouds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per capture the Cramer-Rao bound of its stage angle (deg) against the true mesh, and
        the range noise it is taken at (m: the robust sigma of the capture's ranges about the
        mesh's along the same rays, 5-sigma outliers left out: mixed spots at edges).

        The bound of a registration that knew the surface exactly
        (:func:`metrics.cloud.rotation_angle_crb_deg`); the stage axis is the true one, which
        every pose turns about, so it reads the same in each capture's frame.
        """
        import open3d as o3d

        from metrics.cloud import rotation_angle_crb_deg

        stage = self.setup.true_stage
        bounds, sigmas = [], []
        for pts, pose in zip(clouds, self.setup.true_poses, strict=False):
            rng = np.linalg.norm(pts, axis=1)
            rays = pts / rng[:, None]
            rays_ref = rays @ pose[:3, :3].T
            hit = self.rc.cast_rays(o3d.core.Tensor(np.hstack([
                np.broadcast_to(pose[:3, 3], rays.shape), rays_ref]).astype(np.float32)))
            t = hit["t_hit"].numpy().astype(np.float64)
            t[~np.isfinite(t)] = np.nan
            normals = hit["primitive_normals"].numpy().astype(np.float64) @ pose[:3, :3]
            err = rng - t
            ok = np.isfinite(err)
            if ok.sum() < 3:
                bounds.append(math.nan)
                sigmas.append(math.nan)
                continue
            centre = np.median(err[ok])
            sigma = 1.4826 * float(np.median(np.abs(err[ok] - centre)))
            sigmas.append(sigma)
            if not sigma > 0:  # noise-free ranges: the angle is fixed exactly
                bounds.append(0.0)
                continue
            t[~(np.abs(err - centre) <= 5.0 * sigma)] = np.nan
            bounds.append(rotation_angle_crb_deg(rays, t, normals, stage.axis_direction,
                                                 stage.axis_point_m, sigma))
        return np.asarray(bounds), np.asarray(sigmas)

    def distance(self, points: np.ndarray) -> np.ndarray:
        import open3d as o3d

        return self.rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy() \
            .astype(np.float64)


def sample_surface(mesh, n: int, *, seed: int = 0) -> tuple[np.ndarray, float]:
    """``n`` points uniform over a triangle mesh's area (seeded), and the area per point (m^2).

    Open3D's ``sample_points_uniformly`` takes no seed; this draws triangles with probability
    proportional to their area and uniform barycentric coordinates (reflected into the triangle).
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    tris = np.asarray(mesh.triangles)
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tris), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    pts = a[pick] + r1[:, None] * (b[pick] - a[pick]) + r2[:, None] * (c[pick] - a[pick])
    return pts, total / n


_TRUTHS: dict[tuple[str, str], _Truth] = {}


def _truth(shared: Shared, name: str) -> _Truth:
    key = (name, shared.study.model_dump_json() + str(shared.seed))
    if key not in _TRUTHS:
        _TRUTHS.clear()
        setup = case_setup(shared.study, shared.model, name, shared.seed)
        _TRUTHS[key] = _Truth(setup, shared.model.camera.intrinsics(), shared.study)
    return _TRUTHS[key]


def make_backend(name: str, reg: RegistrationConfig, mode: str, /, *,
                 anchors_per_point: int | None = None, selection: str = "ray"):
    """A registration back-end (``fusion.registration.Registration``) with these options
    (``anchors_per_point``: a case's override of ``reg.stage.anchors_per_point``;
    ``selection``: the stage back-end's correspondences, ``"ray"`` for ToF captures in camera
    frames, ``"nearest"`` for scans in other frames)."""
    from fusion.registration import Open3DMultiway
    from fusion.stage_constrained import StageConstrained

    if name == "stage_constrained":
        return StageConstrained(mode=mode, loss=reg.stage.loss,
                                anchors_per_point=anchors_per_point or reg.stage.anchors_per_point,
                                max_outer_iterations=reg.stage.max_outer_iterations,
                                angle_sigma_deg=reg.stage.angle_prior_sigma_deg,
                                selection=selection, normals=reg.stage.normals)
    return Open3DMultiway(neighbours=reg.open3d.neighbours, kernel=reg.open3d.kernel,
                          loop_closure=mode == "object_on_turntable")


def fused_figures(truth: _Truth, clouds: list[np.ndarray], poses: np.ndarray,
                  study: FusionStudyConfig) -> dict[str, float]:
    """Merge with the given poses and measure the fused cloud (see the module docstring)."""
    from fusion.merge import merge, transform
    from metrics.cloud import coverage, nearest_neighbour_spacing, rms

    m = study.merge
    fused, info = merge(clouds, poses, voxel_m=m.voxel_m, outlier_nb=m.outlier_nb,
                        outlier_std=m.outlier_std)
    out = {
        "fused_points": int(fused.shape[0]),
        "outliers_removed": int(info.n_outliers),
        "fused_rms_m": rms(truth.distance(fused)),
        "fused_spacing_m": nearest_neighbour_spacing(fused),
        "coverage": coverage(truth.samples, fused, study.metrics.coverage_radius_m),
    }
    if truth.setup.name == "pan":
        in_region = int(truth.region(fused).sum())
        single = [int(truth.region(transform(c, t)).sum())
                  for c, t in zip(clouds, truth.setup.true_poses[: len(clouds)], strict=True)]
        area = truth.area_per_sample_m2 * len(truth.samples)
        out |= {"region_points": in_region,
                "single_region_points": float(np.mean(single)),
                "density_gain": in_region / max(float(np.mean(single)), 1e-12),
                "density_per_m2": in_region / area if area > 0 else float("nan")}
    return out


def _angle_errors(result, setup: CaseSetup, k: int) -> tuple[np.ndarray, Any]:
    """Fitted minus true angles relative to capture 0, and the fitted stage."""
    from fusion.stage import fit_stage_to_poses

    if result.angles_deg is not None and result.stage is not None:
        ang, stage = result.angles_deg, result.stage
    else:
        fit = fit_stage_to_poses(result.poses, mode=setup.nominal_stage.mode,
                                 axis_hint=setup.nominal_stage.axis_direction)
        ang, stage = fit.angles_deg, fit.stage
    err = (ang - ang[0]) - setup.true_rel_deg[:k]
    return (err + 180.0) % 360.0 - 180.0, stage  # fit_stage_to_poses wraps to (-180, 180]


def _register_task(shared: Shared, params: dict[str, Any], seed: np.random.SeedSequence):
    from fusion.registration import FusionWarning
    from metrics.cloud import rotation_error_deg, translation_error_mm

    name, backend, k = params["case"], params["backend"], int(params["k"])
    setup = case_setup(shared.study, shared.model, name, shared.seed)
    truth = _truth(shared, name)
    clouds = shared.clouds[name][:k]
    row: dict[str, Any] = {"case": name, "backend": backend, "captures": k}
    if backend == "true_poses":
        row |= {"converged": True, "time_s": 0.0, "cpu_time_s": 0.0}
        row |= fused_figures(truth, clouds, setup.true_poses[:k], shared.study)
        single = [truth.distance(c @ t[:3, :3].T + t[:3, 3])
                  for c, t in zip(clouds, setup.true_poses[:k], strict=True)]
        row["single_rms_m"] = float(np.median([np.sqrt(np.mean(d**2)) for d in single]))
        crb, sigma = truth.angle_bounds(clouds)
        row["angle_crb_deg"] = [float(b) for b in crb]  # capture 0's: the reference's own
        row["range_sigma_m"] = float(np.nanmedian(sigma))
        return row
    reg = make_backend(backend, shared.study.registration, setup.nominal_stage.mode,
                       anchors_per_point=getattr(shared.study, name).anchors_per_point)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FusionWarning)
        res = reg.register(clouds, stage=setup.nominal_stage, angles_deg=setup.nominal_deg[:k])
    err, stage = _angle_errors(res, setup, k)
    rot = rotation_error_deg(res.poses[:, :3, :3], setup.true_poses[:k, :3, :3])
    trans = translation_error_mm(res.poses[:, :3, 3], setup.true_poses[:k, :3, 3])
    row |= {
        "converged": bool(res.converged),
        "warning": "; ".join(str(w.message) for w in caught),
        "message": res.message,
        "time_s": float(res.time_s),
        "cpu_time_s": float(res.cpu_time_s),
        "fitness": float(res.fitness),
        "angle_error_max_deg": float(np.abs(err).max()),
        "angle_error_rms_deg": float(np.sqrt(np.mean(err**2))),
        # over the angles a registration estimates (capture 0 is the reference: error 0)
        "angle_error_rms_free_deg": float(np.sqrt(np.mean(err[1:] ** 2))) if k > 1 else math.nan,
        "prior_error_max_deg": float(np.abs(setup.nominal_deg[:k] - setup.true_rel_deg[:k]).max()),
        "rotation_error_max_deg": float(np.nanmax(np.atleast_1d(rot))),
        "translation_error_max_mm": float(np.nanmax(np.atleast_1d(trans))),
        "axis_error_deg": float(stage.axis_angle_to_deg(setup.true_stage)) if k > 1 else math.nan,
        "axis_distance_mm": 1e3 * setup.true_stage.axis_distance_to_m(stage) if k > 1 else math.nan,
        "angle_sigma_formal_deg": _formal_angle_sigma(res),
        "angle_errors_deg": [float(e) for e in err],
        "poses": res.poses.tolist() if k == len(shared.clouds[name]) else None,
    }
    row |= fused_figures(truth, clouds, res.poses, shared.study)
    return row


def _bound_summary(crb_deg: list[float], encoder_sigma_deg: float,
                   range_sigma_m: float) -> dict[str, float | None]:
    """What no registration of a case can beat (the results' ``angle_crb_*`` keys).

    ``angle_crb_median_deg`` / ``_max_deg``: the Cramer-Rao bounds of the captures' angles
    against the true mesh (:meth:`_Truth.angle_bounds`, capture 0 left out: the reference).
    ``angle_bound_rms_deg``: the RMS over the captures of ``1 / sqrt(1 / crb^2 + 1 / enc^2)``,
    the bound of an estimator that also knows the encoder's error sigma ``enc`` (the case's
    ``angle_noise_deg``): with the stage prior, a registration's RMS angle error is compared
    with this. Each figure assumes the surface known; a registration estimates it from the
    same points, so it does worse by an amount the bound does not give.

    A capture whose ranges tell nothing of its angle (an infinite bound) counts with the
    encoder's sigma; a median or largest bound that is infinite is reported as None (JSON has
    no infinity), ``angle_crb_uninformative`` counts them. A perfect encoder (sigma 0) makes
    the prior-aware bound 0.
    """
    vals = np.asarray([v for v in crb_deg if not math.isnan(v)], dtype=np.float64)
    if vals.size == 0:
        return {"angle_crb_median_deg": None, "angle_crb_max_deg": None,
                "angle_bound_rms_deg": None, "angle_crb_uninformative": 0,
                "range_sigma_m": range_sigma_m}
    with np.errstate(divide="ignore"):
        info = 1.0 / vals**2 + (1.0 / encoder_sigma_deg**2 if encoder_sigma_deg > 0 else np.inf)
        post = 1.0 / np.sqrt(info)

    def finite(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {"angle_crb_median_deg": finite(np.median(vals)),
            "angle_crb_max_deg": finite(vals.max()),
            "angle_bound_rms_deg": float(np.sqrt(np.mean(post**2))),
            "angle_crb_uninformative": int(np.isinf(vals).sum()),
            "range_sigma_m": range_sigma_m}


def _formal_angle_sigma(result) -> float:
    """Median formal standard error of one angle (stage back-end, data alone; NaN otherwise).

    From the normal equations at the solution (``details["uncertainty"]``): what the captures
    themselves can tell about an angle, the bound a registration of this case works against
    (on the tests' pan it matches the real RMS angle error to 5 %).
    """
    unc = result.details.get("uncertainty") or {}
    vals = [v for v in (unc.get("angle_sigma_deg") or [])[1:] if v is not None]
    return float(np.median(vals)) if vals else math.nan


@dataclass(frozen=True)
class RegShared(Shared):
    clouds: dict[str, list[np.ndarray]] | None = None


# ---- the study -------------------------------------------------------------------------------


def _tasks(study: FusionStudyConfig, cases: list[str]) -> list[dict[str, Any]]:
    tasks = []
    for name in cases:
        case = getattr(study, name)
        full = case.n_captures
        tasks.append({"case": name, "backend": "true_poses", "k": full})
        for backend in study.registration.backends:
            counts = sorted(set(case.counts) | {full})
            if backend == "open3d_multiway" and not study.registration.baseline_all_counts:
                counts = [full]
            tasks += [{"case": name, "backend": backend, "k": k} for k in counts if k > 1]
    return tasks


def run_fusion_study(config: FusionExperimentConfig, ctx=None):
    """Run the study; returns ``(tables, figures, results, report)`` pieces as a StudyOutput."""
    from tofeval.runner.run import RunContext

    ctx = ctx or RunContext(seed=config.experiment.seed)
    study, model, seed = config.fusion, config.model, config.experiment.seed
    cases = [c for c in CASES if getattr(study, c).enabled]
    t_int = {c: locked_exposure(model, study, c, seed) for c in cases}
    shared = Shared(model, study, seed, t_int)
    params = [{"case": c, "index": i} for c in cases for i in range(getattr(study, c).n_captures)]
    t0 = time.perf_counter()
    got = ctx.map("captures", _capture_task, params, shared=shared, json_results=False)
    capture_s = time.perf_counter() - t0
    clouds = {c: [g for p, g in zip(params, got, strict=True) if p["case"] == c] for c in cases}
    for c in cases:
        for i, pts in enumerate(clouds[c]):
            if pts.shape[0] == 0:
                msg = f"{c} capture {i}: no valid spot (check the exposure and the scene)"
                raise InputError("fusion study", f"fusion.{c}", msg)
    reg_shared = RegShared(model, study, seed, t_int, clouds)
    rows = ctx.map("register", _register_task, _tasks(study, cases), shared=reg_shared)
    return _output(config, rows, clouds, t_int, capture_s)


def run(config, ctx):
    """The runner's entry point (``tofeval.runner.run.run_experiment``)."""
    return run_fusion_study(config, ctx)


def _output(config: FusionExperimentConfig, rows: list[dict[str, Any]],
            clouds: dict[str, list[np.ndarray]], t_int: dict[str, float], capture_s: float):
    from tofeval.report.document import Column, Report, ReportSection, TableRef
    from tofeval.runner.run import StudyOutput

    study = config.fusion
    table = pd.DataFrame([{k: v for k, v in r.items()
                           if k not in ("angle_errors_deg", "poses", "angle_crb_deg")}
                          for r in rows])
    crb = {r["case"]: r["angle_crb_deg"] for r in rows if "angle_crb_deg" in r}
    poses = {r["case"]: np.asarray(r["poses"]) for r in rows
             if r["backend"] == "stage_constrained" and r.get("poses") is not None}
    angle_rows = [{"case": r["case"], "backend": r["backend"], "capture": i, "error_deg": e,
                   "crb_deg": crb[r["case"]][i] if i else math.nan}
                  for r in rows if "angle_errors_deg" in r
                  and r["captures"] == getattr(study, r["case"]).n_captures
                  for i, e in enumerate(r["angle_errors_deg"])]
    angles = pd.DataFrame(angle_rows)
    for col in ("region_points", "single_region_points", "density_gain", "density_per_m2",
                "angle_error_max_deg", "angle_sigma_formal_deg", "axis_error_deg",
                "axis_distance_mm", "single_rms_m", "warning", "message"):
        if col not in table.columns:
            table[col] = np.nan
    figures = _figures(config, table, angles, clouds, poses)
    from tofeval.studies.light_module import describe_modules, module_section

    results: dict[str, Any] = {"integration_time_s": t_int, "capture_seconds": capture_s,
                               "cases": {}, "module": describe_modules(config.model, ("spots",))}
    sections = [module_section(results["module"])]
    for name in (c for c in CASES if getattr(study, c).enabled):
        case = getattr(study, name)
        sub = table[table["case"] == name]
        ref = sub[sub["backend"] == "true_poses"].iloc[0]
        full = sub[sub["captures"] == case.n_captures]
        by_backend = {r["backend"]: r for _, r in full.iterrows()}
        summary: dict[str, Any] = {
            "n_captures": case.n_captures,
            "single_capture_rms_m": float(ref["single_rms_m"]),
            "true_pose_fused_rms_m": float(ref["fused_rms_m"]),
            "true_pose_density_gain": float(ref["density_gain"]),
            "prior_angle_error_max_deg": float(np.abs(
                case_setup(study, config.model, name, config.experiment.seed).nominal_deg
                - case_setup(study, config.model, name, config.experiment.seed).true_rel_deg
            ).max()),
        }
        summary |= _bound_summary(crb[name][1:], case.errors.angle_noise_deg,
                                  float(ref["range_sigma_m"]))
        for b, r in by_backend.items():
            if b == "true_poses":
                continue
            summary[b] = {k: (None if isinstance(r[k], float) and not math.isfinite(r[k]) else r[k])
                          for k in ("converged", "angle_error_max_deg", "angle_error_rms_deg",
                                    "angle_sigma_formal_deg",
                                    "axis_error_deg", "axis_distance_mm", "fused_rms_m",
                                    "density_gain", "coverage", "cpu_time_s", "time_s")}
            bound = summary["angle_bound_rms_deg"]
            free = float(r["angle_error_rms_free_deg"])
            summary[b]["angle_error_rms_free_deg"] = free if math.isfinite(free) else None
            summary[b]["angle_rms_over_bound"] = (
                free / bound if bound and math.isfinite(bound) and math.isfinite(free) else None)
        results["cases"][name] = summary
        sections.append(_section(name, case, summary, sub))
    cols = [Column("case"), Column("backend"), Column("captures", fmt="{:.0f}"),
            Column("converged"), Column("angle_error_max_deg", "max angle error (deg)", "{:.4f}"),
            Column("axis_error_deg", "axis error (deg)", "{:.3f}"),
            Column("axis_distance_mm", "axis offset (mm)", "{:.2f}"),
            Column("fused_rms_m", "fused RMS (mm)", "{:.2f}", 1e3),
            Column("density_gain", "density gain", "{:.1f}"),
            Column("coverage", "coverage", "{:.3f}"),
            Column("cpu_time_s", "CPU (s)", "{:.1f}"), Column("time_s", "wall (s)", "{:.1f}")]
    sections.append(ReportSection("All registrations", [TableRef("fusion", cols)]))
    report = Report(
        title="Rotation-stage fusion of sparse spot captures",
        intro=(f"Simulated spot captures (the foundation simulator's raw frames through the spot "
               "pipeline), exposure locked at "
               f"{', '.join(f'{k} {v * 1e6:.0f} us' for k, v in t_int.items())}. "
               "Registration starts from the nominal stage (misaligned axis, noisy encoder "
               "angles); 'true_poses' merges the same captures at their true poses."),
        sections=sections)
    fused = fused_clouds(config, rows, clouds)
    results["clouds"] = {name: {"points": len(c["xyz"]), "case": c["case"],
                                "backend": c["backend"]} for name, c in fused.items()}
    return StudyOutput(results=results, tables={"fusion": table, "angle_errors": angles},
                       figures=figures, report=report,
                       clouds={name: {k: v for k, v in c.items() if k not in ("case", "backend")}
                               for name, c in fused.items()})


def fused_clouds(config: FusionExperimentConfig, rows: list[dict[str, Any]],
                 clouds: dict[str, list[np.ndarray]]) -> dict[str, dict[str, Any]]:
    """The fused cloud of every case and back-end with all its captures, merged at the poses
    the back-end found (and ``true_poses``: at the true poses), as the results folder's
    ``clouds/fused_<case>_<backend>.ply``: positions in the reference frame (capture 0's camera
    frame), normals facing the camera of the point's capture, and per point the capture index
    and the number of points averaged into it (as ``tofeval fuse`` writes them)."""
    from fusion.merge import merge
    from fusion.quality import normals_facing, normals_facing_origin

    study = config.fusion
    out: dict[str, dict[str, Any]] = {}
    for name in (c for c in CASES if getattr(study, c).enabled):
        setup = case_setup(study, config.model, name, config.experiment.seed)
        full = getattr(study, name).n_captures
        found = {"true_poses": setup.true_poses}
        for r in rows:
            if r["case"] == name and r["captures"] == full and r.get("poses") is not None:
                found[r["backend"]] = np.asarray(r["poses"], dtype=np.float64)
        for backend, poses in found.items():
            if not np.isfinite(poses).all():
                continue  # a registration that failed: no cloud to write
            fused, info = merge(clouds[name], poses, voxel_m=study.merge.voxel_m,
                                outlier_nb=study.merge.outlier_nb,
                                outlier_std=study.merge.outlier_std)
            out[f"fused_{name}_{backend}.ply"] = {
                "case": name, "backend": backend, "xyz": fused,
                "normals": normals_facing(normals_facing_origin(fused), fused,
                                          poses[info.capture_index, :3, 3]),
                "attributes": {"capture_index": info.capture_index, "count": info.counts}}
    return out


def _section(name: str, case, summary: dict[str, Any], sub: pd.DataFrame):
    from tofeval.report.document import FigureRef, ReportSection, Text

    lines = [f"- {case.n_captures} captures; one capture's depth noise (RMS point-to-mesh "
             f"distance at its true pose, median over captures): "
             f"{summary['single_capture_rms_m'] * 1e3:.2f} mm; fused at the true poses: "
             f"{summary['true_pose_fused_rms_m'] * 1e3:.2f} mm; the encoder's (prior) largest "
             f"angle error: {summary['prior_angle_error_max_deg']:.3f} deg."]
    if summary.get("angle_crb_median_deg") is not None and summary["angle_crb_max_deg"]:
        lines.append(
            f"- What the captures can tell (Cramer-Rao bound of one angle against the true mesh, "
            f"at the captures' range noise of {summary['range_sigma_m'] * 1e3:.2f} mm along the "
            f"rays): median {summary['angle_crb_median_deg']:.4f} deg, largest "
            f"{summary['angle_crb_max_deg']:.4f} deg; with the encoder's "
            f"{case.errors.angle_noise_deg:g} deg as a prior, an RMS angle error of "
            f"{summary['angle_bound_rms_deg']:.4f} deg at best. A registration estimates the "
            "surface from the same points and does worse.")
    for b in ("stage_constrained", "open3d_multiway"):
        s = summary.get(b)
        if s is None:
            continue
        lines.append(
            f"- **{b}**: converged {s['converged']}, max angle error "
            f"{s['angle_error_max_deg']:.4f} deg"
            + (f" (formal standard error of one angle from the captures alone: "
               f"{s['angle_sigma_formal_deg']:.4f} deg)"
               if s.get("angle_sigma_formal_deg") is not None
               and math.isfinite(s["angle_sigma_formal_deg"]) else "")
            + (f", RMS angle error {s['angle_error_rms_free_deg']:.4f} deg over captures 1-"
               f"{case.n_captures - 1} ({s['angle_rms_over_bound']:.2f} x the bound)"
               if s.get("angle_rms_over_bound") is not None else "")
            + f", fused RMS {s['fused_rms_m'] * 1e3:.2f} mm, "
            + (f"density gain {s['density_gain']:.1f}, " if s.get("density_gain") is not None
               and name == "pan" else "")
            + f"coverage {s['coverage']:.3f}, CPU {s['cpu_time_s']:.1f} s "
            f"(wall {s['time_s']:.1f} s).")
    blocks = [Text("\n".join(lines)),
              FigureRef(f"{name}_vs_captures", "density, coverage and accuracy against the number "
                        "of captures fused (stage-constrained back-end)"),
              FigureRef(f"{name}_angle_errors", "angle error of every capture, both back-ends"),
              FigureRef(f"{name}_pictures", "one capture beside the fused cloud (same view)")]
    where = "camera panning in a room corner" if name == "pan" else "object on a turntable"
    return ReportSection(f"{name}: {where}", blocks)


def _figures(config: FusionExperimentConfig, table: pd.DataFrame, angles: pd.DataFrame,
             clouds: dict[str, list[np.ndarray]], poses: dict[str, np.ndarray]) -> dict[str, Any]:
    from matplotlib.figure import Figure

    from tofeval.report.cloud_views import look_at, render_clouds

    study = config.fusion
    figs: dict[str, Any] = {}
    for name in (c for c in CASES if getattr(study, c).enabled):
        case = getattr(study, name)
        sub = table[(table["case"] == name) & (table["backend"] == "stage_constrained")]
        sub = sub.sort_values("captures")
        fig = Figure(figsize=(10, 3.2), layout="constrained")
        axes = fig.subplots(1, 3)
        if name == "pan":
            axes[0].plot(sub["captures"], sub["density_gain"], "o-", label="measured")
            axes[0].plot(sub["captures"], sub["captures"], "k--", lw=0.8, label="k (ideal)")
            axes[0].set_ylabel("density gain")
        else:
            axes[0].plot(sub["captures"], 1e3 * sub["fused_spacing_m"], "o-")
            axes[0].set_ylabel("mean NN spacing (mm)")
        axes[1].plot(sub["captures"], sub["coverage"], "o-")
        axes[1].set_ylabel(f"coverage (r = {study.metrics.coverage_radius_m * 1e3:.0f} mm)")
        axes[2].plot(sub["captures"], 1e3 * sub["fused_rms_m"], "o-", label="fused")
        ref = table[(table["case"] == name) & (table["backend"] == "true_poses")]
        if len(ref):
            axes[2].axhline(1e3 * float(ref["single_rms_m"].iloc[0]), color="k", ls="--", lw=0.8,
                            label="one capture")
        axes[2].set_ylabel("RMS distance to mesh (mm)")
        for ax in axes:
            ax.set_xlabel("captures fused")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8) if name == "pan" else None
        axes[2].legend(fontsize=8)
        figs[f"{name}_vs_captures"] = fig

        fig = Figure(figsize=(6, 3.2), layout="constrained")
        ax = fig.subplots()
        for b, grp in angles[angles["case"] == name].groupby("backend"):
            ax.plot(grp["capture"], grp["error_deg"], "o-", ms=3, label=b)
        setup = case_setup(study, config.model, name, config.experiment.seed)
        ax.plot(np.arange(case.n_captures), setup.nominal_deg - setup.true_rel_deg, "x", ms=3,
                color="0.6", label="prior (encoder)")
        ax.set_xlabel("capture")
        ax.set_ylabel("angle error (deg)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        figs[f"{name}_angle_errors"] = fig

        from fusion.merge import merge, transform

        used = poses.get(name, setup.true_poses)
        how = "stage-constrained" if name in poses else "true poses"
        fused, _ = merge(clouds[name], used, voxel_m=study.merge.voxel_m,
                         outlier_nb=study.merge.outlier_nb, outlier_std=study.merge.outlier_std)
        single = transform(clouds[name][0], setup.true_poses[0])
        centre = np.median(fused, axis=0)
        if name == "pan":
            eye = np.array([-1.2, -1.0, -0.5])
        else:
            eye = centre + np.array([0.0, -0.35, -0.55])
        view = look_at(eye, centre, [0.0, -1.0, 0.0])
        fig = render_clouds([single, fused],
                            ["one capture", f"{len(clouds[name])} captures fused ({how})"],
                            view=view, fov_deg=70.0 if name == "pan" else 45.0)
        figs[f"{name}_pictures"] = fig
    return figs


__all__ = [
    "CASES",
    "CaseSetup",
    "FusionExperimentConfig",
    "FusionStudyConfig",
    "case_setup",
    "fused_clouds",
    "fused_figures",
    "load_fusion_experiment",
    "locked_exposure",
    "make_backend",
    "run",
    "run_fusion_study",
    "simulate_capture",
]

"""Multipath study: flood vs spots at equal power, separation, parallax unwrapping.

Three parts, each a stage of small tasks for the runner (``tofeval.runner.run``):

1. ``scenes``: for every scene (robot-vacuum floor and wall, 90 degree corner), distance and light
   source, the one-bounce multipath of ``tofeval.effects.multipath`` (the model's parameters).
   Noise-free: the pipeline's range error of every flood pixel / every spot, with multipath and
   without (the difference is the multipath error), per frequency and after unwrapping; for the
   spots also after direct/global separation (``tofeval.pipeline.separation``). With noise:
   ``frames`` frames at the automatic integration time; each point's bias (mean over the frames)
   before and after the separation, and the noise it costs.
2. ``plane``: a multipath-free plane (spots): the separation must not make it worse beyond its
   noise.
3. ``parallax``: a plane at each distance, one frequency at twice the integration time
   (``tofeval.pipeline.parallax_unwrap``) against the model's two frequencies at the integration
   time (equal total exposure): gross-error rate and the range up to which it stays below a
   bound.

The camera model is the experiment's ``[model]``; its ``effects.enabled`` must hold
``multipath``. Other effects in the list stay on in every frame; the "without multipath" frames
drop ``multipath`` and ``lens_scatter``, the noise-free frames also ``noise`` and
``ambient_light``.

``run(config, ctx) -> StudyOutput`` is the runner's entry point; ``run_multipath_study(config)``
runs it serially without a results folder (tables, figures, results) for notebooks and tests.
The config is ``MultipathExperimentConfig`` (``load_multipath_experiment``), or any object with
the same ``experiment``, ``model``, ``multipath`` and ``outputs`` attributes.
"""

from __future__ import annotations

import math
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
from tofeval.studies.light_module import describe_modules, module_section

Positive = Annotated[float, Field(gt=0)]
SceneKind = Literal["corner", "floor_and_wall"]
#: the keyword that sets each scene kind's distance
DISTANCE_KEY = {"corner": "distance_m", "floor_and_wall": "wall_distance_m"}


# ---- config ----------------------------------------------------------------------------------


class SceneSpec(Section):
    """One scene of the study: a ``tofeval.sim.scenes_multipath`` builder and its fixed
    parameters."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,40}$")
    kind: SceneKind
    params: dict[str, float] = Field(
        default_factory=dict, description="builder keywords (m) except the swept distance")

    @model_validator(mode="after")
    def _known_params(self) -> SceneSpec:
        import inspect

        from tofeval.sim import scenes_multipath as scenes

        if DISTANCE_KEY[self.kind] in self.params:
            msg = f"{DISTANCE_KEY[self.kind]} is swept by multipath.distances_m, not a parameter"
            raise ValueError(msg)
        known = set(inspect.signature(getattr(scenes, self.kind)).parameters)
        unknown = sorted(set(self.params) - known)
        if unknown:
            msg = (f"unknown parameter(s) {unknown} of scene kind {self.kind!r} "
                   f"(known: {', '.join(sorted(known - {DISTANCE_KEY[self.kind]}))})")
            raise ValueError(msg)
        return self


class SeparationOptions(Section):
    """``tofeval.pipeline.separation.separate`` options (radii default to fractions of the spot
    pitch)."""

    estimator: Literal["plane", "median", "mean"] = "plane"
    exclusion_px: Positive | None = Field(None, description="None: 0.4 x spot pitch")
    radius_px: Positive | None = Field(None, description="None: 0.75 x spot pitch")
    min_pixels: int = Field(6, ge=1)


class PlaneCheck(Section):
    """A multipath-free plane in spot mode, before and after the separation."""

    distances_m: tuple[Positive, ...] = (0.5, 1.0, 2.0)
    frames: int = Field(8, ge=2, le=200)


class ParallaxStudy(Section):
    """Single frequency + parallax against dual frequency at equal total exposure."""

    enabled: bool = True
    distances_m: tuple[Positive, ...] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    frames: int = Field(4, ge=1, le=200)
    frequency_index: int = Field(0, ge=0, description="which of the model's frequencies")
    position_sigma_px: Positive = Field(0.1, description="spot-position noise assumed (px)")
    max_miss_px: Positive = Field(1.5, description="epipolar tolerance of a candidate (px)")
    min_distance_m: Positive = Field(0.1, description="working range start")
    max_distance_m: Positive = Field(50.0, description="working range end")
    gross_error_m: Positive = Field(0.25, description="|error| above this is a gross error")
    max_gross_rate: float = Field(0.01, gt=0, lt=1,
                                  description="range = largest distance with a rate <= this")


class MultipathStudyConfig(Section):
    """What the multipath study sweeps."""

    scenes: tuple[SceneSpec, ...] = (
        SceneSpec(name="corner", kind="corner"),
        SceneSpec(name="floor_and_wall", kind="floor_and_wall",
                  params={"camera_height_m": 0.05}),
    )
    distances_m: tuple[Positive, ...] = Field(
        (0.5, 1.0, 1.5, 2.0, 3.0), min_length=1,
        description="corner: camera to corner edge; floor_and_wall: camera to wall")
    map_distance_m: Positive = Field(1.0, description="error maps at this distance")
    systems: tuple[Literal["flood", "spots"], ...] = ("flood", "spots")
    frames: int = Field(4, ge=1, le=200, description="noisy frames per scene, distance, system")
    reflectivity: Annotated[float, Field(gt=0, le=1)] = Conditions.reflectivity
    separation: SeparationOptions = SeparationOptions()
    plane: PlaneCheck = PlaneCheck()
    parallax: ParallaxStudy = ParallaxStudy()

    @model_validator(mode="after")
    def _map_in_sweep(self) -> MultipathStudyConfig:
        if not any(abs(d - self.map_distance_m) < 1e-9 for d in self.distances_m):
            msg = f"map_distance_m={self.map_distance_m} is not one of distances_m"
            raise ValueError(msg)
        names = [s.name for s in self.scenes]
        if len(set(names)) != len(names):
            msg = f"scene names repeat: {names}"
            raise ValueError(msg)
        return self


class MultipathInfo(StudyInfo):
    kind: Literal["multipath"] = "multipath"


class MultipathOutputs(Section):
    figure_dpi: Annotated[int, Field(ge=30, le=600)] = 110
    task_files: bool = Field(False, description="the tasks return arrays: nothing to file")


class MultipathExperimentConfig(Section):
    """``[experiment]`` (kind "multipath"), ``[model]``, ``[multipath]``, ``[outputs]``."""

    experiment: MultipathInfo
    model: TofConfig = TofConfig()
    multipath: MultipathStudyConfig = MultipathStudyConfig()
    outputs: MultipathOutputs = MultipathOutputs()

    @model_validator(mode="after")
    def _has_multipath(self) -> MultipathExperimentConfig:
        if "multipath" not in self.model.effects.enabled:
            msg = "model.effects.enabled must include 'multipath' for this study"
            raise ValueError(msg)
        return self


def load_multipath_experiment(path: str | Path) -> MultipathExperimentConfig:
    """Load ``experiments/multipath.toml``-like files (``[model] base = "file"`` supported)."""
    return load_study_config(MultipathExperimentConfig, path)


# ---- the tasks -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shared:
    """What every task reads: the resolved models per system and the study options."""

    models: dict[str, TofConfig]
    study: MultipathStudyConfig


_SIMS: dict[str, Any] = {}


def _effects_without(config: TofConfig, drop: tuple[str, ...]) -> TofConfig:
    names = tuple(n for n in config.effects.enabled if n not in drop)
    params = {k: v for k, v in config.effects.params.items() if k in names}
    eff = config.effects.model_copy(update={"enabled": names, "params": params})
    return config.model_copy(update={"effects": eff})


def _simulators(config: TofConfig):
    """(noisy, noise-free, noise-free without multipath) simulators sharing one multipath object
    (its cache then serves all three for a given scene)."""
    from tofeval.effects import build_effects
    from tofeval.sim.simulate import Simulator

    key = config.model_dump_json()
    if key in _SIMS:
        return _SIMS[key]
    if len(_SIMS) > 6:
        _SIMS.clear()
    full = build_effects(config.effects.enabled, config.effects.params)
    by_name = {e.name: e for e in full}
    clean_names = [n for n in config.effects.enabled if n not in ("noise", "ambient_light")]
    direct_names = [n for n in clean_names if n not in ("multipath", "lens_scatter")]
    sims = (Simulator(config, effects=full),
            Simulator(config, effects=[by_name[n] for n in clean_names]),
            Simulator(config, effects=[by_name[n] for n in direct_names]))
    _SIMS[key] = sims
    return sims


def _frames(sim, cond, scene, rngs):
    """Raw frames of one static scene: the light once, the taps and noise per generator."""
    from tofeval.studies.bench import repeated_signal_frames

    run = repeated_signal_frames(sim, cond, rngs, scene=scene)
    return run.frames, run.ctx, run.phasors


def _device(config: TofConfig):
    from tofeval.device import Device

    return Device.from_config(config)


def _truth_along(scene, intrinsics, u, v):
    rays = intrinsics.rays_at(np.asarray(u, np.float64), np.asarray(v, np.float64))
    hits = scene.cast(np.zeros(3), rays.reshape(-1, 3))
    return np.where(hits.hit, hits.t, np.nan).reshape(np.shape(u))


def _spot_errors(raw_list, device, scene, config: TofConfig, sep_opts: SeparationOptions,
                 detect_raw=None):
    """Per-spot range errors (frames, N) before and after separation, spots found on
    ``detect_raw`` (default: the mean of the frames: a static scene)."""
    from tofeval.pipeline.phasor import amplitude_image
    from tofeval.pipeline.separation import ranges_from_phasors, separate
    from tofeval.pipeline.spot_mode import surface_ray_coords
    from tofeval.pipeline.spots import select_spots

    pc = config.pipeline
    freqs = device.frequencies_hz
    det = np.mean(raw_list, axis=0) if detect_raw is None else detect_raw
    amp = amplitude_image(np.asarray(det[int(np.argmax(freqs))], dtype=np.float32))
    sp = select_spots(amp, sigma_px=pc.gaussian_sigma_px, threshold_dn=pc.amplitude_threshold_dn,
                      window_px=pc.max_filter_window_px, border_px=pc.border_px,
                      subpixel=pc.subpixel, centroid_radius_px=pc.centroid_radius_px)
    # the rays of the surface points the spot pixels see (docs/physics.md section 5.1)
    ray_u, ray_v = surface_ray_coords(amp, sp.u, sp.v, sp.rows, sp.cols,
                                      np.ones(len(sp), dtype=bool),
                                      psf_sigma_px=device.psf_sigma_px,
                                      half_width_px=0.5 if pc.spot_phasor == "peak" else 1.5)
    truth = _truth_along(scene, device.intrinsics, ray_u, ray_v)
    before, after, amp_ok = [], [], []
    sat = device.full_scale_dn
    for raw in raw_list:
        s = separate(raw, sp.rows, sp.cols, mode=pc.spot_phasor, exclusion_px=sep_opts.exclusion_px,
                     radius_px=sep_opts.radius_px, estimator=sep_opts.estimator,
                     min_pixels=sep_opts.min_pixels,
                     valid=None if sat is None else ~np.any(raw >= sat, axis=(0, 1)))
        kw = dict(intrinsics=device.intrinsics, frequencies_hz=freqs,
                  emitter_offset_m=device.emitter_offset_m, combine=pc.unwrap_combine)
        before.append(ranges_from_phasors(s.measured, ray_u, ray_v, **kw) - truth)
        after.append(ranges_from_phasors(s.direct, ray_u, ray_v, **kw) - truth)
        ok = np.all(0.5 * np.abs(s.measured) >= pc.amplitude_threshold_dn, axis=0)
        if sat is not None:
            ok &= ~np.any(raw[:, :, sp.rows, sp.cols] >= sat, axis=(0, 1))
        amp_ok.append(ok)
    ok = np.asarray(amp_ok)
    return (np.where(ok, before, np.nan), np.where(ok, after, np.nan), sp, truth,
            s.estimate.n_pixels)


def _flood_errors(raw, device, scene, config: TofConfig):
    from tofeval.pipeline.frame import process_frame, radial_errors

    res = process_frame(raw, device, config=config.pipeline)
    return radial_errors(res, device, scene)


def _nanmean0(stack) -> np.ndarray:
    """Mean over axis 0 ignoring NaN; NaN where every entry is (without a warning)."""
    a = np.asarray(stack, dtype=np.float64)
    ok = np.isfinite(a)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(ok, a, 0.0).sum(axis=0) / n, np.nan)


def _median_std(stack) -> float:
    a = np.asarray(stack, dtype=np.float64)
    ok = np.isfinite(a)
    n = ok.sum(axis=0)
    keep = n >= 2
    if not keep.any():
        return math.nan
    m = _nanmean0(a[:, keep])
    var = np.where(ok[:, keep], (a[:, keep] - m) ** 2, 0.0).sum(axis=0) / (n[keep] - 1)
    return float(np.median(np.sqrt(var)))


def _mean_abs(values) -> float:
    v = np.abs(np.asarray(values, dtype=np.float64))
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _mean_se(values) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else math.nan


def _stats(err: np.ndarray, prefix: str) -> dict[str, float]:
    e = np.asarray(err, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {f"{prefix}mean_abs_m": math.nan, f"{prefix}mean_m": math.nan,
                f"{prefix}p95_abs_m": math.nan, f"{prefix}max_abs_m": math.nan,
                f"{prefix}negative_fraction": math.nan, f"{prefix}n": 0}
    a = np.abs(e)
    return {f"{prefix}mean_abs_m": float(a.mean()), f"{prefix}mean_m": float(e.mean()),
            f"{prefix}p95_abs_m": float(np.percentile(a, 95)), f"{prefix}max_abs_m": float(a.max()),
            f"{prefix}negative_fraction": float(np.mean(e < 0)), f"{prefix}n": int(e.size)}


def scene_task(shared: Shared, params: dict[str, Any], seed: np.random.SeedSequence):
    """One (scene, distance, system): noise-free errors (maps), then noisy biases."""
    from tofeval.conditions import Conditions
    from tofeval.sim.scenes_multipath import build_scene
    from tofeval.sim.simulate import auto_exposure

    study = shared.study
    spec = study.scenes[params["scene"]]
    config = shared.models[params["system"]]
    scene = build_scene(spec.kind, **{**spec.params, DISTANCE_KEY[spec.kind]: params["distance_m"]})
    noisy, clean, direct = _simulators(config)
    device = _device(config)
    cond = Conditions(distance_m=params["distance_m"], reflectivity=study.reflectivity,
                      integration_time_s=config.exposure.integration_time_max_s,
                      scene=f"{spec.name}@{params['distance_m']:g}")
    ex, cond = auto_exposure(clean, cond, scene=scene)
    rngs = [np.random.default_rng(s) for s in seed.spawn(study.frames)]
    (raw_mp,), _ctx, ph_mp = _frames(clean, cond, scene, [rngs[0]])
    (raw_dir,), _, ph_dir = _frames(direct, cond, scene, [rngs[0]])
    noisy_raw, _, _ = _frames(noisy, cond, scene, rngs)
    freqs = np.asarray(device.frequencies_hz)
    out: dict[str, Any] = {"scene": spec.name, "kind": spec.kind, "system": params["system"],
                           "distance_m": params["distance_m"],
                           "integration_time_us": cond.integration_time_s * 1e6,
                           "t_int_clamped": bool(ex.clamped)}
    # per-frequency multipath phase error of every pixel, and the global-light fraction
    z_mp, z_dir = ph_mp.harmonic[1], ph_dir.harmonic[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        dphase = np.angle(z_mp / np.where(z_dir == 0, np.nan, z_dir))
        glob = np.abs(z_mp - z_dir) / np.abs(z_dir)
    per_f = 299792458.0 / (4 * np.pi * freqs[:, None, None]) * dphase
    stats_rows = {}
    if params["system"] == "flood":
        err_mp = _flood_errors(raw_mp, device, scene, config)
        err_dir = _flood_errors(raw_dir, device, scene, config)
        mp_err = err_mp - err_dir
        stats_rows.update(_stats(mp_err, "clean_"))
        stats_rows.update(_stats(err_dir, "clean_direct_"))
        for k in range(len(freqs)):
            stats_rows[f"clean_f{k}_mean_abs_m"] = _mean_abs(per_f[k][np.isfinite(mp_err)])
        stats_rows["global_ratio_median"] = float(np.nanmedian(glob[0][np.isfinite(mp_err)]))
        bias = _nanmean0([_flood_errors(r, device, scene, config) for r in noisy_raw])
        stats_rows.update(_stats(bias - err_dir, "noisy_bias_"))
        out["map"] = mp_err.astype(np.float32)
    else:
        b_mp, a_mp, sp, _truth, npx = _spot_errors([raw_mp], device, scene, config,
                                                   study.separation)
        b_dir, _, _, _, _ = _spot_errors([raw_dir], device, scene, config, study.separation,
                                         detect_raw=raw_mp)
        mp_err = b_mp[0] - b_dir[0]
        sep_err = a_mp[0] - b_dir[0]
        stats_rows.update(_stats(mp_err, "clean_"))
        stats_rows.update(_stats(sep_err, "clean_separated_"))
        stats_rows.update(_stats(b_dir[0], "clean_direct_"))
        for k in range(len(freqs)):
            fk = per_f[k][sp.rows, sp.cols]
            stats_rows[f"clean_f{k}_mean_abs_m"] = _mean_abs(fk[np.isfinite(mp_err)])
        stats_rows["global_ratio_median"] = float(np.nanmedian(glob[0][sp.rows, sp.cols]))
        stats_rows["between_px_median"] = float(np.median(npx)) if len(npx) else math.nan
        nb, na, _, _, _ = _spot_errors(noisy_raw, device, scene, config, study.separation,
                                       detect_raw=raw_mp)
        stats_rows.update(_stats(_nanmean0(nb) - b_dir[0], "noisy_bias_"))
        stats_rows.update(_stats(_nanmean0(na) - b_dir[0], "noisy_bias_separated_"))
        stats_rows["noisy_bias_mean_se_m"] = _mean_se(_nanmean0(nb) - b_dir[0])
        stats_rows["noisy_bias_separated_mean_se_m"] = _mean_se(_nanmean0(na) - b_dir[0])
        if len(noisy_raw) > 1:
            stats_rows["noise_std_m"] = _median_std(nb)
            stats_rows["noise_std_separated_m"] = _median_std(na)
        out["spots"] = {"u": sp.u, "v": sp.v, "err": mp_err, "err_separated": sep_err}
    out["stats"] = stats_rows
    out["shape"] = device.intrinsics.shape
    return out


def plane_task(shared: Shared, params: dict[str, Any], seed: np.random.SeedSequence):
    """Spots on a multipath-free plane: per-spot bias and noise before and after separation."""
    from tofeval.conditions import Conditions
    from tofeval.sim.scene import Plane
    from tofeval.sim.simulate import auto_exposure

    study = shared.study
    config = shared.models["spots"]
    noisy, clean, _ = _simulators(config)
    device = _device(config)
    d = float(params["distance_m"])
    scene = Plane(d)
    cond = Conditions(distance_m=d, reflectivity=study.reflectivity)
    _, cond = auto_exposure(clean, cond)
    rngs = [np.random.default_rng(s) for s in seed.spawn(study.plane.frames)]
    (raw_c,), _, _ = _frames(clean, cond, scene, [rngs[0]])
    frames, _, _ = _frames(noisy, cond, scene, rngs)
    b, a, _, _, _ = _spot_errors(frames, device, scene, config, study.separation, detect_raw=raw_c)
    n = np.sum(np.isfinite(b) & np.isfinite(a), axis=0)
    keep = n >= 2
    bias_b = np.nanmean(b[:, keep], axis=0)
    bias_a = np.nanmean(a[:, keep], axis=0)
    std_b = np.nanstd(b[:, keep], axis=0, ddof=1)
    std_a = np.nanstd(a[:, keep], axis=0, ddof=1)
    nf = n[keep]
    # the rms bias a noise-only estimate would show: sqrt(mean(std^2 / n))
    floor_b = float(np.sqrt(np.mean(std_b**2 / nf)))
    floor_a = float(np.sqrt(np.mean(std_a**2 / nf)))
    diff = bias_a - bias_b
    return {"distance_m": d, "n_spots": int(keep.sum()), "frames": study.plane.frames,
            "rms_bias_m": float(np.sqrt(np.mean(bias_b**2))),
            "rms_bias_separated_m": float(np.sqrt(np.mean(bias_a**2))),
            "mean_bias_m": float(np.mean(bias_b)), "mean_bias_separated_m": float(np.mean(bias_a)),
            "noise_floor_rms_m": floor_b, "noise_floor_rms_separated_m": floor_a,
            "noise_std_m": float(np.median(std_b)),
            "noise_std_separated_m": float(np.median(std_a)),
            "mean_bias_change_m": float(np.mean(diff)),
            "mean_bias_change_se_m": float(np.std(diff, ddof=1) / np.sqrt(len(diff)))}


def parallax_task(shared: Shared, params: dict[str, Any], seed: np.random.SeedSequence):
    """Dual frequency at t_int against one frequency at 2 t_int with parallax unwrapping."""
    from tofeval.conditions import Conditions
    from tofeval.pipeline.frame import process_frame, radial_errors
    from tofeval.pipeline.parallax_unwrap import parallax_unwrap
    from tofeval.sim.light import spot_directions
    from tofeval.sim.scene import Plane
    from tofeval.sim.simulate import auto_exposure

    study = shared.study
    px = study.parallax
    dual = _effects_without(shared.models["spots"], ("multipath", "lens_scatter"))
    fk = px.frequency_index
    single = dual.model_copy(update={"sensor": dual.sensor.model_copy(
        update={"frequencies_hz": (dual.sensor.frequencies_hz[fk],)})})
    d = float(params["distance_m"])
    scene = Plane(d)
    s_dual, _, _ = _simulators(dual)
    s_single, _, _ = _simulators(single)
    cond = Conditions(distance_m=d, reflectivity=study.reflectivity)
    _ex, cond = auto_exposure(s_dual, cond)
    cond1 = cond.replace(integration_time_s=2.0 * cond.integration_time_s)
    seeds = seed.spawn(2 * px.frames)
    dev2, dev1 = _device(dual), _device(single)
    if not np.any(np.asarray(dev1.emitter_offset_m) != 0):
        raise InputError("model.effects", "enabled", "parallax unwrapping needs the 'parallax' "
                         "effect (a non-zero emitter offset)")
    dirs = spot_directions(single.light.spots)
    e2, e1, v2, v1 = [], [], 0, 0
    for k in range(px.frames):
        r2 = s_dual.frame(cond, seed=np.random.default_rng(seeds[2 * k]))
        r1 = s_single.frame(cond1, seed=np.random.default_rng(seeds[2 * k + 1]))
        res2 = process_frame(r2.raw, dev2, config=dual.pipeline)
        err2 = radial_errors(res2, dev2, scene)
        res1 = process_frame(r1.raw, dev1, config=single.pipeline)
        pu = parallax_unwrap(res1.phase_rad[0], res1.u, res1.v,
                             frequency_hz=single.sensor.frequencies_hz[0],
                             intrinsics=dev1.intrinsics, emitter_offset_m=dev1.emitter_offset_m,
                             directions=dirs, position_sigma_px=px.position_sigma_px,
                             max_miss_px=px.max_miss_px, min_distance_m=px.min_distance_m,
                             max_distance_m=px.max_distance_m,
                             ray_uv=(res1.ray_u, res1.ray_v))
        truth1 = _truth_along(scene, dev1.intrinsics, res1.ray_u, res1.ray_v)
        err1 = np.where(res1.valid, pu.radial_m - truth1, np.nan)
        e2.append(err2[np.isfinite(err2)])
        e1.append(err1[np.isfinite(err1)])
        v2 += len(res2)
        v1 += len(res1)
    e2, e1 = np.concatenate(e2), np.concatenate(e1)
    g = px.gross_error_m

    def good_rms(e):
        ok = np.abs(e) <= g
        return float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else math.nan

    return {"distance_m": d, "integration_time_us": cond.integration_time_s * 1e6,
            "dual_points": int(e2.size), "single_points": int(e1.size),
            "dual_detected": v2, "single_detected": v1,
            "dual_gross_rate": float(np.mean(np.abs(e2) > g)) if e2.size else math.nan,
            "single_parallax_gross_rate": float(np.mean(np.abs(e1) > g)) if e1.size else math.nan,
            "dual_rms_good_m": good_rms(e2), "single_parallax_rms_good_m": good_rms(e1)}


# ---- the study -------------------------------------------------------------------------------


def run(config, ctx) -> Any:
    """The runner's entry point: stages ``scenes``, ``plane``, ``parallax``."""
    from tofeval.runner.run import StudyOutput

    study: MultipathStudyConfig = config.multipath
    models = {s: config.model.with_light(s) for s in ("flood", "spots")}
    shared = Shared(models, study)
    params = [{"scene": i, "distance_m": float(d), "system": s}
              for i in range(len(study.scenes)) for d in study.distances_m for s in study.systems]
    scene_out = ctx.map("scenes", scene_task, params, shared=shared, json_results=False)
    plane_rows = []
    if "spots" in study.systems:
        plane_rows = ctx.map("plane", plane_task,
                             [{"distance_m": float(d)} for d in study.plane.distances_m],
                             shared=shared)
    par_rows = []
    if study.parallax.enabled and "spots" in study.systems:
        par_rows = ctx.map("parallax", parallax_task,
                           [{"distance_m": float(d)} for d in study.parallax.distances_m],
                           shared=shared)
    sweep = sweep_table(scene_out)
    plane = pd.DataFrame(plane_rows)
    parallax = pd.DataFrame(par_rows)
    summary = summarize(sweep, plane, parallax, study, config.model)
    results = {"experiment": config.experiment.name, "kind": "multipath",
               "seed": config.experiment.seed, "scenes": scenes_block(sweep),
               "plane_check": plane.to_dict(orient="list") if len(plane) else {},
               "parallax": parallax.to_dict(orient="list") if len(parallax) else {},
               "summary": summary,
               "module": describe_modules(config.model, study.systems)}
    tables = {"multipath_sweep": sweep}
    if len(plane):
        tables["plane_check"] = plane
    if len(parallax):
        tables["parallax"] = parallax
    figures = make_figures(scene_out, sweep, parallax, study)
    report = build_report(config, summary, sweep, plane, parallax, module=results["module"])
    return StudyOutput(results, tables, figures, report)


def run_multipath_study(config) -> dict[str, Any]:
    """Run serially without writing a results folder: ``{"results", "tables", "figures"}``."""
    from tofeval.runner.run import RunContext

    out = run(config, RunContext(seed=config.experiment.seed))
    return {"results": out.results, "tables": out.tables, "figures": out.figures,
            "report": out.report}


def sweep_table(scene_out: list[dict[str, Any]]) -> pd.DataFrame:
    rows = []
    for r in scene_out:
        row = {k: r[k] for k in ("scene", "kind", "system", "distance_m", "integration_time_us",
                                 "t_int_clamped")}
        row.update(r["stats"])
        rows.append(row)
    df = pd.DataFrame(rows)
    return df.sort_values(["scene", "system", "distance_m"], kind="stable").reset_index(drop=True)


def _col(g: pd.DataFrame, name: str) -> list[float]:
    return [float(x) for x in g[name]] if name in g else [math.nan] * len(g)


def scenes_block(sweep: pd.DataFrame) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for scene, g in sweep.groupby("scene", sort=True):
        block: dict[str, Any] = {}
        for system, h in g.groupby("system", sort=True):
            block[system] = {
                "distance_m": _col(h, "distance_m"),
                "mean_abs_error_m": _col(h, "clean_mean_abs_m"),
                "mean_error_m": _col(h, "clean_mean_m"),
                "p95_abs_error_m": _col(h, "clean_p95_abs_m"),
                "noisy_mean_abs_bias_m": _col(h, "noisy_bias_mean_abs_m"),
                "integration_time_us": _col(h, "integration_time_us"),
            }
            if system == "spots":
                block[system]["separated_mean_abs_error_m"] = _col(h, "clean_separated_mean_abs_m")
                block[system]["noisy_separated_mean_abs_bias_m"] = _col(
                    h, "noisy_bias_separated_mean_abs_m")
                for key in ("noisy_bias_mean_m", "noisy_bias_mean_se_m",
                            "noisy_bias_separated_mean_m", "noisy_bias_separated_mean_se_m"):
                    block[system][key] = _col(h, key)
        out[scene] = block
    return out


def parallax_range_m(parallax: pd.DataFrame, column: str, bound: float) -> float:
    """Largest distance up to which the gross-error rate stays within ``bound`` (NaN if the
    first distance already fails)."""
    if not len(parallax):
        return math.nan
    best = math.nan
    for d, r in zip(parallax["distance_m"], parallax[column], strict=True):
        if not (r <= bound):
            break
        best = float(d)
    return best


def parallax_range_limit(parallax: pd.DataFrame, column: str, bound: float,
                         alias_distance_m: float) -> dict[str, Any]:
    """What ends a :func:`parallax_range_m`: ``sweep_end`` (the rate is within the bound at the
    last distance), ``aliasing`` (the first failing distance lies at or beyond the distance
    where the farthest spots pass the unambiguous range), ``unwrapping`` (wrong wraps chosen
    under noise) or ``first_distance`` (already above the bound there); with the distance and
    rate that ended it."""
    d = parallax["distance_m"].to_numpy(float)
    r = parallax[column].to_numpy(float)
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(~(r <= bound))
    if not bad.size:
        return {"limit": "sweep_end", "distance_m": float(d[-1]), "rate": float(r[-1])}
    i = int(bad[0])
    limit = ("first_distance" if i == 0 else "aliasing" if d[i] >= alias_distance_m
             else "unwrapping")
    return {"limit": limit, "distance_m": float(d[i]), "rate": float(r[i])}


def spots_alias_distance_m(model: TofConfig, d_amb: float) -> float:
    """The plane distance at which the farthest spot the camera sees (the field's corner rays:
    radial distance = d / z of the ray) reaches the unambiguous range ``d_amb``."""
    from tofeval.sim.light import spot_directions

    intr = model.camera.intrinsics()
    dirs = spot_directions(model.light.spots)
    u, v = intr.project(dirs)
    inside = (u >= -0.5) & (u <= intr.width - 0.5) & (v >= -0.5) & (v <= intr.height - 0.5)
    z = dirs[inside, 2] if inside.any() else dirs[:, 2]
    return float(d_amb * np.min(z))


def summarize(sweep, plane, parallax, study: MultipathStudyConfig,
              model: TofConfig | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"scenes": {}}
    for scene, g in sweep.groupby("scene", sort=True):
        f = g[g.system == "flood"]
        s = g[g.system == "spots"]
        block: dict[str, Any] = {}
        if len(f) and len(s):
            mf = f.set_index("distance_m")["clean_mean_abs_m"]
            ms = s.set_index("distance_m")["clean_mean_abs_m"]
            common = [d for d in mf.index if d in ms.index]
            ratio = [float(mf[d] / ms[d]) if ms[d] > 0 else math.nan for d in common]
            block["flood_over_spots_ratio"] = dict(zip([f"{d:g}" for d in common], ratio,
                                                       strict=True))
            block["spots_suffer_less_everywhere"] = bool(all(r > 1 for r in ratio))
        if len(s):
            b = s["clean_mean_abs_m"].to_numpy(float)
            a = s["clean_separated_mean_abs_m"].to_numpy(float)
            block["separation_reduction"] = dict(zip([f"{d:g}" for d in s["distance_m"]],
                                                     [float(x) for x in 1 - a / b], strict=True))
            block["separation_halves_everywhere"] = bool(np.all(a <= 0.5 * b))
            if "noisy_bias_separated_mean_m" in s:
                # with noise: the mean over the spots of the per-spot bias (noise averages out
                # over the spots); a reduction only where that bias is significant (> 3 SE)
                bn = s["noisy_bias_mean_m"].to_numpy(float)
                se = s["noisy_bias_mean_se_m"].to_numpy(float)
                an = s["noisy_bias_separated_mean_m"].to_numpy(float)
                red = np.where(np.abs(bn) > 3 * se, 1 - np.abs(an) / np.abs(bn), np.nan)
                block["noisy_separation_reduction"] = dict(zip(
                    [f"{d:g}" for d in s["distance_m"]], [float(x) for x in red], strict=True))
        out["scenes"][scene] = block
    if len(plane):
        worse = plane["rms_bias_separated_m"] - plane["rms_bias_m"]
        allow = 2.0 * np.hypot(plane["noise_floor_rms_m"], plane["noise_floor_rms_separated_m"])
        out["plane_never_worse_beyond_noise"] = bool(np.all(worse <= allow))
    if len(parallax):
        bound = study.parallax.max_gross_rate
        out["parallax_range_m"] = {
            "dual_frequency": parallax_range_m(parallax, "dual_gross_rate", bound),
            "single_frequency_parallax": parallax_range_m(parallax, "single_parallax_gross_rate",
                                                          bound),
            "gross_rate_bound": bound}
        if model is not None:
            from tofeval.pipeline.unwrap import unambiguous_range_m

            freqs = model.sensor.frequencies_hz
            dual = unambiguous_range_m(freqs)
            single = unambiguous_range_m([freqs[study.parallax.frequency_index]])
            alias = spots_alias_distance_m(model.with_light("spots"), dual)
            # one frequency wraps every c / 2f; parallax picks the wrap, so only the dual pair
            # has an alias distance of its own
            out["parallax_range_limit"] = {
                "dual_frequency": parallax_range_limit(parallax, "dual_gross_rate", bound,
                                                       alias),
                "single_frequency_parallax": parallax_range_limit(
                    parallax, "single_parallax_gross_rate", bound, math.inf),
                "unambiguous_range_m": dual, "single_wrap_m": single, "alias_distance_m": alias}
    return out


# ---- figures and report -----------------------------------------------------------------------


def _spot_image(shape, u, v, values, half_px: int = 2) -> np.ndarray:
    img = np.full(shape, np.nan)
    h, w = shape
    for uu, vv, val in zip(np.rint(u).astype(int), np.rint(v).astype(int), values, strict=True):
        if np.isfinite(val):
            img[max(vv - half_px, 0):min(vv + half_px + 1, h),
                max(uu - half_px, 0):min(uu + half_px + 1, w)] = val
    return img


def make_figures(scene_out, sweep: pd.DataFrame, parallax: pd.DataFrame,
                 study: MultipathStudyConfig) -> dict[str, Any]:
    from metrics.plots import error_map_figure, xy_figure

    figs: dict[str, Any] = {}
    for spec in study.scenes:
        maps = {}
        for r in scene_out:
            if r["scene"] != spec.name or abs(r["distance_m"] - study.map_distance_m) > 1e-9:
                continue
            if r["system"] == "flood":
                maps["flood"] = r["map"]
            else:
                sp = r["spots"]
                maps["spots"] = _spot_image(r["shape"], sp["u"], sp["v"], sp["err"])
                maps["spots, separated"] = _spot_image(r["shape"], sp["u"], sp["v"],
                                                       sp["err_separated"])
        if maps:
            figs[f"map_{spec.name}"] = error_map_figure(
                maps, title=f"multipath range error, {spec.name} at {study.map_distance_m:g} m",
                unit="mm", clip_percentile=99.0)
        g = sweep[sweep.scene == spec.name]
        curves = {}
        grid = np.array(sorted(set(g["distance_m"])))
        for system, h in g.groupby("system", sort=True):
            ser = h.set_index("distance_m")
            curves[f"{system}"] = 1e3 * np.array([float(ser["clean_mean_abs_m"].get(d, np.nan))
                                                  for d in grid])
            if system == "spots":
                curves["spots, separated"] = 1e3 * np.array(
                    [float(ser["clean_separated_mean_abs_m"].get(d, np.nan)) for d in grid])
        if curves:
            figs[f"error_vs_distance_{spec.name}"] = xy_figure(
                grid, curves, xlabel="distance (m)", ylabel="mean |multipath error| (mm)",
                logy=True, title=f"{spec.name}: equal optical power, noise-free")
    if len(parallax):
        d = parallax["distance_m"].to_numpy(float)
        figs["parallax_gross_rate"] = xy_figure(
            d, {"dual frequency": parallax["dual_gross_rate"].to_numpy(float),
                "single frequency + parallax":
                    parallax["single_parallax_gross_rate"].to_numpy(float)},
            xlabel="distance (m)", ylabel="gross-error rate", logy=False,
            title="unwrapping at equal total exposure")
    return figs


def parallax_limit_words(lim: dict[str, Any], info: dict[str, Any], bound: float) -> str:
    """What ends a parallax-study range, in words with the run's figures."""
    where = lim["limit"]
    if where == "sweep_end":
        return (f"at least: the rate is {lim['rate']:.3g} at the sweep's last distance, "
                f"{lim['distance_m']:g} m")
    if where == "aliasing":
        return (f"ended by aliasing: the rate is {lim['rate']:.3g} at {lim['distance_m']:g} m, "
                f"beyond {info['alias_distance_m']:.2f} m where the farthest spots pass the "
                f"unambiguous range {info['unambiguous_range_m']:.2f} m")
    if where == "first_distance":
        return (f"above the bound {bound:g} already at the first distance, "
                f"{lim['distance_m']:g} m (rate {lim['rate']:.3g})")
    return (f"ended by unwrapping errors under noise: the rate is {lim['rate']:.3g} at "
            f"{lim['distance_m']:g} m")


def build_report(config, summary, sweep, plane, parallax, *, module=None):
    from tofeval.report.document import Column, FigureRef, Report, ReportSection, TableRef, Text

    study: MultipathStudyConfig = config.multipath
    m = config.model
    intro = (f"One-bounce multipath (`multipath` effect) of flood and spot illumination at equal "
             f"optical power ({m.light.optical_power_w:g} W), "
             f"{m.light.spots.rows} x {m.light.spots.cols} spots, "
             f"{m.camera.width_px} x {m.camera.height_px} px, albedo {study.reflectivity:g}. "
             "Errors are the pipeline's range errors with multipath minus without, noise-free "
             "unless marked noisy.")
    sec = []
    lines = []
    for scene, block in summary["scenes"].items():
        if "flood_over_spots_ratio" in block:
            r = block["flood_over_spots_ratio"]
            lines.append(f"- **{scene}**: flood / spots mean |multipath error| = "
                         + ", ".join(f"{v:.3g} at {d} m" for d, v in r.items())
                         + (" (spots suffer less at every distance)"
                            if block["spots_suffer_less_everywhere"]
                            else " (spots do NOT suffer less everywhere)"))
        if "separation_reduction" in block:
            red = block["separation_reduction"]
            lines.append(f"- **{scene}**: separation removes "
                         + ", ".join(f"{100 * v:.0f} % at {d} m" for d, v in red.items())
                         + " of the spots' multipath error"
                         + (" (at least half everywhere)" if block["separation_halves_everywhere"]
                            else " (NOT half everywhere)"))
    spots = sweep[sweep.system == "spots"] if "noisy_bias_mean_m" in sweep else sweep.iloc[:0]
    for scene, g in spots.groupby("scene", sort=True):
        lines.append(f"- **{scene}**, with noise ({study.frames} frames): the spots' mean bias "
                     "before -> after separation (+- standard error) "
                     + ", ".join(f"{1e3 * r.noisy_bias_mean_m:.3f} -> "
                                 f"{1e3 * r.noisy_bias_separated_mean_m:.3f} "
                                 f"(+-{1e3 * r.noisy_bias_separated_mean_se_m:.3f}) mm at "
                                 f"{r.distance_m:g} m" for r in g.itertuples()))
    flood = sweep[(sweep.system == "flood")] if "system" in sweep else sweep.iloc[:0]
    neg = flood[flood.get("clean_negative_fraction", 0) > 0.05] if len(flood) else flood
    if len(neg):
        lines.append("- negative multipath bias (much of the indirect light with an extra path "
                     "beyond c / 2f, a phase lag past pi) on more than 5 % of the flood pixels: "
                     + ", ".join(f"{r.scene} at {r.distance_m:g} m "
                                 f"({100 * r.clean_negative_fraction:.0f} %)"
                                 for r in neg.itertuples()))
    clamped = sweep[sweep.get("t_int_clamped", False) == True]  # noqa: E712 (pandas mask)
    if len(clamped):
        lines.append("- automatic exposure clamped (t_min or t_max) for "
                     + ", ".join(f"{r.scene}/{r.system} at {r.distance_m:g} m "
                                 f"({r.integration_time_us:.0f} us)"
                                 for r in clamped.itertuples()))
    if "plane_never_worse_beyond_noise" in summary:
        lines.append("- multipath-free plane: separation "
                     + ("never worse beyond its noise" if summary["plane_never_worse_beyond_noise"]
                        else "WORSE beyond its noise somewhere"))
    if "parallax_range_m" in summary:
        pr = summary["parallax_range_m"]
        lim = summary.get("parallax_range_limit")
        bound = pr["gross_rate_bound"]

        def why(key: str) -> str:
            return f"; {parallax_limit_words(lim[key], lim, bound)}" if lim else ""

        lines.append(f"- gross-error rate <= {bound:g} up to "
                     f"{pr['dual_frequency']:g} m (dual frequency{why('dual_frequency')}) and "
                     f"{pr['single_frequency_parallax']:g} m (one frequency + parallax"
                     f"{why('single_frequency_parallax')})")
    if module is not None:
        sec.append(module_section(module))
    sec.append(ReportSection("Findings", [Text("\n".join(lines))]))
    cols = [Column("scene"), Column("system"), Column("distance_m", "distance (m)", "{:.2f}"),
            Column("clean_mean_abs_m", "mean |err| (mm)", "{:.3f}", 1e3),
            Column("clean_mean_m", "mean err (mm)", "{:.3f}", 1e3),
            Column("clean_p95_abs_m", "p95 |err| (mm)", "{:.3f}", 1e3),
            Column("clean_separated_mean_abs_m", "separated mean |err| (mm)", "{:.3f}", 1e3),
            Column("noisy_bias_mean_m", "noisy mean bias (mm)", "{:.3f}", 1e3),
            Column("noisy_bias_mean_se_m", "+- (mm)", "{:.3f}", 1e3),
            Column("noisy_bias_separated_mean_m", "noisy separated (mm)", "{:.3f}", 1e3),
            Column("noisy_bias_separated_mean_se_m", "+- (mm)", "{:.3f}", 1e3),
            Column("global_ratio_median", "|global|/|direct|", "{:.3g}")]
    cols = [c for c in cols if c.name in sweep.columns]
    blocks = [TableRef("multipath_sweep", cols,
                       "noise-free multipath errors (mean |err| over the valid pixels / spots) "
                       "and, with noise, the mean over the spots of each spot's bias over the "
                       "frames, with its standard error")]
    for spec in study.scenes:
        blocks += [FigureRef(f"map_{spec.name}", f"{spec.name} error maps"),
                   FigureRef(f"error_vs_distance_{spec.name}")]
    sec.append(ReportSection("Flood versus spots", blocks))
    if len(plane):
        sec.append(ReportSection("Multipath-free plane", [TableRef("plane_check", [
            Column("distance_m", "distance (m)", "{:.2f}"),
            Column("rms_bias_m", "rms bias (mm)", "{:.3f}", 1e3),
            Column("rms_bias_separated_m", "rms bias separated (mm)", "{:.3f}", 1e3),
            Column("noise_floor_rms_m", "noise floor of the bias (mm)", "{:.3f}", 1e3),
            Column("noise_std_m", "noise (mm)", "{:.3f}", 1e3),
            Column("noise_std_separated_m", "noise separated (mm)", "{:.3f}", 1e3)])]))
    if len(parallax):
        sec.append(ReportSection("Parallax-assisted unwrapping", [TableRef("parallax", [
            Column("distance_m", "distance (m)", "{:.2f}"),
            Column("integration_time_us", "t_int dual (us)", "{:.0f}"),
            Column("dual_gross_rate", "gross rate dual", "{:.4f}"),
            Column("single_parallax_gross_rate", "gross rate 1 freq + parallax", "{:.4f}"),
            Column("dual_rms_good_m", "rms dual (mm)", "{:.2f}", 1e3),
            Column("single_parallax_rms_good_m", "rms single (mm)", "{:.2f}", 1e3)]),
            FigureRef("parallax_gross_rate")]))
    return Report(title=f"{config.experiment.name}: multipath, flood versus spots", intro=intro,
                  sections=sec)


__all__ = [
    "MultipathExperimentConfig",
    "MultipathStudyConfig",
    "load_multipath_experiment",
    "parallax_task",
    "plane_task",
    "run",
    "run_multipath_study",
    "scene_task",
]

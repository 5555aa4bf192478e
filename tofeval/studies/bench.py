"""The simulated bench shared by the studies: wall frames, calibration frames, per-distance figures.

Task functions here follow the runner's contract ``fn(shared, params, seed) -> result``: pure
functions of a resolved camera model (``shared``), small JSON-able ``params`` and a
``numpy.random.SeedSequence``. A worker process keeps one ``Simulator`` per camera model.

Frames of one distance share their noise-free signal: :func:`repeated_frames` computes the
light (radiometry, phasors) once and draws the noise of each frame from its own generator; it
gives, bit for bit, what ``Simulator.frame`` gives for each generator (a test checks it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofeval.calibration.bench import pooled_table
from tofeval.conditions import Conditions
from tofeval.device import Device
from tofeval.sim.exposure import energy_per_frame_j
from tofeval.sim.forward import Taps
from tofeval.sim.scene import Plane
from tofeval.sim.sensor import expected_taps, taps_to_raw

_SIMULATORS: dict[str, Any] = {}
_EXPOSURES: dict[tuple, Any] = {}


def clear_worker_caches() -> None:
    """Forget this process's simulators and exposures (a task then starts as in a new worker)."""
    _SIMULATORS.clear()
    _EXPOSURES.clear()


def simulator(config):
    """The worker's ``Simulator`` for this camera model (built once per process)."""
    from tofeval.sim.simulate import Simulator

    key = config.model_dump_json()
    sim = _SIMULATORS.get(key)
    if sim is None:
        if len(_SIMULATORS) > 8:
            _SIMULATORS.clear()
            _EXPOSURES.clear()
        sim = _SIMULATORS[key] = Simulator(config)
    return sim


def conditions_params(cond: Conditions) -> dict[str, Any]:
    out = dataclasses.asdict(cond)
    if out.get("time_since_power_on_s") is None:  # not known: as before the field existed
        out.pop("time_since_power_on_s", None)
    return out


def exposure_for(config, cond: Conditions):
    """Automatic exposure of the model for this target geometry (cached per process).

    Returns ``(Exposure, conditions with its integration time)``; the integration time the
    conditions carry only sets the scale of the noise-free evaluation (signal is linear in it).
    The exposure is set once per geometry, as on a bench, so it is evaluated at the drift's
    reference temperature and without the internal delay: evaluated at the condition that
    first asked, its last bit depended on which task a worker ran first, and results.json
    differed between executors.
    """
    from tofeval.sim.simulate import auto_exposure

    sim = simulator(config)
    key = (config.model_dump_json(), cond.scene, cond.distance_m, cond.tilt_x_deg,
           cond.tilt_y_deg, cond.reflectivity, cond.ambient_w_m2)
    ex = _EXPOSURES.get(key)
    if ex is None:
        at = cond.replace(delay_s=0.0, temperature_c=_drift_reference_c(config))
        ex = _EXPOSURES[key] = auto_exposure(sim, at)[0]
    return ex, cond.replace(integration_time_s=ex.integration_time_s)


def repeated_frames(sim, conditions: Conditions, rngs: list[np.random.Generator]):
    """Raw frames ``(n_freq, 4, H, W)`` of one condition, one per generator, and the spot truth.

    The noise-free signal is computed once (with the first generator in the context, as
    ``Simulator.frame`` does); each frame then runs the taps and raw stages of every effect with
    its own generator. Equal to ``[sim.frame(conditions, seed=g).raw for g in rngs]`` when no
    effect draws random numbers before the taps stage (true of every built-in effect).
    """
    run = repeated_signal_frames(sim, conditions, rngs)
    return run.frames, run.spots


@dataclass(frozen=True)
class RepeatedFrames:
    """Frames of one static condition and the noise-free light they share."""

    frames: list[NDArray]
    ctx: Any
    phasors: Any
    spots: Any


def repeated_signal_frames(sim, conditions: Conditions, rngs: list[np.random.Generator], *,
                           scene=None) -> RepeatedFrames:
    """:func:`repeated_frames` of ``scene`` (default: the condition's plane), with the context
    and the noise-free phasors of the shared signal (the multipath study compares them)."""
    ctx, phasors, offset, terms, spots = sim.signal(conditions, rng=rngs[0], scene=scene)
    sensor = sim.config.sensor
    base = expected_taps(phasors, offset, terms, sensor.demodulation_contrast)
    frames = []
    for rng in rngs:
        ctx.rng = rng
        taps = Taps(base.a.copy(), base.b.copy())
        for eff in sim.effects:
            taps = eff.taps(taps, ctx)
        raw = taps_to_raw(taps, sensor)
        for eff in sim.effects:
            raw = eff.raw(raw, ctx)
        frames.append(raw)
    return RepeatedFrames(frames, ctx, phasors, spots)


# ---- calibration frames (paper 3.2) -----------------------------------------------------------


def calibration_frame(shared: dict[str, Any], params: dict[str, Any],
                      seed: np.random.SeedSequence) -> NDArray[np.float32]:
    """One frame of a calibration bench (delay step or incubator temperature), float32 DN.

    ``params["stride_px"]`` (default 1) keeps every stride-th pixel in both directions (a
    pooled table). ``shared["models"][params["model"]]`` is the module as calibrated (the
    diffused spot module for the wobble sweep); the integration time is the model's automatic
    exposure for the target, the same for every step of the sweep (as
    ``tofeval.calibration.bench.simulate_bench``).
    """
    config = shared["models"][params["model"]]
    cond = Conditions(**params["conditions"])
    _, cond = exposure_for(config, cond)
    frames, _ = repeated_frames(simulator(config), cond, [np.random.default_rng(seed)])
    stride = int(params.get("stride_px", 1))
    o = stride // 2
    return np.ascontiguousarray(frames[0][..., o::stride, o::stride], dtype=np.float32)


def subsampled_intrinsics(intrinsics, stride: int):
    """Intrinsics of the pixels ``[stride // 2 :: stride]`` in both directions, same rays.

    Pixel ``u = o + s u'`` (``o = s // 2``): the principal point and focal lengths scale by
    ``1 / s``, so every kept pixel keeps its ray exactly (distortion acts on normalised
    coordinates, which do not change).
    """
    from tofeval.camera import Intrinsics

    o = stride // 2
    w = len(range(o, intrinsics.width, stride))
    h = len(range(o, intrinsics.height, stride))
    return Intrinsics(w, h, intrinsics.fx / stride, intrinsics.fy / stride,
                      (intrinsics.cx - o) / stride, (intrinsics.cy - o) / stride,
                      tuple(intrinsics.distortion))


def _drift_reference_c(model) -> float:
    """The temperature at which the model's drift is zero (its t_ref_c), default 25 degC."""
    return float(model.effects.params.get("temperature_drift", {}).get("t_ref_c", 25.0))


def calibrate(config, ctx) -> tuple[Any, dict[str, Any]]:
    """Paper 3.2 on the simulated bench: frames simulated in parallel, fitted by
    tofeval.calibration.bench.

    Wobble first (the spot module with the diffuser: a flood; 24 delay steps per frequency at
    the calibration plane), then the temperature coefficient (the module's own light in the
    incubator, wobble-corrected). Returns ``(Calibration or None, report dict)``.
    """
    from tofeval.calibration.bench import (
        fit_temperature_from_frames,
        fit_wobble,
        temperature_sweep_conditions,
        wobble_sweep_conditions,
    )
    from tofeval.pipeline.corrections import Calibration

    model = config.model
    cc = config.calibration
    diffused = model.with_light("flood")
    shared = {"models": {"diffused": diffused, "module": model}}
    cal = None
    info: dict[str, Any] = {}
    if cc.wobble.enabled:
        w = cc.wobble
        t_ref = _drift_reference_c(model) if w.temperature_c is None else w.temperature_c
        conds = wobble_sweep_conditions(model.sensor.frequencies_hz, steps=w.steps,
                                        distance_m=w.distance_m, temperature_c=t_ref)
        stride = w.pool_stride_px if w.pixels == "pooled" else 1
        raws = ctx.map("calibration.wobble", calibration_frame,
                       [{"model": "diffused", "conditions": conditions_params(c),
                         "stride_px": stride} for c in conds],
                       shared=shared, json_results=False)
        device = Device.from_config(diffused)
        if stride > 1:
            device = dataclasses.replace(device, intrinsics=subsampled_intrinsics(
                device.intrinsics, stride))
        table, rep = fit_wobble(
            zip(conds, raws, strict=True), device,
            scene_for=lambda c: Plane(c.distance_m, c.tilt_x_deg, c.tilt_y_deg),
            amplitude_threshold_dn=model.pipeline.amplitude_threshold_dn,
            harmonics=w.harmonics, n_nodes=w.n_nodes, method=w.method, steps=len(conds),
            model="global_offset" if w.pixels == "global_offset" else "per_pixel")
        if stride > 1:
            table = pooled_table(table, diffused.camera.intrinsics().shape)
        meta = {"wobble_temperature_c": t_ref, "wobble_distance_m": w.distance_m,
                "wobble_steps": w.steps, "wobble_method": w.method,
                "wobble_pixels": w.pixels, "wobble_pool_stride_px": stride,
                "source": "simulated bench (tofeval run)"}
        cal = Calibration(temperature=None, wobble=table, meta=meta)
        info["wobble"] = rep.as_dict()
    if cc.temperature.enabled:
        tc = cc.temperature
        conds = temperature_sweep_conditions(temperatures_c=tuple(tc.temperatures_c()),
                                             distance_m=tc.distance_m, frames=tc.frames)
        raws = ctx.map("calibration.temperature", calibration_frame,
                       [{"model": "module", "conditions": conditions_params(c)} for c in conds],
                       shared=shared, json_results=False)
        tmodel, rep = fit_temperature_from_frames(
            zip(conds, raws, strict=True), Device.from_config(model),
            scene_for=lambda c: Plane(c.distance_m, c.tilt_x_deg, c.tilt_y_deg),
            calibration=cal, pipeline_config=model.pipeline)
        base = cal or Calibration()
        meta = {**base.meta, "temperature_t_ref_c": tmodel.t_ref_c,
                "temperature_k_stderr_m_per_c": rep.k_stderr_m_per_c}
        cal = Calibration(temperature=tmodel, wobble=base.wobble, meta=meta)
        info["temperature"] = rep.as_dict()
        true_k = model.effects.params.get("temperature_drift", {}).get("k_t_m_per_c")
        if "temperature_drift" in model.effects.enabled:
            from tofeval.effects.temperature import TemperatureParams

            info["temperature"]["model_k_t_m_per_c"] = float(
                true_k if true_k is not None else TemperatureParams().k_t_m_per_c)
    return cal, info


# ---- the wall: one distance, N frames averaged ----------------------------------------------


@dataclass(frozen=True)
class WallShared:
    """What every wall task reads: the camera model per system, the calibration, the analysis."""

    models: dict[str, Any]  # system -> TofConfig
    calibration: Any  # tofeval.pipeline.corrections.Calibration | None
    analysis: Any  # tofeval.runner.experiment.AnalysisConfig


def _match_spots(u: NDArray, v: NDArray, true_u: NDArray, true_v: NDArray,
                 radius_px: float) -> NDArray[np.intp]:
    """Index of the projected spot each detection belongs to (nearest within radius), else -1.

    Two detections of one spot: the nearer keeps it, the other is unmatched.
    """
    from scipy.spatial import cKDTree

    out = np.full(len(u), -1, dtype=np.intp)
    if len(u) == 0 or len(true_u) == 0:
        return out
    tree = cKDTree(np.column_stack([true_u, true_v]))
    dist, idx = tree.query(np.column_stack([u, v]), distance_upper_bound=radius_px)
    ok = np.isfinite(dist)
    order = np.argsort(np.where(ok, dist, np.inf), kind="stable")
    taken = np.zeros(len(true_u), dtype=bool)
    for j in order[: int(ok.sum())]:
        if not taken[idx[j]]:
            taken[idx[j]] = True
            out[j] = idx[j]
    return out


def measure_wall(shared: WallShared, params: dict[str, Any],
                 seed: np.random.SeedSequence) -> dict[str, Any]:
    """The wall at one distance: automatic exposure, N frames, the full pipeline, the figures.

    ``params``: ``system`` (the key of the camera model in ``shared.models``; its light kind
    decides flood or spot processing), ``distance_m``, ``frames``, ``temperature_c``,
    ``reflectivity``, ``ambient_w_m2``. Every frame is processed with the calibration at the
    module temperature.
    A point's error is its measured minus true radial distance along its own ray (the truth is
    the wall's hit along that ray); a point enters the average when valid in at least
    ``analysis.min_valid_fraction`` of the frames, and its error is averaged over its valid
    frames (gross unwrapping errors included: they are counted, never removed).

    Returns a row of figures (SI units, integration time in us): see the keys below.
    """
    from metrics.accuracy import mean_absolute_error, precision, rmse, trueness
    from tofeval.pipeline.frame import process_frame, radial_errors

    config = shared.models[params["system"]]
    system = config.light.kind
    analysis = shared.analysis
    sim = simulator(config)
    device = Device.from_config(config)
    n_frames = int(params["frames"])
    d = float(params["distance_m"])
    ex = config.exposure
    cond0 = Conditions(distance_m=d, temperature_c=float(params["temperature_c"]),
                       reflectivity=float(params["reflectivity"]),
                       ambient_w_m2=float(params["ambient_w_m2"]),
                       integration_time_s=ex.integration_time_max_s)
    exposure, cond = exposure_for(config, cond0)
    rngs = [np.random.default_rng(s) for s in seed.spawn(n_frames)]
    frames, spot_truth = repeated_frames(sim, cond, rngs)
    scene = Plane(d)
    if system == "spots":
        inside = spot_truth.in_image(sim.intrinsics, margin_px=config.pipeline.border_px)
        half_path = 0.5 * spot_truth.path_m[inside]
    else:
        from tofeval.sim.scene import ground_truth

        pts = ground_truth(scene, sim.intrinsics).points.reshape(-1, 3)
        half_path = 0.5 * (np.linalg.norm(pts - np.asarray(device.emitter_offset_m), axis=1)
                           + np.linalg.norm(pts, axis=1))

    errors, amps = [], []
    n_spurious = 0
    if system == "spots":
        true_u, true_v = spot_truth.u[inside], spot_truth.v[inside]
        n_expected = int(inside.sum())
    else:
        n_expected = sim.intrinsics.width * sim.intrinsics.height
    for raw in frames:
        res = process_frame(raw, device, calibration=shared.calibration,
                            temperature_c=cond.temperature_c, config=config.pipeline)
        err = radial_errors(res, device, scene)
        amp = np.asarray(res.amplitude_dn[0], dtype=np.float64)
        if system == "spots":
            who = _match_spots(res.u, res.v, true_u, true_v, analysis.match_radius_px)
            e = np.full(n_expected, np.nan)
            a = np.full(n_expected, np.nan)
            hit = who >= 0
            e[who[hit]] = err[hit]
            a[who[hit]] = np.where(res.valid[hit], amp[hit], np.nan)
            n_spurious += int(np.count_nonzero(~hit & res.valid))
        else:
            e = err.ravel()
            a = np.where(res.valid, amp, np.nan).ravel()
        errors.append(e)
        amps.append(a)
    err_stack = np.stack(errors)  # (n_frames, n_points): NaN where invalid / not detected
    amp_stack = np.stack(amps)
    n_valid = np.isfinite(err_stack).sum(axis=0)
    kept = n_valid >= analysis.min_valid_fraction * n_frames
    with np.errstate(invalid="ignore", divide="ignore"):
        per_point = np.nansum(np.where(np.isfinite(err_stack), err_stack, 0.0), axis=0) / n_valid
    per_point = np.where(kept, per_point, np.nan)
    kept_stack = np.where(kept[None, :], err_stack, np.nan)
    observed = err_stack[np.isfinite(err_stack)]
    gross = np.abs(observed) > analysis.gross_error_m
    amp_kept = np.where(kept[None, :], amp_stack, np.nan)
    n_amp = np.isfinite(amp_kept).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        amp_mean = np.where(n_amp > 0, np.nansum(amp_kept, axis=0) / n_amp, np.nan)
    n_samples = 4 * len(config.sensor.frequencies_hz)
    t = exposure.integration_time_s
    return {
        "system": params["system"],
        "light": system,
        "distance_m": d,
        "mean_error_m": trueness(per_point),
        "std_m": precision(kept_stack, axis=0) if n_frames >= 2 else float("nan"),
        "mean_abs_error_m": mean_absolute_error(per_point),
        "rmse_m": rmse(per_point),
        "rmse_single_frame_m": rmse(observed),
        "median_error_m": float(np.median(per_point[kept])) if kept.any() else float("nan"),
        "amplitude_dn": float(np.median(amp_mean[n_amp > 0])) if (n_amp > 0).any()
        else float("nan"),
        "integration_time_us": t * 1e6,
        "integration_time_max_us": ex.integration_time_max_s * 1e6,
        "t_int_clamped": bool(exposure.clamped),
        "ae_statistic_dn": float(exposure.statistic_dn),
        "energy_per_frame_j": energy_per_frame_j(config.light.optical_power_w, t, n_samples),
        "valid_fraction": float(np.isfinite(err_stack).sum() / max(n_expected * n_frames, 1)),
        "points_expected": n_expected,
        "points_kept": int(kept.sum()),
        "points_per_frame": float(np.isfinite(err_stack).sum() / n_frames),
        "gross_error_fraction": float(gross.mean()) if observed.size else float("nan"),
        "gross_errors": int(gross.sum()),
        "gross_errors_positive": int((observed[gross] > 0).sum()),
        "spurious_per_frame": n_spurious / n_frames,
        "max_half_path_m": float(np.nanmax(half_path)) if half_path.size else float("nan"),
        "frames": n_frames,
        "temperature_c": cond.temperature_c,
    }


__all__ = [
    "RepeatedFrames",
    "WallShared",
    "calibrate",
    "calibration_frame",
    "conditions_params",
    "exposure_for",
    "measure_wall",
    "repeated_frames",
    "repeated_signal_frames",
    "simulator",
]

"""The ``tofeval`` command line: a thin typer app over the library.

Every command turns bad input (``InputError``) into one line on stderr and exit code 2, never a
traceback. Heavy imports happen inside the commands so that ``tofeval --help`` is instant.
"""

from __future__ import annotations

import enum
import math
import sys
from pathlib import Path
from typing import Annotated

import typer

from tofeval import __version__
from tofeval.cli.display import QuietOpt, VerboseOpt, command_display
from tofeval.conditions import Conditions
from tofeval.errors import InputError, NotConverged

app = typer.Typer(
    name="tofeval", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    help="Phase (AMCW) ToF camera model, raw pipeline, calibration, evaluation and fusion "
    "(flood and multi-point spot projection). Units: SI unless a name says otherwise.",
)
calibrate_app = typer.Typer(no_args_is_help=True, help="Calibrate temperature drift or wobble; "
                            "combine calibration files.")
app.add_typer(calibrate_app, name="calibrate")

ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", "-c", help="camera-model TOML (defaults: `tofeval dump-config`)")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="replace existing output files")]


class Light(enum.StrEnum):
    spots = "spots"
    flood = "flood"


class WobbleMethod(enum.StrEnum):
    fourier = "fourier"
    linear = "linear"


class WobbleModel(enum.StrEnum):
    """``calibrate wobble --model``; 'own' is the experiment files' name of 'per_pixel'."""

    per_pixel = "per_pixel"
    own = "own"
    pooled = "pooled"
    global_offset = "global_offset"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tofeval {__version__}")
        raise typer.Exit


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
) -> None:
    """tofeval command line."""


def _load(config: Path | None):
    from tofeval.pipeline.frame import load_model

    return load_model(config)


def _err(msg: str) -> None:
    typer.echo(msg, err=True)


@app.command("dump-config")
def dump_config_cmd(
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="write here instead of stdout")] = None,
    config: ConfigOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Write the full camera-model config (every default spelled out) as TOML."""
    from tofeval.config import dump_config
    from tofeval.effects import REGISTRY
    from tofeval.io import write_text

    # the catalog's names after the effects' parameter tables' comment (the core's config
    # module does not import the catalog)
    marker = "[effects.params.temperature_drift] k_t_m_per_c = 0.004\n"
    text = dump_config(_load(config)).replace(
        marker, marker + "# catalog effects (docs/physics.md section 9), enabled by name in "
        "`enabled`: " + ", ".join(sorted(REGISTRY)) + "\n", 1)
    if out is None:
        typer.echo(text, nl=False)
    else:
        write_text(out, text, overwrite=overwrite)
        _err(f"wrote {out}")


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="raw frame .npz to write")],
    config: ConfigOpt = None,
    light: Annotated[Light | None, typer.Option(help="override light.kind")] = None,
    distance_m: Annotated[float, typer.Option(
        "--distance", help="plane distance, m")] = Conditions.distance_m,
    tilt_x_deg: Annotated[float, typer.Option(
        "--tilt-x", help="plane tilt about x, deg")] = Conditions.tilt_x_deg,
    tilt_y_deg: Annotated[float, typer.Option(
        "--tilt-y", help="plane tilt about y, deg")] = Conditions.tilt_y_deg,
    scene: Annotated[str, typer.Option(
        help="'plane' or a mesh file (.ply/.obj), metres")] = Conditions.scene,
    temperature_c: Annotated[float, typer.Option(
        "--temperature", help="module temperature, degC")] = Conditions.temperature_c,
    reflectivity: Annotated[float, typer.Option(
        help="target albedo (0..1)")] = Conditions.reflectivity,
    ambient_w_m2: Annotated[float, typer.Option(
        "--ambient", help="ambient irradiance, W/m^2")] = Conditions.ambient_w_m2,
    integration_time_us: Annotated[float | None, typer.Option(
        "--integration-time-us", help="exposure per raw sample, us (default: automatic)")] = None,
    seed: Annotated[int | None, typer.Option(help="noise seed (default: config seed)")] = None,
    stage_angle_deg: Annotated[float | None, typer.Option(
        "--stage-angle", help="rotation-stage angle, deg: right-handed about --stage-axis; "
        "with camera_on_stage the camera turns by +angle, with object_on_turntable the scene "
        "turns by +angle in front of the fixed camera (as `tofeval fuse` reads its angles)")]
        = None,
    stage_axis: Annotated[str | None, typer.Option(
        "--stage-axis", help="the stage's axis direction 'x,y,z', a unit vector in the camera "
        "frame at angle 0 (needed with --stage-angle)")] = None,
    stage_centre: Annotated[str | None, typer.Option(
        "--stage-centre", help="a point of the stage's axis 'x,y,z', m, camera frame at angle 0 "
        "(default: 0,0,0 for camera_on_stage; for object_on_turntable the scene's centre: "
        "0,0,DISTANCE for the plane, the middle of the mesh's bounding box)")] = None,
    stage_mode: Annotated[StageMode, typer.Option(
        "--stage-mode", help="who turns: camera_on_stage (pan) | object_on_turntable")]
        = "camera_on_stage",
    pose: Annotated[Path | None, typer.Option(
        "--pose", help="instead of --stage-*: the capture's pose, a 4x4 rigid transform from "
        "this capture's camera frame into the reference (angle 0) frame, as `tofeval fuse` "
        "reports it (.txt: 4 rows of 4 numbers, .npy, .json: a list of 4 rows or "
        "{\"pose\": ...})")] = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Simulate one raw frame (n_freq, 4, H, W) in DN of a plane or a mesh.

    The scene (--scene, --distance, --tilt-*) is given in a reference camera frame; a capture
    from a rotation stage sees it moved: --stage-angle DEG about --stage-axis through
    --stage-centre, right-handed (the right thumb along the axis, the fingers curl the way a
    positive angle turns: counter-clockwise seen from the axis's tip looking back):
    with --stage-mode camera_on_stage the camera turns by +angle, with object_on_turntable the
    scene turns by +angle in front of the fixed camera, exactly as `tofeval fuse` reads its
    angles; or any --pose. Frames simulated at several angles are a stage capture that
    `tofeval fuse` registers and merges (in the reference frame); the frame records its pose.
    """
    from tofeval.config import check_temperature
    from tofeval.io import check_output, save_raw
    from tofeval.sim.simulate import Simulator, auto_exposure

    check_output(out, overwrite=overwrite)  # before any simulation
    stage_pose = _stage_pose(stage_angle_deg, stage_axis, stage_centre,
                             StageMode(stage_mode).value, pose)
    cfg = _load(config)
    if light is not None:
        cfg = cfg.with_light(Light(light).value)
    options = {"--distance": distance_m, "--tilt-x": tilt_x_deg, "--tilt-y": tilt_y_deg,
               "--temperature": temperature_c, "--reflectivity": reflectivity,
               "--ambient": ambient_w_m2, "--integration-time-us": integration_time_us}
    for name, value in options.items():
        if value is not None and not math.isfinite(value):
            raise InputError(name, None, f"{value!r} is not a finite number")
    if distance_m <= 0:
        raise InputError("--distance", None, f"{distance_m!r} m must be positive")
    if integration_time_us is not None and integration_time_us <= 0:
        raise InputError("--integration-time-us", None, f"{integration_time_us!r} must be positive")
    check_temperature(temperature_c, "--temperature", None)
    if seed is not None and seed < 0:
        raise InputError("--seed", None, f"must be >= 0 (got {seed})")
    try:
        cond = Conditions(distance_m=distance_m, tilt_x_deg=tilt_x_deg, tilt_y_deg=tilt_y_deg,
                          temperature_c=temperature_c, reflectivity=reflectivity,
                          ambient_w_m2=ambient_w_m2, scene=scene,
                          integration_time_s=(integration_time_us * 1e-6 if integration_time_us
                                              else Conditions.integration_time_s))
    except InputError as e:  # name the option, not the Conditions field
        fields = {"reflectivity": "--reflectivity", "ambient_w_m2": "--ambient",
                  "temperature_c": "--temperature", "integration_time_s": "--integration-time-us"}
        raise InputError(fields.get(e.field or "", "command line"), None, e.message) from None
    sim = Simulator(cfg, scene_base=Path.cwd())
    posed, stage_meta = None, None
    if stage_pose is not None:
        posed, cond, stage_meta = _posed_scene(sim, cond, stage_pose)
    if integration_time_us is None:
        _, cond = auto_exposure(sim, cond, scene=posed)
    frame = sim.frame(cond, seed=cfg.seed if seed is None else seed, scene=posed)
    meta = {"illumination": cfg.light.kind, "conditions": cond.to_row(),
            "emitter_offset_m": list(map(float, frame.emitter_offset_m))}
    if stage_meta is not None:
        meta["stage"] = stage_meta
    save_raw(out, frame.raw, frequencies_hz=cfg.sensor.frequencies_hz, meta=meta,
             overwrite=overwrite)
    seen = "" if stage_meta is None else (
        f", seen from the stage pose ({stage_meta['mode']} {stage_meta['angle_deg']:g} deg)"
        if "angle_deg" in stage_meta else ", seen from the --pose")
    _err(f"wrote {out}: {cfg.light.kind}, {cond.scene} at {distance_m} m{seen}, "
         f"t_int {cond.integration_time_s * 1e6:.1f} us")


class StageMode(enum.StrEnum):
    """``simulate --stage-mode``: who turns (``fusion.stage``'s modes, as ``fuse --mode``)."""

    camera_on_stage = "camera_on_stage"
    object_on_turntable = "object_on_turntable"


def _triple(text: str, option: str):
    import numpy as np

    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise InputError(option, None, f"{text!r} is not three numbers 'x,y,z'") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(option, None, f"{text!r} is not three finite numbers 'x,y,z'")
    return v


#: how far from 1 the length of --stage-axis may be (a direction typed to 4 digits passes)
AXIS_UNIT_TOLERANCE = 1e-3


def _stage_pose(angle_deg: float | None, axis: str | None, centre: str | None, mode: str,
                pose: Path | None) -> dict | None:
    """The checked stage options of ``simulate``: None (no stage), ``{"pose": T}`` or
    ``{"angle_deg", "axis", "centre" (None: the scene's), "mode"}``."""
    import numpy as np

    stage_given = [name for name, v in (("--stage-angle", angle_deg), ("--stage-axis", axis),
                                        ("--stage-centre", centre)) if v is not None]
    if pose is not None:
        if stage_given:
            raise InputError("--pose", None, f"give the pose once: --pose or "
                             f"{', '.join(stage_given)}, not both")
        return {"pose": _read_pose(pose)}
    if not stage_given:
        return None
    if angle_deg is None or axis is None:
        missing = "--stage-angle" if angle_deg is None else "--stage-axis"
        raise InputError(missing, None, f"is needed with {', '.join(stage_given)}: a stage "
                         "pose is an angle about an axis")
    if not math.isfinite(angle_deg):
        raise InputError("--stage-angle", None, f"{angle_deg!r} is not a finite number")
    a = _triple(axis, "--stage-axis")
    length = float(np.linalg.norm(a))
    if abs(length - 1.0) > AXIS_UNIT_TOLERANCE:
        raise InputError("--stage-axis", None, f"{axis!r} is not a unit vector (length "
                         f"{length:.6g}): give the axis direction with length 1")
    return {"angle_deg": float(angle_deg), "axis": a / length, "mode": mode,
            "centre": None if centre is None else _triple(centre, "--stage-centre")}


def _read_pose(path: Path):
    """A 4x4 rigid transform from .txt, .npy or .json; one line naming the file otherwise."""
    import json

    import numpy as np

    from fusion._checks import as_pose

    if not path.is_file():
        raise InputError(path, "--pose", "file not found")
    suffix = path.suffix.lower()
    try:
        if path.stat().st_size > 1 << 20:
            raise InputError(path, "--pose", "is larger than 1 MiB: not a 4x4 pose")
        if suffix == ".npy":
            m = np.load(path, allow_pickle=False)
        elif suffix == ".json":
            data = json.loads(path.read_text(encoding="utf-8"))
            m = np.asarray(data.get("pose") if isinstance(data, dict) else data, dtype=float)
        elif suffix == ".txt":
            m = np.loadtxt(path, dtype=float, ndmin=2)
        else:
            raise InputError(path, "--pose", "a pose is a .txt, .npy or .json file")
    except InputError:
        raise
    except (OSError, ValueError, TypeError, RecursionError) as e:
        raise InputError(path, "--pose", f"not readable ({type(e).__name__}: "
                         f"{' '.join(str(e).split())[:200]})") from None
    try:
        return as_pose(m, "pose")
    except ValueError as e:
        raise InputError(path, "--pose", str(e)) from None


def _posed_scene(sim, cond, stage: dict):
    """The scene as the staged capture sees it, the conditions to simulate with, and the stage
    record for the frame's metadata. A plane stays a plane (its distance and tilts in the
    capture's frame); a mesh is moved into the capture's frame."""
    import numpy as np

    from fusion.stage import RotationStage
    from tofeval.sim.scene import Plane
    from tofeval.sim.scenes_fusion import scene_in_capture_frame

    scene = sim.scene_for(cond)
    if "pose" in stage:
        t = stage["pose"]
        record: dict = {"pose": t.tolist()}
    else:
        centre = stage["centre"]
        if centre is None:  # a pan turns about the camera, a turntable about the scene
            if stage["mode"] == "camera_on_stage":
                centre = np.zeros(3)
            elif isinstance(scene, Plane):
                centre = np.array([0.0, 0.0, scene.distance_m])
            else:
                centre = np.asarray(scene.mesh.get_axis_aligned_bounding_box().get_center())
        rs = RotationStage(stage["axis"], centre, stage["mode"])
        t = rs.pose(stage["angle_deg"])
        record = {"mode": stage["mode"], "angle_deg": stage["angle_deg"],
                  "axis_direction": rs.axis_direction.tolist(),
                  "axis_point_m": np.asarray(centre, dtype=float).tolist(), "pose": t.tolist()}
    if not isinstance(scene, Plane):
        return scene_in_capture_frame(scene, t), cond, record
    # n . x = d in the reference frame, x = R y + t: (R^T n) . y = d - n . t
    n = t[:3, :3].T @ scene.normal
    d = scene.distance_m - float(scene.normal @ t[:3, 3])
    if d < 0:
        n, d = -n, -d
    if not d > 1e-6:
        raise InputError("--stage-angle" if "angle_deg" in stage else "--pose", None,
                         "puts the camera in the plane: it would see nothing")
    tilt_x = -math.degrees(math.asin(float(np.clip(n[1], -1.0, 1.0))))
    tilt_y = math.degrees(math.atan2(float(n[0]), float(n[2])))
    return None, cond.replace(distance_m=d, tilt_x_deg=tilt_x, tilt_y_deg=tilt_y), record


def _set_capture(camera: Path, frame: Path):
    """``(set, row position)`` of ``frame`` in the measurement set ``camera`` (the set's folder
    or its camera.json), or None when captures.csv does not list the frame. Read once per
    command: the temperature and the scene error both come from this row."""
    from tofeval.sets.format import read_set

    root = camera.parent if camera.name == "camera.json" and not camera.is_dir() else camera
    mset = read_set(root)
    target = frame.resolve()
    for i, file in enumerate(mset.captures["file"]):
        if (root / file).resolve() == target:
            return mset, i
    return None


def _set_temperature(capture) -> float | None:
    """The module temperature that the set's captures.csv gives for the frame's row (its
    ``temperature_c`` column, when the set has one), else None."""
    import csv

    if capture is None:
        return None
    mset, i = capture
    try:
        with (mset.path / "captures.csv").open(encoding="utf-8-sig", newline="") as fh:
            header = [name.strip() for name in next(csv.reader(fh), [])]
    except OSError:
        return None
    if "temperature_c" not in header:  # the column is optional: its default is no measurement
        return None
    row = mset.captures.iloc[i]
    t = float(row["temperature_c"])
    _err(f"module temperature {t:g} degC: {mset.path / 'captures.csv'}, capture "
         f"{row['capture_id']}")
    return t


def _set_scene_error(capture, xyz) -> dict | None:
    """The valid points against the scene the set's captures.csv gives for the frame (a plane
    from its distance and tilts, or its mesh): each point's range minus the range at which its
    own ray (from the camera centre) meets the scene, in m. None when the set does not list the
    frame."""
    import numpy as np

    from tofeval.sim.scene import Mesh, Plane

    if capture is None:
        return None
    mset, i = capture
    row = mset.captures.iloc[i]
    mesh = mset.scene_path(i)
    scene = (Plane(float(row["distance_m"]), float(row["tilt_x_deg"]), float(row["tilt_y_deg"]))
             if mesh is None else Mesh.from_file(mesh))
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rng = np.linalg.norm(pts, axis=1)
    ok = rng > 0
    hits = scene.cast(np.zeros(3), pts[ok] / rng[ok, None])
    err = rng[ok][hits.hit] - hits.t[hits.hit]
    out = {"capture_id": str(row["capture_id"]), "scene": str(row["scene"]),
           "n_points": int(err.size)}
    if err.size:
        out |= {"mean_m": float(np.mean(err)), "median_m": float(np.median(err)),
                "rms_m": float(np.sqrt(np.mean(err**2))),
                "p95_abs_m": float(np.percentile(np.abs(err), 95))}
    return out


def _load_frame(path: Path, cfg, camera: Path | None = None):
    from tofeval.pipeline.frame import load_frame

    if camera is None:
        return load_frame(path, cfg)
    from tofeval.device import Device
    from tofeval.sets.format import read_camera

    return load_frame(path, cfg, device=Device.from_camera_info(read_camera(camera)))


@app.command()
def process(
    frame: Annotated[Path, typer.Argument(help="raw frame .npz (n_freq, 4, H, W) in DN")],
    out: Annotated[Path, typer.Option("--out", "-o", help="point cloud to write (.ply or .pcd)")],
    config: ConfigOpt = None,
    camera: Annotated[Path | None, typer.Option(
        help="the frame's camera: a measurement set (folder) or its camera.json, instead of "
        "--config (intrinsics, frequencies, illumination, emitter offset, full scale)")] = None,
    calibration: Annotated[Path | None, typer.Option(help="calibration file (.npz)")] = None,
    temperature_c: Annotated[float | None, typer.Option(
        "--temperature", help="module temperature, degC (default: the frame's, else its row of "
        "the --camera set's captures.csv, else none)")] = None,
    integration_time_us: Annotated[float | None, typer.Option(
        "--integration-time-us", help="exposure per raw sample, us, for a calibration that "
        "corrects it (default: the frame's, else its row of the --camera set's "
        "captures.csv)")] = None,
    depth_png: Annotated[Path | None, typer.Option(
        help="flood mode: 16-bit z PNG (mm) + Open3D intrinsics JSON beside it")] = None,
    summary: Annotated[Path | None, typer.Option(
        "--json", "--summary", help="JSON summary to write ('-': standard output)")] = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Raw frame -> phase, amplitude, spot selection, corrections, unwrapping -> 3D points."""
    import numpy as np

    from tofeval.config import check_temperature, temperature_problem
    from tofeval.io import (
        depth_image,
        intrinsics_json,
        write_depth_png,
        write_json,
        write_point_cloud,
    )
    from tofeval.pipeline.frame import process_frame, table_gap_points

    # every option is checked before anything is computed or written
    outputs = _process_outputs(out, depth_png, summary, overwrite)
    if temperature_c is not None:
        check_temperature(temperature_c, "--temperature", None)
    if integration_time_us is not None and not (math.isfinite(integration_time_us)
                                                and integration_time_us > 0):
        raise InputError("--integration-time-us", None, f"must be a positive number of us (got "
                         f"{integration_time_us!r})")
    if camera is not None and config is not None:
        raise InputError("--camera", None, "give the camera once: --camera (a set's camera.json) "
                         "or --config (a camera model), not both")
    cfg = _load(config)  # with --camera: the defaults' pipeline options
    raw, meta, dev = _load_frame(frame, cfg, camera)
    if depth_png is not None and dev.illumination != "flood":
        raise InputError("--depth-png", None, f"a depth image needs a flood frame; {frame} is "
                         f"{dev.illumination} (a spot frame has no dense depth)")
    cal = None if calibration is None else _load_calibration(calibration)
    if cal is not None:  # another camera's calibration: refused before anything else
        from tofeval.calibration.file import check_camera

        check_camera(cal, dev.intrinsics, dev.frequencies_hz, source=calibration)
    if temperature_c is None:
        conditions = meta.get("conditions", {})
        temperature_c = conditions.get("temperature_c") if isinstance(conditions, dict) else None
        if temperature_c is not None:
            problem = (temperature_problem(temperature_c) if isinstance(temperature_c, int | float)
                       and not isinstance(temperature_c, bool)
                       else f"{temperature_c!r} is not a number")
            if problem is not None:
                raise InputError(frame, "conditions.temperature_c",
                                 f"{problem} (give --temperature)")
    capture = _set_capture(camera, frame) if camera is not None else None
    if temperature_c is None:
        temperature_c = _set_temperature(capture)
    if cal is not None and cal.temperature is not None and temperature_c is None:
        raise InputError(calibration, "--temperature",
                         f"has a temperature model, and {frame} records no module temperature: "
                         "give it with --temperature DEGC")
    conditions = _frame_conditions(meta, capture, temperature_c, integration_time_us)
    if cal is not None:
        _check_calibration_for(cal, calibration, frame, conditions)
    res = process_frame(raw, dev, calibration=cal, temperature_c=temperature_c,
                        config=cfg.pipeline, conditions=conditions)
    n_gap = table_gap_points(raw, dev, res, cal, cfg.pipeline)
    xyz = res.xyz[res.valid]
    info = {"frame": str(frame), "illumination": dev.illumination,
            "n_points": int(np.size(res.valid)), "n_valid": int(np.count_nonzero(res.valid)),
            "median_radial_m": float(np.nanmedian(np.where(res.valid, res.radial_m, np.nan)))
            if np.any(res.valid) else None,
            "n_invalid_no_wobble_data": n_gap,
            "calibration": None if calibration is None else str(calibration),
            "temperature_c": temperature_c}
    if camera is not None:  # a set's frame: its error against the set's known scene
        info["error_vs_set_scene"] = _set_scene_error(capture, xyz)
    flags = []
    if cal is not None and cal.delays:
        from tofeval.pipeline.delays import correction_summary

        info["conditions"] = conditions
        info["corrections"] = flags = correction_summary(cal.delays, conditions,
                                                         *_valid_points(res))
    # each point's amplitude (DN) at the first frequency, as the pipeline measured it
    amplitude = np.asarray(res.amplitude_dn[0])[res.valid]
    from fusion.quality import grid_normals, normals_facing_origin

    if np.ndim(res.xyz) == 3:  # flood: an organised cloud, normals from its pixel grid
        normals = grid_normals(res.xyz, res.valid)[res.valid]  # NaN at depth steps
    else:  # spots: PCA of nearest neighbours, NaN where a patch is too small or not planar
        normals = normals_facing_origin(xyz)
    info["n_normals"] = int(np.count_nonzero(np.isfinite(normals).all(axis=1)))
    writers = [lambda: write_point_cloud(out, xyz, normals=normals,
                                         attributes={"amplitude": amplitude},
                                         overwrite=overwrite)]
    if depth_png is not None:
        z_png, png_camera = depth_image(res, dev.intrinsics)
        json_camera = intrinsics_json(png_camera)
        if dev.intrinsics.has_distortion:
            json_camera["rectified_from_distortion_opencv"] = list(dev.intrinsics.distortion)
        writers += [lambda: write_depth_png(depth_png, z_png, overwrite=overwrite),
                    lambda: write_json(depth_png.with_suffix(".json"), json_camera,
                                       overwrite=overwrite)]
    if summary is not None:
        writers.append(lambda: write_json(summary, info, overwrite=overwrite))
    _write_all(writers, outputs)
    line = f"wrote {out}: {info['n_valid']} valid points of {info['n_points']} ({dev.illumination})"
    if cal is not None and cal.wobble is not None:
        line += (f"; {n_gap} dropped where the wobble table has no data (thin or empty: "
                 "recalibrate with a sweep covering the period)" if n_gap else
                 "; none dropped for missing wobble data")
    for f in flags:
        if f["fraction_outside"] > 0:
            rng = f["fitted_range"]
            line += (f"; correction {f['name']}: {100 * f['fraction_outside']:.3g}% of the points "
                     + (f"outside its fitted range {rng[0]:.4g} .. {rng[1]:.4g} (extrapolated "
                        "along its tangent)" if rng else "at pixels it was not fitted on (left "
                        "uncorrected)"))
    _err(line)


def _frame_conditions(meta: dict, capture, temperature_c, integration_time_us) -> dict:
    """The frame's conditions a calibration's fitted delays may read: the --camera set's
    captures.csv row, then the frame's own record over it, then the options over both."""
    from tofeval.fit.points import frame_conditions

    out: dict = {}
    if capture is not None:
        mset, i = capture
        out.update(frame_conditions(mset.captures.iloc[i]))
    recorded = meta.get("conditions", {})
    if isinstance(recorded, dict):
        for k, v in recorded.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                out[str(k)] = float(v)
    if temperature_c is not None:
        out["temperature_c"] = float(temperature_c)
    if integration_time_us is not None:
        out["integration_time_us"] = float(integration_time_us)
    return out


#: the option that gives each condition a calibration may read
_CONDITION_OPTIONS = {"temperature_c": "--temperature", "integration_time_us":
                      "--integration-time-us"}


def _check_calibration_for(cal, path: Path, frame: Path, conditions: dict) -> None:
    """Refuse a calibration that needs a condition the frame lacks (one line naming the file
    and the field)."""
    from tofeval.pipeline.delays import needed_conditions

    for name, effect in needed_conditions(cal.delays).items():
        if name not in conditions:
            option = _CONDITION_OPTIONS.get(name)
            how = (f"give it with {option}" if option else "") + \
                (" or " if option else "give ") + "--camera SET (its captures.csv row)"
            raise InputError(path, name, f"corrects {effect} as a function of {name}, and "
                             f"{frame} records none: {how}")


def _valid_points(res):
    """``(amplitude (n_freq, N), rows, cols)`` of a result's valid points."""
    import numpy as np

    valid = np.asarray(res.valid)
    amp = np.asarray(res.amplitude_dn, dtype=np.float64)
    if hasattr(res, "row"):  # spots
        return amp[:, valid], np.asarray(res.row)[valid], np.asarray(res.col)[valid]
    rows, cols = np.nonzero(valid)
    return amp[:, rows, cols], rows, cols


def _process_outputs(out: Path, depth_png: Path | None, summary: Path | None,
                     overwrite: bool) -> list[Path]:
    """The files ``process`` writes, refused before any work: a wrong suffix, an existing file
    without --overwrite, a folder, a path given twice."""
    from tofeval.io import check_output

    if out.suffix.lower() not in (".ply", ".pcd"):
        raise InputError("--out", str(out), "a point cloud is written as .ply or .pcd")
    named = {"--out": out}
    if depth_png is not None:
        if depth_png.suffix.lower() != ".png":
            raise InputError("--depth-png", str(depth_png), "must end in .png (16-bit depth)")
        named["--depth-png"] = depth_png
        named["--depth-png's intrinsics"] = depth_png.with_suffix(".json")
    if summary is not None:
        named["--json"] = summary
    seen: dict[Path, str] = {}
    for option, path in named.items():
        check_output(path, overwrite=overwrite)
        if str(path) == "-":
            continue
        key = path.resolve()
        if key in seen:
            raise InputError(option, str(path), f"is the {seen[key]} file too")
        seen[key] = option
    return list(named.values())


def _write_all(writers, outputs: list[Path]) -> None:
    """Run the writers; if one fails, remove the files this call created, so that no partial
    result is left (a replaced file, with --overwrite, is gone either way)."""
    existed = {p for p in outputs if p.exists()}
    try:
        for write in writers:
            write()
    except BaseException:
        for p in outputs:
            if p not in existed:
                p.unlink(missing_ok=True)
        raise


def _load_calibration(path: Path):
    """``load_calibration``, with a plain message when the file is a raw frame."""
    import zipfile

    from tofeval.calibration.file import load_calibration

    try:
        return load_calibration(path)
    except InputError as e:
        if e.field != "format":
            raise
        try:
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
        except (OSError, zipfile.BadZipFile):
            raise e from None
        if "raw.npy" in names:
            raise InputError(path, None, "is a raw frame (n_freq, 4, H, W), not a calibration "
                             "file: give the frame as the FRAME argument, and as --calibration "
                             "a file of `tofeval calibrate wobble` or `calibrate "
                             "temperature`") from None
        raise


def _set_frames(ms):
    from tofeval.conditions import Conditions
    from tofeval.progress import track

    for row, raw in track(ms.iter_frames(), "reading the set's frames", total=len(ms)):
        yield Conditions.from_row(row), raw


def _set_scene_for(ms):
    from tofeval.sim.scene import Mesh, Plane

    cache = {}

    def scene_for(cond):
        if cond.scene == "plane":
            return Plane(cond.distance_m, cond.tilt_x_deg, cond.tilt_y_deg)
        if cond.scene not in cache:
            cache[cond.scene] = Mesh.from_file(ms.path / cond.scene)
        return cache[cond.scene]

    return scene_for


#: delay steps of the simulated wobble bench (``calibrate_wobble_simulated``'s default, the
#: paper's 24)
_BENCH_WOBBLE_STEPS = 24


@calibrate_app.command("wobble")
def calibrate_wobble(
    set_path: Annotated[Path | None, typer.Argument(
        metavar="[SET]",
        help="measurement set of a delay sweep; none: the simulated bench")] = None,
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="calibration file to write (.npz)")] = Path("calibration.npz"),
    config: ConfigOpt = None,
    harmonics: Annotated[int, typer.Option(help="Fourier order of the per-pixel fit")] = 8,
    method: Annotated[WobbleMethod, typer.Option(
        help="fourier series or linear interpolation between nodes (the paper's eq. "
        "10)")] = WobbleMethod.fourier,
    model: Annotated[WobbleModel, typer.Option(
        help="per_pixel (or own: a table per pixel, the paper) | pooled (the median of those "
             "tables, one table for every pixel) | global_offset (one table per frequency + a "
             "phase offset per pixel: averages the sweep's noise over the "
             "array)")] = WobbleModel.per_pixel,
    overwrite: OverwriteOpt = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Wobble tables from a 24-step internal-delay sweep at 100 cm (paper 3.2)."""
    from tofeval.calibration.bench import (
        WOBBLE_MODEL_ALIASES,
        WOBBLE_MODELS,
        calibrate_wobble_simulated,
        fit_wobble,
    )
    from tofeval.calibration.file import save_calibration
    from tofeval.device import Device
    from tofeval.io import check_output
    from tofeval.pipeline.corrections import Calibration
    from tofeval.pipeline.delays import CameraIdentity

    method = WobbleMethod(method).value
    model = WOBBLE_MODEL_ALIASES.get(WobbleModel(model).value, WobbleModel(model).value)
    if model not in WOBBLE_MODELS:  # an enum member the library does not know: a defect here
        raise InputError("--model", None, f"{model!r} is not {' | '.join(WOBBLE_MODELS)}")
    if harmonics < 1:
        raise InputError("--harmonics", None, f"must be >= 1 (got {harmonics}): the Fourier "
                         "order of the fit, a series of 2 h + 1 terms")
    if set_path is None and 2 * harmonics + 1 > _BENCH_WOBBLE_STEPS:
        raise InputError("--harmonics", None, f"must be <= {(_BENCH_WOBBLE_STEPS - 1) // 2} on "
                         f"the simulated bench (got {harmonics}): a fit of order h has 2 h + 1 "
                         f"terms and the bench measures {_BENCH_WOBBLE_STEPS} delay steps")
    check_output(out, overwrite=overwrite)
    cfg = _load(config)
    with command_display(quiet=quiet, verbose=verbose):
        if set_path is None:
            cal, rep = calibrate_wobble_simulated(cfg, harmonics=harmonics, method=method,
                                                  model=model, held_out=True)
        else:
            from tofeval.sets.format import read_set

            ms = read_set(set_path)
            dev = Device.from_camera_info(ms.camera)
            temps = sorted(set(ms.captures["temperature_c"]))
            table, rep = fit_wobble(_set_frames(ms), dev, scene_for=_set_scene_for(ms),
                                    amplitude_threshold_dn=cfg.pipeline.amplitude_threshold_dn,
                                    harmonics=harmonics, method=method, model=model,
                                    source=str(set_path), held_out=True)
            cal = Calibration(wobble=table, meta={"source": str(set_path),
                                                  "wobble_method": method, "wobble_model": model,
                                                  "wobble_temperature_c": float(temps[0])},
                              camera=CameraIdentity.of(dev.intrinsics, dev.frequencies_hz))
    save_calibration(out, cal, overwrite=overwrite)
    held = rep.held_out_rms_m or (None,) * len(rep.frequencies_hz)
    noise = rep.noise_floor_m or (None,) * len(rep.frequencies_hz)
    for f, b, a, cov, ho, nf in zip(rep.frequencies_hz, rep.peak_to_peak_before_m,
                                    rep.peak_to_peak_after_m, rep.coverage_fraction, held, noise,
                                    strict=True):
        line = (f"{f / 1e6:.1f} MHz: wobble peak-to-peak {b * 1e3:.2f} mm -> {a * 1e3:.2f} mm "
                f"(in-sample); held-out rms ")
        line += "n/a" if ho is None else f"{ho * 1e3:.2f} mm"
        line += "; noise floor " + ("n/a (no repeats)" if nf is None else f"{nf * 1e3:.2f} mm")
        _err(line + f"; phase period covered {cov:.0%} (median pixel)")
    if rep.held_out_split and any(h is not None for h in held):
        _err(f"held-out: {rep.held_out_split} (compare models by it, not by the in-sample "
             "peak-to-peak)")
    elif rep.held_out_split:
        _err(f"held-out: {rep.held_out_split}: not computed for this sweep, so compare models "
             "by the in-sample peak-to-peak only with care (it rewards overfitting)")
    if rep.thin_pixels:
        _err(f"thin tables: {rep.thin_pixels} pixels (part of the period without data: those "
             f"phases give invalid points), at {rep.where_thin()}")
    _err(f"thin tables: {rep.thin_pixels} pixels; without a table: {rep.empty_pixels} pixels "
         f"(no signal above the amplitude threshold in any frame); wrote {out}")


@calibrate_app.command("temperature")
def calibrate_temperature(
    set_path: Annotated[Path | None, typer.Argument(
        metavar="[SET]",
        help="measurement set of an incubator sweep; none: the simulated bench")] = None,
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="calibration file to write (.npz)")] = Path("calibration.npz"),
    config: ConfigOpt = None,
    calibration: Annotated[Path | None, typer.Option(
        help="existing calibration (its wobble tables correct the sweep; kept in the "
             "output)")] = None,
    overwrite: OverwriteOpt = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Temperature coefficient k_T from an incubator sweep 10..70 degC (paper 3.2)."""
    from tofeval.calibration.bench import (
        calibrate_temperature_simulated,
        fit_temperature_from_frames,
    )
    from tofeval.calibration.file import save_calibration
    from tofeval.device import Device
    from tofeval.io import check_output
    from tofeval.pipeline.corrections import Calibration
    from tofeval.pipeline.delays import CameraIdentity

    check_output(out, overwrite=overwrite)
    cfg = _load(config)
    base = None if calibration is None else _load_calibration(calibration)
    with command_display(quiet=quiet, verbose=verbose):
        if set_path is None:
            cal, rep = calibrate_temperature_simulated(cfg, calibration=base, absorb_offset=True)
        else:
            from tofeval.sets.format import read_set

            ms = read_set(set_path)
            dev = Device.from_camera_info(ms.camera)
            model, rep = fit_temperature_from_frames(
                _set_frames(ms), dev, scene_for=_set_scene_for(ms), calibration=base,
                pipeline_config=cfg.pipeline, absorb_offset=True)
            b = base or Calibration()
            if any(d.name == "temperature_drift" for d in b.delays):
                raise InputError(calibration, "corrections.temperature_drift", "corrects the "
                                 "temperature drift already (a fitted correction): calibrate "
                                 "with a calibration without it")
            cal = Calibration(temperature=model, wobble=b.wobble,
                              meta={**b.meta, "temperature_source": str(set_path)},
                              delays=b.delays, wobble_sigma_rad=b.wobble_sigma_rad,
                              camera=b.camera or CameraIdentity.of(dev.intrinsics,
                                                                   dev.frequencies_hz))
    if rep.offset_absorbed and cal.temperature is not None:  # (a merge must know it)
        import dataclasses

        cal = dataclasses.replace(cal, temperature=dataclasses.replace(cal.temperature,
                                                                       absorbs_offset=True))
    save_calibration(out, cal, overwrite=overwrite)
    _err(f"k_T = {rep.k_t_m_per_c * 1e3:.4f} +- {rep.k_stderr_m_per_c * 1e3:.4f} mm/degC "
         f"(T_ref {rep.t_ref_c:.1f} degC); drift over the sweep: rms "
         f"{rep.drift_rms_before_m * 1e3:.3f} mm before, residual {rep.residual_rms_m * 1e3:.3f} "
         f"mm after; wrote {out}")
    if cal.wobble is None and rep.offset_absorbed:
        _err(f"warning: no wobble table (--calibration): T_ref is where the fitted error is zero, "
             f"so {out} removes the drift and the sweep's constant offset "
             f"({rep.offset_at_mean_m * 1e3:+.2f} mm at {rep.mean_temperature_c:.1f} degC, "
             f"measured at the sweep's distance) but not the wobble (periodic in distance)")
    elif cal.wobble is None:
        _err(f"warning: no wobble table (--calibration): {out} corrects the drift "
             f"k_T (T - T_ref) only, not the sweep's offset of "
             f"{rep.offset_at_t_ref_m * 1e3:+.2f} mm at T_ref nor the wobble")


@calibrate_app.command("merge")
def calibrate_merge(
    first: Annotated[Path, typer.Argument(help="calibration file (.npz)")],
    second: Annotated[Path, typer.Argument(help="calibration file (.npz) of the same camera")],
    out: Annotated[Path, typer.Option("--out", "-o", help="calibration file to write (.npz)")],
    overwrite: OverwriteOpt = False,
) -> None:
    """Combine two calibrations of one camera into one file (refused if both correct one error).

    Calibrate's and compare's calibrations join without losing either; two that correct the
    same error (or were made for different cameras) are refused, naming it and both files."""
    from tofeval.calibration.file import merge_calibrations, save_calibration
    from tofeval.io import check_output

    check_output(out, overwrite=overwrite)
    a, b = _load_calibration(first), _load_calibration(second)
    merged = merge_calibrations(a, b, names=(str(first), str(second)))
    save_calibration(out, merged, overwrite=overwrite)
    parts = [f"{name} ({first if name in a.covered() else second})"
             for name in merged.covered()]
    _err(f"wrote {out}: {', '.join(parts)}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="results root folder")] = Path("results"),
    config: ConfigOpt = None,
    distance_m: Annotated[float, typer.Option("--distance", help="wall distance, m")] = 1.0,
    frames: Annotated[int, typer.Option(help="frames per module")] = 5,
) -> None:
    """Main job on built-in defaults: a wall with flood and with spots, point clouds + summary."""
    import datetime as dt
    import shutil

    from tofeval.io import (
        new_partial_folder,
        rename_into_place,
        write_json,
        write_point_cloud,
        write_text,
    )
    from tofeval.studies.demo import run_demo, summary_text

    if not (math.isfinite(distance_m) and distance_m > 0):
        raise InputError("--distance", None, f"must be a positive number of metres (got "
                         f"{distance_m!r})")
    if frames < 1:
        raise InputError("--frames", None, f"must be >= 1 (got {frames})")
    cfg = _load(config)
    summary, clouds = run_demo(cfg, distance_m=distance_m, frames=frames, seed=cfg.seed)
    root = out / "demo"
    root.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    tmp = new_partial_folder(root, ".partial-")
    try:
        for kind, xyz in clouds.items():
            write_point_cloud(tmp / f"{kind}.ply", xyz)
        write_json(tmp / "summary.json", summary)
        text = summary_text(summary)
        write_text(tmp / "summary.txt", text)
        final = rename_into_place(tmp, root, stamp)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    typer.echo(text, nl=False)
    _err(f"wrote {final}")


# Command groups that live in their own modules; each defines ``register(app)`` and keeps its
# heavy imports inside the commands.
_COMMAND_MODULES: tuple[str, ...] = ("tofeval.cli.run", "tofeval.cli.compare", "tofeval.cli.fuse",
                                     "tofeval.cli.importer")


def _register_commands() -> None:
    import importlib

    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(app)


_register_commands()


def main() -> None:
    """Console entry point: one-line errors; exit 0 success, 2 bad input (an output another
    tofeval process is writing included), 3 ran but did not converge or could not finish (a
    lost Dask scheduler: ``RunInterrupted``), 130 interrupted (Ctrl-C)."""
    try:
        rc = app(standalone_mode=False)
        # click >= 8.2 with standalone_mode=False returns the exit code of an Abort (Ctrl-C:
        # 130) or Exit instead of raising it: pass it on (a Ctrl-C must not exit 0)
        if isinstance(rc, int) and rc != 0:
            if rc == 130:
                _err("tofeval: interrupted")
            sys.exit(rc)
    except NotConverged as e:
        _err(f"tofeval: error: {e}")
        sys.exit(3)
    except InputError as e:
        _err(f"tofeval: error: {e}")
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        _err("tofeval: aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        _err("tofeval: interrupted")
        sys.exit(130)
    except Exception as e:
        # click's usage errors (typer vendors click: duck-type them): one line, like bad input
        if callable(getattr(e, "format_message", None)) and \
                isinstance(getattr(e, "exit_code", None), int):
            ctx = getattr(e, "ctx", None)
            where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            msg = " ".join(e.format_message().replace("Value error, ", "").split())
            _err(f"tofeval: error: {msg}{where}")
            sys.exit(e.exit_code)
        raise


if __name__ == "__main__":
    main()

"""``tofeval fuse CAPTURES ANGLES --out fused.ply``: register and merge rotation-stage captures.

Inputs
------
CAPTURES
    A folder of captures, one file each, taken in file-name order: point clouds (``.ply``,
    ``.pcd``; camera frame, m) or raw frames (``.npz`` from ``tofeval simulate``, processed by the
    spot or flood pipeline with ``--config`` / ``--calibration``). One kind per folder.
ANGLES
    The nominal (encoder) stage angle of every capture, in degrees:

    - CSV with a header: column ``angle_deg``, optionally ``file`` (a capture's file name; then
      every capture must be listed once, in any order);
    - JSON: ``{"angles_deg": [...]}`` or ``{"captures": [{"file": ..., "angle_deg": ...}]}``, with
      an optional axis prior: ``"axis_direction"`` (3-vector, camera frame of capture 0),
      ``"axis_point_m"`` (3-vector, m) and ``"mode"`` (``"camera_on_stage"`` or
      ``"object_on_turntable"``) and ``"angle_sigma_deg"`` (the encoder's error). The
      command-line options override them.

    Angles are right-handed about the axis direction: the camera (pan) or the object
    (turntable) turns by +angle.

Registration (:func:`fusion.auto.register_auto`): correspondences suited to the data
(``--correspondences auto``: ray-based for ToF captures in camera frames, nearest-point for scans
in any other frame); without an axis, its direction, sense and point come from a global
registration of neighbouring views (FPFH + RANSAC / FGR); a given axis is a prior within
``--axis-tolerance-deg``. Views that break the stage model are freed (their own pose) or named
as failed and left out of the cloud; the report's ``"views"`` says which, and why.

Outputs: the fused cloud (PLY, reference frame = capture 0's camera frame) and a JSON report
beside it (``<out>.json``, or ``--json``; ``--report`` is its former name):
fitted angles and corrections, the fitted axis,
convergence figures, point counts, density (nearest-neighbour spacing) and accuracy (RMS distance
to the local surface of the other captures / of the fused cloud's other points, no ground truth
needed) of one capture and of the fused cloud, each explained in ``"figures_explained"``, and the
``"angle_check"``: a fitted angle correction beyond 5 sigma of the encoder's error
(``--angle-sigma-deg``) prints a warning naming the captures and the likely cause (radians,
wrong order); ``--picture`` adds a PNG of the first capture beside the fused cloud.

Refusals (one line, exit 2): captures and angles of different counts, a capture with no finite
point, an unreadable or truncated file (a PLY whose body lacks vertices its header declares). A
registration that does not converge prints a warning with its figures, writes its JSON report
(``"converged": false``, the ``"hint"``) but no cloud, and exits 3, unless
``--allow-unconverged`` (then the cloud is written too). Views that cannot be registered (the
report's ``"failed_views"``) likewise: the report (``"partial": true``, ``"cloud_written":
false``) and exit 3, unless ``--allow-partial`` (then the other views' cloud is written).

Extras: ``--truth MESH`` scores the fused cloud against a true mesh in the reference frame
(report ``"truth"``: unsigned distance median, RMS, 95th percentile, the fraction within
``--truth-tolerance-mm``, signed figures for a closed mesh); ``--mesh poisson|ball_pivoting``
writes a surface mesh of the fused cloud (``--mesh-out``, default ``<out stem>.mesh.ply``).
Captures to try all this on: ``tofeval simulate --stage-angle DEG --stage-axis X,Y,Z
[--stage-centre X,Y,Z] --stage-mode MODE`` (the same sign convention) or ``--pose FILE``.
"""

from __future__ import annotations

import csv
import enum
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from tofeval.cli.display import QuietOpt, VerboseOpt, command_display
from tofeval.errors import InputError, NotConverged
from tofeval.progress import current, log, track

CLOUD_SUFFIXES = (".ply", ".pcd")
RAW_SUFFIXES = (".npz",)
MODES = ("camera_on_stage", "object_on_turntable")
# the encoder error of experiments/fusion_rotation.toml (a typical motorised stage's 0.2 deg)
DEFAULT_ANGLE_SIGMA_DEG = 0.2
# neighbours of a local plane in the accuracy figures: 1/k of the neighbours' noise variance
# enters the figure (+3 % in RMS), and the neighbourhood stays a few spot spacings wide
SURFACE_K = 16
BACKENDS = {"stage": "stage_constrained", "open3d": "open3d_multiway"}


class Backend(enum.StrEnum):
    """``fuse --backend``: the command-line names of :data:`BACKENDS`."""

    stage = "stage"
    open3d = "open3d"


class Correspondences(enum.StrEnum):
    """``fuse --correspondences``: how the stage back-end picks its anchors."""

    auto = "auto"
    ray = "ray"
    nearest = "nearest"


class Normals(enum.StrEnum):
    """``fuse --normals``: where the stage back-end's normals come from."""

    capture = "capture"
    fused = "fused"


class Mode(enum.StrEnum):
    camera_on_stage = "camera_on_stage"
    object_on_turntable = "object_on_turntable"


class MeshMethod(enum.StrEnum):
    """``fuse --mesh``: Open3D's surface reconstructions (``fuse_outputs.MESH_METHODS``)."""

    poisson = "poisson"
    ball_pivoting = "ball_pivoting"


def _vector(text: str | None, source: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        v = np.array([float(x) for x in str(text).replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise InputError(source, None, f"{text!r} is not three numbers") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(source, None, f"{text!r} is not three finite numbers")
    return v


def capture_files(folder: Path) -> list[Path]:
    """The capture files of a folder, in name order; one kind (clouds or raw frames)."""
    if not folder.is_dir():
        raise InputError(folder, None, "is not a folder of captures")
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES + RAW_SUFFIXES)
    if not files:
        raise InputError(folder, None, "holds no .ply, .pcd or .npz capture")
    kinds = {p.suffix.lower() in RAW_SUFFIXES for p in files}
    if len(kinds) > 1:
        raise InputError(folder, None, "mixes point clouds and raw frames: use one kind")
    return files


def read_angles(path: Path, files: list[Path]) -> tuple[np.ndarray, dict[str, Any]]:
    """Nominal angles in capture order and the JSON axis prior (empty for CSV)."""
    if not path.is_file():
        raise InputError(path, None, "file not found")
    names = [p.name for p in files]
    prior: dict[str, Any] = {}
    entries: list[tuple[str | None, Any]]
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as e:  # ValueError: bad JSON or UTF-8
            raise InputError(path, None, f"not readable JSON ({type(e).__name__}: "
                             f"{' '.join(str(e).split())[:200]})") from None
        if isinstance(data, list):
            data = {"angles_deg": data}
        if not isinstance(data, dict):
            raise InputError(path, None, "must be a JSON object or a list of angles")
        if "captures" in data:
            caps = data["captures"]
            if not isinstance(caps, list) or not all(isinstance(c, dict) for c in caps):
                raise InputError(path, "captures", "must be a list of {file, angle_deg}")
            entries = [(c.get("file"), c.get("angle_deg")) for c in caps]
        elif "angles_deg" in data:
            if not isinstance(data["angles_deg"], list):
                raise InputError(path, "angles_deg", "must be a list of numbers")
            entries = [(None, a) for a in data["angles_deg"]]
        else:
            raise InputError(path, None, "needs 'angles_deg' or 'captures'")
        prior = {k: data[k] for k in ("axis_direction", "axis_point_m", "mode", "angle_sigma_deg")
                 if k in data}
    else:
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                rows = []
                for row in csv.DictReader(fh):  # read no further than one row too many
                    rows.append(row)
                    if len(rows) > len(files):
                        raise InputError(path, "angle_deg", f"more than {len(files)} rows for "
                                         f"{len(files)} captures in the folder: give one angle "
                                         "per capture")
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise InputError(path, None, f"not readable CSV ({e})") from None
        if not rows or "angle_deg" not in rows[0]:
            raise InputError(path, "angle_deg", "missing column (CSV with a header row)")
        entries = [(r.get("file"), r["angle_deg"]) for r in rows]
    try:
        angles = np.array([float(a) for _, a in entries], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, "angle_deg", "every angle must be a number") from None
    if not np.isfinite(angles).all():
        raise InputError(path, "angle_deg", "every angle must be finite")
    if len(angles) != len(files):
        raise InputError(path, "angle_deg", f"{len(angles)} angles for {len(files)} captures "
                         f"in the folder: give one angle per capture")
    keyed = [f for f, _ in entries]
    if any(f not in (None, "") for f in keyed):
        if sorted(map(str, keyed)) != sorted(names):
            missing = sorted(set(names) - set(map(str, keyed)))
            extra = sorted(set(map(str, keyed)) - set(names))
            raise InputError(path, "file", f"must list every capture once (missing {missing[:3]}, "
                             f"unknown {extra[:3]})")
        by_name = dict(zip(map(str, keyed), angles, strict=True))
        angles = np.array([by_name[n] for n in names])
    return angles, prior


def load_captures(files: list[Path], *, config: Path | None, calibration: Path | None,
                  temperature_c: float | None) -> list[np.ndarray]:
    """Each capture's finite points in its camera frame; an empty or all-NaN capture is refused."""
    clouds = []
    if files[0].suffix.lower() in RAW_SUFFIXES:
        from tofeval.calibration.file import load_calibration
        from tofeval.pipeline.frame import load_frame, load_model, process_frame

        cfg = load_model(config)
        cal = None if calibration is None else load_calibration(calibration)
        for f in track(files, "processing raw captures"):
            raw, meta, dev = load_frame(f, cfg)
            t = temperature_c if temperature_c is not None else \
                meta.get("conditions", {}).get("temperature_c")
            res = process_frame(raw, dev, calibration=cal, temperature_c=t, config=cfg.pipeline)
            clouds.append(np.asarray(res.xyz[res.valid], dtype=np.float64).reshape(-1, 3))
    else:
        from fusion.io import CloudFileError, read_points

        for f in track(files, "reading captures"):
            try:  # a truncated or malformed file is refused, never read as zeros
                pts = read_points(f, allow_empty=True)
            except CloudFileError as e:
                raise InputError(f, "points", e.reason) from None
            clouds.append(pts.reshape(-1, 3))
    out = []
    for f, pts in zip(files, clouds, strict=True):
        finite = pts[np.isfinite(pts).all(axis=1)]
        if finite.shape[0] == 0:
            raise InputError(f, "points", f"no finite point ({pts.shape[0]} rows): an empty or "
                             "all-NaN capture cannot be registered")
        if finite.shape[0] < 3:  # a rigid pose needs three points that are not on one line
            raise InputError(f, "points", f"{finite.shape[0]} finite point(s): a capture needs "
                             "at least 3 to be registered")
        out.append(finite)
    return out


def fuse_command(
    captures: Annotated[Path, typer.Argument(
        help="folder of captures (.ply/.pcd clouds in m, or raw .npz frames)")],
    angles: Annotated[Path, typer.Argument(
        help="stage angles in deg: CSV (angle_deg[, file]) or JSON")],
    out: Annotated[Path, typer.Option("--out", "-o", help="fused point cloud to write (.ply)")],
    backend: Annotated[Backend, typer.Option(
        help="stage (stage-constrained) | open3d (multiway ICP)")] = Backend.stage,
    mode: Annotated[Mode | None, typer.Option(
        help="camera_on_stage (pan) | object_on_turntable (default: JSON, else "
             "camera_on_stage)")] = None,
    axis: Annotated[str | None, typer.Option(
        help="axis direction prior 'x,y,z' in capture 0's frame; angles turn right-handed "
             "about it (default: found from the data, with its sense)")] = None,
    axis_point: Annotated[str | None, typer.Option(
        "--axis-point", help="a point of the axis prior 'x,y,z' in m (default: 0,0,0 for "
             "camera_on_stage, capture 0's centroid for object_on_turntable)")] = None,
    axis_tolerance_deg: Annotated[float, typer.Option(
        "--axis-tolerance-deg", help="how far (deg) the fitted axis may lie from the --axis "
        "prior before the data's own axis is used instead")] = 5.0,
    correspondences: Annotated[Correspondences, typer.Option(
        help="auto (ray for ToF captures in camera frames, else nearest) | ray | nearest")]
        = "auto",
    normals: Annotated[Normals, typer.Option(
        help="stage back-end: normals from each capture's own points (capture) or re-fitted "
        "from all captures at the current poses (fused: small curved objects seen by sparse "
        "spots at low noise)")] = "capture",
    voxel_mm: Annotated[float, typer.Option(
        "--voxel-mm", help="voxel edge for averaging duplicates, mm (0: off)")] = 1.0,
    outlier_nb: Annotated[int, typer.Option(help="neighbours of the outlier filter (0: off)")] = 20,
    config: Annotated[Path | None, typer.Option(
        "--config", "-c", help="camera-model TOML for raw frames")] = None,
    calibration: Annotated[Path | None, typer.Option(
        help="calibration file for raw frames (.npz)")] = None,
    temperature_c: Annotated[float | None, typer.Option(
        "--temperature", help="module temperature for raw frames, degC")] = None,
    report: Annotated[Path | None, typer.Option(
        "--json", "--report",
        help="JSON report (default: <out>.json; '-': standard output)")] = None,
    picture: Annotated[Path | None, typer.Option(
        help="PNG: first capture beside the fused cloud")] = None,
    allow_unconverged: Annotated[bool, typer.Option(
        "--allow-unconverged",
        help="write the fused cloud even if registration did not converge")] = False,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="replace existing output files")] = False,
    angle_sigma_deg: Annotated[float | None, typer.Option(
        "--angle-sigma-deg", help="the encoder's angle error (sigma, deg): fitted corrections "
        "beyond 5 sigma are flagged (default: JSON, else 0.2)")] = None,
    allow_partial: Annotated[bool, typer.Option(
        "--allow-partial", help="write the cloud of the views that registered even if some "
        "could not be (without it: the report only, naming them, and exit 3)")] = False,
    truth: Annotated[Path | None, typer.Option(
        "--truth", help="a true mesh (.ply/.obj/.stl, m, reference frame = capture 0's camera "
        "frame): the fused cloud's distances to it go into the report's \"truth\"")] = None,
    truth_tolerance_mm: Annotated[float, typer.Option(
        "--truth-tolerance-mm", help="--truth: a point within this of the mesh counts as on "
        "it (fraction_within_tolerance)")] = 5.0,
    mesh: Annotated[MeshMethod | None, typer.Option(
        "--mesh", help="also write a surface mesh of the fused cloud: poisson | "
        "ball_pivoting (Open3D, from the cloud's normals)")] = None,
    mesh_out: Annotated[Path | None, typer.Option(
        "--mesh-out", help="--mesh's file (.ply; default: <out stem>.mesh.ply beside the "
        "cloud)")] = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Register rotation-stage captures and merge them into one cloud.

    Angles are in degrees, right-handed about the axis direction: with camera_on_stage the
    camera turns by +angle; with object_on_turntable the object turns by +angle in front of the
    fixed camera (the pose of a view undoes that turn). Without --axis the axis direction, its
    sense (which way the stage turns) and its position come from the data (a global
    registration of neighbouring views); a given --axis is a prior within
    --axis-tolerance-deg, not a constraint. Views that break the stage model are freed
    (registered on their own) or named as failed in the report's "views"; with failed views
    no cloud is written (the report is, exit 3) unless --allow-partial. `tofeval simulate
    --stage-angle` uses the same convention (right-handed about --stage-axis, --stage-mode
    says who turns), so its frames at known angles are captures for this command.
    """
    if Normals(normals) is Normals.fused and Backend(backend).value != "stage":
        raise InputError("--normals", None, "fused normals are the stage back-end's (--backend "
                         "stage); open3d fits its own")
    if not (np.isfinite(axis_tolerance_deg) and axis_tolerance_deg > 0):
        raise InputError("--axis-tolerance-deg", None,
                         f"must be > 0 (got {axis_tolerance_deg})")
    from tofeval.locks import output_lock

    # one writer per fused cloud (.<name>.lock beside it): a second fuse is refused at once
    with output_lock(out, "fuse"), command_display(quiet=quiet, verbose=verbose):
        _fuse(captures, angles, out, backend=Backend(backend).value,
              mode=None if mode is None else Mode(mode).value, axis=axis, axis_point=axis_point,
              axis_tolerance_deg=float(axis_tolerance_deg),
              correspondences=Correspondences(correspondences).value,
              normals=Normals(normals).value, voxel_mm=voxel_mm, outlier_nb=outlier_nb,
              config=config, calibration=calibration,
              temperature_c=temperature_c, report=report, picture=picture,
              allow_unconverged=allow_unconverged, overwrite=overwrite,
              angle_sigma_deg=angle_sigma_deg, allow_partial=allow_partial, truth=truth,
              truth_tolerance_mm=truth_tolerance_mm,
              mesh=None if mesh is None else MeshMethod(mesh).value, mesh_out=mesh_out)


def _fuse(captures: Path, angles: Path, out: Path, *, backend: str, mode: str | None,
          axis: str | None, axis_point: str | None, axis_tolerance_deg: float,
          correspondences: str, voxel_mm: float, outlier_nb: int,
          config: Path | None, calibration: Path | None, temperature_c: float | None,
          report: Path | None, picture: Path | None, allow_unconverged: bool, overwrite: bool,
          angle_sigma_deg: float | None, allow_partial: bool = False, truth: Path | None = None,
          truth_tolerance_mm: float = 5.0, mesh: str | None = None,
          mesh_out: Path | None = None, normals: str = "capture") -> None:
    import warnings

    from fusion.auto import register_auto
    from fusion.merge import merge
    from fusion.quality import (
        check_angle_corrections,
        median_nn_spacing_m,
        normals_facing,
        normals_facing_origin,
        surface_rms,
        surface_rms_leave_one_out,
    )
    from fusion.registration import FusionWarning
    from fusion.stage import RotationStage
    from metrics.cloud import nearest_neighbour_spacing
    from tofeval.cli import fuse_outputs
    from tofeval.io import check_output, write_json, write_point_cloud
    from tofeval.studies.fusion_rotation import RegistrationConfig, StageOptions, make_backend

    if out.suffix.lower() != ".ply":
        raise InputError("--out", None, f"{str(out)!r} must end in .ply")
    report = report or out.with_suffix(".json")
    surface = fuse_outputs.mesh_path(out, mesh_out) if mesh is not None else None
    if mesh_out is not None and mesh is None:
        raise InputError("--mesh-out", None, "needs --mesh poisson|ball_pivoting")
    if surface is not None and surface.suffix.lower() != ".ply":
        raise InputError("--mesh-out", None, f"{str(surface)!r} must end in .ply")
    outputs = [p for p in (out, report, picture, surface) if p is not None]
    for p in outputs:  # existing, a folder, a parent that is a file: refused now
        check_output(p, overwrite=overwrite)
    named = [p.resolve() for p in outputs if str(p) != "-"]
    if len(set(named)) < len(named):
        raise InputError("--out", None, "the cloud, --json, --picture and --mesh-out must be "
                         "different files")
    if not (np.isfinite(truth_tolerance_mm) and truth_tolerance_mm > 0):
        raise InputError("--truth-tolerance-mm", None, f"must be > 0 (got {truth_tolerance_mm})")
    truth_mesh = None if truth is None else fuse_outputs.read_truth_mesh(truth)
    if not (np.isfinite(voxel_mm) and voxel_mm >= 0):
        raise InputError("--voxel-mm", None, f"must be >= 0 (got {voxel_mm})")
    if outlier_nb < 0:
        raise InputError("--outlier-nb", None, f"must be >= 0 (got {outlier_nb})")
    files = capture_files(captures)
    nominal, prior = read_angles(angles, files)
    if angle_sigma_deg is not None:
        sigma_src, sigma = "--angle-sigma-deg", angle_sigma_deg
    else:
        sigma_src, sigma = f"{angles}: angle_sigma_deg", prior.get("angle_sigma_deg",
                                                                  DEFAULT_ANGLE_SIGMA_DEG)
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or \
            not (np.isfinite(sigma) and sigma > 0):
        raise InputError(sigma_src, None, f"must be a number > 0 (got {sigma!r})")
    sigma = float(sigma)
    mode = mode or prior.get("mode", "camera_on_stage")
    if mode not in MODES:
        raise InputError("--mode" if "mode" not in prior else angles, "mode",
                         f"{mode!r} is not one of {', '.join(MODES)}")
    a = _vector(axis, "--axis") if axis is not None else _vector(
        " ".join(map(str, prior["axis_direction"])), f"{angles}: axis_direction") \
        if "axis_direction" in prior else None
    p = _vector(axis_point, "--axis-point") if axis_point is not None else _vector(
        " ".join(map(str, prior["axis_point_m"])), f"{angles}: axis_point_m") \
        if "axis_point_m" in prior else None
    if a is not None:
        try:
            RotationStage(a, np.zeros(3) if p is None else p, mode)
        except ValueError as e:
            raise InputError("--axis", None, str(e)) from None
    clouds = load_captures(files, config=config, calibration=calibration,
                           temperature_c=temperature_c)
    if len(clouds) > 1 and float(np.ptp(nominal)) < 0.01:
        raise InputError(angles, "angle_deg", "all angles are equal: nothing turns, so the "
                         "captures cannot be placed by a stage")
    axis_prior = None
    if a is not None:
        if p is None:  # a turntable's axis runs through the object, a pan's near the lens
            p = clouds[0].mean(axis=0) if mode == "object_on_turntable" else np.zeros(3)
        axis_prior = RotationStage(a, p, mode)
    steps = "registering, merging, scoring"
    current().stage(steps, 3)
    log.info("registering %d captures (%s, %s)", len(clouds), BACKENDS[backend], mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FusionWarning)
        try:
            auto = register_auto(
                clouds, nominal, mode=mode, prior=axis_prior, tolerance_deg=axis_tolerance_deg,
                selection=correspondences, angle_sigma_deg=sigma,
                backend=lambda sel: make_backend(
                    BACKENDS[backend], RegistrationConfig(stage=StageOptions(normals=normals)),
                    mode, selection=sel))
        except ValueError as e:
            raise InputError(captures, None, f"registration refused the input: {e}") from None
    res = auto.result
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    fitted_stage = auto.stage
    start = next((c for c in auto.candidates if c["source"] == auto.axis_source), None)
    if start is not None and "start_axis" in start:
        stage = RotationStage(start["start_axis"], start["start_point_m"], mode)
    else:
        stage = axis_prior or RotationStage([0.0, 1.0, 0.0], np.zeros(3), mode)
    if fitted_stage is None:
        fitted_stage = stage
    fitted = auto.angles_deg
    axis_report = _axis_report(auto, axis_prior, axis_tolerance_deg)
    views = [{"file": f.name, **v} for f, v in zip(files, auto.views, strict=True)]
    if not res.converged and not allow_unconverged:
        hint = ("pass --allow-unconverged to write the cloud anyway; check --mode, the angles "
                "(degrees, their order and sign) and, if given, --axis")
        write_json(report, {
            "captures": [f.name for f in files], "backend": res.backend, "mode": mode,
            "converged": False, "message": res.message, "hint": hint,
            "fitness": float(res.fitness), "correspondences": auto.selection,
            "nominal_angles_deg": nominal.tolist(), "axis_estimate": axis_report,
            "views": views, "time_s": float(res.time_s)}, overwrite=overwrite)
        raise NotConverged(captures, None, f"registration ({res.backend}) did not converge: "
                         f"{res.message}; no cloud written, report {report} ({hint})")
    if auto.prior_within_tolerance is False:
        typer.echo(f"warning: --axis: the data put the axis "
                   f"{fitted_stage.axis_angle_to_deg(axis_prior):.3g} deg from the given one "
                   f"(tolerance {axis_tolerance_deg:g} deg); the given axis was not kept "
                   f"(started from: {auto.axis_source})", err=True)
    freed = [v for v in views if v["status"] == "freed"]
    failed = [v for v in views if v["status"] == "failed"]
    if freed:
        typer.echo("warning: views that break the stage model, registered on their own: "
                   + "; ".join(f"{v['file']} ({v['reason']})" for v in freed), err=True)
    if failed:
        typer.echo("warning: views that could not be registered, left out of the fused cloud: "
                   + "; ".join(f"{v['file']} ({v['reason']})" for v in failed), err=True)
    current().advance(steps)
    log.info("registration: %s, fitness %.3f, inlier RMSE %.3g m in %.1f s", res.message,
             res.fitness, res.inlier_rmse_m, res.time_s)
    voxel = voxel_mm * 1e-3 if voxel_mm > 0 else None
    used = auto.merged_views
    fused, info = merge([clouds[i] for i in used], res.poses[used], voxel_m=voxel,
                        outlier_nb=int(outlier_nb))
    info = type(info)(**{**info.__dict__, "capture_index": np.asarray(used)[info.capture_index]})
    current().advance(steps)
    log.info("merged: %d points of %d (%d after the voxel grid, %d outliers removed)",
             info.n_output, info.n_input, info.n_after_voxel, info.n_outliers)
    single_spacing = float(np.median([nearest_neighbour_spacing(c) for c in clouds]))
    check = check_angle_corrections(nominal, fitted, sigma)
    if check.flagged:
        names = [files[i].name for i in check.flagged]
        shown = ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
        worst = float(np.abs(_wrap(np.asarray(fitted) - nominal)).max())
        typer.echo(f"warning: {angles}: angle_deg: fitted corrections up to {worst:.3g} deg "
                   f"({check.max_sigma:.0f} sigma of the encoder's {sigma:g} deg about their "
                   f"median) for "
                   f"{len(names)} capture(s): {shown}; {check.hint}", err=True)
    one_nn = float(np.median([median_nn_spacing_m(c) for c in clouds]))
    fused_nn = median_nn_spacing_m(fused) if fused.shape[0] > 1 else float("nan")
    loo = surface_rms_leave_one_out(clouds, res.poses, k=SURFACE_K) if len(clouds) > 1 else None
    own = surface_rms(fused, k=SURFACE_K) if fused.shape[0] > 0 else None
    one_rms = float(np.nanmedian(loo.rms_m)) if loo is not None and \
        np.isfinite(loo.rms_m).any() else float("nan")
    fused_rms = float(own.rms_m[0]) if own is not None else float("nan")
    current().advance(steps)
    summary = {
        "captures": [f.name for f in files],
        "backend": res.backend,
        "mode": mode,
        "converged": bool(res.converged),
        "message": res.message,
        "fitness": float(res.fitness),
        "inlier_rmse_m": float(res.inlier_rmse_m),
        "time_s": float(res.time_s),
        "cpu_time_s": float(res.cpu_time_s),
        "nominal_angles_deg": nominal.tolist(),
        "fitted_angles_deg": [float(x) for x in fitted],
        "angle_corrections_deg": [float(x) for x in np.asarray(fitted) - nominal],
        "nominal_axis": {"direction": stage.axis_direction.tolist(),
                         "point_m": stage.axis_point_m.tolist()},
        "fitted_axis": {"direction": fitted_stage.axis_direction.tolist(),
                        "point_m": fitted_stage.axis_point_m.tolist(),
                        "tilt_from_nominal_deg": stage.axis_angle_to_deg(fitted_stage),
                        "offset_from_nominal_m": stage.axis_distance_to_m(fitted_stage),
                        "direction_sigma_deg": axis_report["direction_sigma_deg"],
                        "point_sigma_m": axis_report["point_sigma_m"]},
        "poses": res.poses.tolist(),
        "points": {"input": info.n_input, "after_voxel": info.n_after_voxel,
                   "outliers_removed": info.n_outliers, "fused": info.n_output},
        "spacing_m": {"one_capture_median": single_spacing,
                      "fused": nearest_neighbour_spacing(fused)},
        "voxel_m": voxel,
        "density": {"one_capture_median_nn_spacing_m": _finite(one_nn),
                    "fused_median_nn_spacing_m": _finite(fused_nn),
                    "fused_over_one_capture": _finite(fused_nn / one_nn)},
        "accuracy": {
            "one_capture_rms_to_others_m": _finite(one_rms),
            "per_capture_rms_to_others_m": [_finite(x) for x in loo.rms_m] if loo else [],
            "per_capture_points_used": loo.n_points.tolist() if loo else [],
            "one_capture_robust_sigma_m": _finite(float(np.nanmedian(loo.robust_sigma_m)))
            if loo is not None and np.isfinite(loo.robust_sigma_m).any() else None,
            "fused_robust_sigma_m": _finite(float(own.robust_sigma_m[0])) if own else None,
            "fused_rms_to_own_surface_m": _finite(fused_rms),
            "fused_points_used": int(own.n_points[0]) if own else 0,
            "neighbours_k": SURFACE_K,
            "radius_m": _finite(loo.radius_m) if loo else None,
        },
        "angle_check": {
            "prior_sigma_deg": sigma,
            "threshold_deg": check.threshold_deg,
            "max_correction_sigma": check.max_sigma,
            "flagged": bool(check.flagged),
            "flagged_captures": [files[i].name for i in check.flagged],
            "likely_cause": check.cause,
            "reordered_captures": [files[i].name for i in check.reordered],
            "hint": check.hint,
        },
        "correspondences": auto.selection,
        "normals": normals,
        "axis_estimate": axis_report,
        "views": views,
        "freed_views": [v["file"] for v in freed],
        "failed_views": [v["file"] for v in failed],
        "figures_explained": FIGURES_EXPLAINED,
    }
    if truth_mesh is not None:
        summary["truth"] = fuse_outputs.truth_figures(fused, truth_mesh, truth,
                                                      truth_tolerance_mm * 1e-3)
        summary["figures_explained"] = {**FIGURES_EXPLAINED,
                                        "truth": fuse_outputs.TRUTH_EXPLAINED}
    summary["partial"] = bool(failed)
    if failed and not allow_partial:  # the report names the failed views; no cloud
        summary["cloud_written"] = False
        summary["hint"] = ("pass --allow-partial to write the cloud of the views that "
                           "registered; check the failed views' captures and angles")
        write_json(report, summary, overwrite=overwrite)
        names = ", ".join(v["file"] for v in failed)
        raise NotConverged(captures, None, f"{len(failed)} of {len(files)} views could not be "
                           f"registered ({names}); no cloud written, report {report} (pass "
                           "--allow-partial to write the other views' cloud)")
    summary["cloud_written"] = True
    # each point's normal faces the camera of its capture (its pose's centre in the reference
    # frame): on a turntable the far side of the object faces away from capture 0
    normals = normals_facing(normals_facing_origin(fused, neighbours=SURFACE_K), fused,
                             res.poses[info.capture_index, :3, 3])
    surface_mesh = None
    if mesh is not None:  # before anything is written: a mesh that cannot be made is refused
        surface_mesh, summary["mesh"] = fuse_outputs.surface_mesh(fused, normals, mesh)
        summary["mesh"] |= {"path": str(surface), "vertices": len(surface_mesh.vertices),
                            "triangles": len(surface_mesh.triangles)}
    write_point_cloud(out, fused, normals=normals,
                      attributes={"capture_index": info.capture_index, "count": info.counts},
                      overwrite=overwrite)
    if surface_mesh is not None:
        fuse_outputs.write_mesh(surface, surface_mesh, overwrite=overwrite)
    write_json(report, summary, overwrite=overwrite)
    if picture is not None:
        from metrics.plots import figure_to_png_bytes
        from tofeval.io import atomic_write
        from tofeval.report.cloud_views import look_at, render_clouds

        centre = np.median(fused, axis=0)
        view = look_at(centre - np.array([0.0, 0.4, 1.0]) * np.linalg.norm(centre), centre,
                       [0.0, -1.0, 0.0])
        first = clouds[0] @ res.poses[0][:3, :3].T + res.poses[0][:3, 3]
        fig = render_clouds([first, fused], ["capture 1", f"{len(clouds)} fused"], view=view)
        png = figure_to_png_bytes(fig, dpi=110)
        atomic_write(picture, lambda t: t.write_bytes(png), overwrite=overwrite)
    state = "converged" if res.converged else "NOT converged"
    typer.echo(f"wrote {out}: {info.n_output} points from {len(clouds)} captures ({res.backend}, "
               f"{state}, {res.time_s:.1f} s); spacing {_mm(one_nn)} one capture, "
               f"{_mm(fused_nn)} fused; RMS to surface {_mm(one_rms)} one capture, "
               f"{_mm(fused_rms)} fused{'; ANGLES FLAGGED' if check.flagged else ''}; "
               f"report {report}", err=True)


def _axis_report(auto, prior, tolerance_deg: float) -> dict[str, Any]:
    """Where the axis came from and how well it is known (the report's ``axis_estimate``)."""
    unc = auto.result.details.get("uncertainty", {})
    est = auto.estimate
    return {
        "source": auto.axis_source,
        "prior_given": prior is not None,
        "prior_tolerance_deg": tolerance_deg,
        "prior_within_tolerance": auto.prior_within_tolerance,
        "direction_sigma_deg": unc.get("axis_direction_sigma_deg"),
        "point_sigma_m": unc.get("axis_point_sigma_m"),
        "angle_sigma_deg": unc.get("angle_sigma_deg"),
        "global_registration": None if est is None else {
            "ok": est.ok, "message": est.message,
            "direction": None if est.stage is None else est.stage.axis_direction.tolist(),
            "point_m": None if est.stage is None else est.stage.axis_point_m.tolist(),
            "direction_sigma_deg": _finite(est.direction_sigma_deg),
            "point_sigma_m": _finite(est.point_sigma_m),
            "pairs": est.pairs},
        "candidates": auto.candidates,
    }


def _finite(x: float) -> float | None:
    """A float for the JSON report (None where it is not finite: JSON has no NaN)."""
    return float(x) if np.isfinite(x) else None


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _mm(x: float) -> str:
    return f"{x * 1e3:.1f} mm" if np.isfinite(x) else "n/a"


FIGURES_EXPLAINED = {
    "inlier_rmse_m": "the registration's RMS point-to-plane distance over its inlier "
    "correspondences (trimmed at 3 robust sigma): how well the captures agree where they "
    "overlap, optimistic as an accuracy (outliers excluded)",
    "spacing_m": "mean nearest-neighbour distance: one_capture_median = median over captures, "
    "fused = of the fused cloud",
    "density.one_capture_median_nn_spacing_m": "density of one capture: median distance from a "
    "point to its nearest neighbour in the same capture (median over captures; for spot "
    "captures the spot spacing on the surface)",
    "density.fused_median_nn_spacing_m": "the same for the fused cloud; fused_over_one_capture "
    "is their ratio (1/sqrt(captures) when the captures interleave without overlap)",
    "accuracy.one_capture_rms_to_others_m": "accuracy of one capture without ground truth: "
    "each capture's points against the local surface of all the OTHER captures "
    "(leave-one-capture-out; a plane through the k nearest other points within radius_m), RMS "
    "point-to-plane distance per capture (per_capture_rms_to_others_m), median over captures. "
    "It estimates the capture's error along the surface normal (noise and misplacement), "
    "plus about 1/k of the others' noise variance (+3 % at k = 16) and the surface's curvature "
    "over the neighbourhood; points outside the others' coverage are skipped",
    "accuracy.one_capture_robust_sigma_m": "the same distances summarised by their median: "
    "median(|d|) / 0.6745, the sigma of a Gaussian error with that median absolute value; "
    "close to the RMS figure when the errors are Gaussian, lower when a few points (creases of "
    "the surface inside a neighbourhood, outliers) dominate the RMS; fused_robust_sigma_m is "
    "the same for the fused cloud",
    "accuracy.fused_rms_to_own_surface_m": "the same figure for the fused cloud: each fused "
    "point against the plane of its k nearest other fused points. It is the fused cloud's "
    "scatter about its own surface (noise left after voxel averaging, and layers where "
    "captures are misregistered); below one_capture_rms_to_others_m when voxels average "
    "several captures' points, about equal when spots never share a voxel",
    "axis_estimate": "where the axis came from: source = prior (the given --axis, kept within "
    "prior_tolerance_deg), data (global registration of neighbouring views: FPFH features, "
    "RANSAC / fast global registration, refined by ICP; its pairs and scatter under "
    "global_registration) or a reversed / default start; direction_sigma_deg, point_sigma_m "
    "and angle_sigma_deg are the stage fit's formal standard errors (from its normal equations: "
    "what the captures can tell, a lower bound on the real error); candidates lists every start "
    "tried with its agreement (leave-one-out surface RMS)",
    "views": "per capture: stage_consistent (placed by the stage), freed (its residual or its "
    "angle correction broke the stage model: registered on its own, 6 dof, robust ICP, from the "
    "stage pose and a global registration; reason says why) or failed (could not be registered: "
    "named, left out of the fused cloud); residual_sigma_m is its leave-one-out robust sigma",
    "angle_check": "fitted minus nominal angles, less their median (the reference capture's own "
    "encoder error), against the encoder's prior sigma: beyond 5 sigma (a chance of 6e-7 per "
    "capture for a Gaussian encoder error) a capture is flagged, with the likely cause when "
    "radians or a different order of the angles explain every correction within that bound",
}


def register(app: typer.Typer) -> None:
    app.command("fuse")(fuse_command)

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
      ``"object_on_turntable"``). The command-line options override them.

Outputs: the fused cloud (PLY, reference frame = capture 0's camera frame) and a JSON report
beside it (``<out>.json``, or ``--report``): fitted angles and corrections, the fitted axis,
convergence figures, point counts, nearest-neighbour spacing of one capture and of the fused
cloud; ``--picture`` adds a PNG of the first capture beside the fused cloud.

Refusals (one line, exit 2): captures and angles of different counts, a capture with no finite
point, an unreadable file. A registration that does not converge prints a warning with its
figures and writes nothing, unless ``--allow-unconverged`` (then the report says
``"converged": false``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from tofeval.errors import InputError

CLOUD_SUFFIXES = (".ply", ".pcd")
RAW_SUFFIXES = (".npz",)
MODES = ("camera_on_stage", "object_on_turntable")
BACKENDS = {"stage": "stage_constrained", "open3d": "open3d_multiway"}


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
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(path, None, f"not readable JSON ({e})") from None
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
        prior = {k: data[k] for k in ("axis_direction", "axis_point_m", "mode") if k in data}
    else:
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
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
        from tofeval.calibration_file import load_calibration
        from tofeval.processing import load_frame, load_model, process_frame

        cfg = load_model(config)
        cal = None if calibration is None else load_calibration(calibration)
        for f in files:
            raw, meta, dev = load_frame(f, cfg)
            t = temperature_c if temperature_c is not None else \
                meta.get("conditions", {}).get("temperature_c")
            res = process_frame(raw, dev, calibration=cal, temperature_c=t, config=cfg.pipeline)
            clouds.append(np.asarray(res.xyz[res.valid], dtype=np.float64).reshape(-1, 3))
    else:
        import open3d as o3d

        for f in files:
            pts = np.asarray(o3d.io.read_point_cloud(str(f)).points, dtype=np.float64)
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
    backend: Annotated[str, typer.Option(
        help="stage (stage-constrained) | open3d (multiway ICP)")] = "stage",
    mode: Annotated[str | None, typer.Option(
        help="camera_on_stage (pan) | object_on_turntable (default: JSON, else "
             "camera_on_stage)")] = None,
    axis: Annotated[str | None, typer.Option(
        help="nominal axis direction 'x,y,z' in capture 0's camera frame (default 0,1,0: "
             "camera y)")] = None,
    axis_point: Annotated[str | None, typer.Option(
        "--axis-point", help="a point of the nominal axis 'x,y,z' in m (default 0,0,0)")] = None,
    voxel_mm: Annotated[float, typer.Option(
        "--voxel-mm", help="voxel edge for averaging duplicates, mm (0: off)")] = 1.0,
    outlier_nb: Annotated[int, typer.Option(help="neighbours of the outlier filter (0: off)")] = 20,
    config: Annotated[Path | None, typer.Option(
        "--config", "-c", help="camera-model TOML for raw frames")] = None,
    calibration: Annotated[Path | None, typer.Option(
        help="calibration file for raw frames (.npz)")] = None,
    temperature_c: Annotated[float | None, typer.Option(
        "--temperature", help="module temperature for raw frames, degC")] = None,
    report: Annotated[Path | None, typer.Option(help="JSON report (default: <out>.json)")] = None,
    picture: Annotated[Path | None, typer.Option(
        help="PNG: first capture beside the fused cloud")] = None,
    allow_unconverged: Annotated[bool, typer.Option(
        "--allow-unconverged",
        help="write the fused cloud even if registration did not converge")] = False,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="replace existing output files")] = False,
) -> None:
    """Register rotation-stage captures from the stage prior and merge them into one cloud."""
    import warnings

    from fusion.merge import merge
    from fusion.registration import FusionWarning
    from fusion.stage import RotationStage
    from metrics.cloud import nearest_neighbour_spacing
    from tofeval.io import check_output, write_json, write_point_cloud
    from tofeval.studies.fusion_rotation import RegistrationConfig, make_backend

    if backend not in BACKENDS:
        raise InputError("--backend", None, f"{backend!r} is not one of {', '.join(BACKENDS)}")
    if out.suffix.lower() != ".ply":
        raise InputError("--out", None, f"{str(out)!r} must end in .ply")
    report = report or out.with_suffix(".json")
    for p in (out, report, picture):  # existing, a folder, a parent that is a file: refused now
        if p is not None:
            check_output(p, overwrite=overwrite)
    if not (np.isfinite(voxel_mm) and voxel_mm >= 0):
        raise InputError("--voxel-mm", None, f"must be >= 0 (got {voxel_mm})")
    if outlier_nb < 0:
        raise InputError("--outlier-nb", None, f"must be >= 0 (got {outlier_nb})")
    files = capture_files(captures)
    nominal, prior = read_angles(angles, files)
    mode = mode or prior.get("mode", "camera_on_stage")
    if mode not in MODES:
        raise InputError("--mode" if "mode" not in prior else angles, "mode",
                         f"{mode!r} is not one of {', '.join(MODES)}")
    a = _vector(axis, "--axis") if axis is not None else _vector(
        " ".join(map(str, prior["axis_direction"])), f"{angles}: axis_direction") \
        if "axis_direction" in prior else np.array([0.0, 1.0, 0.0])
    p = _vector(axis_point, "--axis-point") if axis_point is not None else _vector(
        " ".join(map(str, prior["axis_point_m"])), f"{angles}: axis_point_m") \
        if "axis_point_m" in prior else np.zeros(3)
    try:
        stage = RotationStage(a, p, mode)
    except ValueError as e:
        raise InputError("--axis", None, str(e)) from None
    clouds = load_captures(files, config=config, calibration=calibration,
                           temperature_c=temperature_c)
    if len(clouds) > 1 and float(np.ptp(nominal)) < 0.01:
        raise InputError(angles, "angle_deg", "all angles are equal: nothing turns, so the "
                         "captures cannot be placed by a stage")
    reg = make_backend(BACKENDS[backend], RegistrationConfig(), mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FusionWarning)
        try:
            res = reg.register(clouds, stage=stage, angles_deg=nominal)
        except ValueError as e:
            raise InputError(captures, None, f"registration refused the input: {e}") from None
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    if not res.converged and not allow_unconverged:
        raise InputError(captures, None, f"registration ({res.backend}) did not converge: "
                         f"{res.message}; nothing written (pass --allow-unconverged to write "
                         "it anyway)")
    voxel = voxel_mm * 1e-3 if voxel_mm > 0 else None
    fused, info = merge(clouds, res, voxel_m=voxel, outlier_nb=int(outlier_nb),
                        allow_unconverged=allow_unconverged)
    if res.angles_deg is not None and res.stage is not None:
        fitted, fitted_stage = res.angles_deg, res.stage
    else:
        from fusion.stage import fit_stage_to_poses

        fit = fit_stage_to_poses(res.poses, mode=mode, axis_hint=a)
        fitted, fitted_stage = fit.angles_deg - fit.angles_deg[0] + nominal[0], fit.stage
    single_spacing = float(np.median([nearest_neighbour_spacing(c) for c in clouds]))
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
                        "offset_from_nominal_m": stage.axis_distance_to_m(fitted_stage)},
        "poses": res.poses.tolist(),
        "points": {"input": info.n_input, "after_voxel": info.n_after_voxel,
                   "outliers_removed": info.n_outliers, "fused": info.n_output},
        "spacing_m": {"one_capture_median": single_spacing,
                      "fused": nearest_neighbour_spacing(fused)},
        "voxel_m": voxel,
    }
    write_point_cloud(out, fused, overwrite=overwrite)
    write_json(report, summary, overwrite=overwrite)
    if picture is not None:
        from metrics.plots import figure_to_png_bytes
        from tofeval.io import atomic_write
        from tofeval.render import look_at, render_clouds

        centre = np.median(fused, axis=0)
        view = look_at(centre - np.array([0.0, 0.4, 1.0]) * np.linalg.norm(centre), centre,
                       [0.0, -1.0, 0.0])
        first = clouds[0] @ res.poses[0][:3, :3].T + res.poses[0][:3, 3]
        fig = render_clouds([first, fused], ["capture 1", f"{len(clouds)} fused"], view=view)
        png = figure_to_png_bytes(fig, dpi=110)
        atomic_write(picture, lambda t: t.write_bytes(png), overwrite=overwrite)
    state = "converged" if res.converged else "NOT converged"
    typer.echo(f"wrote {out}: {info.n_output} points from {len(clouds)} captures ({res.backend}, "
               f"{state}, {res.time_s:.1f} s); report {report}", err=True)


def register(app: typer.Typer) -> None:
    app.command("fuse")(fuse_command)

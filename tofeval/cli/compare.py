"""Commands ``compare``, ``diagnose`` and ``simulate-set``: model against measurement.

``tofeval compare SET --effects a,b [--before a] [--json OUT] [--report OUT.html]``
``    [--calibration-out CAL.npz | --calibration CAL.npz]``
``tofeval diagnose SET --effects a,b [--candidates pkg.mod:Class] [--json OUT] [--report OUT.html]``
``    [--calibration-out CAL.npz]``
``tofeval simulate-set CONFIG --out DIR``

``--calibration-out`` writes every fitted effect that has an inverse as a calibration of new
frames (``tofeval.fit.corrections``; ``diagnose``: the model plus the top candidate) and lists
the others as not correctable, with the capture mode that reduces them. ``compare
--calibration`` applies a calibration to the set's frames first: the residual is then what the
calibration leaves, and a correction outside its fitted range is flagged.

Effects are catalog names (docs/physics.md section 9) or a user's own class as
``package.module:Class``; the current folder is importable, so a package beside the set works
without installing it. A model config (``--model MODEL.toml``) may list effects and their
parameters in ``[effects]`` (``enabled``, ``params``) and pipeline options in ``[pipeline]``.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Annotated

import typer

from tofeval.cli.display import QuietOpt, VerboseOpt, command_display
from tofeval.cli.output import JsonOpt, OverwriteOpt, write_json_output
from tofeval.errors import InputError

SetArg = Annotated[Path, typer.Argument(help="measurement set folder (camera.json, captures.csv, "
                                        "frames/)")]
EffectsOpt = Annotated[str, typer.Option(
    "--effects", "-e", help="the model's effects, comma separated: catalog names or "
    "package.module:Class")]
ModelOpt = Annotated[Path | None, typer.Option(
    "--model", "-m", help="model TOML: \\[effects] enabled/params, \\[pipeline] options")]
#: pixels per frame of a flood set that compare and diagnose fit by default
DEFAULT_MAX_POINTS = 4096

ReportOpt = Annotated[Path | None, typer.Option(
    "--report", help="write a report (.html self-contained, or .md with PNGs beside it)")]
MaxPointsOpt = Annotated[int | None, typer.Option(
    "--max-points", help="flood sets: at most this many pixels per frame (a fixed grid); 0: all, "
    "within --max-rows "
    f"(default {DEFAULT_MAX_POINTS}, and every pixel when --calibration-out writes a per-pixel "
    "map: a sampled grid would leave the other pixels uncorrected)")]
MaxRowsOpt = Annotated[int | None, typer.Option(
    "--max-rows", help="at most about this many point rows (points x frequencies) for the whole "
    "set: a set of many frames keeps fewer points per frame, the same ones in every frame, so "
    "that memory stays bounded (default 2000000, tofeval.fit.points.DEFAULT_MAX_ROWS: at most "
    "1.4 GB for compare and 4.9 GB for diagnose, measured on 640 x 480 sets of 2000 frames; 0: "
    "no bound, the default too when --calibration-out writes a per-pixel map)")]
CalOutOpt = Annotated[Path | None, typer.Option(
    "--calibration-out", help="write the fitted effects that have an inverse as a calibration "
    "file (.npz) that process --calibration applies to new frames")]
ExecutorOpt = Annotated[str, typer.Option(
    "--executor", "-x", metavar="SPEC",  # the choices in the help: a long metavar squeezes it
    help="serial|local|dask-local|dask://HOST:PORT: where the set's frames are read and turned "
    "into points: this process (serial, the default), a "
    "local process pool, a Dask LocalCluster started for the command, or a running Dask "
    "scheduler whose workers open the set by its path; the result is the same")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", "-j", min=1, metavar="N", help="worker processes of 'local' or 'dask-local' "
    "(default: the CPUs this process may use)")]
NoOffsetOpt = Annotated[bool, typer.Option(
    "--no-offset", help="--calibration-out without the fit's constant offset per frequency (to "
    "merge with a calibration that holds the camera's offset: a calibrate wobble table)")]


def _check_calibration_out(path: Path | None, overwrite: bool) -> None:
    from tofeval.io import check_output

    if path is not None:
        if path.suffix.lower() != ".npz":
            raise InputError("--calibration-out", str(path), "a calibration file ends in .npz")
        check_output(path, overwrite=overwrite)


def _set_camera(set_path: Path):
    """The set's camera as a Device and its identity (what a calibration records)."""
    from tofeval.device import Device
    from tofeval.pipeline.delays import CameraIdentity
    from tofeval.sets.format import read_camera

    dev = Device.from_camera_info(read_camera(set_path / "camera.json"))
    return dev, CameraIdentity.of(dev.intrinsics, dev.frequencies_hz)


def _write_calibration_out(path: Path, comparison, set_path: Path, command: str,
                           overwrite: bool, err: bool, offset: bool = True) -> dict:
    """Write ``--calibration-out`` from a fitted model; its summary for the JSON."""
    from tofeval.calibration.file import save_calibration
    from tofeval.fit.corrections import calibration_from_fit

    _, identity = _set_camera(set_path)
    fc = calibration_from_fit(comparison, camera=identity, offset=offset,
                              source={"set": str(set_path), "command": command})
    if not fc.correctable:
        listed = "; ".join(f"{e['effect']}: {e['reason']}" for e in fc.not_correctable) or "none"
        raise InputError("--calibration-out", str(path), f"no effect of the model has an "
                         f"inverse, nothing to write ({listed})")
    save_calibration(path, fc.calibration, overwrite=overwrite)
    for e in fc.entries:
        typer.echo(_correction_line(e), err=err)
    off = fc.offset
    if off.get("written"):
        typer.echo(f"  correction offset: the constant per frequency {_mm(off['offset_m'])} +- "
                   f"{_mm(off['sigma_m'])} (the camera's fixed delay and each effect's value at "
                   "its reference)", err=err)
    else:
        typer.echo(f"  not written (--no-offset): the constant offset per frequency "
                   f"{_mm(off['offset_m'])}: each correction is zero at its reference", err=err)
    typer.echo("  not written: the scale per frequency "
               + "/".join(f"{x:.2e}" for x in fc.not_written["scale"])
               + " (a clock's scale, not a delay)", err=err)
    typer.echo(f"wrote {path}: {', '.join(fc.correctable)}", err=True)
    return {"path": str(path), **fc.to_json()}


def _add_calibration_section(parts, doc: dict) -> None:
    """The report's calibration section (what was written, what was applied), when any."""
    if parts is None or ("calibration_out" not in doc and "calibration" not in doc):
        return
    from tofeval.report.compare import calibration_section

    sec, tables = calibration_section(doc.get("calibration_out"), doc.get("calibration"))
    parts[0].sections.insert(1, sec)
    parts[1].update(tables)


def _mm(values) -> str:
    return "/".join("n/a" if v is None else f"{v * 1e3:.3g}" for v in values) + " mm"


def _correction_line(e: dict) -> str:
    """One line per effect of a written calibration: the correction and its uncertainty, or
    why it is not correctable and what reduces it."""
    if not e["correctable"]:
        line = f"  not correctable: {e['effect']}: {e['reason']}"
        return line + (f"; reduced by {e['reduced_by']}" if e.get("reduced_by") else "")
    name, kind = e["effect"], e["kind"]
    if kind == "polynomial":
        lo, hi = e["fitted_range"] or (float("nan"), float("nan"))
        return (f"  correction {name}: a function of {e['covariate']} fitted on {lo:.4g} .. "
                f"{hi:.4g}, span {_mm(e.get('span_m', ()))}, uncertainty <= "
                f"{_mm(e.get('max_sigma_m', ()))} (per frequency)")
    if kind == "pixel_map":
        line = (f"  correction {name}: per-pixel delays, pattern rms {_mm(e['pattern_rms_m'])}, "
                f"median uncertainty {_mm(e['median_sigma_m'])}, pixels fitted "
                + "/".join(f"{x:.0%}" for x in e["fraction_of_pixels_fitted"]))
        if min(e["fraction_of_pixels_fitted"]) < 1:
            line += " (the others stay uncorrected; --max-points 0 fits every pixel of a flood set)"
        return line
    return (f"  correction {name}: a table of the measured phase, peak-to-peak "
            f"{_mm(e['peak_to_peak_m'])}, uncertainty <= {_mm(e['max_sigma_m'])}, phase period "
            f"covered " + "/".join(f"{x:.0%}" for x in e["phase_coverage"]))


def _flag_lines(flags) -> list[str]:
    """The corrections that ran outside their fitted range (never silently)."""
    out = []
    for f in flags or ():
        if f["fraction_outside"] > 0:
            rng = f["fitted_range"]
            where = (f"outside its fitted range {rng[0]:.4g} .. {rng[1]:.4g} (extrapolated "
                     "along its tangent)" if rng else "at pixels it was not fitted on "
                     "(left uncorrected)")
            out.append(f"warning: correction {f['name']}: {100 * f['fraction_outside']:.3g}% of "
                       f"the points {where}")
    return out


@contextlib.contextmanager
def _frame_executor(spec: str, workers: int | None):
    """``--executor``: None for this process (``serial``, the default), else the executor of
    ``tofeval run``'s spellings (``tofeval.runner.executors.executor_from_spec``), closed after
    the command."""
    s = spec.strip()
    if s == "serial":
        if workers not in (None, 1):
            raise InputError("--workers", None, f"--executor serial reads the frames in this "
                             f"process (got --workers {workers})")
        yield None
        return
    from tofeval.runner.executors import executor_from_spec

    with executor_from_spec(s, workers=workers) as executor:
        yield executor


def _importable_cwd() -> None:
    cwd = str(Path.cwd())
    if cwd not in sys.path:
        sys.path.insert(0, cwd)


def _split(text: str | None) -> list[str]:
    return [t.strip() for t in (text or "").split(",") if t.strip()]


def _model(effects: str, model: Path | None):
    """(effect names, their params, pipeline config) from --effects and --model."""
    from tofeval.config import EffectsConfig, PipelineConfig, check_numbers, parse_config, read_toml

    names, params, pipeline = [], {}, None
    if model is not None:
        data = read_toml(model)
        unknown = sorted(set(data) - {"effects", "pipeline"} - {"camera", "light", "sensor",
                                                                 "exposure", "seed"})
        if unknown:
            raise InputError(model, unknown[0], "unknown table (expected [effects], [pipeline])")
        check_numbers(data, model)  # every number finite, every temperature physical
        if "effects" in data:
            eff = parse_config(EffectsConfig, data["effects"], f"{model}: effects")
            names, params = list(eff.enabled), dict(eff.params)
        if "pipeline" in data:
            pipeline = parse_config(PipelineConfig, data["pipeline"], f"{model}: pipeline")
    for n in _split(effects):
        if n not in names:
            names.append(n)
    return names, params, pipeline


_REPORT_SUFFIXES = (".html", ".htm", ".md", ".markdown")


def _per_pixel(effects) -> bool:
    """Does any of these effects fit one offset per pixel (``groups``), i.e. write a map?"""
    from tofeval.effects.base import Effect

    return any(type(e).groups is not Effect.groups for e in effects)


def _max_points(max_points: int | None, effects, calibration_out: Path | None) -> int | None:
    """``--max-points`` resolved: the default grid, or every pixel (None) when a calibration
    with a per-pixel map is written and the user did not choose."""
    if max_points is None:
        return None if calibration_out is not None and _per_pixel(effects) \
            else DEFAULT_MAX_POINTS
    return max_points or None


def _max_rows(max_rows: int | None, effects, calibration_out: Path | None) -> int | None:
    """``--max-rows`` resolved as ``--max-points`` is (:func:`_max_points`)."""
    from tofeval.fit.points import DEFAULT_MAX_ROWS

    if max_rows is None:
        return None if calibration_out is not None and _per_pixel(effects) else DEFAULT_MAX_ROWS
    return max_rows or None


def _budget_note(points) -> str | None:
    """The line that says so when ``--max-rows`` dropped points that ``--max-points`` kept."""
    if not points.attrs.get("thinned_by_max_rows"):
        return None
    kept = points.attrs.get("max_points_per_frame")
    return (f"note: {points.attrs.get('n_frames')} frames: at most {kept} points per frame "
            f"(--max-rows {points.attrs.get('max_rows')}), {len(points)} point rows in all")


def _check_numbers(max_points: int | None, seed: int = 0, max_rows: int | None = None) -> None:
    """Refuse a numeric option out of its range before any work."""
    if max_points is not None and max_points < 0:
        raise InputError("--max-points", None, f"must be >= 0 (got {max_points}; 0: every pixel)")
    if max_rows is not None and max_rows < 0:
        raise InputError("--max-rows", None, f"must be >= 0 (got {max_rows}; 0: no bound)")
    if seed < 0:
        raise InputError("--seed", None, f"must be >= 0 (got {seed})")


def _json_to_stdout(json_out: Path | None) -> bool:
    """``--json -``: the JSON owns standard output, so the human lines go to standard error."""
    return json_out is not None and str(json_out) == "-"


def _check_outputs(json_out: Path | None, report: Path | None, overwrite: bool) -> None:
    """Refuse bad output paths before any fit: an existing file without --overwrite, a wrong
    report suffix, a parent that is not a folder."""
    from tofeval.io import check_output

    if report is not None and report.suffix.lower() not in _REPORT_SUFFIXES:
        raise InputError("--report", str(report), "must end in .html or .md")
    for path in (json_out, report):
        if path is not None:
            check_output(path, overwrite=overwrite)
    if json_out is not None and report is not None and str(json_out) != "-" \
            and json_out.resolve() == report.resolve():
        raise InputError("--json", str(json_out), "is the --report file too")


def _report_parts(report: Path | None, parts, overwrite: bool):
    """``parts`` (report, tables, figures) after checking the PNGs a .md report writes beside
    it, so that nothing is written when one of them exists already."""
    from tofeval.io import check_output

    if report is not None and report.suffix.lower() in (".md", ".markdown"):
        for name in parts[2]:
            check_output(report.parent / f"{report.stem}_{name}.png", overwrite=overwrite)
    return parts


def register(app: typer.Typer) -> None:
    """Add ``compare``, ``diagnose`` and ``simulate-set`` to the tofeval command line."""

    @app.command("compare")
    def compare_cmd(
        set_path: SetArg,
        effects: EffectsOpt = "",
        model: ModelOpt = None,
        before: Annotated[str | None, typer.Option(
            "--before", help="a previous model to show side by side: effects (comma separated) "
            "or a compare --json file")] = None,
        json_out: JsonOpt = None,
        report: ReportOpt = None,
        max_points: MaxPointsOpt = None,
        max_rows: MaxRowsOpt = None,
        calibration_out: CalOutOpt = None,
        no_offset: NoOffsetOpt = False,
        calibration: Annotated[Path | None, typer.Option(
            "--calibration", help="apply this calibration (.npz) to the set's frames first: "
            "the residual is what it leaves")] = None,
        executor_spec: ExecutorOpt = "serial",
        workers: WorkersOpt = None,
        overwrite: OverwriteOpt = False,
        quiet: QuietOpt = False,
        verbose: VerboseOpt = 0,
    ) -> None:
        """Fit the model (ideal geometry + effects + offset/scale per frequency) to a set and show
        where it fails: residual RMS against the noise floor, chi2/dof, failing bins."""
        import json

        from tofeval.fit.compare import compare, resolve_effects
        from tofeval.fit.noise_floor import noise_floor, screen
        from tofeval.fit.points import points_table

        _check_numbers(max_points, max_rows=max_rows)
        _check_outputs(json_out, report, overwrite)  # before any fit
        _check_calibration_out(calibration_out, overwrite)
        cal = None
        if calibration is not None:
            from tofeval.calibration.file import check_camera, load_calibration

            if calibration_out is not None:
                raise InputError("--calibration-out", str(calibration_out), "fit on the "
                                 "uncorrected frames to write a calibration (drop --calibration), "
                                 "and combine calibrations with `tofeval calibrate merge`")
            cal = load_calibration(calibration)
            dev, _ = _set_camera(set_path)
            check_camera(cal, dev.intrinsics, dev.frequencies_hz, source=calibration)
        _importable_cwd()
        names, params, pipeline = _model(effects, model)
        eff = resolve_effects(names, params)  # refuse unknown effects before reading frames
        prev_eff = None
        if before is not None:
            bpath = Path(before)
            if bpath.suffix.lower() == ".json" or bpath.is_file():
                try:
                    prev_names = json.loads(bpath.read_text(encoding="utf-8"))["model_effects"]
                except (OSError, ValueError, KeyError, TypeError) as e:
                    raise InputError(bpath, "model_effects", f"not a compare --json file ({e})") \
                        from None
            else:
                prev_names = _split(before)
            prev_eff = resolve_effects(prev_names, params, source="--before")
        with _frame_executor(executor_spec, workers) as executor, \
                command_display(quiet=quiet, verbose=verbose):
            asked = _max_points(max_points, eff, calibration_out)
            points = points_table(set_path, pipeline=pipeline, calibration=cal,
                                  max_points_per_frame=asked,
                                  max_rows=_max_rows(max_rows, eff, calibration_out),
                                  executor=executor)
            points, noise = screen(points, noise_floor(points))
            after = compare(set_path, effects=eff, points=points, noise=noise)
            prev = None
            if prev_eff is not None:
                prev = compare(set_path, effects=prev_eff, points=points, noise=noise)
        if noise.source != "repeats":
            typer.echo(f"note: {noise.note}", err=True)
        if (line := _budget_note(points)) is not None:
            typer.echo(line, err=True)
        for label, c in ([("before", prev)] if prev is not None else []) + [("model", after)]:
            typer.echo(f"{label}: {', '.join(c.model_effects) or 'geometry only'}: residual RMS "
                       f"{c.residual_rms_m * 1e3:.3f} mm, noise floor {c.noise_floor_m * 1e3:.3f} "
                       f"mm, chi2/dof {c.chi2_per_dof:.4f}, failing bins "
                       f"{int(c.bins['failing'].sum())}", err=_json_to_stdout(json_out))
        parts = None
        if report is not None:
            from tofeval.report.compare import compare_report, write_report

            parts = _report_parts(report, compare_report(after, before=prev), overwrite)
        doc = after.to_json()
        if cal is not None:
            flags = points.attrs.get("calibration_flags", [])
            doc["calibration"] = {"path": str(calibration), "corrections": flags}
            for line in _flag_lines(flags):
                typer.echo(line, err=True)
        if calibration_out is not None:
            doc["calibration_out"] = _write_calibration_out(
                calibration_out, after, set_path, "compare", overwrite,
                _json_to_stdout(json_out), offset=not no_offset)
        _add_calibration_section(parts, doc)
        write_json_output(json_out, doc, overwrite)
        if parts is not None:
            write_report(report, *parts, overwrite=overwrite)
            typer.echo(f"wrote {report}", err=True)

    @app.command("diagnose")
    def diagnose_cmd(
        set_path: SetArg,
        effects: EffectsOpt = "",
        candidates: Annotated[str, typer.Option(
            "--candidates", "-c", help="extra candidate effects besides the catalog "
            "(package.module:Class, comma separated)")] = "",
        model: ModelOpt = None,
        json_out: JsonOpt = None,
        report: ReportOpt = None,
        max_points: MaxPointsOpt = None,
        max_rows: MaxRowsOpt = None,
        seed: Annotated[int, typer.Option(help="seed of the condition folds and bootstrap")] = 0,
        calibration_out: CalOutOpt = None,
        no_offset: NoOffsetOpt = False,
        executor_spec: ExecutorOpt = "serial",
        workers: WorkersOpt = None,
        overwrite: OverwriteOpt = False,
        quiet: QuietOpt = False,
        verbose: VerboseOpt = 0,
    ) -> None:
        """Rank the catalog's effects that the model lacks (held-out explained fraction, delta BIC,
        p-value, identifiability) and give a verdict: consistent, missing_effect, ambiguous or
        unexplained."""
        from tofeval.fit.diagnose import diagnose

        _check_numbers(max_points, seed, max_rows)
        _check_outputs(json_out, report, overwrite)  # before any fit
        _check_calibration_out(calibration_out, overwrite)
        _importable_cwd()
        names, params, pipeline = _model(effects, model)
        with _frame_executor(executor_spec, workers) as executor, \
                command_display(quiet=quiet, verbose=verbose):
            d = diagnose(set_path, effects=names, candidates=_split(candidates), params=params,
                         pipeline=pipeline, seed=seed, executor=executor,
                         max_points_per_frame=_max_points(max_points, (), None),
                         max_rows=_max_rows(max_rows, (), None))
        if d.noise_source != "repeats" and d.comparison is not None:
            typer.echo(f"note: {d.comparison.noise.note}", err=True)
        if d.comparison is not None and (line := _budget_note(d.comparison.points)):
            typer.echo(line, err=True)
        typer.echo(f"verdict: {d.verdict}: {d.message}", err=_json_to_stdout(json_out))
        for c in d.ranking[:5]:
            typer.echo(f"  {c.effect:24s} explained {c.explained_fraction:7.3f}  delta BIC "
                       f"{c.delta_bic:12.1f}  p {c.p_value:.3g}"
                       f"{'' if c.identifiable else '  (not identifiable in this set)'}",
                       err=_json_to_stdout(json_out))
        parts = None
        if report is not None:
            from tofeval.report.compare import diagnosis_report, write_report

            parts = _report_parts(report, diagnosis_report(d), overwrite)
        doc = d.to_json()
        if calibration_out is not None:
            from tofeval.fit.compare import compare_points, resolve_effects
            from tofeval.fit.diagnose import catalog_candidates
            from tofeval.fit.noise_floor import noise_floor, screen
            from tofeval.fit.points import points_table

            model_eff = resolve_effects(names, params)
            top = d.top.effect if d.top is not None and d.verdict != "consistent" else None
            if top is not None:
                model_eff += [c for c in catalog_candidates(names, _split(candidates))
                              if c.name == top][:1]
            typer.echo(f"calibration from the model{' and the top candidate ' + top if top else ''}"
                       f": {', '.join(e.name for e in model_eff) or 'geometry only'}",
                       err=_json_to_stdout(json_out))
            every = _max_points(max_points, model_eff, calibration_out)
            rows = _max_rows(max_rows, model_eff, calibration_out)
            if d.comparison is not None and every == _max_points(max_points, (), None) \
                    and rows == _max_rows(max_rows, (), None):
                pts, noise = d.comparison.points, d.comparison.noise
            else:  # no comparison kept, or a per-pixel map to write: on every pixel
                pts = points_table(set_path, pipeline=pipeline, max_points_per_frame=every,
                                   max_rows=rows)
                pts, noise = screen(pts, noise_floor(pts))
            fitted = compare_points(pts, noise, model_eff)
            doc["calibration_out"] = _write_calibration_out(
                calibration_out, fitted, set_path, "diagnose", overwrite,
                _json_to_stdout(json_out), offset=not no_offset)
        _add_calibration_section(parts, doc)
        write_json_output(json_out, doc, overwrite)
        if parts is not None:
            write_report(report, *parts, overwrite=overwrite)
            typer.echo(f"wrote {report}", err=True)

    @app.command("simulate-set")
    def simulate_set_cmd(
        config: Annotated[Path, typer.Argument(help="simulate-set TOML: \\[model] (a camera "
                                               "model) and \\[design] (the captures)")],
        out: Annotated[Path, typer.Option("--out", "-o", help="the set folder to write")],
        overwrite: OverwriteOpt = False,
        quiet: QuietOpt = False,
        verbose: VerboseOpt = 0,
    ) -> None:
        """Write a measurement set from a camera model and a capture plan, with any effects on."""
        from tofeval.io import check_parent
        from tofeval.locks import output_lock
        from tofeval.sets.simulate import load_set_config, simulate_set

        if (out.exists() or out.is_symlink()) and not overwrite:  # before any simulation
            raise InputError(out, None, "exists already (pass --overwrite to replace it)")
        check_parent(out)
        _importable_cwd()
        here = str(config.resolve().parent)  # a user's effect package beside the config
        if here not in sys.path:
            sys.path.insert(0, here)
        cfg = load_set_config(config)
        # one writer per set folder (.<name>.lock beside it): a second one is refused at once
        with output_lock(out, "simulate-set"), command_display(quiet=quiet, verbose=verbose):
            mset = simulate_set(cfg, out, base=config.parent, overwrite=overwrite)
        typer.echo(f"wrote {out}: {len(mset)} frames, {mset.camera.illumination}, "
                   f"{mset.camera.width}x{mset.camera.height}, effects "
                   f"{', '.join(cfg.model.effects.enabled) or 'none'}", err=True)

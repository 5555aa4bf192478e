"""The ``tofeval`` command line: a thin typer app over the library.

Every command turns bad input (``InputError``) into one line on stderr and exit code 2, never a
traceback. Heavy imports happen inside the commands so that ``tofeval --help`` is instant.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from tofeval import __version__
from tofeval.errors import InputError

app = typer.Typer(
    name="tofeval", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    help="Phase (AMCW) ToF camera model, raw pipeline, calibration, evaluation and fusion "
    "(flood and multi-point spot projection). Units: SI unless a name says otherwise.",
)
calibrate_app = typer.Typer(no_args_is_help=True, help="Calibrate temperature drift or wobble.")
app.add_typer(calibrate_app, name="calibrate")

ConfigOpt = Annotated[Optional[Path], typer.Option(  # noqa: UP007 (typer needs Optional)
    "--config", "-c", help="camera-model TOML (defaults: `tofeval dump-config`)")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="replace existing output files")]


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
    from tofeval.config import TofConfig, load_config

    return TofConfig() if config is None else load_config(config)


def _err(msg: str) -> None:
    typer.echo(msg, err=True)


@app.command("dump-config")
def dump_config_cmd(
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="write here instead of stdout")] = None,  # noqa: UP007
    config: ConfigOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Write the full camera-model config (every default spelled out) as TOML."""
    from tofeval.config import dump_config
    from tofeval.io import write_text

    text = dump_config(_load(config))
    if out is None:
        typer.echo(text, nl=False)
    else:
        write_text(out, text, overwrite=overwrite)
        _err(f"wrote {out}")


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="raw frame .npz to write")],
    config: ConfigOpt = None,
    light: Annotated[Optional[str], typer.Option(help="override light.kind: spots | flood")] = None,  # noqa: UP007
    distance_m: Annotated[float, typer.Option("--distance", help="plane distance, m")] = 1.0,
    tilt_x_deg: Annotated[float, typer.Option("--tilt-x", help="plane tilt about x, deg")] = 0.0,
    tilt_y_deg: Annotated[float, typer.Option("--tilt-y", help="plane tilt about y, deg")] = 0.0,
    scene: Annotated[str, typer.Option(help="'plane' or a mesh file (.ply/.obj), metres")] = "plane",
    temperature_c: Annotated[float, typer.Option("--temperature", help="module temperature, degC")] = 25.0,
    reflectivity: Annotated[float, typer.Option(help="target albedo (0..1)")] = 0.8,
    ambient_w_m2: Annotated[float, typer.Option("--ambient", help="ambient irradiance, W/m^2")] = 0.0,
    integration_time_us: Annotated[Optional[float], typer.Option(  # noqa: UP007
        "--integration-time-us", help="exposure per raw sample, us (default: automatic)")] = None,
    seed: Annotated[Optional[int], typer.Option(help="noise seed (default: config seed)")] = None,  # noqa: UP007
    overwrite: OverwriteOpt = False,
) -> None:
    """Simulate one raw frame (n_freq, 4, H, W) in DN of a plane or a mesh."""
    from tofeval.conditions import Conditions
    from tofeval.io import save_raw
    from tofeval.simulate import Simulator, auto_exposure

    cfg = _load(config)
    if light is not None:
        if light not in ("spots", "flood"):
            raise InputError("--light", None, f"{light!r} is not 'spots' or 'flood'")
        cfg = cfg.with_light(light)
    try:
        cond = Conditions(distance_m=distance_m, tilt_x_deg=tilt_x_deg, tilt_y_deg=tilt_y_deg,
                          temperature_c=temperature_c, reflectivity=reflectivity,
                          ambient_w_m2=ambient_w_m2, scene=scene,
                          integration_time_s=(integration_time_us or 1000.0) * 1e-6)
    except ValueError as e:
        raise InputError("command line", None, str(e)) from None
    sim = Simulator(cfg, scene_base=Path.cwd())
    if integration_time_us is None:
        _, cond = auto_exposure(sim, cond)
    frame = sim.frame(cond, seed=cfg.seed if seed is None else seed)
    meta = {"illumination": cfg.light.kind, "conditions": cond.to_row(),
            "emitter_offset_m": list(map(float, frame.emitter_m))}
    save_raw(out, frame.raw, frequencies_hz=cfg.sensor.frequencies_hz, meta=meta,
             overwrite=overwrite)
    _err(f"wrote {out}: {cfg.light.kind}, {cond.scene} at {distance_m} m, "
         f"t_int {cond.integration_time_s * 1e6:.1f} us")


# Command groups that live in their own modules; each defines ``register(app)`` and keeps its
# heavy imports inside the commands.
_COMMAND_MODULES: tuple[str, ...] = ()


def _register_commands() -> None:
    import importlib

    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(app)


_register_commands()


def main() -> None:
    """Console entry point: one-line errors with exit code 2, Ctrl-C exits 130."""
    try:
        app(standalone_mode=False)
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
        # click's usage errors (typer vendors click: duck-type them) show their own one line
        if callable(getattr(e, "show", None)) and isinstance(getattr(e, "exit_code", None), int):
            e.show()
            sys.exit(e.exit_code)
        raise


if __name__ == "__main__":
    main()

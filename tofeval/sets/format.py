"""The measurement-set format, version 1: read lazily, write atomically.

A measurement set is a folder holding ``camera.json`` (the camera, once), ``captures.csv`` (one row
per frame and the conditions it was taken under), ``frames/*.npz`` (the raw frames) and optional
``scenes/*.ply`` meshes. The contract is ``docs/measurement-format.md``; this module implements it
exactly and extends it only where the document is silent (stated below). Unknown keys of
``camera.json`` and unknown columns of ``captures.csv`` are kept (as ``CameraInfo.extra`` and as
string columns) and written back unchanged; they are never an error.

This is an edge module: it is the one place in tofeval that reads and writes measurement sets.
Every refusal raises :class:`tofeval.errors.InputError` whose one-line message names the file
(``<set>/captures.csv``, ``<set>/frames/f0003.npz``) and the field (key, column or ``raw``). No
other exception comes out of reading a set, whatever the bytes on disk. ``row N`` in a message
counts the data rows of ``captures.csv`` from 1 (the header is not counted, blank lines skipped).

Raw frames have shape ``(n_freq, 4, height, width)`` in DN; axis 0 follows
``CameraInfo.frequencies_hz``, axis 1 holds ``S_k = B + A cos(phi - theta_k)`` at
``theta_k = 0, 90, 180, 270`` degrees. The reader returns float64 (exact for every integer DN up to
2**53 and for float32 frames) and can return the stored dtype on request.

Extensions to the document (it is silent on these):

- ``captures.csv`` may start with a UTF-8 byte-order mark; surrounding spaces in header names are
  ignored; a repeated header name is refused (it would be ambiguous).
- Numeric condition columns must be finite; ``integration_time_us`` must be positive,
  ``reflectivity`` and ``ambient_w_m2`` non-negative, ``temperature_c`` a module's temperature
  (from absolute zero to ``tofeval.config.MAX_MODULE_TEMPERATURE_C``); ``frame`` is an integer
  ``>= 0`` (``"2.0"`` is accepted as 2). ``distance_m`` is optional for mesh scenes (NaN when
  absent).
- Paths in ``file`` and ``scene`` are relative to the set; ``..`` components and absolute paths are
  refused; backslashes are read as separators (sets written on Windows).
- ``distortion`` may hold 4, 5, 8, 12 or 14 coefficients (OpenCV's lengths); the default is 5 zeros.
- A repeated top-level key in ``camera.json`` is refused (JSON parsers would silently keep one).
"""

from __future__ import annotations

import csv
import io
import json
import math
import operator
import os
import re
import shutil
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from tofeval.camera import Intrinsics
from tofeval.conditions import CATALOG_COLUMNS, Conditions
from tofeval.config import temperature_problem
from tofeval.errors import InputError
from tofeval.io import new_partial_folder, swap_folder, write_error

__all__ = [
    "CAMERA_KEYS",
    "CAPTURE_COLUMNS",
    "CONDITION_COLUMNS",
    "FORMAT",
    "CameraInfo",
    "MeasurementSet",
    "check_set",
    "read_camera",
    "read_set",
    "refuse_existing",
    "write_set",
]

FORMAT = "tofeval.measurements/1"
"""The value of ``camera.json["format"]`` that this module reads and writes."""

CAMERA_KEYS = (
    "width", "height", "fx", "fy", "cx", "cy", "distortion", "frequencies_hz", "illumination",
    "emitter_offset_m", "full_scale_dn", "tap_phases_deg", "psf_sigma_px",
)
"""Documented keys of ``camera.json`` besides ``format``, in the document's order."""

_REQUIRED_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "frequencies_hz",
                         "illumination")
_ILLUMINATIONS = ("spots", "flood")
#: the phase offset of each sample along a frame's axis 1 that the pipeline reads
CANONICAL_TAP_PHASES_DEG = (0.0, 90.0, 180.0, 270.0)
_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)

CONDITION_COLUMNS = (
    "distance_m", "tilt_x_deg", "tilt_y_deg", "temperature_c", "integration_time_us",
    "reflectivity", "ambient_w_m2", "delay_ns", "material",
)
"""The documented condition columns of ``captures.csv``."""

CAPTURE_COLUMNS = ("capture_id", "file", "scene", *CONDITION_COLUMNS[:-1], "frame", "material")
"""Every documented column of ``captures.csv``, in the document's order."""

_REQUIRED_COLUMNS = ("capture_id", "file", "scene")
_FLOAT_DEFAULTS = Conditions.column_defaults()  # the format's documented defaults
_FLOAT_COLUMNS = ("distance_m", *_FLOAT_DEFAULTS)
_STR_COLUMNS = ("capture_id", "file", "scene", "material")
_POSITIVE = ("integration_time_us",)
_NON_NEGATIVE = ("reflectivity", "ambient_w_m2")
_MAX_FRAME_INDEX = 2**31 - 1
_PLANE = "plane"
_RAW = "raw"
_RAW_SHAPE_DOC = "(n_freq, 4, height, width)"
_EXTRAS = ("depth_m", "amplitude")
_NEEDS_QUOTES = re.compile(r'[,"\r\n]')
_RESERVED_NAMES = ("camera.json", "captures.csv")
_WINDOWS_DEVICES = frozenset(
    ["CON", "PRN", "AUX", "NUL"] + [f"COM{i}" for i in range(1, 10)]
    + [f"LPT{i}" for i in range(1, 10)]
)


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------

def _show(value: object, limit: int = 60) -> str:
    """``repr`` of a value on one line, shortened to about ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _one_line(exc: BaseException) -> str:
    """The text of a foreign exception, whitespace collapsed to one line."""
    text = " ".join(str(exc).split())
    name = type(exc).__name__
    return f"{name}: {text}" if text else name


def _src(set_path: Path, rel: str) -> str:
    return f"{set_path}/{rel}"


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except (OSError, ValueError):
        return False


def _check_relative(rel: str, source: str, field_name: str, where: str) -> PurePosixPath:
    """A relative path inside the set as a POSIX path; refuse absolute paths and ``..``."""
    if rel.strip() == "":
        raise InputError(source, field_name, f"{where} is empty; must be a relative path")
    if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).anchor:
        raise InputError(source, field_name,
                         f"{where} is {_show(rel)}; an absolute path is not allowed, "
                         "paths are relative to the set folder")
    parts = [p for p in re.split(r"[\\/]", rel) if p not in ("", ".")]
    if ".." in parts:
        raise InputError(source, field_name,
                         f"{where} is {_show(rel)}; '..' would leave the set folder")
    if not parts:
        raise InputError(source, field_name, f"{where} is {_show(rel)}; not a file path")
    return PurePosixPath(*parts)


# --------------------------------------------------------------------------------------------
# camera.json
# --------------------------------------------------------------------------------------------

def _as_int(value: object, source: str, key: str, *, positive: bool) -> int:
    integral = (
        isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    ) or (isinstance(value, float | np.floating) and math.isfinite(value)
          and float(value).is_integer())
    if not integral:
        raise InputError(source, key, f"is {_show(value)}; must be an integer")
    out = int(value)
    if positive and out <= 0:
        raise InputError(source, key, f"is {out}; must be positive")
    return out


def _as_float(value: object, source: str, key: str, *, positive: bool = False) -> float:
    if not _is_number(value):
        raise InputError(source, key, f"is {_show(value)}; must be a number")
    try:
        out = float(value)
    except OverflowError:
        out = math.inf if value > 0 else -math.inf
    if not math.isfinite(out):
        raise InputError(source, key, f"is {out!r}; must be finite")
    if positive and out <= 0:
        raise InputError(source, key, f"is {out!r}; must be positive")
    return out


def _as_float_tuple(value: object, source: str, key: str, *, lengths: tuple[int, ...] | None,
                    positive: bool = False) -> tuple[float, ...]:
    if isinstance(value, str | bytes | Mapping) or not isinstance(value, Iterable):
        raise InputError(source, key, f"is {_show(value)}; must be a list of numbers")
    items = list(value)
    if lengths is not None and len(items) not in lengths:
        want = " or ".join(str(n) for n in lengths)
        raise InputError(source, key, f"has {len(items)} values; must have {want}")
    out = []
    for i, item in enumerate(items):
        out.append(_as_float(item, source, f"{key}[{i}]", positive=positive))
    return tuple(out)


def _copy_extra(extra: object, source: str) -> dict[str, Any]:
    """A deep copy of the unknown camera keys, refused unless it is a JSON-serialisable dict."""
    if not isinstance(extra, Mapping):
        raise InputError(source, "extra", f"is {_show(extra)}; must be a dict")
    bad = sorted(_show(k) for k in extra if not isinstance(k, str))
    if bad:
        raise InputError(source, "extra", f"has non-string key(s) {', '.join(bad)}")
    clash = sorted(k for k in extra if k in CAMERA_KEYS or k == "format")
    if clash:
        raise InputError(source, "extra", f"holds documented key(s) {clash}; pass them as fields")
    try:
        return json.loads(json.dumps(dict(extra)))
    except (TypeError, ValueError, RecursionError) as exc:
        raise InputError(source, "extra",
                         f"is not JSON-serialisable ({_one_line(exc)})") from None


def _normalise_camera(values: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Validate and normalise the documented camera fields; ``values`` holds all of them."""
    out: dict[str, Any] = {}
    out["width"] = _as_int(values["width"], source, "width", positive=True)
    out["height"] = _as_int(values["height"], source, "height", positive=True)
    out["fx"] = _as_float(values["fx"], source, "fx", positive=True)
    out["fy"] = _as_float(values["fy"], source, "fy", positive=True)
    out["cx"] = _as_float(values["cx"], source, "cx")
    out["cy"] = _as_float(values["cy"], source, "cy")
    out["distortion"] = _as_float_tuple(values["distortion"], source, "distortion",
                                        lengths=_DISTORTION_LENGTHS)
    freqs = _as_float_tuple(values["frequencies_hz"], source, "frequencies_hz", lengths=None,
                            positive=True)
    if not freqs:
        raise InputError(source, "frequencies_hz", "is empty; must list one or more frequencies")
    out["frequencies_hz"] = freqs
    illumination = values["illumination"]
    if not isinstance(illumination, str) or illumination not in _ILLUMINATIONS:
        raise InputError(source, "illumination",
                         f"is {_show(illumination)}; must be 'spots' or 'flood'")
    out["illumination"] = illumination
    out["emitter_offset_m"] = _as_float_tuple(values["emitter_offset_m"], source,
                                              "emitter_offset_m", lengths=(3,))
    fs = values["full_scale_dn"]
    out["full_scale_dn"] = None if fs is None else _as_float(fs, source, "full_scale_dn",
                                                             positive=True)
    taps = _as_float_tuple(values["tap_phases_deg"], source, "tap_phases_deg", lengths=(4,))
    tap_order(taps, source)  # refuses what is not an order of the four quadrature phases
    out["tap_phases_deg"] = taps
    psf = _as_float(values["psf_sigma_px"], source, "psf_sigma_px")
    if psf < 0:
        raise InputError(source, "psf_sigma_px", f"is {psf:g}; must be >= 0 (pixels)")
    out["psf_sigma_px"] = psf
    return out


def tap_order(tap_phases_deg: tuple[float, ...], source: str = "camera.json") -> tuple[int, ...]:
    """For each canonical phase 0, 90, 180, 270 degrees, the index along a stored frame's axis 1
    of the sample taken at it (``raw[:, order]`` is in the pipeline's order).

    The four phases must be the four quadrature phases in some order, each given modulo 360
    degrees (a sign flip is an order: ``[0, -90, 180, 90]`` is ``[0, 270, 180, 90]``); other
    phases are refused, since the pipeline's demodulation (``I = S1 - S3``, ``Q = S2 - S4``)
    and its saturation test read the samples one by one.

    >>> tap_order((0.0, 90.0, 180.0, 270.0))
    (0, 1, 2, 3)
    >>> tap_order((0.0, -90.0, 180.0, 90.0))  # the second tap lags: Q has the other sign
    (0, 3, 2, 1)
    """
    if len(tap_phases_deg) != 4 or not all(math.isfinite(float(p)) for p in tap_phases_deg):
        raise InputError(source, "tap_phases_deg",
                         f"is {list(tap_phases_deg)}; must be four finite phases in degrees")
    quarter = [round((float(p) % 360.0) / 90.0) % 4 for p in tap_phases_deg]
    exact = all(abs((float(p) % 360.0) - 90.0 * round((float(p) % 360.0) / 90.0)) < 1e-6
                for p in tap_phases_deg)
    if not exact or sorted(quarter) != [0, 1, 2, 3]:
        raise InputError(source, "tap_phases_deg",
                         f"is {list(tap_phases_deg)}; must be 0, 90, 180 and 270 degrees in "
                         "some order (each modulo 360); other tap phases are not supported")
    return tuple(quarter.index(k) for k in range(4))


@dataclass(frozen=True, kw_only=True)
class CameraInfo:
    """The camera of a measurement set, as in ``camera.json``.

    Parameters
    ----------
    width, height : int
        Sensor size in pixels.
    fx, fy, cx, cy : float
        Pinhole intrinsics in pixels (OpenCV convention, integer values at pixel centres).
    distortion : tuple of float
        OpenCV distortion coefficients ``(k1, k2, p1, p2, k3)`` (4, 5, 8, 12 or 14 values).
    frequencies_hz : tuple of float
        Modulation frequencies in Hz, in the order of the frames' first axis.
    illumination : {"spots", "flood"}
        The light source.
    emitter_offset_m : tuple of float
        Emitter position in the camera frame, in m.
    full_scale_dn : float or None
        Raw samples at or above it are saturated; None when unknown.
    tap_phases_deg : tuple of 4 float
        The phase offset of each stored sample along a frame's axis 1 (default 0, 90, 180,
        270); :meth:`MeasurementSet.frame` returns frames in that canonical order.
    psf_sigma_px : float
        Gaussian sigma (pixels) of the lens blur, 0 (the default) for a sharp lens. It says where
        a spot pixel's light comes from: through a sharp lens a pixel images its own surface
        point, through a blurred one partly the spot's centre
        (:func:`tofeval.camera.spot_light_origin`). Optional; written only when not 0.
    extra : dict
        Keys of ``camera.json`` that format 1 does not define, kept so that a rewrite preserves
        them. Must be JSON-serialisable; it is stored as a deep copy.

    Raises
    ------
    InputError
        With source ``"CameraInfo"`` for a value the format refuses.

    Examples
    --------
    >>> cam = CameraInfo(width=4, height=3, fx=5.0, fy=5.0, cx=1.5, cy=1.0,
    ...                  frequencies_hz=(1e8,), illumination="flood")
    >>> cam.intrinsics().shape
    (3, 4)
    >>> cam.distortion
    (0.0, 0.0, 0.0, 0.0, 0.0)
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    frequencies_hz: tuple[float, ...]
    illumination: str
    emitter_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    full_scale_dn: float | None = None
    tap_phases_deg: tuple[float, float, float, float] = CANONICAL_TAP_PHASES_DEG
    psf_sigma_px: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        source = "CameraInfo"
        values = {key: getattr(self, key) for key in CAMERA_KEYS}
        for key, value in _normalise_camera(values, source).items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "extra", _copy_extra(self.extra, source))

    @property
    def n_freq(self) -> int:
        """Number of modulation frequencies (the frames' first axis)."""
        return len(self.frequencies_hz)

    @property
    def tap_order(self) -> tuple[int, ...]:
        """Index of the stored sample at each canonical phase (:func:`tap_order`)."""
        return tap_order(self.tap_phases_deg, "CameraInfo")

    @property
    def frame_shape(self) -> tuple[int, int, int, int]:
        """``(n_freq, 4, height, width)``, the shape of every raw frame of the set."""
        return (self.n_freq, 4, self.height, self.width)

    def intrinsics(self) -> Intrinsics:
        """The pinhole camera model, :class:`tofeval.camera.Intrinsics`."""
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy,
                          tuple(self.distortion))

    def to_json_dict(self) -> dict[str, Any]:
        """The content of ``camera.json``: ``format`` first, documented keys, then ``extra``."""
        out: dict[str, Any] = {"format": FORMAT}
        for key in CAMERA_KEYS:
            value = getattr(self, key)
            if key == "tap_phases_deg" and value == CANONICAL_TAP_PHASES_DEG:
                continue  # optional: written only when the camera declares another order
            if key == "psf_sigma_px" and value == 0.0:
                continue  # optional: written only for a blurred lens
            out[key] = list(value) if isinstance(value, tuple) else value
        out.update(json.loads(json.dumps(self.extra)))
        return out

    @classmethod
    def from_json_dict(cls, data: object, /, *, source: str = "camera.json") -> CameraInfo:
        """Parse the object of a ``camera.json`` (format key included); refuse with InputError."""
        if not isinstance(data, Mapping):
            raise InputError(source, None,
                             f"is a JSON {type(data).__name__}; must be a JSON object")
        if "format" not in data:
            raise InputError(source, "format", f"missing required key; expected {FORMAT!r}")
        fmt = data["format"]
        if fmt != FORMAT or not isinstance(fmt, str):
            raise InputError(source, "format",
                             f"is {_show(fmt)}; this reader knows only {FORMAT!r}")
        for key in _REQUIRED_CAMERA_KEYS:
            if key not in data:
                raise InputError(source, key, "missing required key")
        values = {
            "distortion": (0.0, 0.0, 0.0, 0.0, 0.0),
            "emitter_offset_m": (0.0, 0.0, 0.0),
            "full_scale_dn": None,
            "tap_phases_deg": CANONICAL_TAP_PHASES_DEG,
            "psf_sigma_px": 0.0,
        }
        values.update({k: data[k] for k in CAMERA_KEYS if k in data})
        normal = _normalise_camera(values, source)
        extra = {k: v for k, v in data.items() if k not in CAMERA_KEYS and k != "format"}
        return cls(**normal, extra=_copy_extra(extra, source))


def read_camera(path: str | os.PathLike[str]) -> CameraInfo:
    """The camera of a measurement set: ``path`` is the set's folder or its ``camera.json``."""
    p = Path(path)
    return _read_camera(p.parent if p.name == "camera.json" and not _is_dir(p) else p)


def _reject_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            out.setdefault("\0duplicates", []).append(key)
        out[key] = value
    return out


def _read_camera(set_path: Path) -> CameraInfo:
    source = _src(set_path, "camera.json")
    file = set_path / "camera.json"
    text = _read_required_text(file, source)
    try:
        data = json.loads(text, object_pairs_hook=_reject_duplicate_keys)
    except (ValueError, RecursionError) as exc:
        raise InputError(source, None, f"malformed JSON ({_one_line(exc)})") from None
    if isinstance(data, dict):
        dups = data.pop("\0duplicates", None)
        if dups:
            raise InputError(source, dups[0], "key appears more than once")
        _strip_duplicate_markers(data)
    return CameraInfo.from_json_dict(data, source=source)


def _strip_duplicate_markers(obj: Any) -> None:
    """Nested objects keep their last value for a repeated key (kept extras, not documented)."""
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            item.pop("\0duplicates", None)
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


# --------------------------------------------------------------------------------------------
# captures.csv
# --------------------------------------------------------------------------------------------

def _parse_float_cell(cell: str, source: str, column: str, where: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise InputError(source, column, f"{where} is {_show(cell)}; not a number") from None
    if not math.isfinite(value):
        raise InputError(source, column, f"{where} is {value!r}; must be finite")
    return value


def _parse_frame_cell(cell: str, source: str, where: str) -> int:
    try:
        value = int(cell)
    except ValueError:
        try:
            number = float(cell)
        except ValueError:
            number = math.nan
        if not (math.isfinite(number) and number.is_integer()):
            raise InputError(source, "frame",
                             f"{where} is {_show(cell)}; must be an integer repeat index"
                             ) from None
        value = int(number)
    if not 0 <= value <= _MAX_FRAME_INDEX:
        raise InputError(source, "frame", f"{where} is {value}; must be in [0, {_MAX_FRAME_INDEX}]")
    return value


def _parse_captures(header: list[str], rows: Iterable[list[str]], source: str) -> pd.DataFrame:
    """Validate the cells of ``captures.csv`` (strings) into the documented typed DataFrame.

    Checks everything that does not touch the file system: columns, types, ranges, duplicate
    ids, plane distances, paths that stay inside the set.
    """
    names = [h.strip() for h in header]
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise InputError(source, name or "''", "column appears more than once in the header")
        seen.add(name)
    for name in _REQUIRED_COLUMNS:
        if name not in seen:
            raise InputError(source, name, "missing required column")
    index = {name: i for i, name in enumerate(names)}
    columns: dict[str, list[Any]] = {name: [] for name in CAPTURE_COLUMNS}
    extras = [name for name in names if name not in CAPTURE_COLUMNS]
    extra_cells: dict[str, list[str]] = {name: [] for name in extras}
    first_row_of: dict[str, int] = {}
    for n, row in enumerate(rows, start=1):
        if len(row) != len(names):
            raise InputError(source, None,
                             f"row {n} has {len(row)} fields; the header has {len(names)}")
        cell = {name: row[i] for name, i in index.items()}
        cid = cell["capture_id"]
        if cid.strip() == "":
            raise InputError(source, "capture_id", f"row {n} is empty; must be a unique string")
        where = f"row {n} (capture_id {_show(cid, 40)})"
        if cid in first_row_of:
            raise InputError(source, "capture_id",
                             f"{where} repeats the id of row {first_row_of[cid]}; must be unique")
        first_row_of[cid] = n
        _check_relative(cell["file"], source, "file", where)
        scene = cell["scene"]
        if scene != _PLANE:
            if scene.strip() == "":
                raise InputError(source, "scene",
                                 f"{where} is empty; must be 'plane' or a mesh path")
            _check_relative(scene, source, "scene", where)
        for name in _FLOAT_COLUMNS:
            text = cell.get(name, "")
            if name == "distance_m":
                if scene == _PLANE and name not in cell:
                    raise InputError(source, name,
                                     f"missing column; required because {where} is a plane")
                if text.strip() == "":
                    if scene == _PLANE:
                        raise InputError(source, name,
                                         f"{where} is empty; required for a plane scene")
                    value = math.nan
                else:
                    value = _parse_float_cell(text, source, name, where)
                    if scene == _PLANE and value <= 0:
                        raise InputError(source, name,
                                         f"{where} is {value!r}; must be positive for a plane")
            else:
                if text.strip() == "":
                    value = _FLOAT_DEFAULTS[name]
                else:
                    value = _parse_float_cell(text, source, name, where)
                    if name in _POSITIVE and value <= 0:
                        raise InputError(source, name, f"{where} is {value!r}; must be positive")
                    if name in _NON_NEGATIVE and value < 0:
                        raise InputError(source, name,
                                         f"{where} is {value!r}; must not be negative")
                    if name == "temperature_c" and temperature_problem(value) is not None:
                        raise InputError(source, name, f"{where}: {temperature_problem(value)}")
            columns[name].append(value)
        text = cell.get("frame", "")
        columns["frame"].append(0 if text.strip() == "" else _parse_frame_cell(text, source, where))
        for name in _STR_COLUMNS:
            columns[name].append(cell.get(name, ""))
        for name in extras:
            extra_cells[name].append(cell[name])
    if not first_row_of:  # every row has an id (checked above)
        raise InputError(source, None, "has no rows: a measurement set needs at least one capture")
    frame = pd.DataFrame(
        {name: pd.Series(columns[name], dtype=_dtype_of(name)) for name in CAPTURE_COLUMNS}
    )
    for name in extras:
        frame[name] = pd.Series(extra_cells[name], dtype="str")
    return frame


def _dtype_of(column: str) -> str:
    if column in _FLOAT_COLUMNS:
        return "float64"
    if column == "frame":
        return "int64"
    return "str"


def _read_required_text(file: Path, source: str) -> str:
    """A set's required text file as UTF-8 (a byte-order mark allowed)."""
    if not _is_file(file):
        raise InputError(source, None, "missing required file")
    try:
        text = file.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(source, None, f"cannot be read as UTF-8 ({_one_line(exc)})") from None
    return text


#: captures.csv is read as a stream, within these bounds (a lying or damaged file is refused
#: in bounded memory and time, one line naming the file): at most this many captures (rows;
#: holding them takes ~0.5 kB each) ...
MAX_CAPTURES = 250_000
#: ... lines of at most this many characters (a cell is at most the csv module's
#: ``field_size_limit``, 131072 characters, even across lines: a longer cell on a line within
#: this bound is refused by it) ...
MAX_CSV_LINE_CHARS = 1 << 21
#: ... and a file of at most this many bytes (checked before anything is read)
MAX_CAPTURES_CSV_BYTES = MAX_CAPTURES * 4096


def _bounded_lines(stream: io.TextIOBase, source: str) -> Iterator[str]:
    """The lines of a text stream, each at most ``MAX_CSV_LINE_CHARS`` (else one InputError)."""
    n = 0
    while True:
        line = stream.readline(MAX_CSV_LINE_CHARS + 1)
        if not line:
            return
        n += 1
        if len(line) > MAX_CSV_LINE_CHARS:
            raise InputError(source, None, f"line {n} is longer than {MAX_CSV_LINE_CHARS} "
                             "characters (a huge cell or a damaged file)")
        yield line


def _csv_records(stream: io.TextIOBase, source: str) -> Iterator[list[str]]:
    """Non-empty CSV records of a stream: the header, then at most ``MAX_CAPTURES`` rows."""
    count = 0
    try:
        for record in csv.reader(_bounded_lines(stream, source), strict=True):
            if not record:
                continue
            count += 1
            if count > MAX_CAPTURES + 1:
                raise InputError(source, None, f"has more than {MAX_CAPTURES} rows; a set "
                                 f"holds at most {MAX_CAPTURES} captures")
            yield record
    except csv.Error as exc:
        raise InputError(source, None, f"malformed CSV ({_one_line(exc)})") from None
    except UnicodeDecodeError as exc:
        raise InputError(source, None, f"cannot be read as UTF-8 ({_one_line(exc)})") from None


def _read_captures_csv(file: Path, source: str) -> pd.DataFrame:
    """``captures.csv`` streamed into :func:`_parse_captures` (bounded: ``MAX_CAPTURES``)."""
    if not _is_file(file):
        raise InputError(source, None, "missing required file")
    try:
        size = file.stat().st_size
        if size > MAX_CAPTURES_CSV_BYTES:
            raise InputError(source, None, f"is {size} bytes; a captures.csv of at most "
                             f"{MAX_CAPTURES} captures is at most {MAX_CAPTURES_CSV_BYTES}")
        with open(file, "rb") as raw, \
                io.TextIOWrapper(raw, encoding="utf-8-sig", newline="") as stream:
            # a first pass through the csv module alone (C, fast) bounds the rows and lines
            # before any cell is validated: 10^7 rows are refused at row 250001 in a second
            for _ in _csv_records(stream, source):
                pass
            stream.seek(0)
            records = _csv_records(stream, source)
            header = next(records, None)
            if header is None:
                raise InputError(source, None, "is empty; needs a header row and one row per "
                                 "frame")
            return _parse_captures(header, records, source)
    except OSError as exc:
        raise InputError(source, None, f"cannot be read ({_one_line(exc)})") from None


# --------------------------------------------------------------------------------------------
# frames/*.npz
# --------------------------------------------------------------------------------------------

def _check_dtype(dtype: np.dtype, source: str, key: str) -> None:
    if dtype.kind not in "iuf" or dtype.hasobject or dtype.fields is not None:
        raise InputError(source, key,
                         f"has dtype {_show(str(dtype))}; must be integer or float (DN)")


def _check_raw(raw: NDArray[Any], expected: tuple[int, ...], source: str) -> None:
    """Refuse a raw frame of the wrong dtype, shape, or with non-finite samples."""
    _check_dtype(raw.dtype, source, _RAW)
    if raw.shape != expected:
        raise InputError(source, _RAW,
                         f"shape {raw.shape} is not (n_freq, 4, height, width) = {expected}")
    if raw.dtype.kind == "f":
        bad = ~np.isfinite(raw)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InputError(source, _RAW,
                             f"{int(bad.sum())} non-finite sample(s), first at {list(first)}: "
                             f"{float(raw[first])!r}")


def _read_npz_member(file: Path, key: str, source: str, *,
                     shapes: tuple[tuple[int, ...], ...], shape_doc: str,
                     required: bool = True,
                     header_only: bool = False) -> tuple[np.dtype, NDArray[Any] | None] | None:
    """Read one array of an .npz as ``(stored dtype, array)``, checking its header first.

    The header's dtype and shape are checked against ``shapes`` before any data is read, so a
    damaged header never makes the reader allocate the memory it announces. Objects (pickles)
    are refused, as ``np.load(..., allow_pickle=False)`` would. The zip CRC is verified because
    the whole member is read. Returns None when the member is absent and not ``required``; the
    array is None when ``header_only``.
    """
    member = f"{key}.npy"
    try:
        with zipfile.ZipFile(file) as archive:
            names = archive.namelist()
            if member not in names:
                if not required:
                    return None
                held = sorted(n.removesuffix(".npy") for n in names)
                raise InputError(source, key,
                                 f"missing required array; the archive holds {_show(held)}")
            info = archive.getinfo(member)
            with archive.open(info) as stream:
                version = np.lib.format.read_magic(stream)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
                elif version in ((2, 0), (3, 0)):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
                else:
                    raise InputError(source, key, f"unsupported .npy format version {version}")
                _check_dtype(dtype, source, key)
                shape = tuple(int(s) for s in shape)
                if shape not in shapes:
                    want = " or ".join(str(s) for s in shapes)
                    raise InputError(source, key, f"shape {shape} is not {shape_doc} = {want}")
                if header_only:
                    return dtype, None
                count = math.prod(shape)
                nbytes = count * dtype.itemsize
                left = info.file_size - stream.tell()
                if left != nbytes:
                    raise InputError(source, key,
                                     f"holds {left} data bytes; shape {shape} of {dtype} needs "
                                     f"{nbytes}")
                data = stream.read(nbytes + 1)
        if len(data) != nbytes:
            raise InputError(source, key, f"holds {len(data)} data bytes; needs {nbytes}")
        array = np.frombuffer(data, dtype=dtype, count=count).reshape(
            shape, order="F" if fortran else "C"
        )
        return dtype, array.astype(dtype.newbyteorder("="), copy=True)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(source, None, "frame file does not exist (any more)") from None
    except Exception as exc:  # zipfile, zlib, numpy's header parser, OS: all mean a bad file
        raise InputError(source, key, f"not a readable .npz ({_one_line(exc)})") from None


# --------------------------------------------------------------------------------------------
# the set
# --------------------------------------------------------------------------------------------

class MeasurementSet:
    """A measurement set on disk: the camera, the captures table, and frames read on demand.

    Obtain one with :func:`read_set` (or :func:`check_set`, :func:`write_set`); the constructor
    itself checks nothing. Frames are read one at a time when asked for, so memory does not grow
    with the number of captures.

    Attributes
    ----------
    path : Path
        The set's folder, as given to :func:`read_set`.
    camera : CameraInfo
        The content of ``camera.json``.
    captures : pandas.DataFrame
        One row per frame (index 0..n-1): every documented column, optional ones filled with
        their default (float64 numeric columns, int64 ``frame``, str ``capture_id``, ``file``,
        ``scene``, ``material``; ``distance_m`` NaN for mesh rows without one), then any unknown
        columns as str. Treat it as read-only.
    """

    condition_columns: tuple[str, ...] = CONDITION_COLUMNS
    """The documented condition columns (``distance_m`` ... ``material``)."""

    def __init__(self, path: Path, camera: CameraInfo, captures: pd.DataFrame, /) -> None:
        self.path = Path(path)
        self.camera = camera
        self.captures = captures
        self._files = [self.path / _os_rel(f) for f in captures["file"]]
        self._file_labels = list(captures["file"])
        self._scenes = [None if s == _PLANE else self.path / _os_rel(s)
                        for s in captures["scene"]]
        self._positions = {cid: i for i, cid in enumerate(captures["capture_id"])}

    def __len__(self) -> int:
        return len(self.captures)

    def __repr__(self) -> str:
        cam = self.camera
        return (f"MeasurementSet({str(self.path)!r}, {len(self)} captures, "
                f"{cam.n_freq} frequencies, {cam.width}x{cam.height}, {cam.illumination})")

    def _position(self, key: int | str) -> int:
        if isinstance(key, str):
            if key not in self._positions:
                raise InputError(str(self.path), "capture_id",
                                 f"no capture {_show(key)} in the set")
            return self._positions[key]
        if isinstance(key, bool | np.bool_):
            raise InputError(str(self.path), "index", f"is {key!r}; must be an int or a capture_id")
        try:
            i = operator.index(key)
        except TypeError:
            raise InputError(str(self.path), "index",
                             f"is {_show(key)}; must be an int or a capture_id") from None
        if not 0 <= i < len(self):
            raise InputError(str(self.path), "index",
                             f"is {i}; the set has {len(self)} captures (0..{len(self) - 1})")
        return i

    def _frame_source(self, i: int) -> str:
        return _src(self.path, self._file_labels[i])

    def frame(self, key: int | str, /, *, as_stored: bool = False) -> NDArray[Any]:
        """Read and validate one raw frame.

        Parameters
        ----------
        key : int or str
            Row position (0-based) or ``capture_id``.
        as_stored : bool
            Return the frame as stored in the file: its dtype (native byte order) and its
            samples' order, instead of float64 in the canonical 0, 90, 180, 270 degree order
            (``camera.json``'s ``tap_phases_deg`` applied).

        Returns
        -------
        ndarray of shape (n_freq, 4, height, width)
            Raw samples in DN, float64 unless ``as_stored``.

        Raises
        ------
        InputError
            Missing or corrupt file, no ``raw`` array, wrong shape or dtype, non-finite samples.
        """
        i = self._position(key)
        source = self._frame_source(i)
        expected = self.camera.frame_shape
        found = _read_npz_member(self._files[i], _RAW, source, shapes=(expected,),
                                 shape_doc=_RAW_SHAPE_DOC)
        assert found is not None and found[1] is not None
        raw = found[1]
        _check_raw(raw, expected, source)
        if as_stored:
            return raw
        order = self.camera.tap_order
        raw = raw if order == (0, 1, 2, 3) else raw[:, list(order)]
        return raw.astype(np.float64, copy=False)

    def raw_dtype(self, key: int | str, /) -> np.dtype:
        """The dtype a frame is stored in (``int16``, ``float32``, ...), from its header only."""
        i = self._position(key)
        found = _read_npz_member(self._files[i], _RAW, self._frame_source(i),
                                 shapes=(self.camera.frame_shape,), shape_doc=_RAW_SHAPE_DOC,
                                 header_only=True)
        assert found is not None
        return found[0]

    def frame_extras(self, key: int | str, /) -> dict[str, NDArray[np.float64]]:
        """What the camera itself reported (``depth_m``, ``amplitude``), when the frame holds it.

        Returns
        -------
        dict of str to ndarray of shape (height, width) or (n_freq, height, width)
            Float64 arrays for the optional arrays present (NaN allowed: invalid pixels).
        """
        i = self._position(key)
        source = self._frame_source(i)
        cam = self.camera
        shapes = ((cam.height, cam.width), (cam.n_freq, cam.height, cam.width))
        out = {}
        for name in _EXTRAS:
            found = _read_npz_member(self._files[i], name, source, shapes=shapes,
                                     shape_doc="(height, width) or (n_freq, height, width)",
                                     required=False)
            if found is not None:
                out[name] = found[1].astype(np.float64)
        return out

    def iter_frames(self) -> Iterator[tuple[pd.Series, NDArray[np.float64]]]:
        """Lazily yield ``(row, raw)`` for every capture in order, one frame in memory at a time."""
        for i in range(len(self)):
            yield self.captures.iloc[i], self.frame(i)

    def scene_path(self, key: int | str, /) -> Path | None:
        """The mesh file of a capture, or None for a plane."""
        return self._scenes[self._position(key)]

    def varying_conditions(self) -> list[str]:
        """The condition columns that take more than one value in the set."""
        return [c for c in self.condition_columns
                if self.captures[c].nunique(dropna=False) > 1]

    def repeat_groups(self) -> pd.Series:
        """Group id (0, 1, ... in order of first appearance) of every row.

        Rows share a group when they share the scene and every condition column (and the extra
        columns that catalog effects read, ``tofeval.conditions.CATALOG_COLUMNS``: the time
        since power-on, a velocity), and differ at most in ``frame``: they are repeats of one
        condition (the noise floor comes from them).

        Returns
        -------
        pandas.Series of int64, indexed like ``captures``, named ``"repeat_group"``.
        """
        keys = ["scene", *self.condition_columns,
                *(c for c in CATALOG_COLUMNS if c in self.captures.columns)]
        groups = self.captures.groupby(keys, sort=False, dropna=False).ngroup()
        return groups.astype(np.int64).rename("repeat_group")


def _os_rel(rel: str) -> Path:
    return Path(*[p for p in re.split(r"[\\/]", rel) if p not in ("", ".")])


def read_set(path: str | os.PathLike[str]) -> MeasurementSet:
    """Open a measurement set, checking eagerly everything that is cheap.

    Checks ``camera.json`` and ``captures.csv`` completely (keys, columns, types, duplicate ids,
    plane distances) and that every frame and scene file exists. Frame contents are checked when
    a frame is read (:meth:`MeasurementSet.frame`) or by :func:`check_set`.

    Parameters
    ----------
    path : str or PathLike
        The set's folder.

    Returns
    -------
    MeasurementSet

    Raises
    ------
    InputError
        For every refusal of the format; the message names the file and the field.
    """
    set_path = Path(path)
    if not _is_dir(set_path):
        what = "does not exist" if not set_path.exists() else "is not a folder"
        raise InputError(str(set_path), None, f"{what}; a measurement set is a folder")
    camera = _read_camera(set_path)
    source = _src(set_path, "captures.csv")
    captures = _read_captures_csv(set_path / "captures.csv", source)
    _check_files_exist(set_path, captures, source)
    return MeasurementSet(set_path, camera, captures)


def _check_files_exist(set_path: Path, captures: pd.DataFrame, source: str) -> None:
    for n, (cid, file, scene) in enumerate(
        zip(captures["capture_id"], captures["file"], captures["scene"], strict=True), start=1
    ):
        where = f"row {n} (capture_id {_show(cid, 40)})"
        if not _is_file(set_path / _os_rel(file)):
            raise InputError(source, "file", f"{where} names {_show(file)}, which does not exist")
        if scene != _PLANE and not _is_file(set_path / _os_rel(scene)):
            raise InputError(source, "scene",
                             f"{where} names {_show(scene)}, a scene file that does not exist")


def check_set(path: str | os.PathLike[str], *, validate_frames: bool = True) -> MeasurementSet:
    """:func:`read_set`, then (``validate_frames``) read every frame once, lazily.

    Raises
    ------
    InputError
        The first refusal met: the set's files, or the first bad frame in row order.
    """
    measurement_set = read_set(path)
    if validate_frames:
        for i in range(len(measurement_set)):
            measurement_set.frame(i)
            measurement_set.frame_extras(i)
    return measurement_set


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------

def _cell(value: object) -> str:
    """One CSV cell: floats by ``repr`` (shortest exact round trip), missing values empty."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        return "" if math.isnan(value) else repr(float(value))
    if np.ndim(value) == 0 and pd.isna(value):
        return ""
    return str(value)


def _sanitise(capture_id: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]", "_", capture_id)[:100].lstrip(".") or "_"
    if name.split(".")[0].upper() in _WINDOWS_DEVICES:
        name = "_" + name
    return name


def _default_files(ids: list[str], given: list[str]) -> list[str]:
    taken = {g.lower() for g in given if g}
    out = []
    for cid, file in zip(ids, given, strict=True):
        if file:
            out.append(file)
            continue
        stem = _sanitise(cid)
        candidate, k = f"frames/{stem}.npz", 1
        while candidate.lower() in taken:
            candidate, k = f"frames/{stem}-{k}.npz", k + 1
        taken.add(candidate.lower())
        out.append(candidate)
    return out


def _captures_table(captures: pd.DataFrame | Iterable[Mapping[str, Any]],
                    source: str) -> tuple[list[str], list[list[str]]]:
    """The captures given to :func:`write_set` as CSV cells (header, rows), defaults filled."""
    if isinstance(captures, pd.DataFrame):
        table = captures.reset_index(drop=True)
    else:
        try:
            table = pd.DataFrame(list(captures))
        except (TypeError, ValueError) as exc:
            raise InputError("captures", None,
                             f"must be a DataFrame or a list of dicts ({_one_line(exc)})"
                             ) from None
    names = [str(c) for c in table.columns]
    if len(set(names)) != len(names):
        raise InputError(source, None, f"repeated column names in {_show(names)}")
    table.columns = names
    if "capture_id" not in table.columns:
        raise InputError(source, "capture_id", "missing required column")
    ids = [_cell(v) for v in table["capture_id"]]
    given = [_cell(v) for v in table["file"]] if "file" in table.columns else [""] * len(table)
    table = table.assign(capture_id=ids, file=_default_files(ids, given))
    header = list(CAPTURE_COLUMNS) + [c for c in names if c not in CAPTURE_COLUMNS]
    present = [c for c in header if c in table.columns]
    rows = [[_cell(v) for v in record] for record in table[present].itertuples(index=False)]
    if present != header:
        # Absent optional columns: empty cells, so the parser fills the documented default.
        positions = [present.index(c) if c in present else -1 for c in header]
        rows = [[row[p] if p >= 0 else "" for p in positions] for row in rows]
    return header, rows


def _camera_text(camera: CameraInfo) -> str:
    """``camera.json`` as in the format document: one key per line, values compact."""
    items = [f"  {json.dumps(k, ensure_ascii=False)}: {json.dumps(v, ensure_ascii=False)}"
             for k, v in camera.to_json_dict().items()]
    return "{\n" + ",\n".join(items) + "\n}\n"


def _csv_field(text: str) -> str:
    """RFC 4180 quoting: a field holding a comma, quote, CR or LF is quoted, quotes doubled.

    (``csv.writer`` with a ``"\\n"`` line terminator leaves a lone CR unquoted, which its own
    reader then splits on; hence this small writer.)
    """
    if _NEEDS_QUOTES.search(text):
        return '"' + text.replace('"', '""') + '"'
    return text


def _write_csv(file: Path, captures: pd.DataFrame) -> None:
    with open(file, "w", encoding="utf-8", newline="") as stream:
        stream.write(",".join(_csv_field(str(c)) for c in captures.columns) + "\n")
        for record in captures.itertuples(index=False):
            stream.write(",".join(_csv_field(_cell(v)) for v in record) + "\n")


def _frames_source(frames: Iterable[Any] | Callable[[int], Any], n: int) -> Iterator[Any]:
    if callable(frames):
        return (frames(i) for i in range(n))
    if isinstance(frames, Iterable):
        return iter(frames)
    raise InputError("frames", None,
                     f"is {type(frames).__name__}; must be an iterable of arrays or a callable")


def _write_frames(root: Path, set_path: Path, camera: CameraInfo, captures: pd.DataFrame,
                  frames: Iterable[Any] | Callable[[int], Any], *, compress: bool) -> None:
    save = np.savez_compressed if compress else np.savez
    source_iter = _frames_source(frames, len(captures))
    for i, rel in enumerate(captures["file"]):
        try:
            item = next(source_iter)
        except StopIteration:
            raise InputError("frames", None,
                             f"gave {i} frame(s) for {len(captures)} captures") from None
        source = _src(set_path, rel)
        raw = np.asarray(item)
        _check_raw(raw, camera.frame_shape, source)
        target = root / _os_rel(rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(target, "wb") as stream:
            save(stream, raw=raw)
        del item, raw
    if not callable(frames):
        sentinel = object()
        if next(source_iter, sentinel) is not sentinel:
            raise InputError("frames", None, f"gave more frames than the {len(captures)} captures")


def write_set(
    path: str | os.PathLike[str],
    camera: CameraInfo,
    captures: pd.DataFrame | Iterable[Mapping[str, Any]],
    frames: Iterable[Any] | Callable[[int], Any],
    *,
    overwrite: bool = False,
    compress: bool = True,
    scenes: Mapping[str, str | os.PathLike[str]] | None = None,
) -> MeasurementSet:
    """Write a measurement set atomically and return it, read back.

    Everything is built in a temporary sibling folder, which is then renamed to ``path``. With
    ``overwrite`` an existing set is moved aside first and removed only after the new one is in
    place (a failure in between puts the old one back). If anything fails, ``path`` is left as it
    was and the temporary folder is removed; the exception propagates (frame-generator errors
    unchanged).

    Parameters
    ----------
    path : str or PathLike
        The set's folder; its parent is created if needed.
    camera : CameraInfo
        Written to ``camera.json`` with ``"format": "tofeval.measurements/1"``; its ``extra``
        keys follow the documented ones.
    captures : pandas.DataFrame or list of dict
        One row per frame. ``capture_id`` and ``scene`` are required, ``distance_m`` for planes;
        ``file`` defaults to ``frames/<capture_id>.npz`` (sanitised, unique); empty/NaN cells and
        absent optional columns get the documented defaults. Every documented column is written,
        then the unknown ones as given. Floats are written with ``repr``, which round-trips
        exactly.
    frames : iterable of array_like, or callable(int) -> array_like
        Raw frames ``(n_freq, 4, height, width)``, integer or float DN, in row order; consumed one
        at a time and written in their own dtype.
    overwrite : bool
        Replace an existing set at ``path``. A folder that is not a measurement set (no
        ``camera.json``) and is not empty is never replaced.
    compress : bool
        Deflate the .npz files (``np.savez_compressed``) or store them (``np.savez``).
    scenes : mapping of str to path, optional
        Scene files to copy into the set: key is the relative path that ``captures['scene']``
        names (for example ``"scenes/room.ply"``), value the source file.

    Returns
    -------
    MeasurementSet
        :func:`read_set` of the new set.

    Raises
    ------
    InputError
        Bad camera, captures, frames or scenes, or ``path`` exists without ``overwrite``.
    """
    set_path = Path(path)
    csv_source = _src(set_path, "captures.csv")
    if not isinstance(camera, CameraInfo):
        raise InputError("camera", None, f"is {type(camera).__name__}; must be a CameraInfo")
    refuse_existing(set_path, overwrite=overwrite)
    header, rows = _captures_table(captures, csv_source)
    table = _parse_captures(header, rows, csv_source)
    copies = _scene_copies(set_path, table, scenes, csv_source)
    _refuse_clashes(table, copies, csv_source)

    try:
        set_path.parent.mkdir(parents=True, exist_ok=True)
        root = new_partial_folder(set_path.parent, f".{set_path.name}.tmp-")
    except OSError as exc:
        raise write_error(set_path, exc) from None
    try:
        (root / "camera.json").write_text(_camera_text(camera), encoding="utf-8")
        _write_csv(root / "captures.csv", table)
        for rel, source_file in copies.items():
            target = root / _os_rel(rel)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source_file, target)
        _write_frames(root, set_path, camera, table, frames, compress=compress)
        swap_folder(root, set_path, overwrite=overwrite)
    except BaseException as exc:
        shutil.rmtree(root, ignore_errors=True)
        if isinstance(exc, OSError):  # disk full, read-only: nothing of the new set is left
            raise write_error(set_path, exc) from None
        raise
    return read_set(set_path)


def refuse_existing(set_path: str | os.PathLike[str], *, overwrite: bool) -> None:
    """Refuse ``set_path`` as a place to write a set, before any work: an existing path without
    ``overwrite``; with it, anything but a measurement set or an empty folder (what
    :func:`write_set` refuses first; a command that reads a lot before writing calls it early)."""
    set_path = Path(set_path)
    if not (set_path.exists() or set_path.is_symlink()):
        return
    if not overwrite:
        raise InputError(str(set_path), None, "already exists; pass overwrite=True "
                         "(--overwrite on the command line) to replace it")
    if not set_path.is_dir():
        raise InputError(str(set_path), None, "exists and is not a folder; refusing to replace it")
    if not (set_path / "camera.json").is_file() and any(set_path.iterdir()):
        raise InputError(str(set_path), None,
                         "is a non-empty folder without camera.json (not a measurement set); "
                         "refusing to replace it")


def _scene_copies(set_path: Path, table: pd.DataFrame,
                  scenes: Mapping[str, str | os.PathLike[str]] | None,
                  csv_source: str) -> dict[str, Path]:
    scenes = {} if scenes is None else dict(scenes)
    copies: dict[str, Path] = {}
    for rel, source_file in scenes.items():
        if not isinstance(rel, str):
            raise InputError("scenes", None, f"key {_show(rel)} must be a relative path string")
        _check_relative(rel, "scenes", rel, "the key")
        source_path = Path(source_file)
        if not source_path.is_file():
            raise InputError("scenes", rel, f"source file {str(source_path)!r} does not exist")
        copies[rel] = source_path
    for n, (cid, scene) in enumerate(zip(table["capture_id"], table["scene"], strict=True), 1):
        if scene != _PLANE and scene not in copies:
            raise InputError(csv_source, "scene",
                             f"row {n} (capture_id {_show(cid, 40)}) names {_show(scene)}; "
                             "give its source file in scenes=")
    return copies


def _refuse_clashes(table: pd.DataFrame, copies: Mapping[str, Path], csv_source: str) -> None:
    owner: dict[str, str] = {name: "the set itself" for name in _RESERVED_NAMES}
    for rel in copies:
        owner[str(_os_rel(rel)).lower()] = f"scene {rel!r}"
    for n, (cid, rel) in enumerate(zip(table["capture_id"], table["file"], strict=True), 1):
        key = str(_os_rel(rel)).lower()
        if key in owner:
            raise InputError(csv_source, "file",
                             f"row {n} (capture_id {_show(cid, 40)}) names {_show(rel)}, "
                             f"already used by {owner[key]}")
        owner[key] = f"row {n}"

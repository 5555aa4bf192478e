"""The calibration file: one ``.npz`` archive (NumPy, no pickles), format ``tofeval.calibration/1``.

Keys
----
``format``
    0-d string array, exactly ``"tofeval.calibration/1"``.
``meta``
    0-d string array holding a JSON object::

        {
          "conventions": {...},            # the sign conventions below, as text
          "temperature": null | {"k_t_m_per_c": float | null, "t_ref_c": float,
                                 "per_pixel": bool},
          "wobble": null | {"frequencies_hz": [float, ...], "n_nodes": int,
                            "n_steps": int | null, "interpolation": "cubic" | "linear",
                            "kind": "per_pixel" | "global_offset"},   # kind absent: per_pixel
          "camera": null | {"height_px": int, "width_px": int},
          "provenance": {...}              # Calibration.meta: free JSON (who, when, sweep, ...)
        }

``wobble_error_rad`` (present iff ``meta.wobble.kind`` is per_pixel)
    float32, shape ``(n_freq, n_nodes, H, W)``: wobble phase error (rad) of each pixel at measured
    phase ``2 pi k / n_nodes``, ``k = 0 .. n_nodes - 1``, one table per frequency in the order of
    ``frequencies_hz``. NaN where a pixel has no table.
``wobble_table_rad``, ``wobble_offset_rad`` (present iff ``meta.wobble.kind`` is global_offset)
    float32, shapes ``(n_freq, n_nodes)`` and ``(n_freq, H, W)``: the wobble error of pixel
    ``(row, col)`` at measured phase ``phi`` is ``wobble_offset_rad[f, row, col] + g_f(phi)``,
    ``g_f`` the periodic read of ``wobble_table_rad[f]`` (nodes at ``2 pi k / n_nodes``). NaN
    offsets where a pixel has no calibration. Files without ``kind`` (written before it existed)
    are per_pixel.
``wobble_coverage`` (optional, with the wobble)
    int32, shape ``(H, W)``: table nodes per pixel that the calibration sweep supports (least
    over frequencies); ``meta.wobble.n_steps`` is the count of a fully covered pixel (the node
    count; files of an older format counted the sweep's steps).
``temperature_k_t_m_per_c`` (present iff ``meta.temperature.per_pixel``)
    float64, shape ``(H, W)``: per-pixel temperature coefficient (m/degC).

Units and sign conventions
--------------------------
SI units; distances are half the light path (the radial distance for a co-located emitter).
Temperature: ``d_meas = d_true + k_T (T - t_ref)``, corrected ``d = d_meas - k_T (T - t_ref)``.
Wobble: ``phi_meas = phi_true + e(phi_meas)``, corrected ``phi = phi_meas - e(phi_meas)``, with
``phi = atan2(S2 - S4, S1 - S3)`` in ``[0, 2 pi)`` for samples ``S_k = B + A cos(phi - theta_k)``,
``theta_k = 0, 90, 180, 270`` degrees.

Writing is atomic (a temporary file in the same directory, then a rename) and refuses to replace an
existing file unless asked. Reading checks the format, every key, shape and dtype, and turns any
problem into :class:`tofeval.errors.InputError` naming the file and the key.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from tofeval.errors import InputError
from tofeval.io import atomic_write, read_npz
from tofeval.pipeline.corrections import (
    Calibration,
    GlobalWobbleTable,
    TemperatureModel,
    WobbleTable,
)

FORMAT = "tofeval.calibration/1"

#: refusal to replace a file, right for the library and for the command line
_EXISTS = "already exists; pass overwrite=True (--overwrite on the command line) to replace it"

CONVENTIONS = {
    "distance": "half the light path in m (radial distance for a co-located emitter)",
    "phase": "atan2(S2 - S4, S1 - S3) in [0, 2 pi), S_k = B + A cos(phi - theta_k), "
    "theta = 0, 90, 180, 270 deg",
    "temperature": "d_meas = d_true + k_t_m_per_c (T - t_ref_c); "
    "corrected d = d_meas - k (T - t_ref)",
    "wobble": "phi_meas = phi_true + e(phi_meas); corrected phi = phi_meas - e(phi_meas); "
    "wobble_error_rad[f, k] at measured phase 2 pi k / n_nodes",
}


def _meta_and_arrays(cal: Calibration, path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    arrays: dict[str, np.ndarray] = {}
    shapes: list[tuple[int, ...]] = []
    temp = None
    if cal.temperature is not None:
        k = cal.temperature.k_t_m_per_c
        per_pixel = np.ndim(k) == 2
        temp = {
            "k_t_m_per_c": None if per_pixel else float(k),
            "t_ref_c": float(cal.temperature.t_ref_c),
            "per_pixel": bool(per_pixel),
        }
        if per_pixel:
            arrays["temperature_k_t_m_per_c"] = np.asarray(k, dtype=np.float64)
            shapes.append(np.shape(k))
    wob = None
    if cal.wobble is not None:
        w = cal.wobble
        wob = {
            "frequencies_hz": [float(f) for f in w.frequencies_hz],
            "n_nodes": int(w.n_nodes),
            "n_steps": None if w.n_steps is None else int(w.n_steps),
            "interpolation": w.interpolation,
            "kind": "global_offset" if isinstance(w, GlobalWobbleTable) else "per_pixel",
        }
        if isinstance(w, GlobalWobbleTable):
            arrays["wobble_table_rad"] = np.asarray(w.table_rad, dtype=np.float32)
            arrays["wobble_offset_rad"] = np.asarray(w.offset_rad, dtype=np.float32)
        else:
            arrays["wobble_error_rad"] = np.asarray(w.error_rad, dtype=np.float32)
        if w.coverage is not None:
            arrays["wobble_coverage"] = np.asarray(w.coverage, dtype=np.int32)
        shapes.append(w.shape)
    if len(set(shapes)) > 1:
        raise InputError(
            path, "camera", f"calibration parts disagree on the sensor shape: {shapes}"
        )
    camera = {"height_px": int(shapes[0][0]), "width_px": int(shapes[0][1])} if shapes else None
    meta = {
        "conventions": CONVENTIONS,
        "temperature": temp,
        "wobble": wob,
        "camera": camera,
        "provenance": cal.meta,
    }
    return meta, arrays


def save_calibration(
    path: str | os.PathLike, cal: Calibration, /, *, overwrite: bool = False
) -> Path:
    """Write a calibration file (format documented in this module).

    Parameters
    ----------
    path : path-like
        Target file, conventionally ``*.npz``; its directory must exist.
    cal : Calibration
        ``cal.meta`` must be JSON-serialisable (it is stored as the provenance).
    overwrite : bool, optional
        Replace an existing file; without it an existing file is an error.

    Returns
    -------
    Path
        The written path.

    Raises
    ------
    InputError
        Existing file without ``overwrite``, missing directory, provenance not JSON.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(path, None, "the directory does not exist")
    if path.exists() and not overwrite:
        raise InputError(path, None, _EXISTS)
    meta, arrays = _meta_and_arrays(cal, path)
    try:
        meta_json = json.dumps(meta, allow_nan=True)
    except (TypeError, ValueError) as e:
        raise InputError(path, "meta", f"provenance is not JSON-serialisable: {e}") from None

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, format=np.array(FORMAT), meta=np.array(meta_json), **arrays)

    atomic_write(path, write, overwrite=overwrite, exists_message=_EXISTS)
    return path


def _require(cond: bool, path: Path, key: str, message: str) -> None:
    if not cond:
        raise InputError(path, key, message)


def _read_all(path: Path) -> dict[str, np.ndarray]:
    return read_npz(path, what="calibration file")


def _string(arrays: dict[str, np.ndarray], key: str, path: Path) -> str:
    _require(key in arrays, path, key, "missing")
    a = arrays[key]
    _require(a.ndim == 0 and a.dtype.kind == "U", path, key, f"is not a string (dtype {a.dtype})")
    return str(a[()])


def _number(d: dict, key: str, path: Path, field: str, *, optional: bool = False):
    v = d.get(key) if isinstance(d, dict) else None
    if v is None and optional:
        return None
    _require(
        isinstance(v, int | float) and not isinstance(v, bool),
        path,
        field,
        f"{key!r} must be a number, not {v!r}",
    )
    return v


def _float_array(arrays, key: str, expected: tuple, what: str, path: Path, *,
                 because: str = "meta has a wobble entry") -> np.ndarray:
    _require(key in arrays, path, key, f"missing ({because})")
    a = arrays[key]
    _require(
        a.dtype.kind == "f" and a.shape == expected,
        path,
        key,
        f"shape {a.shape} dtype {a.dtype} is not float {expected} {what} from the meta",
    )
    return a


def load_calibration(path: str | os.PathLike, /) -> Calibration:
    """Read a calibration file written by :func:`save_calibration`.

    Returns
    -------
    Calibration
        ``meta`` is the stored provenance.

    Raises
    ------
    InputError
        ``(file, field)`` for a missing or corrupt file, a wrong format, a missing key, a bad
        meta entry, or an array whose shape or dtype does not match the meta.
    """
    path = Path(path)
    arrays = _read_all(path)
    fmt = _string(arrays, "format", path)
    _require(fmt == FORMAT, path, "format", f"{fmt!r} is not {FORMAT!r}")
    try:
        meta = json.loads(_string(arrays, "meta", path))
    except json.JSONDecodeError as e:
        raise InputError(path, "meta", f"not valid JSON: {e}") from None
    _require(isinstance(meta, dict), path, "meta", "is not a JSON object")
    for key in ("temperature", "wobble", "camera", "provenance"):
        _require(key in meta, path, f"meta.{key}", "missing")
    camera = meta["camera"]
    shape = None
    if camera is not None:
        h = _number(camera, "height_px", path, "meta.camera")
        w = _number(camera, "width_px", path, "meta.camera")
        shape = (int(h), int(w))

    temperature = None
    tm = meta["temperature"]
    if tm is not None:
        _require(isinstance(tm, dict), path, "meta.temperature", "is not an object")
        t_ref = _number(tm, "t_ref_c", path, "meta.temperature")
        if tm.get("per_pixel"):
            k = _float_array(arrays, "temperature_k_t_m_per_c", shape, "(H, W)", path,
                             because="meta says per_pixel")
        else:
            k = _number(tm, "k_t_m_per_c", path, "meta.temperature")
        temperature = TemperatureModel(k, t_ref)

    wobble = None
    wm = meta["wobble"]
    if wm is not None:
        _require(isinstance(wm, dict), path, "meta.wobble", "is not an object")
        freqs = wm.get("frequencies_hz")
        _require(
            isinstance(freqs, list)
            and len(freqs) > 0
            and all(isinstance(f, int | float) and f > 0 for f in freqs),
            path,
            "meta.wobble",
            f"frequencies_hz {freqs!r} is not a list of positive numbers",
        )
        n_nodes = _number(wm, "n_nodes", path, "meta.wobble")
        n_steps = _number(wm, "n_steps", path, "meta.wobble", optional=True)
        interp = wm.get("interpolation", "cubic")
        _require(interp in ("cubic", "linear"), path, "meta.wobble", f"interpolation {interp!r}")
        kind = wm.get("kind", "per_pixel")
        _require(kind in ("per_pixel", "global_offset"), path, "meta.wobble", f"kind {kind!r}")
        cov = arrays.get("wobble_coverage")
        if cov is not None:
            _require(
                cov.dtype.kind in "iu" and cov.shape == shape,
                path,
                "wobble_coverage",
                f"shape {cov.shape} dtype {cov.dtype} is not integer {shape}",
            )
        common = {
            "frequencies_hz": tuple(float(f) for f in freqs),
            "coverage": cov,
            "n_steps": None if n_steps is None else int(n_steps),
            "interpolation": interp,
        }
        if kind == "per_pixel":
            expected = (len(freqs), int(n_nodes), *(shape or ()))
            err = _float_array(arrays, "wobble_error_rad", expected, "(n_freq, n_nodes, H, W)",
                               path)  # fmt: skip
            wobble = WobbleTable(error_rad=err, **common)
        else:
            table = _float_array(arrays, "wobble_table_rad", (len(freqs), int(n_nodes)),
                                 "(n_freq, n_nodes)", path)  # fmt: skip
            offset = _float_array(arrays, "wobble_offset_rad", (len(freqs), *(shape or ())),
                                  "(n_freq, H, W)", path)  # fmt: skip
            _require(bool(np.all(np.isfinite(table))), path, "wobble_table_rad", "is not finite")
            wobble = GlobalWobbleTable(table_rad=table, offset_rad=offset, **common)
    provenance = meta["provenance"]
    _require(isinstance(provenance, dict), path, "meta.provenance", "is not an object")
    return Calibration(temperature=temperature, wobble=wobble, meta=provenance)


__all__ = ["CONVENTIONS", "FORMAT", "load_calibration", "save_calibration"]

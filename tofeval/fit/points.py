"""The point table: every frame of a set through the pipeline, one row per point and frequency,
with the ideal distance of the capture's own scene and every condition of the capture.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.errors import InputError
from tofeval.fit.features import (
    depth_step,
    halo_at_points,
    halo_widths_px,
    neighbour_delta,
    neighbour_phasor,
    smooth_amplitude,
)
from tofeval.fit.noise_floor import cell_labels
from tofeval.progress import log, track


def open_set(source: Any, /):
    """A MeasurementSet from a path (read lazily) or the set itself."""
    from tofeval.sets.format import MeasurementSet, read_set

    if isinstance(source, MeasurementSet):
        return source
    return read_set(Path(source))


#: point rows (spots or pixels x frequencies) a table of a whole set holds at most by default.
#: What a row costs (benchmarks/README.md, large sets): 0.66-0.84 kB in compare and 2.5-2.6 kB in
#: diagnose, so at the default a diagnosis peaked at 4.9 GB and a comparison at 1.4 GB on sets of
#: 2000 VGA frames, as on 1000; 2 million rows pin a model's few hundred parameters far below
#: the noise of any one frame
DEFAULT_MAX_ROWS = 2_000_000


def points_per_frame_limit(n_frames: int, n_frequencies: int, max_points_per_frame: int | None,
                           max_rows: int | None, /) -> int | None:
    """Points kept per frame so that ``n_frames`` frames of ``n_frequencies`` rows per point stay
    within ``max_rows`` rows: ``max_points_per_frame`` or fewer (``None``: no limit). Every frame
    keeps the same share, so that every condition of the set stays in the table.

    >>> points_per_frame_limit(2000, 2, 4096, 2_000_000)
    500
    >>> points_per_frame_limit(200, 2, 4096, 2_000_000)
    4096
    >>> points_per_frame_limit(200, 2, None, None) is None
    True
    """
    if max_rows is None:
        return max_points_per_frame
    share = max(1, int(max_rows) // max(1, n_frames * max(1, n_frequencies)))
    return share if max_points_per_frame is None else min(int(max_points_per_frame), share)


def _flood_grid(shape: tuple[int, int], max_points: int | None) -> tuple[int, int, int]:
    """(step, first row, first column) of the regular pixel grid kept per flood frame: every
    pixel, or at most ``max_points`` (the same pixels in every frame, so per-pixel effects
    stay identifiable)."""
    h, w = shape
    if max_points is None or h * w <= max_points:
        return 1, 0, 0
    step = max(1, math.ceil(math.sqrt(h * w / max_points)))
    return step, step // 2, step // 2


def _strided_intrinsics(intr, step: int, r0: int, c0: int):
    """Intrinsics of the sub-image ``[r0::step, c0::step]``: pixel (i, j) has the ray of the
    full image's pixel (r0 + step i, c0 + step j) (distortion acts on normalised coordinates,
    which do not change)."""
    from tofeval.camera import Intrinsics

    if step == 1 and r0 == 0 and c0 == 0:
        return intr
    h = len(range(r0, intr.height, step))
    w = len(range(c0, intr.width, step))
    return Intrinsics(w, h, intr.fx / step, intr.fy / step, (intr.cx - c0) / step,
                      (intr.cy - r0) / step, tuple(intr.distortion))


def _capture_offset_m(result, spots: bool, where, ok, path, emitter_offset_m,
                      wrap_m: float | None) -> float:
    """Median of (pipeline half path - model half path) over a frame's valid points; with a
    single frequency (``wrap_m``: its unambiguous range) the difference is taken modulo it."""
    if spots:
        xyz = np.asarray(result.xyz)[where][ok]
    else:
        rr, cc = where
        xyz = np.asarray(result.xyz)[rr, cc][ok]
    if xyz.size == 0:
        return 0.0
    meas = 0.5 * (np.linalg.norm(xyz - emitter_offset_m, axis=1) + np.linalg.norm(xyz, axis=1))
    diff = meas - 0.5 * path
    diff = diff[np.isfinite(diff)]
    if wrap_m is not None:
        diff = diff - wrap_m * np.round(diff / wrap_m)
    return float(np.median(diff)) if diff.size else 0.0


def _consistent_offset_m(guess_m: float, phase: NDArray[np.float64], path: NDArray[np.float64],
                         freqs: NDArray[np.float64]) -> float:
    """The frame's common offset (m) that agrees with every frequency's wrapped phases.

    Per frequency j the circular mean of (wrapped distance - ideal half path) fixes the offset
    modulo that frequency's unambiguous range; of the offsets within 16 unambiguous ranges of
    the pipeline's ``guess_m``, the one that agrees best with all frequencies is kept (near-ties:
    the one nearest the guess). A frame where most points' dual-frequency unwrapping failed alike
    (strong wobble pushes the frequencies apart) cannot move it by a wrap.
    """
    if len(freqs) < 2 or phase.shape[1] == 0:
        return guess_m
    d_amb = SPEED_OF_LIGHT / (2.0 * freqs)
    delta = []
    for j, f in enumerate(freqs):
        x = SPEED_OF_LIGHT * phase[j] / (4.0 * np.pi * f) - 0.5 * path
        mean = np.mean(np.exp(2j * np.pi * x / d_amb[j]))
        delta.append(float(d_amb[j] / (2 * np.pi) * np.angle(mean)))
    span = 16.0 * float(d_amb.max())
    n_max = int(np.ceil(span / d_amb[0]))
    nearest = delta[0] + d_amb[0] * np.round((guess_m - delta[0]) / d_amb[0])
    cand = nearest + d_amb[0] * np.arange(-n_max, n_max + 1)
    cand = cand[np.abs(cand - guess_m) <= span]
    cost = np.zeros(cand.size)
    for j in range(len(freqs)):
        r = cand - delta[j]
        cost += np.abs(r - d_amb[j] * np.round(r / d_amb[j]))
    best = cost.min()
    near = cand[cost <= best + 0.02 * float(d_amb.min())]
    return float(near[np.argmin(np.abs(near - guess_m))])


#: at most this many bytes of per-pixel ideal maps kept by geometry while a set is read
SCENE_CACHE_BYTES = 256 << 20


class _Scenes:
    """Scenes of a set and their per-pixel ideal distance maps, cached by geometry."""

    def __init__(self, mset, intrinsics, emitter_offset_m, frequencies_hz) -> None:
        self.mset = mset
        self.intrinsics = intrinsics
        self.emitter_offset_m = emitter_offset_m
        self.frequencies_hz = frequencies_hz
        self._meshes: dict[str, Any] = {}
        self._maps: dict[tuple, tuple[Any, NDArray, NDArray]] = {}
        self._indirect: dict[str, Any] = {}

    def get(self, i: int, row: pd.Series):
        from tofeval.sim.scene import Mesh, Plane, ground_truth

        spec = str(row["scene"])
        if spec == "plane":
            key = ("plane", float(row["distance_m"]), float(row["tilt_x_deg"]),
                   float(row["tilt_y_deg"]))
        else:
            key = ("mesh", spec)
        hit = self._maps.get(key)
        if hit is None:
            if spec == "plane":
                scene = Plane(key[1], key[2], key[3])
            else:
                if spec not in self._meshes:
                    self._meshes[spec] = Mesh.from_file(self.mset.scene_path(i))
                scene = self._meshes[spec]
            radial = ground_truth(scene, self.intrinsics).radial_m
            # bounded in bytes, not in geometries: a map set is ~17 MB at 640 x 480 x 2
            per_map = radial.nbytes * (3 + 2 * len(self.frequencies_hz))
            if len(self._maps) >= max(2, SCENE_CACHE_BYTES // max(per_map, 1)):
                self._maps.clear()
            hit = (scene, radial, neighbour_delta(radial), depth_step(radial),
                   neighbour_phasor(radial, self.intrinsics, self.emitter_offset_m,
                                    self.frequencies_hz))
            self._maps[key] = hit
        return hit

    def indirect(self, i: int, row: pd.Series):
        """The one-bounce ratio map of capture ``i``'s scene (``tofeval.effects.indirect``), or
        None for a plane (one plane cannot light itself)."""
        from tofeval.effects.indirect import indirect_map

        spec = str(row["scene"])
        if spec == "plane":
            return None
        if spec not in self._indirect:
            scene = self.get(i, row)[0]
            log.info("%s: ray-casting the one-bounce light of %s", self.mset.path, spec)
            self._indirect[spec] = indirect_map(self.mset.camera, scene)
        return self._indirect[spec]


def frame_conditions(row: pd.Series, /) -> dict[str, float]:
    """The numeric conditions of one captures.csv row (the documented columns and any extra
    numeric one), by column name: what a calibration's fitted delays may read."""
    out = {}
    for name, value in row.items():
        if name in ("capture_id", "file", "scene", "material") or isinstance(value, bool):
            continue
        try:
            x = float(value)
        except (TypeError, ValueError):
            continue
        if math.isfinite(x):
            out[str(name)] = x
    return out


def logged_columns(captures: pd.DataFrame, /) -> list[str]:
    """The columns of captures.csv that the format does not document, in the file's order."""
    from tofeval.sets.format import CAPTURE_COLUMNS

    return [c for c in captures.columns if c not in CAPTURE_COLUMNS]


def logged_values(cells: pd.Series, /):
    """A logged column's values: float64 (NaN where empty) when every non-empty cell is a number,
    else a categorical of the stripped text (an empty cell is the category '')."""
    text = cells.fillna("").astype(str).str.strip()
    filled = text != ""
    numbers = pd.to_numeric(text.where(filled), errors="coerce")
    if filled.any() and bool(numbers[filled].notna().all()):
        values = numbers.to_numpy(np.float64)
        if np.all(np.isfinite(values[filled.to_numpy()])):
            return values
    cats = pd.Index(pd.unique(text))
    return pd.Categorical.from_codes(cats.get_indexer(text), categories=cats)


def _strided(result, step: int, r0: int, c0: int, shape: tuple[int, int]):
    """A full-frame FloodDepth read on the grid ``[r0::step, c0::step]`` of ``shape``."""
    h, w = shape

    def grid(a):
        return np.asarray(a)[..., r0::step, c0::step][..., :h, :w]

    return dataclasses.replace(result, radial_m=grid(result.radial_m),
                               amplitude_dn=grid(result.amplitude_dn),
                               phase_rad=grid(result.phase_rad),
                               unwrap_residual_m=grid(result.unwrap_residual_m),
                               valid=grid(result.valid),
                               pixel_rays=np.asarray(result.pixel_rays)[r0::step, c0::step]
                               [:h, :w])


def _columns_table(parts: dict[str, list[NDArray]]) -> pd.DataFrame:
    """The table of the per-frame column pieces: each column concatenated and its pieces freed
    at once (and their heap pages handed back, :func:`release_freed_memory`), then given to
    pandas without a consolidating copy (peak: the table plus one column, not three tables)."""
    columns = {}
    for name in list(parts):
        columns[name] = np.concatenate(parts.pop(name))
        release_freed_memory()
    return pd.DataFrame(columns, copy=False)


def release_freed_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc ``malloc_trim``; elsewhere
    nothing). A frame's columns are small arrays on the heap, between longer-lived objects:
    freed, their pages would stay resident beside the table built from them."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        _MALLOC_TRIM = False
        try:
            import ctypes
            import ctypes.util

            name = ctypes.util.find_library("c")
            if name:
                _MALLOC_TRIM = getattr(ctypes.CDLL(name), "malloc_trim", False)
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None


#: a frame record (with the calibration flags) that says a spot frame was subset
_SUBSET = "__spots_subset__"

#: frames per worker task of ``points_table(executor=...)`` at most (a task's columns travel
#: back whole: 64 frames of 4096 points x 2 frequencies are ~190 MB)
FRAMES_PER_TASK = 64


def _points_task(shared: dict[str, Any], params: dict[str, Any], seed: Any) -> tuple:
    """A worker's task: open the set by its path and read frames ``params["frames"]`` through
    the pipeline (the columns of :func:`points_table` for those frames only)."""
    a, b = params["frames"]
    return points_table(shared["path"], pipeline=shared["pipeline"],
                        max_points_per_frame=shared["max_points_per_frame"],
                        calibration=shared["calibration"], _frames=range(a, b), _parts=True,
                        _indirect=shared.get("indirect"))


def _read_on_workers(executor, mset, config, max_points_per_frame, calibration, parts,
                     per_capture, flag_rows, halo_weights, scenes):
    """Frames read and turned into points on ``executor``'s workers (each opens the set by
    path), the chunks appended to ``parts``, ``per_capture`` and ``flag_rows`` in capture
    order: the same columns, in the same order, as one process reading every frame. Returns
    the halo weights of the last frame with points."""
    n = len(mset)
    size = max(1, min(FRAMES_PER_TASK, -(-n // (4 * max(1, int(executor.workers))))))
    bounds = [(a, min(a + size, n)) for a in range(0, n, size)]
    if mset.camera.illumination != "spots":  # each mesh's ray cast once, here, not per task
        caps = mset.captures
        for i in np.flatnonzero((caps["scene"].astype(str) != "plane").to_numpy()):
            scenes.indirect(int(i), caps.iloc[int(i)])
    shared = {"path": str(Path(mset.path).resolve()), "pipeline": config,
              "max_points_per_frame": max_points_per_frame, "calibration": calibration,
              "indirect": dict(scenes._indirect)}
    seeds = [np.random.SeedSequence(0)] * len(bounds)  # no randomness: the frames are data
    chunks = executor.map(_points_task, shared, [{"frames": ab} for ab in bounds], seeds)
    indirect = getattr(scenes, "_indirect", None)
    for c_parts, c_per, c_flags, c_halo, c_indirect in chunks:
        for name, pieces in c_parts.items():
            parts.setdefault(name, []).extend(pieces)
        per_capture.extend(c_per)
        flag_rows.extend(c_flags)
        if any(c_per):
            halo_weights = c_halo
        if indirect is not None:
            for spec, m in c_indirect.items():
                indirect.setdefault(spec, m)
    return halo_weights


def points_table(source: Any, /, *, pipeline: Any = None,
                 max_points_per_frame: int | None = 4096,
                 max_rows: int | None = None,
                 calibration: Any = None, executor: Any = None,
                 _frames: Any = None, _parts: bool = False,
                 _indirect: dict | None = None) -> pd.DataFrame:
    """One row per valid point (spot or pixel) and frequency of every frame of a set.

    Parameters
    ----------
    source : MeasurementSet or path
        The set; frames are read one at a time.
    pipeline : PipelineConfig, optional
        Options of ``tofeval.pipeline.frame.process_frame`` (defaults: ``PipelineConfig()``).
    calibration : Calibration, optional
        Applied to every frame (the capture's temperature and conditions from captures.csv):
        the table then shows what the calibration leaves. ``table.attrs["calibration_flags"]``
        gives, per fitted delay correction, the fraction of points outside its fitted range.
        None (the default): no calibration; the model's effects stand in for it.
    executor : tofeval.runner.executors.Executor, optional
        Read the frames and turn them into points on its workers (each opens the set by its
        path; ``tofeval.runner.executors.executor_from_spec``: ``dask-local``,
        ``dask://HOST:PORT``, ``local``); the chunks are joined in capture order, so the
        table is the same as without it, value for value. None: in this process.
    max_points_per_frame : int or None
        Flood sets keep a regular grid of at most this many pixels per frame, the same pixels in
        every frame; spot sets with more spots keep those on a fixed pseudo-random subset of
        pixels (None: every pixel or spot).
    max_rows : int or None
        At most about this many rows for the whole set (:func:`points_per_frame_limit`): a set
        of many frames keeps fewer points per frame, the same pixels or spots in every frame, so
        that memory stays bounded however long the set is (``table.attrs["max_points_per_frame"]``
        says how many were kept, ``table.attrs["thinned_by_max_rows"]`` whether the bound dropped
        any). None (the default here; the command line's is ``DEFAULT_MAX_ROWS``): no bound.

    Returns
    -------
    pandas.DataFrame
        Columns: ``capture_index``, ``capture_id``, ``repeat_group``, ``frame``, ``row``, ``col``
        (representative pixel), ``u``, ``v`` (sub-pixel position), ``ray_x``, ``ray_y``,
        ``ray_z`` (unit ray of the point), ``frequency_hz``, ``frequency_index``, ``phase_rad``
        (measured wrapped phase of this frequency), ``amplitude_dn`` (of this frequency),
        ``depth_step_m`` (largest ideal distance step to a neighbouring pixel: depth edges),
        spot sets only: ``global_re``, ``global_im`` (the light between the spots, per pixel,
        times the pixels the spot phasor sums, over the spot's own amplitude at the phase the
        model gives the point (``tofeval.pipeline.separation.Separation.global_ratio`` turned
        from the measured phase to the model's, so that it carries none of the point's noise);
        NaN where too few pixels lie between spots; the ``multipath`` signature reads it),
        ``neighbour_phasor_re``, ``neighbour_phasor_im`` (ideal phasor of the 8 neighbouring
        pixels over the point's own, this frequency: depth edges), ``halo<k>_re``,
        ``halo<k>_im`` for k = 0..3 (the frame's measured I + iQ image blurred by a Gaussian of
        ``halo_widths_px`` sigma k, own pixel left out, over the point's phasor ``2 A exp(i
        phi_n)`` with phi_n the phase of its 8 neighbours' light: what stray light of that width
        adds, for ``lens_scatter``),
        ``amplitude_smooth_dn`` (the amplitude averaged over the point's repeats and, flood,
        over neighbouring valid pixels: its noise averaged down),
        ``model_distance_m`` (ideal radial distance along the ray), ``model_path_m`` (ideal path
        ``|x - e| + |x|`` plus ``c * delay``), ``model_phase_rad`` (its wrapped phase at this
        frequency), ``distance_m`` (measured radial distance of this frequency, unwrapped with
        the model, the known internal delay removed), ``residual_m`` (measured minus ideal
        half path, m), ``neighbour_delta_m``,
        ``emitter_x_m``, ``emitter_y_m``, ``emitter_z_m`` (as declared by camera.json), and the
        capture's conditions ``capture_distance_m`` (captures.csv ``distance_m``), ``tilt_x_deg``,
        ``tilt_y_deg``, ``temperature_c``, ``integration_time_us``, ``reflectivity``,
        ``ambient_w_m2``, ``delay_ns``, ``scene``, ``material``; then every column of
        captures.csv that the format does not document (a bench's timestamp, laser current,
        operator), named as in the file (``logged_<name>`` where that clashes with a column
        above): float64 where every non-empty cell is a number, categorical otherwise; their
        names in ``table.attrs["logged_columns"]``.

    Raises
    ------
    InputError
        A frame or scene file the format refuses (from the reader), or a set without any valid
        point.
    """
    from tofeval.camera import bistatic_range
    from tofeval.config import PipelineConfig
    from tofeval.device import Device
    from tofeval.pipeline.frame import process_frame
    from tofeval.pipeline.separation import separate

    mset = open_set(source)
    cam = mset.camera
    asked_per_frame = max_points_per_frame
    if not _parts:  # a worker's chunk gets the whole set's limit from its parent
        max_points_per_frame = points_per_frame_limit(len(mset), len(cam.frequencies_hz),
                                                      max_points_per_frame, max_rows)
    budget_binds = max_points_per_frame != asked_per_frame
    device = Device.from_camera_info(cam)
    intr = device.intrinsics
    freqs = np.asarray(cam.frequencies_hz, dtype=np.float64)
    order = np.argsort(-freqs, kind="stable")
    f_index = np.empty(len(freqs), dtype=np.int64)
    f_index[order] = np.arange(len(freqs))
    emitter_offset_m = np.asarray(device.emitter_offset_m, dtype=np.float64)
    config = pipeline or PipelineConfig()
    groups = mset.repeat_groups().to_numpy()
    caps = mset.captures
    scenes = _Scenes(mset, intr, emitter_offset_m, freqs)
    scenes._indirect.update(_indirect or {})  # a worker's task: the parent's ray casts
    spots = cam.illumination == "spots"
    if not spots:
        # flood: the pipeline on a strided sub-image (pixels are processed independently, and
        # the sub-image's intrinsics give every kept pixel its own ray): the same numbers as
        # the full frame at the kept pixels, at a fraction of the cost
        step, r0, c0 = _flood_grid(intr.shape, max_points_per_frame)
        sub_device = dataclasses.replace(device, intrinsics=_strided_intrinsics(intr, step, r0, c0))
        sub_shape = sub_device.intrinsics.shape
        sub_r, sub_c = np.mgrid[0:sub_shape[0], 0:sub_shape[1]]
        fl_rows = (r0 + step * sub_r).ravel()
        fl_cols = (c0 + step * sub_c).ravel()
        sub_r, sub_c = sub_r.ravel(), sub_c.ravel()
        fl_rays = intr.pixel_rays[fl_rows, fl_cols]
    parts: dict[str, list[NDArray]] = {}
    per_capture: list[int] = []
    halo_sigmas = halo_widths_px(intr.shape)
    halo_weights: tuple[float, ...] = (0.0,) * len(halo_sigmas)

    def add(name: str, value: NDArray) -> None:
        parts.setdefault(name, []).append(value)

    flag_rows: list[tuple[str, float, int]] = []  # per frame, summed in capture order below
    frames = () if executor is not None else range(len(mset)) if _frames is None else _frames
    # flood sets that ship meshes: the one-bounce light of each mesh from the ray cast
    with_indirect = not spots and bool((caps["scene"].astype(str) != "plane").any())
    for i in track(frames, "reading the set's frames"):
        row = caps.iloc[i]
        raw = mset.frame(i)
        raw_full = raw  # the halo columns use the full-resolution frame
        cal_kw = {}
        if calibration is not None:
            conds = frame_conditions(row)
            cal_kw = dict(calibration=calibration, temperature_c=conds.get("temperature_c"),
                          conditions=conds)
        if spots:
            result = process_frame(raw, device, config=config, **cal_kw)
        elif calibration is not None:  # the calibration is the full sensor's: the full frame
            result = _strided(process_frame(raw, device, config=config, **cal_kw), step, r0,
                              c0, sub_shape)
        else:
            raw = np.ascontiguousarray(
                raw[:, :, r0::step, c0::step][:, :, :sub_shape[0], :sub_shape[1]])
            result = process_frame(raw, sub_device, config=config)
        scene, radial_map, nb_map, step_map, nb_phasor = scenes.get(i, row)
        if spots:
            sel = np.flatnonzero(result.valid)
            if max_points_per_frame is not None and len(sel) > max_points_per_frame:
                flag_rows.append((_SUBSET, 1.0, 1))  # (travels back from a worker's chunk)
                # a fixed pseudo-random subset of the sensor's pixels: the same spot keeps
                # its place in every frame, so per-pixel effects stay identifiable
                m = -(-len(sel) // max_points_per_frame)
                key = (np.asarray(result.row)[sel].astype(np.int64) * 7919
                       + np.asarray(result.col)[sel].astype(np.int64) * 104729)
                keep = key % m == 0
                sel, key = sel[keep], key[keep]
                if len(sel) > max_points_per_frame:  # a hard bound: the first in a fixed order
                    sel = np.sort(sel[np.argsort(key // m, kind="stable")[:max_points_per_frame]])
            rows_i = np.asarray(result.row)[sel].astype(np.int64)
            cols_i = np.asarray(result.col)[sel].astype(np.int64)
            u, v = np.asarray(result.u)[sel], np.asarray(result.v)[sel]
            # the ray of the surface point the phasor saw (docs/physics.md section 5.1)
            rays = intr.rays_at(np.asarray(result.ray_u)[sel],
                                np.asarray(result.ray_v)[sel]).reshape(-1, 3)
            t = scene.cast(np.zeros(3), rays).t if len(sel) else np.zeros(0)
            phase = np.asarray(result.phase_rad)[:, sel]
            amp = np.asarray(result.amplitude_dn)[:, sel]
            amp_s = amp
        else:
            valid = np.asarray(result.valid)
            keep = valid[sub_r, sub_c]
            rows_i, cols_i = fl_rows[keep].astype(np.int64), fl_cols[keep].astype(np.int64)
            sr, sc = sub_r[keep], sub_c[keep]
            u, v = cols_i.astype(np.float64), rows_i.astype(np.float64)
            rays = fl_rays[keep]
            t = radial_map[rows_i, cols_i]
            phase = np.asarray(result.phase_rad, dtype=np.float64)[:, sr, sc]  # float32 images
            amp_full = np.asarray(result.amplitude_dn, dtype=np.float64)
            amp = amp_full[:, sr, sc]
            amp_s = smooth_amplitude(amp_full, valid, sr, sc)
            sel = (sr, sc)
        ok = np.isfinite(t) & (t > 0) & np.all(np.isfinite(phase), axis=0) \
            & np.all(np.isfinite(amp) & (amp > 0), axis=0)
        rows_i, cols_i, u, v, rays, t = rows_i[ok], cols_i[ok], u[ok], v[ok], rays[ok], t[ok]
        phase, amp, amp_s = phase[:, ok], amp[:, ok], amp_s[:, ok]
        n = len(t)
        per_capture.append(n * len(freqs))
        if n == 0:
            continue
        if calibration is not None and calibration.delays:
            from tofeval.pipeline.delays import correction_summary

            for entry in correction_summary(calibration.delays, cal_kw["conditions"], amp,
                                            rows_i, cols_i):
                flag_rows.append((entry["name"], entry["fraction_outside"] * n, n))
        x = t[:, None] * rays
        delay_m = SPEED_OF_LIGHT * float(row["delay_ns"]) * 1e-9
        path = np.linalg.norm(x - emitter_offset_m, axis=1) + t + delay_m
        nb = nb_map[rows_i, cols_i]
        nb_step = step_map[rows_i, cols_i]
        nb_z = nb_phasor[:, rows_i, cols_i]
        ring_at, halo_at = halo_at_points(raw_full, rows_i, cols_i, halo_sigmas)
        if spots:  # the between-spot (global) light over each spot's own phasor
            sep = separate(raw_full, rows_i, cols_i, mode=config.spot_phasor)
            # relative to the point's MODEL phase, not its measured one: the measured phase
            # carries the point's own noise, which is its residual's, and a column built on
            # it "explains" that noise, on held-out conditions too (a spot control was
            # diagnosed with multipath explaining 3x its excess)
            model_phase = 2.0 * np.pi * freqs[:, None] * path[None, :] / SPEED_OF_LIGHT
            with np.errstate(invalid="ignore"):
                rho = sep.global_ratio * np.exp(1j * (np.angle(sep.measured) - model_phase))
        elif with_indirect:
            imap = scenes.indirect(i, row)
            ind = (np.zeros((len(freqs), n), np.complex128) if imap is None
                   else imap.ratio[:, rows_i, cols_i] * float(row["reflectivity"]))
        halo_weights = tuple(wk for _, wk, _ in halo_at)
        # unwrap each frequency next to the model shifted by the capture's median bias as the
        # pipeline measured it (its own multi-frequency unwrapping): large global offsets
        # (temperature drift, delays) stay unwrapped, gross unwrapping errors of single points
        # cannot move a median
        ref = _capture_offset_m(result, spots, sel, ok, path, emitter_offset_m,
                                SPEED_OF_LIGHT / (2.0 * freqs.min()) if len(freqs) == 1 else None)
        ref = _consistent_offset_m(ref, phase, path, freqs)
        for j, f in enumerate(freqs):
            d_amb = SPEED_OF_LIGHT / (2.0 * f)
            half = 0.5 * path
            wrapped = SPEED_OF_LIGHT * phase[j] / (4.0 * np.pi * f)
            wraps = np.round((half + ref - wrapped) / d_amb)
            meas_half = wrapped + wraps * d_amb
            add("capture_index", np.full(n, i, np.int64))
            add("repeat_group", np.full(n, groups[i], np.int64))
            add("frame", np.full(n, int(row["frame"]), np.int64))
            add("row", rows_i)
            add("col", cols_i)
            add("u", u)
            add("v", v)
            add("ray_x", rays[:, 0])
            add("ray_y", rays[:, 1])
            add("ray_z", rays[:, 2])
            add("frequency_hz", np.full(n, f))
            add("frequency_index", np.full(n, f_index[j], np.int64))
            add("phase_rad", phase[j])
            add("amplitude_dn", amp[j])
            add("amplitude_smooth_dn", amp_s[j])
            add("model_distance_m", t)
            add("model_path_m", path)
            add("model_phase_rad", np.mod(2.0 * np.pi * f * path / SPEED_OF_LIGHT, 2.0 * np.pi))
            add("distance_m", bistatic_range(2.0 * meas_half - delay_m, rays, emitter_offset_m))
            add("residual_m", meas_half - half)
            add("neighbour_delta_m", nb)
            add("depth_step_m", nb_step)
            add("neighbour_phasor_re", nb_z[j].real)
            add("neighbour_phasor_im", nb_z[j].imag)
            if not spots and with_indirect:
                add("indirect_re", ind[j].real)
                add("indirect_im", ind[j].imag)
            if spots:
                add("global_re", rho[j].real)
                add("global_im", rho[j].imag)
            # the halo of the frame's own light at several widths, over the point's phasor:
            # its amplitude (noise averaged down) and the phase of its 8 neighbours' light
            # (which shares every smooth bias of the point, not its noise: the point's own
            # pixel is also left out of the halo)
            # (at a depth edge the neighbours see another surface: their measured light is
            # turned back by the ideal geometry's neighbour/own phasor ratio)
            own = 2.0 * amp_s[j] * np.exp(1j * np.angle(ring_at[j] / nb_z[j]))
            for k, (hk, own_w, iq) in enumerate(halo_at):
                ratio = (hk[j] - own_w * iq[j]) / own
                add(f"halo{k}_re", ratio.real)
                add(f"halo{k}_im", ratio.imag)
    if _parts:  # one chunk of frames (a worker's task): its columns, not yet a table
        return parts, per_capture, flag_rows, halo_weights, dict(getattr(scenes, "_indirect", {}))
    if executor is not None:  # the frames read on the workers, chunks in capture order
        halo_weights = _read_on_workers(executor, mset, config, max_points_per_frame,
                                        calibration, parts, per_capture, flag_rows,
                                        halo_weights, scenes)
    flags: dict[str, list[float]] = {}
    spots_subset = False
    for name, outside, count in flag_rows:
        if name == _SUBSET:
            spots_subset = True
            continue
        acc = flags.setdefault(name, [0.0, 0.0])
        acc[0] += outside
        acc[1] += count
    n_total = sum(per_capture)
    if n_total == 0:
        raise InputError(str(mset.path), "raw", "no valid point in any frame (no signal above "
                         "the pipeline's amplitude threshold, or nothing of the scene in view)")
    table = _columns_table(parts)
    log.info("%s: %d points from %d frames", mset.path, len(table), len(mset))
    cap_idx = table["capture_index"].to_numpy()
    table.insert(1, "capture_id", pd.Categorical.from_codes(
        cap_idx, categories=pd.Index(caps["capture_id"].astype(str))))
    for name, value in zip(("emitter_x_m", "emitter_y_m", "emitter_z_m"), emitter_offset_m,
                           strict=True):
        table[name] = float(value)
    table["capture_distance_m"] = caps["distance_m"].to_numpy(dtype=np.float64)[cap_idx]
    for name in ("tilt_x_deg", "tilt_y_deg", "temperature_c", "integration_time_us",
                 "reflectivity", "ambient_w_m2", "delay_ns"):
        table[name] = caps[name].to_numpy(dtype=np.float64)[cap_idx]
    for name in ("scene", "material"):
        values = caps[name].fillna("").astype(str)
        cats = pd.Index(pd.unique(values))
        table[name] = pd.Categorical.from_codes(cats.get_indexer(values)[cap_idx], categories=cats)
    # every other column the bench logged is a condition too (a timestamp, a laser current, an
    # operator's label): numbers where every non-empty cell is one, categories otherwise
    logged = []
    taken = {*table.columns, "amplitude", "frequency", "frame", "row", "col", "distance_m"}
    for name in logged_columns(caps):
        key = name  # a clash with a column or a variable of the diagnosis: renamed
        while key in taken:
            key = f"logged_{key}"
        taken.add(key)
        table[key] = logged_values(caps[name])[cap_idx]
        logged.append(key)
    table.attrs["logged_columns"] = tuple(logged)
    table.attrs["indirect_sampling"] = {
        spec: {"samples": list(m.samples), "change": m.change, "converged": m.converged}
        for spec, m in scenes._indirect.items()}
    # the amplitude with its noise averaged down: over repeats (and, flood, neighbouring pixels)
    cells = cell_labels(table)
    cnt = np.bincount(cells)
    table["amplitude_smooth_dn"] = (np.bincount(cells, weights=table["amplitude_smooth_dn"])
                                    / cnt)[cells]
    table.attrs["halo_sigmas_px"] = tuple(halo_sigmas)
    table.attrs["halo_own_weights"] = halo_weights
    table.attrs["set"] = str(mset.path)
    table.attrs["n_frames"] = len(mset)
    table.attrs["max_points_per_frame"] = max_points_per_frame
    table.attrs["max_rows"] = max_rows
    # did the budget drop any point that --max-points alone would have kept?
    if not budget_binds:
        thinned = False
    elif not spots:
        thinned = _flood_grid(intr.shape, max_points_per_frame) != _flood_grid(intr.shape,
                                                                               asked_per_frame)
    else:  # a frame's spots were subset (the budget's share is below what was asked)
        thinned = spots_subset
    table.attrs["thinned_by_max_rows"] = bool(thinned)
    table.attrs["illumination"] = cam.illumination
    table.attrs["shape"] = intr.shape
    table.attrs["frequencies_hz"] = tuple(float(f) for f in freqs)
    if calibration is not None:
        ranges = {d.name: d.fitted_range for d in calibration.delays}
        table.attrs["calibration_flags"] = [
            {"name": name, "fraction_outside": acc[0] / acc[1] if acc[1] else 0.0,
             "fitted_range": None if ranges.get(name) is None else list(ranges[name])}
            for name, acc in flags.items()]
    return table

"""One entry point for turning a raw frame into points, for simulated and measured data alike."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tofeval.device import Device
from tofeval.errors import InputError


def load_model(path: str | Path | None):
    """The camera model of a config file, or the built-in default (``TofConfig()``) for None."""
    from tofeval.config import TofConfig, load_config

    return TofConfig() if path is None else load_config(path)


def load_frame(path: str | Path, config, /, *, device: Device | None = None):
    """A raw ``.npz`` frame, its metadata and the Device that processes it.

    The camera is ``device`` (a measurement set's, :meth:`Device.from_camera_info`) or else the
    camera model ``config``'s; the frame's own metadata (frequencies, illumination, emitter
    offset) overrides it. A frame whose shape does not fit them is refused naming the file. The
    frame comes back in the canonical 0, 90, 180, 270 degree sample order (the device's
    ``tap_order``: a set's ``tap_phases_deg``).
    """
    from tofeval.io import load_raw

    raw, meta = load_raw(path)
    dev = device if device is not None else Device.from_config(config)
    freqs = meta.get("frequencies_hz", list(dev.frequencies_hz))
    if len(freqs) != raw.shape[0]:
        raise InputError(path, "raw", f"shape {raw.shape} does not match {len(freqs)} frequencies")
    if raw.shape[2:] != dev.intrinsics.shape:
        raise InputError(path, "raw", f"shape {raw.shape}: image {raw.shape[2:]} is not the "
                         f"camera's {dev.intrinsics.shape} (height, width)")
    dev = dataclasses.replace(
        dev, frequencies_hz=tuple(map(float, freqs)),
        illumination=meta.get("illumination", dev.illumination),
        emitter_offset_m=tuple(meta.get("emitter_offset_m", dev.emitter_offset_m)))
    if tuple(dev.tap_order) != (0, 1, 2, 3):  # a set's camera stores its taps in another order
        raw = raw[:, list(dev.tap_order)]
    return raw, meta, dev


def process_frame(raw: np.ndarray, device: Device, /, *, calibration=None,
                  temperature_c: float | None = None, config=None, conditions=None):
    """Spot mode (one point per spot) or flood mode (full-frame depth), by ``device.illumination``.

    ``conditions``: the frame's conditions by captures.csv name (``integration_time_us``, ...),
    for the calibration's fitted delays that read them.

    Returns ``SpotCloud`` (``tofeval.pipeline.spot_mode``) or ``FloodDepth``
    (``tofeval.pipeline.flood_mode``).
    """
    from tofeval.config import PipelineConfig
    from tofeval.pipeline import process_flood, process_spots

    fn = process_spots if device.illumination == "spots" else process_flood
    extra = {} if conditions is None else {"conditions": conditions}
    if device.illumination == "spots":
        extra["psf_sigma_px"] = device.psf_sigma_px
    return fn(raw, intrinsics=device.intrinsics, frequencies_hz=device.frequencies_hz,
              emitter_offset_m=device.emitter_offset_m, calibration=calibration,
              temperature_c=temperature_c, config=config or PipelineConfig(),
              full_scale_dn=device.full_scale_dn, **extra)


def point_rays(result, device: Device) -> np.ndarray:
    """Unit ray of each output point: ``(N, 3)`` for spots, ``(H, W, 3)`` for flood."""
    if hasattr(result, "ray_u"):
        return device.intrinsics.rays_at(result.ray_u, result.ray_v)
    return device.intrinsics.pixel_rays


def radial_errors(result, device: Device, scene) -> np.ndarray:
    """Measured minus true radial distance of each point along its own ray (NaN where invalid).

    The truth is the scene's first hit along the point's ray from the camera centre, so the
    error measures depth only, not the lateral precision of the spot position.
    """
    rays = point_rays(result, device)
    flat = rays.reshape(-1, 3)
    hits = scene.cast(np.zeros(3), flat)
    truth = np.where(hits.hit, hits.t, np.nan).reshape(rays.shape[:-1])
    err = result.radial_m - truth
    return np.where(result.valid, err, np.nan)


def table_gap_points(raw: np.ndarray, device: Device, result, calibration, config=None) -> int:
    """Points of ``result`` made invalid because the wobble table has no data at their phase.

    A table node that the calibration sweep did not support is NaN
    (:func:`tofeval.pipeline.corrections.fit_wobble_table`), and the pipeline turns a NaN
    correction into an invalid point. This counts the invalid points whose pixel (flood: every
    pixel, spots: the representative pixel) is above the amplitude threshold at every frequency
    and whose table reads NaN at the measured phase of some frequency: the points a better
    covered sweep would have kept. 0 without a wobble table.
    """
    from tofeval.config import PipelineConfig
    from tofeval.pipeline.phasor import demodulate

    wob = None if calibration is None else calibration.wobble
    if wob is None:
        return 0
    config = config or PipelineConfig()
    dem = demodulate(np.asarray(raw, dtype=np.float64))
    lit = np.all(dem.amplitude >= float(config.amplitude_threshold_dn), axis=0)
    if hasattr(result, "row"):  # spots
        rows, cols = np.asarray(result.row, np.intp), np.asarray(result.col, np.intp)
        phase = dem.phase_rad[:, rows, cols]
        gap = np.zeros(len(rows), dtype=bool)
        for k in range(len(wob.frequencies_hz)):
            gap |= np.isnan(wob.error_at(phase[k], k, rows, cols)) & np.isfinite(phase[k])
        return int(np.count_nonzero(gap & lit[rows, cols] & ~np.asarray(result.valid)))
    gap = np.zeros(lit.shape, dtype=bool)
    for k in range(len(wob.frequencies_hz)):
        p = dem.phase_rad[k]
        gap |= np.isnan(wob.error_at(p, k)) & np.isfinite(p)
    return int(np.count_nonzero(gap & lit & ~np.asarray(result.valid)))

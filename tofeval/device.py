"""What the pipeline must know about a camera: the content of a measurement set's camera.json.

The same ``Device`` comes from a model config (simulated data) or from a measurement set (real
data), so both are processed by exactly the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

from tofeval.camera import Intrinsics


@dataclass(frozen=True)
class Device:
    intrinsics: Intrinsics
    frequencies_hz: tuple[float, ...]
    illumination: str  # "spots" | "flood"
    emitter_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    full_scale_dn: float | None = None  # raw samples at or above it are saturated
    #: for each canonical phase 0, 90, 180, 270 deg, the stored sample taken at it (a
    #: measurement set's ``tap_phases_deg``): ``raw[:, tap_order]`` is what the pipeline reads
    tap_order: tuple[int, int, int, int] = (0, 1, 2, 3)
    #: Gaussian sigma (px) of the lens blur: where a spot pixel's light comes from (0: a sharp
    #: lens, each pixel images its own surface point; ``tofeval.camera.spot_light_origin``)
    psf_sigma_px: float = 0.0

    @classmethod
    def from_config(cls, config, *, illumination: str | None = None) -> Device:
        """The device a model config describes (``illumination`` overrides the light kind)."""
        parallax_on = "parallax" in config.effects.enabled
        e = tuple(config.light.emitter_offset_m) if parallax_on else (0.0, 0.0, 0.0)
        if parallax_on:
            own = config.effects.params.get("parallax", {}).get("offset_m")
            e = tuple(own) if own is not None else e
        sat = config.sensor.full_scale_dn if "saturation" in config.effects.enabled else None
        return cls(config.camera.intrinsics(), tuple(config.sensor.frequencies_hz),
                   illumination or config.light.kind, e, sat,
                   psf_sigma_px=float(config.camera.psf_sigma_px))

    @classmethod
    def from_camera_info(cls, info) -> Device:
        """From ``tofeval.sets.format.CameraInfo`` (a set's camera.json)."""
        return cls(info.intrinsics(), tuple(info.frequencies_hz), info.illumination,
                   tuple(info.emitter_offset_m), info.full_scale_dn, tuple(info.tap_order),
                   float(info.psf_sigma_px))

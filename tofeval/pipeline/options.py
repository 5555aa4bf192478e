"""Options of the raw-to-points pipeline: one frozen pydantic model, nested as ``[pipeline]``.

Every field is used by :func:`tofeval.pipeline.spot_mode.process_spots` or
:func:`tofeval.pipeline.flood_mode.process_flood` (the spot-selection fields by the spot mode only).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PipelineConfig(BaseModel):
    """How raw frames become points (docs/physics.md sections 2, 5-8; the paper's Section 2.3).

    Examples
    --------
    >>> cfg = PipelineConfig(max_filter_window_px=5)
    >>> cfg.amplitude_threshold_dn, cfg.max_filter_window_px
    (20.0, 5)
    """

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)

    amplitude_threshold_dn: float = Field(
        20.0,
        ge=0.0,
        description=(
            "minimum amplitude A (DN, A = sqrt(I^2+Q^2)/2) of a valid point; in spot mode also the "
            "threshold on the Gaussian-filtered amplitude image that selects spot candidates"
        ),
    )
    gaussian_sigma_px: float = Field(
        1.0,
        ge=0.0,
        description="sigma (px) of the Gaussian filter before spot selection; 0 switches it off",
    )
    max_filter_window_px: int = Field(
        3,
        ge=1,
        description=(
            "side (px) of the square maximum filter that keeps one pixel per spot: about half the "
            "spot pitch; an even value is widened by one to stay centred"
        ),
    )
    subpixel: Literal["none", "centroid", "gaussian"] = Field(
        "gaussian",
        description=(
            "sub-pixel spot position: 'none' (pixel centre), 'centroid' (amplitude-weighted mean "
            "over the (2r+1)^2 window minus its minimum) or 'gaussian' (3-point log-parabola per "
            "axis, exact for a Gaussian spot image)"
        ),
    )
    centroid_radius_px: int = Field(
        2,
        ge=1,
        description=(
            "half-width r (px) of the centroid window; for a spot of sigma 1 px the bias reaches "
            "0.16 px with r = 1 and 0.04 px with r = 2 (0.07 px at a 6 px pitch); at low SNR "
            "r = 1 is less noisy (see spots.select_spots)"
        ),
    )
    spot_phasor: Literal["peak", "sum3x3"] = Field(
        "peak",
        description=(
            "phasor kept per spot: 'peak' (the representative pixel, the paper) or 'sum3x3' "
            "(sum of the 3 x 3 phasors around it: more signal)"
        ),
    )
    spot_amplitude: Literal["highest_frequency", "sum"] = Field(
        "highest_frequency",
        description=(
            "amplitude image used to find spots: that of the highest modulation frequency, or "
            "the sum over all frequencies"
        ),
    )
    border_px: int = Field(
        1,
        ge=0,
        description=(
            "spot maxima closer than this (px) to the image edge are rejected: their peak is "
            "unverifiable"
        ),
    )
    unwrap_combine: Literal["high", "weighted"] = Field(
        "high",
        description=(
            "distance reported after dual-frequency unwrapping: 'high' (the highest frequency's, "
            "the paper) or 'weighted' (inverse variance, weights amplitude^2 f^2)"
        ),
    )
    max_unwrap_residual_m: float | None = Field(
        None,
        gt=0.0,
        description=(
            "points whose two unwrapped frequency distances differ by more (m) are invalid; "
            "None: no limit"
        ),
    )
    reject_saturated: bool = Field(
        True,
        description=(
            "mark points invalid when any raw sample they use reaches full scale (needs "
            "full_scale_dn)"
        ),
    )

"""Raw frames to points: demodulation, spot selection, corrections, unwrapping, orchestrators.

Pure computation on arrays (no files, no plots). The calibration file lives in
:mod:`tofeval.calibration_file`.
"""

from tofeval.pipeline.corrections import (
    Calibration,
    TemperatureFit,
    TemperatureModel,
    WobbleTable,
    fit_temperature,
    fit_wobble_table,
    wrap_signed,
)
from tofeval.pipeline.options import PipelineConfig
from tofeval.pipeline.phasor import (
    Demodulated,
    amplitude_image,
    demodulate,
    demodulate_at,
    distance_to_phase_rad,
    phase_from_iq,
    phase_to_distance_m,
    saturated_mask,
    wrap_phase,
)
from tofeval.pipeline.flood import process_flood
from tofeval.pipeline.process import FloodDepth, SpotCloud, process_spots
from tofeval.pipeline.spots import Spots, select_spots, spot_phasor, spot_saturated
from tofeval.pipeline.unwrap import (
    Unwrapped,
    coprime_ratio,
    gross_error_probability,
    gross_error_probability_bound,
    unambiguous_range_m,
    unwrap_two_frequency,
)

__all__ = [
    "Calibration",
    "Demodulated",
    "FloodDepth",
    "PipelineConfig",
    "SpotCloud",
    "Spots",
    "TemperatureFit",
    "TemperatureModel",
    "Unwrapped",
    "WobbleTable",
    "amplitude_image",
    "coprime_ratio",
    "demodulate",
    "demodulate_at",
    "distance_to_phase_rad",
    "fit_temperature",
    "fit_wobble_table",
    "gross_error_probability",
    "gross_error_probability_bound",
    "phase_from_iq",
    "phase_to_distance_m",
    "process_flood",
    "process_spots",
    "saturated_mask",
    "select_spots",
    "spot_phasor",
    "spot_saturated",
    "unambiguous_range_m",
    "unwrap_two_frequency",
    "wrap_phase",
    "wrap_signed",
]

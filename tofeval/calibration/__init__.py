"""tofeval.calibration."""

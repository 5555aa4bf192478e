"""Calibration: fitting the corrections the pipeline applies, and the calibration file.

``bench`` runs the bench procedures (a delay sweep for the wobble tables, a temperature sweep for
the drift coefficient) on measured or simulated frames and fits them with the fitting functions
of ``tofeval.pipeline.corrections``, which also owns the correction types (``Calibration``,
``WobbleTable``, ``GlobalWobbleTable``, ``TemperatureModel``) because the pipeline applies them.
``file`` writes and reads them as one ``.npz`` (format ``tofeval.calibration/1``). May import
the root modules, ``tofeval.sim`` (the simulated bench) and ``tofeval.pipeline``.
"""

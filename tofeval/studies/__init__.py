"""Studies: one module per experiment kind, each with ``run(config, ctx) -> StudyOutput``.

- ``paper_fig11``: the paper's flood-versus-spots comparison (Section 4, Fig. 11).
- ``mechanism``: how the spot concentration gain sets the range and power ratios.

``bench`` holds the simulated bench the studies share (wall frames, calibration frames).
"""

"""tofeval: a phase (AMCW) time-of-flight camera model, raw pipeline, calibration and evaluation.

Conventions (see README "Conventions"): SI units everywhere (m, s, Hz, W, degC); raw frames have
shape ``(n_freq, 4, H, W)`` with ``S_k = B + A cos(phi - theta_k)``, ``theta_k = 0, 90, 180, 270``
degrees; distances called ``radial`` run along the pixel ray, ``z`` is the optical-axis coordinate.
"""

__version__ = "0.1.0"

import os as _os

# numba's parallel kernels: OpenMP first, then its own work queue. Its default order tries TBB
# first and warns when the TBB it finds is older than it supports (true of common installs).
_os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")

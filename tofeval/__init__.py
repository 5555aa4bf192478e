"""tofeval: a phase (AMCW) time-of-flight camera model, raw pipeline, calibration and evaluation.

The data flow, one subpackage per step: ``sim`` (scene + light + sensor + ``effects`` -> raw
frames) -> ``pipeline`` (raw -> corrected, unwrapped points) with ``calibration`` (the
corrections it applies) -> ``sets`` (measurement sets on disk) -> ``fit`` (model against
measurement: compare, diagnose) -> ``report`` -> ``runner`` and ``studies`` (experiments) ->
``cli``. A subpackage imports only the ones before it (its ``__init__`` says which); ``fusion``
and ``metrics`` are separate leaf packages that never import tofeval.

The root holds only what every step shares: ``errors`` (the one-line InputError), ``config``
(the camera model's pydantic sections, loaded from TOML), ``camera`` (intrinsics, rays, the
bistatic range), ``device`` (what the pipeline must know of a camera), ``conditions`` (one
capture's bench conditions), ``io`` (atomic writes, strict JSON, raw frames, clouds, depth PNGs)
and ``warmup`` (compiles every kernel once at set-up).

Conventions (README "Conventions", docs/physics.md): SI units everywhere (m, s, Hz, W, degC); raw
frames have shape ``(n_freq, 4, H, W)`` with ``S_k = B + A cos(phi - theta_k)``,
``theta_k = 0, 90, 180, 270`` degrees; distances called ``radial`` run along the pixel ray, ``z``
is the optical-axis coordinate.
"""

__version__ = "0.1.0"

import os as _os

# numba's parallel kernels: OpenMP first, then its own work queue. Its default order tries TBB
# first and warns when the TBB it finds is older than it supports (true of common installs).
_os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")

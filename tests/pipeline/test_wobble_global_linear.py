"""The global wobble model read LINEARLY: the fit must be exact for a piecewise-linear wobble.

``fit_global_wobble_table(..., interpolation="linear")`` fits the table with the basis the
table is read with (``GlobalWobbleTable``: the read IS the model). A wobble that is itself the
periodic piecewise-linear interpolant of node values ``g_k`` (zero mean, the gauge), seen by
pixels with fixed offsets ``delta_p``, is therefore recovered exactly from noise-free sweep
nodes: the table equals ``g_k`` and the offsets ``delta_p``, to float32 storage (~1e-8 rad).
"""

from __future__ import annotations

import numpy as np

from tofeval.pipeline import wrap_phase, wrap_signed
from tofeval.pipeline.corrections import fit_global_wobble_table

TWO_PI = 2 * np.pi
N_NODES = 48


def _node_values():
    k = np.arange(N_NODES)
    g = 0.05 * np.sin(4 * TWO_PI * k / N_NODES + 0.3) + 0.012 * np.cos(3 * TWO_PI * k / N_NODES)
    return g - g.mean()


def _linear_read(g, phase):
    """Periodic piecewise-linear interpolation of node values g at phases in [0, 2 pi)."""
    x = np.asarray(phase) * N_NODES / TWO_PI
    k = np.floor(x).astype(int)
    f = x - k
    return (1 - f) * g[k % N_NODES] + f * g[(k + 1) % N_NODES]


def test_linear_global_fit_recovers_a_piecewise_linear_wobble_exactly():
    rng = np.random.default_rng(5)
    h, w, steps = 6, 8, 24
    g = _node_values()
    delta = 0.3 * rng.uniform(-1, 1, (1, h, w))  # per-pixel delays (rad)
    meas = rng.uniform(0, TWO_PI, (1, steps, h, w))  # measured phases: every node supported
    err = delta[:, None] + _linear_read(g, meas)  # e = delta_p + g(phi_meas)
    true = wrap_phase(meas - err)
    tab = fit_global_wobble_table(meas, true, frequencies_hz=(100e6,), n_nodes=N_NODES,
                                  interpolation="linear")
    assert tab.interpolation == "linear"
    np.testing.assert_allclose(tab.table_rad[0], g, atol=1e-6, rtol=0)
    np.testing.assert_allclose(wrap_signed(tab.offset_rad - delta), 0.0, atol=1e-6)
    # held-out phases: the table's read equals the exact error delta_p + g(phi)
    phase = rng.uniform(0, TWO_PI, (h, w))
    np.testing.assert_allclose(tab.error_at(phase, 0), delta[0] + _linear_read(g, phase),
                               atol=2e-6, rtol=0)

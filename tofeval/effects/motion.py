"""``motion``: the target moves radially while the sub-frames of one frame are integrated.

The four phase samples of a frequency are integrated one after the other (sub-frames of period
``subframe_period_s``), and the frequencies one after the other: sample ``k`` of frequency ``j``
(in the order of ``sensor.frequencies_hz``) is integrated at

    t_jk = (4 j + k - (4 F - 1) / 2) * subframe_period_s          (F frequencies)

from the middle of the frame, where the scene is where the conditions put it. A scene moving
radially at ``velocity_m_per_s`` (positive: away) lengthens every light path by
``2 v t_jk`` for that sample, so each sample sees the light at its own phase,
``phi + (4 j + k - (4 F - 1) / 2) delta_j`` with ``delta_j = 4 pi f_j v T_sub / c``. Forward
model: the taps of each sample are those of the phasors delayed by that path (every harmonic;
the ``taps`` hook, which reads the phasors and the correlation the simulator built; list it
after ``wobble`` and before ``noise``): exactly the static frame's sample under an internal
delay of ``2 v t_jk / c``. The amplitude's change with distance over a frame (``2 v t / d``:
3.5e-3 of the amplitude at 1 m, 0.5 m/s and 3.5 sub-frames of 1 ms) is left out.

First order in ``delta``: with ``S_k = B + A cos(phi + k delta - theta_k)``,
``dI = -2 A delta sin(phi)``, ``dQ = 4 A delta cos(phi)``, so the phase errs by
``delta (1 + cos^2 phi) = delta (3/2 + cos(2 phi) / 2)`` beyond the first sample's; from the
middle of the frame, in distance,

    bias_j = v T_sub * (4 j - 2 F + 2 + cos(2 phi_j) / 2)

a second-harmonic wobble of amplitude ``v T_sub / 2`` and, with two frequencies, each
frequency seeing the target where it was during its own four sub-frames (-2 and +2 sub-frames:
they disagree by ``4 v T_sub``, which the unwrapping has to absorb).

Signature: the column ``v (4 j - 2 F + 2 + cos(2 psi) / 2)`` with ``v`` a logged captures.csv
column ``velocity_m_per_s`` (the coefficient is then ``T_sub`` in s); the frequencies in the
order of ``frequency_index`` (highest first). Without a logged velocity it has no column: the
constant part is a per-frequency offset and the ``cos 2 psi`` part the wobble's order 2
(unequal phase steps).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.conditions import CATALOG_COLUMNS
from tofeval.effects.base import DEMOD_PHASE_COLUMN, Effect, frequency_index
from tofeval.sim.forward import PHASE_OFFSETS_RAD, Taps

#: the captures.csv column (an extra one) of a logged radial velocity (m/s)
VELOCITY_COLUMN = CATALOG_COLUMNS[1]
_PHASORS, _TERMS = "motion_phasors", "motion_terms"


class MotionParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    velocity_m_per_s: float = Field(
        0.5, description="radial velocity of the scene (m/s; positive: away from the camera)")
    subframe_period_s: float = Field(
        1e-3, gt=0, description="time from one phase sample's integration to the next (s): "
        "integration plus readout")


def subframe_times_s(n_freq: int, period_s: float) -> np.ndarray:
    """``(F, 4)`` times of each sample's integration from the middle of the frame (s)."""
    idx = np.arange(4 * n_freq, dtype=np.float64).reshape(n_freq, 4)
    return (idx - (4 * n_freq - 1) / 2.0) * period_s


def _image(phasors, order: int) -> np.ndarray:
    h = phasors.harmonic
    return h.peek(order) if hasattr(h, "peek") else h[order]


class Motion(Effect):
    """Radial motion of the scene during the sub-frames of a frame."""

    name = "motion"
    Params = MotionParams
    covariates = (VELOCITY_COLUMN,)
    signature = ("second-harmonic wobble v T_sub / 2 cos(2 phi) and a disagreement of the "
                 "frequencies, both proportional to the velocity")
    separating_hint = ("the same geometry static and moving (a logged velocity_m_per_s): the "
                       "error scales with the velocity")
    reads_demod_phase = True
    reduced_by = "shorter sub-frames (integration plus readout), or a static target"
    #: its hooks draw nothing (the simulator may keep the signal)
    deterministic_signal = True

    def correlation(self, harmonics, ctx):
        ctx.extras[_TERMS] = list(harmonics)
        return harmonics

    def phasors(self, phasors, ctx):
        ctx.extras[_PHASORS] = phasors
        return phasors

    def path_change_m(self, n_freq: int) -> np.ndarray:
        """``(F, 4)`` extra light path of each sample (m): ``2 v t_jk``."""
        p = self.params
        return 2.0 * p.velocity_m_per_s * subframe_times_s(n_freq, p.subframe_period_s)

    def taps(self, taps, ctx):
        """Each sample's modulated electrons ``m_k`` from the phasors delayed by its path:
        ``m_k += (C_d / 2) sum_h a_h Re(Z_h e^{i (psi_h - h theta_k)} (e^{i h alpha_k} - 1))``
        (``tofeval.sim.sensor``'s taps, the change only)."""
        phasors, terms = ctx.extras.get(_PHASORS), ctx.extras.get(_TERMS)
        if phasors is None or terms is None or self.params.velocity_m_per_s == 0:
            return taps
        f = ctx.frequencies_hz
        n_f = len(f)
        half_c = 0.5 * float(ctx.config.sensor.demodulation_contrast)
        alpha = 2.0 * np.pi * f[:, None] * self.path_change_m(n_f) / SPEED_OF_LIGHT  # (F, 4)
        a, b = np.array(taps.a, dtype=np.float64), np.array(taps.b, dtype=np.float64)
        for t in terms:
            z = np.asarray(_image(phasors, int(t.order)))
            for j in range(n_f):
                amp, psi = t.at(j)
                if amp == 0:
                    continue
                for k in range(4):
                    w = (half_c * amp * np.exp(1j * (psi - t.order * PHASE_OFFSETS_RAD[k]))
                         * (np.exp(1j * t.order * alpha[j, k]) - 1.0))
                    dm = w.real * z[j].real - w.imag * z[j].imag
                    a[j, k] += dm
                    b[j, k] -= dm
        return Taps(a, b)

    def _column(self, points):
        key = next((k for k in (DEMOD_PHASE_COLUMN, "model_phase_rad") if k in points), None)
        if key is None:
            return None
        psi = np.asarray(points[key], dtype=np.float64)
        j = frequency_index(points)
        n_f = int(j.max()) + 1 if j.size else 1
        return 4.0 * j - 2.0 * n_f + 2.0 + 0.5 * np.cos(2.0 * psi)

    def basis(self, points):
        """``v (4 j - 2 F + 2 + cos(2 psi) / 2)`` with ``v`` the logged velocity (coefficient:
        ``T_sub``, s); None without a logged velocity (a per-frequency offset and the wobble's
        order 2: nothing of its own to fit)."""
        col = self._column(points)
        if col is None or VELOCITY_COLUMN not in points:
            return None
        v = np.asarray(points[VELOCITY_COLUMN], dtype=np.float64)
        return (col * np.where(np.isfinite(v), v, 0.0))[:, None]

    def parameters_from_fit(self, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        return {"subframe_period_s": float(coef[0]) if coef.size else float("nan")}

    def identifiable(self, points) -> bool:
        """A logged velocity that takes at least two values, and phases the demodulator sees
        covering at least 3 of 8 bins of the cos(2 psi) period at each frequency."""
        if VELOCITY_COLUMN not in points or "model_phase_rad" not in points:
            return False
        v = np.asarray(points[VELOCITY_COLUMN], dtype=np.float64)
        if np.unique(np.round(v[np.isfinite(v)], 9)).size < 2:
            return False
        phase = np.asarray(points["model_phase_rad"], dtype=np.float64)
        fi = frequency_index(points)
        for j in np.unique(fi):
            sel = np.isfinite(phase) & (fi == j)
            bins = np.unique(np.floor(np.mod(2 * phase[sel], 2 * np.pi) / (np.pi / 4)))
            if bins.size < 3:
                return False
        return True

"""``tap_mismatch``: per-tap gain and offset maps (PRNU, DSNU) acting on the taps.

Every tap of every pixel converts light with its own gain (photo-response non-uniformity) and
adds its own dark offset (dark-signal non-uniformity), and a systematic difference between the
taps that read the four phase samples is common to every pixel. Forward model, for tap
``t`` (A, B) of phase sample ``k`` (0, 90, 180, 270 deg) at pixel ``p``, before the demodulation:

    tap'[t, k, p] = (1 + tap_gain_rel[k] + prnu_sigma_rel * n[t, k, p]) * tap[t, k, p]
                    + (tap_offset_dn[k] + dsnu_sigma_dn * m[t, k, p]) * gain_e_per_dn

(``n``, ``m`` standard normal maps fixed by ``pattern_seed``: the same camera every run; the
same at every frequency). List it before ``noise`` and ``saturation``: PRNU scales the
collected charge and DSNU is charge too, so both are in the shot noise and in the full well.

With ``S_k = B + A cos(phi - theta_k)``, a relative gain error ``e_k`` and an offset ``o_k``
(DN) of sample k move ``I = S1 - S3`` and ``Q = S2 - S4`` by

    dI = (e1 - e3) B + (e1 + e3) A cos(phi) + o1 - o3
    dQ = (e2 - e4) B + (e2 + e4) A sin(phi) + o2 - o4

and the phase, to first order (``dphi = (I dQ - Q dI) / |Z|^2``), by

    dphi = (u cos(phi) - v sin(phi)) / A + ((e2 + e4) - (e1 + e3)) / 4 * sin(2 phi)
    u = ((e2 - e4) B + o2 - o4) / 2,   v = ((e1 - e3) B + o1 - o3) / 2

a first-harmonic wobble (period d_amb, scaled by B / A for gains, 1 / A for offsets) plus a
second harmonic. A gain ``eps`` of the 0-degree tap alone gives
``dphi = -(eps / 2) sin(phi) (B / A + cos(phi))`` and an amplitude error
``dA / A = (eps / 2) cos(phi) (B / A + cos(phi))``. A differential readout (B = 0 in the
samples) keeps the second harmonic of the systematic gains and the offsets' first harmonic; a
gain difference between a sample's tap A and tap B (PRNU) leaves ``(e_A - e_B)`` times the
tap's mean, a first harmonic that scales with the mean over A.

Signature: per frequency, ``cos(psi)``, ``sin(psi)`` (the gains' part: B / A = (1 + N_bg / N) /
C_d is constant where the background is small against the signal), ``cos(psi) / A``,
``sin(psi) / A`` (the offsets' part, in DN) and ``sin(2 psi)``, ``psi`` the phase the
demodulator sees: the set's mean pattern. The random per-pixel part shows only as a pixel
pattern that changes with distance.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects.base import DEMOD_PHASE_COLUMN, Effect, per_frequency, phases_cover
from tofeval.sim.forward import Taps


class TapMismatchParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    prnu_sigma_rel: float = Field(
        0.01, ge=0, le=0.5, description="per-pixel, per-tap relative gain sigma (PRNU; 1 % is "
        "a typical datasheet value)")
    dsnu_sigma_dn: float = Field(
        2.0, ge=0, description="per-pixel, per-tap dark offset sigma (DSNU, DN)")
    tap_gain_rel: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0), description="relative gain error of phase samples 0, 90, 180, "
        "270 deg common to every pixel (systematic tap mismatch)")
    tap_offset_dn: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0), description="offset of phase samples 0, 90, 180, 270 deg common "
        "to every pixel (DN)")
    pattern_seed: int = Field(20242, ge=0, description="seed of the camera's fixed maps")


class TapMismatch(Effect):
    """Per-tap gain (PRNU) and offset (DSNU) maps, before the demodulation."""

    name = "tap_mismatch"
    Params = TapMismatchParams
    covariates = ("model_phase_rad",)
    signature = ("first-harmonic wobble in phase (period d_amb) scaled by 1/A, plus a second "
                 "harmonic; a pixel pattern that changes with distance")
    separating_hint = ("a distance or delay sweep over a whole unambiguous range at two "
                       "amplitudes (the first harmonic scales with 1/A, the wobble does not)")
    reads_demod_phase = True
    reduced_by = "a per-tap flat-field (gain) and dark-frame (offset) calibration of the sensor"
    #: named candidate only: its sin(2 psi) column is the wobble's order 2 and its 1 / A columns
    #: fit any amplitude-dependent phase error, so it would enter the diagnosis of every
    #: distance sweep (issue 22 item 6 re-runs the battery with it)
    default_candidate = False
    #: the taps hook draws nothing (the maps are fixed): the signal before it may be kept
    deterministic_signal = True

    def maps(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """``(gain, offset_dn)``, each ``(2, 4, H, W)``: tap A / B of each phase sample (kept
        for the last shape; read-only)."""
        kept = getattr(self, "_maps", None)
        if kept is not None and kept[0] == tuple(shape):
            return kept[1], kept[2]
        gain, offset = self._draw_maps(tuple(shape))
        gain.setflags(write=False)
        offset.setflags(write=False)
        self._maps = (tuple(shape), gain, offset)
        return gain, offset

    def _draw_maps(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        h, w = shape
        gain = 1.0 + np.asarray(p.tap_gain_rel, dtype=np.float64)[None, :, None, None]
        offset = np.asarray(p.tap_offset_dn, dtype=np.float64)[None, :, None, None]
        gain = np.broadcast_to(gain, (2, 4, h, w)).copy()
        offset = np.broadcast_to(offset, (2, 4, h, w)).copy()
        if p.prnu_sigma_rel > 0 or p.dsnu_sigma_dn > 0:
            rng = np.random.default_rng([p.pattern_seed, h, w])
            gain += p.prnu_sigma_rel * rng.standard_normal((2, 4, h, w))
            offset += p.dsnu_sigma_dn * rng.standard_normal((2, 4, h, w))
        return gain, offset

    def taps(self, taps, ctx):
        gain, offset_dn = self.maps(ctx.shape)
        e_per_dn = float(ctx.config.sensor.adc_gain_e_per_dn)
        a = taps.a * gain[0][None]
        a += e_per_dn * offset_dn[0][None]
        b = taps.b * gain[1][None]
        b += e_per_dn * offset_dn[1][None]
        return Taps(a, b)

    def basis(self, points):
        key = next((k for k in (DEMOD_PHASE_COLUMN, "model_phase_rad") if k in points), None)
        if key is None:
            return None
        psi = np.asarray(points[key], dtype=np.float64)
        amp_key = "amplitude_smooth_dn" if "amplitude_smooth_dn" in points else "amplitude_dn"
        amp = np.asarray(points[amp_key], dtype=np.float64)
        inv = np.where(np.isfinite(amp) & (amp > 0), 1.0 / np.where(amp > 0, amp, 1.0), 0.0)
        scale = SPEED_OF_LIGHT / (4 * np.pi * np.asarray(points["frequency_hz"], np.float64))
        cos, sin = np.cos(psi), np.sin(psi)
        cols = np.column_stack([scale * cos, scale * sin, scale * cos * inv, scale * sin * inv,
                                scale * np.sin(2 * psi)])
        return per_frequency(points, cols)

    def parameters_from_fit(self, coef):
        """Per frequency: the first harmonic's parts that scale with B / A (``u_rel``,
        ``v_rel``: ``(e2 - e4) B / (2 A)`` is ``u_rel`` where B / A holds still) and with 1 / A
        (``u_dn``, ``v_dn``), and the gain imbalance ``(e2 + e4) - (e1 + e3)``."""
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        out = {}
        for j in range(len(coef) // 5):
            u_rel, minus_v_rel, u, minus_v, s2 = coef[5 * j:5 * j + 5]
            out[f"u_rel_f{j}"] = float(u_rel)
            out[f"v_rel_f{j}"] = float(-minus_v_rel)
            out[f"u_dn_f{j}"] = float(u)
            out[f"v_dn_f{j}"] = float(-minus_v)
            out[f"gain_imbalance_rel_f{j}"] = float(4 * s2)  # (e2 + e4) - (e1 + e3) = 4 s2
        return out

    def identifiable(self, points) -> bool:
        """The phases the demodulator sees must cover at least 5 of 8 eighths of the circle at
        each frequency (a first harmonic), from at least 3 distances or internal delays."""
        if "model_phase_rad" not in points:
            return False
        return phases_cover(points, multiple=1, min_eighths=5)

"""Forward simulation: scene + camera + light + sensor + effects + conditions + seed -> raw frames.

``Simulator(config).frame(conditions, seed=...)`` returns a ``Simulation`` whose ``raw`` has
shape ``(n_freq, 4, H, W)`` in DN. Everything follows from the config's physical parameters;
the same config, conditions and seed give the same frame, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval import light as light_mod
from tofeval.conditions import Conditions
from tofeval.effects import Effect, build_effects
from tofeval.forward import Context, Harmonic, Phasors, Returns
from tofeval.scene import GroundTruth, Scene, ground_truth, scene_from_spec
from tofeval.sensor import aggregate, expected_taps, taps_to_raw


@dataclass(frozen=True)
class Simulation:
    """One simulated frame and its ground truth."""

    raw: NDArray  # (n_freq, 4, H, W) DN
    truth: GroundTruth  # per pixel, seen from the camera centre
    spots: light_mod.SpotTruth | None  # spot mode: where every spot landed
    conditions: Conditions
    emitter_m: NDArray[np.float64]
    phasors: Phasors  # noise-free per-pixel signal (diagnostics: direct/global light maps)
    offset_e: NDArray[np.float64]  # unmodulated background electrons per sample (both taps)

    @property
    def frequencies_hz(self):
        return None


class Simulator:
    """A camera model ready to simulate frames; caches what does not change between frames."""

    def __init__(self, config, *, effects: list[Effect] | None = None,
                 scene_base: Path | None = None) -> None:
        self.config = config
        self.effects = (build_effects(config.effects.enabled, config.effects.params)
                        if effects is None else list(effects))
        self.intrinsics = config.camera.intrinsics()
        self.etendue_m2sr = light_mod.pixel_etendue_m2sr(config.camera, self.intrinsics)
        self.scene_base = scene_base
        self._spot_dirs = (light_mod.spot_directions(config.light.spots)
                           if config.light.kind == "spots" else None)
        self._scenes: dict[str, Scene] = {}
        self._truths: dict[tuple, GroundTruth] = {}

    @property
    def effect_names(self) -> list[str]:
        return [e.name for e in self.effects]

    def scene_for(self, conditions: Conditions) -> Scene:
        if conditions.scene != "plane":
            if conditions.scene not in self._scenes:
                self._scenes[conditions.scene] = scene_from_spec(
                    conditions.scene, distance_m=None, base=self.scene_base)
            return self._scenes[conditions.scene]
        return scene_from_spec("plane", distance_m=conditions.distance_m,
                               tilt_x_deg=conditions.tilt_x_deg, tilt_y_deg=conditions.tilt_y_deg)

    def _truth(self, scene: Scene, conditions: Conditions) -> GroundTruth:
        key = (conditions.scene, conditions.distance_m, conditions.tilt_x_deg, conditions.tilt_y_deg)
        if key not in self._truths:
            if len(self._truths) > 64:
                self._truths.clear()
            self._truths[key] = ground_truth(scene, self.intrinsics)
        return self._truths[key]

    def context(self, conditions: Conditions, rng: np.random.Generator,
                scene: Scene | None = None) -> Context:
        cfg = self.config
        scene = self.scene_for(conditions) if scene is None else scene
        truth = self._truth(scene, conditions) if scene is None or conditions.scene == "plane" \
            or scene is self._scenes.get(conditions.scene) else ground_truth(scene, self.intrinsics)
        ctx = Context(cfg, self.intrinsics, conditions, scene, truth, rng)
        ctx.etendue_m2sr = self.etendue_m2sr
        ctx.electrons_per_w = light_mod.electrons_per_watt(
            conditions.integration_time_s, cfg.sensor.quantum_efficiency, cfg.light.wavelength_m)
        e = np.zeros(3)
        for eff in self.effects:
            e = eff.emitter(e, ctx)
        ctx.emitter_m = np.asarray(e, dtype=np.float64)
        return ctx

    def direct_returns(self, ctx: Context) -> tuple[Returns, light_mod.SpotTruth | None]:
        cfg = self.config
        refl = ctx.conditions.reflectivity
        if cfg.light.kind == "flood":
            r = light_mod.flood_returns(
                light_cfg=cfg.light, intrinsics=self.intrinsics, truth=ctx.truth,
                emitter_m=ctx.emitter_m, reflectivity=refl, etendue_m2sr=self.etendue_m2sr,
                electrons_per_w=ctx.electrons_per_w)
            return r, None
        spots = light_mod.spot_truth(
            light_cfg=cfg.light, camera_cfg=cfg.camera, intrinsics=self.intrinsics,
            scene=ctx.scene, emitter_m=ctx.emitter_m, reflectivity=refl,
            directions=self._spot_dirs)
        ctx.extras["spots"] = spots
        r = light_mod.spot_returns(spots, intrinsics=self.intrinsics,
                                   electrons_per_w=ctx.electrons_per_w)
        return r, spots

    def harmonics(self, ctx: Context) -> list[Harmonic]:
        terms = [Harmonic(1, 1.0)]
        for eff in self.effects:
            terms = eff.correlation(terms, ctx)
        return terms

    def signal(self, conditions: Conditions, *, rng: np.random.Generator | None = None,
               scene: Scene | None = None):
        """Noise-free per-pixel phasors and background: (ctx, phasors, offset_e, harmonics, spots)."""
        rng = np.random.default_rng(0) if rng is None else rng
        ctx = self.context(conditions, rng, scene)
        returns, spots = self.direct_returns(ctx)
        if conditions.delay_s:
            # internal modulation delay (calibration sweeps): the light leaves later by delay_s
            returns = returns.with_delay(SPEED_OF_LIGHT * conditions.delay_s)
        for eff in self.effects:
            returns = eff.returns(returns, ctx)
        terms = self.harmonics(ctx)
        phasors = aggregate(returns, self.intrinsics.shape, ctx.frequencies_hz,
                            [t.order for t in terms])
        for eff in self.effects:
            phasors = eff.phasors(phasors, ctx)
        cfg = self.config
        offset = np.full(self.intrinsics.shape,
                         2.0 * cfg.sensor.dark_current_e_per_s * conditions.integration_time_s)
        for eff in self.effects:
            offset = eff.background(offset, ctx)
        return ctx, phasors, offset, terms, spots

    def frame(self, conditions: Conditions, *, seed: int | np.random.Generator | None = 0,
              scene: Scene | None = None, dtype=np.float64) -> Simulation:
        """Simulate one raw frame under ``conditions``."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        ctx, phasors, offset, terms, spots = self.signal(conditions, rng=rng, scene=scene)
        cfg = self.config
        taps = expected_taps(phasors, offset, terms, cfg.sensor.demodulation_contrast)
        for eff in self.effects:
            taps = eff.taps(taps, ctx)
        raw = taps_to_raw(taps, cfg.sensor)
        for eff in self.effects:
            raw = eff.raw(raw, ctx)
        return Simulation(raw.astype(dtype, copy=False), ctx.truth, spots, conditions,
                          ctx.emitter_m, phasors, offset)

    def amplitude_dn(self, conditions: Conditions, *, scene: Scene | None = None):
        """Noise-free fundamental amplitude per pixel ``(n_freq, H, W)`` in DN, and the spots."""
        _, phasors, _, _, spots = self.signal(conditions, scene=scene)
        s = self.config.sensor
        amp = s.demodulation_contrast * np.abs(phasors.harmonic[1]) / 2.0 / s.adc_gain_e_per_dn
        if s.output == "differential":
            amp = 2.0 * amp
        return amp, spots


def simulate(config, conditions: Conditions | None = None, *, seed: int = 0,
             effects: list[Effect] | None = None, scene: Scene | None = None) -> Simulation:
    """One frame with a fresh ``Simulator`` (convenience; sweeps should reuse a Simulator)."""
    return Simulator(config, effects=effects).frame(conditions or Conditions(), seed=seed,
                                                     scene=scene)


def auto_exposure(simulator: Simulator, conditions: Conditions, *, scene: Scene | None = None):
    """Automatic integration time for these conditions (the config's ``[exposure]``).

    Returns ``(Exposure, conditions with that integration time)``. With ``exposure.auto`` off,
    the conditions' own integration time is kept.
    """
    from tofeval.exposure import Exposure, auto_integration_time, spot_peak_amplitudes

    ex = simulator.config.exposure
    if not ex.auto:
        return Exposure(conditions.integration_time_s, float("nan"), False), conditions
    amp, spots = simulator.amplitude_dn(conditions, scene=scene)
    a0 = amp[0]
    stat = (spot_peak_amplitudes(a0, spots, simulator.intrinsics) if spots is not None
            else a0[np.isfinite(a0) & (a0 > 0)])
    e = auto_integration_time(stat, conditions.integration_time_s,
                              target_dn=ex.target_amplitude_dn, percentile=ex.percentile,
                              t_min_s=ex.integration_time_min_s, t_max_s=ex.integration_time_max_s)
    return e, conditions.replace(integration_time_s=e.integration_time_s)

"""Forward simulation: scene + camera + light + sensor + effects + conditions + seed -> raw frames.

``Simulator(config).frame(conditions, seed=...)`` returns a ``Simulation`` whose ``raw`` has
shape ``(n_freq, 4, H, W)`` in DN. Everything follows from the config's physical parameters;
the same config, conditions and seed give the same frame, bit for bit.

Speed (``benchmarks/bench_simulator.py`` measures it against a plain reference implementation):

- the noise-free signal of the last conditions is kept, so repeated frames of one capture only
  draw noise. This is done when every effect's hooks before the taps stage are deterministic
  (the built-in effects, or an effect class with ``deterministic_signal = True``) and no
  ``phasors`` hook replaced the phasors;
- the light paths are kept too, and conditions that differ only in the module temperature or
  the internal delay reuse them: those enter as a delay common to every path (``delay_s`` and
  the effects' ``delay`` hooks), so a temperature or delay sweep only evaluates the correlation
  waveform at the shifted phases. Done when every effect is a built-in one (they read the
  temperature only in ``delay``) and none has a ``phasors`` hook;
- when the taps and raw hooks are those of ``noise`` and ``saturation`` only (``single_tap``
  output), the readout is fused: expected taps (from the light paths), noise, full
  well, gain, quantisation and ADC clipping run in compiled kernels (``tofeval.sim.kernel``)
  over cache-sized chunks of the frame, drawing exactly the random numbers (and computing
  exactly the float32 values) that the effects' own hooks would;
- ``Simulator.readout_threads = 2`` draws the normals in a second thread while the first
  computes the signal and processes the chunks already drawn (same numbers, bit for bit).
"""

from __future__ import annotations

import copy
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.conditions import Conditions
from tofeval.effects import Effect, build_effects
from tofeval.effects import noise as noise_mod
from tofeval.effects.ambient import AmbientLight
from tofeval.effects.fppn import Fppn
from tofeval.effects.integration_time_offset import IntegrationTimeOffset
from tofeval.effects.intensity_bias import IntensityBias
from tofeval.effects.noise import Noise
from tofeval.effects.parallax import Parallax
from tofeval.effects.saturation import Saturation
from tofeval.effects.temperature import TemperatureDrift
from tofeval.effects.warmup import Warmup
from tofeval.effects.wobble import Wobble
from tofeval.errors import InputError
from tofeval.sim import light as light_mod
from tofeval.sim.forward import Context, Harmonic, Phasors, Returns
from tofeval.sim.scene import GroundTruth, Scene, ground_truth, scene_from_spec
from tofeval.sim.sensor import PathPhasors, aggregate, expected_taps, tap_signal, taps_to_raw
from tofeval.sim.waveform import peak_tap_swing

#: effects whose hooks before the taps stage draw no random numbers (their signal can be reused)
_DETERMINISTIC_SIGNAL = (Noise, AmbientLight, Saturation, Wobble, TemperatureDrift, Parallax,
                         IntensityBias, IntegrationTimeOffset, Fppn, Warmup)
_LOG = logging.getLogger("tofeval.sim")
#: elements per chunk of the fused readout (float32: 128 KiB per buffer, stays in cache)
_CHUNK = 32768


@dataclass(frozen=True)
class Simulation:
    """One simulated frame and its ground truth."""

    raw: NDArray  # (n_freq, 4, H, W) DN
    truth: GroundTruth  # per pixel, seen from the camera centre
    spots: light_mod.SpotTruth | None  # spot mode: where every spot landed
    conditions: Conditions
    emitter_offset_m: NDArray[np.float64]
    #: noise-free per-pixel signal (diagnostics: direct/global light maps); ``offset_e``:
    #: unmodulated background electrons per sample (both taps). Both may be read-only views of
    #: the simulator's kept signal: copy them to change them.
    phasors: Phasors
    offset_e: NDArray[np.float64]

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
        self._spot_dirs = (light_mod.projector_directions(config.light.spots)
                           if config.light.kind == "spots" else None)
        self._scenes: dict[str, Scene] = {}
        self._truths: dict[tuple, GroundTruth] = {}
        self._signal_cache: tuple | None = None
        self._paths_cache: tuple | None = None
        self._warned: set = set()

    #: threads of the fused readout: 2 draws the normals while the chunks drawn are processed
    readout_threads: int = 1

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
        key = (conditions.scene, conditions.distance_m, conditions.tilt_x_deg,
               conditions.tilt_y_deg)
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
        ctx.emitter_offset_m = np.asarray(e, dtype=np.float64)
        return ctx

    def direct_returns(self, ctx: Context) -> tuple[Returns, light_mod.SpotTruth | None]:
        cfg = self.config
        refl = ctx.conditions.reflectivity
        if cfg.light.kind == "flood":
            r = light_mod.flood_returns(
                light_cfg=cfg.light, intrinsics=self.intrinsics, truth=ctx.truth,
                emitter_offset_m=ctx.emitter_offset_m, reflectivity=refl,
                etendue_m2sr=self.etendue_m2sr, electrons_per_w=ctx.electrons_per_w)
            return r, None
        spots = light_mod.spot_truth(
            light_cfg=cfg.light, camera_cfg=cfg.camera, intrinsics=self.intrinsics,
            scene=ctx.scene, emitter_offset_m=ctx.emitter_offset_m, reflectivity=refl,
            directions=self._spot_dirs)
        ctx.extras["spots"] = spots
        r = light_mod.spot_returns(spots, intrinsics=self.intrinsics,
                                   electrons_per_w=ctx.electrons_per_w,
                                   emitter_offset_m=ctx.emitter_offset_m)
        return r, spots

    #: what a correlation waveform whose taps would go below zero light does: ``"warn"`` (log a
    #: warning naming the contrast it allows, once per waveform, and clamp the taps at zero, as
    #: a synthetic waveform of a fit test may need) or ``"refuse"`` (an InputError)
    unphysical_taps: str = "warn"

    def harmonics(self, ctx: Context) -> list[Harmonic]:
        """The correlation's terms (the effects' ``correlation`` hooks). A waveform whose taps
        would go below zero at the sensor's contrast is never clamped silently: it is logged
        (or refused, :attr:`unphysical_taps`; ``tofeval.sim.waveform``)."""
        terms = [Harmonic(1, 1.0)]
        for eff in self.effects:
            terms = eff.correlation(terms, ctx)
        contrast = float(self.config.sensor.demodulation_contrast)
        peak = peak_tap_swing(terms, len(ctx.frequencies_hz))
        if contrast * peak > 1.0 + 1e-9:
            msg = (f"{contrast:g} with this correlation waveform (its peak is {peak:.4f} of the "
                   f"fundamental) puts the taps below zero light: at most {1.0 / peak:.4f} "
                   "(docs/physics.md section 7.1)")
            if self.unphysical_taps == "refuse":
                raise InputError("camera model", "sensor.demodulation_contrast", msg)
            key = (peak, contrast)
            if key not in self._warned:
                self._warned.add(key)
                _LOG.warning("sensor.demodulation_contrast: %s; the darkest taps are clamped "
                             "at zero", msg)
        return terms

    def signal(self, conditions: Conditions, *, rng: np.random.Generator | None = None,
               scene: Scene | None = None):
        """Noise-free per-pixel phasors and background: (ctx, phasors, offset_e, harmonics,
        spots)."""
        rng = np.random.default_rng(0) if rng is None else rng
        ctx, phasors, offset, terms, spots = self._signal(conditions, rng, scene)
        if isinstance(phasors, PathPhasors) and self._signal_cache is not None \
                and self._signal_cache[2][1] is phasors:
            # hand out copies of what the cache keeps
            ctx = copy.copy(ctx)  # keeps electrons_per_w (set beyond the dataclass fields)
            ctx.extras = dict(ctx.extras)
            phasors = phasors.fresh()
            offset = offset.copy()
        return ctx, phasors, offset, terms, spots

    def _signal_key(self, conditions: Conditions, scene: Scene | None):
        if not all(type(e) in _DETERMINISTIC_SIGNAL or getattr(e, "deterministic_signal", False)
                   for e in self.effects):
            return None
        return (conditions, id(scene), id(self.config), tuple(id(e) for e in self.effects))

    def _paths_key(self, conditions: Conditions, scene: Scene | None):
        """Key of the light paths, the same for conditions that differ only in a common delay.

        The built-in effects read the module temperature, the internal delay and the time since
        power-on (``warmup``) only in their ``delay`` hooks; with any other effect, or one that
        changes the phasors, None.
        """
        if not all(type(e) in _DETERMINISTIC_SIGNAL and not _overrides(e, "phasors")
                   for e in self.effects):
            return None
        return self._signal_key(conditions.replace(temperature_c=0.0, delay_s=0.0,
                                                   time_since_power_on_s=None), scene)

    def common_delay_m(self, ctx: Context) -> float:
        """Delay common to every light path, as path length (m): the conditions' internal delay
        ``delay_s`` and the effects' ``delay`` hooks."""
        d = SPEED_OF_LIGHT * ctx.conditions.delay_s
        for eff in self.effects:
            d = eff.delay(d, ctx)
        return float(d)

    def _signal(self, conditions: Conditions, rng: np.random.Generator, scene: Scene | None):
        """``signal`` without copies; reuses the last conditions' signal when it may, and the
        light paths of conditions that differ only in a common delay."""
        key = self._signal_key(conditions, scene)
        hit = self._signal_cache
        if key is not None and hit is not None and hit[0] == key and hit[1] is scene:
            ctx = hit[2][0]
            ctx.rng = rng
            return hit[2]
        paths_key = self._paths_key(conditions, scene)
        paths = self._paths_cache
        reuse = (paths_key is not None and paths is not None and paths[0] == paths_key
                 and paths[1] is scene)
        if reuse:
            result = self._signal_from_paths(paths[2], conditions, rng)
        else:
            result = self._signal_from_scene(conditions, rng, scene)
        phasors = result[1]
        cacheable = (key is not None and isinstance(phasors, PathPhasors) and phasors.pristine
                     and not phasors.electrons_replaced)
        self._signal_cache = (key, scene, result, {}) if cacheable else None
        if not reuse:
            self._paths_cache = (paths_key, scene, result) if cacheable and paths_key else None
        return result

    def _signal_from_scene(self, conditions: Conditions, rng: np.random.Generator,
                           scene: Scene | None):
        ctx = self.context(conditions, rng, scene)
        returns, spots = self.direct_returns(ctx)
        for eff in self.effects:
            returns = eff.returns(returns, ctx)
        terms = self.harmonics(ctx)
        phasors = aggregate(returns, self.intrinsics.shape, ctx.frequencies_hz,
                            [t.order for t in terms], common_delay_m=self.common_delay_m(ctx))
        for eff in self.effects:
            phasors = eff.phasors(phasors, ctx)
        cfg = self.config
        offset = np.full(self.intrinsics.shape,
                         2.0 * cfg.sensor.dark_current_e_per_s * conditions.integration_time_s)
        for eff in self.effects:
            offset = eff.background(offset, ctx)
        return (ctx, phasors, offset, terms, spots)

    def _signal_from_paths(self, cached: tuple, conditions: Conditions,
                           rng: np.random.Generator):
        """The signal of ``conditions`` from the kept light paths of conditions that differ
        only in a common delay (temperature, internal delay): a new common delay, the rest
        shared (the background and the electron image do not depend on it)."""
        ctx0, phasors0, offset, _, spots = cached
        ctx = copy.copy(ctx0)  # keeps what context() set beyond the fields (electrons_per_w)
        ctx.conditions, ctx.rng, ctx.extras = conditions, rng, dict(ctx0.extras)
        terms = self.harmonics(ctx)
        signal = phasors0.signal.with_common_delay(self.common_delay_m(ctx))
        phasors = PathPhasors(signal, ctx.frequencies_hz, [t.order for t in terms])
        phasors.keep_electrons(phasors0.electrons)
        for eff in self.effects:
            phasors = eff.phasors(phasors, ctx)
        return (ctx, phasors, offset, terms, spots)

    def frame(self, conditions: Conditions, *, seed: int | np.random.Generator | None = 0,
              scene: Scene | None = None, dtype=np.float64) -> Simulation:
        """Simulate one raw frame under ``conditions``."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        cfg = self.config
        plan = _readout_plan(self.effects, cfg.sensor)
        if plan is None:
            ctx, phasors, offset, terms, spots = self._signal(conditions, rng, scene)
            taps = expected_taps(phasors, offset, terms, cfg.sensor.demodulation_contrast)
            for eff in self.effects:
                taps = eff.taps(taps, ctx)
            raw = taps_to_raw(taps, cfg.sensor)
            for eff in self.effects:
                raw = eff.raw(raw, ctx)
            raw = raw.astype(dtype, copy=False)
        else:
            h, w = self.intrinsics.shape
            n_samples = len(cfg.sensor.frequencies_hz) * 4 * h * w
            threads = self.readout_threads
            # when the signal stage draws no random numbers, the normals are drawn meanwhile
            early = threads > 1 and self._signal_key(conditions, scene) is not None
            stream = _NormalStream(rng, n_samples, threads=threads) if early else None
            try:
                ctx, phasors, offset, terms, spots = self._signal(conditions, rng, scene)
                inputs = self._readout_inputs(phasors, offset, terms, plan)
                if stream is None:
                    stream = _NormalStream(rng, n_samples, threads=threads)
                raw = _fused_readout(inputs, plan, rng, stream, dtype=dtype)
            finally:
                if stream is not None:
                    stream.join()
        cache = self._signal_cache
        if isinstance(phasors, PathPhasors) and cache is not None and cache[2][1] is phasors:
            # the kept signal's arrays, read-only (a copy each would cost a pass per frame)
            phasors, offset = phasors.fresh(copy=False), _read_only(offset)
        return Simulation(raw, ctx.truth, spots, conditions, ctx.emitter_offset_m, phasors, offset)

    def _readout_inputs(self, phasors, offset, terms, plan: _ReadoutPlan) -> _ReadoutInputs:
        """The fused readout's inputs, kept with the cached signal."""
        cache = self._signal_cache
        shared = cache is not None and cache[2][1] is phasors
        inputs = cache[3].get(plan) if shared else None
        if inputs is None:
            m32 = _expected_tap_a32(phasors, offset, terms,
                                    self.config.sensor.demodulation_contrast, plan)
            inputs = _readout_inputs(m32, self.intrinsics.shape, plan)
            if shared:
                cache[3].clear()
                cache[3][plan] = inputs
        return inputs

    def amplitude_dn(self, conditions: Conditions, *, scene: Scene | None = None):
        """Noise-free fundamental amplitude per pixel ``(n_freq, H, W)`` in DN, and the spots."""
        _, phasors, _, _, spots = self._signal(conditions, np.random.default_rng(0), scene)
        s = self.config.sensor
        h = phasors.harmonic
        z1 = h.peek(1) if hasattr(h, "peek") else h[1]
        amp = s.demodulation_contrast * np.abs(z1) / 2.0 / s.adc_gain_e_per_dn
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
    the conditions' own integration time is kept. ``exposure.method = "measured"`` runs the
    camera's loop on simulated frames, starting from the conditions' integration time
    (:func:`tofeval.sim.exposure.measured_auto_exposure`); ``oracle`` reads the noise-free
    signal.
    """
    from tofeval.sim.exposure import Exposure, auto_integration_time, spot_peak_amplitudes

    ex = simulator.config.exposure
    if not ex.auto:
        return Exposure(conditions.integration_time_s, float("nan"), False), conditions
    if ex.method == "measured":
        from tofeval.sim.exposure import measured_auto_exposure

        def measured(t: float):  # the camera's own frames, with every effect, a stream per t
            seed = (round(t * 1e9), round(conditions.distance_m * 1e6))
            return simulator.frame(conditions.replace(integration_time_s=t), seed=seed,
                                   scene=scene).raw

        e, _ = measured_auto_exposure(measured, conditions.integration_time_s, ex,
                                      kind=simulator.config.light.kind,
                                      full_scale_dn=simulator.config.sensor.full_scale_dn)
        return e, conditions.replace(integration_time_s=e.integration_time_s)
    amp, spots = simulator.amplitude_dn(conditions, scene=scene)
    a0 = amp[0]
    stat = (spot_peak_amplitudes(a0, spots, simulator.intrinsics) if spots is not None
            else a0[np.isfinite(a0) & (a0 > 0)])
    e = auto_integration_time(stat, conditions.integration_time_s,
                              target_dn=ex.target_amplitude_dn, percentile=ex.percentile,
                              t_min_s=ex.integration_time_min_s, t_max_s=ex.integration_time_max_s)
    return e, conditions.replace(integration_time_s=e.integration_time_s)


# ---- internals: reuse of the signal, fused readout ---------------------------------------------


def _read_only(a: NDArray) -> NDArray:
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True)
class _ReadoutPlan:
    """The taps and raw hooks of ``noise`` and ``saturation`` as elementwise steps, in order."""

    taps_steps: tuple[tuple, ...]  # ("well", full_well_e) | ("noise",)
    raw_steps: tuple[tuple, ...]  # ("round",) | ("clip", lo, hi)
    shot: bool
    read_e: float
    exact: tuple[float, float]
    gain: float
    #: the saturation code (``sensor.saturation_code_dn``) with ``saturation``, else None
    code: float | None = None

    @property
    def well_before_e(self) -> float:
        """Full well applied before the noise (``inf``: none)."""
        wells = [s[1] for s in self.taps_steps[:self.taps_steps.index(("noise",))]]
        return min(wells, default=np.inf)

    @property
    def well_after_e(self) -> float:
        """Full well applied after the noise (``inf``: none)."""
        wells = [s[1] for s in self.taps_steps[self.taps_steps.index(("noise",)) + 1:]]
        return min(wells, default=np.inf)


def _overrides(eff: Effect, hook: str) -> bool:
    return getattr(type(eff), hook) is not getattr(Effect, hook)


def _readout_plan(effects: list[Effect], sensor_cfg) -> _ReadoutPlan | None:
    """The fused readout's plan, or None when an effect's taps/raw hook is not one it knows."""
    if sensor_cfg.output != "single_tap":
        return None
    taps_steps: list[tuple] = []
    raw_steps: list[tuple] = []
    noise = None
    for eff in effects:
        if not (_overrides(eff, "taps") or _overrides(eff, "raw")):
            continue
        if type(eff) is Noise:
            if noise is not None or not eff.active(sensor_cfg):
                return None
            noise = eff
            taps_steps.append(("noise",))
            if eff.params.quantisation:
                raw_steps.append(("round",))
        elif type(eff) is Saturation:
            if any(step[0] == "well" for step in taps_steps) or noise is None:
                return None  # one full well, after the noise, and one ADC range (the kernel's)
            taps_steps.append(("well", float(sensor_cfg.full_well_e)))
            raw_steps.append(("clip", 0.0, float(sensor_cfg.adc_max_dn)))
        else:
            return None
    if noise is None:
        return None
    marks = any(step[0] == "well" for step in taps_steps)
    return _ReadoutPlan(tuple(taps_steps), tuple(raw_steps), noise.params.shot,
                        noise.read_e(sensor_cfg), noise.exact_interval(sensor_cfg),
                        float(sensor_cfg.adc_gain_e_per_dn),
                        float(sensor_cfg.saturation_code_dn) if marks else None)


def _after_noise(x: NDArray[np.float32], plan: _ReadoutPlan) -> NDArray[np.float32]:
    """Steps after the noise, in place: later taps hooks, gain, raw hooks (as the effects do)."""
    seen = False
    sat = np.zeros(x.shape, dtype=bool)
    for step in plan.taps_steps:
        if step[0] == "noise":
            seen = True
        elif seen:
            sat |= x >= step[1]
            np.minimum(x, step[1], out=x)
    np.divide(x, plan.gain, out=x)
    for step in plan.raw_steps:
        if step[0] == "round":
            np.round(x, out=x)
        else:
            np.clip(x, step[1], step[2], out=x)
            sat |= x >= step[2]
    if plan.code is not None:
        x[sat] = plan.code
    return x


@dataclass(frozen=True, eq=False)
class _ReadoutInputs:
    """Per-sample float32 inputs of the noise draw: clamped expected tap A electrons ``m`` and
    the exact (Poisson) samples, raw order."""

    shape: tuple[int, int]
    n_freq: int
    m32: NDArray[np.float32]  # (F * 4, n_pixels)
    exact_idx: NDArray[np.intp]
    exact_m32: NDArray[np.float32]


def _readout_inputs(m32: NDArray[np.float32], shape: tuple[int, int],
                    plan: _ReadoutPlan) -> _ReadoutInputs:
    """The fused readout's inputs from the expected tap A of every sample (float32, after the
    taps hooks before the noise): the samples to draw exactly."""
    mask = noise_mod.exact_mask(m32, plan.exact)
    idx = np.flatnonzero(mask) if mask is not None else np.zeros(0, np.intp)
    return _ReadoutInputs(shape, m32.shape[0] // 4, m32, idx, m32.reshape(-1)[idx])


def _expected_tap_a32(phasors, offset, terms, contrast: float, plan: _ReadoutPlan):
    """Expected tap A of every sample ``(F * 4, n_pixels)`` float32, clamped at 0, after the
    full well before the noise (:func:`tofeval.sim.kernel.tap_a32` over
    :func:`tofeval.sim.sensor.tap_signal`: the numbers of the hooks, bit for bit)."""
    from tofeval.sim import kernel as sim_kernel

    ts = tap_signal(phasors, offset, terms, contrast)
    m32 = np.empty((ts.n_freq * 4, ts.mean.shape[0]), dtype=np.float32)
    sim_kernel.tap_a32(np.ascontiguousarray(ts.mean), ts.mod, ts.row.reshape(-1),
                       ts.sign.reshape(-1) > 0, plan.well_before_e, m32)
    return m32


class _NormalStream:
    """The frame's float32 standard normals, in raw order, drawn on demand or by a thread.

    With ``threads > 1`` a second thread draws them block by block from the moment the stream is
    made; :meth:`upto` waits until the first ``n`` are there. Either way the numbers are the
    stream's first ``total`` normals, in order (chunked draws equal one draw).
    """

    def __init__(self, rng: np.random.Generator, total: int, *, threads: int = 1,
                 block: int = 4 * _CHUNK) -> None:
        self.rng = rng
        self.total = total
        self.buffer = np.empty(total, dtype=np.float32)
        self.block = block
        self._done = 0
        self._failure: list[BaseException] = []
        self._cond = threading.Condition()
        self._thread = None
        if threads > 1 and total > block:
            self._thread = threading.Thread(target=self._produce, name="tofeval-normals",
                                            daemon=True)
            self._thread.start()

    @property
    def started(self) -> bool:
        return self._thread is not None

    def _produce(self) -> None:
        try:
            for a in range(0, self.total, self.block):
                b = min(a + self.block, self.total)
                self.rng.standard_normal(out=self.buffer[a:b], dtype=np.float32)
                with self._cond:
                    self._done = b
                    self._cond.notify_all()
        except BaseException as e:  # re-raised in the caller's thread
            with self._cond:
                self._failure.append(e)
                self._done = self.total
                self._cond.notify_all()

    def upto(self, n: int) -> None:
        """Make sure the first ``n`` normals are drawn."""
        if self._thread is None:
            if n > self._done:
                self.rng.standard_normal(out=self.buffer[self._done:n], dtype=np.float32)
                self._done = n
            return
        with self._cond:
            while self._done < n:
                self._cond.wait()
        if self._failure:
            raise self._failure[0]

    def join(self) -> None:
        """Wait for the drawing thread (all normals drawn)."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._failure:
            raise self._failure[0]


def _fused_readout(inputs: _ReadoutInputs, plan: _ReadoutPlan, rng: np.random.Generator,
                   stream: _NormalStream, *, dtype, chunk: int = 2 * _CHUNK) -> NDArray:
    """Raw frame ``(F, 4, H, W)`` from the expected taps, identical to running the hooks in order.

    Uses one float32 normal per sample in raw order (``stream``), then draws one Poisson number
    per exact sample in raw order, as ``noise.noisy_taps`` does. The Gaussian part and the steps
    after it run chunk by chunk in :func:`tofeval.sim.kernel.readout32`.
    """
    from tofeval.sim import kernel as sim_kernel

    h, w = inputs.shape
    npix = h * w
    planes = inputs.n_freq * 4
    out = np.empty((planes, npix), dtype=dtype)
    normals = stream.buffer
    c = min(chunk, max(npix, 1))
    in_place = out.dtype == np.float32
    x32 = None if in_place else np.empty(c, dtype=np.float32)
    args = _kernel_args(plan)
    for plane in range(planes):
        base = plane * npix
        for p0 in range(0, npix, c):
            p1 = min(p0 + c, npix)
            stream.upto(base + p1)
            x = out[plane, p0:p1] if in_place else x32[:p1 - p0]
            sim_kernel.readout32(inputs.m32[plane, p0:p1], normals[base + p0:base + p1], *args, x)
            if not in_place:
                out[plane, p0:p1] = x
    stream.join()
    idx = inputs.exact_idx
    if len(idx):
        x = noise_mod.exact_part(inputs.exact_m32, normals[idx], rng, plan.read_e)
        out.reshape(-1)[idx] = _after_noise(x, plan)
    return out.reshape(inputs.n_freq, 4, h, w)


def _kernel_args(plan: _ReadoutPlan) -> tuple:
    """The plan's scalars for :func:`tofeval.sim.kernel.readout32`, after the normal and
    before ``out``: the float32 values numpy uses for the Python scalars of
    :func:`_after_noise`."""
    rounds = [i for i, step in enumerate(plan.raw_steps) if step[0] == "round"]
    clips = [step for step in plan.raw_steps if step[0] == "clip"]
    lo, hi = (clips[0][1], clips[0][2]) if clips else (-np.inf, np.inf)
    clip_at = next((i for i, step in enumerate(plan.raw_steps) if step[0] == "clip"), -1)
    round_before = bool(rounds) and (clip_at < 0 or rounds[0] < clip_at)
    round_after = bool(rounds) and not round_before
    f32 = np.float32
    code = plan.code
    return (bool(plan.shot), f32(plan.read_e), f32(plan.read_e * plan.read_e),
            f32(plan.well_after_e), f32(plan.gain), round_before, f32(lo), f32(hi), round_after,
            code is not None, f32(0.0 if code is None else code))

"""Simulator: 640 x 480 two-frequency raw frames with noise, spots and flood.

Floor: drawing the frame's random numbers, ``numpy.random.Generator.standard_normal`` in float32
for every sample (2 x 4 x 480 x 640). Target (issue 8): within 1.5x of it, with shot noise still
right at low counts. Two cases per light source:

- ``repeated``: frames of one capture (the same conditions, new noise each frame): the
  simulator keeps the noise-free signal and only draws noise;
- ``sweep``: every frame at a new module temperature: the light paths are kept and only the
  common delay changes (``Effect.delay``), so the waveform at the new phases and the expected
  taps are recomputed (``sweep_signal_only``: that stage alone, as a ratio to the floor).

Each with the readout in one thread and with the normals drawn by a second thread.

Oracle (:mod:`benchmarks.reference_sim`, the plain per-harmonic implementation):

- noise-free expected taps and harmonic images agree to floating-point rounding (the
  correlation table's 1e-11 of the amplitude);
- a noisy frame with the same seed agrees sample by sample (the fast readout computes in
  float32: a value within rounding of a half DN may round the other way, by 1 DN);
- the fused readout equals running the effects' taps and raw hooks one by one, bit for bit;
- a new temperature from the kept light paths equals a fresh simulator's frame, bit for bit;
- shot noise at low counts: exact Poisson statistics where the Gaussian limit fails.
"""

from __future__ import annotations

import itertools

import numpy as np

from benchmarks import reference_sim
from benchmarks.common import Check, Result, camera_config, interleaved

NAME = "simulator"


def _conditions():
    from tofeval.conditions import Conditions

    return Conditions(distance_m=1.5, integration_time_s=5e-4, temperature_c=35.0)


def oracle_checks(kind: str, width: int, height: int) -> tuple[list[Check], dict[str, float]]:
    from tofeval.sim.sensor import expected_taps, taps_to_raw
    from tofeval.sim.simulate import Simulator

    sim = Simulator(camera_config(width, height, kind=kind))
    cond = _conditions()
    s = sim.config.sensor
    _, phasors, offset, terms, _ = sim.signal(cond)
    fast = expected_taps(phasors, offset, terms, s.demodulation_contrast)
    _, rph, roff, rterms = reference_sim.signal(sim, cond)
    ref = reference_sim.expected_taps(rph, roff, rterms, s.demodulation_contrast)
    scale = float(np.abs(ref.a).max())
    taps_rel = float(max(np.abs(fast.a - ref.a).max(), np.abs(fast.b - ref.b).max()) / scale)
    harm_rel = max(float(np.abs(phasors.harmonic[h] - rph.harmonic[h]).max()
                         / np.abs(rph.harmonic[h]).max()) for h in rph.harmonic)
    elec_rel = float(np.abs(phasors.electrons - rph.electrons).max() / rph.electrons.max())
    raw_fast = sim.frame(cond, seed=3).raw
    raw_ref = reference_sim.frame(sim, cond, seed=3)
    d = np.abs(raw_fast - raw_ref)
    # the effects' hooks one by one (what tofeval.studies.bench.repeated_frames does)
    ctx, phasors, offset, terms, _ = sim.signal(cond, rng=np.random.default_rng(3))
    taps = expected_taps(phasors, offset, terms, s.demodulation_contrast)
    for eff in sim.effects:
        taps = eff.taps(taps, ctx)
    raw_hooks = taps_to_raw(taps, s)
    for eff in sim.effects:
        raw_hooks = eff.raw(raw_hooks, ctx)
    sim2 = Simulator(sim.config)
    sim2.readout_threads = 2
    raw_2t = sim2.frame(cond, seed=3).raw
    # a temperature sweep reuses the light paths: the same frame as a fresh simulator's
    warm = cond.replace(temperature_c=52.5)
    raw_sweep = sim2.frame(warm, seed=4).raw
    raw_fresh = Simulator(sim.config).frame(warm, seed=4).raw
    m = {f"{kind}_taps_rel_diff": taps_rel, f"{kind}_harmonics_rel_diff": harm_rel,
         f"{kind}_electrons_rel_diff": elec_rel, f"{kind}_frame_max_diff_dn": float(d.max()),
         f"{kind}_frame_diff_fraction": float(np.mean(d > 0))}
    checks = [
        Check(f"{kind}: noise-free taps, relative to the largest", taps_rel, 1e-10),
        Check(f"{kind}: harmonic images, relative", harm_rel, 1e-12),
        Check(f"{kind}: signal electrons, relative", elec_rel, 1e-12),
        Check(f"{kind}: noisy frame, same seed: max |diff|", float(d.max()), 1.0, "DN"),
        Check(f"{kind}: noisy frame, same seed: samples that differ", float(np.mean(d > 0)), 1e-4),
        Check(f"{kind}: fused readout vs effect hooks, samples that differ",
              float(np.mean(raw_hooks != raw_fast)), 0.0),
        Check(f"{kind}: two threads vs one, samples that differ",
              float(np.mean(raw_2t != raw_fast)), 0.0),
        Check(f"{kind}: new temperature from kept light paths vs fresh simulator, samples "
              "that differ", float(np.mean(raw_sweep != raw_fresh)), 0.0),
    ]
    return checks, m


def low_count_checks(n: int = 400_000) -> tuple[list[Check], dict[str, float]]:
    """Shot noise at low counts: exact Poisson where the Gaussian limit fails.

    Without read noise a tap expecting 2 e- must read 0 with probability e^-2 (the Gaussian
    limit gives a continuum); with 20 e- of read noise the sample's skewness stays below 1.9 %,
    it is drawn Gaussian, and its variance is m + r^2. Tolerances: 5 binomial / sampling sigmas.
    """
    from tofeval.effects.noise import exact_interval, noisy_taps

    rng = np.random.default_rng(11)
    m = np.full(n, 2.0)
    x = noisy_taps(m, rng, shot=True, read_e=0.0, exact=exact_interval(True, 0.0, None, 0.03))
    p0 = float(np.mean(x == 0))
    p0_true = float(np.exp(-2.0))
    p0_sigma = np.sqrt(p0_true * (1 - p0_true) / n)
    integer = float(np.mean(x == np.round(x)))
    var_ratio = float(x.var() / 2.0)
    m2 = np.full(n, 50.0)
    y = noisy_taps(m2, rng, shot=True, read_e=20.0, exact=exact_interval(True, 20.0, None, 0.03))
    var_read = float(y.var() / (50.0 + 400.0))
    rel_sigma_var = np.sqrt(2.0 / n)
    checks = [
        Check("low counts, no read noise: |P(0) - e^-2| / binomial sigma",
              abs(p0 - p0_true) / p0_sigma, 5.0),
        Check("low counts, no read noise: integer electron counts", integer, 1.0, at_least=True),
        Check("low counts: |var / mean - 1| / sampling sigma",
              abs(var_ratio - 1) / rel_sigma_var, 5.0),
        Check("50 e- with 20 e- read noise: |var / (m + r^2) - 1| / sigma",
              abs(var_read - 1) / rel_sigma_var, 5.0),
    ]
    return checks, {"low_count_p0": p0, "low_count_p0_expected": p0_true,
                    "low_count_var_over_mean": var_ratio, "read_noise_var_ratio": var_read}


def timings(kind: str, width: int, height: int, repeats: int, ref_repeats: int) -> dict[str, float]:
    from tofeval.sim.simulate import Simulator

    cfg = camera_config(width, height, kind=kind)
    cond = _conditions()
    shape = (len(cfg.sensor.frequencies_hz), 4, height, width)
    rng = np.random.default_rng(0)
    sims = {}
    for case in ("repeated", "sweep"):
        for threads in (1, 2):
            sim = Simulator(cfg)
            sim.readout_threads = threads
            sims[f"{case}_{threads}t"] = sim
    temps = itertools.cycle(np.linspace(10.0, 70.0, 61))
    seeds = itertools.count(100)
    fns = {"floor": lambda: rng.standard_normal(shape, dtype=np.float32)}
    for name, sim in sims.items():
        if name.startswith("repeated"):
            fns[name] = lambda sim=sim: sim.frame(cond, seed=next(seeds), dtype=np.float32)
        else:
            fns[name] = lambda sim=sim: sim.frame(cond.replace(temperature_c=float(next(temps))),
                                                  seed=next(seeds), dtype=np.float32)
    # the sweep's extra stage alone: the signal of a new temperature, up to float32 tap A
    stage_sim = Simulator(cfg)
    fns["sweep_signal_only"] = lambda: _signal_stage(
        stage_sim, cond.replace(temperature_c=float(next(temps))))
    t = interleaved(fns, base="floor", repeats=repeats, warmup=2)
    out = {f"{kind}_floor_ms": t.ms("floor")}
    for name in [*sims, "sweep_signal_only"]:
        out[f"{kind}_{name}_ms"] = t.ms(name)
        out[f"{kind}_{name}_ratio"] = t.ratios[name]
    ref_sim = Simulator(cfg)
    tr = interleaved({"fast": lambda: sims["sweep_1t"].frame(
                          cond.replace(temperature_c=float(next(temps))), dtype=np.float32),
                      "reference": lambda: reference_sim.frame(ref_sim, cond, seed=next(seeds))},
                     base="fast", repeats=ref_repeats, warmup=0)
    out[f"{kind}_reference_ms"] = tr.ms("reference")
    out[f"{kind}_speedup_vs_reference_sweep"] = tr.ratios["reference"]
    return out


def _signal_stage(sim, conditions):
    """What a new module temperature costs before the readout: the signal (kept light paths, a
    new common delay) and the expected tap A of every sample in float32."""
    from tofeval.sim.simulate import _expected_tap_a32, _readout_plan

    plan = _readout_plan(sim.effects, sim.config.sensor)
    _, phasors, offset, terms, _ = sim._signal(conditions, np.random.default_rng(0), None)
    return _expected_tap_a32(phasors, offset, terms, sim.config.sensor.demodulation_contrast,
                             plan)


def new_pieces(width: int, height: int, repeats: int) -> dict[str, float]:
    """The cost of the model's optional pieces (docs/physics.md sections 4.1, 4.2): a flood
    with a cos^-3 emission profile against a uniform one, a new wall distance every frame (the
    profile enters the geometry, kept per distance), and the camera's measured automatic
    exposure against the oracle's noise-free statistic (a new distance every call)."""
    from tofeval.conditions import Conditions
    from tofeval.config import ExposureConfig
    from tofeval.sim.simulate import Simulator, auto_exposure

    base = camera_config(width, height, kind="flood")
    flood = base.light.flood.model_copy(update={"profile": "cos_power",
                                                "profile_cos_power": 3.0})
    shaped = base.model_copy(update={"light": base.light.model_copy(update={"flood": flood})})
    uni, bat = Simulator(base), Simulator(shaped)
    dist = itertools.count()
    t = interleaved({
        "uniform": lambda: uni.frame(Conditions(distance_m=1.0 + 0.01 * next(dist)),
                                     dtype=np.float32),
        "cos_power": lambda: bat.frame(Conditions(distance_m=1.0 + 0.01 * next(dist)),
                                       dtype=np.float32)}, base="uniform", repeats=repeats)
    out = {"flood_new_distance_ms": t.ms("uniform"),
           "flood_profile_cos_power_ratio": t.ratios["cos_power"]}
    oracle = Simulator(base)
    measured = Simulator(base.model_copy(update={"exposure": ExposureConfig(method="measured")}))
    frames = []

    def camera_ae():
        e, _ = auto_exposure(measured, Conditions(distance_m=1.0 + 0.01 * next(dist),
                                                  integration_time_s=1e-4))
        frames.append(e.frames)

    t = interleaved({
        "oracle": lambda: auto_exposure(oracle, Conditions(distance_m=1.0 + 0.01 * next(dist),
                                                           integration_time_s=1e-4)),
        "measured": camera_ae}, base="oracle", repeats=repeats)
    out.update({"auto_exposure_oracle_ms": t.ms("oracle"),
                "auto_exposure_measured_ms": t.ms("measured"),
                "auto_exposure_measured_ratio": t.ratios["measured"],
                "auto_exposure_measured_frames": float(np.mean(frames))})
    return out


class _StepScene:
    """A fronto-parallel half plane at 1 m (left of x = 0) in front of a wall at 1.5 m: one
    depth edge down the middle of the image (``mixed_returns``' case)."""

    def cast(self, origins, directions):
        from tofeval.sim.scene import Hits

        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        t = np.where(d[:, 0] < 0, 1.0, 1.5) / d[:, 2]
        return Hits(t, np.tile([0.0, 0.0, -1.0], (len(t), 1)))


#: the catalog effects of issue 22 item 5 (off by default) and the case each is timed in
CATALOG_CASES = {"warmup": "new time since power-on every frame",
                 "temperature_amplitude": "new module temperature every frame",
                 "tap_mismatch": "repeated frames", "motion": "repeated frames",
                 "mixed_returns": "repeated frames of a depth edge (flood)"}


def catalog_effects(width: int, height: int, repeats: int) -> dict[str, float]:
    """The cost of each catalog effect that is off by default (issue 22 item 5): the flood
    model with the default effects plus that effect, as a ratio to the default model in the
    same case (``CATALOG_CASES``; the effect listed after ``wobble`` and before ``noise`` and
    ``saturation``)."""
    from tofeval.sim.simulate import Simulator

    order = ("ambient_light", "wobble", "temperature_drift", "parallax")
    tail = ("noise", "saturation")
    base_cfg = camera_config(width, height, kind="flood", effects=(*order, *tail))
    cond = _conditions()
    temps = itertools.cycle(np.linspace(10.0, 70.0, 61))
    times = itertools.count(1)
    step = _StepScene()
    out = {}
    for name in CATALOG_CASES:
        cfg = camera_config(width, height, kind="flood", effects=(*order, name, *tail))
        sims = {"default": Simulator(base_cfg), name: Simulator(cfg)}
        if name == "warmup":
            fns = {k: (lambda s=s: s.frame(cond.replace(time_since_power_on_s=10.0 * next(times)),
                                           dtype=np.float32)) for k, s in sims.items()}
        elif name == "temperature_amplitude":
            fns = {k: (lambda s=s: s.frame(cond.replace(temperature_c=float(next(temps))),
                                           dtype=np.float32)) for k, s in sims.items()}
        elif name == "mixed_returns":
            fns = {k: (lambda s=s: s.frame(cond, scene=step, dtype=np.float32))
                   for k, s in sims.items()}
        else:
            fns = {k: (lambda s=s: s.frame(cond, dtype=np.float32)) for k, s in sims.items()}
        t = interleaved(fns, base="default", repeats=repeats)
        out[f"catalog_{name}_default_ms"] = t.ms("default")
        out[f"catalog_{name}_ms"] = t.ms(name)
        out[f"catalog_{name}_ratio"] = t.ratios[name]
    return out


def run(*, smoke: bool = False) -> Result:
    width, height = (64, 48) if smoke else (640, 480)
    repeats, ref_repeats = (2, 1) if smoke else (11, 2)
    res = Result(NAME, targets={
        "repeated_ratio": "<= 1.5 (floor: float32 normals; better of 1 and 2 threads)",
        "sweep_ratio_1t": "<= 1.5 (a new module temperature every frame, one thread)"})
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    for kind in ("flood", "spots"):
        checks, m = oracle_checks(kind, width, height)
        res.checks += checks
        res.metrics.update(m)
    checks, m = low_count_checks(20_000 if smoke else 400_000)
    res.checks += checks
    res.metrics.update(m)
    for kind in ("flood", "spots"):
        res.metrics.update(timings(kind, width, height, repeats, ref_repeats))
    res.metrics["repeated_ratio"] = max(
        min(res.metrics[f"{k}_repeated_1t_ratio"], res.metrics[f"{k}_repeated_2t_ratio"])
        for k in ("flood", "spots"))
    res.metrics["sweep_ratio"] = max(
        min(res.metrics[f"{k}_sweep_1t_ratio"], res.metrics[f"{k}_sweep_2t_ratio"])
        for k in ("flood", "spots"))
    for case in ("repeated", "sweep"):
        res.metrics[f"{case}_ratio_1t"] = max(res.metrics[f"{k}_{case}_1t_ratio"]
                                              for k in ("flood", "spots"))
    res.metrics.update(new_pieces(width, height, max(3, repeats // 2)))
    res.metrics.update(catalog_effects(width, height, max(3, repeats // 2)))
    res.notes.append("frames in float32 (frame(dtype=np.float32)); default effects: noise, "
                     "ambient_light, saturation (per tap, with the saturation code), wobble "
                     "(low_pass: a 0.7 ns square drive, to order 15, one table per frequency), "
                     "temperature_drift, parallax; 'sweep' changes the module temperature every "
                     "frame; flood_profile_cos_power_ratio and auto_exposure_measured_*: the "
                     "optional pieces' cost (new_pieces); catalog_<effect>_ratio: each "
                     "catalog effect that is off by default against the default model, flood, "
                     "in the case CATALOG_CASES names")
    return res

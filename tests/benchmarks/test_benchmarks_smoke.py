"""Smoke test of ``python -m benchmarks``: every benchmark in its tiny configuration.

Checks the oracle agreement of each benchmark (fast path against its plain reference on the
same input), not timing: the tiny sizes make timings meaningless. Plus the simulator's two
bit-for-bit guarantees on a frame small enough to compare whole: the fused readout equals the
effects' hooks run one by one, and two threads equal one.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _benchmarks():
    """Import the repository's ``benchmarks`` package (the ``dash`` distribution installs a
    top-level ``benchmarks`` package of its own into site-packages)."""
    mod = sys.modules.get("benchmarks")
    if mod is not None and Path(mod.__file__).resolve().parent != ROOT / "benchmarks":
        for name in [n for n in sys.modules if n == "benchmarks" or n.startswith("benchmarks.")]:
            del sys.modules[name]
    if str(ROOT) not in sys.path[:1]:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module("benchmarks")


@pytest.mark.parametrize("name", ["spot_pipeline", "flood_pipeline", "simulator", "scaling",
                                  "fusion", "diagnosis"])
def test_benchmark_oracle_checks_pass_in_smoke_configuration(name):
    _benchmarks()
    mod = importlib.import_module(f"benchmarks.bench_{name}")
    res = mod.run(smoke=True)
    assert res.skipped is None
    assert res.checks, "a benchmark without an oracle check"
    failed = [(c.name, c.value, c.limit) for c in res.checks if not c.ok]
    assert not failed, failed
    doc = res.to_json()
    json.dumps(doc, allow_nan=True)  # results.json must be able to hold it
    assert doc["ok"] is True


def test_check_direction_and_nan():
    _benchmarks()
    common = importlib.import_module("benchmarks.common")
    assert common.Check("a", 1.0, 2.0).ok and not common.Check("a", 3.0, 2.0).ok
    assert common.Check("b", 3.0, 2.0, at_least=True).ok
    assert not common.Check("c", float("nan"), 2.0).ok
    assert common.loglog_slope([1, 2, 4], [3, 6, 12]) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("kind", ["flood", "spots"])
def test_fused_readout_equals_effect_hooks_bit_for_bit(kind):
    _benchmarks()
    from benchmarks.common import camera_config
    from tofeval.conditions import Conditions
    from tofeval.config import EffectsConfig
    from tofeval.sim.sensor import expected_taps, taps_to_raw
    from tofeval.sim.simulate import Simulator

    cfg = camera_config(160, 120, kind=kind)  # > 131072 samples: two blocks of normals
    # no read noise: the exact-Poisson branch runs too (dark pixels, < 1100 e-)
    cfg = cfg.model_copy(update={"sensor": cfg.sensor.model_copy(update={"read_noise_e": 0.0}),
                                 "effects": EffectsConfig(enabled=cfg.effects.enabled)})
    cond = Conditions(distance_m=0.8, integration_time_s=2e-4, temperature_c=30.0)
    sim = Simulator(cfg)
    for seed in (1, 2):
        fused = sim.frame(cond, seed=seed).raw  # second seed: from the kept signal
        ctx, phasors, offset, terms, _ = sim.signal(cond, rng=np.random.default_rng(seed))
        taps = expected_taps(phasors, offset, terms, cfg.sensor.demodulation_contrast)
        for eff in sim.effects:
            taps = eff.taps(taps, ctx)
        raw = taps_to_raw(taps, cfg.sensor)
        for eff in sim.effects:
            raw = eff.raw(raw, ctx)
        assert np.array_equal(fused, raw)
        two = Simulator(cfg)
        two.readout_threads = 2
        assert np.array_equal(two.frame(cond, seed=seed).raw, fused)
        assert np.array_equal(Simulator(cfg).frame(cond, seed=seed).raw, fused)


def test_only_a_full_run_replaces_the_committed_results_by_default():
    from benchmarks.__main__ import MODULES, default_out

    assert default_out(list(MODULES), smoke=False).name == "results.json"
    assert default_out(list(MODULES), smoke=True).name == "results.partial.json"
    assert default_out(["scaling"], smoke=False).name == "results.partial.json"


def test_frame_stream_cycles_through_distinct_identical_copies():
    """The streaming floor's input: every call a different buffer (so none is still cached from
    its last use), all with the frame's bytes, at least ``min_bytes`` of them, in a cycle."""
    from benchmarks.common import FrameStream

    frame = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    stream = FrameStream(frame, min_bytes=10 * frame.nbytes + 1)
    n = len(stream.frames)
    assert n == 11
    got = [stream() for _ in range(2 * n)]
    assert len({id(f) for f in got[:n]}) == n
    assert all(f is g for f, g in zip(got[:n], got[n:], strict=True))
    assert all(np.array_equal(f, frame) and not np.shares_memory(f, frame) for f in got)

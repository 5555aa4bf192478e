"""The hidden-effect battery (issue 5): every catalog effect that the capture design can identify,
hidden at 3, 10 and 30 noise sigmas over several seeds; a 40-seed control with nothing hidden;
two effects at once; an effect outside the catalog; two effects the design cannot tell apart.

Sizes are chosen to keep the whole directory within ~3 minutes on 2 cores: a 32 x 24 flood
camera, 12 conditions x 2 repeats (24 frames, ~37k points), plus a spot-mode subset. Not in the
battery: multipath (its ray-cast light needs concave meshes, which this battery does not
size) and lens scatter above 3 sigma (see battery.WEAK).
"""

import itertools
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fit_battery import (
    BATTERY,
    WEAK,
    amplitude_for,
    in_worker_processes,
    make_set,
    model,
    noise_sigma_m,
    scaled,
)

from tofeval.fit.compare import compare
from tofeval.fit.diagnose import diagnose
from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set

SEEDS = {3: 2, 10: 4, 30: 2}
HIDDEN_EFFECT_DIR = Path(__file__).resolve().parents[2] / "experiments" / "hidden_effect"


def _run(tmp: Path, name: str, n_sigma: float, seed: int, kind: str = "flood") -> dict:
    # the effect's size is calibrated on this seed's own design (its conditions differ)
    mset = make_set(tmp / f"{name}_{n_sigma}_{seed}_{kind}",
                    {name: amplitude_for(name, n_sigma, kind, seed)}, seed=seed,
                    design_seed=seed, kind=kind)
    d = diagnose(mset, effects="noise", seed=seed)
    after = compare(mset, effects=["noise", name], points=d.comparison.points,
                    noise=d.comparison.noise)
    return {"effect": name, "n_sigma": n_sigma, "seed": seed, "kind": kind,
            "rank1": d.ranking[0].effect == name, "verdict": d.verdict,
            "explained": d.ranking[0].explained_fraction,
            "before_ratio": d.residual_rms_m / d.noise_floor_m,
            "after_ratio": after.residual_rms_m / after.noise_floor_m}


@pytest.fixture(scope="module")
def battery(tmp_path_factory) -> pd.DataFrame:
    tmp = tmp_path_factory.mktemp("battery")
    jobs = [(tmp, name, k, s, "flood") for name in BATTERY for k, n in SEEDS.items()
            for s in range(n)]
    # lens scatter in scenes with depth contrast (boxes before a wall), at 3 sigma
    jobs += [(tmp, name, 3, s, "flood") for name in WEAK for s in range(2)]
    # spot mode (a 9 x 12 lattice): the global and amplitude effects
    jobs += [(tmp, name, 10, s, "spots") for name in ("temperature_drift", "intensity_bias",
                                                      "integration_time_offset", "wobble")
             for s in range(2)]
    return pd.DataFrame(in_worker_processes(_run, jobs))


def test_the_hidden_effect_is_ranked_first_at_10_and_30_sigma(battery):
    flood = battery[battery.kind == "flood"]
    for k in (10, 30):
        rate = flood[flood.n_sigma == k].rank1.mean()
        assert rate >= 0.95, flood[flood.n_sigma == k]
    assert battery[battery.kind == "spots"].rank1.mean() >= 0.95
    # at 3 sigma the sets still carry ~10^4-10^5 points: identification stays near certain
    assert flood[flood.n_sigma == 3].rank1.mean() >= 0.9
    assert set(flood.effect) == {*BATTERY, *WEAK}


def test_the_verdict_names_the_missing_effect(battery):
    strong = battery[battery.n_sigma >= 10]
    assert (strong.verdict == "missing_effect").mean() >= 0.95
    assert (strong.explained > 0.9).mean() >= 0.95


def test_adding_the_effect_brings_the_residual_to_the_noise_floor(battery):
    # before: the hidden effect near its nominal size, residual ~ sqrt(1 + n^2) noise floors
    # (sizes are calibrated at small amplitude; a 1.3 m hidden baseline grows sublinearly, and
    # the fitted weights of the model differ from the calibration's plain projection)
    nominal = np.sqrt(1 + battery.n_sigma**2)
    assert ((battery.before_ratio / nominal).between(0.6, 1.4)).all(), battery
    assert (battery.after_ratio < 1.2).all(), battery[battery.after_ratio >= 1.2]
    assert battery.after_ratio.median() < 1.02


@pytest.fixture(scope="module")
def control(tmp_path_factory) -> pd.DataFrame:
    tmp = tmp_path_factory.mktemp("control")
    return pd.DataFrame(in_worker_processes(_control, [(tmp, s) for s in range(40)]))


def _control(tmp: Path, s: int) -> dict:
    mset = make_set(tmp / f"c{s}", {}, seed=1000 + s, design_seed=s)
    d = diagnose(mset, effects="noise", seed=s)
    return {"seed": s, "verdict": d.verdict, "alpha": d.alpha, "p_global": d.p_global,
            "chi2_per_dof": d.chi2_per_dof}


def test_control_with_nothing_hidden_is_consistent_in_95_percent(control):
    assert (control.verdict == "consistent").mean() >= 0.95, control
    # the calibrated level (2 % of sets) lies between Bonferroni over ~10 tests and 1 %
    assert control.alpha.between(0.001, 0.01).all()
    assert abs(control.chi2_per_dof.median() - 1) < 0.02


def test_two_hidden_effects_are_found_in_turn(tmp_path):
    for s in range(2):
        hidden = {"temperature_drift": amplitude_for("temperature_drift", 10),
                  "intensity_bias": amplitude_for("intensity_bias", 10)}
        mset = make_set(tmp_path / f"two{s}", hidden, seed=10 + s, design_seed=10 + s)
        model_effects = ["noise"]
        found = []
        pts = nf = None
        for _ in range(2):
            d = diagnose(mset, effects=model_effects, seed=s, points=pts, noise=nf)
            pts, nf = d.comparison.points, d.comparison.noise
            assert d.verdict == "missing_effect", d.message
            found.append(d.ranking[0].effect)
            model_effects.append(found[-1])
        assert set(found) == set(hidden)
        final = diagnose(mset, effects=model_effects, seed=s, points=pts, noise=nf)
        assert final.verdict == "consistent", final.message
        assert final.residual_rms_m < 1.05 * final.noise_floor_m


def test_a_missing_effect_is_found_next_to_wobble_and_temperature_drift(tmp_path):
    # the test engineer's day (user story 3): the camera has wobble and temperature drift (the
    # defaults: square-wave wobble, 5 mm/degC), and an intensity bias the model lacks. Both
    # known effects move the phase the demodulator sees; with the wobble fitted at the ideal
    # phase the verdict was "unexplained" and adding the bias left 1.2x the floor.
    hidden = {"intensity_bias": amplitude_for("intensity_bias", 10)}
    mset = make_set(tmp_path / "s", hidden, extra_effects=("wobble", "temperature_drift"),
                    seed=3, design_seed=3)
    known = ["noise", "wobble", "temperature_drift"]
    d = diagnose(mset, effects=known, seed=3)
    assert d.verdict == "missing_effect", d.message
    assert d.ranking[0].effect == "intensity_bias"
    # with the capture that would confirm it
    from tofeval.effects.intensity_bias import IntensityBias
    assert f"a capture that would confirm it: {IntensityBias.separating_hint}" in d.message
    after = compare(mset, effects=[*known, "intensity_bias"], points=d.comparison.points,
                    noise=d.comparison.noise)
    assert after.residual_rms_m < 1.05 * after.noise_floor_m
    assert abs(after.chi2_per_dof - 1) < 0.05


def test_a_drift_found_beside_the_wobble_is_reported_at_its_size(tmp_path):
    # the screening fit of a candidate is linear; a temperature drift moves the phase at which
    # the model's wobble acts, and its screened k_T read 17 % high on a reviewer's set (1.6 %
    # low here). The diagnosis reports the joint fit's value: within 0.5 % (it gives 0.002 %)
    k_true = amplitude_for("temperature_drift", 30)
    mset = make_set(tmp_path / "s", {"temperature_drift": k_true}, extra_effects=("wobble",),
                    seed=5, design_seed=5)
    d = diagnose(mset, effects=["noise", "wobble"], seed=5)
    assert d.ranking[0].effect == "temperature_drift", d.message
    assert d.ranking[0].parameters["k_t_m_per_c"] == pytest.approx(k_true, rel=0.005)


def test_an_effect_outside_the_catalog_is_unexplained_with_its_variable_first(tmp_path):
    sys.path.insert(0, str(HIDDEN_EFFECT_DIR))
    try:
        for s in range(2):
            mset = make_set(tmp_path / f"flare{s}", {}, seed=20 + s, design_seed=20 + s,
                            extra_effects=["mylab.flare:Flare"],
                            extra_params={"mylab.flare:Flare": {
                                "k_m_per_w_m2": 10 * noise_sigma_m() / 3.0}},
                            n_conditions=24, ambient_w_m2=(0.0, 2.0, 4.0, 8.0))
            d = diagnose(mset, effects="noise", seed=s)
            assert d.verdict == "unexplained", d.message
            assert d.depends_on[0][0] == "ambient_w_m2"
            # the user's own effect, named package.module:Class, explains it
            d2 = diagnose(mset, effects="noise,mylab.flare:Flare", seed=s,
                          points=d.comparison.points, noise=d.comparison.noise)
            assert d2.verdict == "consistent", d2.message
            d3 = diagnose(mset, effects="noise", candidates="mylab.flare:Flare", seed=s,
                          points=d.comparison.points, noise=d.comparison.noise)
            assert d3.verdict == "missing_effect" and d3.ranking[0].effect == "flare"
    finally:
        sys.path.remove(str(HIDDEN_EFFECT_DIR))


def test_effects_the_design_confounds_are_ambiguous_and_the_separating_capture_is_named(tmp_path):
    # module temperature rises with the exposure in every capture: temperature drift and an
    # integration-time offset predict the same thing
    caps = [dict(distance_m=d, temperature_c=t, integration_time_us=e, reflectivity=r)
            for (t, e), d, r in itertools.product(zip((10.0, 30.0, 50.0), (500.0, 1000.0, 2000.0),
                                                      strict=True),
                                                  (0.6, 0.9, 1.2), (0.5, 0.9))]
    k = amplitude_for("temperature_drift", 10)
    cfg = SetConfig(model=model("flood", ["noise", "temperature_drift"],
                                {"temperature_drift": scaled("temperature_drift", k)}),
                    design=DesignConfig(kind="list", captures=tuple(caps), repeats=2), seed=3,
                    declared_emitter_offset_m=(0.0, 0.0, 0.0))
    d = diagnose(simulate_set(cfg, tmp_path / "conf"), effects="noise")
    assert d.verdict == "ambiguous", d.message
    assert {d.ranking[0].effect, d.ranking[1].effect} == {"temperature_drift",
                                                          "integration_time_offset"}
    assert "temperature_c" in d.message and "integration_time_us" in d.message


def test_diagnose_json_has_exactly_the_issue_keys(tmp_path):
    import json

    mset = make_set(tmp_path / "j", {"wobble": amplitude_for("wobble", 10)}, n_conditions=6)
    doc = diagnose(mset, effects="noise").to_json()
    assert set(doc) == {"set", "model_effects", "n_frames", "n_points", "noise_floor_m",
                        "residual_rms_m", "chi2_per_dof", "verdict", "ranking", "depends_on"}
    assert doc["verdict"] in ("consistent", "missing_effect", "ambiguous", "unexplained")
    for entry in doc["ranking"]:
        # the issue's keys, exactly; "note" (why a set cannot test it) only where one is not
        # identifiable: an extension, never a rename
        assert set(entry) - {"note"} == {"effect", "explained_fraction", "delta_bic", "p_value",
                                         "identifiable", "parameters"}
        assert "note" not in entry or (not entry["identifiable"] and entry["note"])
        assert all(isinstance(v, float) for v in entry["parameters"].values())
    for entry in doc["depends_on"]:
        assert set(entry) == {"variable", "score"} and 0 <= entry["score"] <= 1
    json.dumps(doc, allow_nan=False)
    assert doc["ranking"][0]["effect"] == "wobble"
    assert doc["n_frames"] == 12 and doc["model_effects"] == ["noise"]
    # ranked best first by held-out explained fraction
    fr = [e["explained_fraction"] for e in doc["ranking"][:3]]
    assert fr[0] >= fr[1] >= fr[2]
    assert np.isfinite(doc["chi2_per_dof"])


def test_flying_pixels_at_the_edges_of_a_box_in_front_of_a_wall(tmp_path):
    import open3d as o3d

    wall = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 0.01).translate((-1.5, -1.5, 1.4))
    box = o3d.geometry.TriangleMesh.create_box(0.3, 0.3, 0.3).translate((-0.15, -0.15, 0.7))
    mesh = wall + box
    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(tmp_path / "boxwall.ply"), mesh)
    cfg = SetConfig(model=model("flood", ["noise", "flying_pixels"],
                                {"flying_pixels": {"mix": 0.15}}, width=48, height=36),
                    design=DesignConfig(kind="random", n_conditions=8, repeats=2,
                                        scene=("boxwall.ply",), temperature_c=(20.0, 30.0),
                                        integration_time_us=(500.0, 1000.0),
                                        reflectivity=(0.5, 0.9)),
                    declared_emitter_offset_m=(0.0, 0.0, 0.0), seed=1)
    mset = simulate_set(cfg, tmp_path / "fly", base=tmp_path)
    d = diagnose(mset, effects="noise")
    assert d.verdict == "missing_effect" and d.ranking[0].effect == "flying_pixels", d.message
    after = compare(mset, effects="noise,flying_pixels", points=d.comparison.points,
                    noise=d.comparison.noise)
    assert abs(after.parameters["flying_pixels"]["mix"] - 0.15) < 0.01  # Gauss-Newton
    assert after.residual_rms_m < 1.05 * after.noise_floor_m
    # on planes there is no edge: the set cannot identify it
    plane = diagnose(make_set(tmp_path / "p", n_conditions=4), effects="noise")
    assert not next(c for c in plane.ranking if c.effect == "flying_pixels").identifiable

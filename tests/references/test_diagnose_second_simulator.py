"""Diagnosis battery on sets of a second, independent camera (second_simulator.py), through the
command line only (`tofeval diagnose SET --json -`, `compare`, `process`: the console entry
point, run in long-lived worker processes, tests/cli_helpers.CliPool).

Written from /work/shared/docs/physics.md, docs/measurement-format.md and the CLI's --help and
JSON output; no toolkit source was read. JSON keys used (as observed from `diagnose --json -`):
`verdict`, `ranking[i].effect`, `ranking[i].explained_fraction`, `noise_floor_m`,
`residual_rms_m`, `depends_on[i].variable`, `model_effects`.

For every hidden catalog effect (flood and, where the generator supports it, spots; the
generator has no spot-mode multipath): the top-ranked candidate is the hidden effect and the
verdict is `missing_effect`; with that effect added (`--effects NAME`) the residual
(`residual_rms_m`) is within 1.3x the noise floor (`noise_floor_m`; flood for every effect,
spots for fppn only, to bound the runtime). Two effects hidden together
are found one after the other. Controls are `consistent`. The uncatalogued laser-current bias
(and the material bias, which no catalog effect models) gives `unexplained` with its column first
in `depends_on`. Three-frequency sets go through diagnose, compare and process.

Set sizes: 5-7 distances x 1-3 temperatures/exposures/materials x 2 repeats, 160 x 120 px.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import second_simulator as ss
from cli_helpers import run_pooled, shared_pool

REPO = Path(__file__).resolve().parents[2]
WORKERS = 2
F2 = (100e6, 80e6)
F3 = (100e6, 80e6, 60e6)
D5 = (0.6, 0.9, 1.2, 1.5, 1.8)
D7 = (0.55, 0.75, 0.95, 1.15, 1.35, 1.55, 1.75)
RESIDUAL_FACTOR = 1.3


D3 = (0.7, 1.1, 1.6)


def _design(name: str, mode: str) -> dict:
    tint = 400.0 if mode == "flood" else 150.0  # spots: shorter exposure (no clipping at 0.6 m)
    e = ((0.8, tint),)
    d = {
        "control": dict(hidden=()),
        "fppn": dict(hidden=("fppn",)),
        "temperature_drift": dict(hidden=("temperature_drift",), distances_m=D3,
                                  temperatures_c=(15.0, 30.0, 45.0)),
        "wobble": dict(hidden=("wobble",), distances_m=D7),
        "intensity_bias": dict(hidden=("intensity_bias",), distances_m=D3,
                               exposures=((0.8, tint), (0.25, tint))),
        "integration_time_offset": dict(hidden=("integration_time_offset",), distances_m=D3,
                                        exposures=((0.8, tint), (0.4, 2 * tint))),
        "material": dict(hidden=("material",), distances_m=D3,
                         materials=("matte_paper", "pvc_foam", "wax")),
        "laser_current": dict(hidden=("laser_current",), distances_m=(0.6, 1.0, 1.4, 1.8),
                              temperatures_c=(20.0, 35.0)),
        "temperature_drift+wobble": dict(hidden=("temperature_drift", "wobble"),
                                         distances_m=D7, temperatures_c=(15.0, 45.0)),
        "multipath": dict(hidden=("multipath",), scene="corner", distances_m=(0.9, 1.2, 1.5, 1.8)),
        "control3": dict(hidden=(), frequencies_hz=F3),
        "temperature_drift3": dict(hidden=("temperature_drift",), frequencies_hz=F3,
                                   distances_m=D3, temperatures_c=(15.0, 30.0, 45.0)),
    }[name]
    d.setdefault("exposures", e)
    d.setdefault("frequencies_hz", F2)
    return d


SETS = [("control", "flood"), ("control", "spots"), ("fppn", "flood"), ("fppn", "spots"),
        ("multipath", "flood"), ("temperature_drift", "flood"), ("temperature_drift", "spots"),
        ("wobble", "flood"), ("wobble", "spots"), ("intensity_bias", "flood"),
        ("intensity_bias", "spots"), ("integration_time_offset", "flood"),
        ("material", "flood"), ("laser_current", "flood"), ("temperature_drift+wobble", "flood"),
        ("control3", "flood"), ("temperature_drift3", "flood")]

# (set, mode, --effects): the diagnose runs the battery needs, run up front two at a time
# (spots: the effect-added step only for fppn, to keep the module's runtime down)
SINGLE = ["fppn", "multipath", "temperature_drift", "wobble", "intensity_bias",
          "integration_time_offset"]
RUNS = [(n, m, "") for n, m in SETS] + [
    (n, m, n) for n, m in SETS if n in SINGLE and (m == "flood" or n == "fppn")] + [
    ("temperature_drift+wobble", "flood", "temperature_drift"),
    ("temperature_drift+wobble", "flood", "temperature_drift,wobble")]


def _cli(*args, timeout=300):
    return run_pooled(*args, cwd=REPO, timeout=timeout)


@pytest.fixture(scope="module")
def cli_pool():
    # the command line in long-lived workers: each imports the toolkit once, not once per run
    return shared_pool()


def _diagnose_args(path: Path, effects: str) -> list:
    return ["diagnose", path, "--json", "-", "-q"] + (["--effects", effects] if effects else [])


def _diagnose(path: Path, effects: str, proc=None) -> dict:
    if proc is None:
        proc = _cli(*_diagnose_args(path, effects))
    try:
        js = json.loads(proc.stdout)
    except json.JSONDecodeError:
        js = None
    return dict(rc=proc.returncode, json=js, stderr=proc.stderr.strip()[-600:],
                label=f"{path.name} --effects '{effects}'")


@pytest.fixture(scope="module")
def battery(tmp_path_factory, cli_pool):
    root = tmp_path_factory.mktemp("second_sim_sets")

    def gen(key):
        name, mode = key
        path = root / f"{mode}_{name.replace('+', '_')}"
        desc = ss.make_set(str(path), illumination=mode, seed=7, **_design(name, mode))
        return key, (path, desc)

    with ThreadPoolExecutor(WORKERS) as ex:
        sets = dict(ex.map(gen, SETS))
    # the runs of one set in the same worker, in turn: a mesh set's one-bounce ray cast is
    # then made once for both its runs
    by_set: dict = {}
    for r in RUNS:
        by_set.setdefault(r[:2], []).append(r)
    futures = {key: cli_pool.submit_in_turn(
        [_diagnose_args(sets[key][0], r[2]) for r in runs], cwd=REPO)
        for key, runs in sorted(by_set.items(), key=lambda kv: -len(kv[1]))}
    res = {}
    for key, fut in futures.items():
        for r, proc in zip(by_set[key], fut.result(timeout=900), strict=True):
            res[r] = _diagnose(sets[key][0], r[2], proc)
    return Battery(sets, res)


class Battery:
    """Sets and diagnose results by (set, mode, effects); a run not made up front is made now."""

    def __init__(self, sets, res):
        self.sets, self._res = sets, res

    def __getitem__(self, key):
        if key not in self._res:
            self._res[key] = _diagnose(self.sets[key[:2]][0], key[2])
        return self._res[key]


def _summary(r: dict) -> str:
    js = r["json"]
    if js is None:
        return f"{r['label']}: rc={r['rc']} stderr={r['stderr']}"
    top = [(x["effect"], round(x["explained_fraction"], 3)) for x in js["ranking"][:3]]
    return (f"{r['label']}: verdict={js['verdict']} top={top}"
            f" residual/noise={js['residual_rms_m'] / js['noise_floor_m']:.3f}"
            f" depends_on={[x['variable'] for x in js['depends_on'][:3]]}")


# Found by this battery, both fixed since: (1) the toolkit's spot model gave every pixel of a
# spot the path of the spot's centre, while a pixel images its own surface point (as this
# generator does; docs/physics.md section 5.1): the spot control was unexplained at
# residual/noise 1.036, now consistent at 0.998; (2) in spot mode fppn's held-out score gave
# the pixels a held-out distance's spots land on (unseen by the fit) nothing, not the pattern's
# row and column structure: fppn explained 0.438 (unexplained), now 0.797 of an attainable 0.955
# (missing_effect).


# ------------------------------------------------------------------ one hidden catalog effect

FOUND = [
    pytest.param("fppn", "flood"),
    pytest.param("fppn", "spots"),
    pytest.param("multipath", "flood"),
    pytest.param("temperature_drift", "flood"),
    pytest.param("temperature_drift", "spots"),
    pytest.param("wobble", "flood"),
    pytest.param("wobble", "spots"),
    pytest.param("intensity_bias", "flood"),
    pytest.param("intensity_bias", "spots"),
    pytest.param("integration_time_offset", "flood"),
]


@pytest.mark.parametrize(("effect", "mode"), FOUND)
def test_hidden_effect_is_top_and_missing(battery, effect, mode):
    r = battery[(effect, mode, "")]
    print(_summary(r))
    assert r["rc"] == 0 and r["json"] is not None, r["stderr"]
    js = r["json"]
    assert js["ranking"][0]["effect"] == effect, _summary(r)
    assert js["verdict"] == "missing_effect", _summary(r)


FIXED = [
    pytest.param("fppn", "flood"),
    pytest.param("fppn", "spots"),
    pytest.param("multipath", "flood"),
    pytest.param("temperature_drift", "flood"),
    pytest.param("wobble", "flood"),
    pytest.param("intensity_bias", "flood"),
    pytest.param("integration_time_offset", "flood"),
]


@pytest.mark.parametrize(("effect", "mode"), FIXED)
def test_residual_at_noise_floor_with_effect_added(battery, effect, mode):
    r = battery[(effect, mode, effect)]
    print(_summary(r))
    assert r["rc"] == 0 and r["json"] is not None, r["stderr"]
    js = r["json"]
    assert effect in [str(x) for x in js["model_effects"]] or effect in json.dumps(
        js["model_effects"]), js["model_effects"]
    assert js["residual_rms_m"] <= RESIDUAL_FACTOR * js["noise_floor_m"], _summary(r)


# ------------------------------------------------------------------ two effects together


def test_two_effects_found_one_after_the_other(battery):
    res = battery
    r1 = res[("temperature_drift+wobble", "flood", "")]
    print("step 1:", _summary(r1))
    first = r1["json"]["ranking"][0]["effect"]
    assert r1["json"]["verdict"] == "missing_effect", _summary(r1)
    assert first in ("temperature_drift", "wobble"), _summary(r1)
    other = "wobble" if first == "temperature_drift" else "temperature_drift"
    r2 = res[("temperature_drift+wobble", "flood", first)]
    print("step 2:", _summary(r2))
    assert r2["json"]["verdict"] == "missing_effect", _summary(r2)
    assert r2["json"]["ranking"][0]["effect"] == other, _summary(r2)
    r3 = res[("temperature_drift+wobble", "flood", "temperature_drift,wobble")]
    print("step 3:", _summary(r3))
    js = r3["json"]
    assert js["residual_rms_m"] <= RESIDUAL_FACTOR * js["noise_floor_m"], _summary(r3)
    assert js["verdict"] == "consistent", _summary(r3)


# ------------------------------------------------------------------ controls, uncatalogued


@pytest.mark.parametrize("mode", ["flood", "spots"])
def test_control_is_consistent(battery, mode):
    r = battery[("control", mode, "")]
    print(_summary(r))
    assert r["json"]["verdict"] == "consistent", _summary(r)


@pytest.mark.parametrize(("name", "column"), [
    ("laser_current", "laser_current_ma"),
    ("material", "material")])
def test_uncatalogued_bias_is_unexplained(battery, name, column):
    r = battery[(name, "flood", "")]
    print(_summary(r))
    js = r["json"]
    assert js["verdict"] == "unexplained", _summary(r)
    assert js["depends_on"][0]["variable"] == column, _summary(r)


def test_depends_on_ranks_the_responsible_variable_first(battery):
    """Specificity of depends_on: where the hidden bias follows temperature_c, that column (not
    a column that is random per condition and carries no effect) is ranked first."""
    r = battery[("temperature_drift", "flood", "")]
    print(_summary(r))
    assert r["json"]["depends_on"][0]["variable"] == "temperature_c", _summary(r)


# ------------------------------------------------------------------ three frequencies


def test_three_frequency_diagnose(battery):
    r = battery[("control3", "flood", "")]
    print(_summary(r))
    assert r["rc"] == 0 and r["json"] is not None, _summary(r)
    assert r["json"]["verdict"] == "consistent", _summary(r)


def test_three_frequency_diagnose_finds_temperature(battery):
    r = battery[("temperature_drift3", "flood", "")]
    print(_summary(r))
    assert r["rc"] == 0 and r["json"] is not None, _summary(r)
    assert r["json"]["ranking"][0]["effect"] == "temperature_drift", _summary(r)
    assert r["json"]["verdict"] == "missing_effect", _summary(r)


def test_three_frequency_compare(battery):
    path = battery.sets[("control3", "flood")][0]
    proc = _cli("compare", path, "--json", "-", "-q")
    print(proc.stdout[-800:], proc.stderr[-800:])
    assert proc.returncode == 0, proc.stderr[-800:]
    json.loads(proc.stdout)


def test_three_frequency_process(battery, tmp_path):
    path = battery.sets[("control3", "flood")][0]
    frame = sorted((path / "frames").glob("*.npz"))[0]
    js = tmp_path / "p.json"
    proc = _cli("process", frame, "--camera", path, "--out", tmp_path / "p.ply", "--json", js)
    print(proc.stdout[-800:], proc.stderr[-800:])
    assert proc.returncode == 0, proc.stderr[-800:]
    ev = json.loads(js.read_text())["error_vs_set_scene"]
    assert ev["n_points"] > 0.95 * 160 * 120
    assert abs(ev["median_m"]) < 1e-3, ev


# ------------------------------------------------------------------ false alarms


CONTROL_SEEDS = range(100, 110)


def test_controls_over_ten_seeds_stay_consistent(tmp_path, cli_pool):
    """The calibrated false-alarm rate (2 % of sets) on this generator's own noise: ten control
    sets per mode, nothing hidden. Under 2 % the chance of two or more alarms in ten is 1.6 %;
    measured 0 of 10 each (and 0 of 40 each over seeds 100-139)."""
    def gen(job):
        mode, seed = job
        path = tmp_path / f"{mode}_{seed}"
        ss.make_set(str(path), illumination=mode, seed=seed, **_design("control", mode))
        return job, path

    jobs = [(m, s) for m in ("flood", "spots") for s in CONTROL_SEEDS]
    with ThreadPoolExecutor(WORKERS) as ex:
        paths = dict(ex.map(gen, jobs))
    futures = {job: cli_pool.submit(*_diagnose_args(p, ""), cwd=REPO) for job, p in paths.items()}
    alarms = {"flood": [], "spots": []}
    for (mode, seed), fut in futures.items():
        r = _diagnose(paths[(mode, seed)], "", fut.result(timeout=600))
        assert r["rc"] == 0 and r["json"] is not None, r["stderr"]
        if r["json"]["verdict"] != "consistent":
            alarms[mode].append(_summary(r))
    for mode, found in alarms.items():
        assert len(found) <= 1, (mode, found)

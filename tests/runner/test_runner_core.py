"""Runner mechanics: seeds, executors, task files, JSON, the results folder and its guarantees."""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np
import pytest
from runner_helpers import FIXED_NOW

from tofeval.io import strict_json
from tofeval.runner import run as runner
from tofeval.runner.executors import ProcessExecutor, SerialExecutor
from tofeval.runner.run import RunContext, TaskStore, run_experiment, task_seed


def draw(shared, params, seed):
    """A toy task: a few normal draws of the task's own stream, offset by shared and params."""
    rng = np.random.default_rng(seed)
    return {"i": params["i"], "x": (shared["offset"] + rng.standard_normal(3)).tolist()}


def test_task_seeds_depend_on_stage_and_index_only():
    a = task_seed(5, "sweep", 3).generate_state(4)
    assert np.array_equal(a, task_seed(5, "sweep", 3).generate_state(4))
    assert not np.array_equal(a, task_seed(5, "sweep", 4).generate_state(4))
    assert not np.array_equal(a, task_seed(5, "calibration", 3).generate_state(4))
    assert not np.array_equal(a, task_seed(6, "sweep", 3).generate_state(4))
    # the documented equivalence with SeedSequence.spawn: children carry spawn_key (k,), so
    # the stage's child is SeedSequence(5, spawn_key=(key,)) and the task its 4th child
    stage = np.random.SeedSequence(5, spawn_key=(runner.stage_key("sweep"),))
    assert np.array_equal(stage.spawn(4)[3].generate_state(4), a)
    assert np.array_equal(np.random.SeedSequence(5).spawn(3)[2].generate_state(4),
                          np.random.SeedSequence(5, spawn_key=(2,)).generate_state(4))


def test_serial_and_process_pool_give_the_same_results_in_task_order():
    params = [{"i": i} for i in range(7)]
    seeds = [task_seed(1, "toy", i) for i in range(7)]
    serial = SerialExecutor().map(draw, {"offset": 10.0}, params, seeds)
    seen = []
    with ProcessExecutor(2) as pool:
        par = pool.map(draw, {"offset": 10.0}, params, seeds,
                       on_result=lambda i, r: seen.append(i))
        again = pool.map(draw, {"offset": 10.0}, params[:2], seeds[:2])  # same pool reused
    assert par == serial and again == serial[:2]
    assert [r["i"] for r in par] == list(range(7))
    assert sorted(seen) == list(range(7))


def test_context_persists_json_tasks_and_reuses_them(tmp_path):
    store = TaskStore(tmp_path / "tasks")
    ctx = RunContext(seed=2, store=store)
    out = ctx.map("toy", draw, [{"i": i} for i in range(3)], shared={"offset": 0.0})
    files = sorted((tmp_path / "tasks" / "toy").iterdir())
    assert [f.name for f in files] == ["00000.json", "00001.json", "00002.json"]
    assert json.loads(files[1].read_text()) == out[1]
    assert not list((tmp_path / "tasks" / "toy").glob(".*"))  # no temporary left

    calls = []

    def counting(shared, params, seed):
        calls.append(params["i"])
        return draw(shared, params, seed)

    files[1].unlink()
    again = RunContext(seed=2, store=store, reuse_finished=True).map(
        "toy", counting, [{"i": i} for i in range(3)], shared={"offset": 0.0})
    assert calls == [1] and again == out  # only the missing task ran, same numbers
    with pytest.raises(ValueError, match="run twice"):
        ctx.map("toy", draw, [{"i": 0}], shared={"offset": 0.0})


def test_strict_json_has_no_nan_and_sorted_keys():
    text = strict_json({"b": float("nan"), "a": [1, np.float64(2.5), float("inf")],
                        "c": np.int64(3), "d": np.array([True, False])})
    assert json.loads(text) == {"a": [1, 2.5, None], "b": None, "c": 3, "d": [True, False]}
    assert text.index('"a"') < text.index('"b"')


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """One tiny run (no calibration, 2 distances, 2 frames) shared by the folder tests."""
    from runner_helpers import tiny_experiment_data

    from tofeval.runner.experiment import parse_experiment

    exp = parse_experiment(tiny_experiment_data(calibrate=False, frames=2, distances=(0.6, 1.2)),
                           "tiny")
    out = tmp_path_factory.mktemp("runs")
    folder = run_experiment(exp, out, now=FIXED_NOW)
    return exp, out, folder


def test_results_folder_layout_contract_and_latest(first_run):
    _, out, folder = first_run
    assert folder == out / "tiny" / "20240517-120000"
    names = set(os.listdir(folder))
    for f in ("config.resolved.toml", "versions.json", "results.json", "report.md",
              "report.html", "fig11.png", "accuracy.png", "sweep.csv", "sweep.parquet",
              "summary.csv", "summary.parquet", "tasks"):
        assert f in names
    res = json.loads((folder / "results.json").read_text())
    assert res["experiment"] == "tiny" and res["seed"] == 3
    keys = {"distance_m", "mean_error_m", "std_m", "amplitude_dn", "integration_time_us",
            "energy_per_frame_j", "valid_fraction"}
    for s in ("flood", "spots"):
        assert keys <= set(res["systems"][s])
        assert res["systems"][s]["distance_m"] == [0.6, 1.2]
        assert all(len(v) == 2 for v in res["systems"][s].values())
    summ = res["summary"]
    assert summ["accuracy_threshold_m"] == 0.02
    assert set(summ["range_at_accuracy_m"]) == set(summ["t_int_max_distance_m"]) == {"flood",
                                                                                     "spots"}
    assert isinstance(summ["range_ratio"], float) and isinstance(summ["power_ratio"], float)
    ver = json.loads((folder / "versions.json").read_text())
    assert {"python", "numpy", "open3d", "tofeval", "seed"} <= set(ver) and ver["seed"] == 3
    assert runner.resolve_latest(out / "tiny") == folder.resolve()
    html = (folder / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3
    assert not re.search(r"(src|href)\s*=\s*[\"'](https?:)?//", html)  # nothing fetched
    assert "<script" not in html and "<link" not in html and "@import" not in html
    md = (folder / "report.md").read_text()
    for png in re.findall(r"\]\(([^)]+\.png)\)", md):
        assert (folder / png).is_file()
    # the task files hold exactly the sweep rows; the tables hold the same numbers
    rows = [json.loads(p.read_text()) for p in sorted((folder / "tasks" / "sweep").iterdir())]
    assert [r["distance_m"] for r in rows] == [0.6, 1.2, 0.6, 1.2]
    import pandas as pd

    table = pd.read_parquet(folder / "sweep.parquet")
    assert table["mean_error_m"].tolist() == [r["mean_error_m"] for r in rows]
    # the resolved config runs as it is
    from tofeval.runner.experiment import load_experiment

    assert load_experiment(folder / "config.resolved.toml") == first_run[0]


def test_never_overwrites_and_suffixes_the_timestamp(first_run):
    exp, out, first = first_run
    before = {p: p.read_bytes() for p in first.rglob("*") if p.is_file()}
    taken = out / "tiny" / "20240517-120000-1"
    taken.mkdir()
    (taken / "keep.txt").write_text("someone else's results")
    second = run_experiment(exp, out, now=FIXED_NOW)
    assert second.name == "20240517-120000-2"
    assert {p: p.read_bytes() for p in first.rglob("*") if p.is_file()} == before
    assert (taken / "keep.txt").read_text() == "someone else's results"
    assert runner.resolve_latest(out / "tiny") == second.resolve()
    # same config and seed: the same results and tables
    for name in ("results.json", "sweep.csv", "sweep.parquet"):
        assert (first / name).read_bytes() == (second / name).read_bytes()


def test_a_crash_leaves_no_half_written_folder(tiny, tmp_path, monkeypatch):
    exp = tiny(calibrate=False, frames=2, distances=(0.6, 1.2))
    from tofeval.studies import paper_fig11

    real = paper_fig11.sweep_frame

    def boom(rows):
        real(rows)
        raise RuntimeError("analysis crashed after the sweep")

    monkeypatch.setattr(paper_fig11, "sweep_frame", boom)
    with pytest.raises(RuntimeError, match="crashed"):
        run_experiment(exp, tmp_path, now=FIXED_NOW)
    assert os.listdir(tmp_path / "tiny") == []  # nothing half-written, no 'latest'

    def early(*a, **k):
        raise RuntimeError("calibration crashed")

    monkeypatch.setattr(paper_fig11, "calibrate", early)
    with pytest.raises(RuntimeError):
        run_experiment(exp, tmp_path, now=FIXED_NOW, keep_partial=True)
    left = os.listdir(tmp_path / "tiny")
    # kept for inspection when asked: hidden, never named like a results folder
    assert len(left) == 1 and left[0].startswith(".") and left[0].endswith(".partial")
    kept = sorted(n for n in os.listdir(tmp_path / "tiny" / left[0]) if not n.startswith("."))
    assert kept == ["config.resolved.toml", "versions.json"]


def test_latest_falls_back_to_a_text_file(tiny, tmp_path, monkeypatch):
    def no_symlinks(*a, **k):
        raise OSError("symlinks not supported here")

    monkeypatch.setattr(os, "symlink", no_symlinks)
    folder = run_experiment(tiny(calibrate=False, frames=2, distances=(0.6, 1.2)), tmp_path,
                            now=FIXED_NOW)
    latest = tmp_path / "tiny" / "latest"
    assert latest.is_file() and not latest.is_symlink()
    assert latest.read_text().strip() == folder.name
    assert runner.resolve_latest(tmp_path / "tiny") == folder


def test_determinism_serial_versus_two_workers(tiny, tmp_path):
    """Same config and seed: byte-identical results.json and tables, whatever the executor."""
    exp = tiny(calibrate=True, frames=2, distances=(0.6, 1.2))
    a = run_experiment(exp, tmp_path / "serial", now=FIXED_NOW)
    with ProcessExecutor(2) as pool:
        b = run_experiment(exp, tmp_path / "pool", executor=pool, now=FIXED_NOW)
    for name in ("results.json", "sweep.csv", "sweep.parquet", "summary.csv", "comparison.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    res = json.loads((a / "results.json").read_text())
    cal = res["calibration"]
    assert math.isclose(cal["temperature"]["k_t_m_per_c"], 0.005, abs_tol=2e-4)

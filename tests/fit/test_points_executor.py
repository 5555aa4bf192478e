"""compare / diagnose ``--executor``: the frames are read and turned into points on the workers
(each opens the set by its path), the chunks joined in capture order on the client: the JSON
is byte-identical to the serial path's (a Dask cluster on the loopback address, and the local
process pool)."""

from __future__ import annotations

import pytest
from cli_helpers import run

SET = """
seed = 3
[model.camera]
width_px = 160
height_px = 120
fx_px = 114.3
fy_px = 114.3
cx_px = 79.5
cy_px = 59.5
[model.light]
kind = "{kind}"
optical_power_w = 4.0
[model.effects]
enabled = ["noise", "temperature_drift"]
[design]
kind = "random"
n_conditions = 7
repeats = 2
distance_m = [0.5, 0.8, 1.1]
temperature_c = [10.0, 30.0, 50.0]
"""


def _set(tmp, kind: str):
    from tofeval.sets.simulate import load_set_config, simulate_set

    cfg = tmp / f"{kind}.toml"
    cfg.write_text(SET.format(kind=kind), encoding="utf-8")
    return simulate_set(load_set_config(cfg), tmp / kind).path


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("executor_sets")
    return {kind: _set(tmp, kind) for kind in ("flood", "spots")}


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0") as c:
        yield c.scheduler_address.replace("tcp://", "dask://")


def _json(monkeypatch, capsys, tmp_path, name, *args) -> bytes:
    out = tmp_path / f"{name}.json"
    code, _, err = run(monkeypatch, capsys, *args, "-q", "--json", out)
    assert code == 0, err
    return out.read_bytes()


@pytest.mark.parametrize("kind", ["flood", "spots"])
def test_diagnose_on_dask_workers_is_byte_identical(monkeypatch, capsys, tmp_path, sets, cluster,
                                                    kind):
    s = sets[kind]
    serial = _json(monkeypatch, capsys, tmp_path, "serial", "diagnose", s, "-e", "noise")
    dask = _json(monkeypatch, capsys, tmp_path, "dask", "diagnose", s, "-e", "noise",
                 "--executor", cluster)
    assert dask == serial
    c_serial = _json(monkeypatch, capsys, tmp_path, "c_serial", "compare", s, "-e", "noise")
    c_dask = _json(monkeypatch, capsys, tmp_path, "c_dask", "compare", s, "-e", "noise",
                   "-x", cluster)
    assert c_dask == c_serial


def test_points_table_on_a_process_pool_is_the_same_table(sets):
    import pandas as pd

    from tofeval.fit.points import points_table
    from tofeval.runner.executors import executor_from_spec

    serial = points_table(sets["flood"])
    with executor_from_spec("local", workers=2) as ex:
        pooled = points_table(sets["flood"], executor=ex)
    pd.testing.assert_frame_equal(pooled, serial, check_exact=True)
    assert pooled.attrs == serial.attrs


def test_serial_with_workers_is_refused(monkeypatch, capsys, sets):
    code, _, err = run(monkeypatch, capsys, "diagnose", sets["flood"], "-e", "noise",
                       "--workers", "2")
    assert code == 2 and "--workers" in err and "\n" not in err.strip()


@pytest.mark.parametrize("kind", ["flood", "spots"])
def test_a_row_budget_keeps_the_same_points_in_every_frame(sets, kind):
    """``max_rows``: the whole set within the budget, the same pixels (spots) in every frame, and
    the workers' chunks keep the parent's share (not the budget over their own few frames)."""
    import numpy as np
    import pandas as pd

    from tofeval.fit.points import points_table
    from tofeval.runner.executors import executor_from_spec
    from tofeval.sets.format import read_set

    n = len(read_set(sets[kind]))
    budget = n * 2 * 100  # 100 points per frame at 2 frequencies
    full = points_table(sets[kind])
    table = points_table(sets[kind], max_rows=budget)
    assert table.attrs["max_points_per_frame"] == 100
    # flood: a regular grid of at most the share; spots: a pseudo-random one-in-m subset of the
    # sensor's pixels (m = ceil(spots / share)), whose count is binomial: 3 sigma over
    slack = 0 if kind == "flood" else 3 * 2 * np.sqrt(budget / 2)
    assert 0.25 * budget < len(table) <= budget + slack < len(full)
    # and no frame over its share (2 frequencies): the spot subset is capped in a fixed order
    assert table.groupby("capture_index", observed=True).size().max() <= 100 * 2
    assert table.attrs["thinned_by_max_rows"] is True
    # a budget below --max-points that every frame fits in drops nothing, and says so
    roomy = points_table(sets[kind], max_rows=n * 2 * 4000)
    assert roomy.attrs["max_points_per_frame"] == 4000
    # (flood: 4000 and 4096 pixels give the same 3 px grid of 160 x 120; spots: fewer than 4000)
    assert roomy.attrs["thinned_by_max_rows"] is False
    assert len(roomy) == len(full)
    pixels = table.groupby("capture_index", observed=True).apply(
        lambda g: frozenset(zip(g["row"], g["col"], strict=True)), include_groups=False)
    if kind == "flood":  # one grid: the same pixels wherever the surface is in view
        assert pixels.nunique() == 1
    else:  # a spot lands where the distance puts it; every kept spot sits on the fixed subset
        kept = set().union(*pixels)
        assert len(kept) < 0.5 * len(set(zip(full["row"], full["col"], strict=True)))
    with executor_from_spec("local", workers=2) as ex:
        pooled = points_table(sets[kind], max_rows=budget, executor=ex)
    pd.testing.assert_frame_equal(pooled, table, check_exact=True)
    assert np.array_equal(pooled["capture_index"], table["capture_index"])


def test_compare_says_when_the_budget_thins_the_frames(monkeypatch, capsys, tmp_path, sets):
    code, _, err = run(monkeypatch, capsys, "compare", sets["flood"], "-e", "noise",
                       "--max-rows", "2800", "--json", tmp_path / "c.json")
    assert code == 0, err
    assert "at most 100 points per frame (--max-rows 2800)" in err
    code, _, err = run(monkeypatch, capsys, "compare", sets["flood"], "-e", "noise",
                       "--json", tmp_path / "d.json")
    assert code == 0 and "--max-rows" not in err

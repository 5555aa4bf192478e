"""``tofeval process FRAME --camera SET``: a set's frame processed with the set's own camera."""

import json

import numpy as np
import open3d as o3d
from cli_helpers import TINY_OPTICS, run

SET = """
seed = 4
[model.camera]
""" + TINY_OPTICS + """[model.light]
kind = "flood"
optical_power_w = 4.0
emitter_offset_m = [0.03, 0.0, 0.0]
[model.effects]
enabled = ["noise", "parallax"]
[design]
kind = "factorial"
repeats = 1
distance_m = [0.9]
temperature_c = [41.5]
"""


def test_a_set_frame_with_the_sets_camera(monkeypatch, capsys, tmp_path):
    # the set's module has its emitter 3 cm beside the lens (camera.json says so); the default
    # camera model has another offset, which tilts a wall by the parallax it does not remove
    (tmp_path / "set.toml").write_text(SET, encoding="utf-8")
    code, _, err = run(monkeypatch, capsys, "simulate-set", tmp_path / "set.toml", "--out",
                       tmp_path / "s")
    assert code == 0, err
    frame = tmp_path / "s" / "frames" / "f00000.npz"
    for i, camera in enumerate((tmp_path / "s", tmp_path / "s" / "camera.json")):
        out = tmp_path / f"p{i}.ply"
        code, _, err = run(monkeypatch, capsys, "process", frame, "--camera", camera, "--out", out)
        assert code == 0, err
        p = np.asarray(o3d.io.read_point_cloud(str(out)).points)
        assert len(p) > 0.9 * 24 * 18  # the corners may be too dark
        # the wall at 0.9 m, flat: z = a + b x with a = 0.9 and b = 0 within 4 standard errors
        # of the per-pixel noise (with the emitter at the lens instead, b = -0.0038, 12 of them)
        design = np.column_stack([np.ones(len(p)), p[:, 0]])
        coef, *_ = np.linalg.lstsq(design, p[:, 2], rcond=None)
        resid = p[:, 2] - design @ coef
        se = np.sqrt(np.diag(np.linalg.inv(design.T @ design)) * resid.var())
        assert abs(coef[0] - 0.9) < 4 * se[0] and abs(coef[1]) < 4 * se[1], (coef, se)
    # the module temperature comes from the frame's row of captures.csv
    code, _, err = run(monkeypatch, capsys, "process", frame, "--camera", tmp_path / "s",
                       "--out", tmp_path / "t.ply", "--summary", tmp_path / "t.json")
    assert code == 0 and "module temperature 41.5 degC" in err, err
    summary = json.loads((tmp_path / "t.json").read_text())
    assert summary["temperature_c"] == 41.5
    # the error against the set's known wall (0.9 m, captures.csv): unbiased within 4 standard
    # errors of the mean, its RMS the range noise (the wall's points scatter by it)
    vs = summary["error_vs_set_scene"]
    assert vs["scene"] == "plane"
    assert vs["n_points"] == summary["n_valid"]
    assert abs(vs["mean_m"]) < 4 * vs["rms_m"] / np.sqrt(vs["n_points"]), vs
    assert 0 < vs["rms_m"] < 0.05
    code, _, err = run(monkeypatch, capsys, "process", frame, "--camera", tmp_path / "s",
                       "--config", tmp_path / "set.toml", "--out", tmp_path / "x.ply")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--camera" in err
    assert not (tmp_path / "x.ply").exists()


def test_a_frame_with_no_valid_point_gives_an_empty_cloud(monkeypatch, capsys, tmp_path):
    # a black target: nothing is above the amplitude threshold. That is a result (an empty
    # cloud and a summary that says 0), not a crash: Open3D refuses to write an empty cloud
    from fusion.io import read_points

    model = tmp_path / "m.toml"
    model.write_text("[camera]\n" + TINY_OPTICS + '[light]\nkind = "flood"\n', encoding="utf-8")
    frame = tmp_path / "black.npz"
    code, _, err = run(monkeypatch, capsys, "simulate", "--config", model, "--reflectivity", 0,
                       "--out", frame)
    assert code == 0, err
    for suffix in (".ply", ".pcd"):
        out = tmp_path / f"empty{suffix}"
        code, _, err = run(monkeypatch, capsys, "process", frame, "--config", model, "--out", out,
                           "--summary", tmp_path / f"s{suffix}.json")
        assert code == 0, err
        assert "0 valid points" in err
        assert read_points(out, allow_empty=True).shape == (0, 3)
        assert json.loads((tmp_path / f"s{suffix}.json").read_text())["n_valid"] == 0

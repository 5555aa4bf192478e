"""The command line: one-line errors naming file and field, exit code 2, no traceback."""

import subprocess
import sys

import numpy as np
import pytest

TOFEVAL = [sys.executable, "-m", "tofeval.cli"]


def run(*args, cwd=None):
    return subprocess.run([*TOFEVAL, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_version_and_help():
    p = run("--version")
    assert p.returncode == 0 and p.stdout.startswith("tofeval ")
    assert run("--help").returncode == 0


def test_dump_config_round_trips(tmp_path):
    out = tmp_path / "model.toml"
    assert run("dump-config", "--out", out).returncode == 0
    from tofeval.config import TofConfig, load_config

    assert load_config(out) == TofConfig()
    assert_one_line_error(run("dump-config", "--out", out), str(out), "exists")


def test_malformed_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\nwidth_px = 3\n")
    assert_one_line_error(run("dump-config", "--config", bad), str(bad), "syntax")


def test_unknown_key_in_nested_section(tmp_path):
    bad = tmp_path / "typo.toml"
    bad.write_text("[light.spots]\nrowz = 10\n")
    assert_one_line_error(run("dump-config", "--config", bad), str(bad), "light.spots.rowz",
                          "unknown key")


def test_wrong_type_and_out_of_range(tmp_path):
    bad = tmp_path / "type.toml"
    bad.write_text("[sensor]\nfrequencies_hz = [0.0]\n")
    assert_one_line_error(run("dump-config", "--config", bad), "sensor.frequencies_hz")
    bad.write_text("[camera]\nwidth_px = 'wide'\n")
    assert_one_line_error(run("dump-config", "--config", bad), "camera.width_px")


def test_missing_config_file(tmp_path):
    assert_one_line_error(run("dump-config", "--config", tmp_path / "nope.toml"), "nope.toml",
                          "not found")


def _frame(tmp_path, raw, name="f.npz"):
    p = tmp_path / name
    np.savez(p, raw=raw)
    return p


@pytest.mark.parametrize(("raw", "needle"), [
    (np.zeros((2, 3, 240, 320)), "shape"),
    (np.full((2, 4, 240, 320), np.nan), "non-finite"),
])
def test_process_refuses_bad_frames(tmp_path, raw, needle):
    p = _frame(tmp_path, raw)
    assert_one_line_error(run("process", p, "--out", tmp_path / "o.ply"), str(p), "raw", needle)


def test_process_wrong_image_size(tmp_path):
    p = _frame(tmp_path, np.zeros((2, 4, 10, 12)))
    assert_one_line_error(run("process", p, "--out", tmp_path / "o.ply"), str(p), "raw")


def test_process_missing_file(tmp_path):
    assert_one_line_error(run("process", tmp_path / "missing.npz", "--out", tmp_path / "o.ply"),
                          "missing.npz", "not found")


def test_simulate_process_round_trip(tmp_path):
    f = tmp_path / "frame.npz"
    assert run("simulate", "--light", "spots", "--distance", "1.5", "--out", f).returncode == 0
    out = tmp_path / "points.ply"
    summary = tmp_path / "summary.json"
    p = run("process", f, "--out", out, "--summary", summary)
    assert p.returncode == 0, p.stderr
    import json

    import open3d as o3d

    s = json.loads(summary.read_text())
    cloud = o3d.io.read_point_cloud(str(out))
    assert len(cloud.points) == s["n_valid"] > 1500
    z = np.asarray(cloud.points)[:, 2]
    assert abs(np.median(z) - 1.5) < 0.05  # uncalibrated wobble is a few cm
    # no overwrite without the flag
    assert_one_line_error(run("process", f, "--out", out), str(out), "exists")


SMALL_CAMERA = """
[camera]
width_px = 80
height_px = 60
fx_px = 57.2
fy_px = 57.2
cx_px = 39.5
cy_px = 29.5
[light]
kind = "flood"
"""


@pytest.mark.parametrize("model", ["per_pixel", "global_offset"])
def test_calibrate_then_process_removes_wobble_and_drift(tmp_path, model):
    """The calibration engineer's day on the simulated bench: wobble tables, then k_T, then a
    frame 15 degC warmer than the wobble sweep at 1.23 m. Uncorrected, the default module's
    drift (5 mm/degC) and wobble (44 mm p-p at 100 MHz) put the median z centimetres off; with
    the calibration it is within 3 mm (the noise of a median over ~4800 pixels is < 0.1 mm; the
    rest is the calibration's own residual, 1-3 mm in held-out tests)."""
    cam = tmp_path / "cam.toml"
    cam.write_text(SMALL_CAMERA)
    wob, cal = tmp_path / "wobble.npz", tmp_path / "cal.npz"
    p = run("calibrate", "wobble", "-c", cam, "--model", model, "--out", wob)
    assert p.returncode == 0, p.stderr
    p = run("calibrate", "temperature", "-c", cam, "--calibration", wob, "--out", cal)
    assert p.returncode == 0, p.stderr
    frame = tmp_path / "f.npz"
    p = run("simulate", "-c", cam, "--distance", "1.23", "--temperature", "40", "--out", frame)
    assert p.returncode == 0, p.stderr
    import open3d as o3d

    z = {}
    for name, extra in (("raw", []), ("cal", ["--calibration", cal])):
        out = tmp_path / f"{name}.ply"
        p = run("process", frame, "-c", cam, "--temperature", "40", "--out", out, *extra)
        assert p.returncode == 0, p.stderr
        z[name] = np.median(np.asarray(o3d.io.read_point_cloud(str(out)).points)[:, 2])
    assert abs(z["raw"] - 1.23) > 0.02, z
    assert abs(z["cal"] - 1.23) < 0.003, z
    from tofeval.calibration.file import load_calibration

    c = load_calibration(cal)
    kind = {"per_pixel": "WobbleTable", "global_offset": "GlobalWobbleTable"}[model]
    assert type(c.wobble).__name__ == kind and c.temperature is not None

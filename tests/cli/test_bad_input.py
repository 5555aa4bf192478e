"""Bad-input battery through the real command line (``python -m tofeval.cli.main ...``).

Every case is a user mistake: a config with a TOML syntax error, an unknown key in a nested
section, a wrong type, a negative distance, a zero frequency, an albedo above 1; a truncated
.npz, a frame of the wrong shape or dtype, NaN/inf raw samples; a measurement set with a missing
column, duplicate capture ids, a scene file that does not exist, no rows; point clouds that are
empty, all-NaN or a single point. Each must give exactly one line on stderr
(``tofeval: error: <file>: <field>: <message>``) that names the file and the field, exit code 2,
and no traceback.

The subprocesses are independent: they run two at a time (the machine has 2 cores) in one
module-scoped fixture, and each case is then checked by its own test.

Point clouds go through ``tofeval fuse`` (a capture that is empty, all-NaN or a single point);
the fusion library's own refusals (ValueError naming the argument) are checked at the end.
"""

from __future__ import annotations

import json
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from run_helpers import run_cli

from tofeval.calibration.file import save_calibration
from tofeval.pipeline.corrections import Calibration, TemperatureModel
from tofeval.sets.format import CameraInfo, write_set

H, W = 6, 8  # a tiny camera: frames of a few hundred bytes

CAMERA_TOML = f"""
[camera]
width_px = {W}
height_px = {H}
fx_px = 6.0
fy_px = 6.0
cx_px = {(W - 1) / 2}
cy_px = {(H - 1) / 2}
"""

EXPERIMENT_HEAD = '[experiment]\nname = "bad"\nkind = "paper_fig11"\n'


def _npz(path: Path, raw, meta: dict | None = None) -> Path:
    meta = {"frequencies_hz": [1e8, 8e7], "illumination": "flood"} if meta is None else meta
    np.savez(path, raw=raw, meta=np.array(json.dumps(meta)))
    return path


def _good_raw() -> np.ndarray:
    return np.full((2, 4, H, W), 100.0)


def _make_set(root: Path, name: str, rows: list[dict], *, scenes=None) -> Path:
    cam = CameraInfo(width=W, height=H, fx=6.0, fy=6.0, cx=(W - 1) / 2, cy=(H - 1) / 2,
                     frequencies_hz=(1e8, 8e7), illumination="flood")
    frames = [np.full((2, 4, H, W), 100 + k, dtype=np.int16) for k in range(len(rows))]
    write_set(root / name, cam, rows, frames, compress=False, scenes=scenes)
    return root / name


ROWS = [{"capture_id": "a", "scene": "plane", "distance_m": 0.5},
        {"capture_id": "b", "scene": "plane", "distance_m": 1.0}]


def _edit_csv(path: Path, edit) -> None:
    csv_path = path / "captures.csv"
    csv_path.write_text(edit(csv_path.read_text(encoding="utf-8")), encoding="utf-8")


def build_cases(d: Path) -> dict[str, tuple[list[str], str, str | None]]:
    """name -> (command line, file the message must name, field it must name or None)."""
    (d / "cam.toml").write_text(CAMERA_TOML, encoding="utf-8")
    cases: dict[str, tuple[list[str], str, str | None]] = {}

    def toml(name: str, text: str) -> str:
        (d / name).write_text(text, encoding="utf-8")
        return name

    # ---- configs: the camera model (dump-config reads and validates it) ---------------------
    cases["toml_syntax"] = (["dump-config", "-c", toml("syntax.toml", "[camera\nwidth_px = 3\n")],
                            "syntax.toml", "syntax")
    cases["unknown_nested_key"] = (
        ["dump-config", "-c", toml("unknown.toml", "[light.spots]\nrowz = 3\n")],
        "unknown.toml", "light.spots.rowz")
    cases["wrong_type"] = (
        ["dump-config", "-c", toml("type.toml", '[camera]\nwidth_px = "wide"\n')],
        "type.toml", "camera.width_px")
    cases["zero_frequency"] = (
        ["dump-config", "-c", toml("f0.toml", "[sensor]\nfrequencies_hz = [0.0, 8e7]\n")],
        "f0.toml", "sensor.frequencies_hz")
    # ---- command-line values: the message names the option -----------------------------------
    cases["simulate_negative_distance"] = (
        ["simulate", "--distance", "-1", "-c", "cam.toml", "-o", "s1.npz"], "--distance", None)
    cases["simulate_nan_temperature"] = (
        ["simulate", "--temperature", "nan", "-c", "cam.toml", "-o", "s2.npz"], "--temperature",
        None)
    cases["simulate_albedo_above_1"] = (
        ["simulate", "--reflectivity", "1.5", "-c", "cam.toml", "-o", "s3.npz"], "--reflectivity",
        None)
    # ---- configs: an experiment (tofeval run) -----------------------------------------------
    cases["run_negative_distance"] = (
        ["run", toml("eneg.toml", EXPERIMENT_HEAD + "[sweep]\ndistance_start_m = -1.0\n"),
         "-o", "out"], "eneg.toml", "sweep.distance_start_m")
    cases["run_albedo_above_1"] = (
        ["run", toml("ealb.toml", EXPERIMENT_HEAD + "[sweep]\nreflectivity = 1.5\n"), "-o", "out"],
        "ealb.toml", "sweep.reflectivity")
    cases["run_unknown_nested_key"] = (
        ["run", toml("eunk.toml", EXPERIMENT_HEAD + "[calibration.wobble]\nstepz = 3\n"),
         "-o", "out"], "eunk.toml", "calibration.wobble.stepz")
    # ---- raw frames (process) ----------------------------------------------------------------
    good = _npz(d / "good.npz", _good_raw())
    data = good.read_bytes()
    (d / "truncated.npz").write_bytes(data[: len(data) // 2])
    _npz(d / "shape.npz", np.zeros((2, 3, H, W)))
    _npz(d / "image.npz", np.zeros((2, 4, H + 1, W)))
    _npz(d / "dtype.npz", np.zeros((2, 4, H, W), dtype=np.complex64))
    nonfinite = _good_raw()
    nonfinite[1, 2, 3, 4] = np.nan
    nonfinite[0, 0, 0, 0] = np.inf
    _npz(d / "nonfinite.npz", nonfinite)
    for name, field in [("truncated", None), ("shape", "raw"), ("image", "raw"),
                        ("dtype", "raw"), ("nonfinite", "raw")]:
        cases[f"frame_{name}"] = (["process", f"{name}.npz", "-c", "cam.toml", "-o", "o.ply"],
                                  f"{name}.npz", field)
    # ---- calibration files -------------------------------------------------------------------
    save_calibration(d / "cal.npz", Calibration(temperature=TemperatureModel(
        k_t_m_per_c=0.005, t_ref_c=25.0)))
    cal = (d / "cal.npz").read_bytes()
    (d / "cal_truncated.npz").write_bytes(cal[: len(cal) * 2 // 3])
    cases["calibration_truncated"] = (
        ["process", "good.npz", "-c", "cam.toml", "-o", "o.ply", "--calibration",
         "cal_truncated.npz"], "cal_truncated.npz", None)
    # ---- measurement sets (compare reads the set, then its frames) ---------------------------
    s = _make_set(d, "nocol", ROWS)
    _edit_csv(s, lambda t: t.replace("capture_id", "id", 1))
    cases["set_missing_column"] = (["compare", "nocol"], "captures.csv", "capture_id")
    s = _make_set(d, "dups", ROWS)
    _edit_csv(s, lambda t: t.replace(",b,", ",a,", 1) if ",b," in t else t.replace("\nb,", "\na,"))
    cases["set_duplicate_ids"] = (["compare", "dups"], "captures.csv", "capture_id")
    s = _make_set(d, "noscene", ROWS)
    _edit_csv(s, lambda t: t.replace("plane", "scenes/gone.ply", 1))
    cases["set_scene_missing"] = (["compare", "noscene"], "captures.csv", "scene")
    s = _make_set(d, "empty", ROWS)
    _edit_csv(s, lambda t: t.splitlines()[0] + "\n")
    cases["set_empty"] = (["compare", "empty"], "captures.csv", None)
    s = _make_set(d, "nanframe", ROWS)
    bad = np.full((2, 4, H, W), 100.0)
    bad[0, 1, 2, 3] = np.nan
    frame_file = sorted((s / "frames").iterdir())[1]
    np.savez(frame_file, raw=bad)
    cases["set_nan_frame"] = (["compare", "nanframe"], frame_file.name, "raw")
    # ---- point clouds (fuse: a folder of captures and their stage angles) --------------------
    rng = np.random.default_rng(0)
    good_cloud = rng.normal(size=(300, 3)) * 0.2 + [0.0, 0.0, 1.5]
    for name, bad_cloud in [("empty", np.zeros((0, 3))), ("all_nan", np.full((4, 3), np.nan)),
                            ("one_point", np.array([[0.0, 0.0, 1.0]]))]:
        folder = d / f"clouds_{name}"
        folder.mkdir()
        _ply(folder / "c0.ply", good_cloud)
        _ply(folder / "c1.ply", bad_cloud)
        (d / f"{name}_angles.csv").write_text("angle_deg,file\n0,c0.ply\n1,c1.ply\n")
        # each case its own --out: two fuse onto one cloud at once are refused (the lock)
        cases[f"cloud_{name}"] = (["fuse", folder.name, f"{name}_angles.csv", "-o",
                                   f"{name}_fused.ply"], "c1.ply", "points")
    return cases


def _ply(path: Path, pts: np.ndarray) -> None:
    head = ["ply", "format ascii 1.0", f"element vertex {len(pts)}", "property float x",
            "property float y", "property float z", "end_header"]
    path.write_text("\n".join(head + [f"{x} {y} {z}" for x, y, z in pts]) + "\n")


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_input")
    cases = build_cases(d)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(run_cli, args, d) for name, (args, _, _) in cases.items()}
        return {name: (cases[name], f.result()) for name, f in futures.items()}


CASE_NAMES = [
    "toml_syntax", "unknown_nested_key", "wrong_type", "zero_frequency",
    "simulate_negative_distance", "simulate_nan_temperature", "simulate_albedo_above_1",
    "run_negative_distance", "run_albedo_above_1", "run_unknown_nested_key",
    "frame_truncated", "frame_shape", "frame_image", "frame_dtype", "frame_nonfinite",
    "calibration_truncated",
    "set_missing_column", "set_duplicate_ids", "set_scene_missing", "set_empty", "set_nan_frame",
    "cloud_empty", "cloud_all_nan", "cloud_one_point",
]


def test_every_case_is_listed(tmp_path):
    assert sorted(build_cases(tmp_path)) == sorted(CASE_NAMES)


@pytest.mark.parametrize("name", CASE_NAMES)
def test_one_line_naming_file_and_field_exit_2(outcomes, name):
    (args, file_name, field), r = outcomes[name]
    detail = (f"tofeval {' '.join(args)}\nrc={r.returncode}\nstderr:\n{r.stderr}\n"
              f"stdout:\n{r.stdout}")
    assert "Traceback" not in r.stderr + r.stdout, detail
    assert r.returncode == 2, detail
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, detail
    line = lines[0]
    assert line.startswith("tofeval: error: "), detail
    assert file_name in line, detail
    if field is not None:
        assert field in line, detail


# ---- point clouds (fusion has no CLI command: its public functions) ---------------------------


def test_fusion_refuses_empty_and_all_nan_clouds_and_flags_one_point():
    from fusion import FusionWarning, merge, register_pair, voxel_average

    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(200, 3)) + [0.0, 0.0, 2.0]  # noqa: RUF005 (NumPy broadcast add)
    eye = np.eye(4)
    for bad in (np.zeros((0, 3)), np.full((5, 3), np.nan)):
        with pytest.raises(ValueError, match=r"source has no finite point"):
            register_pair(bad, cloud)
        with pytest.raises(ValueError, match=r"clouds\[1\] has no finite point"):
            merge([cloud, bad], [eye, eye], voxel_m=0.01)
        # voxel averaging leaves out rows without signal: nothing left, nothing made up
        averaged, counts = voxel_average(bad, voxel_m=0.01)
        assert averaged.shape == (0, 3) and counts.shape == (0,)
    with_nan = np.vstack([cloud, np.full((7, 3), np.nan)])
    a, na = voxel_average(with_nan, voxel_m=0.05)
    b, nb = voxel_average(cloud, voxel_m=0.05)
    assert np.array_equal(a, b) and np.array_equal(na, nb) and int(na.sum()) == 200
    # one point: merged as one point; registered as a result flagged not converged (warning)
    merged = merge([cloud, np.array([[0.0, 0.0, 9.0]])], [eye, eye], voxel_m=0.01, outlier_nb=0)
    assert np.any(np.all(np.isclose(merged[0], [0.0, 0.0, 9.0]), axis=1))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = register_pair(np.array([[0.0, 0.0, 1.0]]), cloud)
    assert any(issubclass(w.category, FusionWarning) for w in caught)
    assert not res.converged

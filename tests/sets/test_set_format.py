"""The measurement-set format (docs/measurement-format.md): round trip, defaults, laziness,
every refusal with the file and field in its one-line message, atomic writes."""

from __future__ import annotations

import gc
import io
import json
import os
import pickle
import tracemalloc
import weakref
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tofeval.camera import Intrinsics
from tofeval.errors import InputError
from tofeval.sets.format import (
    CAPTURE_COLUMNS,
    CONDITION_COLUMNS,
    FORMAT,
    CameraInfo,
    check_set,
    read_set,
    write_set,
)

H, W = 3, 4
FREQS = [100e6, 80e6]
SHAPE = (2, 4, H, W)

CAMERA = {
    "format": FORMAT, "width": W, "height": H, "fx": 5.0, "fy": 5.5, "cx": 1.5, "cy": 1.0,
    "frequencies_hz": FREQS, "illumination": "spots",
}
CSV = (
    "capture_id,file,scene,distance_m\n"
    "c1,frames/c1.npz,plane,0.5\n"
    "c2,frames/c2.npz,plane,1.0\n"
    "c3,frames/c3.npz,plane,1.5\n"
)


def _npz_bytes(compress: bool = True, **arrays) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    return buf.getvalue()


def _raw(seed: int = 0, dtype=np.int16) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.normal(500.0, 100.0, size=SHAPE).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=SHAPE, dtype=dtype, endpoint=True)


def make_set(root: Path, *, camera: dict | str | bytes | None = None, csv: str | bytes = CSV,
             frames: dict[str, object] | None = None, name: str = "set") -> Path:
    """Hand-write a set (no writer involved): camera dict or raw text, csv text, frame files."""
    path = root / name
    (path / "frames").mkdir(parents=True)
    cam = CAMERA if camera is None else camera
    text = cam if isinstance(cam, str | bytes) else json.dumps(cam)
    (path / "camera.json").write_bytes(text.encode() if isinstance(text, str) else text)
    (path / "captures.csv").write_bytes(csv.encode() if isinstance(csv, str) else csv)
    if frames is None:
        frames = {f"frames/c{i}.npz": _raw(i) for i in (1, 2, 3)}
    for rel, content in frames.items():
        target = path / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(content if isinstance(content, bytes) else _npz_bytes(raw=content))
    return path


def refusal(path_or_call, source: str, field: str | None, *fragments: str) -> InputError:
    """Assert an InputError whose one-line message starts with 'source: field: '."""
    with pytest.raises(InputError) as info:
        path_or_call() if callable(path_or_call) else read_set(path_or_call)
    text = str(info.value)
    assert "\n" not in text, text
    prefix = f"{source}: " if field is None else f"{source}: {field}: "
    assert text.startswith(prefix), text
    assert info.value.source == source and info.value.field == field, text
    for fragment in fragments:
        assert fragment in text, text
    return info.value


def _camera(**kw) -> CameraInfo:
    base = dict(width=W, height=H, fx=5.0, fy=5.5, cx=1.5, cy=1.0, frequencies_hz=FREQS,
                illumination="flood")
    base.update(kw)
    return CameraInfo(**base)


# ------------------------------------------------------------------------------------------
# round trip
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.int16, np.float32])
def test_round_trip_frames_captures_camera_and_extras(tmp_path, dtype):
    camera = _camera(distortion=(-0.158, 0.061, 0.0016, -0.0002, 0.099),
                     emitter_offset_m=(0.02, 0.0, -0.001), full_scale_dn=4095.0,
                     extra={"serial": "TOF-0042", "lens": {"f_mm": 2.2, "tags": ["a", 1]}})
    frames = [_raw(i, dtype) for i in range(4)]
    if dtype == np.int16:  # the extreme DN values survive
        frames[0].flat[:2] = [-32768, 32767]
    else:  # subnormal, negative zero and the largest float32 survive bit for bit
        frames[0].flat[:3] = [np.float32(1e-45), -0.0, np.finfo(np.float32).max]
    captures = pd.DataFrame({
        "capture_id": ["a0", "a1", "a2", "a3"],
        "scene": ["plane"] * 4,
        "distance_m": [0.2, 0.2, 1.0 / 3.0, 4.1],
        "temperature_c": [25.5, 25.5, 40.0, -10.0],
        "frame": [0, 1, 0, 0],
        "material": ["white paper", "white paper", "", "black, felt \"matte\""],
        "operator": ["ann", "", "cr\ronly\nlf", "çà"],  # an unknown column
    })
    ms = write_set(tmp_path / "s", camera, captures, iter(frames))

    back = read_set(tmp_path / "s")
    assert back.camera == camera
    assert back.camera.extra == {"serial": "TOF-0042", "lens": {"f_mm": 2.2, "tags": ["a", 1]}}
    assert list(back.captures.columns) == [*CAPTURE_COLUMNS, "operator"]
    pd.testing.assert_frame_equal(back.captures, ms.captures)
    for column in captures.columns:
        assert back.captures[column].tolist() == captures[column].tolist(), column
    assert back.captures["file"].tolist() == [f"frames/a{i}.npz" for i in range(4)]
    for i, original in enumerate(frames):
        as_float = back.frame(i)
        assert as_float.dtype == np.float64 and as_float.shape == SHAPE
        np.testing.assert_array_equal(as_float, original.astype(np.float64))
        stored = back.frame(f"a{i}", as_stored=True)
        assert stored.dtype == np.dtype(dtype) and back.raw_dtype(i) == np.dtype(dtype)
        assert stored.tobytes() == original.tobytes()  # bit-identical
    # camera.json names its format; the documented keys precede the unknown ones
    text = json.loads((tmp_path / "s" / "camera.json").read_text())
    assert list(text)[:2] == ["format", "width"] and text["format"] == FORMAT
    assert list(text)[-2:] == ["serial", "lens"]

    # a rewrite of what was read preserves everything, unknown keys and columns included
    again = write_set(tmp_path / "t", back.camera, back.captures,
                      lambda i: back.frame(i, as_stored=True))
    assert again.camera == camera
    pd.testing.assert_frame_equal(again.captures, back.captures)
    assert (tmp_path / "t" / "captures.csv").read_bytes() == (
        tmp_path / "s" / "captures.csv").read_bytes()


def test_float_cells_round_trip_bit_exactly(tmp_path):
    hard = [0.1 + 0.2, 1.0 / 3.0, 5e-324, 1.7976931348623157e308, -0.0, 2.0**-1074 * 3,
            123456789.12345679, -1e-300, 2.0**53 + 2]
    n = len(hard)
    captures = pd.DataFrame({
        "capture_id": [f"x{i}" for i in range(n)], "scene": "plane",
        "distance_m": [abs(v) or 1.0 for v in hard], "delay_ns": hard, "tilt_x_deg": hard,
        # a module's temperature: the same kind of hard floats within absolute zero .. 200 degC
        "temperature_c": np.array([0.1 + 0.2, 1.0 / 3.0, 5e-324, 199.99999999999997, -0.0,
                                   2.0**-1074 * 3, 123.45678912345679, -1e-300, -273.15]),
    })
    ms = write_set(tmp_path / "s", _camera(), captures, (np.zeros(SHAPE, np.uint16) for _ in hard))
    for column in ("distance_m", "delay_ns", "tilt_x_deg", "temperature_c"):
        got = ms.captures[column].to_numpy()
        want = captures[column].to_numpy(dtype=np.float64)
        assert got.view(np.int64).tolist() == want.view(np.int64).tolist(), column
    # the camera's floats round-trip too (json uses repr)
    cam = _camera(fx=0.1 + 0.2, cy=-0.0, full_scale_dn=2.0**-1074 * 7)
    ms = write_set(tmp_path / "c", cam, [{"capture_id": "c", "scene": "plane", "distance_m": 1}],
                   [np.zeros(SHAPE)])
    assert ms.camera == cam and np.signbit(ms.camera.cy)


def test_doc_example_camera_json_reads_as_documented(tmp_path):
    doc = """{
      "format": "tofeval.measurements/1",
      "width": 320, "height": 240,
      "fx": 228.7, "fy": 228.8, "cx": 164.5, "cy": 117.2,
      "distortion": [-0.158, 0.061, 0.0016, -0.0002, 0.099],
      "frequencies_hz": [100000000.0, 80000000.0],
      "illumination": "spots",
      "emitter_offset_m": [0.02, 0.0, 0.0],
      "full_scale_dn": 4095
    }"""
    path = make_set(tmp_path, camera=doc, csv="capture_id,file,scene,distance_m\n",
                    frames={})
    with pytest.raises(InputError, match="no rows"):  # the camera part passed
        read_set(path)
    (path / "captures.csv").write_text("capture_id,file,scene,distance_m\nc,frames/c.npz,plane,1\n")
    (path / "frames" / "c.npz").write_bytes(_npz_bytes(raw=np.zeros((2, 4, 240, 320), np.int16)))
    cam = read_set(path).camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (
        320, 240, 228.7, 228.8, 164.5, 117.2)
    assert cam.distortion == (-0.158, 0.061, 0.0016, -0.0002, 0.099)
    assert cam.frequencies_hz == (1e8, 8e7) and cam.illumination == "spots"
    assert cam.emitter_offset_m == (0.02, 0.0, 0.0) and cam.full_scale_dn == 4095.0
    assert cam.extra == {} and cam.frame_shape == (2, 4, 240, 320)
    k = cam.intrinsics()
    assert isinstance(k, Intrinsics)
    np.testing.assert_array_equal(k.matrix, [[228.7, 0, 164.5], [0, 228.8, 117.2], [0, 0, 1]])
    assert k.distortion == cam.distortion and k.shape == (240, 320)


def test_defaults_are_filled_and_dtypes_documented(tmp_path):
    camera = {k: v for k, v in CAMERA.items()}
    camera["vendor_gain"] = 1.5  # unknown key: kept, ignored
    csv = ("capture_id,file,scene,distance_m,operator, tilt_x_deg \n"
           "c1,frames/c1.npz,plane,0.5,ann,\n"
           "c2,frames/c2.npz,plane,1.0,,3.5\n"
           "c3,frames/c3.npz,plane,1.5,42,\n")
    ms = read_set(make_set(tmp_path, camera=camera, csv=csv))
    cam = ms.camera
    assert cam.distortion == (0.0,) * 5 and cam.emitter_offset_m == (0.0,) * 3
    assert cam.full_scale_dn is None and cam.extra == {"vendor_gain": 1.5}
    c = ms.captures
    assert len(ms) == 3 and list(c.index) == [0, 1, 2]
    assert c["tilt_x_deg"].tolist() == [0.0, 3.5, 0.0]
    expected = {"tilt_y_deg": 0.0, "temperature_c": 25.0, "integration_time_us": 1000.0,
                "reflectivity": 0.8, "ambient_w_m2": 0.0, "delay_ns": 0.0, "frame": 0,
                "material": ""}
    for column, value in expected.items():
        assert c[column].tolist() == [value] * 3, column
    for column in ("distance_m", "tilt_x_deg", "tilt_y_deg", "temperature_c",
                   "integration_time_us", "reflectivity", "ambient_w_m2", "delay_ns"):
        assert c[column].dtype == np.float64, column
    assert c["frame"].dtype == np.int64
    for column in ("capture_id", "file", "scene", "material", "operator"):
        assert pd.api.types.is_string_dtype(c[column]), column
    assert c["operator"].tolist() == ["ann", "", "42"]  # unknown columns kept verbatim
    assert ms.condition_columns == CONDITION_COLUMNS
    assert ms.scene_path(0) is None


def test_mesh_scene_and_repeat_groups(tmp_path):
    ply = b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n"
    csv = ("capture_id,file,scene,distance_m,frame,material,reflectivity\n"
           "a,frames/c1.npz,plane,1.0,0,paper,0.8\n"
           "b,frames/c2.npz,plane,1.0,1,paper,0.8\n"
           "c,frames/c3.npz,plane,2.0,0,paper,0.8\n"
           "d,frames/c1.npz,plane,1.0,0,felt,0.8\n"
           "e,frames/c2.npz,plane,1.0,2.0,paper,0.8\n"
           "f,frames/c3.npz,scenes/room.ply,,0,paper,0.8\n"
           "g,frames/c1.npz,scenes/room.ply,,1,paper,0.8\n"
           "h,frames/c2.npz,scenes/room.ply,,1,paper,0.05\n")
    path = make_set(tmp_path, csv=csv)
    (path / "scenes").mkdir()
    (path / "scenes" / "room.ply").write_bytes(ply)
    ms = read_set(path)
    assert ms.scene_path("f") == path / "scenes" / "room.ply" and ms.scene_path(0) is None
    assert np.isnan(ms.captures["distance_m"][5])
    assert ms.captures["frame"].tolist() == [0, 1, 0, 0, 2, 0, 1, 1]
    groups = ms.repeat_groups()
    assert groups.tolist() == [0, 0, 1, 2, 0, 3, 3, 4]
    assert groups.index.equals(ms.captures.index)
    assert ms.varying_conditions() == ["distance_m", "reflectivity", "material"]
    # a plane at one distance with everything else default varies in nothing
    assert read_set(make_set(tmp_path, csv=CSV.replace("0.5", "1.0").replace("1.5", "1.0"),
                             name="flat")).varying_conditions() == []


def test_frames_in_fortran_order_big_endian_and_with_extras(tmp_path):
    raw = _raw(7, np.float64)
    depth = np.full((H, W), np.nan)
    depth[1, 2] = 1.25  # camera-reported depth may hold NaN (invalid pixels)
    frames = {
        "frames/c1.npz": _npz_bytes(raw=np.asfortranarray(raw)),
        "frames/c2.npz": _npz_bytes(compress=False, raw=raw.astype(">f8"), depth_m=depth,
                                    amplitude=np.ones((2, H, W), np.float32), notes=np.arange(3)),
        "frames/c3.npz": _npz_bytes(raw=raw.astype(np.uint16)),
    }
    ms = read_set(make_set(tmp_path, frames=frames))
    np.testing.assert_array_equal(ms.frame(0), raw)
    np.testing.assert_array_equal(ms.frame(1), raw)
    assert ms.frame(1, as_stored=True).dtype == np.dtype("<f8")  # native byte order
    np.testing.assert_array_equal(ms.frame(2), raw.astype(np.uint16))
    assert ms.frame_extras(0) == {}
    extras = ms.frame_extras("c2")
    assert sorted(extras) == ["amplitude", "depth_m"]
    np.testing.assert_array_equal(extras["depth_m"], depth)
    assert extras["amplitude"].dtype == np.float64 and extras["amplitude"].shape == (2, H, W)
    rows = [row["capture_id"] for row, _ in ms.iter_frames()]
    assert rows == ["c1", "c2", "c3"]


# ------------------------------------------------------------------------------------------
# laziness
# ------------------------------------------------------------------------------------------

def test_iter_frames_reads_one_frame_at_a_time(tmp_path):
    n, h, w = 30, 64, 64
    cam = _camera(width=w, height=h)
    frame_bytes = 2 * 4 * h * w * 8
    rng = np.random.default_rng(3)
    write_set(tmp_path / "big", cam,
              [{"capture_id": f"f{i:03d}", "scene": "plane", "distance_m": 1.0} for i in range(n)],
              lambda i: rng.normal(size=(2, 4, h, w)), compress=False)
    ms = read_set(tmp_path / "big")
    # a frame damaged after opening only fails when the iteration reaches it
    (tmp_path / "big" / "frames" / "f005.npz").write_bytes(b"not a zip")
    frames = ms.iter_frames()
    assert next(frames)[1].shape == (2, 4, h, w)

    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        total = 0.0
        for _ in range(4):
            row, raw = next(frames)
            total += float(raw[0, 0, 0, 0])
            del raw
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert row["capture_id"] == "f004"
    assert np.isfinite(total)
    # Reading a frame holds its bytes, the array, and at most one conversion: < 4 frames,
    # whereas holding the frames read so far would need 5 and the whole set 30.
    assert peak < 4 * frame_bytes, (peak, frame_bytes)
    refusal(lambda: next(frames), f"{tmp_path / 'big'}/frames/f005.npz", "raw", "not a readable")


def test_writer_consumes_frames_one_at_a_time(tmp_path):
    alive_at_next: list[bool] = []
    refs: list[weakref.ref] = []

    def frames():
        for i in range(12):
            gc.collect()
            alive_at_next.append(bool(refs) and refs[-1]() is not None)
            raw = np.full(SHAPE, float(i))
            refs.append(weakref.ref(raw))
            yield raw
            del raw

    caps = [{"capture_id": f"g{i}", "scene": "plane", "distance_m": 1.0} for i in range(12)]
    ms = write_set(tmp_path / "s", _camera(), caps, frames())
    assert alive_at_next == [False] * 12  # the writer kept no frame when it asked for the next
    assert [ms.frame(i)[0, 0, 0, 0] for i in range(12)] == [float(i) for i in range(12)]


# ------------------------------------------------------------------------------------------
# refusals: missing files, keys, columns
# ------------------------------------------------------------------------------------------

def test_refuses_missing_folder_and_files(tmp_path):
    refusal(tmp_path / "nowhere", str(tmp_path / "nowhere"), None, "does not exist")
    (tmp_path / "afile").write_text("x")
    refusal(tmp_path / "afile", str(tmp_path / "afile"), None, "not a folder")
    path = make_set(tmp_path)
    (path / "camera.json").unlink()
    refusal(path, f"{path}/camera.json", None, "missing required file")
    path = make_set(tmp_path, name="b")
    (path / "captures.csv").unlink()
    refusal(path, f"{path}/captures.csv", None, "missing required file")
    path = make_set(tmp_path, name="c")
    (path / "frames" / "c2.npz").unlink()
    refusal(path, f"{path}/captures.csv", "file", "row 2 (capture_id 'c2')", "'frames/c2.npz'",
            "does not exist")


@pytest.mark.parametrize("key", ["format", "width", "height", "fx", "fy", "cx", "cy",
                                 "frequencies_hz", "illumination"])
def test_refuses_missing_camera_key(tmp_path, key):
    camera = {k: v for k, v in CAMERA.items() if k != key}
    path = make_set(tmp_path, camera=camera)
    refusal(path, f"{path}/camera.json", key, "missing required key")


@pytest.mark.parametrize(("key", "value", "fragment"), [
    ("format", "tofeval.measurements/2", "this reader knows only 'tofeval.measurements/1'"),
    ("format", "", "is ''"),
    ("format", 1, "is 1"),
    ("width", "abc", "is 'abc'; must be an integer"),
    ("width", 0, "must be positive"),
    ("width", 2.5, "must be an integer"),
    ("width", True, "must be an integer"),
    ("height", -3, "must be positive"),
    ("height", None, "must be an integer"),
    ("fx", "228.7", "must be a number"),
    ("fx", -1.0, "must be positive"),
    ("fy", 0, "must be positive"),
    ("cx", [1.0], "must be a number"),
    ("cy", 1e400, "must be finite"),
    ("distortion", [0.1, 0.2], "has 2 values; must have 4 or 5 or 8 or 12 or 14"),
    ("distortion", "none", "must be a list of numbers"),
    ("frequencies_hz", [], "is empty"),
    ("frequencies_hz", 1e8, "must be a list of numbers"),
    ("frequencies_hz", [1e8, -8e7], "must be positive"),
    ("frequencies_hz", [1e8, 0], "must be positive"),
    ("frequencies_hz", ["1e8"], "must be a number"),
    ("illumination", "laser", "is 'laser'; must be 'spots' or 'flood'"),
    ("illumination", "Spots", "must be 'spots' or 'flood'"),
    ("emitter_offset_m", [0.02, 0.0], "has 2 values; must have 3"),
    ("emitter_offset_m", {"x": 1}, "must be a list of numbers"),
    ("full_scale_dn", "4095", "must be a number"),
    ("full_scale_dn", -1, "must be positive"),
])
def test_refuses_bad_camera_values(tmp_path, key, value, fragment):
    camera = dict(CAMERA)
    camera[key] = value
    path = make_set(tmp_path, camera=camera)
    field = key
    if key in ("frequencies_hz", "emitter_offset_m") and fragment.startswith("must be") and \
            isinstance(value, list):
        field = f"{key}[{next(i for i, v in enumerate(value) if not _ok(v))}]"
    refusal(path, f"{path}/camera.json", field, fragment)


def _ok(v) -> bool:
    return isinstance(v, float | int) and v > 0


def test_refuses_non_finite_camera_json_constants(tmp_path):
    text = json.dumps(CAMERA).replace('"fx": 5.0', '"fx": NaN')
    path = make_set(tmp_path, camera=text)
    refusal(path, f"{path}/camera.json", "fx", "must be finite")


@pytest.mark.parametrize(("content", "fragment"), [
    ('{"format": "tofeval.measurements/1", "width": 4,', "malformed JSON"),
    ("", "malformed JSON"),
    ("[1, 2, 3]", "is a JSON list; must be a JSON object"),
    ('"just text"', "must be a JSON object"),
    (b"\xff\xfe{}", "cannot be read as UTF-8"),
    ("[" * 100000 + "]" * 100000, "malformed JSON"),
])
def test_refuses_malformed_camera_json(tmp_path, content, fragment):
    path = make_set(tmp_path, camera=content)
    refusal(path, f"{path}/camera.json", None, fragment)


def test_refuses_repeated_camera_key_but_keeps_unknown_ones(tmp_path):
    text = json.dumps(CAMERA)[:-1] + ', "width": 8}'
    path = make_set(tmp_path, camera=text)
    refusal(path, f"{path}/camera.json", "width", "more than once")
    # a UTF-8 BOM is fine, as are unknown keys of any JSON type
    text = "\ufeff" + json.dumps({**CAMERA, "notes": None, "tags": [1, {"a": 2}]})
    ms = read_set(make_set(tmp_path, camera=text.encode("utf-8"), name="bom"))
    assert ms.camera.extra == {"notes": None, "tags": [1, {"a": 2}]}


@pytest.mark.parametrize("column", ["capture_id", "file", "scene", "distance_m"])
def test_refuses_missing_required_column(tmp_path, column):
    header, *rows = [line.split(",") for line in CSV.strip().split("\n")]
    keep = [i for i, name in enumerate(header) if name != column]
    csv = "\n".join(",".join(r[i] for i in keep) for r in [header, *rows]) + "\n"
    path = make_set(tmp_path, csv=csv)
    fragment = "missing column; required because row 1" if column == "distance_m" else \
        "missing required column"
    refusal(path, f"{path}/captures.csv", column, fragment)


@pytest.mark.parametrize(("cell", "fragment"), [
    ("", "is empty; required for a plane scene"),
    ("-1.0", "is -1.0; must be positive for a plane"),
    ("0", "is 0.0; must be positive for a plane"),
    ("nan", "is nan; must be finite"),
    ("inf", "is inf; must be finite"),
    ("1e999", "must be finite"),
    ("abc", "is 'abc'; not a number"),
])
def test_refuses_bad_plane_distance(tmp_path, cell, fragment):
    path = make_set(tmp_path, csv=CSV.replace("plane,1.5", f"plane,{cell}"))
    refusal(path, f"{path}/captures.csv", "distance_m", "row 3 (capture_id 'c3')", fragment)


def test_doc_example_message_exactly(tmp_path):
    path = make_set(tmp_path, csv=CSV.replace("plane,1.5", "plane,-1.0"))
    with pytest.raises(InputError) as info:
        read_set(path)
    assert str(info.value) == (
        f"{path}/captures.csv: distance_m: row 3 (capture_id 'c3') is -1.0; "
        "must be positive for a plane")


@pytest.mark.parametrize(("column", "cell", "fragment"), [
    ("temperature_c", "warm", "is 'warm'; not a number"),
    ("temperature_c", "nan", "must be finite"),
    ("temperature_c", "-300", "below absolute zero (-273.15 degC)"),
    ("temperature_c", "298.15", "kelvin given for degC?"),
    ("tilt_x_deg", "inf", "must be finite"),
    ("integration_time_us", "0", "must be positive"),
    ("reflectivity", "-0.1", "must not be negative"),
    ("ambient_w_m2", "-5", "must not be negative"),
    ("delay_ns", "1 ns", "not a number"),
    ("frame", "1.5", "must be an integer repeat index"),
    ("frame", "-1", "must be in [0, "),
    ("frame", "first", "must be an integer"),
])
def test_refuses_bad_condition_cells(tmp_path, column, cell, fragment):
    lines = CSV.strip().split("\n")
    lines[0] += f",{column}"
    lines[1:] = [lines[1] + ",", lines[2] + f",{cell}", lines[3] + ","]
    path = make_set(tmp_path, csv="\n".join(lines) + "\n")
    refusal(path, f"{path}/captures.csv", column, "row 2 (capture_id 'c2')", fragment)


@pytest.mark.parametrize(("csv", "field", "fragments"), [
    (CSV.replace("c3,", "c1,"), "capture_id", ("row 3 (capture_id 'c1') repeats the id of row 1",)),
    (CSV.replace("c2,", ","), "capture_id", ("row 2 is empty",)),
    (CSV.replace("frames/c2.npz", "../c2.npz"), "file", ("row 2", "'..' would leave")),
    (CSV.replace("frames/c2.npz", "frames/../../c2.npz"), "file", ("'..' would leave",)),
    (CSV.replace("frames/c2.npz", "/etc/passwd"), "file", ("absolute path is not allowed",)),
    (CSV.replace("frames/c2.npz", "C:\\frames\\c2.npz"), "file", ("absolute path",)),
    (CSV.replace("frames/c2.npz", ""), "file", ("row 2 (capture_id 'c2') is empty",)),
    (CSV.replace("c2,frames/c2.npz,plane", "c2,frames/c2.npz,scenes/none.ply"), "scene",
     ("row 2 (capture_id 'c2') names 'scenes/none.ply'", "does not exist")),
    (CSV.replace("c2,frames/c2.npz,plane", "c2,frames/c2.npz,../room.ply"), "scene",
     ("'..' would leave",)),
    (CSV.replace("c2,frames/c2.npz,plane", "c2,frames/c2.npz,/tmp/room.ply"), "scene",
     ("absolute path",)),
    (CSV.replace("c2,frames/c2.npz,plane", "c2,frames/c2.npz,"), "scene", ("is empty",)),
    (CSV.replace("c2,frames/c2.npz,plane,1.0", "c2,frames/c2.npz,plane,1.0,extra"), None,
     ("row 2 has 5 fields; the header has 4",)),
    (CSV.replace("c2,frames/c2.npz,plane,1.0", "c2,frames/c2.npz"), None, ("row 2 has 2 fields",)),
    ("capture_id,file,scene,distance_m\n", None, ("has no rows",)),
    ("", None, ("is empty",)),
    ("\n\n", None, ("is empty",)),
    (CSV.replace("distance_m", "scene"), "scene", ("more than once",)),
    (CSV.replace("c2,", '"c2,'), None, ("malformed CSV",)),
    (b"capture_id,file,scene,distance_m\nc1,frames/c1.npz,plane,0.5\n\xff\n", None,
     ("cannot be read as UTF-8",)),
])
def test_refuses_bad_captures_csv(tmp_path, csv, field, fragments):
    path = make_set(tmp_path, csv=csv)
    refusal(path, f"{path}/captures.csv", field, *fragments)


# ------------------------------------------------------------------------------------------
# refusals: frame contents (at read time)
# ------------------------------------------------------------------------------------------

def _good_npz() -> bytes:
    return _npz_bytes(compress=False, raw=_raw(2))


def _flipped(data: bytes, offset_from_end: int) -> bytes:
    b = bytearray(data)
    b[len(b) // 2 - offset_from_end] ^= 0x04
    return bytes(b)


class _Obj:
    pass


@pytest.mark.parametrize(("content", "field", "fragment"), [
    (np.zeros((1, 4, H, W)), "raw", "shape (1, 4, 3, 4) is not (n_freq, 4, height, width) = "
                                    "(2, 4, 3, 4)"),
    (np.zeros((2, 4, W, H)), "raw", "shape (2, 4, 4, 3)"),
    (np.zeros((2, 3, H, W)), "raw", "shape (2, 3, 3, 4)"),
    (np.zeros((4, H, W)), "raw", "shape (4, 3, 4)"),
    (np.float64(1.0), "raw", "shape ()"),
    (np.where(np.arange(96).reshape(SHAPE) == 50, np.nan, 1.0), "raw",
     "1 non-finite sample(s), first at [1, 0, 0, 2]: nan"),
    (np.full(SHAPE, np.inf, np.float32), "raw", "96 non-finite sample(s)"),
    (np.full(SHAPE, -np.inf), "raw", "-inf"),
    (np.zeros(SHAPE, complex), "raw", "dtype 'complex128'; must be integer or float"),
    (np.zeros(SHAPE, bool), "raw", "dtype 'bool'"),
    (np.full(SHAPE, "1"), "raw", "dtype '<U1'"),
    (np.zeros(SHAPE, [("a", "f4")]), "raw", "must be integer or float"),
    (np.array([_Obj()] * 96, dtype=object).reshape(SHAPE), "raw", "dtype 'object'"),
    (b"PK\x03\x04 truncated", "raw", "not a readable .npz"),
    (b"", "raw", "not a readable .npz"),
    (b"hello, I am a text file\n", "raw", "not a readable .npz"),
    (pickle.dumps(np.zeros(SHAPE)), "raw", "not a readable .npz"),
    (_npz_bytes(depth_m=np.zeros((H, W))), "raw", "missing required array; the archive holds "
                                                  "['depth_m']"),
    (_good_npz()[:-40], "raw", "not a readable .npz"),
    (_good_npz()[: len(_good_npz()) // 2], "raw", "not a readable .npz"),
    (_flipped(_good_npz(), 0), "raw", "Bad CRC-32"),
    (_npz_bytes(raw=_raw(2))[:60] + _npz_bytes(raw=_raw(2))[80:], "raw", "not a readable"),
])
def test_refuses_bad_frame_contents_when_read(tmp_path, content, field, fragment):
    frames = {"frames/c1.npz": _raw(1), "frames/c2.npz": content, "frames/c3.npz": _raw(3)}
    if isinstance(content, np.ndarray) and content.dtype == object:
        frames["frames/c2.npz"] = _npz_bytes(raw=content)  # savez pickles object arrays
    path = make_set(tmp_path, frames=frames)
    ms = read_set(path)  # cheap checks pass: the file exists
    np.testing.assert_array_equal(ms.frame(0), _raw(1))
    refusal(lambda: ms.frame("c2"), f"{path}/frames/c2.npz", field, fragment)
    refusal(lambda: check_set(path), f"{path}/frames/c2.npz", field, fragment)
    np.testing.assert_array_equal(ms.frame(2), _raw(3))  # one bad frame spoils no other


def _zip_with_npy(header: dict, data: bytes) -> bytes:
    """An .npz whose raw.npy has the given header and data (valid zip, valid CRC)."""
    npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(npy, header)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as archive:
        archive.writestr("raw.npy", npy.getvalue() + data)
    return buf.getvalue()


@pytest.mark.parametrize(("header", "data", "fragment"), [
    # a header announcing 768 GB: refused from the header, nothing allocated
    ({"descr": "<f8", "fortran_order": False, "shape": (2, 4, 3_000_000, 4_000_000)}, b"\0" * 64,
     "shape (2, 4, 3000000, 4000000) is not (n_freq, 4, height, width) = (2, 4, 3, 4)"),
    ({"descr": "<f8", "fortran_order": False, "shape": SHAPE}, b"\0" * 100,
     "holds 100 data bytes; shape (2, 4, 3, 4) of float64 needs 768"),
    ({"descr": "<i2", "fortran_order": False, "shape": SHAPE}, b"\0" * 300,
     "holds 300 data bytes"),
    ({"descr": "|O", "fortran_order": False, "shape": SHAPE}, b"\0" * 96, "dtype 'object'"),
])
def test_npy_header_is_checked_before_the_data_is_read(tmp_path, header, data, fragment):
    frames = {"frames/c1.npz": _raw(1), "frames/c2.npz": _zip_with_npy(header, data),
              "frames/c3.npz": _raw(3)}
    path = make_set(tmp_path, frames=frames)
    refusal(lambda: read_set(path).frame(1), f"{path}/frames/c2.npz", "raw", fragment)


def test_flipped_header_byte_is_caught_by_the_zip_crc(tmp_path):
    good = _good_npz()
    lied = good.replace(b"(2, 4, 3, 4)", b"(2, 4, 3, 9)")
    assert lied != good
    path = make_set(tmp_path, frames={"frames/c1.npz": _raw(1), "frames/c2.npz": lied,
                                      "frames/c3.npz": _raw(3)})
    refusal(lambda: read_set(path).frame(1), f"{path}/frames/c2.npz", "raw", "Bad CRC-32")


def test_frame_deleted_after_opening_and_bad_keys(tmp_path):
    path = make_set(tmp_path)
    ms = read_set(path)
    (path / "frames" / "c3.npz").unlink()
    refusal(lambda: ms.frame(2), f"{path}/frames/c3.npz", None, "does not exist")
    refusal(lambda: ms.frame(3), str(path), "index", "is 3; the set has 3 captures (0..2)")
    refusal(lambda: ms.frame(-1), str(path), "index", "is -1")
    refusal(lambda: ms.frame("c9"), str(path), "capture_id", "no capture 'c9'")
    refusal(lambda: ms.frame(1.0), str(path), "index", "must be an int or a capture_id")
    refusal(lambda: ms.frame(True), str(path), "index")
    assert ms.frame(np.int64(1)).shape == SHAPE


def test_extras_of_wrong_shape_or_dtype_are_refused(tmp_path):
    frames = {"frames/c1.npz": _npz_bytes(raw=_raw(1), depth_m=np.zeros((W, H))),
              "frames/c2.npz": _npz_bytes(raw=_raw(1), amplitude=np.zeros((H, W), complex)),
              "frames/c3.npz": _raw(3)}
    path = make_set(tmp_path, frames=frames)
    ms = read_set(path)
    refusal(lambda: ms.frame_extras(0), f"{path}/frames/c1.npz", "depth_m",
            "shape (4, 3) is not (height, width) or (n_freq, height, width) = (3, 4) or (2, 3, 4)")
    refusal(lambda: ms.frame_extras(1), f"{path}/frames/c2.npz", "amplitude", "complex128")
    refusal(lambda: check_set(path), f"{path}/frames/c1.npz", "depth_m")
    assert check_set(path, validate_frames=False).frame(0).shape == SHAPE


def test_check_set_reports_the_first_bad_frame(tmp_path):
    frames = {"frames/c1.npz": _raw(1), "frames/c2.npz": np.full(SHAPE, np.nan),
              "frames/c3.npz": b"junk"}
    path = make_set(tmp_path, frames=frames)
    refusal(lambda: check_set(path), f"{path}/frames/c2.npz", "raw", "96 non-finite")
    good = make_set(tmp_path, name="good")
    assert len(check_set(good)) == 3


# ------------------------------------------------------------------------------------------
# CameraInfo
# ------------------------------------------------------------------------------------------

def test_camera_info_validates_and_normalises():
    cam = _camera(frequencies_hz=[np.float32(1e8)], width=np.int64(4), distortion=[0, 0, 0, 0])
    assert cam.frequencies_hz == (1e8,) and type(cam.width) is int
    assert cam.distortion == (0.0, 0.0, 0.0, 0.0) and cam.n_freq == 1
    assert hash(cam) == hash(_camera(frequencies_hz=(1e8,), distortion=(0.0,) * 4,
                                     extra={"x": 1}))
    refusal(lambda: _camera(illumination="laser"), "CameraInfo", "illumination")
    refusal(lambda: _camera(extra={"width": 3}), "CameraInfo", "extra", "documented key")
    refusal(lambda: _camera(extra={"f": object()}), "CameraInfo", "extra", "JSON-serialisable")
    refusal(lambda: _camera(extra={1: 2}), "CameraInfo", "extra", "non-string key")
    refusal(lambda: _camera(fx=float("nan")), "CameraInfo", "fx", "finite")
    extra = {"nested": [1, 2]}
    cam = _camera(extra=extra)
    extra["nested"].append(3)
    assert cam.extra == {"nested": [1, 2]}  # a deep copy


# ------------------------------------------------------------------------------------------
# writer: refusals, atomicity, overwrite, names, scenes
# ------------------------------------------------------------------------------------------

CAPS3 = [{"capture_id": f"c{i}", "scene": "plane", "distance_m": 1.0 + i} for i in range(3)]


def test_write_refuses_existing_path_without_overwrite(tmp_path):
    path = tmp_path / "s"
    write_set(path, _camera(), CAPS3, [_raw(i) for i in range(3)])
    before = (path / "frames" / "c0.npz").read_bytes()
    refusal(lambda: write_set(path, _camera(), CAPS3, [_raw(9)] * 3), str(path), None,
            "already exists; pass overwrite=True")
    assert (path / "frames" / "c0.npz").read_bytes() == before
    ms = write_set(path, _camera(illumination="spots"), CAPS3[:2], [_raw(9)] * 2, overwrite=True)
    assert ms.camera.illumination == "spots" and len(ms) == 2
    assert not (path / "frames" / "c2.npz").exists()  # the old set is gone, not merged
    np.testing.assert_array_equal(read_set(path).frame(1), _raw(9))
    assert sorted(os.listdir(tmp_path)) == ["s"]
    # never replace something that is not a measurement set
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "thesis.tex").write_text("precious")
    refusal(lambda: write_set(tmp_path / "docs", _camera(), CAPS3, [_raw(1)] * 3,
                              overwrite=True),
            str(tmp_path / "docs"), None, "not a measurement set")
    (tmp_path / "file.txt").write_text("x")
    refusal(lambda: write_set(tmp_path / "file.txt", _camera(), CAPS3, [_raw(1)] * 3,
                              overwrite=True), str(tmp_path / "file.txt"), None, "not a folder")
    assert (tmp_path / "docs" / "thesis.tex").read_text() == "precious"


def test_write_is_atomic_when_the_frame_generator_fails(tmp_path):
    def frames():
        yield _raw(0)
        yield _raw(1)
        raise RuntimeError("camera unplugged")

    with pytest.raises(RuntimeError, match="camera unplugged"):
        write_set(tmp_path / "s", _camera(), CAPS3, frames())
    assert os.listdir(tmp_path) == []  # no set, no temporary folder

    write_set(tmp_path / "old", _camera(), CAPS3, [_raw(i) for i in range(3)])
    with pytest.raises(RuntimeError, match="camera unplugged"):
        write_set(tmp_path / "old", _camera(), CAPS3, frames(), overwrite=True)
    assert os.listdir(tmp_path) == ["old"]
    np.testing.assert_array_equal(check_set(tmp_path / "old").frame(2), _raw(2))

    # a bad frame in the middle: refused with its destination, nothing left behind
    bad = [_raw(0), np.zeros((2, 4, H, W + 1)), _raw(2)]
    refusal(lambda: write_set(tmp_path / "s", _camera(), CAPS3, bad),
            f"{tmp_path / 's'}/frames/c1.npz", "raw", "shape (2, 4, 3, 5)")
    nan = [_raw(0), _raw(1), np.full(SHAPE, np.nan)]
    refusal(lambda: write_set(tmp_path / "s", _camera(), CAPS3, nan),
            f"{tmp_path / 's'}/frames/c2.npz", "raw", "non-finite")
    refusal(lambda: write_set(tmp_path / "s", _camera(), CAPS3, [_raw(0)] * 2), "frames", None,
            "gave 2 frame(s) for 3 captures")
    refusal(lambda: write_set(tmp_path / "s", _camera(), CAPS3, [_raw(0)] * 4), "frames", None,
            "more frames than the 3 captures")
    refusal(lambda: write_set(tmp_path / "s", _camera(), CAPS3, 42), "frames", None)
    assert os.listdir(tmp_path) == ["old"]


def test_write_refuses_bad_captures_before_writing(tmp_path):
    s = tmp_path / "s"
    src = f"{s}/captures.csv"
    cases = [
        ([{"scene": "plane", "distance_m": 1.0}], "capture_id", "missing required column"),
        ([{"capture_id": "a", "distance_m": 1.0}], "scene", "is empty"),
        ([{"capture_id": "a", "scene": "plane"}], "distance_m", "is empty; required for a plane"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": -2.0}], "distance_m",
         "row 1 (capture_id 'a') is -2.0; must be positive for a plane"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": 1, "temperature_c": "hot"}],
         "temperature_c", "not a number"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": 1}] * 2, "capture_id", "repeats"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": 1, "file": "../a.npz"}], "file",
         "'..'"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": 1, "file": "captures.csv"}],
         "file", "already used by the set itself"),
        ([{"capture_id": "a", "scene": "plane", "distance_m": 1, "file": "f.npz"},
          {"capture_id": "b", "scene": "plane", "distance_m": 1, "file": "f.npz"}], "file",
         "already used by row 1"),
        ([{"capture_id": "a", "scene": "scenes/x.ply"}], "scene", "give its source file"),
    ]
    for captures, field, fragment in cases:
        refusal(lambda c=captures: write_set(s, _camera(), c, [_raw(0)] * len(c)), src, field,
                fragment)
    refusal(lambda: write_set(s, {"width": 4}, CAPS3, [_raw(0)] * 3), "camera", None,
            "must be a CameraInfo")
    assert os.listdir(tmp_path) == []


def test_write_sanitises_default_file_names(tmp_path):
    ids = ["a/b", "a_b", "../up", "CON", ".hidden", "été 2", "A_B", "x" * 300]
    caps = [{"capture_id": cid, "scene": "plane", "distance_m": 1.0} for cid in ids]
    ms = write_set(tmp_path / "s", _camera(), caps, lambda i: np.full(SHAPE, i, np.int32))
    files = ms.captures["file"].tolist()
    assert len({f.lower() for f in files}) == len(ids)
    assert all(f.startswith("frames/") and f.endswith(".npz") and ".." not in f for f in files)
    assert files[:4] == ["frames/a_b.npz", "frames/a_b-1.npz", "frames/_up.npz",
                         "frames/_CON.npz"]
    assert all(len(Path(f).name) <= 110 for f in files)
    assert ms.captures["capture_id"].tolist() == ids
    for i, cid in enumerate(ids):
        assert ms.frame(cid)[0, 0, 0, 0] == i
    assert sorted(os.listdir(tmp_path / "s")) == ["camera.json", "captures.csv", "frames"]


def test_write_with_scenes_and_named_files(tmp_path):
    mesh = tmp_path / "room.ply"
    mesh.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    caps = pd.DataFrame({
        "capture_id": ["p", "m"], "scene": ["plane", "scenes/room.ply"],
        "distance_m": [1.0, np.nan], "file": ["raw/p.npz", None],
    }, index=[10, 20])
    ms = write_set(tmp_path / "s", _camera(), caps, [_raw(0), _raw(1)], compress=False,
                   scenes={"scenes/room.ply": mesh})
    assert ms.captures["file"].tolist() == ["raw/p.npz", "frames/m.npz"]
    assert ms.scene_path("m").read_bytes() == mesh.read_bytes() and ms.scene_path("p") is None
    assert zipfile.ZipFile(tmp_path / "s" / "raw" / "p.npz").getinfo("raw.npy").compress_type \
        == zipfile.ZIP_STORED
    np.testing.assert_array_equal(ms.frame("m"), _raw(1))
    refusal(lambda: write_set(tmp_path / "t", _camera(), caps, [_raw(0), _raw(1)],
                              scenes={"scenes/room.ply": tmp_path / "nope.ply"}),
            "scenes", "scenes/room.ply", "does not exist")
    refusal(lambda: write_set(tmp_path / "t", _camera(), caps, [_raw(0), _raw(1)],
                              scenes={"../room.ply": mesh}), "scenes", "../room.ply", "'..'")

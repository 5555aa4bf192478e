"""Property-based fuzzing of the measurement-set reader (and writer).

Whatever is done to a valid set - camera.json values and keys, captures.csv cells and bytes,
.npz bytes, raw arrays of any shape and dtype - the only exception that ever comes out of reading
it is InputError, with a one-line message naming a file of the set. Valid sets, random ones
included, read back exactly as written.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tofeval.config import ABSOLUTE_ZERO_C, MAX_MODULE_TEMPERATURE_C
from tofeval.errors import InputError
from tofeval.sets.format import CAMERA_KEYS, CAPTURE_COLUMNS, CameraInfo, read_set, write_set

FUZZ = settings(max_examples=60, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])

H, W = 2, 3
CAMERA = CameraInfo(width=W, height=H, fx=4.0, fy=4.0, cx=1.0, cy=0.5,
                    frequencies_hz=(1e8, 8e7), illumination="spots", extra={"serial": "s1"})
ROWS = [
    {"capture_id": "a", "scene": "plane", "distance_m": 0.5, "operator": "ann"},
    {"capture_id": "b", "scene": "plane", "distance_m": 1.5, "frame": 1, "material": "felt"},
    {"capture_id": "c", "scene": "scenes/m.ply", "temperature_c": 40.0},
]
FRAMES = [np.arange(2 * 4 * H * W, dtype=np.int16).reshape(2, 4, H, W) * (k + 1)
          for k in range(3)]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("template")
    mesh = root / "m.ply"
    mesh.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    rows = [{**r, "file": f"frames/{r['capture_id']}.npz"} for r in ROWS]
    write_set(root / "set", CAMERA, rows, FRAMES, compress=False,
              scenes={"scenes/m.ply": mesh})
    return root / "set"


def _copy(template: Path, workdir: str) -> Path:
    return Path(shutil.copytree(template, Path(workdir) / "set"))


def read_everything(path: Path):
    """Open the set and read every frame and extra; return it, or None after an InputError."""
    try:
        ms = read_set(path)
        for i in range(len(ms)):
            raw = ms.frame(i)
            assert raw.dtype == np.float64 and raw.shape == ms.camera.frame_shape
            assert np.isfinite(raw).all()
            ms.frame_extras(i)
            ms.raw_dtype(i)
        ms.repeat_groups()
        ms.varying_conditions()
        return ms
    except InputError as exc:
        text = str(exc)
        assert "\n" not in text and "\r" not in text, text
        assert exc.source.startswith(str(path)), text
        return None


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                               max_size=4),
    max_leaves=10,
)
camera_keys = st.sampled_from(["format", *CAMERA_KEYS]) | st.text(max_size=10)


@FUZZ
@given(ops=st.lists(st.tuples(st.sampled_from(["set", "delete"]), camera_keys, json_values),
                    min_size=1, max_size=4))
def test_camera_json_key_and_value_mutations(template, ops):
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        data = json.loads((path / "camera.json").read_text())
        for op, key, value in ops:
            if op == "set":
                data[key] = value
            else:
                data.pop(key, None)
        (path / "camera.json").write_text(json.dumps(data))
        ms = read_everything(path)
        if ms is not None:  # whatever was accepted is what the file says
            assert ms.camera.width == data["width"]
            assert ms.camera.illumination == data["illumination"]
            unknown = {k: v for k, v in data.items() if k not in CAMERA_KEYS and k != "format"}
            assert json.dumps(ms.camera.extra) == json.dumps(unknown)


def _leaves(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _leaves(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _leaves(v)
    else:
        yield obj


@FUZZ
@given(extra=st.dictionaries(st.text(max_size=10).filter(
    lambda k: k not in CAMERA_KEYS and k != "format"), json_values.filter(
    lambda v: not any(isinstance(x, float) and math.isnan(x) for x in _leaves(v))), max_size=5))
def test_unknown_camera_keys_never_break_reading_and_survive_a_rewrite(template, extra):
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        data = json.loads((path / "camera.json").read_text())
        data.update(extra)
        (path / "camera.json").write_text(json.dumps(data))
        ms = read_everything(path)
        assert ms is not None
        assert ms.camera.extra == {"serial": "s1", **extra}
        again = write_set(Path(work) / "again", ms.camera, ms.captures,
                          lambda i: ms.frame(i, as_stored=True), scenes={
                              "scenes/m.ply": ms.scene_path(2)})
        assert again.camera == ms.camera


@FUZZ
@given(data=st.data())
def test_camera_json_byte_mutations(template, data):
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        raw = (path / "camera.json").read_bytes()
        how = data.draw(st.sampled_from(["truncate", "flip", "replace", "random"]))
        if how == "truncate":
            raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
        elif how == "flip":
            b = bytearray(raw)
            for _ in range(data.draw(st.integers(1, 3))):
                b[data.draw(st.integers(0, len(b) - 1))] ^= 1 << data.draw(st.integers(0, 7))
            raw = bytes(b)
        elif how == "replace":
            raw = raw.replace(b'"', data.draw(st.sampled_from([b"'", b"", b'""', b"\\"])), 1)
        else:
            raw = data.draw(st.binary(max_size=200))
        (path / "camera.json").write_bytes(raw)
        read_everything(path)


csv_text = st.text(max_size=12) | st.sampled_from(
    ["", "plane", "nan", "-1", "0", "1e400", "1.5", "frames/a.npz", "../x", "/abs", ",", '"',
     "\n", "\r", "scenes/m.ply", "2.0", "\ufeff", "\x00"])


def _cells(path: Path) -> list[list[str]]:
    return list(csv.reader(io.StringIO((path / "captures.csv").read_text(), newline="")))


def _write_cells(path: Path, cells: list[list[str]], *, quote: bool) -> None:
    out = io.StringIO()
    if quote:
        csv.writer(out, lineterminator="\r\n").writerows(cells)
    else:  # raw, unescaped: commas and quotes in a cell break the structure
        out.write("\n".join(",".join(row) for row in cells) + "\n")
    (path / "captures.csv").write_bytes(out.getvalue().encode("utf-8", "surrogatepass"))


@FUZZ
@given(data=st.data())
def test_captures_csv_cell_and_structure_mutations(template, data):
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        cells = _cells(path)
        for _ in range(data.draw(st.integers(1, 3))):
            how = data.draw(st.sampled_from(["cell", "cell", "cell", "drop_col", "add_col",
                                             "dup_row", "drop_rows", "short_row"]))
            if how == "cell":
                r = data.draw(st.integers(0, len(cells) - 1))
                if cells[r]:
                    c = data.draw(st.integers(0, len(cells[r]) - 1))
                    cells[r][c] = data.draw(csv_text)
            elif how == "drop_col":
                c = data.draw(st.integers(0, len(cells[0]) - 1))
                cells = [row[:c] + row[c + 1:] for row in cells]
            elif how == "add_col":
                cells = [[*row, data.draw(csv_text)] for row in cells]
            elif how == "dup_row" and len(cells) > 1:
                cells.append(list(cells[data.draw(st.integers(1, len(cells) - 1))]))
            elif how == "drop_rows":
                cells = cells[:1]
            elif how == "short_row" and len(cells) > 1:
                cells[-1] = cells[-1][:-1]
        _write_cells(path, cells, quote=data.draw(st.booleans()))
        read_everything(path)


@FUZZ
@given(column=st.sampled_from(["distance_m", "tilt_x_deg", "tilt_y_deg", "temperature_c",
                               "integration_time_us", "reflectivity", "ambient_w_m2",
                               "delay_ns"]),
       value=st.floats(min_value=0.0, exclude_min=True, allow_infinity=False))
def test_any_valid_float_cell_reads_back_exactly(template, column, value):
    assume(column != "temperature_c" or value <= MAX_MODULE_TEMPERATURE_C)  # a module's
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        cells = _cells(path)
        c = cells[0].index(column)
        cells[1][c] = repr(value)
        _write_cells(path, cells, quote=True)
        ms = read_everything(path)
        assert ms is not None
        assert ms.captures[column][0] == value


@FUZZ
@given(data=st.data())
def test_npz_byte_mutations(template, data):
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        target = path / "frames" / f"{data.draw(st.sampled_from('abc'))}.npz"
        raw = target.read_bytes()
        how = data.draw(st.sampled_from(["truncate", "flip", "overwrite", "append", "random"]))
        if how == "truncate":
            raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
        elif how == "flip":
            b = bytearray(raw)
            for _ in range(data.draw(st.integers(1, 4))):
                b[data.draw(st.integers(0, len(b) - 1))] ^= 1 << data.draw(st.integers(0, 7))
            raw = bytes(b)
        elif how == "overwrite":
            start = data.draw(st.integers(0, len(raw) - 1))
            junk = data.draw(st.binary(min_size=1, max_size=16))
            raw = raw[:start] + junk + raw[start + len(junk):]
        elif how == "append":
            raw = raw + data.draw(st.binary(min_size=1, max_size=64))
        else:
            raw = data.draw(st.binary(max_size=300))
        target.write_bytes(raw)
        ms = read_everything(path)
        if ms is not None:  # a mutation that was accepted changed nothing that is read
            for k in range(3):
                np.testing.assert_array_equal(ms.frame(k), FRAMES[k])


any_dtype = (
    hnp.integer_dtypes(endianness="?") | hnp.unsigned_integer_dtypes(endianness="?")
    | hnp.floating_dtypes(endianness="?") | hnp.complex_number_dtypes() | hnp.boolean_dtypes()
    | hnp.datetime64_dtypes() | hnp.timedelta64_dtypes() | hnp.byte_string_dtypes(max_len=3)
    | hnp.unicode_string_dtypes(max_len=3) | st.just(np.dtype("O"))
    | st.just(np.dtype([("a", "<f4"), ("b", "<i2")]))
)
shapes = st.just((2, 4, H, W)) | hnp.array_shapes(min_dims=0, max_dims=5, min_side=0, max_side=4)


@FUZZ
@given(data=st.data(), dtype=any_dtype, shape=shapes, compress=st.booleans(),
       fortran=st.booleans())
def test_raw_of_any_shape_and_dtype_is_read_iff_valid(template, data, dtype, shape, compress,
                                                      fortran):
    if dtype.kind == "O":
        arr = np.empty(shape, dtype=object)
        arr[...] = None
    else:
        arr = data.draw(hnp.arrays(dtype, shape))
    if fortran:
        arr = np.asfortranarray(arr)
    with tempfile.TemporaryDirectory() as work:
        path = _copy(template, work)
        buf = io.BytesIO()
        (np.savez_compressed if compress else np.savez)(buf, raw=arr)
        (path / "frames" / "b.npz").write_bytes(buf.getvalue())
        ms = read_everything(path)
        valid = (arr.shape == (2, 4, H, W) and arr.dtype.kind in "iuf"
                 and bool(np.isfinite(arr).all()))
        assert (ms is not None) == valid, (arr.dtype, arr.shape)
        if valid:
            np.testing.assert_array_equal(ms.frame("b"), arr.astype(np.float64))
            assert ms.frame("b", as_stored=True).tobytes() == arr.astype(
                arr.dtype.newbyteorder("=")).tobytes(order="C")


# ------------------------------------------------------------------------------------------
# random valid sets round-trip through the writer
# ------------------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
#: a module's temperature, degC: absolute zero to the hottest a module can be
temperature = st.floats(ABSOLUTE_ZERO_C, MAX_MODULE_TEMPERATURE_C)
positive = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)
non_negative = st.floats(min_value=0.0, allow_infinity=False)
texts = st.text(max_size=10)


@st.composite
def valid_sets(draw):
    n_freq = draw(st.integers(1, 3))
    camera = CameraInfo(
        width=draw(st.integers(1, 4)), height=draw(st.integers(1, 3)),
        fx=draw(positive), fy=draw(positive), cx=draw(finite), cy=draw(finite),
        distortion=tuple(draw(st.lists(finite, min_size=5, max_size=5))),
        frequencies_hz=tuple(draw(st.lists(st.floats(1e6, 1e9), min_size=n_freq,
                                           max_size=n_freq))),
        illumination=draw(st.sampled_from(["spots", "flood"])),
        emitter_offset_m=tuple(draw(st.lists(finite, min_size=3, max_size=3))),
        full_scale_dn=draw(st.none() | positive),
        extra=draw(st.dictionaries(st.sampled_from(["serial", "notes", "gain"]),
                                   st.text(max_size=5) | st.integers() | finite, max_size=2)),
    )
    n = draw(st.integers(1, 4))
    ids = draw(st.lists(texts.filter(lambda s: s.strip() != ""), min_size=n, max_size=n,
                        unique=True))
    rows = []
    for cid in ids:
        row = {"capture_id": cid, "scene": "plane", "distance_m": draw(positive)}
        for name, strat in [("tilt_x_deg", finite), ("tilt_y_deg", finite),
                            ("temperature_c", temperature), ("integration_time_us", positive),
                            ("reflectivity", non_negative), ("ambient_w_m2", non_negative),
                            ("delay_ns", finite), ("frame", st.integers(0, 2**31 - 1)),
                            ("material", texts), ("x_note", texts)]:
            if draw(st.booleans()):
                row[name] = draw(strat)
        rows.append(row)
    dtype = draw(st.sampled_from([np.int16, np.uint16, np.int32, np.float32, np.float64]))
    elements = hnp.from_dtype(np.dtype(dtype), allow_nan=False, allow_infinity=False)
    frames = [draw(hnp.arrays(dtype, camera.frame_shape, elements=elements)) for _ in rows]
    return camera, rows, frames


@settings(max_examples=40, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=valid_sets(), compress=st.booleans())
def test_random_valid_sets_round_trip(case, compress):
    camera, rows, frames = case
    with tempfile.TemporaryDirectory() as work:
        path = Path(work) / "s"
        write_set(path, camera, rows, iter(frames), compress=compress)
        ms = read_everything(path)
        assert ms is not None
        assert ms.camera == camera
        defaults = {"tilt_x_deg": 0.0, "tilt_y_deg": 0.0, "temperature_c": 25.0,
                    "integration_time_us": 1000.0, "reflectivity": 0.8, "ambient_w_m2": 0.0,
                    "delay_ns": 0.0, "frame": 0, "material": ""}
        for i, row in enumerate(rows):
            got = ms.captures.iloc[i]
            for name in CAPTURE_COLUMNS:
                if name == "file":
                    continue
                want = row.get(name, defaults.get(name))
                assert got[name] == want, (name, got[name], want)
            if "x_note" in ms.captures:
                assert got["x_note"] == row.get("x_note", "")
            stored = ms.frame(i, as_stored=True)
            assert stored.dtype == frames[i].dtype and stored.tobytes() == frames[i].tobytes()
        assert isinstance(ms.captures, pd.DataFrame) and len(ms) == len(rows)

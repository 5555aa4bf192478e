"""Property-based fuzzing of the readers not fuzzed elsewhere.

``tofeval.io.load_raw`` (raw frame .npz), ``tofeval.config.load_config`` (camera-model TOML) and
``tofeval.calibration.file.load_calibration`` (calibration .npz): whatever the bytes on disk,
the only exception that comes out is ``InputError`` with a one-line message naming the file;
whatever does load is what the reader documents (a finite float64 ``(n_freq, 4, H, W)`` frame;
a ``TofConfig``; a ``Calibration``). The measurement-set reader is fuzzed in
``tests/sets/test_set_format_fuzz.py``.
"""

from __future__ import annotations

import io
import json
import math
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tofeval.calibration.file import load_calibration, save_calibration
from tofeval.config import TofConfig, dump_config, load_config
from tofeval.errors import InputError
from tofeval.io import load_raw, save_raw
from tofeval.pipeline.corrections import Calibration, TemperatureModel, WobbleTable

FUZZ = settings(max_examples=60, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


def _one_line_naming(err: InputError, path: Path) -> None:
    text = str(err)
    assert "\n" not in text, text
    assert path.name in text, text


def _mutate(data: bytes, ops: list[tuple[int, int, int]]) -> bytes:
    """Apply (kind, position, value) edits: 0 overwrite a byte, 1 delete, 2 insert, 3 truncate."""
    b = bytearray(data)
    for kind, pos, val in ops:
        if not b:
            break
        i = pos % len(b)
        if kind == 0:
            b[i] = val
        elif kind == 1:
            del b[i]
        elif kind == 2:
            b.insert(i, val)
        else:
            del b[i:]
    return bytes(b)


byte_edits = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 2**31), st.integers(0, 255)),
                      min_size=1, max_size=6)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


# ---- load_raw --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def raw_template(tmp_path_factory) -> bytes:
    p = tmp_path_factory.mktemp("raw") / "frame.npz"
    raw = np.arange(2 * 4 * 3 * 5, dtype=np.float64).reshape(2, 4, 3, 5)
    save_raw(p, raw, frequencies_hz=(1e8, 8e7), meta={"illumination": "flood"})
    return p.read_bytes()


def check_load_raw(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "frame.npz"
        p.write_bytes(data)
        try:
            raw, meta = load_raw(p)
        except InputError as e:
            _one_line_naming(e, p)
            return
    assert raw.dtype == np.float64 and raw.ndim == 4 and raw.shape[1] == 4
    assert np.isfinite(raw).all()
    assert isinstance(meta, dict)
    if "frequencies_hz" in meta:
        assert raw.shape[0] == len(meta["frequencies_hz"])


@FUZZ
@given(edits=byte_edits)
def test_load_raw_survives_corrupted_bytes(raw_template, edits):
    check_load_raw(_mutate(raw_template, edits))


@FUZZ
@given(raw=hnp.arrays(dtype=st.one_of(hnp.scalar_dtypes(), st.just(np.dtype("U3"))),
                      shape=hnp.array_shapes(min_dims=0, max_dims=5, max_side=3)),
       meta=st.one_of(st.none(), json_values.map(json.dumps), st.text(max_size=12)),
       raw_key=st.sampled_from(["raw", "raw", "RAW", "depth"]))
def test_load_raw_survives_any_arrays_and_meta(raw, meta, raw_key):
    arrays = {raw_key: raw}
    if meta is not None:
        arrays["meta"] = np.array(meta)
    check_load_raw(_npz_bytes(arrays))


def test_load_raw_refuses_pickles_and_non_archives(tmp_path):
    p = tmp_path / "obj.npz"
    np.savez(p, raw=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError, match=r"obj\.npz"):
        load_raw(p)
    q = tmp_path / "single.npz"
    np.save(q.with_suffix(".npy"), np.zeros((1, 4, 2, 2)))
    q.with_suffix(".npy").rename(q)
    with pytest.raises(InputError, match=r"single\.npz"):
        load_raw(q)


# ---- load_config ------------------------------------------------------------------------------

SECTIONS = {name: sorted(type(getattr(TofConfig(), name)).model_fields)
            for name in ("camera", "light", "sensor", "exposure", "pipeline", "effects")}


def check_load_config(text: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "model.toml"
        p.write_bytes(text)
        try:
            cfg = load_config(p)
        except InputError as e:
            _one_line_naming(e, p)
            return
    assert isinstance(cfg, TofConfig)


@FUZZ
@given(edits=byte_edits)
def test_load_config_survives_corrupted_bytes(edits):
    check_load_config(_mutate(dump_config(TofConfig()).encode("utf-8"), edits))


toml_values = st.one_of(
    st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=True),
    st.text(max_size=6), st.lists(st.floats(allow_nan=True), max_size=3),
    st.lists(st.integers(-5, 5), max_size=3), st.dictionaries(st.text(max_size=4),
                                                              st.integers(), max_size=2))


@st.composite
def toml_documents(draw) -> bytes:
    """Known sections with their own keys (and unknown ones) set to values of any TOML type."""
    import tomli_w

    doc: dict = {}
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from([*SECTIONS, "seed", "nonsense"]))
        if section == "seed":
            doc["seed"] = draw(toml_values)
            continue
        keys = SECTIONS.get(section, ["x"])
        key = draw(st.one_of(st.sampled_from(keys), st.text(min_size=1, max_size=5)))
        doc.setdefault(section, {})[key] = draw(toml_values)
    return tomli_w.dumps(doc).encode("utf-8")


@FUZZ
@given(text=toml_documents())
@example(text=b'[camera]\n"\\n" = false\n')  # a key that is a newline (found by this test)
def test_load_config_survives_any_values(text):
    check_load_config(text)


@FUZZ
@given(text=st.binary(max_size=64))
def test_load_config_survives_arbitrary_bytes(text):
    check_load_config(text)


# ---- load_calibration -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def calibration_arrays(tmp_path_factory) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(4)
    err = rng.normal(0, 0.01, size=(2, 8, 3, 4)).astype(np.float32)
    table = WobbleTable(frequencies_hz=(1e8, 8e7), error_rad=err,
                        coverage=np.full((3, 4), 8, dtype=np.int32), n_steps=24)
    cal = Calibration(temperature=TemperatureModel(np.full((3, 4), 0.005), 25.0), wobble=table,
                      meta={"who": "fuzz"})
    p = tmp_path_factory.mktemp("cal") / "cal.npz"
    save_calibration(p, cal)
    load_calibration(p)  # the template itself is valid
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def check_load_calibration(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "cal.npz"
        p.write_bytes(data)
        try:
            cal = load_calibration(p)
        except InputError as e:
            _one_line_naming(e, p)
            return
    assert isinstance(cal, Calibration)


@FUZZ
@given(edits=byte_edits)
def test_load_calibration_survives_corrupted_bytes(calibration_arrays, edits):
    check_load_calibration(_mutate(_npz_bytes(calibration_arrays), edits))


meta_paths = st.sampled_from([
    (), ("temperature",), ("temperature", "t_ref_c"), ("temperature", "k_t_m_per_c"),
    ("temperature", "per_pixel"), ("wobble",), ("wobble", "frequencies_hz"),
    ("wobble", "n_nodes"), ("wobble", "n_steps"), ("wobble", "interpolation"), ("camera",),
    ("camera", "height_px"), ("camera", "width_px"), ("provenance",), ("conventions",)])


@FUZZ
@given(path=meta_paths, value=json_values, delete=st.booleans())
def test_load_calibration_survives_any_meta(calibration_arrays, path, value, delete):
    meta = json.loads(str(calibration_arrays["meta"]))
    if not path:
        meta = value
    else:
        node = meta
        for k in path[:-1]:
            node = node[k] if isinstance(node.get(k), dict) else node.setdefault(k, {})
        if delete:
            node.pop(path[-1], None)
        else:
            node[path[-1]] = value
    arrays = dict(calibration_arrays)
    arrays["meta"] = np.array(json.dumps(meta, allow_nan=True))
    check_load_calibration(_npz_bytes(arrays))


@FUZZ
@given(key=st.sampled_from(["format", "meta", "wobble_error_rad", "wobble_coverage",
                            "temperature_k_t_m_per_c"]),
       array=hnp.arrays(dtype=st.one_of(hnp.scalar_dtypes(), st.just(np.dtype("U4"))),
                        shape=hnp.array_shapes(min_dims=0, max_dims=4, max_side=4)),
       drop=st.booleans())
def test_load_calibration_survives_any_arrays(calibration_arrays, key, array, drop):
    arrays = dict(calibration_arrays)
    if drop:
        del arrays[key]
    else:
        arrays[key] = array
    check_load_calibration(_npz_bytes(arrays))


def test_fuzz_helpers_are_sound():
    """The mutation helper really changes bytes (a fuzzer that never mutates tests nothing)."""
    data = bytes(range(50))
    assert _mutate(data, [(3, 10, 0)]) == data[:10]
    assert _mutate(data, [(0, 0, 255)])[0] == 255
    assert len(_mutate(data, [(2, 5, 7)])) == 51
    assert math.isnan(json.loads(json.dumps(float("nan"))))
    assert zipfile.is_zipfile(io.BytesIO(_npz_bytes({"a": np.zeros(2)})))

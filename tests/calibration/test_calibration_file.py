"""The calibration file: round trips, atomic writes, and every refusal names file and key."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from tofeval.calibration.file import FORMAT, load_calibration, save_calibration
from tofeval.errors import InputError
from tofeval.pipeline import Calibration, TemperatureModel, WobbleTable


def _cal(per_pixel_k=False):
    rng = np.random.default_rng(20)
    err = rng.normal(0, 0.02, (2, 48, 6, 8)).astype(np.float32)
    err[:, :, 0, 0] = np.nan  # a pixel without table
    cov = np.full((6, 8), 24, np.int32)
    cov[0, 0] = 0
    wob = WobbleTable((100e6, 80e6), err, coverage=cov, n_steps=24, interpolation="linear")
    k = rng.normal(0.014, 1e-4, (6, 8)) if per_pixel_k else 0.0142
    return Calibration(TemperatureModel(k, 25.0), wob, {"who": "test", "sweep": [10, 70, 5]})


@pytest.mark.parametrize("per_pixel_k", [False, True])
def test_round_trip(tmp_path, per_pixel_k):
    cal = _cal(per_pixel_k)
    path = save_calibration(tmp_path / "cal.npz", cal)
    back = load_calibration(path)
    np.testing.assert_array_equal(back.wobble.error_rad, cal.wobble.error_rad)
    assert back.wobble.error_rad.dtype == np.float32
    np.testing.assert_array_equal(back.wobble.coverage, cal.wobble.coverage)
    assert back.wobble.frequencies_hz == (100e6, 80e6)
    assert back.wobble.n_steps == 24 and back.wobble.interpolation == "linear"
    np.testing.assert_array_equal(back.temperature.k_t_m_per_c, cal.temperature.k_t_m_per_c)
    assert back.temperature.t_ref_c == 25.0
    assert back.meta == cal.meta
    assert [p.name for p in tmp_path.iterdir()] == ["cal.npz"]  # no temporary file left
    with np.load(path, allow_pickle=False) as z:  # the documented layout
        assert str(z["format"][()]) == FORMAT
        meta = json.loads(str(z["meta"][()]))
        assert meta["camera"] == {"height_px": 6, "width_px": 8}
        assert meta["wobble"]["frequencies_hz"] == [100e6, 80e6]
        assert "wobble" in meta["conventions"]


def test_partial_calibrations(tmp_path):
    only_t = Calibration(temperature=TemperatureModel(0.01, 20.0))
    back = load_calibration(save_calibration(tmp_path / "t.npz", only_t))
    assert back.wobble is None and back.temperature.k_t_m_per_c == 0.01
    only_w = Calibration(wobble=_cal().wobble)
    back = load_calibration(save_calibration(tmp_path / "w.npz", only_w))
    assert back.temperature is None and back.wobble.shape == (6, 8)


def test_overwrite_refused_then_allowed(tmp_path):
    path = tmp_path / "cal.npz"
    save_calibration(path, _cal())
    before = path.read_bytes()
    with pytest.raises(InputError, match="overwrite"):
        save_calibration(path, Calibration(temperature=TemperatureModel(1.0, 0.0)))
    assert path.read_bytes() == before
    save_calibration(path, Calibration(temperature=TemperatureModel(1.0, 0.0)), overwrite=True)
    assert load_calibration(path).wobble is None
    assert len(list(tmp_path.iterdir())) == 1
    with pytest.raises(InputError, match="directory"):
        save_calibration(tmp_path / "missing" / "cal.npz", _cal())
    with pytest.raises(InputError, match="JSON"):
        save_calibration(tmp_path / "x.npz", Calibration(meta={"f": object()}))
    assert not (tmp_path / "x.npz").exists()


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)


def _meta(path):
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"][()]))


def test_load_refusals_name_file_and_key(tmp_path):
    good = save_calibration(tmp_path / "good.npz", _cal())

    def fails(field, **changes):
        p = tmp_path / f"bad_{len(list(tmp_path.iterdir()))}.npz"
        p.write_bytes(good.read_bytes())
        _rewrite(p, **changes)
        with pytest.raises(InputError) as err:
            load_calibration(p)
        assert err.value.source == str(p) and err.value.field == field, str(err.value)

    fails("format", format=np.array("tofeval.calibration/0"))
    fails("format", format=None)
    fails("meta", meta=None)
    fails("meta", meta=np.array("{not json"))
    fails("wobble_error_rad", wobble_error_rad=None)
    fails("wobble_error_rad", wobble_error_rad=np.zeros((2, 48, 6, 7), np.float32))
    fails("wobble_error_rad", wobble_error_rad=np.zeros((2, 48, 6, 8), np.int32))
    fails("wobble_coverage", wobble_coverage=np.zeros((5, 8), np.int32))
    m = _meta(good)
    m["wobble"]["frequencies_hz"] = [100e6]
    fails("wobble_error_rad", meta=np.array(json.dumps(m)))
    m = _meta(good)
    del m["provenance"]
    fails("meta.provenance", meta=np.array(json.dumps(m)))
    m = _meta(good)
    m["temperature"]["t_ref_c"] = "warm"
    fails("meta.temperature", meta=np.array(json.dumps(m)))

    with pytest.raises(InputError, match="no such file"):
        load_calibration(tmp_path / "absent.npz")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 this is not a zip archive")
    with pytest.raises(InputError, match="not a readable"):
        load_calibration(corrupt)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:-200])
    with pytest.raises(InputError):
        load_calibration(truncated)
    pickled = tmp_path / "pickled.npz"
    with zipfile.ZipFile(pickled, "w") as zf:  # an object array needs pickle: refused
        import io

        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        zf.writestr("format.npy", buf.getvalue())
    with pytest.raises(InputError):
        load_calibration(pickled)


def test_single_npy_is_refused(tmp_path):
    p = tmp_path / "array.npz"
    with open(p, "wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(InputError, match=r"not an \.npz"):
        load_calibration(p)

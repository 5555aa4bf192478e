"""``camera.json``'s ``tap_phases_deg``: a camera that stores its four samples in another order or
sign declares it, and every reader applies it (the contract: docs/measurement-format.md).

Frames are built from ``S(theta) = B + A cos(phi - theta)`` at each declared phase, so a reader
that ignored the declaration would demodulate the wrong phase: with the second and fourth taps
swapped (``[0, 270, 180, 90]``), ``Q`` changes sign and the phase becomes ``2 pi - phi``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import run

from tofeval.errors import InputError
from tofeval.pipeline.phasor import demodulate
from tofeval.sets.format import CameraInfo, read_set, tap_order, write_set

FREQS = (100e6, 80e6)
H, W = 6, 8


def samples(phase, thetas_deg, amplitude=300.0, offset=1200.0):
    th = np.deg2rad(np.asarray(thetas_deg, dtype=np.float64)).reshape(1, 4, 1, 1)
    return offset + amplitude * np.cos(phase[:, None] - th)


def phases(seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.2, 6.0, (len(FREQS), H, W))


def camera(taps=None):
    extra = {} if taps is None else {"tap_phases_deg": taps}
    return CameraInfo(width=W, height=H, fx=10.0, fy=10.0, cx=3.5, cy=2.5, frequencies_hz=FREQS,
                      illumination="flood", **extra)


@pytest.mark.parametrize("taps", [(0, 270, 180, 90), (90, 180, 270, 0), (180, 90, 0, -90),
                                  (-360, 450, 180.0, 630)])
def test_a_declared_order_is_applied_by_the_set_reader(tmp_path, taps):
    phi = phases()
    stored = samples(phi, taps)
    mset = write_set(tmp_path / "s", camera(taps), [{"capture_id": "a", "scene": "plane",
                                                    "distance_m": 1.0}], [stored])
    assert json.loads((mset.path / "camera.json").read_text())["tap_phases_deg"] == list(taps)
    back = read_set(mset.path)
    np.testing.assert_allclose(back.frame(0), samples(phi, (0, 90, 180, 270)), atol=1e-9)
    np.testing.assert_array_equal(back.frame(0, as_stored=True), stored)
    demod = demodulate(back.frame(0))
    np.testing.assert_allclose(demod.phase_rad, phi, atol=1e-9)


def test_the_default_order_is_not_written(tmp_path):
    mset = write_set(tmp_path / "s", camera(), [{"capture_id": "a", "scene": "plane",
                                                "distance_m": 1.0}],
                     [samples(phases(), (0, 90, 180, 270))])
    assert "tap_phases_deg" not in json.loads((mset.path / "camera.json").read_text())
    assert mset.camera.tap_order == (0, 1, 2, 3)


@pytest.mark.parametrize("taps", [(0, 120, 240, 0), (0, 90, 90, 270), (0, 90, 180),
                                  (0, 45, 180, 270), (0, 90, 180, float("nan"))])
def test_other_phases_are_refused_naming_the_field(tmp_path, taps):
    root = tmp_path / "s"
    write_set(root, camera(), [{"capture_id": "a", "scene": "plane", "distance_m": 1.0}],
              [samples(phases(), (0, 90, 180, 270))])
    data = json.loads((root / "camera.json").read_text())
    data["tap_phases_deg"] = list(taps)
    (root / "camera.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="tap_phases_deg") as err:
        read_set(root)
    assert "camera.json" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(InputError):
        tap_order(taps)


def test_process_with_the_sets_camera_reads_the_frame_in_its_order(tmp_path, monkeypatch,
                                                                     capsys):
    """``tofeval process FRAME --camera SET``: the same wall whether the taps were stored in the
    canonical order or swapped and declared."""
    phi = phases(3)
    depth = {}
    for name, taps in (("canonical", (0, 90, 180, 270)), ("swapped", (0, 270, 180, 90))):
        root = tmp_path / name
        write_set(root, camera(None if name == "canonical" else taps),
                  [{"capture_id": "a", "scene": "plane", "distance_m": 1.0}],
                  [samples(phi, taps)])
        frame = next((root / "frames").glob("*.npz"))
        code, _, err = run(monkeypatch, capsys, "process", frame, "--camera", root, "--out",
                           tmp_path / f"{name}.ply", "--summary", tmp_path / f"{name}.json")
        assert code == 0, err
        summary = json.loads((tmp_path / f"{name}.json").read_text())
        assert summary.pop("frame").endswith("a.npz")
        depth[name] = summary
    assert depth["swapped"] == depth["canonical"]

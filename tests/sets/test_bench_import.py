"""``tofeval.sets.bench_import``: a bench recording (docs/import.md) to a measurement set.

Each layout's round trip starts from a set, writes it out as a bench would (its own tap order
0, 180, 90, 270 deg, renamed condition columns, an intrinsics file) and imports it back: the
frames, the camera (with the bench's tap order declared) and the captures come back exactly.
Every refusal is one line naming the file and the field, and leaves nothing at the output."""

from __future__ import annotations

import dataclasses
import gc
import tracemalloc
from pathlib import Path

import cv2
import h5py
import numpy as np
import pandas as pd
import pytest
from bench_helpers import BENCH_TAPS, bench_frame, export_recording

from tofeval.errors import InputError
from tofeval.sets.bench_import import import_recording, load_manifest, read_intrinsics
from tofeval.sets.format import CameraInfo, MeasurementSet, read_set, write_set

H, W = 24, 32
FREQS = (100e6, 80e6)
DISTORTION = (-0.158, 0.061, 0.0016, -0.0002, 0.099)
BOX_PLY = """ply
format ascii 1.0
element vertex 3
property float x
property float y
property float z
element face 1
property list uchar int vertex_indices
end_header
-0.1 -0.1 1.0
0.1 -0.1 1.0
0.0 0.1 1.1
3 0 1 2
"""


def original_set(root: Path, *, dtype=np.uint16, distortion=DISTORTION, n: int = 0,
                 shape=(H, W)) -> MeasurementSet:
    """A flood set: repeats of a plane, another plane, a mesh scene (or ``n`` planes), with a
    documented and an extra condition column, random frames in ``dtype``."""
    height, width = shape
    camera = CameraInfo(width=width, height=height, fx=30.5, fy=30.25, cx=15.5, cy=11.75,
                        distortion=distortion, frequencies_hz=FREQS, illumination="flood",
                        emitter_offset_m=(0.02, 0.0, -0.001), full_scale_dn=4095.0)
    captures = [
        {"capture_id": "p050_r0", "scene": "plane", "distance_m": 0.5, "temperature_c": 31.5,
         "integration_time_us": 500.0, "frame": 0, "laser_current_a": "1.2"},
        {"capture_id": "p050_r1", "scene": "plane", "distance_m": 0.5, "temperature_c": 31.5,
         "integration_time_us": 500.0, "frame": 1, "laser_current_a": "1.2"},
        {"capture_id": "p100", "scene": "plane", "distance_m": 1.0 / 3.0, "temperature_c": 40.25,
         "integration_time_us": 1000.0, "material": "grey card, matte", "laser_current_a": "1.3"},
        {"capture_id": "box", "scene": "scenes/box.ply", "temperature_c": 30.0,
         "integration_time_us": 750.0, "laser_current_a": "1.2"},
    ]
    scenes = {}
    if n:
        captures = [{"capture_id": f"c{i:02d}", "scene": "plane", "distance_m": 1.0}
                    for i in range(n)]
    else:
        (root / "box.ply").write_text(BOX_PLY, encoding="ascii")
        scenes = {"scenes/box.ply": root / "box.ply"}
    rng = np.random.default_rng(7)
    shape4 = (len(FREQS), 4, height, width)
    if np.dtype(dtype).kind == "f":
        frames = [rng.normal(600.0, 150.0, shape4).astype(dtype) for _ in captures]
    else:
        frames = [rng.integers(0, 4096, shape4, dtype=dtype, endpoint=True) for _ in captures]
    return write_set(root / "original", camera, captures, frames, scenes=scenes)


def assert_same(imported: MeasurementSet, original: MeasurementSet, taps=BENCH_TAPS) -> None:
    back = read_set(imported.path)
    assert back.camera == dataclasses.replace(original.camera, tap_phases_deg=taps, extra={})
    pd.testing.assert_frame_equal(back.captures, original.captures)
    for i in range(len(original)):
        a, b = back.frame(i), original.frame(i)  # the canonical order, as the pipeline reads it
        assert a.dtype == b.dtype and np.array_equal(a, b)
        stored, bench = back.frame(i, as_stored=True), original.frame(i, as_stored=True)
        assert stored.dtype == bench.dtype  # uint16 stays uint16
        np.testing.assert_array_equal(stored, bench_frame(bench, taps))
        if original.scene_path(i) is not None:
            assert back.scene_path(i).read_bytes() == original.scene_path(i).read_bytes()


def leftovers(out: Path) -> list[str]:
    """What an import left at ``out`` and beside it (temporary folders)."""
    return sorted(p.name for p in out.parent.glob(f"*{out.name}*"))


CASES = {
    "png-opencv-yaml": dict(layout="images", ext="png", intrinsics="yaml", dtype=np.uint16),
    "tiff-float32-opencv-xml": dict(layout="images", ext="tiff", intrinsics="xml",
                                    dtype=np.float32),
    "npy-inline": dict(layout="npy", intrinsics="inline", dtype=np.uint16),
    "npz-open3d-tap-first": dict(layout="npz", intrinsics="open3d", axes="tap,freq,y,x",
                                 key="stack", dtype=np.float32),
    "hdf5-yaml-pixels-first": dict(layout="hdf5", intrinsics="yaml", axes="y,x,tap,freq",
                                   dtype=np.int16),
}


@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
def test_each_layout_round_trips_exactly(tmp_path, case):
    case = dict(case)
    dtype = case.pop("dtype")
    distortion = (0.0,) * 5 if case["intrinsics"] == "open3d" else DISTORTION
    original = original_set(tmp_path, dtype=dtype, distortion=distortion)
    manifest = export_recording(original, tmp_path / "rec", **case)
    imported = import_recording(manifest, tmp_path / "set")
    assert_same(imported, original)
    assert load_manifest(manifest).frames.layout == case["layout"]


def test_the_default_tap_order_and_a_sign_flip(tmp_path):
    original = original_set(tmp_path)
    for taps in ((0.0, 90.0, 180.0, 270.0), (0.0, -90.0, 180.0, 90.0)):
        name = "flip" if taps[1] < 0 else "plain"
        manifest = export_recording(original, tmp_path / name, layout="npy", taps=taps)
        assert_same(import_recording(manifest, tmp_path / f"set-{name}"), original, taps=taps)


def test_progress_is_one_stage_and_a_step_per_capture(tmp_path):
    seen = []

    class Recorder:
        def stage(self, name, total):
            seen.append((name, total))

        def advance(self, name, n=1):
            seen.append((name, n))

    manifest = export_recording(original_set(tmp_path), tmp_path / "rec", layout="npy")
    import_recording(manifest, tmp_path / "set", progress=Recorder())
    assert seen == [("import", 4)] + [("import", 1)] * 4


def test_one_capture_in_memory_at_a_time(tmp_path):
    n, shape = 24, (120, 160)
    manifest = export_recording(original_set(tmp_path, n=n, shape=shape), tmp_path / "rec",
                                layout="images", intrinsics="inline")
    frame_bytes = len(FREQS) * 4 * shape[0] * shape[1] * 2
    peaks = []
    # tracemalloc counts every thread of the test process (an earlier test's Dask comms may
    # still allocate): the lower of two imports is the import's own peak
    for k in range(2):
        gc.collect()
        tracemalloc.start()
        try:
            import_recording(manifest, tmp_path / f"set{k}")
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
    assert min(peaks) < 8 * frame_bytes, (peaks, frame_bytes)  # all of them: 24 frames


def test_read_intrinsics_of_opencv_ros_and_open3d_files(tmp_path):
    ros = tmp_path / "ros.yaml"
    ros.write_text("image_width: 32\nimage_height: 24\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [30.5, 0, 15.5, 0, 30.25, 11.75, 0, 0, 1]\n"
                   "distortion_coefficients:\n  rows: 1\n  cols: 5\n"
                   "  data: [-0.158, 0.061, 0.0016, -0.0002, 0.099]\n", encoding="utf-8")
    assert read_intrinsics(ros) == {"width": 32, "height": 24, "fx": 30.5, "fy": 30.25,
                                    "cx": 15.5, "cy": 11.75, "distortion": DISTORTION}
    (tmp_path / "o3d.json").write_text('{"width": 32, "height": 24, "intrinsic_matrix": '
                                       '[30.5, 0, 0, 0, 30.25, 0, 15.5, 11.75, 1]}')
    assert read_intrinsics(tmp_path / "o3d.json") == {"width": 32, "height": 24, "fx": 30.5,
                                                      "fy": 30.25, "cx": 15.5, "cy": 11.75}


# ------------------------------------------------------------------------------------------
# refusals: one line naming the file and the field, nothing written
# ------------------------------------------------------------------------------------------

def refused(manifest: Path, out: Path, source, *fragments: str, overwrite=False) -> str:
    before = leftovers(out)
    with pytest.raises(InputError) as info:
        import_recording(manifest, out, overwrite=overwrite)
    text = str(info.value)
    assert "\n" not in text, text
    assert text.startswith(f"{source}: "), text
    message = text[len(f"{source}: "):]  # the fragments are looked for after the file name
    for fragment in fragments:
        assert fragment in message, text
    assert leftovers(out) == before, "an import that failed left something behind"
    return text


@pytest.fixture
def recording(tmp_path):
    """A PNG recording of the original set: (manifest, its folder, the output path)."""
    manifest = export_recording(original_set(tmp_path), tmp_path / "rec", layout="images")
    return manifest, manifest.parent, tmp_path / "set"


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text, (old, text)
    path.write_text(text.replace(old, new, 1), encoding="utf-8")


def test_a_missing_image_names_it_and_the_pattern(recording):
    manifest, rec, out = recording
    (rec / "p100_f01_t2.png").unlink()
    refused(manifest, out, rec / "p100_f01_t2.png", "does not exist", "capture 'p100'",
            "frequency 1, tap 2", "frames.pattern")


def test_an_image_of_the_wrong_shape(recording):
    manifest, rec, out = recording
    cv2.imwrite(str(rec / "box_f00_t3.png"), np.zeros((H, W + 1), np.uint16))
    refused(manifest, out, rec / "box_f00_t3.png", f"shape {(H, W + 1)}",
            f"{(H, W)} of {rec / 'calib.yaml'} (camera.intrinsics)")


def test_an_rgb_image(recording):
    manifest, rec, out = recording
    cv2.imwrite(str(rec / "p050_r1_f00_t0.png"), np.zeros((H, W, 3), np.uint16))
    refused(manifest, out, rec / "p050_r1_f00_t0.png", "3 channels", "single-channel")


def test_an_8_bit_image(recording):
    manifest, rec, out = recording
    cv2.imwrite(str(rec / "p050_r1_f00_t0.png"), np.zeros((H, W), np.uint8))
    refused(manifest, out, rec / "p050_r1_f00_t0.png", "dtype uint8", "16-bit")


def test_a_nan_in_a_float_tiff(tmp_path):
    original = original_set(tmp_path, dtype=np.float32)
    manifest = export_recording(original, tmp_path / "rec", layout="images", ext="tiff")
    image = tmp_path / "rec" / "p100_f1_t3.tiff"
    data = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    data[3, 5] = np.nan
    cv2.imwrite(str(image), data)
    refused(manifest, tmp_path / "set", image, "1 non-finite sample(s)", "row 3, col 5", "nan")


def test_an_unknown_manifest_key_lists_the_valid_ones(recording):
    manifest, _, out = recording
    edit(manifest, "[camera]\n", '[camera]\nserial = "TOF-42"\n')
    refused(manifest, out, manifest, "camera.serial: unknown key; valid keys:", "illumination",
            "tap_phases_deg")


@pytest.mark.parametrize(("old", "new", "message"), [
    ("[conditions]\n", "[conditons]\n", "conditons: unknown key; valid keys: camera, conditions, "
     "frames"),
    ("pattern = ", "patern = ", "frames.patern: unknown key; valid keys: axes, dataset, file, "
     "key, layout, pattern"),
])
def test_a_misspelt_key_or_table_is_named_with_the_valid_ones(recording, old, new, message):
    manifest, _, out = recording
    edit(manifest, old, new)
    refused(manifest, out, manifest, message)


def test_a_missing_manifest_key_and_table(recording):
    manifest, _, out = recording
    text = manifest.read_text()
    edit(manifest, 'illumination = "flood"\n', "")
    refused(manifest, out, manifest, "camera.illumination: missing required key")
    manifest.write_text(text.replace('[frames]\nlayout = "images"\n', '[frames]\n'))
    refused(manifest, out, manifest, "frames.layout: missing required key")


def test_a_key_of_another_layout(recording):
    manifest, _, out = recording
    edit(manifest, '[frames]\n', '[frames]\naxes = "tap,freq,y,x"\n')
    refused(manifest, out, manifest, "frames.axes: is not used by layout 'images'")


@pytest.mark.parametrize(("pattern", "fragment"), [
    ("{capture_id}_t{tap}.png", "must contain {freq}"),
    ("{capture_id}_{freq}_{tap}_{frame}.png", "{frame} is not a placeholder"),
    ("{capture_id}_f{freq}_t{tap:q}.png", "cannot be formatted"),
    ("{capture_id}_f{freq}.png", "must contain {tap}"),
])
def test_a_bad_pattern(recording, pattern, fragment):
    manifest, _, out = recording
    edit(manifest, 'pattern = "{capture_id}_f{freq:02d}_t{tap}.png"',
         f'pattern = "{pattern}"')
    refused(manifest, out, manifest, "frames.pattern: ", fragment)


def test_a_missing_capture_id_column(recording):
    manifest, rec, out = recording
    edit(manifest, 'cap = "capture_id"\n', "")
    refused(manifest, out, rec / "conditions.csv", "capture_id: missing required column")


def test_a_bad_condition_names_the_benchs_file_and_column(recording):
    manifest, rec, out = recording
    edit(rec / "conditions.csv", ",31.5,", ",hot,")
    refused(manifest, out, rec / "conditions.csv", "temp_C: row 1 (capture_id 'p050_r0')",
            "'hot'; not a number", "renamed temperature_c")


def test_a_rename_of_a_column_the_csv_lacks(recording):
    manifest, rec, out = recording
    edit(manifest, 'temp_C = "temperature_c"', 'temperature = "temperature_c"')
    refused(manifest, out, manifest, "conditions.rename.temperature: ",
            str(rec / "conditions.csv"))


def test_a_mesh_outside_the_scenes_folder(recording):
    manifest, rec, out = recording
    (rec / "meshes" / "box.ply").rename(rec / "box.ply")
    refused(manifest, out, rec / "conditions.csv", "scene: row 4 (capture_id 'box')",
            "'box.ply'", "conditions.scenes")


def test_a_wrong_axes_string(tmp_path):
    manifest = export_recording(original_set(tmp_path), tmp_path / "rec", layout="npy",
                                axes="freq,tap,y,x")
    edit(manifest, 'axes = "freq,tap,y,x"', 'axes = "freq,tap,row,col"')
    refused(manifest, tmp_path / "set", manifest, "frames.axes: is 'freq,tap,row,col'",
            "freq,tap,y,x")


@pytest.mark.parametrize("layout", ["npy", "npz", "hdf5"])
def test_a_stack_with_three_taps(tmp_path, layout):
    manifest = export_recording(original_set(tmp_path), tmp_path / "rec", layout=layout,
                                axes="tap,freq,y,x")
    rec = tmp_path / "rec"
    three = np.zeros((3, len(FREQS), H, W), np.uint16)
    if layout == "npy":
        np.save(rec / "p100.npy", three)
        source, field = rec / "p100.npy", ""
    elif layout == "npz":
        np.savez(rec / "stacks" / "p100.npz", raw=three)
        source, field = rec / "stacks" / "p100.npz", "raw: "
    else:
        with h5py.File(rec / "recording.h5", "a") as h5:
            del h5["p100/raw"]
            h5["p100/raw"] = three
        source, field = rec / "recording.h5", "p100/raw: "
    refused(manifest, tmp_path / "set", source,
            f"{field}shape (3, 2, {H}, {W}) with frames.axes 'tap,freq,y,x': axis 0 (tap) has "
            "3 entries; must have 4")


def test_an_npz_without_its_member_and_an_hdf5_without_its_dataset(tmp_path):
    original = original_set(tmp_path)
    manifest = export_recording(original, tmp_path / "z", layout="npz", key="stack")
    np.savez(tmp_path / "z" / "stacks" / "box.npz", other=np.zeros(3))
    refused(manifest, tmp_path / "set", tmp_path / "z" / "stacks" / "box.npz",
            "stack: missing array (frames.key)", "['other']")
    manifest = export_recording(original, tmp_path / "h", layout="hdf5")
    with h5py.File(tmp_path / "h" / "recording.h5", "a") as h5:
        del h5["box"]
    refused(manifest, tmp_path / "set", tmp_path / "h" / "recording.h5",
            "box/raw: no such dataset", "frames.dataset")


def test_a_pickled_npy_is_refused_unread(tmp_path):
    manifest = export_recording(original_set(tmp_path), tmp_path / "rec", layout="npy")
    np.save(tmp_path / "rec" / "box.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    refused(manifest, tmp_path / "set", tmp_path / "rec" / "box.npy", "pickled")


@pytest.mark.parametrize(("yaml", "field"), [
    ("image_height: 24\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
     "  data: [30.5, 0, 15.5, 0, 30.25, 11.75, 0, 0, 1]\n", "image_width: missing"),
    ("image_width: 32\nimage_height: 24\n", "camera_matrix: missing"),
    ("image_width: 32\nimage_height: 24\nK: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
     "  data: [30.5, 0.5, 15.5, 0, 30.25, 11.75, 0, 0, 1]\n", "K: has skew"),
    ("image_width: 32\nimage_height: 24\nK: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
     "  data: [30.5, 0, 15.5, 0, 30.25, 11.75, 0, 0, 1]\nD: [0.1, 0.2, 0.3]\n",
     "D: has 3 values"),
    ("image_width: [32\n", "not a readable OpenCV FileStorage"),
])
def test_bad_intrinsics_name_their_file_and_key(recording, yaml, field):
    manifest, rec, out = recording
    (rec / "calib.yaml").write_text("%YAML:1.0\n---\n" + yaml, encoding="utf-8")
    refused(manifest, out, rec / "calib.yaml", field)


def test_intrinsics_given_twice(recording):
    manifest, _, out = recording
    edit(manifest, "[camera]\n", "[camera]\nfx = 30.0\n")
    refused(manifest, out, manifest, "camera.fx: given with intrinsics = FILE")


def test_an_existing_output_is_refused_and_kept(recording):
    manifest, rec, out = recording
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (rec / "box_f01_t3.png").unlink()  # refused before the recording is read
    refused(manifest, out, out, "already exists", "overwrite")
    refused(manifest, out, out, "not a measurement set", overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_an_earlier_import(recording, tmp_path):
    manifest, _, out = recording
    import_recording(manifest, out)
    again = import_recording(manifest, out, overwrite=True)
    assert_same(again, read_set(tmp_path / "original"))

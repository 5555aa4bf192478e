"""A captures.csv that lies (millions of rows, a gigabyte cell, a size beyond any set) is refused
in bounded memory and time, with one line naming the file: it is read as a stream, its rows
and lines counted by the csv module before any cell is validated (reading 10^7 rows took
0.9-3.3 GB before)."""

from __future__ import annotations

import time
import tracemalloc

import pytest

from tofeval.errors import InputError
from tofeval.sets import format as fmt

HEADER = "capture_id,file,scene,distance_m\n"
#: what reading a refused file may hold at once: a few lines of the stream, never its rows
BOUND_BYTES = 4 * fmt.MAX_CSV_LINE_CHARS * 4 + (4 << 20)


def _set(tmp_path, body: str | None = None):
    root = tmp_path / "set"
    root.mkdir()
    (root / "camera.json").write_text('{"width": 4, "height": 3, "fx": 3, "fy": 3, "cx": 1.5, '
                                      '"cy": 1, "frequencies_hz": [1e8]}', encoding="utf-8")
    if body is not None:
        (root / "captures.csv").write_text(HEADER + body, encoding="utf-8")
    return root


def _refused(root):
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError) as e:
            fmt._read_captures_csv(root / "captures.csv", str(root / "captures.csv"))
        seconds = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    msg = str(e.value)
    assert "captures.csv" in msg and "\n" not in msg
    return msg, peak, seconds


def test_more_rows_than_a_set_holds_are_refused_before_any_is_kept(tmp_path):
    n = fmt.MAX_CAPTURES + 10
    root = _set(tmp_path, "".join(f"c{i},frames/f{i}.npz,plane,1.0\n" for i in range(n)))
    msg, peak, seconds = _refused(root)
    assert f"more than {fmt.MAX_CAPTURES} rows" in msg
    assert peak < BOUND_BYTES, peak
    assert seconds < 10.0


def test_a_huge_cell_on_one_line_is_refused_after_one_bounded_read(tmp_path):
    root = _set(tmp_path, "c0,frames/" + "x" * (40 << 20) + ".npz,plane,1.0\n")
    msg, peak, _ = _refused(root)
    assert f"line 2 is longer than {fmt.MAX_CSV_LINE_CHARS}" in msg
    assert peak < BOUND_BYTES, peak


def test_a_huge_quoted_cell_across_lines_is_refused_by_the_field_limit(tmp_path):
    root = _set(tmp_path, 'c0,"' + "frames/x\n" * 400_000 + '",plane,1.0\n')
    msg, peak, _ = _refused(root)
    assert "malformed CSV" in msg and "field limit" in msg
    assert peak < BOUND_BYTES, peak


def test_a_file_beyond_any_set_is_refused_before_it_is_read(tmp_path):
    root = _set(tmp_path)
    with open(root / "captures.csv", "wb") as f:  # sparse: no disk, no reading
        f.write(HEADER.encode())
        f.truncate(fmt.MAX_CAPTURES_CSV_BYTES + 1)
    msg, peak, seconds = _refused(root)
    assert "bytes" in msg and str(fmt.MAX_CAPTURES) in msg
    assert peak < 1 << 20 and seconds < 1.0


def test_a_byte_order_mark_and_a_normal_file_still_read(tmp_path):
    root = _set(tmp_path)
    (root / "captures.csv").write_bytes(("\ufeff" + HEADER + "c0,f0.npz,plane,1.0\n"
                                         "c1,f1.npz,plane,2.0\n").encode("utf-8"))
    table = fmt._read_captures_csv(root / "captures.csv", "captures.csv")
    assert list(table["capture_id"]) == ["c0", "c1"]
    assert list(table["distance_m"]) == [1.0, 2.0]

"""The fused flood kernel (tofeval/pipeline/flood_kernel.py): the kernels' atan2
(tofeval/pipeline/kernel_math.py), its special values, and the kernel against the numpy
pipeline it replaced.

The kernel's atan2 is a polynomial with range reduction (no library call, so that the loop
vectorises). Its documented bound: within 1e-15 rad of ``numpy.arctan2`` (itself within an ulp
of the exact value), i.e. a few ulp of results up to pi.
"""

from __future__ import annotations

import numpy as np
import pytest

from tofeval.pipeline import kernel_math
from tofeval.pipeline.phasor import wrap_atan2

#: float32 rounding: relative (one unit in the last place), and of a phase in [0, 2 pi) (half
#: an ulp at 2 pi)
F32_EPS = float(np.finfo(np.float32).eps)
F32_PHASE_RAD = 0.5 * float(np.spacing(np.float32(2 * np.pi)))


def test_atan2_within_1e_15_of_numpy_over_ten_million_phasors():
    rng = np.random.default_rng(0)
    n = 2_000_000
    for scale in (1.0, 1e-3, 1e6):  # amplitudes of DN, tiny and huge
        phi = rng.uniform(-np.pi, np.pi, n)
        amp = scale * rng.uniform(0.01, 100.0, n)
        y, x = amp * np.sin(phi), amp * np.cos(phi)
        err = np.abs(kernel_math.atan2_array(y, x) - np.arctan2(y, x))
        assert err.max() < 1e-15, (scale, err.max())
    # the octant edges and the reduction edge tan(pi/8), approached from both sides
    t = np.tan(np.pi / 8) * (1 + np.linspace(-1e-12, 1e-12, 100001))
    for y, x in ((t, np.ones_like(t)), (np.ones_like(t), t), (-t, -np.ones_like(t))):
        assert np.abs(kernel_math.atan2_array(y, x) - np.arctan2(y, x)).max() < 1e-15
    a = np.linspace(0.999999, 1.000001, 100001)
    assert np.abs(kernel_math.atan2_array(a, np.ones_like(a)) - np.arctan2(a, 1.0)).max() < 1e-15
    # near the largest double: the reduction's sum mn + mx would overflow without its halving
    big = np.finfo(np.float64).max * np.array([1.0, 0.9, 0.5, 0.3])
    y, x = np.meshgrid(big, -big)
    assert np.abs(kernel_math.atan2_array(y, x) - np.arctan2(y, x)).max() < 1e-15


def test_atan2_special_values_are_those_of_c99():
    inf, nan = np.inf, np.nan
    y = np.array([0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 0.0, 0.0, inf, inf, -inf, -inf, 1.0, inf,
                  nan, 1.0, nan, 1e-300, 5e-324, 3.0])  # fmt: skip
    x = np.array([0.0, 0.0, -0.0, -0.0, 0.0, 0.0, 1.0, -1.0, inf, -inf, inf, -inf, inf, 1.0,
                  1.0, nan, nan, 1.0, -1.0, -1e-300])  # fmt: skip
    ours = kernel_math.atan2_array(y, x)
    ref = np.arctan2(y, x)
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
    np.testing.assert_allclose(ours, ref, atol=1e-15, rtol=0)
    np.testing.assert_array_equal(np.signbit(ours), np.signbit(ref))  # signed zeros


def test_kernel_equals_the_numpy_pipeline_on_a_full_frame_of_integers():
    """uint16 frame, per-pixel tables, emitter offset, saturation: the kernel against the old
    numpy pipeline's formulas (tests/pipeline/test_pipeline_fast_paths.py has the oracle cases;
    this one is larger and checks the wrap of phases near 0 and 2 pi)."""
    from pipeline_synth import raw_from_phase

    from tofeval.camera import Intrinsics
    from tofeval.pipeline import process_flood, wrap_phase, wrap_signed

    rng = np.random.default_rng(3)
    h, w = 48, 64
    k = Intrinsics(w, h, 50.0, 50.0, (w - 1) / 2, (h - 1) / 2, (0.0,) * 5)
    phase = rng.uniform(0, 2 * np.pi, (2, h, w))
    phase[:, :4] = rng.choice([0.0, 1e-9, 2 * np.pi - 1e-9, np.pi / 2, np.pi], (2, 4, w))
    raw = np.clip(np.rint(raw_from_phase(phase, 400.0, 1000.0)), 0, 4095).astype(np.uint16)
    raw[1, 2, ::5, ::7] = 4095
    out = process_flood(raw, intrinsics=k, frequencies_hz=(100e6, 80e6), full_scale_dn=4095.0)
    s = raw.astype(np.float64)
    i, q = s[:, 0] - s[:, 2], s[:, 1] - s[:, 3]
    # amplitude and phase images are stored in float32 (computed in float64): one rounding
    assert out.amplitude_dn.dtype == out.phase_rad.dtype == np.float32
    np.testing.assert_allclose(out.amplitude_dn, np.sqrt(i * i + q * q) * 0.5, rtol=F32_EPS, atol=0)
    ref = wrap_atan2(np.arctan2(q, i))
    assert np.all((out.phase_rad >= 0) & (out.phase_rad < 2 * np.pi))
    assert np.abs(wrap_signed(out.phase_rad - ref)).max() <= F32_PHASE_RAD
    np.testing.assert_array_equal(wrap_phase(out.phase_rad), out.phase_rad)
    assert (~out.valid[::5, ::7]).all()


@pytest.mark.parametrize("dtype", [np.int16, np.float16, np.bool_])
def test_other_sample_dtypes_go_through_float64(dtype):
    from tofeval.camera import Intrinsics
    from tofeval.pipeline import process_flood

    k = Intrinsics(5, 4, 5.0, 5.0, 2.0, 1.5, (0.0,) * 5)
    raw = np.zeros((1, 4, 4, 5), dtype=dtype)
    raw[0, 0] = 1
    out = process_flood(raw, intrinsics=k, frequencies_hz=(100e6,))
    np.testing.assert_array_equal(out.amplitude_dn, 0.5)
    np.testing.assert_array_equal(out.phase_rad, 0.0)


@pytest.mark.parametrize("shape", [(3, 5), (4, 8), (7, 9)])  # 15, 32, 63 pixels: partial tiles
def test_tiled_tables_hold_the_padded_rows_node_by_node(shape):
    """Entry ``k`` of pixel ``p`` sits at ``((p // T) * (n + 4) + k) * T + p % T`` of the tiled
    copy, bit for bit the pixel-major padded row; the last tile's missing pixels are NaN; it
    starts on a cache line."""
    from tofeval.pipeline.corrections import WobbleTable
    from tofeval.pipeline.flood_kernel import TILE_PX
    from tofeval.pipeline.flood_mode import _tiled_tables

    rng = np.random.default_rng(3)
    n = 6
    err = rng.normal(0.0, 0.01, (2, n, *shape)).astype(np.float32)
    wob = WobbleTable((1e8, 8e7), err)
    tiles = _tiled_tables(wob)
    assert _tiled_tables(wob) is tiles  # built once per table
    stride = n + 4
    n_px = shape[0] * shape[1]
    rows = wob.padded_nodes.reshape(2, n_px, stride)
    p = np.arange(n_px)[:, None]
    k = np.arange(stride)[None, :]
    index = ((p // TILE_PX) * stride + k) * TILE_PX + p % TILE_PX
    np.testing.assert_array_equal(tiles[:, index], rows)
    n_tiles = -(-n_px // TILE_PX)
    assert tiles.shape == (2, n_tiles * stride * TILE_PX)
    assert np.isnan(tiles).sum() == 2 * (n_tiles * TILE_PX - n_px) * stride
    # every tile's node line is one 64-byte cache line: the array starts on a line boundary
    assert tiles.ctypes.data % 64 == 0 and tiles[1].ctypes.data % 64 == 0


@pytest.mark.parametrize("n_nodes", [80, 96])
def test_a_phase_just_below_two_pi_reads_the_global_table_periodically(n_nodes):
    """A measured phase one ulp below 2 pi lands in grid cell ``n_nodes`` for some table sizes
    (``floor(p * n / 2 pi) == n``, e.g. 80 nodes, not 96): the compact table's kernel must read
    it as the periodic table does (node 0 onwards), never past the end of its coefficients."""
    from tofeval.camera import Intrinsics
    from tofeval.pipeline import process_flood
    from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable

    p = np.nextafter(2 * np.pi, 0)
    scale = n_nodes / (2 * np.pi)
    assert (np.floor(p * scale) == n_nodes) == (n_nodes == 80)
    rng = np.random.default_rng(5)
    table = rng.normal(0.0, 0.02, (1, n_nodes))
    wob = GlobalWobbleTable((100e6,), table, np.zeros((1, 1, 2)))
    k = Intrinsics(2, 1, 5.0, 5.0, 0.5, 0.0, (0.0,) * 5)
    raw = np.zeros((1, 4, 1, 2))
    raw[0, 0] = 1.0  # I = 1
    raw[0, 3, 0, 0] = 8e-16  # Q = -8e-16: atan2 + 2 pi rounds to one ulp below 2 pi
    raw[0, 3, 0, 1] = 0.0  # Q = 0: phase 0, the same node
    out = process_flood(raw, intrinsics=k, frequencies_hz=(100e6,),
                        calibration=Calibration(wobble=wob))  # fmt: skip
    ref = wob.correct(np.array([[p, 0.0]]), 0)
    np.testing.assert_allclose(out.phase_rad[0], ref.astype(np.float32), rtol=0, atol=1e-6)


def test_vector_copies_move_two_or_four_values_and_convert_between_float_types():
    from numba import njit

    from tofeval.pipeline.kernel_math import copy2, copy4

    @njit
    def run(src, dst):
        copy4(src, 3, dst, 1)
        copy2(src, 0, dst, 6)

    src = np.arange(10, dtype=np.float64) + 0.1
    for dst_dtype in (np.float64, np.float32):
        dst = np.full(9, -1.0, dtype=dst_dtype)
        run(src, dst)
        want = np.full(9, -1.0)
        want[1:5] = src[3:7]
        want[6:8] = src[0:2]
        np.testing.assert_array_equal(dst, want.astype(dst_dtype))


def _threads_pool_in_a_forked_child(queue):
    from tofeval.pipeline.thread_pool import pool

    queue.put(pool(2, "tofeval-test").submit(sum, (1, 2)).result(timeout=20))


def test_a_forked_worker_gets_its_own_thread_pool():
    """A process forked after its parent used a pool inherits the pool without its threads;
    work submitted to that pool would never run. Each process gets its own."""
    import multiprocessing

    from tofeval.pipeline.thread_pool import pool

    assert pool(2, "tofeval-test").submit(sum, (1, 2)).result() == 3
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_threads_pool_in_a_forked_child, args=(queue,))
    child.start()
    child.join(30)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0
    assert queue.get(timeout=1) == 3


def test_fetch_add_hands_every_value_to_exactly_one_thread():
    """The flood kernel's threads take chunks by an atomic increment: four threads racing on
    one counter must together get every value 0 .. n - 1 once."""
    from concurrent.futures import ThreadPoolExecutor

    from numba import njit

    from tofeval.pipeline.kernel_math import fetch_add

    @njit(nogil=True)
    def take(counter, n, got):
        count = 0
        while True:
            v = fetch_add(counter, 0, 1)
            if v >= n:
                return count
            got[v] += 1
            count += 1

    n = 200_000
    counter = np.zeros(1, dtype=np.int64)
    got = np.zeros(n, dtype=np.int64)
    take(np.zeros(1, dtype=np.int64), 0, got)  # compile outside the race
    with ThreadPoolExecutor(4) as pool:
        counts = list(pool.map(lambda _: take(counter, n, got), range(4)))
    assert sum(counts) == n
    np.testing.assert_array_equal(got, 1)
    assert counter[0] == n + 4  # each thread's last increment found nothing left


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64, np.uint8])
def test_unchecked_load_reads_the_element_of_any_in_range_index(dtype):
    from numba import njit

    from tofeval.pipeline.kernel_math import load

    @njit
    def read_all(a, idx, out):
        for j in range(len(idx)):
            out[j] = load(a, idx[j])

    a = (np.arange(37) * 3 + 1).astype(dtype)[::-1].copy()
    idx = np.array([0, 36, 5, 17, 5], dtype=np.int64)
    out = np.zeros(len(idx), dtype=dtype)
    read_all(a, idx, out)
    np.testing.assert_array_equal(out, a[idx])
    assert out.dtype == a.dtype


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.float64])
@pytest.mark.parametrize("level", [4095.0, 4094.5, 4095.0000001, 1e39, -3.0])
def test_saturation_is_numpys_comparison_of_the_samples_with_the_level(dtype, level):
    """The kernel compares in float32 for float32 and 16-bit samples (``ceil(level)`` for
    integers): the same decisions as numpy's ``raw >= level``, fractional levels, a level
    beyond float32 and a negative one included."""
    from tofeval.camera import Intrinsics
    from tofeval.pipeline import process_flood

    rng = np.random.default_rng(11)
    h, w = 6, 7
    k = Intrinsics(w, h, 5.0, 5.0, 3.0, 2.5, (0.0,) * 5)
    raw = rng.integers(1000, 3000, (2, 4, h, w)).astype(dtype)
    raw[0, 1, 1, :3] = 4095
    raw[1, 3, 2, 2] = 4094
    raw[0, 0, 4, 5] = 4096 if dtype != np.float32 else np.float32(4095.0001)
    out = process_flood(raw, intrinsics=k, frequencies_hz=(100e6, 80e6), full_scale_dn=level)
    with np.errstate(over="ignore"):
        saturated = (raw >= level).any(axis=(0, 1))
    assert not (out.valid & saturated).any()
    unsaturated = process_flood(raw, intrinsics=k, frequencies_hz=(100e6, 80e6))
    np.testing.assert_array_equal(out.valid, unsaturated.valid & ~saturated)

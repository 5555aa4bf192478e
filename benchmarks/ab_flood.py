"""``python -m benchmarks.ab_flood OLD [--new NEW]``: another version of the flood kernel against
the working tree's (or ``NEW``), in one process, on the same arguments.

``OLD`` and ``NEW`` are git revisions (their ``tofeval/pipeline/flood_kernel.py``) or paths of
kernel files. On this shared machine the same kernel's time moves by up to 1.8x between runs,
so two versions are only comparable timed alternately, in one process, on the same input.

What it does:

- ``process_flood`` prepares the kernel's arguments for the benchmark's frame
  (``benchmarks.inputs.pipeline_input``, 640 x 480, flood), once per wobble-table kind:
  per-pixel tables and the compact (global) table.
- Both kernels run on those arguments, each writing its own outputs. Every call reads the next
  of a stream of distinct copies of the frame (``common.FrameStream``, a frame in no cache, as a
  camera delivers it). Calls alternate between old and new (``common.interleaved``), with 1 and
  2 threads.
- The report gives the median time per call of each kernel and the median per-repeat ratio
  new / old. The outputs (amplitude, phase, residual, range, validity) are compared bit for
  bit. Where they differ, the report names each output with its largest difference and the
  pixels whose validity (or NaN-ness) differs: a change of rounding must stay at rounding.

The two versions must share the argument layout of ``flood_kernel(*args, threads=...)`` (the
one :func:`tofeval.pipeline.flood_mode.process_flood` builds). An older kernel whose arguments
differ is reported and exits 2. Exit status 1 when the outputs differ, 0 otherwise.

Options: ``--kinds per_pixel,global``, ``--threads 1,2``, ``--repeats 31``, ``--size 640x480``,
``--smoke`` (160 x 120, 3 repeats: the check only, for the tests), ``--mode cached|compiled``.

Both kernels are copied into a temporary directory. ``--mode cached`` (the default) runs them
as every process of the product runs its kernel: compiled in a child process into numba's disk
cache (about 10 s each), then loaded from it. ``--mode compiled`` compiles them in the measuring
process instead. The two are not the same code: a kernel compiled in the process calls the
separately compiled libraries of its helper functions (``_demodulate`` etc.: their symbols are
defined first, and the kernel's own copies are weak), while a kernel loaded from the cache calls
its own copies, which LLVM optimised a second time inside the kernel's module. With the
saturation test in the demodulation pass that second pass had kept the raw samples in
registers (more spills), and the kernel loaded from the cache took 1.03-1.10x the time of the
same kernel compiled in the process; ``compiled`` A/Bs measured code the product never ran.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KERNEL = "tofeval/pipeline/flood_kernel.py"
#: the output arrays: the last five arguments of ``flood_kernel``
N_OUTPUTS = 5
OUTPUT_NAMES = ("amplitude", "phase", "residual", "radial", "valid")


class ABError(Exception):
    """A one-line reason the comparison cannot run (exit 2)."""


def kernel_source(old: str) -> str:
    """The kernel file ``old`` (a path), or ``flood_kernel.py`` at git revision ``old``."""
    path = Path(old)
    if path.suffix == ".py":
        if not path.is_file():
            raise ABError(f"{old}: no such kernel file")
        return path.read_text()
    done = subprocess.run(["git", "show", f"{old}:{KERNEL}"], cwd=ROOT, capture_output=True,
                          text=True)  # fmt: skip
    if done.returncode != 0:
        raise ABError(f"{old}: not a revision with {KERNEL} ({done.stderr.strip()})")
    return done.stdout


def load_kernel(source: str, directory: Path, name: str) -> ModuleType:
    """Import ``source`` as a module of its own, from a new file in ``directory``, so that numba
    compiles it afresh (nothing in its disk cache has that file's path)."""
    path = directory / f"{name}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: the size of the frame the child process compiles the kernels on (the types are those of
#: any size)
_CACHE_FILL_SIZE = (32, 24)


def fill_cache(directory: str, names: list[str]) -> None:
    """Compile the kernel modules ``names`` (files in ``directory``) for the arguments of both
    wobble-table kinds into numba's disk cache (run in a child process by
    :func:`cached_kernels`)."""
    sys.path.insert(0, directory)
    for name in names:
        module = importlib.import_module(name)
        for kind in ("per_pixel", "global"):
            module.flood_kernel(*kernel_arguments(kind, *_CACHE_FILL_SIZE), threads=1)


def cached_kernels(sources: dict[str, str], directory: Path) -> dict[str, ModuleType]:
    """The kernel modules of ``sources`` (name: source), compiled by a child process into
    numba's disk cache and imported here: their kernels are loaded from the cache on the first
    call, as in every process of the product (:func:`check_loaded_from_cache` tells)."""
    for name, source in sources.items():
        (directory / f"{name}.py").write_text(source)
    code = (f"import benchmarks.ab_flood as ab; "
            f"ab.fill_cache({str(directory)!r}, {list(sources)!r})")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or ["no message"]
        raise ABError(f"compiling the kernels into the cache failed: {lines[-1]}")
    sys.path.insert(0, str(directory))
    try:
        return {name: importlib.import_module(name) for name in sources}
    finally:
        sys.path.remove(str(directory))


def check_loaded_from_cache(module: ModuleType, name: str) -> None:
    """Raise :class:`ABError` if ``module``'s kernel was compiled in this process (a cache
    miss) rather than loaded from numba's disk cache."""
    stats = module._flood_range.stats
    if stats.cache_misses or not stats.cache_hits:
        raise ABError(f"the {name} kernel was compiled in this process, not loaded from numba's "
                      f"disk cache (is its cache directory writable?)")  # fmt: skip


def kernel_arguments(kind: str, width: int, height: int) -> tuple:
    """The arguments ``process_flood`` passes to the kernel for the benchmark's frame."""
    import tofeval.pipeline.flood_kernel as current
    from benchmarks.bench_flood_pipeline import global_calibration
    from benchmarks.inputs import pipeline_input
    from tofeval.pipeline.flood_mode import process_flood

    inp = pipeline_input(width, height, "flood")
    kwargs = inp.kwargs()
    if kind == "global":
        kwargs = dict(kwargs, calibration=global_calibration(inp))
    captured = {}
    run = current.flood_kernel

    def capture(*args, threads=1):
        captured["args"] = args
        run(*args, threads=threads)

    current.flood_kernel = capture
    try:
        process_flood(inp.raw, **kwargs)
    finally:
        current.flood_kernel = run
    return captured["args"]


def compare(old: ModuleType, new: ModuleType, args: tuple, *, threads: tuple[int, ...],
            repeats: int, stream_bytes: int, cached: bool = False) -> list[dict]:  # fmt: skip
    """Per thread count: median ms of old and new, median ratio new / old, outputs identical.
    ``cached``: both kernels must have been loaded from numba's disk cache (checked after their
    first call)."""
    from benchmarks.common import FrameStream, interleaved

    frames = FrameStream(args[0], stream_bytes)
    inputs = args[1:-N_OUTPUTS]
    outputs = {name: [np.empty_like(a) for a in args[-N_OUTPUTS:]] for name in ("old", "new")}
    kernels = {"old": old.flood_kernel, "new": new.flood_kernel}
    rows = []
    for n in threads:
        def call(name, out, n=n):
            kernels[name](frames(), *inputs, *outputs[out], threads=n)

        for name in ("old", "new"):
            try:
                call(name, name)
            except Exception as e:  # numba's typing error for another argument layout
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ABError(f"the {name} kernel does not take the arguments of the working "
                              f"tree's process_flood: {first}") from None  # fmt: skip
            if cached:
                check_loaded_from_cache({"old": old, "new": new}[name], name)
        differ = [difference(name, a, b) for name, a, b in
                  zip(OUTPUT_NAMES, outputs["old"], outputs["new"], strict=True)
                  if not np.array_equal(a, b, equal_nan=True)]  # fmt: skip
        # timed writing the same outputs, so that only the kernels differ
        t = interleaved({"old": lambda: call("old", "new"), "new": lambda: call("new", "new")},
                        base="old", repeats=repeats)  # fmt: skip
        rows.append({"threads": n, "old_ms": t.ms("old"), "new_ms": t.ms("new"),
                     "ratio": t.ratios["new"], "identical": not differ, "differ": differ})
    return rows


def difference(name: str, a: np.ndarray, b: np.ndarray) -> str:
    """How two versions of one output differ: the pixels whose NaN-ness or validity differs,
    and the largest difference of the values both have (a rounding change, or a real one)."""
    if a.dtype == bool:
        return f"{name} ({int(np.count_nonzero(a != b))} pixels)"
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    nan_a, nan_b = np.isnan(a64), np.isnan(b64)
    both = ~(nan_a | nan_b)
    largest = float(np.abs(a64[both] - b64[both]).max()) if both.any() else 0.0
    text = f"{name} (max |new - old| {largest:.3g}"
    n_nan = int(np.count_nonzero(nan_a != nan_b))
    return text + (f", NaN in one only at {n_nan} pixels)" if n_nan else ")")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ab_flood",
                                     description=__doc__.splitlines()[0])  # fmt: skip
    parser.add_argument("old", help="git revision, or path of a flood_kernel.py")
    parser.add_argument("--new", default=None,
                        help="the same for the new kernel (default: the working tree's)")
    parser.add_argument("--kinds", default="per_pixel,global")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=31)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--mode", default="cached",
                        help="cached (as the product runs: loaded from numba's disk cache) | "
                             "compiled (compiled in this process)")  # fmt: skip
    opts = parser.parse_args(argv)
    from benchmarks.common import SMOKE_STREAM_BYTES, STREAM_BYTES

    try:
        kinds = [k for k in opts.kinds.split(",") if k]
        unknown = sorted(set(kinds) - {"per_pixel", "global"})
        if unknown:
            raise ABError(f"--kinds: {', '.join(unknown)} is not per_pixel | global")
        if opts.mode not in ("cached", "compiled"):
            raise ABError(f"--mode: {opts.mode} is not cached | compiled")
        try:
            threads = tuple(int(n) for n in opts.threads.split(","))
            width, height = (160, 120) if opts.smoke else map(int, opts.size.lower().split("x"))
        except ValueError:
            raise ABError("--threads takes integers (1,2), --size WIDTHxHEIGHT") from None
        if min(threads) < 1 or opts.repeats < 1 or width < 1 or height < 1:
            raise ABError("--threads, --repeats and --size take positive numbers")
        repeats = 3 if opts.smoke else opts.repeats
        stream = SMOKE_STREAM_BYTES if opts.smoke else STREAM_BYTES
        source = kernel_source(opts.old)
        identical = True
        new_source = ((ROOT / KERNEL).read_text() if opts.new is None
                      else kernel_source(opts.new))  # fmt: skip
        cached = opts.mode == "cached"
        with tempfile.TemporaryDirectory(prefix="ab_flood_") as tmp:
            # both the same way: a kernel loaded from the cache and one compiled here run
            # different code (the module docstring), which would bias the comparison
            names = {"old": f"flood_kernel_ab_old_{Path(tmp).name}",
                     "new": f"flood_kernel_ab_new_{Path(tmp).name}"}  # fmt: skip
            if cached:
                modules = cached_kernels({names["old"]: source, names["new"]: new_source},
                                         Path(tmp))  # fmt: skip
                old, new = modules[names["old"]], modules[names["new"]]
            else:
                old = load_kernel(source, Path(tmp), names["old"])
                new = load_kernel(new_source, Path(tmp), names["new"])
            for kind in kinds:
                args = kernel_arguments(kind, width, height)
                for row in compare(old, new, args, threads=threads, repeats=repeats,
                                   stream_bytes=stream, cached=cached):  # fmt: skip
                    identical &= row["identical"]
                    same = ("identical" if row["identical"]
                            else "DIFFER: " + ", ".join(row["differ"]))  # fmt: skip
                    print(f"{kind:<9} {row['threads']} thread(s): old {row['old_ms']:.2f} ms, "
                          f"new {row['new_ms']:.2f} ms, new/old {row['ratio']:.3f} "
                          f"(median of {repeats} interleaved repeats); outputs {same}")  # fmt: skip
    except ABError as e:
        print(f"ab_flood: {e}", file=sys.stderr)
        return 2
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())

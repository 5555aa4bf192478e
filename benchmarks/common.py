"""Shared pieces of the benchmarks: timing by interleaved repeats, result records, configs.

These machines are noisy (other jobs share the cores), so a benchmark never reports a single
time: it times its subject and its floor (or reference) alternately, ``repeats`` times, and
reports the median of the per-repeat ratios together with the median times. A ratio of two
timings taken back to back is much steadier than either timing alone.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class Timing:
    """Median seconds per call of each timed function, and the median ratios to ``base``."""

    seconds: dict[str, float]
    ratios: dict[str, float]
    repeats: int
    base: str

    def ms(self, name: str) -> float:
        return 1e3 * self.seconds[name]


def interleaved(functions: dict[str, Callable[[], Any]], *, base: str, repeats: int,
                warmup: int = 1) -> Timing:
    """Time every function ``repeats`` times, alternating, and compare each with ``base``.

    Each repeat calls every function once (in a rotating order, so that none always runs
    first); the ratio ``t[name] / t[base]`` is taken within the repeat, and the medians over
    repeats are reported.
    """
    names = list(functions)
    for _ in range(warmup):
        for name in names:
            functions[name]()
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(repeats):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in order:
            t0 = time.perf_counter()
            functions[name]()
            times[name].append(time.perf_counter() - t0)
    med = {n: float(np.median(v)) for n, v in times.items()}
    ratios = {n: float(np.median(np.asarray(times[n]) / np.asarray(times[base])))
              for n in names if n != base}
    return Timing(med, ratios, repeats, base)


#: bytes of distinct frames a :class:`FrameStream` cycles through: four times a 32 MB L3 cache
STREAM_BYTES = 128 << 20
#: the same for the smoke configuration (tiny frames: the timings mean nothing there)
SMOKE_STREAM_BYTES = 4 << 20


class FrameStream:
    """Distinct copies of one frame, handed out in turn (call it for the next one).

    A camera delivers every frame into fresh memory, so the pipeline's (and the copy's) input
    is in no cache. Timing the same array again and again instead leaves it in the L3 cache
    whenever the work in between is smaller than the cache: a 9.8 MB frame copied from L3
    takes 0.4-0.8 ms here, from memory 0.7-1.4 ms. Cycling through ``STREAM_BYTES`` of copies
    (identical content, so identical results) makes every call read a frame last touched
    ``len(frames) - 1`` calls ago: the memory-bandwidth floor the targets mean.
    """

    def __init__(self, frame: np.ndarray, min_bytes: int = STREAM_BYTES) -> None:
        n = max(3, -(-int(min_bytes) // max(frame.nbytes, 1)))
        self.frames = [frame.copy() for _ in range(n)]
        self._next = 0

    def __call__(self) -> np.ndarray:
        frame = self.frames[self._next]
        self._next = (self._next + 1) % len(self.frames)
        return frame


def loglog_slope(x, y) -> float:
    """Least-squares slope of log(y) against log(x)."""
    lx = np.log(np.asarray(x, dtype=np.float64))
    ly = np.log(np.asarray(y, dtype=np.float64))
    return float(np.polyfit(lx, ly, 1)[0])


@dataclass
class Check:
    """One oracle comparison: ``value`` against ``limit`` (passes when ``value <= limit``, or
    ``value >= limit`` with ``at_least``)."""

    name: str
    value: float
    limit: float
    unit: str = ""
    at_least: bool = False

    @property
    def ok(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return bool(self.value >= self.limit if self.at_least else self.value <= self.limit)


@dataclass
class Result:
    """One benchmark's figures: ``metrics`` (name -> number), ``checks`` (oracle), notes."""

    name: str
    metrics: dict[str, float] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    targets: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    skipped: str | None = None

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        d["metrics"] = {k: float(v) for k, v in self.metrics.items()}
        for c, cj in zip(self.checks, d["checks"], strict=True):
            cj.update(value=float(c.value), limit=float(c.limit), ok=c.ok)
        return d


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    import scipy

    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    try:
        import cv2

        cv_version = cv2.__version__
    except ImportError:
        cv_version = None
    return {
        "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
        "opencv": cv_version, "cpu_count": os.cpu_count(), "platform": platform.platform(),
        "load_average_1_5_15": [round(x, 2) for x in load],
    }


def camera_config(width: int = 640, height: int = 480, *, kind: str = "spots",
                  effects: tuple[str, ...] | None = None, params: dict | None = None):
    """The default camera model scaled to ``width x height`` (same optics, same field of view)."""
    from tofeval.config import EffectsConfig, TofConfig

    cfg = TofConfig()
    s = width / cfg.camera.width_px
    cam = cfg.camera.model_copy(update={
        "width_px": width, "height_px": height, "fx_px": cfg.camera.fx_px * s,
        "fy_px": cfg.camera.fy_px * s, "cx_px": (width - 1) / 2, "cy_px": (height - 1) / 2})
    update: dict[str, Any] = {"camera": cam}
    if effects is not None or params is not None:
        update["effects"] = EffectsConfig(
            enabled=cfg.effects.enabled if effects is None else tuple(effects),
            params=params or {})
    return cfg.model_copy(update=update).with_light(kind)


def pipeline_timings(raw, fast: Callable[[np.ndarray], Any], reference: Callable[[], Any], *,
                     repeats: int, ref_repeats: int,
                     stages: Callable[[], dict[str, float]] | None = None,
                     stream_bytes: int = STREAM_BYTES) -> dict[str, float]:
    """Time a pipeline (``fast(frame)``) against the copy of its raw input (OpenCV 1 and 2
    threads) and against its reference (1 thread). Returns ``ms_per_frame_{n}t``,
    ``copy_ms_{n}t``, ``ratio_to_copy_{n}t``, ``ratio_to_copy`` (the better), the same with
    ``_streaming`` (copy and pipeline each on the next frame of a :class:`FrameStream`: no
    input in any cache), ``reference_ms``, ``speedup_vs_reference`` and, with ``stages``, its
    per-stage figures (1 thread)."""
    import cv2

    out: dict[str, float] = {}
    threads_before = cv2.getNumThreads()
    stream = FrameStream(raw, stream_bytes)
    try:
        for threads in (1, 2):
            cv2.setNumThreads(threads)
            for suffix, frame in (("", lambda: raw), ("_streaming", stream)):
                t = interleaved({"copy": lambda f=frame: np.copy(f()),
                                 "fast": lambda f=frame: fast(f())},
                                base="copy", repeats=repeats)  # fmt: skip
                out[f"copy_ms{suffix}_{threads}t"] = t.ms("copy")
                out[f"ms_per_frame{suffix}_{threads}t"] = t.ms("fast")
                out[f"ratio_to_copy{suffix}_{threads}t"] = t.ratios["fast"]
        cv2.setNumThreads(1)
        t = interleaved({"fast": lambda: fast(raw), "reference": reference}, base="fast",
                        repeats=ref_repeats, warmup=0)
        out["reference_ms"] = t.ms("reference")
        out["speedup_vs_reference"] = t.ratios["reference"]
        if stages is not None:
            out.update(stages())
    finally:
        cv2.setNumThreads(threads_before)
    for suffix in ("", "_streaming"):
        out[f"ratio_to_copy{suffix}"] = min(out[f"ratio_to_copy{suffix}_1t"],
                                            out[f"ratio_to_copy{suffix}_2t"])
    return out

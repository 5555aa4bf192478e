"""Two-tap demodulation pixel: correlation waveform, four phase samples, readout to DN.

Tap A integrates while the demodulation signal is high, tap B while it is low. For phase offset
theta_k, with ``N`` the signal electrons of a pixel (sum over its light paths) and ``N_bg`` the
unmodulated background (ambient, dark), the expected electrons are

    tap A = (N + N_bg) / 2 + m_k,   tap B = (N + N_bg) / 2 - m_k,
    m_k   = (C_d / 2) * sum_h a_h Re(Z_h exp(-i h theta_k + i psi_h)),
    Z_h   = sum_paths N_p e^{i h phi_p}

where ``a_h cos(h psi + psi_h)`` are the correlation's terms (a_1 = 1; wobble adds h = 3, 5, ...)
and C_d the demodulation contrast. Output ``single_tap`` is tap A / gain (so S_k = B + A cos(phi -
theta_k) with B = (N + N_bg) / 2 / gain and A = C_d N / 2 / gain); ``differential`` is
(A - B) / gain.

Fast evaluation (same numbers to floating-point rounding; ``benchmarks/reference_sim.py`` keeps
the plain per-harmonic implementation and ``benchmarks/bench_simulator.py`` checks against it):

- ``m_k = (C_d / 2) sum_p N_p g(phi_p - theta_k)`` with ``g(x) = sum_h a_h cos(h x + psi_h)``, so
  the taps need the correlation waveform ``g`` at each path's phase, not one complex image per
  harmonic. ``g`` is read from a table by cubic Hermite interpolation with exact derivatives
  (error below ``1e-11`` of the amplitude, see :func:`_correlation_table`). With odd harmonics only,
  ``g(x - pi) = -g(x)`` and samples 3 and 4 are samples 1 and 2 negated.
- Light paths come in runs of equal phase (every pixel of one spot shares the spot's path length):
  the waveform is evaluated once per run and the runs are summed pixel by pixel (the product of
  the runs' CSC matrix of electrons, as a gather over the paths sorted by pixel once per geometry).
  Pixels with one path each (flood) need no scatter at all.
- A delay common to every path (temperature drift, internal delay) is kept apart
  (``PathSignal.common_delay_m``), so a sweep of module temperature reuses the light paths and
  only evaluates the waveform at the shifted phases.
- :func:`aggregate` returns :class:`PathPhasors`, whose harmonic images are computed only when
  something asks for them (an effect's ``phasors`` hook, diagnostics). Untouched, the taps come
  from the light paths directly.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator, MutableMapping
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.sim.forward import PHASE_OFFSETS_RAD, Harmonic, Phasors, Returns, Taps

#: largest correlation table (nodes); tables are powers of two, at least 64 nodes
_MAX_TABLE = 1 << 16
#: interpolation error of the correlation table, relative to sum |a_h|
_TABLE_TOLERANCE = 1e-11


# ---- light paths -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PathSignal:
    """The light paths of one frame, arranged for fast per-pixel sums.

    ``pixel`` (M,) flat pixel index, ``electrons`` (M,), ``run_start`` (R + 1,) boundaries of runs
    of consecutive paths with the same path ``run_path_m`` (R,) (path + per-path delay, m).
    ``direct``: every pixel has at most one path and paths are in increasing pixel order (then
    runs are single paths). ``common_delay_m``: an electronic delay common to every path (as
    path length, m: internal delay, temperature drift), added to every run's path when phases are
    computed; a new common delay reuses everything else (:meth:`with_common_delay`).
    """

    shape: tuple[int, int]
    pixel: NDArray[np.intp]
    electrons: NDArray[np.float64]
    run_start: NDArray[np.intp]
    run_path_m: NDArray[np.float64]
    direct: bool
    common_delay_m: float = 0.0
    #: made on first use and shared by :meth:`with_common_delay`: the paths pixel by pixel
    _shared: dict = field(default_factory=dict, repr=False)

    @property
    def n_pixels(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def full(self) -> bool:
        """Direct and one path per pixel of the whole image (``pixel == arange``)."""
        return self.direct and len(self.pixel) == self.n_pixels

    @classmethod
    def from_returns(cls, returns: Returns, shape: tuple[int, int], *,
                     common_delay_m: float = 0.0) -> PathSignal:
        h, w = shape
        npix = h * w
        pixel = np.asarray(returns.pixel, dtype=np.intp)
        electrons = np.ascontiguousarray(returns.electrons, dtype=np.float64)
        total = np.add(returns.path_m, returns.delay_m, dtype=np.float64)
        m = len(pixel)
        common = float(common_delay_m)
        increasing = _check_pixels(pixel, npix, shape)
        if increasing:
            start = np.arange(m + 1, dtype=np.intp)
            return cls(shape, pixel, electrons, start, total, True, common)
        cut = np.flatnonzero(total[1:] != total[:-1])
        if len(cut) + 1 <= m // 2:
            cut += 1
            start = np.concatenate([[0], cut, [m]]).astype(np.intp)
            run_total = total[start[:-1]]
        else:  # no useful runs: every path its own run
            start = np.arange(m + 1, dtype=np.intp)
            run_total = total
        return cls(shape, pixel, electrons, start, run_total, False, common)

    def with_common_delay(self, common_delay_m: float) -> PathSignal:
        """The same paths under another common delay (nothing is copied)."""
        return replace(self, common_delay_m=float(common_delay_m))

    def spread(self, run_values: NDArray[np.float64]) -> NDArray[np.float64]:
        """``out[q, p] = sum over paths j into pixel p of electrons_j * run_values[q, run(j)]``.

        ``run_values`` ``(Q, R)``; returns ``(Q, n_pixels)``. Runs are summed in order
        (:func:`tofeval.sim.kernel.gather_runs`).
        """
        values = np.asarray(run_values, dtype=np.float64)
        if self.direct:
            out = np.zeros((values.shape[0], self.n_pixels))
            out[:, self.pixel] = values * self.electrons
            return out
        n_q = values.shape[0]
        padded = np.zeros((len(self.run_path_m), -(-n_q // 4) * 4))  # (R, Q up to 4k)
        padded[:, :n_q] = values.T
        out = np.empty((padded.shape[1], self.n_pixels))
        _kernels().gather_runs(*self.by_pixel(), padded, out)
        return out[:n_q]

    def by_pixel(self):
        """The paths pixel by pixel, ``(pixel_start, path_run, path_electrons)``
        (:func:`tofeval.sim.kernel.paths_by_pixel`; made once, shared by
        :meth:`with_common_delay`)."""
        layout = self._shared.get("by_pixel")
        if layout is None:
            # read-only views: one compiled variant whatever the arrays' flags (the spot
            # windows' cached pixels are read-only, a flood's are not)
            layout = _kernels().paths_by_pixel(*(_read_only(a) for a in (
                self.run_start, self.pixel, self.electrons)), self.n_pixels)
            self._shared["by_pixel"] = layout
        return layout

    def electron_image(self) -> NDArray[np.float64]:
        """Total signal electrons per pixel, ``(H, W)``."""
        if self.direct:
            if self.full:
                return self.electrons.reshape(self.shape).copy()
            out = np.zeros(self.n_pixels)
            out[self.pixel] = self.electrons
            return out.reshape(self.shape)
        return self.spread(np.ones((1, len(self.run_path_m))))[0].reshape(self.shape)

    def run_phase_rad(self, order: int, frequency_hz: float) -> NDArray[np.float64]:
        """``order * 2 pi f (path + common delay) / c`` of every run, ``(R,)``."""
        scale = 2.0 * np.pi * float(frequency_hz) * order / SPEED_OF_LIGHT
        return scale * (self.run_path_m + self.common_delay_m)

    def harmonic_image(self, order: int, frequencies_hz) -> NDArray[np.complex128]:
        """``sum_paths N_p exp(i order phi_p)`` per frequency, ``(F, H, W)`` complex."""
        f = np.asarray(frequencies_hz, dtype=np.float64)
        h, w = self.shape
        z = np.zeros((len(f), self.n_pixels), dtype=np.complex128)
        if self.direct:
            for i, fi in enumerate(f):
                phi = self.run_phase_rad(order, fi)
                z.real[i, self.pixel] = self.electrons * np.cos(phi)
                z.imag[i, self.pixel] = self.electrons * np.sin(phi)
            return z.reshape(len(f), h, w)
        cols = np.empty((2 * len(f), len(self.run_path_m)))
        for i, fi in enumerate(f):
            phi = self.run_phase_rad(order, fi)
            np.cos(phi, out=cols[2 * i])
            np.sin(phi, out=cols[2 * i + 1])
        y = self.spread(cols)
        z.real[:] = y[0::2]
        z.imag[:] = y[1::2]
        return z.reshape(len(f), h, w)


def _kernels():
    """The compiled kernels (imported on first use: numba takes a second to import)."""
    from tofeval.sim import kernel as sim_kernel

    return sim_kernel


_CHECKED: dict[int, tuple[weakref.ref, int, bool]] = {}


def _check_pixels(pixel: NDArray[np.intp], npix: int, shape) -> bool:
    """Validate flat pixel indices; True when strictly increasing. Read-only arrays (kept
    geometry) are checked once."""
    key = id(pixel)
    hit = _CHECKED.get(key)
    if hit is not None and hit[0]() is pixel and hit[1] == npix and not pixel.flags.writeable:
        return hit[2]
    m = len(pixel)
    if m and (pixel.min() < 0 or pixel.max() >= npix):
        msg = f"returns.pixel has indices outside the {shape[0]} x {shape[1]} image"
        raise ValueError(msg)
    increasing = m <= 1 or bool(np.all(pixel[1:] > pixel[:-1]))
    if not pixel.flags.writeable:
        if len(_CHECKED) >= 16:
            _CHECKED.clear()
        _CHECKED[key] = (weakref.ref(pixel), npix, increasing)
    return increasing


class LazyHarmonics(MutableMapping):
    """``{order: (F, H, W) complex}`` computed from the light paths on first access.

    Behaves like the dict ``Phasors.harmonic`` always was (read, assign, iterate, ``items()``).
    Any access through the mapping marks it ``touched``: from then on the taps are computed
    from the (possibly changed) images, not from the light paths.
    """

    def __init__(self, signal: PathSignal, frequencies_hz, orders) -> None:
        self._signal = signal
        self._frequencies_hz = np.asarray(frequencies_hz, dtype=np.float64)
        self._orders = list(dict.fromkeys(sorted(int(o) for o in orders)))
        self._values: dict[int, NDArray[np.complex128]] = {}
        self.touched = False

    def peek(self, order: int) -> NDArray[np.complex128]:
        """The image of ``order``, read without marking the mapping touched (do not change it)."""
        if order in self._values:
            return self._values[order]
        if order not in self._orders:
            raise KeyError(order)
        z = self._signal.harmonic_image(order, self._frequencies_hz)
        self._values[order] = z
        return z

    def __getitem__(self, order: int) -> NDArray[np.complex128]:
        z = self.peek(order)
        self.touched = True
        return z

    def __setitem__(self, order: int, value) -> None:
        self.touched = True
        order = int(order)
        if order not in self._orders:
            self._orders.append(order)
        self._values[order] = value

    def __delitem__(self, order: int) -> None:
        self.touched = True
        self._orders.remove(int(order))
        self._values.pop(int(order), None)

    def __iter__(self) -> Iterator[int]:
        return iter(list(self._orders))

    def __len__(self) -> int:
        return len(self._orders)

    def __contains__(self, order) -> bool:
        return order in self._orders

    def __repr__(self) -> str:
        return f"LazyHarmonics(orders={self._orders}, computed={sorted(self._values)})"


class PathPhasors(Phasors):
    """:class:`~tofeval.sim.forward.Phasors` that keeps the light paths it was summed from.

    ``harmonic`` is a :class:`LazyHarmonics`; ``electrons`` is computed on first read. Effects
    use it exactly like ``Phasors``.
    """

    def __init__(self, signal: PathSignal, frequencies_hz, orders) -> None:
        self.signal = signal
        self.frequencies_hz = np.asarray(frequencies_hz, dtype=np.float64)
        self._electrons: NDArray[np.float64] | None = None
        self.electrons_replaced = False
        self._tap_cache: tuple | None = None
        super().__init__(LazyHarmonics(signal, self.frequencies_hz, orders), None)

    @property
    def electrons(self) -> NDArray[np.float64]:
        if self._electrons is None:
            self._electrons = self.signal.electron_image()
        return self._electrons

    @electrons.setter
    def electrons(self, value) -> None:
        if value is None and self._electrons is None and not self.electrons_replaced:
            return  # dataclass __init__: computed lazily
        self.electrons_replaced = True
        self._electrons = value

    def keep_electrons(self, electrons: NDArray[np.float64]) -> None:
        """Use ``electrons`` as the electron image computed from these light paths (a cache
        filled from another ``PathPhasors`` over the same paths; not a replacement)."""
        self._electrons = electrons

    def fresh(self, *, copy: bool = True) -> PathPhasors:
        """A new ``PathPhasors`` over the same light paths, which callers may change freely; with
        ``copy=False`` its electron image is a read-only view of this one's."""
        out = PathPhasors(self.signal, self.frequencies_hz, list(self.harmonic))
        if self._electrons is not None:
            if copy:
                out._electrons = self._electrons.copy()
            else:
                out._electrons = self._electrons.view()
                out._electrons.flags.writeable = False
        out._tap_cache = self._tap_cache
        return out

    @property
    def pristine(self) -> bool:
        """True while the harmonic images are those of the light paths (nothing touched them)."""
        return isinstance(self.harmonic, LazyHarmonics) and not self.harmonic.touched \
            and self.harmonic._signal is self.signal

    def __repr__(self) -> str:
        return (f"PathPhasors(paths={len(self.signal.pixel)}, runs={len(self.signal.run_path_m)}, "
                f"harmonic={self.harmonic!r})")


def aggregate(returns: Returns, shape: tuple[int, int], frequencies_hz, orders, *,
              common_delay_m: float = 0.0) -> Phasors:
    """Sum light paths into per-pixel phasors for each harmonic order and frequency.

    Returns a :class:`PathPhasors`: the images ``harmonic[h][f] = sum_paths N_p e^{i h phi_f}``
    and ``electrons`` are computed when first read. ``common_delay_m`` (path length, m) is added
    to every path's ``path_m + delay_m``.
    """
    signal = PathSignal.from_returns(returns, shape, common_delay_m=common_delay_m)
    return PathPhasors(signal, frequencies_hz, orders)


# ---- correlation table -------------------------------------------------------------------------


@lru_cache(maxsize=32)
def _correlation_table(terms: tuple[tuple[int, float, float], ...], n_offsets: int, scale: float):
    """Cubic Hermite coefficients of ``scale * g(x - k pi/2)``, ``g = sum a cos(h x + psi)``.

    Returns ``(coef, n)``: ``coef`` of shape ``(n, 4, n_offsets)`` (one cache line per cell for
    two offsets); cell ``j`` covers ``x in [2 pi j / n, 2 pi (j + 1) / n)`` and
    ``g = c0 + t (c1 + t (c2 + t c3))`` with ``t`` the position in the cell. Interpolation error
    (cubic Hermite with exact derivatives) is at most ``dx^4 / 384 * max |d^4 g / dx^4|``, and
    that derivative is at most ``sum |a| h^4``; ``n`` is the smallest power of two that keeps the
    error below ``_TABLE_TOLERANCE * sum |a|`` (4096 nodes for the square-wave wobble to order
    15), capped at ``_MAX_TABLE``.
    """
    amp = np.array([abs(a) for _, a, _ in terms])
    order = np.array([abs(h) for h, _, _ in terms], dtype=np.float64)
    total = max(float(amp.sum()), 1e-300)
    fourth = float((amp * order**4).sum())
    if fourth > 0:
        dx = (384.0 * _TABLE_TOLERANCE * total / fourth) ** 0.25
        n = 1 << max(6, int(np.ceil(np.log2(2.0 * np.pi / dx))))
    else:
        n = 64
    n = min(n, _MAX_TABLE)
    dx = 2.0 * np.pi / n
    x = dx * np.arange(n + 1)
    coef = np.empty((n, 4, n_offsets))
    for k in range(n_offsets):
        xs = x - k * (np.pi / 2)
        g = np.zeros(n + 1)
        dg = np.zeros(n + 1)
        for h, a, psi in terms:
            g += a * np.cos(h * xs + psi)
            dg -= a * h * np.sin(h * xs + psi)
        g *= scale
        dg *= scale * dx
        y0, y1, d0, d1 = g[:-1], g[1:], dg[:-1], dg[1:]
        coef[:, 0, k] = y0
        coef[:, 1, k] = d0
        coef[:, 2, k] = 3.0 * (y1 - y0) - 2.0 * d0 - d1
        coef[:, 3, k] = 2.0 * (y0 - y1) + d0 + d1
    coef.setflags(write=False)
    return coef, n


def _waveform(path_m: NDArray[np.float64], frequency_hz: float, coef, *, common_m: float = 0.0,
              scale: NDArray[np.float64] | None = None,
              out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Tabulated ``g(phi - theta_k)`` at ``phi = 2 pi f (path + common) / c``, times ``scale``.

    Returns ``(n_offsets, len(path))`` (``out`` if given). One gather of a cell's coefficients
    per path (:func:`tofeval.sim.kernel.waveform`).
    """
    n = coef.shape[0]
    r = len(path_m)
    if out is None:
        out = np.empty((coef.shape[2], r))
    step = frequency_hz * n / SPEED_OF_LIGHT
    if scale is None:
        scale = np.ones(r)
    _kernels().waveform(np.ascontiguousarray(path_m, dtype=np.float64), float(common_m), step,
                        coef, np.ascontiguousarray(scale, dtype=np.float64), out)
    return out


# ---- expected taps -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TapSignal:
    """Expected taps in compact form: ``tap A[f, k] = mean + sign[f, k] * mod[row[f, k]]``.

    ``mean`` (n_pixels,) electrons per tap (signal and background over two), ``mod`` (J, n_pixels)
    modulated electrons (may be a strided view), ``row`` and ``sign`` (F, 4) int; tap B is
    ``mean - sign * mod[row]``.
    """

    shape: tuple[int, int]
    mean: NDArray[np.float64]
    mod: NDArray[np.float64]
    row: NDArray[np.intp]
    sign: NDArray[np.int8]

    @property
    def n_freq(self) -> int:
        return self.row.shape[0]

    def tap(self, f: int, k: int, which: str = "a", sl: slice = slice(None)) -> NDArray[np.float64]:
        """Expected electrons of one tap plane ``(n_pixels,)`` (or the slice ``sl`` of it)."""
        m = self.mod[self.row[f, k], sl]
        s = int(self.sign[f, k]) * (1 if which == "a" else -1)
        return self.mean[sl] + m if s > 0 else self.mean[sl] - m


def _layout(terms: list[Harmonic], n_freq: int) -> tuple[int, NDArray[np.intp], NDArray[np.int8]]:
    odd = all(int(t.order) % 2 == 1 for t in terms)
    n_off = 2 if odd else 4
    k = np.arange(4)
    row = np.arange(n_freq)[:, None] * n_off + (k % n_off)[None, :]
    sign = np.where(odd & (k >= 2), -1, 1).astype(np.int8)
    return n_off, row.astype(np.intp), np.broadcast_to(sign, (n_freq, 4)).copy()


def tap_signal(phasors: Phasors, offset_e: NDArray[np.float64], harmonics: list[Harmonic],
               demodulation_contrast: float) -> TapSignal:
    """Expected taps of every sample in compact form (see :class:`TapSignal`)."""
    terms = [Harmonic(int(t.order), float(t.amplitude), float(t.phase_rad),
                      tuple((float(a), float(p)) for a, p in t.per_frequency))
             for t in harmonics]
    if isinstance(phasors, PathPhasors) and phasors.pristine:
        key = (tuple((t.order, t.amplitude, t.phase_rad, t.per_frequency) for t in terms),
               float(demodulation_contrast))
        cached = phasors._tap_cache
        if cached is not None and cached[0] == key:
            mod = cached[1]
        else:
            mod = _mod_from_paths(phasors, terms, demodulation_contrast)
            phasors._tap_cache = (key, mod)
        n_freq = len(phasors.frequencies_hz)
    else:
        mod, n_freq = _mod_from_images(phasors, terms, demodulation_contrast)
    _, row, sign = _layout(terms, n_freq)
    electrons = np.asarray(phasors.electrons, dtype=np.float64)
    shape = electrons.shape
    mean = (electrons + np.broadcast_to(offset_e, shape)) / 2.0
    return TapSignal(shape, mean.reshape(-1), mod, row, sign)


def _mod_from_paths(phasors: PathPhasors, terms: list[Harmonic], contrast: float):
    sig = phasors.signal
    freqs = phasors.frequencies_hz
    n_off, _, _ = _layout(terms, len(freqs))
    coefs = [_correlation_table(tuple((t.order, *t.at(i)) for t in terms), n_off,
                                contrast / 2.0)[0] for i in range(len(freqs))]
    n_rows = n_off * len(freqs)
    common = sig.common_delay_m
    if sig.full:
        mod = np.empty((n_rows, sig.n_pixels))
        for i, f in enumerate(freqs):
            _waveform(sig.run_path_m, float(f), coefs[i], common_m=common, scale=sig.electrons,
                      out=mod[i * n_off:(i + 1) * n_off])
        return mod
    need_electrons = phasors._electrons is None  # summed in the same pass (a row of ones)
    per_run = np.empty((n_rows + need_electrons, len(sig.run_path_m)))
    for i, f in enumerate(freqs):
        _waveform(sig.run_path_m, float(f), coefs[i], common_m=common,
                  out=per_run[i * n_off:(i + 1) * n_off])
    if need_electrons:
        per_run[n_rows] = 1.0
    y = sig.spread(per_run)
    if need_electrons:
        phasors._electrons = y[n_rows].reshape(sig.shape)
    return y[:n_rows]


def _mod_from_images(phasors: Phasors, terms: list[Harmonic], contrast: float):
    first = np.asarray(phasors.harmonic[terms[0].order])
    n_freq = first.shape[0]
    npix = first.shape[1] * first.shape[2]
    n_off, _, _ = _layout(terms, n_freq)
    mod = np.zeros((n_freq * n_off, npix))
    for t in terms:
        z = np.asarray(phasors.harmonic[t.order]).reshape(n_freq, npix)
        zr, zi = z.real, z.imag
        for f in range(n_freq):
            amplitude, phase_rad = t.at(f)
            for k in range(n_off):
                alpha = phase_rad - t.order * PHASE_OFFSETS_RAD[k]
                ca, sa = amplitude * np.cos(alpha), amplitude * np.sin(alpha)
                row = mod[f * n_off + k]
                row += ca * zr[f]
                row -= sa * zi[f]
    mod *= contrast / 2.0
    return mod, n_freq


def expected_taps(phasors: Phasors, offset_e: NDArray[np.float64], harmonics: list[Harmonic],
                  demodulation_contrast: float) -> Taps:
    """Expected electrons per tap, ``(n_freq, 4, H, W)`` each."""
    ts = tap_signal(phasors, offset_e, harmonics, demodulation_contrast)
    h, w = ts.shape
    a = np.empty((ts.n_freq, 4, h * w))
    b = np.empty((ts.n_freq, 4, h * w))
    for f in range(ts.n_freq):
        for k in range(4):
            m = ts.mod[ts.row[f, k]]
            if ts.sign[f, k] > 0:
                np.add(ts.mean, m, out=a[f, k])
                np.subtract(ts.mean, m, out=b[f, k])
            else:
                np.subtract(ts.mean, m, out=a[f, k])
                np.add(ts.mean, m, out=b[f, k])
    return Taps(a.reshape(ts.n_freq, 4, h, w), b.reshape(ts.n_freq, 4, h, w))


def taps_to_raw(taps: Taps, sensor_cfg) -> NDArray[np.float64]:
    """Raw samples in DN, before quantisation and clipping (those are effects)."""
    if sensor_cfg.output == "single_tap":
        return taps.a / sensor_cfg.adc_gain_e_per_dn
    return (taps.a - taps.b) / sensor_cfg.adc_gain_e_per_dn


#: ``ctx.extras`` key of the ``saturation`` effect's taps hook: ``(n_freq, 4, H, W)`` bool, the
#: samples with a tap at its full well (read by its raw hook, :func:`mark_saturated`)
SATURATED_TAPS = "saturated_taps"


def adc_range_dn(sensor_cfg) -> tuple[float, float]:
    """The ADC's lowest and highest code (DN): ``0 .. 2^bits - 1`` for ``single_tap``,
    ``-2^(bits-1) .. 2^(bits-1) - 1`` for ``differential`` (a signed difference)."""
    fs = sensor_cfg.adc_max_dn
    if sensor_cfg.output == "single_tap":
        return 0.0, fs
    half = (fs + 1) / 2
    return -half, half - 1


def mark_saturated(raw_dn: NDArray, full_taps: NDArray[np.bool_] | None,
                   sensor_cfg) -> NDArray:
    """Raw samples clipped to the ADC's range, the saturated ones at
    ``sensor_cfg.saturation_code_dn`` (docs/physics.md section 9.3).

    A sample is saturated when any of its taps reached the full well (``full_taps``, the same
    shape as ``raw_dn``; None: not known) or its value reached an end of the ADC's range where
    light, not its absence, put it (the top; for ``differential`` either end). Every readout
    mode: a differential A - B of a full tap A is far below the full scale and would pass
    unflagged otherwise; a single tap at the full well can round below a full scale of
    ``full_well_e / gain``.
    """
    lo, hi = adc_range_dn(sensor_cfg)
    out = np.clip(raw_dn, lo, hi)
    sat = out >= hi
    if sensor_cfg.output != "single_tap":
        sat |= out <= lo
    if full_taps is not None:
        sat |= full_taps
    code = sensor_cfg.saturation_code_dn
    return np.where(sat, np.asarray(code, dtype=out.dtype), out)


def sample_variance_e2(offset_total_e, sensor_cfg) -> NDArray[np.float64]:
    """Shot + read variance of one raw sample in e^2 (docs/physics.md section 3), for a pixel whose
    taps hold ``offset_total_e / 2`` each on average (signal plus background, both taps)."""
    r2 = sensor_cfg.read_noise_e**2
    if sensor_cfg.output == "single_tap":
        return np.asarray(offset_total_e) / 2.0 + r2
    return np.asarray(offset_total_e) + 2.0 * r2


def _read_only(a: NDArray) -> NDArray:
    a = np.ascontiguousarray(a)
    if a.flags.writeable:
        a = a.view()
        a.setflags(write=False)
    return a

"""The one-bounce light a set's own scene sends into each pixel, from tofeval's ray cast.

The ``multipath`` candidate of the diagnosis is the physics of the scene the set ships, not a
shape fitted to the residual: for every capture whose scene is a mesh (``scenes/``), the
one-bounce ray cast (``tofeval.effects.multipath``: emitter -> surface -> surface -> pixel, every
pair of surfaces the emitter and the camera see, both ways, with occlusion) is run on the set's
own camera (camera.json: intrinsics, lens distortion, emitter offset, frequencies) and gives,
per pixel and frequency, the complex ratio

    rho = (indirect phasor) / (direct phasor)

for a unit albedo of every surface. Radiometry the set does not state (optical power, pixel
size, integration time, quantum efficiency) multiplies direct and indirect light alike and
cancels in the ratio; the one-bounce light carries the albedo once more than the direct light,
so a capture of reflectivity ``R`` (captures.csv) has ``R rho`` and the albedo factor left free
in the fit scales it. The distance bias at frequency f is ``c / (4 pi f) arg(1 + a R rho)``.

Assumptions (stated, not fitted): the flood illuminator radiates a uniform radiant intensity
over a field just covering the camera's field of view (camera.json does not describe the
diffuser); the surfaces are Lambertian with one albedo. Spot sets keep the measured
direct/global channel (``global_re``/``global_im``): camera.json does not describe the DOE's
lattice, which a ray cast of the spots would need.

Source sampling: the ray cast samples the lit scene with a grid of emitter rays. Grazing
surfaces (a floor seen beside a wall) converge slowly, so the ratio is computed at the default
grid and at twice its density; the finer one is kept and the relative change between the two
(the ``change`` of :class:`IndirectMap`) is reported. Where it exceeds
``CONVERGED_CHANGE``, the density is doubled again (up to ``MAX_DOUBLINGS`` times).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT_M_PER_S

#: relative RMS change of the indirect ratio between two source densities below which the
#: sampling has converged
CONVERGED_CHANGE = 0.03
MAX_DOUBLINGS = 2
BASE_SAMPLES = (36, 48)
_FOV_MARGIN_DEG = 2.0


@dataclass(frozen=True)
class IndirectMap:
    """``ratio`` (n_freq, H, W) complex: indirect / direct phasor per unit albedo (0 where the
    pixel sees nothing or receives no indirect light); ``samples`` the emitter-ray grid used;
    ``change`` the relative RMS change of the ratio from the previous (half as dense) grid."""

    ratio: NDArray[np.complex128]
    samples: tuple[int, int]
    change: float

    @property
    def converged(self) -> bool:
        return self.change <= CONVERGED_CHANGE


def camera_model(camera, /):
    """A tofeval camera model of a set's camera (camera.json), for its geometry only.

    The intrinsics, lens distortion, frequencies and emitter offset are the set's; the flood's
    field covers the camera's field of view (plus 2 deg) with a uniform radiant intensity.
    """
    from tofeval.config import CameraConfig, EffectsConfig, LightConfig, TofConfig

    intr = camera.intrinsics()
    rays = intr.pixel_rays
    tx = np.degrees(np.arctan(np.max(np.abs(rays[..., 0] / rays[..., 2]))))
    ty = np.degrees(np.arctan(np.max(np.abs(rays[..., 1] / rays[..., 2]))))
    cam = CameraConfig(width_px=camera.width, height_px=camera.height, fx_px=camera.fx,
                       fy_px=camera.fy, cx_px=camera.cx, cy_px=camera.cy,
                       distortion=tuple(camera.distortion))
    base = LightConfig()
    flood = base.flood.model_copy(update={
        "fov_h_deg": float(min(2 * tx + _FOV_MARGIN_DEG, 179.0)),
        "fov_v_deg": float(min(2 * ty + _FOV_MARGIN_DEG, 179.0)), "profile": "uniform"})
    light = base.model_copy(update={"kind": "flood", "flood": flood,
                                    "emitter_offset_m": tuple(camera.emitter_offset_m)})
    model = TofConfig(camera=cam, light=light, effects=EffectsConfig(enabled=()))
    return model.model_copy(update={"sensor": model.sensor.model_copy(
        update={"frequencies_hz": tuple(float(f) for f in camera.frequencies_hz)})})


def _ratio(model, scene, samples: tuple[int, int]) -> NDArray[np.complex128]:
    from tofeval.conditions import Conditions
    from tofeval.effects.multipath import Multipath
    from tofeval.sim.forward import DIRECT
    from tofeval.sim.simulate import Simulator

    mp = Multipath({"flood_samples": samples})
    sim = Simulator(model, effects=[mp])
    cond = Conditions(reflectivity=1.0, scene="set-mesh")
    ctx = sim.context(cond, np.random.default_rng(0), scene)
    direct, _ = sim.direct_returns(ctx)
    both = mp.returns(direct, ctx)
    h, w = ctx.shape
    freqs = np.asarray(model.sensor.frequencies_hz, dtype=np.float64)
    out = np.zeros((len(freqs), h * w), dtype=np.complex128)
    is_direct = both.kind == DIRECT
    path = both.path_m + both.delay_m
    for k, f in enumerate(freqs):
        z = both.electrons * np.exp(1j * 2.0 * np.pi * f * path / SPEED_OF_LIGHT_M_PER_S)
        d = np.bincount(both.pixel[is_direct], weights=z[is_direct].real, minlength=h * w) \
            + 1j * np.bincount(both.pixel[is_direct], weights=z[is_direct].imag, minlength=h * w)
        ind = ~is_direct
        i = np.bincount(both.pixel[ind], weights=z[ind].real, minlength=h * w) \
            + 1j * np.bincount(both.pixel[ind], weights=z[ind].imag, minlength=h * w)
        lit = np.abs(d) > 0
        out[k, lit] = i[lit] / d[lit]
    return out.reshape(len(freqs), h, w)


#: the last few maps, by camera and mesh geometry: a compare then a diagnose of the same set in
#: one process (a notebook, a worker) ray-cast it once (a corner scene: ~18 s)
_MEMO: dict[str, IndirectMap] = {}
_MEMO_SIZE = 4
_MEMO_LOCK = threading.Lock()


def _memo_key(camera, scene) -> str | None:
    """What the ray cast reads: the camera's geometry and frequencies (:func:`camera_model`)
    and the mesh's vertices and triangles, each with its shape and type."""
    import hashlib
    import json

    mesh = getattr(scene, "mesh", None)
    if mesh is None:
        return None
    geometry = {k: camera.to_json_dict()[k] for k in (
        "width", "height", "fx", "fy", "cx", "cy", "distortion", "frequencies_hz",
        "emitter_offset_m")}
    h = hashlib.sha256(json.dumps(geometry, sort_keys=True).encode())
    for a in (mesh.vertices, mesh.triangles):
        arr = np.ascontiguousarray(np.asarray(a))
        h.update(f"|{arr.dtype.str}{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def indirect_map(camera, scene, /) -> IndirectMap:
    """The indirect/direct ratio of a mesh scene seen by a set's camera, its sampling converged
    (see the module docstring). The last few are kept, by the camera's geometry and the mesh's
    vertices and triangles (thread-safe; two threads asking for one new map may both cast it)."""
    key = _memo_key(camera, scene)
    if key is not None:
        with _MEMO_LOCK:
            hit = _MEMO.get(key)
        if hit is not None:
            return hit
    found = _converged_map(camera, scene)
    if key is not None:
        found.ratio.setflags(write=False)
        with _MEMO_LOCK:
            while len(_MEMO) >= _MEMO_SIZE:
                _MEMO.pop(next(iter(_MEMO)))
            _MEMO[key] = found
    return found


def _converged_map(camera, scene) -> IndirectMap:
    model = camera_model(camera)
    samples = BASE_SAMPLES
    ratio = _ratio(model, scene, samples)
    change = float("inf")
    for _ in range(MAX_DOUBLINGS):
        finer = (2 * samples[0], 2 * samples[1])
        new = _ratio(model, scene, finer)
        scale = float(np.sqrt(np.mean(np.abs(new) ** 2)))
        change = float(np.sqrt(np.mean(np.abs(new - ratio) ** 2)) / scale) if scale > 0 else 0.0
        samples, ratio = finer, new
        if change <= CONVERGED_CHANGE:
            break
    return IndirectMap(ratio, samples, change)


def bias_m(ratio: NDArray[np.complex128], frequency_hz: NDArray[np.float64],
           albedo: float) -> NDArray[np.float64]:
    """Distance bias (m) of a pixel whose direct light gets ``albedo * ratio`` added."""
    return SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * frequency_hz) * np.angle(1.0 + albedo * ratio)


def bias_slope(ratio: NDArray[np.complex128], frequency_hz: NDArray[np.float64],
               albedo: float) -> NDArray[np.float64]:
    """d bias / d albedo (m per unit albedo): ``c / (4 pi f) Im(rho / (1 + a rho))``."""
    return SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * frequency_hz) * np.imag(
        ratio / (1.0 + albedo * ratio))

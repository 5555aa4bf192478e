"""The hidden-effect battery: small simulated sets with one catalog effect hidden at a known size.

Effect size: the RMS over the set's points of the distance bias the effect adds, after removing
what the nuisance terms (offset and scale per frequency) absorb, in units of the set's noise
floor (the RMS single-frame noise sigma of the same design without the effect). Each effect's
bias is linear in its amplitude parameter (wobble to first order), so one noise-free set per
effect at unit amplitude gives the scale.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np

from tofeval.config import CameraConfig, EffectsConfig, LightConfig, SpotsConfig, TofConfig
from tofeval.fit.least_squares import nuisance_term
from tofeval.fit.noise_floor import noise_floor
from tofeval.fit.points import points_table
from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set

WIDTH, HEIGHT = 32, 24  # flood sets
SPOT_WIDTH, SPOT_HEIGHT = 64, 48  # spot sets: the 9 x 12 lattice 4.4 px apart
#: a bright module (4 W): phase noise ~0.01-0.03 rad, so that even a 30-sigma wobble is a
#: physically possible correlation waveform (harmonics well below the fundamental)
OPTICAL_POWER_W = 4.0

#: effect -> (parameter table at unit amplitude, set-level options)
UNIT = {
    "wobble": {"waveform": "custom", "harmonics": ((3, 1.0, 0.3), (5, 0.4, -0.2))},
    "temperature_drift": {"k_t_m_per_c": 1.0, "t_ref_c": 25.0},
    "intensity_bias": {"bias_m_per_decade": 1.0, "reference_dn": 100.0},
    "integration_time_offset": {"k_m_per_ms": 1.0, "t_ref_us": 400.0},
    "fppn": {"sigma_m": 1.0, "row_sigma_m": 0.0, "col_sigma_m": 0.6},
    "parallax": {"offset_m": (1.0, 0.0, 0.0)},
    "lens_scatter": {"fraction": 1.0, "sigma_px": 8.0},
}
#: hidden at 3, 10 and 30 sigma
BATTERY = ("wobble", "temperature_drift", "intensity_bias", "integration_time_offset", "fppn",
           "parallax")
#: hidden at 3 sigma only: a physical halo (fraction < 0.2) cannot reach 10 sigma in these
#: scenes (it needs a fraction of 0.42; the halo's bias lives on the image's depth contrast)
WEAK = ("lens_scatter",)


def model(kind: str = "flood", effects=("noise",), params=None, *, width=None, height=None):
    """A small camera (the default optics scaled to ``width`` px) with the given effects."""
    if width is None:
        width, height = (SPOT_WIDTH, SPOT_HEIGHT) if kind == "spots" else (WIDTH, HEIGHT)
    cam = CameraConfig(width_px=width, height_px=height, fx_px=228.7 * width / 320,
                       fy_px=228.8 * width / 320, cx_px=(width - 1) / 2, cy_px=(height - 1) / 2)
    spots = SpotsConfig(rows=9, cols=12, pitch_x_deg=5.5, pitch_y_deg=5.5, divergence_deg=0.8)
    light = LightConfig(kind=kind, spots=spots, optical_power_w=OPTICAL_POWER_W)
    return TofConfig(camera=cam, light=light,
                     effects=EffectsConfig(enabled=tuple(effects), params=params or {}))


def design(seed: int = 0, *, n_conditions: int = 12, repeats: int = 2, **levels) -> DesignConfig:
    """A random balanced design that varies every condition independently."""
    base = dict(kind="random", n_conditions=n_conditions, repeats=repeats, seed=seed,
                distance_m=(0.45, 0.6, 0.75, 0.9, 1.05, 1.2),
                temperature_c=(10.0, 25.0, 40.0, 55.0), integration_time_us=(500.0, 1000.0, 2000.0),
                reflectivity=(0.5, 0.7, 0.9), ambient_w_m2=(0.0, 3.0))
    base.update(levels)
    return DesignConfig(**base)


def scaled(name: str, amplitude: float) -> dict:
    unit = UNIT[name]
    if name == "wobble":
        return {"waveform": "custom",
                "harmonics": tuple((h, a * amplitude, p) for h, a, p in unit["harmonics"])}
    if name == "parallax":
        return {"offset_m": tuple(amplitude * x for x in unit["offset_m"])}
    if name == "lens_scatter":
        return {"fraction": unit["fraction"] * amplitude, "sigma_px": unit["sigma_px"]}
    out = dict(unit)
    for k in out:
        if k.endswith("_m") or k in ("k_t_m_per_c", "bias_m_per_decade", "k_m_per_ms"):
            out[k] = unit[k] * amplitude
    return out


#: effects that need a scene with image content: boxes in front of a wall at three depths
SCENE_DESIGN = {"lens_scatter": {"scene": ("box0.ply", "box1.ply", "box2.ply"),
                                 "distance_m": (1.0,)}}


def box_scenes(folder: Path) -> Path:
    """Write three meshes (a 0.3 m box 0.6 / 0.8 / 1.0 m away, a wall at 1.4 m) into ``folder``."""
    import open3d as o3d

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, z in enumerate((0.6, 0.8, 1.0)):
        path = folder / f"box{i}.ply"
        if path.is_file():
            continue
        wall = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 0.01).translate((-1.5, -1.5, 1.4))
        box = o3d.geometry.TriangleMesh.create_box(0.3, 0.3, 0.3).translate((-0.2, -0.1, z))
        mesh = wall + box
        mesh.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(path), mesh)
    return folder


def _design_for(names, design_seed: int, **design_kw) -> tuple[DesignConfig, Path | None]:
    extra = {}
    for n in names:
        extra.update(SCENE_DESIGN.get(n, {}))
    extra.update(design_kw)
    base = box_scenes(Path(tempfile.gettempdir()) / "tofeval_battery_scenes") \
        if any(str(sc).endswith(".ply") for sc in extra.get("scene", ())) else None
    return design(design_seed, **extra), base


def make_set(out, hidden: dict[str, float] | None = None, *, kind: str = "flood", seed: int = 0,
             design_seed: int = 0, extra_effects=(), extra_params=None, **design_kw):
    """Write a set with ``hidden`` effects (name -> amplitude parameter) to ``out``."""
    hidden = dict(hidden or {})
    effects = ["noise", *hidden, *extra_effects]
    params = {n: scaled(n, a) for n, a in hidden.items()}
    params.update(extra_params or {})
    des, base = _design_for(hidden, design_seed, **design_kw)
    cfg = SetConfig(model=model(kind, effects, params), design=des,
                    seed=seed, declared_emitter_offset_m=(0.0, 0.0, 0.0))
    return simulate_set(cfg, out, overwrite=True, base=base)


@functools.cache
def noise_sigma_m(kind: str = "flood", design_seed: int = 0, scene_of: str = "") -> float:
    """The noise floor of the design (of effect ``scene_of``'s scenes) without hidden effects."""
    with tempfile.TemporaryDirectory() as tmp:
        des, base = _design_for([scene_of], design_seed)
        cfg = SetConfig(model=model(kind), design=des, declared_emitter_offset_m=(0.0, 0.0, 0.0))
        pts = points_table(simulate_set(cfg, Path(tmp) / "s", base=base))
        return noise_floor(pts).rms_m


@functools.cache
def unit_rms_m(name: str, kind: str = "flood", design_seed: int = 0) -> float:
    """RMS bias (m) of an effect at unit amplitude, beyond what the nuisance terms absorb."""
    amp = 1e-3  # small: first-order regime for wobble; linear for the others
    with tempfile.TemporaryDirectory() as tmp:
        des, base = _design_for([name], design_seed, repeats=1)
        cfg = SetConfig(model=model(kind, [name], {name: scaled(name, amp)}), design=des,
                        declared_emitter_offset_m=(0.0, 0.0, 0.0))
        pts = points_table(simulate_set(cfg, Path(tmp) / "u", base=base))
    r = pts["residual_m"].to_numpy()
    x = nuisance_term(pts).columns
    beta, *_ = np.linalg.lstsq(x, r, rcond=None)
    return float(np.sqrt(np.mean((r - x @ beta) ** 2))) / amp


def amplitude_for(name: str, n_sigma: float, kind: str = "flood", design_seed: int = 0) -> float:
    """Amplitude parameter that hides ``name`` at ``n_sigma`` noise sigmas."""
    scene_of = name if name in SCENE_DESIGN else ""
    return n_sigma * noise_sigma_m(kind, design_seed, scene_of) / unit_rms_m(name, kind,
                                                                             design_seed)


def in_worker_processes(fn, jobs: list[tuple], workers: int = 2) -> list:
    """``[fn(*job) for job in jobs]``, in order, on ``workers`` spawned processes: a battery's
    sets are independent, and the test process alone keeps one core of two busy. ``fn`` must be
    a module-level function of a test module (the workers import it by name)."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    n = max(1, min(workers, os.cpu_count() or 1, len(jobs)))
    if n == 1:
        return [fn(*job) for job in jobs]
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as ex:
        return list(ex.map(fn, *zip(*jobs, strict=True)))

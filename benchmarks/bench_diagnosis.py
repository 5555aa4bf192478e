"""Diagnosis: ``tofeval.fit.diagnose`` on a simulated set of 200 frames of 320 x 240
(target < 30 s).

The set: a flood module with shot/read noise and a wobble the model does not contain (custom
harmonics 3 and 5, a few noise sigmas), 100 random conditions x 2 repeats. Timed: the whole
``diagnose(set, effects=("noise",))`` (point table through the pipeline, noise floor, every
catalog candidate fitted and scored, bootstrap calibration). Check: the verdict names the hidden
effect. There is no separate plain implementation of the diagnosis to compare with; its own
tests (tests/diagnose) hold its statistics to account, this benchmark holds its time. The set is
simulated first (its time is reported too) and written to a temporary folder.

Second case, the ray-cast multipath candidate (issue 20): a flood set of three meshes it ships
(floor and wall at 1.0 and 1.8 m, a corner at 1.2 m), 8 conditions x 2 repeats, with the
one-bounce light hidden. Timed: the whole diagnosis, and the ray cast of one mesh's one-bounce
ratio on the set's camera (``tofeval.effects.indirect.indirect_map``, sampling converged). Check:
multipath ranked first with ``missing_effect``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks.common import Check, Result, camera_config

NAME = "diagnosis"
HIDDEN = {"waveform": "custom", "harmonics": ((3, 0.02, 0.3), (5, 0.008, -0.2))}


def make_set(out: Path, *, width: int, height: int, n_conditions: int, repeats: int):
    from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set

    model = camera_config(width, height, kind="flood", effects=("noise", "wobble"),
                          params={"wobble": HIDDEN})
    design = DesignConfig(kind="random", n_conditions=n_conditions, repeats=repeats, seed=0,
                          distance_m=(0.45, 0.6, 0.75, 0.9, 1.05, 1.2),
                          temperature_c=(10.0, 25.0, 40.0, 55.0),
                          integration_time_us=(500.0, 1000.0, 2000.0),
                          reflectivity=(0.5, 0.7, 0.9), ambient_w_m2=(0.0, 3.0))
    cfg = SetConfig(model=model, design=design, seed=0, declared_emitter_offset_m=(0.0, 0.0, 0.0))
    return simulate_set(cfg, out, overwrite=True)


def run(*, smoke: bool = False) -> Result:
    from tofeval.fit.diagnose import diagnose

    width, height = (40, 30) if smoke else (320, 240)
    n_conditions, repeats = (12, 2) if smoke else (100, 2)
    res = Result(NAME, targets={"diagnose_s": "< 30"})
    with tempfile.TemporaryDirectory(prefix="tofeval-bench-") as tmp:
        t0 = time.perf_counter()
        mset = make_set(Path(tmp) / "set", width=width, height=height,
                        n_conditions=n_conditions, repeats=repeats)
        res.metrics["simulate_set_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        dg = diagnose(mset, effects=("noise",))
        res.metrics["diagnose_s"] = time.perf_counter() - t0
    res.metrics["n_frames"] = float(dg.n_frames)
    res.metrics["n_points"] = float(dg.n_points)
    res.metrics["width_px"], res.metrics["height_px"] = float(width), float(height)
    top = dg.top.effect if dg.top is not None else ""
    res.notes.append(f"verdict {dg.verdict!r}, top candidate {top!r}")
    res.checks.append(Check("frames diagnosed", float(dg.n_frames), float(n_conditions * repeats),
                            "frames", at_least=True))
    res.checks.append(Check("verdict names the hidden wobble (1 = yes)",
                            float(dg.verdict == "missing_effect" and top == "wobble"), 1.0,
                            at_least=True))
    _mesh_case(res, width, height, smoke=smoke)
    return res


def _mesh_case(res: Result, width: int, height: int, *, smoke: bool) -> None:
    import open3d as o3d

    from tofeval.effects.indirect import indirect_map
    from tofeval.fit.diagnose import diagnose
    from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set
    from tofeval.sim.scenes_multipath import corner, floor_and_wall

    scenes = {"fw1.ply": floor_and_wall(wall_distance_m=1.0, camera_height_m=0.1),
              "fw2.ply": floor_and_wall(wall_distance_m=1.8, camera_height_m=0.1),
              "corner.ply": corner(distance_m=1.2)}
    with tempfile.TemporaryDirectory(prefix="tofeval-bench-") as tmp:
        base = Path(tmp)
        for name, scene in scenes.items():
            o3d.io.write_triangle_mesh(str(base / name), scene.mesh)
        model = camera_config(width, height, kind="flood", effects=("noise", "multipath"))
        design = DesignConfig(kind="random", n_conditions=8, repeats=2, seed=1,
                              scene=tuple(scenes), reflectivity=(0.5, 0.8),
                              integration_time_us=(500.0, 1000.0), temperature_c=(25.0,))
        cfg = SetConfig(model=model, design=design, seed=0,
                        declared_emitter_offset_m=tuple(model.light.emitter_offset_m))
        t0 = time.perf_counter()
        mset = simulate_set(cfg, base / "mesh_set", overwrite=True, base=base)
        res.metrics["mesh_simulate_set_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        imap = indirect_map(mset.camera, scenes["fw1.ply"])
        res.metrics["mesh_indirect_map_s"] = time.perf_counter() - t0
        res.metrics["mesh_indirect_samples"] = float(imap.samples[0] * imap.samples[1])
        t0 = time.perf_counter()
        dg = diagnose(mset, effects=("noise", "parallax"))
        res.metrics["mesh_diagnose_s"] = time.perf_counter() - t0
    top = dg.top.effect if dg.top is not None else ""
    res.notes.append(f"mesh set: verdict {dg.verdict!r}, top candidate {top!r}, "
                     f"albedo {dg.ranking[0].parameters.get('albedo', float('nan')):.3f}")
    res.checks.append(Check("mesh set: verdict names the hidden multipath (1 = yes)",
                            float(dg.verdict == "missing_effect" and top == "multipath"), 1.0,
                            at_least=True))

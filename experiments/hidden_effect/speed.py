"""How fast is ``diagnose``? 200 frames of the default 320 x 240 camera (issue 5: under 30 s).

``python experiments/hidden_effect/speed.py [spots|flood] [OUT]`` simulates the set once (100
conditions x 2 frames, temperature drift hidden) into OUT (default ``results/speed_<mode>``),
then times reading + processing + diagnosing it and prints wall and CPU seconds per stage.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def make(kind: str, out: Path):
    from tofeval.config import EffectsConfig, TofConfig
    from tofeval.sets.format import read_set
    from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set

    if (out / "camera.json").is_file():
        return read_set(out)
    cfg = TofConfig().with_light(kind)
    cfg = cfg.model_copy(update={"effects": EffectsConfig(enabled=("noise", "temperature_drift"))})
    design = DesignConfig(kind="random", n_conditions=100, repeats=2,
                          distance_m=(0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0),
                          temperature_c=(15.0, 25.0, 35.0, 45.0),
                          integration_time_us=(300.0, 600.0, 1000.0),
                          reflectivity=(0.4, 0.6, 0.8), ambient_w_m2=(0.0, 2.0))
    return simulate_set(SetConfig(model=cfg, design=design, seed=1), out)


def main(kind: str = "spots", out: str | None = None) -> dict:
    out_path = Path(out or f"results/speed_{kind}")
    make(kind, out_path)
    w0, c0 = time.perf_counter(), time.process_time()
    from tofeval.fit.diagnose import diagnose
    from tofeval.fit.noise_floor import noise_floor, screen
    from tofeval.fit.points import points_table

    w1, _c1 = time.perf_counter(), time.process_time()
    pts = points_table(out_path)
    w2, _c2 = time.perf_counter(), time.process_time()
    pts, nf = screen(pts, noise_floor(pts))
    d = diagnose(None, effects="noise", points=pts, noise=nf)
    w3, c3 = time.perf_counter(), time.process_time()
    res = {"mode": kind, "frames": d.n_frames, "points": d.n_points, "verdict": d.verdict,
           "top": d.ranking[0].effect, "import_s": w1 - w0, "points_s": w2 - w1,
           "diagnose_s": w3 - w2, "total_s": w3 - w0, "cpu_s": c3 - c0}
    print(" ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()))
    return res


if __name__ == "__main__":
    main(*sys.argv[1:3])

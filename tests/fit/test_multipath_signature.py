"""The multipath candidate is the one-bounce ray cast of the set's own meshes (issue 20, item 1).

- ``bias_m`` is the phase of direct + indirect light: for one indirect path of relative
  amplitude r and extra phase theta, ``c / (4 pi f) atan2(r sin theta, 1 + r cos theta)``.
- A flood set of floor/wall and corner meshes with the one-bounce light hidden: ``multipath``
  ranked first, ``missing_effect``, the albedo factor within 5 % of 1 (the set's reflectivity
  column is the truth; the simulator samples the sources at its default grid, the signature
  at the converged one), the residual after adding it within 1.1x the noise floor.
- The same meshes without the bounce: ``consistent``.
- A set of planes: multipath is not identifiable and the diagnosis says why.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import c

from tofeval.config import CameraConfig, EffectsConfig, LightConfig, TofConfig
from tofeval.effects.indirect import bias_m, bias_slope
from tofeval.fit.compare import compare
from tofeval.fit.diagnose import diagnose
from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set


def test_bias_is_the_phase_of_direct_plus_indirect_light():
    f = np.array([100e6, 80e6])
    r, theta = 0.3, 0.7
    rho = r * np.exp(1j * theta) * np.ones(2)
    want = c / (4 * np.pi * f) * np.arctan2(r * np.sin(theta), 1 + r * np.cos(theta))
    np.testing.assert_allclose(bias_m(rho, f, 1.0), want, rtol=1e-12)
    np.testing.assert_allclose(bias_m(rho, f, 0.0), 0.0, atol=1e-15)
    # the slope is the derivative in the albedo factor (central difference)
    h = 1e-6
    num = (bias_m(rho, f, 0.5 + h) - bias_m(rho, f, 0.5 - h)) / (2 * h)
    np.testing.assert_allclose(bias_slope(rho, f, 0.5), num, rtol=1e-6)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    import open3d as o3d

    from tofeval.sim.scenes_multipath import corner, floor_and_wall

    base = tmp_path_factory.mktemp("mp_scenes")
    for name, sc in [("fw1.ply", floor_and_wall(wall_distance_m=1.0, camera_height_m=0.1)),
                     ("fw2.ply", floor_and_wall(wall_distance_m=1.8, camera_height_m=0.1)),
                     ("corner.ply", corner(distance_m=1.2))]:
        o3d.io.write_triangle_mesh(str(base / name), sc.mesh)
    return base


def _set(out, scenes_dir, hidden: tuple[str, ...], scene=("fw1.ply", "fw2.ply", "corner.ply")):
    w, h = 64, 48
    cam = CameraConfig(width_px=w, height_px=h, fx_px=228.7 * w / 320, fy_px=228.8 * w / 320,
                       cx_px=(w - 1) / 2, cy_px=(h - 1) / 2)
    model = TofConfig(camera=cam, light=LightConfig(kind="flood", optical_power_w=1.0),
                      effects=EffectsConfig(enabled=("noise", *hidden)))
    design = DesignConfig(kind="random", n_conditions=8, repeats=2, seed=1, scene=scene,
                          reflectivity=(0.5, 0.8), integration_time_us=(500.0, 1000.0),
                          temperature_c=(25.0,))
    cfg = SetConfig(model=model, design=design, declared_emitter_offset_m=(0.02, 0.0, 0.0))
    return simulate_set(cfg, out, overwrite=True, base=scenes_dir)


def test_hidden_one_bounce_light_is_found_and_fitted(tmp_path, scenes):
    mset = _set(tmp_path / "mp", scenes, ("multipath",))
    d = diagnose(mset, effects="noise,parallax")
    top = d.ranking[0]
    assert top.effect == "multipath" and d.verdict == "missing_effect", d.message
    assert top.explained_fraction > 0.9, top
    assert top.parameters["albedo"] == pytest.approx(1.0, abs=0.05), top.parameters
    sampling = d.comparison.points.attrs["indirect_sampling"]
    assert set(sampling) == {"scenes/fw1.ply", "scenes/fw2.ply", "scenes/corner.ply"}
    assert all(s["converged"] for s in sampling.values()), sampling
    after = compare(mset, effects=["noise", "parallax", "multipath"],
                    points=d.comparison.points, noise=d.comparison.noise)
    assert after.fit.converged
    assert after.residual_rms_m < 1.1 * after.noise_floor_m, (after.residual_rms_m,
                                                              after.noise_floor_m)
    assert d.residual_rms_m > 2.5 * d.noise_floor_m  # the bounce was well above the floor


def test_the_same_meshes_without_the_bounce_are_consistent(tmp_path, scenes):
    d = diagnose(_set(tmp_path / "clean", scenes, ()), effects="noise,parallax")
    assert d.verdict == "consistent", d.message


def test_planes_cannot_test_multipath_and_the_diagnosis_says_so(tmp_path, scenes):
    mset = _set(tmp_path / "planes", scenes, (), scene=("plane",))
    d = diagnose(mset, effects="noise")
    (mp,) = [s for s in d.ranking if s.effect == "multipath"]
    assert not mp.identifiable
    assert "scenes/" in mp.note and "plane" in mp.note, mp.note
    assert mp.to_json()["note"] == mp.note

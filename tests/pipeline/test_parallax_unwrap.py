"""Parallax-assisted unwrapping: exact triangulation, exact unwrapping of noise-free spots far
beyond one wrap, and fewer gross errors than dual frequency at equal total exposure."""

import numpy as np
import pytest
from multipath_helpers import small_config
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.errors import InputError
from tofeval.pipeline.parallax_unwrap import parallax_unwrap, triangulate
from tofeval.sim.light import spot_directions

F_HZ = 100e6


def _synthetic(t_true, *, e=(0.02, 0.0, 0.0), sigma_px=0.0, seed=0, width=320, height=240):
    """Lattice spots landing at ranges ``t_true`` (one per lattice spot); exact phases."""
    cfg = small_config("spots", width=width, height=height)
    intr = cfg.camera.intrinsics()
    dirs = spot_directions(cfg.light.spots)
    e = np.asarray(e, dtype=np.float64)
    # the lit point on each emitter ray whose camera range is t: solve |e + s d| = t
    ed = dirs @ e
    s = -ed + np.sqrt(ed**2 - e @ e + t_true**2)
    x = e + s[:, None] * dirs
    u, v = intr.project(x)
    rng = np.random.default_rng(seed)
    u = u + sigma_px * rng.standard_normal(u.shape)
    v = v + sigma_px * rng.standard_normal(v.shape)
    path = np.linalg.norm(x - e, axis=1) + np.linalg.norm(x, axis=1)
    phase = np.mod(2 * np.pi * F_HZ * path / SPEED_OF_LIGHT, 2 * np.pi)
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    return phase[inside], u[inside], v[inside], np.linalg.norm(x, axis=1)[inside], intr, dirs, e


def test_triangulation_is_exact():
    e = np.array([0.02, 0.01, 0.0])
    rng = np.random.default_rng(1)
    x = rng.uniform([-1, -1, 0.3], [1, 1, 6], (50, 3))
    r = x / np.linalg.norm(x, axis=1, keepdims=True)
    d = (x - e) / np.linalg.norm(x - e, axis=1, keepdims=True)
    t, s = triangulate(r, d, e)
    assert np.allclose(t, np.linalg.norm(x, axis=1), rtol=1e-9)
    assert np.allclose(s, np.linalg.norm(x - e, axis=1), rtol=1e-9)


@pytest.mark.parametrize("t_m", [0.3, 1.0, 2.7, 4.4, 6.1])
def test_noise_free_spots_unwrap_exactly(t_m):
    # one wrap at 100 MHz is 1.5 m of range: up to four wraps here, no second frequency
    phase, u, v, t_true, intr, dirs, e = _synthetic(np.full(80, t_m))
    out = parallax_unwrap(phase, u, v, frequency_hz=F_HZ, intrinsics=intr, emitter_offset_m=e,
                          directions=dirs)
    assert np.all(out.n_candidates >= 1)
    assert np.allclose(out.radial_m, t_true, atol=1e-6)
    assert np.array_equal(out.lattice_index, np.flatnonzero(
        _in_image(np.full(80, t_m))))


def _in_image(t_true):
    cfg = small_config("spots", width=320, height=240)
    intr = cfg.camera.intrinsics()
    dirs = spot_directions(cfg.light.spots)
    e = np.array([0.02, 0.0, 0.0])
    ed = dirs @ e
    s = -ed + np.sqrt(ed**2 - e @ e + t_true**2)
    u, v = intr.project(e + s[:, None] * dirs)
    return (u >= 0) & (u <= 319) & (v >= 0) & (v <= 239)


def test_position_noise_sets_the_range():
    # coarse sigma_t = t^2 / (f |e|) sigma_u: with 0.1 px, 1.5 m wraps stay safe to ~5 m
    rng = np.random.default_rng(2)
    t = rng.uniform(0.3, 4.5, 80)
    phase, u, v, t_true, intr, dirs, e = _synthetic(t, sigma_px=0.1, seed=3)
    out = parallax_unwrap(phase, u, v, frequency_hz=F_HZ, intrinsics=intr, emitter_offset_m=e,
                          directions=dirs, position_sigma_px=0.1)
    gross = np.abs(out.radial_m - t_true) > 0.25
    assert gross.mean() <= 0.02
    pred = t_true**2 / (intr.fx * 0.02) * 0.1  # at the true range; the stated one is at t_c
    assert np.allclose(out.sigma_coarse_m[~gross], pred[~gross], rtol=0.5)
    coarse_z = (out.coarse_m - t_true)[~gross] / out.sigma_coarse_m[~gross]
    assert 0.5 < np.std(coarse_z) < 1.6  # the stated precision is the real one


def test_bad_input():
    phase, u, v, _, intr, dirs, e = _synthetic(np.full(80, 1.0))
    with pytest.raises(InputError, match="emitter_offset_m"):
        parallax_unwrap(phase, u, v, frequency_hz=F_HZ, intrinsics=intr,
                        emitter_offset_m=np.zeros(3),
                        directions=dirs)
    with pytest.raises(InputError, match="shape"):
        parallax_unwrap(phase[:-1], u, v, frequency_hz=F_HZ, intrinsics=intr, emitter_offset_m=e,
                        directions=dirs)
    out = parallax_unwrap(np.full(3, np.nan), u[:3], v[:3], frequency_hz=F_HZ, intrinsics=intr,
                          emitter_offset_m=e, directions=dirs)
    assert np.all(np.isnan(out.radial_m)) and np.all(out.lattice_index == -1)
    far = parallax_unwrap(phase[:3], u[:3] + 500, v[:3], frequency_hz=F_HZ,
                          intrinsics=intr, emitter_offset_m=e, directions=dirs)
    assert np.all(far.n_candidates == 0) and np.all(np.isnan(far.radial_m))


def test_beats_dual_frequency_at_equal_exposure_in_the_simulator():
    # a wall at 7 m: dual frequency (100/80 MHz, combined range 7.49 m) wraps for part of it
    # and runs at low SNR; one frequency at twice the integration time unwraps by parallax
    from tofeval.studies.multipath import MultipathExperimentConfig, Shared, parallax_task

    model = small_config("spots", effects=("noise", "saturation", "parallax", "multipath"),
                         width=160, height=120)
    cfg = MultipathExperimentConfig(experiment={"name": "t"}, model=model,
                                    multipath={"parallax": {"frames": 2, "distances_m": (7.0,)}})
    shared = Shared({"spots": model.with_light("spots")}, cfg.multipath)
    row = parallax_task(shared, {"distance_m": 7.0}, np.random.SeedSequence(5))
    assert row["single_points"] > 100 and row["dual_points"] > 100
    assert row["single_parallax_gross_rate"] < 0.05
    assert row["dual_gross_rate"] > 0.2
    # and the single frequency's precision is no worse (twice the exposure, one phase)
    assert row["single_parallax_rms_good_m"] < row["dual_rms_good_m"]

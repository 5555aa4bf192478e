"""Issue 2, 'what it must show': noise-free geometry and spot finding, simulator -> pipeline."""

import numpy as np
import pytest
from pipeline_synth import seen_surface_points, truth_subset
from scipy.constants import c

from metrics import fit_plane
from tofeval.conditions import Conditions
from tofeval.config import EffectsConfig, TofConfig
from tofeval.device import Device
from tofeval.pipeline.frame import process_frame, radial_errors
from tofeval.sim.simulate import Simulator, auto_exposure

DISTANCES_M = (0.2, 0.45, 0.9, 1.6, 2.5, 3.3, 4.0)


def _ideal(kind, **updates):
    # noise-free: no noise, no saturation, no wobble, no drift; the emitter offset stays (parallax)
    # and a long maximum exposure, so that even 4 m is well lit: this test is about geometry
    from tofeval.config import ExposureConfig

    cfg = TofConfig(effects=EffectsConfig(enabled=("parallax",)),
                    exposure=ExposureConfig(integration_time_max_s=0.05)).with_light(kind)
    return cfg.model_copy(update=updates)


def _frame(sim, cond):
    _, cond = auto_exposure(sim, cond)
    return sim.frame(cond, seed=0), cond


@pytest.mark.parametrize("distance_m", DISTANCES_M)
def test_flood_plane_recovered_at_every_valid_pixel(distance_m):
    cfg = _ideal("flood")
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    frame, cond = _frame(sim, Conditions(distance_m=distance_m))
    res = process_frame(frame.raw, dev, config=cfg.pipeline)
    err = radial_errors(res, dev, sim.scene_for(cond))
    assert res.valid.mean() > 0.8  # the field of illumination covers most of the sensor
    assert np.nanmax(np.abs(err)) < 1e-6


def test_tilted_plane_stays_flat_and_radial_is_not_z():
    cfg = _ideal("flood")
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    frame, _cond = _frame(sim, Conditions(distance_m=1.4, tilt_x_deg=25.0, tilt_y_deg=-35.0))
    res = process_frame(frame.raw, dev, config=cfg.pipeline)
    pts = res.xyz[res.valid]
    _, _, resid = fit_plane(pts)
    assert np.sqrt(np.mean(resid**2)) < 1e-6
    # the classic mistake: taking the radial distance for z bends the plane by centimetres
    rays = dev.intrinsics.pixel_rays[res.valid]
    wrong = rays / rays[:, 2:3] * res.radial_m[res.valid][:, None]
    _, _, resid_wrong = fit_plane(wrong)
    assert np.sqrt(np.mean(resid_wrong**2)) > 1e-2


# The default lattice (pitch 4.6 px, spot sigma ~1.1 px) puts 1e-4 of each neighbour's light on a
# spot's peak pixel: a real crosstalk of up to ~20 um at 4 m (neighbours differ in path). The
# exactness check uses a lattice whose neighbours are 9 px apart (crosstalk below 1e-12); spot
# finding is checked on both.
SPARSE = {"rows": 24, "cols": 32, "pitch_x_deg": 2.2, "pitch_y_deg": 2.2}


@pytest.mark.parametrize("lattice", ["default", "sparse"])
@pytest.mark.parametrize("distance_m", DISTANCES_M)
def test_every_spot_found_exactly_once_and_ranged_exactly(distance_m, lattice):
    cfg = _ideal("spots")
    if lattice == "sparse":
        light = cfg.light.model_copy(update={"spots": cfg.light.spots.model_copy(update=SPARSE)})
        cfg = cfg.model_copy(update={"light": light})
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    frame, cond = _frame(sim, Conditions(distance_m=distance_m))
    res = process_frame(frame.raw, dev, config=cfg.pipeline)
    truth = frame.spots
    inside = truth.in_image(dev.intrinsics, margin_px=1.5)
    ambiguous = truth.in_image(dev.intrinsics, margin_px=0.0) & ~inside  # near the edge
    tu, tv = truth.u[inside], truth.v[inside]
    # match detections to true spot images
    d2 = (res.u[:, None] - tu[None]) ** 2 + (res.v[:, None] - tv[None]) ** 2
    nearest = np.argmin(d2, axis=1)
    dist_px = np.sqrt(d2[np.arange(len(res.u)), nearest])
    near_edge = np.zeros(len(res.u), bool)
    if ambiguous.any():
        ea = (res.u[:, None] - truth.u[ambiguous][None]) ** 2 + (
            res.v[:, None] - truth.v[ambiguous][None]) ** 2
        near_edge = ea.min(axis=1) < dist_px**2
    matched = ~near_edge
    assert np.all(dist_px[matched] < 0.05), "a detection that is not a spot"
    counts = np.bincount(nearest[matched], minlength=inside.sum())
    assert np.all(counts == 1), f"{(counts == 0).sum()} spots missed, {(counts > 1).sum()} doubled"
    # the phase gives exactly the half light path of the surface point the peak pixel sees
    # (docs/physics.md section 5.1: imaged at q = c + w (x_bar - c), not at the spot's centre c;
    # wrapped at the highest frequency) ...
    assert res.valid[matched].all()
    j = np.flatnonzero(inside)[nearest[matched]]
    y = seen_surface_points(truth_subset(truth, j), res.row[matched], res.col[matched],
                            dev.intrinsics, sim.scene_for(cond))
    e = np.asarray(dev.emitter_offset_m)
    half_path = 0.5 * (np.linalg.norm(y - e, axis=1) + np.linalg.norm(y, axis=1))
    f0 = dev.frequencies_hz[0]
    d_amb = c / (2 * f0)
    from_phase = c * res.phase_rad[0][matched] / (4 * np.pi * f0)
    wrapped = (from_phase - half_path + d_amb / 2) % d_amb - d_amb / 2
    np.testing.assert_allclose(wrapped, 0.0, atol=1e-6 if lattice == "sparse" else 5e-5)
    # ... the two frequencies unwrap it without a gross error, and the 3D point lies at that
    # surface point, up to the sub-pixel position's error (0.05 px here) times range / focal
    # length
    lateral = np.linalg.norm(res.xyz[matched] - y, axis=1)
    r = np.linalg.norm(y, axis=1)
    assert np.all(lateral < 0.05 * r / cfg.camera.fx_px + 1e-6)


def test_spot_image_moves_as_f_b_over_z_in_detections():
    cfg = _ideal("spots")
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    fx, cx = cfg.camera.fx_px, cfg.camera.cx_px
    b = cfg.light.emitter_offset_m[0]
    from tofeval.sim.light import spot_directions

    dirs = spot_directions(cfg.light.spots)
    centre = np.argmin(np.abs(dirs[:, 0]) + np.abs(dirs[:, 1]) + (dirs[:, 0] < 0))
    u_inf = cx + fx * dirs[centre, 0] / dirs[centre, 2]
    v_inf = cfg.camera.cy_px + cfg.camera.fy_px * dirs[centre, 1] / dirs[centre, 2]
    for z in DISTANCES_M:
        frame, _ = _frame(sim, Conditions(distance_m=z))
        res = process_frame(frame.raw, dev, config=cfg.pipeline)
        pred_u = u_inf + fx * b / z
        k = np.argmin((res.u - pred_u) ** 2 + (res.v - v_inf) ** 2)
        assert abs(res.u[k] - pred_u) < 0.5
        assert abs(res.v[k] - v_inf) < 0.5

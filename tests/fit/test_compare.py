"""compare: the point table is exact on noise-free data, the noise floor matches Monte Carlo,
the fit recovers parameters within their uncertainties, failing bins mark the missing effect."""

import json

import numpy as np
from fit_battery import design, make_set, model
from scipy.constants import c

from tofeval.fit.binning import residual_bins
from tofeval.fit.compare import compare
from tofeval.fit.least_squares import fit_model, nuisance_term
from tofeval.fit.noise_floor import noise_floor
from tofeval.fit.points import points_table
from tofeval.sets.simulate import DesignConfig, SetConfig, simulate_set


def test_points_table_is_exact_on_noise_free_bistatic_data(tmp_path):
    # no noise, an emitter offset declared in camera.json (parallax on in the model), tilted
    # planes and an internal delay: the residual of every point is zero to float rounding
    cfg = SetConfig(model=model("flood", ["parallax"],
                                {"parallax": {"offset_m": (0.03, -0.01, 0.0)}}),
                    design=DesignConfig(kind="factorial", repeats=1, distance_m=(0.6, 1.1),
                                        tilt_x_deg=(0.0, 20.0), delay_ns=(0.0, 1.3),
                                        integration_time_us=(800.0,)))
    mset = simulate_set(cfg, tmp_path / "s")
    assert mset.camera.emitter_offset_m == (0.03, -0.01, 0.0)
    pts = points_table(mset)
    assert len(pts) > 0.9 * 8 * 2 * mset.camera.width * mset.camera.height
    assert np.max(np.abs(pts["residual_m"])) < 1e-6
    # measured distance_m is the radial range along the ray (bistatic inverse), = ideal here
    np.testing.assert_allclose(pts["distance_m"], pts["model_distance_m"], atol=2e-6)
    wrapped = np.mod(pts["model_phase_rad"] - pts["phase_rad"] + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(wrapped)) < 1e-6 * 4 * np.pi * 100e6 / c
    for col in ("capture_distance_m", "temperature_c", "integration_time_us", "delay_ns",
                "tilt_x_deg", "amplitude_smooth_dn", "neighbour_delta_m", "repeat_group"):
        assert col in pts


def test_spot_points_follow_the_spots(tmp_path):
    mset = make_set(tmp_path / "s", kind="spots", n_conditions=4, repeats=1)
    pts = points_table(mset)
    per_frame = pts.groupby(["capture_index", "frequency_index"]).size()
    assert per_frame.min() > 90  # nearly all of the 9 x 12 lattice, in every frame
    assert np.mean(pts["u"] != np.round(pts["u"])) > 0.8  # sub-pixel positions, not centres
    assert np.abs(pts["residual_m"]).median() < 0.01


def test_noise_floor_from_repeats_matches_monte_carlo(tmp_path):
    # one condition, 12 repeats: the per-pixel scatter over the repeats is the truth; the
    # amplitude-binned estimate must agree within its statistical error (~2 %)
    mset = make_set(tmp_path / "s", n_conditions=1, repeats=12, distance_m=(0.9,),
                    integration_time_us=(500.0,), reflectivity=(0.7,), temperature_c=(25.0,),
                    ambient_w_m2=(0.0,))
    pts = points_table(mset)
    nf = noise_floor(pts)
    assert nf.source == "repeats"
    sd = pts.groupby(["row", "col", "frequency_index"]).residual_m.transform("std")
    ratio = nf.sigma_m / sd.to_numpy()
    # per pixel: std of 12 has 21 % error; the median over 2400 pixel-frequencies ~0.5 %
    assert abs(np.median(ratio) - 1) < 0.05
    assert abs(nf.rms_m / np.sqrt(np.mean(sd**2)) - 1) < 0.03


def test_noise_floor_without_repeats_falls_back_to_neighbours(tmp_path):
    mset = make_set(tmp_path / "s", n_conditions=3, repeats=1)
    nf = noise_floor(points_table(mset))
    assert nf.source == "neighbours" and nf.within_dof == 0
    assert "no repeated frames" in nf.note
    mset2 = make_set(tmp_path / "r", n_conditions=3, repeats=2)
    nf2 = noise_floor(points_table(mset2))
    # a noise-only set: the neighbour estimate agrees with the repeat estimate within 10 %
    assert abs(nf.rms_m / nf2.rms_m - 1) < 0.1


def test_fit_recovers_temperature_coefficient_within_its_uncertainty(tmp_path):
    k_true = 0.004
    mset = make_set(tmp_path / "s", {"temperature_drift": k_true})
    c_with = compare(mset, effects="noise,temperature_drift")
    k = c_with.parameters["temperature_drift"]["k_t_m_per_c"]
    sk = c_with.uncertainties["temperature_drift"]["k_t_m_per_c"]
    assert 0 < sk < 1e-4
    assert abs(k - k_true) < 4 * sk
    assert c_with.residual_rms_m < 1.05 * c_with.noise_floor_m
    assert abs(c_with.chi2_per_dof - 1) < 0.03
    # without it, the residual is far above the floor and the temperature bins fail
    c_without = compare(mset, effects="noise", points=c_with.points, noise=c_with.noise)
    assert c_without.residual_rms_m > 5 * c_without.noise_floor_m
    failing = set(c_without.failing_bins["variable"])
    assert "temperature_c" in failing
    assert not c_with.bins.query("variable == 'temperature_c'")["failing"].any()


def test_failing_bins_use_three_standard_errors():
    import pandas as pd

    rng = np.random.default_rng(0)
    n = 20000
    pts = pd.DataFrame({"temperature_c": rng.choice([10.0, 20.0, 30.0], n),
                        "frequency_hz": 100e6, "amplitude_dn": 100.0, "row": 0, "col": 0,
                        "capture_distance_m": 1.0, "model_distance_m": 1.0})
    sigma = np.full(n, 0.002)
    r = rng.normal(0, 0.002, n) + np.where(pts.temperature_c == 30.0, 0.0002, 0.0)
    bins = residual_bins(pts, r, sigma, variables=["temperature_c"])
    se = 0.002 / np.sqrt(n / 3)
    assert np.allclose(bins["standard_error_m"], se, rtol=0.05)
    assert bins.set_index("bin").loc["30.0", "failing"]  # 0.2 mm = 5.8 standard errors


def test_gauss_newton_recovers_a_large_hidden_baseline(tmp_path):
    # camera.json says the emitter is at the lens; it sits 0.3 m to the side (far beyond the
    # second-order expansion): Gauss-Newton finds it and the residual falls to the floor
    mset = make_set(tmp_path / "s", {"parallax": 0.3})
    cmp = compare(mset, effects="noise,parallax")
    assert abs(cmp.parameters["parallax"]["delta_e_x_m"] - 0.3) < 0.005
    assert cmp.residual_rms_m < 1.05 * cmp.noise_floor_m


def test_compare_json_has_the_issue_keys(tmp_path):
    mset = make_set(tmp_path / "s", n_conditions=4)
    doc = compare(mset, effects="noise").to_json()
    for key in ("set", "model_effects", "parameters", "residual_rms_m", "noise_floor_m",
                "chi2_per_dof", "failing_bins"):
        assert key in doc
    json.dumps(doc, allow_nan=False)  # strict JSON
    assert doc["model_effects"] == ["noise"]
    assert set(doc["parameters"]["nuisance"]) == {"offset_m_f0", "scale_f0", "offset_m_f1",
                                                  "scale_f1"}


def test_nan_free_fit_on_a_degenerate_model(tmp_path):
    # a covariate that does not vary (one temperature) makes its columns collinear with the
    # offsets: the fit stays finite and gives the column zero weight
    mset = make_set(tmp_path / "s", n_conditions=3, temperature_c=(25.0,))
    pts = points_table(mset)
    nf = noise_floor(pts)
    from tofeval.fit.compare import resolve_effects
    from tofeval.fit.least_squares import effect_terms

    terms = [nuisance_term(pts), *effect_terms(pts, resolve_effects("temperature_drift"))]
    fit = fit_model(pts, nf.sigma_m, terms)
    assert np.all(np.isfinite(fit.residual_m))
    assert np.isfinite(fit.chi2_per_dof)
    assert design(0).n_conditions == 12


def test_spot_points_carry_the_global_light_between_the_spots(tmp_path):
    """A uniform background phasor G added to every pixel of a noise-free spot set shows up in
    ``global_re/global_im`` as exactly G over the spot's own amplitude at the point's MODEL phase
    (the plane estimator is exact on a uniform background; the spots' own tails are what the set
    without G reports; the measured phase, which carries the point's noise, is not used)."""
    from tofeval.sets.format import write_set

    clean = simulate_set(SetConfig(model=model("spots", []), design=design(n_conditions=3,
                                                                          repeats=1)),
                         tmp_path / "clean")
    g = 150.0 * np.exp(1j * 2.1)  # I + iQ of the added light per pixel, DN
    theta = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    add = (np.abs(g) / 2) * np.cos(np.angle(g) - theta)  # S_k += |g|/2 cos(psi - theta_k)
    frames = [clean.frame(i).astype(np.float64) + add[None, :, None, None]
              for i in range(len(clean))]
    lit = write_set(tmp_path / "lit", clean.camera, clean.captures, frames)
    keys = ["capture_index", "frequency_index", "row", "col"]
    a, b = points_table(clean), points_table(lit)
    assert {"global_re", "global_im"} <= set(b.columns)
    both = a.merge(b, on=keys, suffixes=("_0", "_g"))
    assert len(both) > 0.9 * len(a)
    # each set's own model phase: the ray of a spot follows the spot width read off each image
    # (docs/physics.md section 5.1), which the background changes a little
    z0 = 2 * both["amplitude_dn_0"] * np.exp(1j * both["model_phase_rad_0"])
    zg = 2 * both["amplitude_dn_g"] * np.exp(1j * both["model_phase_rad_g"])
    rho0 = both["global_re_0"] + 1j * both["global_im_0"]
    rho = both["global_re_g"] + 1j * both["global_im_g"]
    ok = np.isfinite(rho) & np.isfinite(rho0)
    assert ok.mean() > 0.9
    # a spot centred half way between two pixels keeps one of them by a tie that G can break:
    # its neighbours' between-spot pixels then differ, and so does their estimate (not G's
    # doing). Those few are left out: within 2 pitches of a spot whose pixel differs.
    ka = a[["capture_index", "row", "col"]].drop_duplicates()
    kb = b[["capture_index", "row", "col"]].drop_duplicates()
    flip = ka.merge(kb, how="outer", indicator=True).query("_merge != 'both'")
    first = a[(a["capture_index"] == 0) & (a["frequency_index"] == 0)]
    uv = first[["u", "v"]].to_numpy()
    pitch = np.median(np.sort(np.hypot(*(uv[:, None, :] - uv[None, :, :]).transpose(2, 0, 1)),
                              axis=1)[:, 1])
    for cap, grp in flip.groupby("capture_index"):
        near = np.hypot(both["row"].to_numpy()[:, None] - grp["row"].to_numpy()[None, :],
                        both["col"].to_numpy()[:, None] - grp["col"].to_numpy()[None, :])
        ok &= ~((both["capture_index"].to_numpy() == cap) & (near.min(axis=1) < 2 * pitch))
    assert ok.mean() > 0.6
    # (G + tails) / (|Z_g| e^{i phi_model}), with the tails the clean set's rho0 |Z0| e^{i phi}
    err = (rho - (g + rho0 * z0) / zg)[ok]
    # exact but for the point's model phase against the spot pixel's own (the sub-pixel ray's
    # path, not the peak pixel's: ~1e-5 rad), which enters the two sets' tails differently
    slip = np.max(np.abs(np.angle(np.exp(1j * (both["phase_rad_0"] - both["model_phase_rad_0"])))))
    assert slip < 1e-4
    assert np.max(np.abs(err)) < (1e-6 + 10 * slip) * np.max(np.abs(g / zg[ok]))
    assert np.median(np.abs(g / zg[ok])) > 0.01  # the added light is not negligible


def test_wobble_moves_with_the_fitted_temperature_delay(tmp_path):
    # The module's temperature delays the light before the demodulator, so the wobble is a
    # function of the delayed phase (0.63 rad at 100 MHz over this design's 45 degC). Fitted
    # together, both effects leave only noise and k_T is found within its uncertainty (5.0004
    # +- 0.0007 mm/degC); a wobble evaluated at the ideal phase left 5.9x the noise floor and
    # k_T at 4.725 +- 0.005 mm/degC.
    mset = make_set(tmp_path / "s", extra_effects=("wobble", "temperature_drift"),
                    n_conditions=16, repeats=2)
    cmp = compare(mset, effects="noise,wobble,temperature_drift")
    k = cmp.parameters["temperature_drift"]["k_t_m_per_c"]
    sk = cmp.uncertainties["temperature_drift"]["k_t_m_per_c"]
    assert abs(k - 0.005) < 4 * sk
    assert cmp.residual_rms_m < 1.05 * cmp.noise_floor_m
    assert abs(cmp.chi2_per_dof - 1) < 0.05

"""FPPN as a random effect: a per-pixel delay with row, column and twist structure (issue 20).

- ``structured_shrinkage`` recovers the variance components of a synthetic pattern within
  their Monte Carlo error, shrinks each part by its empirical-Bayes factor, and counts a few
  effective parameters for a pattern that is pure noise.
- A set whose fixed pattern is mostly row drivers and column readout at 0.1 and 0.2 noise
  sigmas per pixel: ``fppn`` ranked first at both, ``missing_effect`` at 0.2, the structure's
  sigmas recovered. (With one free offset per pixel and frequency, as before, fppn explained
  -68 % held out at 0.1 sigma and came behind lens_scatter; at 0.2 sigma the verdict was
  unexplained.)
"""

from __future__ import annotations

import numpy as np
import pytest
from fit_battery import make_set, noise_sigma_m

from tofeval.effects.random_effects import structured_shrinkage
from tofeval.fit.compare import compare
from tofeval.fit.diagnose import diagnose


def _pattern(rng, h=60, w=80, tau_r=1.0, tau_c=0.5, tau_u=0.3, noise=0.4):
    rows, cols = np.divmod(np.arange(h * w), w)
    truth = (tau_r * rng.standard_normal(h))[rows] + (tau_c * rng.standard_normal(w))[cols] \
        + tau_u * rng.standard_normal(h * w)
    measured = truth + noise * rng.standard_normal(h * w)
    return rows, cols, truth, measured, np.full(h * w, 1.0 / noise**2)


def test_variance_components_are_recovered_and_each_part_shrunk():
    rows, cols, truth, measured, info = _pattern(np.random.default_rng(4))
    est = structured_shrinkage(rows, cols, measured, info)
    # 60 row effects of sigma 1: the sample sigma has a relative error ~1/sqrt(2 * 60) = 9 %
    assert est.row_sigma_m == pytest.approx(1.0, rel=0.3)
    assert est.col_sigma_m == pytest.approx(0.5, rel=0.3)  # 80 columns
    assert est.pixel_sigma_m == pytest.approx(0.3, rel=0.1)  # 4800 pixels, noise 0.4
    # the estimate beats the raw measurement: pixel parts shrink by 0.09 / (0.09 + 0.16)
    err_raw = np.sqrt(np.mean((measured - truth - np.mean(measured - truth)) ** 2))
    err_eb = np.sqrt(np.mean((est.offset_m - truth - np.mean(est.offset_m - truth)) ** 2))
    factor = 0.3**2 / (0.3**2 + 0.4**2)
    assert err_eb == pytest.approx(np.sqrt(factor) * 0.4, rel=0.1)  # the EB risk sqrt(f) * s
    assert err_eb < 0.8 * err_raw
    # effective parameters: every row and column (well measured) plus the pixels' factor
    assert est.k_effective == pytest.approx(2 + 60 + 80 + factor * 4800, rel=0.1)


def test_unseen_pixels_are_predicted_by_the_structure_to_their_own_sigma():
    """A spot set's held-out distance lands its spots on other pixels: the estimate fitted on
    half of the pixels predicts the other half by its rows and columns, missing only their own
    part (sigma 0.3) and the rows' and columns' estimation error."""
    rows, cols, truth, measured, info = _pattern(np.random.default_rng(7))
    seen = np.random.default_rng(8).random(rows.size) < 0.5
    est = structured_shrinkage(rows[seen], cols[seen], measured[seen], info[seen])
    err = est.predict(rows[~seen], cols[~seen]) - truth[~seen]
    err = err - err.mean()  # the constant is the fit's nuisance term
    # each row mean averages ~40 pixels (sigma sqrt(0.3^2 + 0.4^2) / sqrt(40) = 0.08), each
    # column ~30 (0.09): sqrt(0.3^2 + 0.08^2 + 0.09^2) = 0.32; 2400 pixels: +-2 %
    assert np.sqrt(np.mean(err**2)) == pytest.approx(0.32, rel=0.06)
    # without the structure (0 for an unseen pixel) the error is the whole pattern's
    assert np.std(truth[~seen]) > 3 * np.sqrt(np.mean(err**2))


def test_a_pattern_of_pure_noise_costs_a_few_parameters():
    rows, cols, _, _, info = _pattern(np.random.default_rng(5), tau_r=0, tau_c=0, tau_u=0)
    measured = 0.4 * np.random.default_rng(6).standard_normal(rows.size)
    est = structured_shrinkage(rows, cols, measured, info)
    assert est.k_effective < 40  # of 4800 pixels + 140 rows/columns
    assert np.std(est.offset_m) < 0.1 * 0.4


@pytest.mark.parametrize("scale", [0.1, 0.2])
def test_a_structured_pattern_below_the_noise_is_ranked_first(tmp_path, scale):
    sigma = noise_sigma_m("flood")
    params = {"sigma_m": 0.3 * scale * sigma, "row_sigma_m": scale * sigma,
              "col_sigma_m": scale * sigma}
    mset = make_set(tmp_path / "s", {}, extra_effects=("fppn",), extra_params={"fppn": params},
                    n_conditions=6, repeats=2)
    d = diagnose(mset, effects="noise")
    top = d.ranking[0]
    assert top.effect == "fppn", [(s.effect, s.explained_fraction) for s in d.ranking[:3]]
    if scale >= 0.2:
        assert d.verdict == "missing_effect", d.message
    # 24 rows / 32 columns of this camera: sample sigmas within ~35 % (1/sqrt(2 * 24) ~ 14 %
    # sampling, plus the noise of each row's mean)
    assert top.parameters["row_sigma_m"] == pytest.approx(scale * sigma, rel=0.35)
    assert top.parameters["col_sigma_m"] == pytest.approx(scale * sigma, rel=0.35)
    after = compare(mset, effects=["noise", "fppn"], points=d.comparison.points,
                    noise=d.comparison.noise)
    assert after.residual_rms_m < 1.02 * after.noise_floor_m

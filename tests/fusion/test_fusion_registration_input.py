"""Registration: bad input, non-convergence (warning + flag), NaN rows, and a Jacobian oracle."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from fusion_scene import Scene, room_corner_scene, spot_captures, spot_directions

import fusion as F
from fusion.stage_constrained import _PairProblem, _StageModel


@pytest.fixture(scope="module")
def small_pan():
    """5 captures of 40 x 30 spots, 1 deg pan steps: small and quick."""
    rng = np.random.default_rng(21)
    scene = Scene(room_corner_scene())
    dirs = spot_directions(40, 30, 1.5, 9.46)
    stage = F.RotationStage([0.0, 1.0, 0.0], [0.03, 0.0, -0.05])
    angles = np.arange(5) * 1.0
    clouds = spot_captures(scene, stage.poses(angles), dirs, sigma_m=0.002, rng=rng)
    return clouds, stage, angles


BACKENDS = [F.StageConstrained, F.Open3DMultiway]


@pytest.mark.parametrize("backend", BACKENDS)
def test_counts_must_match(backend, small_pan):
    clouds, stage, angles = small_pan
    with pytest.raises(ValueError, match="angles_deg has 4 angles but there are 5 captures"):
        backend().register(clouds, stage=stage, angles_deg=angles[:4])
    with pytest.raises(ValueError, match="prior_poses has 3 poses but there are 5 captures"):
        backend().register(clouds, stage.poses(angles[:3]))
    with pytest.raises(ValueError, match="prior_poses disagree"):
        backend().register(clouds, stage.poses(angles + 1.0), stage=stage, angles_deg=angles)
    with pytest.raises(ValueError, match="given together"):
        backend().register(clouds, stage=stage)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_or_all_nan_capture(backend, small_pan):
    clouds, stage, angles = small_pan
    empty = [*clouds[:2], np.zeros((0, 3)), *clouds[3:]]
    with pytest.raises(ValueError, match=r"clouds\[2\] has no finite point"):
        backend().register(empty, stage=stage, angles_deg=angles)
    nan = [*clouds[:4], np.full((100, 3), np.nan)]
    with pytest.raises(ValueError, match=r"clouds\[4\] has no finite point"):
        backend().register(nan, stage=stage, angles_deg=angles)
    with pytest.raises(ValueError, match=r"clouds\[1\] must have shape \(N, 3\)"):
        backend().register([clouds[0], clouds[1][:, :2]], stage=stage, angles_deg=angles[:2])


def test_nan_rows_are_ignored(small_pan):
    """Spots without signal (NaN rows) do not change the result."""
    clouds, stage, angles = small_pan
    holes = [np.vstack([c, np.full((7, 3), np.nan)]) for c in clouds]
    a = F.StageConstrained().register(clouds, stage=stage, angles_deg=angles)
    b = F.StageConstrained().register(holes, stage=stage, angles_deg=angles)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-12)


def test_stage_non_convergence_warns_and_flags(small_pan):
    clouds, stage, angles = small_pan
    with pytest.warns(F.FusionWarning, match="not converged.*outer iterations"):
        res = F.StageConstrained(max_outer_iterations=1, tolerance_m=1e-12).register(
            clouds, stage=stage, angles_deg=angles + np.array([0, 0.5, -0.4, 0.3, 0.6])
        )
    assert res.converged is False
    assert "fitness" in res.message and np.isfinite(res.poses).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_overlap_warns_and_returns_no_silent_cloud(backend, small_pan):
    clouds, stage, angles = small_pan
    far = [clouds[0], clouds[1] + [50.0, 0.0, 0.0]]  # the second capture is 50 m away
    with pytest.warns(F.FusionWarning, match="not converged"):
        res = backend().register(far, stage=stage, angles_deg=angles[:2])
    assert res.converged is False
    assert np.isfinite(res.poses).all()
    with pytest.raises(ValueError, match="did not converge"):
        F.merge(far, res, voxel_m=0.01)


def test_register_pair_non_convergence(small_pan):
    clouds, _, _ = small_pan
    with pytest.warns(F.FusionWarning, match="fitness 0.000"):
        pair = F.register_pair(clouds[0], clouds[1] + [50.0, 0.0, 0.0])
    assert pair.converged is False


def test_single_capture_is_its_prior(small_pan):
    clouds, stage, _ = small_pan
    res = F.StageConstrained().register(clouds[:1], stage=stage, angles_deg=[3.0])
    np.testing.assert_allclose(res.poses[0], stage.pose(3.0))
    assert res.converged


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("mode", ["camera_on_stage", "object_on_turntable"])
def test_jacobian_matches_finite_differences(symmetric, mode, monkeypatch):
    """Oracle: the analytic Jacobian (dense and sparse forms) against central differences."""
    rng = np.random.default_rng(8)
    n = 4
    stage = F.RotationStage([0.1, 1.0, -0.2], [0.05, 0.0, -0.1], mode=mode)
    model = _StageModel(
        stage, np.array([0.0, 7.0, 15.0, 31.0]), fit_axis_direction=True, fit_axis_point=True
    )
    pts = rng.normal(size=(n * 50, 3)) + np.array([0.0, 0.0, 2.0])
    nrm = rng.normal(size=pts.shape)
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    labels = np.repeat(np.arange(n), 50)
    bounds = np.arange(0, n * 50 + 1, 50)
    src = rng.integers(0, n * 50, 300)
    dst = (src + 50 * rng.integers(1, n, 300)) % (n * 50)  # another capture
    row = np.sort(rng.integers(0, 120, 300))
    row = np.unique(row, return_inverse=True)[1]
    col = np.concatenate([[-1], model.n_axis + np.arange(n - 1)])
    problem = _PairProblem(model, pts, nrm, bounds, labels, src, dst, row, col, symmetric=symmetric)
    x = rng.normal(0.0, 0.01, model.n_par)
    import fusion.stage_constrained as sc

    jac = problem.jacobian(x)
    assert isinstance(jac, np.ndarray)  # small problems take the dense form
    monkeypatch.setattr(sc, "_DENSE_JACOBIAN_MAX", 0)
    sparse_jac = problem.jacobian(x)
    assert not isinstance(sparse_jac, np.ndarray)
    np.testing.assert_allclose(sparse_jac.toarray(), jac, rtol=0, atol=1e-15)
    num = np.empty_like(jac)
    h = 1e-6
    for c in range(model.n_par):
        e = np.zeros(model.n_par)
        e[c] = h
        num[:, c] = (problem.residuals(x + e) - problem.residuals(x - e)) / (2 * h)
    # the tilt columns are exact at zero tilt and first order in it (here 0.01 rad): 2 % there
    np.testing.assert_allclose(jac[:, 4:], num[:, 4:], rtol=0, atol=1e-7)
    np.testing.assert_allclose(jac[:, :4], num[:, :4], rtol=0, atol=0.02 * np.abs(num[:, :4]).max())


@pytest.mark.parametrize("symmetric", [True, False])
def test_pair_terms_do_not_depend_on_the_chunk_size(symmetric, monkeypatch):
    """The per-pair arithmetic runs in chunks (cache-sized temporaries): any chunk size gives
    the same residuals and Jacobian, bit for bit (each pair's numbers are computed alone)."""
    import fusion.stage_constrained as sc

    rng = np.random.default_rng(9)
    n = 5
    model = _StageModel(F.RotationStage([0.0, 1.0, 0.1], [0.03, 0.0, -0.05]),
                        np.arange(n) * 2.0, fit_axis_direction=True, fit_axis_point=True)
    pts = rng.normal(size=(n * 40, 3)) + np.array([0.0, 0.0, 2.0])
    nrm = rng.normal(size=pts.shape)
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    labels = np.repeat(np.arange(n), 40)
    bounds = np.arange(0, n * 40 + 1, 40)
    src = np.sort(rng.integers(0, n * 40, 250))
    dst = (src + 40 * rng.integers(1, n, 250)) % (n * 40)
    row = np.unique(np.sort(rng.integers(0, 100, 250)), return_inverse=True)[1]
    col = np.concatenate([[-1], model.n_axis + np.arange(n - 1)])
    x = rng.normal(0.0, 0.01, model.n_par)
    out = []
    for chunk in (10**6, 7, 64):
        monkeypatch.setattr(sc, "_CHUNK", chunk)
        problem = _PairProblem(model, pts, nrm, bounds, labels, src, dst, row, col,
                               symmetric=symmetric)  # fmt: skip
        out.append((problem.residuals(x), problem.jacobian(x)))
    for res, jac in out[1:]:
        np.testing.assert_array_equal(res, out[0][0])
        np.testing.assert_array_equal(jac, out[0][1])


def test_correspondences_do_not_depend_on_the_chunk_size(small_pan, monkeypatch):
    """Candidate scoring runs over chunks of sources: the same pairs and rows for any chunk."""
    import fusion.stage_constrained as sc

    clouds, stage, angles = small_pan
    found = []
    for chunk in (10**6, 50):
        monkeypatch.setattr(sc, "_CHUNK", chunk)
        res = F.StageConstrained().register(clouds, stage=stage, angles_deg=angles)
        found.append(res)
    assert found[0].iterations == found[1].iterations
    np.testing.assert_array_equal(found[0].poses, found[1].poses)
    assert found[0].details["history"] == found[1].details["history"]


def test_open3d_backend_on_exact_prior_stays(small_pan):
    clouds, stage, angles = small_pan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = F.Open3DMultiway().register(clouds, stage=stage, angles_deg=angles)
    assert res.converged
    # started at the truth, the baseline stays within the noise-limited pose error
    # (2 mm range noise, ~500 spots per pair: ~0.1 mm; bound 2 mm)
    for t_est, t_true in zip(res.poses, stage.poses(angles), strict=True):
        assert np.abs(t_est - t_true)[:3, 3].max() < 2e-3


def test_angle_prior_holds_unmeasurable_angles_and_leaves_measured_ones(small_pan):
    """MAP prior of 0.2 deg: where the data measure the angles far better, it changes nothing."""
    clouds, stage, angles = small_pan
    free = F.StageConstrained(anchors_per_point=4).register(clouds, stage=stage, angles_deg=angles)
    tied = F.StageConstrained(anchors_per_point=4, angle_sigma_deg=0.2).register(
        clouds, stage=stage, angles_deg=angles)
    assert free.converged and tied.converged
    # the data measure these angles ~100x better than 0.2 deg: the prior moves them by < 1e-3 deg
    np.testing.assert_allclose(tied.angles_deg, free.angles_deg, rtol=0, atol=2e-3)
    with pytest.raises(ValueError, match="angle_sigma_deg"):
        F.StageConstrained(angle_sigma_deg=0.0)


class _Claims(F.Registration):
    """A back-end that returns given poses and calls them converged (a wrong gradient would)."""

    name = "claims"

    def __init__(self, poses):
        self.poses = poses

    def _register(self, clouds, prior, stage, angles_deg):
        return F.RegistrationResult(self.poses, True, 1.0, 0.0, 1, 0.0, self.name, "claims")


def test_a_fit_worse_than_its_prior_is_not_called_converged(small_pan):
    """``converged`` is checked with the leave-one-out surface RMS, a residual no back-end
    optimises: poses up to 8 deg off the truth, started from the true stage, are refused; the true
    poses pass and the figures are reported."""
    clouds, stage, angles = small_pan
    wrong = stage.poses(angles * 3.0)  # 0 to 8 deg off the truth
    with pytest.warns(F.FusionWarning, match="agree less than at the prior"):
        res = _Claims(wrong).register(clouds, stage=stage, angles_deg=angles)
    assert not res.converged
    assert res.details["agreement_rms_m"] > 1.1 * res.details["prior_agreement_rms_m"]
    good = _Claims(stage.poses(angles)).register(clouds, stage=stage, angles_deg=angles)
    assert good.converged
    assert good.details["agreement_rms_m"] == pytest.approx(
        good.details["prior_agreement_rms_m"])

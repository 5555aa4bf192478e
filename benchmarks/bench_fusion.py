"""Fusion: 36 sparse spot captures from a panning camera, stage-constrained registration
(``fusion.StageConstrained``) against the Open3D multiway baseline (``fusion.Open3DMultiway``):
time ratio and accuracy; and the stage back-end's time against the number of captures
(9, 18, 36, 72: fitted log-log slope, expected about 1).

Data: a room (three walls, floor, two boxes, a ball; Open3D ray casting), 60 x 45 spots at
1 deg pitch (lattice rotated by atan(1/6) so that successive captures interleave), 2 mm range
noise, encoder angles 0, 1, 2 ... deg with 0.2 deg errors, the stage axis tilted 0.5 deg and moved
3 mm from its nominal position. Accuracy: stage-angle errors relative to capture 0 (the gauge),
pose errors against the true poses, and the RMS distance of the fused cloud to the mesh.
Registration times are CPU times of the process (``RegistrationResult.cpu_time_s``, all
threads; on a shared machine a fairer measure of the cost) and wall-clock times.
"""

from __future__ import annotations

import warnings

import numpy as np

from benchmarks.common import Check, Result, loglog_slope

NAME = "fusion"
SIGMA_M = 0.002
LATTICE_ROTATION_DEG = float(np.rad2deg(np.arctan(1 / 6)))


def room_mesh():
    import open3d as o3d

    def box(size, centre, yaw_deg=0.0):
        w, h, d = size
        m = o3d.geometry.TriangleMesh.create_box(w, h, d)
        m.translate([-w / 2, -h / 2, -d / 2])
        m.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle([0.0, np.deg2rad(yaw_deg), 0.0]),
                 center=[0.0, 0.0, 0.0])
        m.translate(centre)
        return m

    parts = [box((7.0, 3.0, 0.05), [0.0, 0.0, 3.5]),  # back wall
             box((0.05, 3.0, 7.0), [-2.6, 0.0, 1.5]),  # left wall
             box((0.05, 3.0, 7.0), [3.4, 0.0, 1.5]),  # right wall
             box((8.0, 0.05, 8.0), [0.0, 1.225, 1.5]),  # floor (y down)
             box((0.6, 0.7, 0.5), [-0.8, 0.85, 2.3], 25.0),
             box((0.4, 1.0, 0.4), [1.0, 0.7, 2.7], -15.0)]
    ball = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=40)
    ball.translate([0.2, 0.5, 2.0])
    parts.append(ball)
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def lattice(n_h: int = 60, n_v: int = 45, pitch_deg: float = 1.0) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n_h) - (n_h - 1) / 2, np.arange(n_v) - (n_v - 1) / 2)
    g = np.deg2rad(pitch_deg) * np.column_stack([i.ravel(), j.ravel()])
    c, s = np.cos(np.deg2rad(LATTICE_ROTATION_DEG)), np.sin(np.deg2rad(LATTICE_ROTATION_DEG))
    h, v = c * g[:, 0] - s * g[:, 1], s * g[:, 0] + c * g[:, 1]
    return np.column_stack([np.cos(v) * np.sin(h), np.sin(v), np.cos(v) * np.cos(h)])


class PanSet:
    """Captures of the room from a camera panning on a misaligned stage."""

    def __init__(self, n_captures: int, *, seed: int = 7, step_deg: float = 1.0,
                 spots: tuple[int, int] = (60, 45)) -> None:
        import open3d as o3d

        import fusion as F
        from tofeval.sim.scene import Mesh

        rng = np.random.default_rng(seed)
        mesh = room_mesh()
        self.scene = Mesh(mesh)
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        dirs = lattice(*spots)
        self.nominal_stage = F.RotationStage([0.0, 1.0, 0.0], [0.03, 0.0, -0.05])
        self.true_stage = self.nominal_stage.perturbed(tilt_deg=0.5, shift_m=0.003, seed=seed + 1)
        self.nominal_deg = np.arange(n_captures) * step_deg
        true = F.noisy_angles(self.nominal_deg, sigma_deg=0.2, seed=seed + 2)
        self.true_rel_deg = true - true[0]
        self.true_poses = self.true_stage.poses(self.true_rel_deg)
        self.clouds = []
        for pose in self.true_poses:
            hits = self.scene.cast(np.broadcast_to(pose[:3, 3], dirs.shape), dirs @ pose[:3, :3].T)
            ok = np.isfinite(hits.t) & (hits.t < 8.0)
            r = hits.t[ok] + rng.normal(0.0, SIGMA_M, int(ok.sum()))
            self.clouds.append(r[:, None] * dirs[ok])

    def distance_m(self, points: np.ndarray) -> np.ndarray:
        import open3d as o3d

        t = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
        return self._rc.compute_distance(t).numpy().astype(np.float64)


def pose_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Largest rotation (deg) and translation (m) error over captures."""
    r = np.einsum("nji,njk->nik", poses[:, :3, :3], truth[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)))
    trans = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    return float(ang.max()), float(trans.max())


def _register(backend, data: PanSet):
    with warnings.catch_warnings():
        import fusion as F

        warnings.simplefilter("ignore", F.FusionWarning)  # convergence is recorded, not required
        return backend.register(data.clouds, stage=data.nominal_stage, angles_deg=data.nominal_deg)


def run(*, smoke: bool = False) -> Result:
    import fusion as F

    n_main = 4 if smoke else 36
    counts = (3, 4) if smoke else (9, 18, 36, 72)
    spots = (30, 22) if smoke else (60, 45)
    res = Result(NAME, targets={"stage_max_angle_error_deg": "< 0.02",
                                "captures_slope": "about 1"})
    data = PanSet(n_main, spots=spots)
    st = _register(F.StageConstrained(), data)
    bl = _register(F.Open3DMultiway(), data)
    for name, r in (("stage", st), ("open3d", bl)):
        res.metrics[f"{name}_wall_s"] = r.time_s
        res.metrics[f"{name}_cpu_s"] = r.cpu_time_s
    res.metrics["time_ratio_stage_over_open3d"] = st.cpu_time_s / bl.cpu_time_s
    st_err = st.angles_deg - st.angles_deg[0] - data.true_rel_deg
    fit = F.fit_stage_to_poses(bl.poses, axis_hint=[0.0, 1.0, 0.0])
    bl_err = fit.angles_deg - fit.angles_deg[0] - data.true_rel_deg
    prior_err = data.nominal_deg - data.true_rel_deg
    res.metrics["prior_max_angle_error_deg"] = float(np.abs(prior_err).max())
    res.metrics["stage_max_angle_error_deg"] = float(np.abs(st_err).max())
    res.metrics["open3d_max_angle_error_deg"] = float(np.abs(bl_err).max())
    for name, r in (("stage", st), ("open3d", bl)):
        rot, trans = pose_errors(r.poses, data.true_poses)
        res.metrics[f"{name}_max_rotation_error_deg"] = rot
        res.metrics[f"{name}_max_translation_error_m"] = trans
        fused, _ = F.merge(data.clouds, r, voxel_m=0.001, allow_unconverged=True)
        res.metrics[f"{name}_fused_rms_to_mesh_m"] = float(
            np.sqrt(np.mean(data.distance_m(fused) ** 2)))
        res.metrics[f"{name}_converged"] = float(r.converged)
    single = [F.transform(c, p) for c, p in zip(data.clouds, data.true_poses, strict=True)]
    res.metrics["single_capture_rms_to_mesh_m"] = float(np.mean(
        [np.sqrt(np.mean(data.distance_m(s) ** 2)) for s in single]))
    # the 0.02 deg for 60 x 45 spots; the angle error scales as 1/sqrt(spots per capture)
    angle_tol = 0.02 * np.sqrt(60 * 45 / (spots[0] * spots[1]))
    res.checks += [
        Check("stage-constrained: max stage-angle error", res.metrics["stage_max_angle_error_deg"],
              angle_tol, "deg"),
        Check("stage-constrained: fused RMS to the mesh / range sigma",
              res.metrics["stage_fused_rms_to_mesh_m"] / SIGMA_M, 1.0),
    ]
    if not smoke:  # with a handful of captures the baseline may do as well
        res.checks.append(Check(
            "stage-constrained / Open3D baseline: max angle error",
            res.metrics["stage_max_angle_error_deg"]
            / max(res.metrics["open3d_max_angle_error_deg"], 1e-12), 1.0))
    times, per_iteration = [], []
    for n in counts:
        d, r = (data, st) if n == n_main else (None, None)
        if r is None:
            d = PanSet(n, spots=spots)
            r = _register(F.StageConstrained(), d)
        times.append(r.cpu_time_s)
        per_iteration.append(r.cpu_time_s / max(r.iterations, 1))
        res.metrics[f"stage_{n}_captures_cpu_s"] = r.cpu_time_s
        res.metrics[f"stage_{n}_captures_iterations"] = float(r.iterations)
        res.metrics[f"stage_{n}_captures_wall_s"] = r.time_s
        res.metrics[f"stage_{n}_captures_max_angle_error_deg"] = float(
            np.abs(r.angles_deg - r.angles_deg[0] - d.true_rel_deg).max())
    res.metrics["captures_slope"] = loglog_slope(counts, times)
    # the cost of one outer iteration (correspondences + solve), apart from how many it takes
    res.metrics["captures_slope_per_iteration"] = loglog_slope(counts, per_iteration)
    res.notes.append(f"{n_main} captures of ~{int(np.mean([len(c) for c in data.clouds]))} spots; "
                     f"scaling over {', '.join(map(str, counts))} captures (CPU time); "
                     "one run each (a registration takes seconds)")
    return res

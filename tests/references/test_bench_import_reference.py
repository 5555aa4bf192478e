"""Reference tests of `tofeval import` -> `process` / `diagnose`, on recordings the toolkit did
not produce (bench_recorder.py, written from physics.md and the formats only).

The toolkit is used ONLY through its command line. While `tofeval import` does not exist the
tests skip, saying so. With TOFEVAL_REFERENCE_DIRECT_SET=1 they write the measurement set with
our own writer from measurement-format.md instead of importing it (below), which checks
`process` and `diagnose` apart from `import`.

Tolerances (justified where they are used):
* median signed distance to the TRUE plane: 5 standard errors of the median (from the predicted
  per-point noise) + the derived quantisation bias bound (vanishingly small here);
* point-wise RMS: within a factor 1.3 of the predicted noise RMS, both ways;
* temperature slope: 10 % (diagnose reports no uncertainty for its parameters).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path

import bench_recorder as br
import cv2
import numpy as np
import pytest
from cli_helpers import run_pooled

REPO = Path(__file__).resolve().parents[2]
STORAGE_ORDER = (0, 180, 90, 270)
DIRECT_ENV = "TOFEVAL_REFERENCE_DIRECT_SET"
WORKERS = max(1, min(2, os.cpu_count() or 1))


# ----------------------------------------------------------------------------- command line


def _cli(*args, timeout=300):
    """``tofeval ARGS`` as a shell runs it (exit code, stdout, stderr), in the session's
    long-lived CLI workers (tests/cli_helpers.run_pooled)."""
    return run_pooled(*args, cwd=REPO, timeout=timeout)


def _ok(proc):
    assert proc.returncode == 0, (
        f"{' '.join(proc.args[2:])} exited {proc.returncode}\nstdout: {proc.stdout[-2000:]}\n"
        f"stderr: {proc.stderr[-2000:]}")
    return proc


def _strict_json(text):
    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


@lru_cache(maxsize=1)
def _import_available() -> bool:
    proc = _cli("import", "--help", timeout=120)
    if proc.returncode == 0:
        return True
    if "No such command 'import'" in proc.stderr:
        return False
    raise AssertionError(f"`tofeval import --help` failed: {proc.stderr[-2000:]}")


def make_set(truth: br.Truth, set_dir: Path, *, declared_tap_phases_deg=None) -> dict | None:
    """The recording (its bench.toml) -> a measurement set at set_dir.

    With TOFEVAL_REFERENCE_DIRECT_SET=1: our own writer from measurement-format.md (to check
    process / diagnose apart from import); else through `tofeval import`, skipping while that
    command does not exist. Returns import's --json summary (None for our writer)."""
    if os.environ.get(DIRECT_ENV) == "1":
        declared = truth.tap_phases_deg if declared_tap_phases_deg is None \
            else declared_tap_phases_deg
        write_set_directly(truth, set_dir, declared)
        return None
    if _import_available():
        proc = _ok(_cli("import", Path(truth.folder) / "bench.toml", "--out", set_dir,
                        "--json", "-"))
        return _strict_json(proc.stdout)
    pytest.skip("`tofeval import` does not exist yet (set TOFEVAL_REFERENCE_DIRECT_SET=1 to run "
                "the process/diagnose checks on a set written from measurement-format.md)")


def write_set_directly(truth: br.Truth, set_dir: Path, declared_tap_phases_deg) -> None:
    """Our own writer of a measurement set (measurement-format.md), for use without import."""
    cam = truth.camera
    (set_dir / "frames").mkdir(parents=True)
    cj = {"format": "tofeval.measurements/1", "width": cam.width, "height": cam.height,
          "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
          "distortion": list(cam.distortion), "frequencies_hz": list(cam.frequencies_hz),
          "illumination": "flood", "emitter_offset_m": list(cam.emitter_offset_m),
          "full_scale_dn": cam.full_scale_dn}
    if list(declared_tap_phases_deg) != list(br.CANONICAL_TAPS_DEG):
        cj["tap_phases_deg"] = list(declared_tap_phases_deg)
    (set_dir / "camera.json").write_text(json.dumps(cj))
    cols = ["capture_id", "file", "scene", *br.CSV_COLUMNS[2:]]
    with open(set_dir / "captures.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for cid in truth.order:
            c = truth[cid]
            np.savez_compressed(set_dir / "frames" / f"{cid}.npz", raw=c.raw_dn)
            w.writerow([cid, f"frames/{cid}.npz", "plane"]
                       + [c.conditions[k] for k in br.CSV_COLUMNS[2:]])


def read_captures(set_dir: Path) -> dict:
    with open(set_dir / "captures.csv", newline="", encoding="utf-8") as fh:
        return {r["capture_id"]: r for r in csv.DictReader(fh)}


def process_frames(set_dir: Path, out_dir: Path, capture_ids) -> dict:
    """`tofeval process SET/frames/<file>.npz --camera SET --out p.ply --json s.json` per frame
    (two at a time). Returns capture_id -> (returncode, ply path, summary dict or None, stderr)."""
    rows = read_captures(set_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    def one(cid):
        ply, js = out_dir / f"{cid}.ply", out_dir / f"{cid}.json"
        proc = _cli("process", set_dir / rows[cid]["file"], "--camera", set_dir, "--out", ply,
                    "--json", js)
        summary = _strict_json(js.read_text()) if proc.returncode == 0 else None
        return cid, (proc.returncode, ply, summary, proc.stderr)

    with ThreadPoolExecutor(WORKERS) as pool:
        return dict(pool.map(one, capture_ids))


# ----------------------------------------------------------------------------- evaluation


def read_cloud(path: Path) -> np.ndarray:
    import open3d as o3d  # the toolkit's dependency; only used to read its PLY

    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point:
        return np.zeros((0, 3))
    return pc.point.positions.numpy().astype(np.float64).reshape(-1, 3)


def evaluate_cloud(points: np.ndarray, truth: br.Truth, cid: str) -> dict:
    """Signed distance of every point to the TRUE plane, and the predicted noise of each point.

    Each point is projected into the (distorted) image with cv2.projectPoints to find its pixel
    (a point on a pixel's ray lands on the pixel centre; the residual is reported). A range error
    dr along the unit ray u moves the point by dr (n . u) off the plane, so the predicted
    sigma of the signed distance is sigma_r(100 MHz) |n . u|: the toolkit's default reports the
    highest frequency's distance (`dump-config`: unwrap_combine = "high")."""
    cam, t = truth.camera, truth[cid]
    n, dist = t.plane_normal, t.plane_distance_m
    out = {"n_points": len(points), "n_pixels": cam.width * cam.height}
    if len(points) == 0:
        return out
    s = points @ n - dist
    proj, _ = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                cam.camera_matrix, cam.dist_coeffs)
    uv = proj.reshape(-1, 2)
    iuv = np.rint(uv).astype(int)
    inside = ((iuv[:, 0] >= 0) & (iuv[:, 0] < cam.width) & (iuv[:, 1] >= 0)
              & (iuv[:, 1] < cam.height) & np.all(np.isfinite(uv), axis=1))
    u = np.clip(iuv[:, 0], 0, cam.width - 1)
    v = np.clip(iuv[:, 1], 0, cam.height - 1)
    ncos = np.abs(truth.rays[v, u] @ n)
    sigma = t.sigma_range_m[0][v, u] * ncos
    # Quantisation bias bound (derivation in bench_recorder.quantisation_bias_bound_m)
    qbias = float(np.max(br.quantisation_bias_bound_m(truth.camera, t)[0][v, u]))
    # Standard error of the median of independent zero-mean Gaussians with sigmas sigma_i:
    # var(median) = 1 / (4 n fbar(0)^2), fbar(0) = mean_i 1 / (sqrt(2 pi) sigma_i).
    f0 = np.mean(1.0 / (math.sqrt(2 * math.pi) * sigma))
    se_median = 1.0 / (2.0 * f0 * math.sqrt(len(s)))
    rng_err = np.linalg.norm(points, axis=1) - t.range_m[v, u]
    out.update(
        median_m=float(np.median(s)), mean_m=float(np.mean(s)),
        rms_m=float(np.sqrt(np.mean(s**2))), pred_rms_m=float(np.sqrt(np.mean(sigma**2))),
        se_median_m=se_median, quant_bias_m=qbias,
        median_tol_m=5.0 * se_median + qbias,
        range_err_median_m=float(np.median(rng_err)),
        range_err_rms_m=float(np.sqrt(np.mean(rng_err**2))),
        reproj_px=float(np.max(np.abs(uv - iuv)[inside])) if inside.any() else float("inf"),
        n_outside=int((~inside).sum()),
        n_unsaturated=int((~t.saturated).sum()))
    out["rms_ratio"] = out["rms_m"] / out["pred_rms_m"]
    return out


def passes_plane_criteria(m: dict) -> bool:
    """The acceptance criteria of test 1 (also used to show that test 2 fails them)."""
    if m["n_points"] < 0.99 * m["n_pixels"]:
        return False
    return (abs(m["median_m"]) <= m["median_tol_m"]
            and 1 / 1.3 <= m["rms_ratio"] <= 1.3)


def _fmt(cid, m):
    if "median_m" not in m:
        return f"{cid}: {m['n_points']} points"
    return (f"{cid}: n={m['n_points']} median={m['median_m']*1e3:+.4f} mm "
            f"(tol {m['median_tol_m']*1e3:.4f} mm = 5 x SE {m['se_median_m']*1e3:.4f} + "
            f"qbias {m['quant_bias_m']:.1e} m) rms={m['rms_m']*1e3:.3f} mm "
            f"pred {m['pred_rms_m']*1e3:.3f} mm ratio {m['rms_ratio']:.3f} "
            f"reproj {m['reproj_px']:.1e} px")


# ----------------------------------------------------------------------------- recordings


def plane_captures():
    """Fronto-parallel and tilted (12 deg about y) planes at 0.6, 1.4, 2.4 m, 2 repeats each.

    Integration time grows as D^2 (an auto-exposure-like choice) so that every pixel has
    A >= ~40 DN and no sample clips: the dual-frequency unwrapping error probability
    2 Q(pi / sqrt(N2^2 s1^2 + N1^2 s2^2)) (physics.md section 8) is < 1e-12 per pixel, so gross
    errors (which the noise prediction does not contain) cannot spoil the RMS."""
    caps = []
    for dist, t_us in ((0.6, 400.0), (1.4, 2200.0), (2.4, 6450.0)):
        for name, tilt_y in (("fp", 0.0), ("tl", 12.0)):
            for rep in range(2):
                caps.append(dict(capture_id=f"{name}{round(dist * 100):03d}_r{rep}",
                                 distance_m=dist, tilt_y_deg=tilt_y, temperature_c=30.0,
                                 integration_time_us=t_us, reflectivity=0.8, frame=rep))
    return caps


@pytest.fixture(scope="module")
def flood_recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bench_flood")
    truth = br.record(folder, plane_captures(), tap_phases_deg=STORAGE_ORDER, seed=11)
    for cid in truth.order:
        assert not truth[cid].saturated.any()
        assert truth[cid].amplitude_dn.min() > 35.0
    return truth


# ----------------------------------------------------------------------------- tests


def test_import_then_process_matches_the_true_plane(flood_recording, tmp_path):
    truth = flood_recording
    cam = truth.camera
    set_dir = tmp_path / "SET"
    summary = make_set(truth, set_dir)

    # --- the set import wrote, against the `tofeval import` contract ------------------------
    if summary is not None:
        assert summary["captures"] == len(truth.order)
        assert summary["frequencies_hz"] == list(cam.frequencies_hz)
        assert [float(p) for p in summary["tap_phases_deg"]] == list(STORAGE_ORDER)
        assert summary["layout"] == "images"
        assert (summary["width"], summary["height"]) == (cam.width, cam.height)
    cj = _strict_json((set_dir / "camera.json").read_text())
    assert cj["format"] == "tofeval.measurements/1"
    assert cj["illumination"] == "flood"
    assert (cj["width"], cj["height"]) == (cam.width, cam.height)
    assert np.allclose([cj["fx"], cj["fy"], cj["cx"], cj["cy"]],
                       [cam.fx, cam.fy, cam.cx, cam.cy], rtol=0, atol=1e-12)
    assert np.allclose(cj["distortion"], cam.distortion, rtol=0, atol=1e-15)
    assert cj["frequencies_hz"] == list(cam.frequencies_hz)
    assert np.allclose(cj["emitter_offset_m"], cam.emitter_offset_m, rtol=0, atol=1e-15)
    assert cj["full_scale_dn"] == cam.full_scale_dn
    assert [float(p) for p in cj["tap_phases_deg"]] == list(STORAGE_ORDER)
    rows = read_captures(set_dir)
    assert list(rows) == truth.order
    for cid, row in rows.items():
        c = truth[cid].conditions
        assert "temp_C" not in row and "t_int_us" not in row  # renamed by [conditions] rename
        assert row["scene"] == "plane"
        for key in ("distance_m", "tilt_x_deg", "tilt_y_deg", "temperature_c",
                    "integration_time_us", "reflectivity", "ambient_w_m2"):
            assert float(row[key]) == float(c[key]), (cid, key)
        assert int(float(row["frame"])) == c["frame"]
        with np.load(set_dir / row["file"]) as z:
            raw = z["raw"]
        # the frames keep the bench's tap order and dtype (uint16 stays uint16), bit for bit
        assert raw.dtype == np.uint16 and raw.shape == (2, 4, cam.height, cam.width)
        assert np.array_equal(raw, truth[cid].raw_dn), cid

    # --- process every frame and compare its cloud with the TRUE plane ------------------------
    results = process_frames(set_dir, tmp_path / "out", truth.order)
    failures, report = [], []
    for cid in truth.order:
        rc, ply, js, err = results[cid]
        assert rc == 0, f"process {cid} exited {rc}: {err[-1500:]}"
        m = evaluate_cloud(read_cloud(ply), truth, cid)
        report.append(_fmt(cid, m))
        # Every pixel is unsaturated with A >~ 40 DN (SNR > 10): a pipeline keeps them all
        # (>= 99 %, leaving room for a border rule).
        if m["n_points"] < 0.99 * m["n_pixels"]:
            failures.append(f"{cid}: only {m['n_points']} of {m['n_pixels']} points")
            continue
        # The points must sit on their pixels' rays (same camera model): reprojection < 1e-3 px.
        if m["reproj_px"] > 1e-3 or m["n_outside"]:
            failures.append(f"{cid}: points off their pixel rays by {m['reproj_px']:.2e} px")
        # Median: 5 standard errors of the median of the predicted per-point noise (a false
        # alarm probability ~ 6e-7 per frame), plus the bound on the quantisation bias (the
        # read noise alone dithers the rounding: bias <~ exp(-2 pi^2 (s_read/g)^2), ~1e-50).
        # Nothing else in the physics biases a flat target (no effect is hidden here).
        if abs(m["median_m"]) > m["median_tol_m"]:
            failures.append(f"median off: {_fmt(cid, m)}")
        # RMS within a factor 1.3 of the predicted noise RMS, both ways. Monte Carlo scatter of
        # an RMS over ~19000 points is < 1 %; the factor 1.3 accepts both legitimate estimators
        # (the highest frequency's distance, ratio 1.0, or the inverse-variance combination of
        # the two frequencies, ratio 1/sqrt(1 + (80/100)^2) = 0.78) and nothing else: more
        # noise (a wrong decoding, dropped read noise, gross unwrap errors) or smoothing fail.
        if not (1 / 1.3 <= m["rms_ratio"] <= 1.3):
            failures.append(f"rms off: {_fmt(cid, m)}")
        # The toolkit's own error against the set's scene (its JSON) is, as observed, the
        # radial range error (measured minus true range) over the valid points. It must equal
        # our independent computation from the same points to 1 um: this checks that the set's
        # conditions (distance, tilt, their convention) reached the toolkit unchanged.
        ev = js.get("error_vs_set_scene") or {}
        if ev.get("median_m") is None or ev.get("rms_m") is None or \
                abs(ev["median_m"] - m["range_err_median_m"]) > 1e-6 or \
                abs(ev["rms_m"] - m["range_err_rms_m"]) > 1e-6:
            failures.append(f"{cid}: toolkit error_vs_set_scene {ev} differs from ours: median "
                            f"{m['range_err_median_m']:.6e} rms {m['range_err_rms_m']:.6e}")
    print("\n".join(report))
    assert not failures, "\n".join([*failures, "--- all frames:", *report])


def test_wrong_declared_tap_order_fails_the_criteria(flood_recording, tmp_path):
    """The same recording declared with the default tap order 0, 90, 180, 270 (it is stored as
    0, 180, 90, 270): the decoded phase degenerates to -pi/4 or 3 pi/4 (see
    test_bench_recorder), so the clouds must miss the plane grossly: this proves that the
    criteria of the test above can fail."""
    truth = flood_recording
    rec = tmp_path / "bench_wrong"
    shutil.copytree(truth.folder, rec)
    br.write_manifest(str(rec / "bench.toml"), truth.camera, truth.tap_phases_deg,
                      declared_tap_phases_deg=br.CANONICAL_TAPS_DEG)
    wrong = br.Truth(folder=str(rec), camera=truth.camera, effects=truth.effects,
                     tap_phases_deg=truth.tap_phases_deg, rays=truth.rays,
                     captures=truth.captures, order=truth.order)
    set_dir = tmp_path / "SET"
    summary = make_set(wrong, set_dir, declared_tap_phases_deg=br.CANONICAL_TAPS_DEG)
    if summary is not None:
        assert [float(p) for p in summary["tap_phases_deg"]] == list(br.CANONICAL_TAPS_DEG)
    cids = ["fp140_r0", "tl060_r0"]
    results = process_frames(set_dir, tmp_path / "out", cids)
    for cid in cids:
        rc, ply, _js, err = results[cid]
        assert rc in (0, 3), f"process {cid} exited {rc}: {err[-1500:]}"
        m = evaluate_cloud(read_cloud(ply), truth, cid) if rc == 0 else {"n_points": 0,
                                                                            "n_pixels": 1}
        print(_fmt(cid, m))
        assert not passes_plane_criteria(m)
        # and grossly: most points lost, or an RMS over 10x the predicted noise
        assert m["n_points"] < 0.5 * m["n_pixels"] or m["rms_ratio"] > 10.0, _fmt(cid, m)


def test_diagnose_finds_the_hidden_temperature_drift(tmp_path):
    """Hidden drift k_T = 5 mm/degC (T_ref 25 degC) on a fronto-parallel plane at 1 m,
    15..45 degC in 5 degC steps, 2 repeats each, everything else fixed. diagnose must rank
    temperature_drift first, and its fitted slope must be 5 mm/degC within 10 %: diagnose's JSON
    reports no uncertainty for the fitted parameters, so the brief's 10 % applies. (Our own
    statistical expectation is far tighter: per-frame mean of ~4000 points with ~6 mm noise
    -> ~0.1 mm, over 14 frames spanning 30 degC -> slope SE ~ 3e-6 m/degC = 0.06 %.)"""
    k_t = 0.005
    eff = br.BenchEffects(k_t_m_per_c=k_t, t_ref_c=25.0)
    caps = [dict(capture_id=f"t{temp:02d}_r{rep}", distance_m=1.0, temperature_c=float(temp),
                 integration_time_us=1000.0, frame=rep)
            for temp in range(15, 50, 5) for rep in range(2)]
    rec = tmp_path / "bench_temp"
    truth = br.record(rec, caps, effects=eff, tap_phases_deg=STORAGE_ORDER, seed=5)
    set_dir = tmp_path / "SET"
    make_set(truth, set_dir)
    rows = read_captures(set_dir)
    assert sorted(float(r["temperature_c"]) for r in rows.values()) == \
        sorted(float(c["temperature_c"]) for c in caps)
    proc = _ok(_cli("diagnose", set_dir, "--json", "-"))
    res = _strict_json(proc.stdout)
    ranking = res["ranking"]
    top = ranking[0]
    print(res["verdict"], [(r["effect"], r["explained_fraction"]) for r in ranking[:3]],
          top.get("parameters"))
    assert top["effect"] == "temperature_drift", ranking[:3]
    assert res["verdict"] == "missing_effect", res["verdict"]
    slope = top["parameters"]["k_t_m_per_c"]
    assert abs(slope - k_t) <= 0.10 * k_t, slope
    for key, val in top["parameters"].items():  # per-frequency slopes, when reported
        if key.startswith("k_t_m_per_c_f"):
            assert abs(val - k_t) <= 0.10 * k_t, (key, val)

"""The study's config loader (one-line errors naming file and field) and the off-screen pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tofeval.errors import InputError

ROOT = Path(__file__).resolve().parents[2]


def _toml_with(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / "experiments" / "fusion_rotation.toml").read_text(encoding="utf-8")
    assert old in text
    path = tmp_path / "fr.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


def test_experiment_file_loads_with_its_settings():
    from tofeval.studies.fusion_rotation import load_fusion_experiment

    cfg = load_fusion_experiment(ROOT / "experiments" / "fusion_rotation.toml")
    assert cfg.experiment.kind == "fusion_rotation"
    assert cfg.fusion.pan.n_captures == 36 and cfg.fusion.pan.anchors_per_point == 16
    assert cfg.fusion.registration.stage.angle_prior_sigma_deg == pytest.approx(0.2)
    assert cfg.model.light.kind == "spots"


@pytest.mark.parametrize(("old", "new", "field"), [
    ("interleave = 6 ", "interleave = 6\nintrleave = 5 ", "fusion.pan.intrleave"),
    ("voxel_m = 0.001", "voxel_mm = 1.0", "fusion.merge.voxel_mm"),
    ("[fusion.turntable.errors]\n", "[fusion.turntable.errors]\nangle_noise = 0.1\n",
     "fusion.turntable.errors.angle_noise"),
])
def test_unknown_key_is_one_line_naming_file_and_field(tmp_path, old, new, field):
    from tofeval.studies.fusion_rotation import load_fusion_experiment

    path = _toml_with(tmp_path, old, new)
    with pytest.raises(InputError) as info:
        load_fusion_experiment(path)
    text = str(info.value)
    assert "\n" not in text, text
    assert str(path) in text and field in text, text


def test_out_of_range_count_names_the_case(tmp_path):
    from tofeval.studies.fusion_rotation import load_fusion_experiment

    path = _toml_with(tmp_path, "counts = [1, 4, 9, 16, 25, 36]", "counts = [1, 4, 40]")
    with pytest.raises(InputError) as info:
        load_fusion_experiment(path)
    assert "pan.counts [40]" in str(info.value) and "\n" not in str(info.value)


def _pixels(fig) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].astype(np.int16)


def test_render_draws_the_points_where_the_view_projects_them():
    """Two clouds from one view: a non-blank picture each, points where the pinhole puts them."""
    from tofeval.report.cloud_views import look_at, project_view, render_clouds

    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, 3000), rng.uniform(-0.5, 0.5, 3000),
                            np.full(3000, 3.0)])
    view = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, -1.0, 0.0])
    u, _v, depth = project_view(wall, view, width_px=200, height_px=150, fov_deg=60.0)
    # pinhole: f = 100 / tan(30 deg) = 173.2 px; x = 1 m at 3 m -> 57.7 px right of the centre
    assert np.nanmax(u) == pytest.approx(99.5 + 173.205 / 3.0, abs=0.5)
    np.testing.assert_allclose(depth, 3.0, atol=1e-12)
    fig = render_clouds([wall[:300], wall], ["sparse", "dense"], view=view, fov_deg=60.0,
                        width_px=200, height_px=150, backend="matplotlib")
    assert fig.render_backend == "matplotlib"
    img = _pixels(fig)
    inked = np.abs(img - 255).sum(axis=2) > 60  # clearly not white
    left, right = inked[:, : img.shape[1] // 2], inked[:, img.shape[1] // 2 :]
    empty = render_clouds([np.zeros((0, 3))], ["nothing"], view=view, backend="matplotlib")
    frame = float((np.abs(_pixels(empty) - 255).sum(axis=2) > 60).mean())  # frame and title
    assert frame < 0.03
    assert left.mean() > frame + 0.01 and right.mean() > frame + 0.01  # both panels show points
    assert right.mean() - frame > 1.5 * (left.mean() - frame)  # 10x the points ink more


def test_render_refuses_bad_input():
    from tofeval.report.cloud_views import render_clouds

    with pytest.raises(ValueError, match="one title per cloud"):
        render_clouds([np.zeros((3, 3))], [], view=np.eye(4), backend="matplotlib")
    with pytest.raises(ValueError, match=r"clouds\[0\] must have shape \(N, 3\)"):
        render_clouds([np.zeros((3, 2))], ["a"], view=np.eye(4), backend="matplotlib")

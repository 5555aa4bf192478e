"""Off-screen pictures of point clouds (an edge module: matplotlib figures, no files).

Two back-ends draw the same view (a pinhole camera at ``eye`` looking at ``target``):

- ``"open3d"``: ``open3d.visualization.rendering.OffscreenRenderer`` (Filament). It needs EGL or
  Vulkan; where neither exists it raises ``RuntimeError`` or, on some drivers, kills the process.
  :func:`open3d_offscreen_works` therefore tries it once in a child process (cached).
- ``"matplotlib"``: the points projected with the same pinhole camera and drawn far to near as a
  scatter coloured by distance (a painter's algorithm; no lighting).

``backend="auto"`` uses Open3D when the probe succeeds, else matplotlib. Measured on the project's
build machine (2 cores, no GPU, no EGL/Vulkan): the probe fails ("Failed to load vulkan
library"), so pictures come from the matplotlib back-end; ``RenderedFigure.backend`` says which
back-end drew a figure.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["look_at", "open3d_offscreen_works", "project_view", "render_clouds"]

_PROBE = """
import numpy as np, open3d as o3d
r = o3d.visualization.rendering.OffscreenRenderer(64, 48)
pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
m = o3d.visualization.rendering.MaterialRecord(); m.shader = "defaultUnlit"
r.scene.add_geometry("p", pc, m)
r.setup_camera(60.0, [0.5, 0.5, 0.5], [0.5, 0.5, -2.0], [0.0, 1.0, 0.0])
img = np.asarray(r.render_to_image())
assert img.shape[:2] == (48, 64)
print("ok")
"""


@functools.cache
def open3d_offscreen_works(timeout_s: float = 60.0) -> bool:
    """Whether Open3D's ``OffscreenRenderer`` renders here (tried once, in a child process)."""
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0 and done.stdout.strip().endswith("ok")


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike, /) -> NDArray[np.float64]:
    """World -> view transform (4 x 4) of a camera at ``eye`` looking at ``target``.

    The view frame is OpenCV's (x right, y down, z forward); ``up`` is the world direction that
    appears upwards in the picture.

    Examples
    --------
    >>> t = look_at([0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    >>> np.round(t @ [0.0, 0.0, 0.0, 1.0], 12) + 0.0  # the target lies 1 m ahead
    array([0., 0., 1., 1.])
    """
    e, g, u = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    z = g - e
    if not (np.isfinite(z).all() and np.linalg.norm(z) > 0):
        msg = f"eye {e} and target {g} must be finite and distinct"
        raise ValueError(msg)
    z /= np.linalg.norm(z)
    x = np.cross(z, -u)
    if np.linalg.norm(x) < 1e-9:
        msg = f"up {u} is parallel to the view direction {z}"
        raise ValueError(msg)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z])
    out[:3, 3] = -out[:3, :3] @ e
    return out


def project_view(
    points: ArrayLike, view: ArrayLike, /, *, width_px: int, height_px: int, fov_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pinhole projection of world points into a picture: ``(u, v, depth_m)``.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        World points (m); non-finite rows give NaN.
    view : array_like of shape (4, 4)
        World -> view transform (:func:`look_at`).
    width_px, height_px : int
        Picture size.
    fov_deg : float
        Horizontal field of view.

    Returns
    -------
    u, v : ndarray of shape (N,)
        Column and row (pixel centres at integers); NaN behind the camera.
    depth_m : ndarray of shape (N,)
        Distance from the eye along the view direction.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(view, dtype=np.float64)
    q = p @ t[:3, :3].T + t[:3, 3]
    f = 0.5 * width_px / np.tan(np.radians(fov_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ahead = q[:, 2] > 1e-6
        u = np.where(ahead, f * q[:, 0] / q[:, 2] + (width_px - 1) / 2, np.nan)
        v = np.where(ahead, f * q[:, 1] / q[:, 2] + (height_px - 1) / 2, np.nan)
    return u, v, q[:, 2]


def _open3d_image(points, view, *, width_px, height_px, fov_deg, point_size_px):
    import open3d as o3d

    r = o3d.visualization.rendering.OffscreenRenderer(width_px, height_px)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    depth = (points @ view[:3, :3].T + view[:3, 3])[:, 2]
    lo, hi = np.quantile(depth, [0.02, 0.98]) if depth.size else (0.0, 1.0)
    import matplotlib

    cmap = matplotlib.colormaps["viridis_r"]
    cloud.colors = o3d.utility.Vector3dVector(
        cmap(np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1))[:, :3])
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    mat.point_size = float(point_size_px)
    r.scene.set_background([1.0, 1.0, 1.0, 1.0])
    r.scene.add_geometry("cloud", cloud, mat)
    inv = np.linalg.inv(view)
    eye = inv[:3, 3]
    fwd = inv[:3, 2]
    up = -inv[:3, 1]
    vfov = 2 * np.degrees(np.arctan(np.tan(np.radians(fov_deg) / 2) * height_px / width_px))
    r.setup_camera(float(vfov), eye + fwd, eye, up)
    return np.asarray(r.render_to_image())


def render_clouds(clouds: Sequence[ArrayLike], titles: Sequence[str], /, *,
                  view: ArrayLike, fov_deg: float = 60.0, width_px: int = 480,
                  height_px: int = 360, point_size_px: float = 2.0,
                  backend: str = "auto", depth_range_m: tuple[float, float] | None = None):
    """Pictures of clouds side by side, all from the same view, as one matplotlib figure.

    Parameters
    ----------
    clouds : sequence of array_like of shape (N_i, 3)
        World points (m); non-finite rows are skipped.
    titles : sequence of str
        One title per cloud (the point count is appended).
    view : array_like of shape (4, 4)
        World -> view transform (:func:`look_at`).
    fov_deg, width_px, height_px : float, int, int
        The virtual camera.
    point_size_px : float
        Marker size.
    backend : {"auto", "open3d", "matplotlib"}
        See the module docstring.
    depth_range_m : (float, float), optional
        Colour scale limits; default the 2-98 % range of all clouds' depths.

    Returns
    -------
    matplotlib.figure.Figure
        With an attribute ``render_backend`` naming the back-end used.
    """
    from matplotlib.figure import Figure

    if backend not in ("auto", "open3d", "matplotlib"):
        msg = f"backend={backend!r} must be 'auto', 'open3d' or 'matplotlib'"
        raise ValueError(msg)
    if len(clouds) != len(titles) or len(clouds) == 0:
        msg = (f"give one title per cloud and at least one cloud (got {len(clouds)} clouds, "
               f"{len(titles)} titles)")
        raise ValueError(msg)
    t = np.asarray(view, dtype=np.float64)
    pts = []
    for i, c in enumerate(clouds):
        a = np.asarray(c, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            msg = f"clouds[{i}] must have shape (N, 3), got {a.shape}"
            raise ValueError(msg)
        pts.append(a[np.isfinite(a).all(axis=1)])
    use = backend
    if backend == "auto":
        use = "open3d" if open3d_offscreen_works() else "matplotlib"
    all_depth = np.concatenate([(p @ t[:3, :3].T + t[:3, 3])[:, 2] for p in pts])
    if depth_range_m is None:
        depth_range_m = (tuple(np.quantile(all_depth, [0.02, 0.98])) if all_depth.size
                         else (0.0, 1.0))
    fig = Figure(figsize=(4.2 * len(pts), 3.4), layout="constrained")
    axes = fig.subplots(1, len(pts), squeeze=False)[0]
    for ax, p, title in zip(axes, pts, titles, strict=True):
        if use == "open3d":
            ax.imshow(_open3d_image(p, t, width_px=width_px, height_px=height_px,
                                    fov_deg=fov_deg, point_size_px=point_size_px))
        else:
            u, v, z = project_view(p, t, width_px=width_px, height_px=height_px, fov_deg=fov_deg)
            ok = np.isfinite(u) & (u >= 0) & (u < width_px) & (v >= 0) & (v < height_px)
            order = np.argsort(-z[ok])  # far first: near points are drawn over them
            ax.scatter(u[ok][order], v[ok][order], c=z[ok][order], s=point_size_px**2,
                       cmap="viridis_r", vmin=depth_range_m[0], vmax=depth_range_m[1],
                       linewidths=0, marker="o")
            ax.set_xlim(0, width_px)
            ax.set_ylim(height_px, 0)
            ax.set_aspect("equal")
        ax.set_title(f"{title} ({p.shape[0]} points)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.render_backend = use
    return fig

"""``multipath``: one-bounce indirect light, ray cast with Open3D, or a parametric two-path form.

Physics (one bounce, Lambertian surfaces, docs/physics.md section 9). Every illuminated scene sample
``y`` (a secondary source) re-emits the power ``rho Phi_y`` that the light source puts on it, as
a Lambertian radiator of radiant intensity ``rho Phi_y cos(theta_y) / pi``. A pixel's scene point
``x`` receives from it the irradiance

    dE(x) = (rho Phi_y / pi) cos(theta_y) cos(theta_x) / (|x - y|^2 + a_y / pi) * V(x, y)

(``a_y`` the sample's patch area: the on-axis disc correction ``a / (pi r^2 + a)``) and, nearer
than ``NEAR_FIELD_PATCHES`` patch sizes, ``dE = (rho Phi_y / a_y) F(x -> patch)`` with ``F`` the
exact form factor of the patch polygon (Lambert's contour integral, clipped to the receiver's
horizon), so that receivers next to a sample (the corner line of two walls) stay right. It
returns to its pixel like direct light: radiance ``rho E / pi`` times the pixel's etendue. The
path is ``|y - e| + |x - y| + |x|``. ``V`` is the visibility, an occlusion test of the segment
by Open3D's ``RaycastingScene`` (mesh scenes) or by the scene's own ``cast`` (other scenes).

- Flood: the samples are the footprints of a ``rows x cols`` grid of emitter rays, equally
  spaced in angle over the field of illumination; each carries ``Phi = I * dOmega`` with the
  radiant intensity ``I = eta P / Omega_FoI`` and the exact solid angle of its grid cell (so the
  samples' power sums to the power that lands on the scene); its patch is the cell's footprint
  on the tangent plane at the hit.
- Spots: the samples are the spot hits; each carries its beam's whole power
  ``doe_efficiency P / N`` (a beam deposits all its power whatever the incidence angle).

Fast evaluation (``indirect_returns``), three approximations, each with its own control:

1. Receivers: the indirect irradiance is smooth over a surface, so it is computed exactly on
   a coarse pixel grid (step ``grid_step_px``, last row and column included) and bilinearly
   interpolated inside a cell when (a) every pixel of the cell sees the corners' smooth surface
   (normals within 2 degrees, depth within 1 % of the bilinear depth) and (b) interpolating
   the corners reproduces the exact light at the cell's centre and edge midpoints within
   ``refine_tolerance`` at every frequency. Otherwise the cell is split in four (quadtree, down
   to single pixels): depth and normal edges and steep indirect light get exact pixels.
2. Sources: a tree over the emitter grid (``cluster_levels``: level l groups 2^l x 2^l
   neighbours lying on one plane); a group farther than ``cluster_distance`` of its radii acts
   as one point source at its power centroid (Barnes-Hut), nearer ones are opened.
3. Paths: the light arriving at a pixel is kept as a histogram over ``|y - e| + |x - y|`` in
   bins of ``path_bin_m`` (each bin with its weighted mean path), so that it travels through
   the forward model as ordinary light paths (``Returns`` of kind MULTIPATH: every correlation
   harmonic, electronic delay and later effect applies to it like to direct light). Binning
   errs on the phasor by ``~(k h path_bin_m)^2 / 24`` (k = 2 pi f / c, h the harmonic order):
   1e-4 for the fundamental at 100 MHz with 5 cm bins.

Measured at 320 x 240 px (corner and floor/wall at 1 m, flood 36 x 48 samples, 300 spots):
largest per-pixel deviation from the brute-force reference 1.1 - 1.8 % of the indirect phasor
(image-wide 0.3 - 0.5 %), in a small fraction of the reference's time (benchmarks/README.md).

``indirect_reference`` is the brute-force oracle: every sample at every pixel, no grid, no
interpolation, no binning; the tests hold the fast path to it.

Two-path form (``model = "two_path"``): every direct return gets a twin of relative amplitude
``relative_amplitude`` and extra path ``extra_path_m``; the distance bias at frequency f is then
``c / (4 pi f) * atan2(a sin(theta), 1 + a cos(theta))``, ``theta = 2 pi f extra_path_m / c``
(``two_path_bias_m``): different at each frequency.

Signature (``basis``): multipath is scene dependent and DIFFERS between frequencies; columns are
(a) the difference between each frequency and the first, times smooth functions of the ray
direction ``(x, y, x^2, x y, y^2)`` (what a per-frequency nuisance offset cannot absorb), and
(b) where the point table has the spot-mode global channel ``global_re``, ``global_im`` (the
between-spot phasor at the spot over the spot's own phasor, ``tofeval.pipeline.separation``), the
exact bias that such a global phasor makes, ``-c / (4 pi f) * angle(1 - rho)`` (coefficient ~1
when the between-spot light is multipath).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects.base import Effect
from tofeval.errors import InputError
from tofeval.sim.forward import DIRECT, MULTIPATH, Context, Returns
from tofeval.sim.scene import GroundTruth, Plane, Scene

#: columns of the point table for the spot-mode global channel (``tofeval.pipeline.separation``)
GLOBAL_COLUMNS = ("global_re", "global_im")

_PAIR_BUDGET = 300_000  # receiver x cluster pairs per chunk
_EPS_M = 1e-4  # offset of segment ends along their normals (float32 ray casting at metres)
_HORIZON_M = 1e-5  # heights below this count as on the plane (float32 hits: ~1e-6 m at 5 m)


# ---- secondary sources -------------------------------------------------------------------------


@dataclass(frozen=True)
class Sources:
    """Illuminated scene samples acting as Lambertian secondary sources (planar patches).

    Attributes
    ----------
    points : ndarray of shape (S, 3)
        Sample positions (patch centres) in the camera frame (m).
    normals : ndarray of shape (S, 3)
        Unit surface normals on the lit side (facing the emitter).
    power_w : ndarray of shape (S,)
        Light power that the source puts on the patch (W), before the albedo.
    corners : ndarray of shape (S, 4, 3)
        The patch outline on the tangent plane at the centre, in order (m).
    area_m2 : ndarray of shape (S,)
        Patch area (m^2).
    path_m : ndarray of shape (S,)
        Path emitter -> sample ``|y - e|`` (m).
    grid_index : ndarray of int, shape (S, 2)
        (row, col) of the sample in its emitter-ray grid (the FoI grid, or the spot lattice):
        neighbours there are neighbours on the scene, which ``indirect_returns`` groups.
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    power_w: NDArray[np.float64]
    corners: NDArray[np.float64]
    area_m2: NDArray[np.float64]
    path_m: NDArray[np.float64]
    grid_index: NDArray[np.intp]

    def __len__(self) -> int:
        return len(self.power_w)


def _rect_solid_angle(x1, x2, y1, y2):
    """Solid angle of the rectangle ``[x1, x2] x [y1, y2]`` on the plane z = 1 seen from 0."""
    def f(x, y):
        return np.arctan(x * y / np.sqrt(1.0 + x * x + y * y))
    return f(x2, y2) - f(x1, y2) - f(x2, y1) + f(x1, y1)


def _quad_area(c: NDArray[np.float64]) -> NDArray[np.float64]:
    """Area of planar quadrilaterals (S, 4, 3): half the cross product of the diagonals."""
    return 0.5 * np.linalg.norm(np.cross(c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]), axis=1)


def _on_tangent_plane(e, y, n, u, max_t):
    """Where rays e + t u (S, k, 3) meet the planes through y (S, 3) with normal n (S, 3)."""
    den = np.einsum("sj,skj->sk", n, u)
    num = np.einsum("sj,sj->s", n, y - e)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    t = np.where((t > 0) & np.isfinite(t), np.minimum(t, max_t[:, None]), max_t[:, None])
    return e + t[..., None] * u


def flood_sources(scene: Scene, /, *, light_cfg, emitter_offset_m: ArrayLike,
                  samples: tuple[int, int] = (36, 48)) -> Sources:
    """Samples of the flood-lit scene: the footprints of a grid of emitter rays over the FoI.

    Parameters
    ----------
    scene : Scene
    light_cfg : LightConfig
        Its ``optical_power_w`` and ``flood`` (field of illumination, efficiency) are used.
    emitter_offset_m : array_like of shape (3,)
        Emitter position in the camera frame (m).
    samples : (int, int)
        ``(rows, cols)`` of the ray grid, equally spaced in the angles ``atan(x/z)``,
        ``atan(y/z)`` that bound the field of illumination.

    Returns
    -------
    Sources
        One per grid cell whose central ray hits the scene, with ``power_w = I * dOmega``
        (exact solid angle of the cell) and the cell's footprint on the tangent plane at the hit.
    """
    rows, cols = (int(v) for v in samples)
    if rows < 1 or cols < 1:
        raise InputError("flood_sources", "samples", f"{samples!r} must be two positive counts")
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    fc = light_cfg.flood
    half_h, half_v = math.radians(fc.fov_h_deg) / 2, math.radians(fc.fov_v_deg) / 2
    ax = np.tan(np.linspace(-half_h, half_h, cols + 1))
    ay = np.tan(np.linspace(-half_v, half_v, rows + 1))
    xm = np.tan(0.5 * (np.arctan(ax[:-1]) + np.arctan(ax[1:])))
    ym = np.tan(0.5 * (np.arctan(ay[:-1]) + np.arctan(ay[1:])))
    gx, gy = np.meshgrid(xm, ym)
    dirs = _unit(np.column_stack([gx.ravel(), gy.ravel(), np.ones(gx.size)]))
    omega = _rect_solid_angle(ax[None, :-1], ax[None, 1:], ay[:-1, None], ay[1:, None]).ravel()
    from tofeval.sim.light import flood_intensity_w_sr  # the flood's profile (physics.md 4.1)

    intensity = flood_intensity_w_sr(light_cfg, dirs[:, 2])
    hits = scene.cast(np.broadcast_to(e, dirs.shape), dirs)
    ok = hits.hit
    t = hits.t[ok]
    y = e + t[:, None] * dirs[ok]
    n = hits.normal[ok]
    # the cell's corner rays, in order around the cell
    ci, cj = np.divmod(np.flatnonzero(ok), cols)
    cx = np.stack([ax[cj], ax[cj + 1], ax[cj + 1], ax[cj]], axis=1)
    cy = np.stack([ay[ci], ay[ci], ay[ci + 1], ay[ci + 1]], axis=1)
    u = _unit(np.stack([cx, cy, np.ones_like(cx)], axis=-1))
    corners = _on_tangent_plane(e, y, n, u, 10.0 * t)
    return Sources(points=y, normals=n, power_w=intensity[ok] * omega[ok], corners=corners,
                   area_m2=_quad_area(corners), path_m=t, grid_index=np.column_stack([ci, cj]))


def spot_sources(scene: Scene, /, *, light_cfg, emitter_offset_m: ArrayLike,
                 directions: NDArray[np.float64] | None = None) -> Sources:
    """The spot hits as sources, each with its beam's power ``doe_efficiency P / N``.

    ``directions`` defaults to the lattice of ``light_cfg.spots`` (``light.spot_directions``).
    The patch is a square on the tangent plane with the beam footprint's area
    ``2 pi sigma^2 t^2 / cos(incidence)`` (sigma the beam divergence).
    """
    from tofeval.sim.light import spot_directions

    sc = light_cfg.spots
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    dirs = spot_directions(sc) if directions is None else _unit(np.asarray(directions, np.float64))
    hits = scene.cast(np.broadcast_to(e, dirs.shape), dirs)
    ok = hits.hit
    t = hits.t[ok]
    d = dirs[ok]
    y = e + t[:, None] * d
    n = hits.normal[ok]
    cos_inc = np.clip(-np.einsum("ij,ij->i", n, d), 1e-3, None)
    area = 2.0 * math.pi * math.radians(sc.divergence_deg) ** 2 * t**2 / cos_inc
    t1 = _unit(np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])))
    t2 = np.cross(n, t1)
    half = 0.5 * np.sqrt(area)[:, None]
    corners = np.stack([y - half * t1 - half * t2, y + half * t1 - half * t2,
                        y + half * t1 + half * t2, y - half * t1 + half * t2], axis=1)
    if directions is None:  # the lattice's powers (envelope, zero order's share: physics.md 4.1)
        from tofeval.sim.light import projector_directions, spot_powers_w

        p = spot_powers_w(light_cfg, projector_directions(sc))[:len(dirs)][ok]
    else:
        p = np.full(len(t), sc.doe_efficiency * light_cfg.optical_power_w / len(dirs))
    if directions is None:
        grid = np.column_stack(np.divmod(np.flatnonzero(ok), sc.cols))
    else:  # a user's list of directions: no known neighbourhood, no grouping
        grid = np.full((len(t), 2), -1)
    return Sources(points=y, normals=n, power_w=p, corners=corners, area_m2=area, path_m=t,
                   grid_index=grid.astype(np.intp))


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sources_for(ctx: Context, *, flood_samples: tuple[int, int] = (36, 48)) -> Sources:
    """The secondary sources of the frame being simulated (flood or spots, by the config)."""
    light_cfg = ctx.config.light
    if light_cfg.kind == "flood":
        return flood_sources(ctx.scene, light_cfg=light_cfg, emitter_offset_m=ctx.emitter_offset_m,
                             samples=flood_samples)
    return spot_sources(ctx.scene, light_cfg=light_cfg, emitter_offset_m=ctx.emitter_offset_m)


# ---- visibility --------------------------------------------------------------------------------

_RAYCAST_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class _Occluder:
    """Segment occlusion tests against a scene (Open3D for meshes, ``scene.cast`` otherwise)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self._rc = None
        mesh = getattr(scene, "mesh", None)
        if mesh is not None:
            rc = _RAYCAST_CACHE.get(scene)
            if rc is None:
                import open3d as o3d

                rc = o3d.t.geometry.RaycastingScene()
                rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
                _RAYCAST_CACHE[scene] = rc
            self._rc = rc

    def blocked(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True where the open segment a -> b (rows of (N, 3)) hits the scene."""
        d = b - a
        if self._rc is not None:
            import open3d as o3d

            rays = np.concatenate([a, d], axis=1).astype(np.float32)
            occ = self._rc.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0 - 1e-4)
            return occ.numpy().astype(bool)
        length = np.linalg.norm(d, axis=1)
        hits = self.scene.cast(a, d / length[:, None])
        return hits.t < length * (1.0 - 1e-4)


# ---- the kernel --------------------------------------------------------------------------------

#: pairs nearer than this many patch sizes use the exact patch form factor
NEAR_FIELD_PATCHES = 4.0


def _point_kernel(x, n, y, ny, power_w, area_m2):
    """Irradiance per unit source albedo of flat pairs (N, 3): ``Phi cos cos / (pi r^2 + a)``
    (the point kernel with the on-axis disc correction), and the distance r."""
    d = y - x
    r2 = np.einsum("ij,ij->i", d, d)
    cx = np.einsum("ij,ij->i", n, d)  # cos(theta_x) * r
    cy = -np.einsum("ij,ij->i", ny, d)  # cos(theta_y) * r
    ok = (cx > 0) & (cy > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(ok, power_w / np.pi * cx * cy / (r2 * (r2 + area_m2 / np.pi)), 0.0)
    return w, np.sqrt(r2), r2


def _member_kernel(x, n, src: Sources, si):
    """Flat pairs (receiver x[i], source si[i]): point kernel, or the exact form factor of the
    patch polygon (clipped to the receiver's horizon) nearer than ``NEAR_FIELD_PATCHES``."""
    w, r, r2 = _point_kernel(x, n, src.points[si], src.normals[si], src.power_w[si],
                             src.area_m2[si])
    near = np.flatnonzero(r2 < (NEAR_FIELD_PATCHES**2) * src.area_m2[si])
    if len(near):
        w[near] = 0.0
        sj = si[near]
        height = np.einsum("nkj,nj->nk", src.corners[sj] - x[near, None, :], n[near])
        front = (height.max(axis=1) > _HORIZON_M) & (
            np.einsum("nj,nj->n", x[near] - src.points[sj], src.normals[sj]) > _HORIZON_M)
        near, sj = near[front], sj[front]
        if len(near):
            form = _polygon_form_factor(x[near], n[near], src.corners[sj])
            w[near] = src.power_w[sj] / src.area_m2[sj] * form
    return w, r


@dataclass(frozen=True)
class _Level:
    """One level of the source tree: nodes with their power centroid, normal, power, area,
    mean emitter path, radius (largest member distance from the centroid), whether they are
    one smooth surface patch (``coherent``) and their children in the level below (-1 pad)."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    power_w: NDArray[np.float64]
    area_m2: NDArray[np.float64]
    path_m: NDArray[np.float64]
    radius_m: NDArray[np.float64]
    coherent: NDArray[np.bool_]
    children: NDArray[np.intp]
    grid: NDArray[np.intp]


def _source_tree(src: Sources, levels: int) -> list[_Level]:
    """Levels 0 (the sources) .. ``levels``: level l groups 2 x 2 nodes of level l - 1 by their
    emitter-grid position (blocks of 2^l x 2^l sources)."""
    s = len(src)
    lev0 = _Level(src.points, src.normals, src.power_w, src.area_m2, src.path_m, np.zeros(s),
                  np.ones(s, dtype=bool), np.full((s, 0), -1, dtype=np.intp), src.grid_index)
    tree = [lev0]
    unknown = src.grid_index[:, 0] < 0
    if unknown.any():  # no neighbourhood known: no grouping
        return tree
    cos_max = math.cos(math.radians(5.0))
    for _ in range(levels):
        lo = tree[-1]
        if len(lo.power_w) <= 1:
            break
        key = lo.grid // 2
        uniq, label = np.unique(key, axis=0, return_inverse=True)
        label = label.ravel()
        n = len(uniq)
        if n == len(lo.power_w):
            break
        pw = lo.power_w
        tot = np.bincount(label, weights=pw, minlength=n)
        safe = np.where(tot > 0, tot, 1.0)
        cen = np.stack([np.bincount(label, weights=pw * lo.points[:, j], minlength=n)
                        for j in range(3)], axis=1) / safe[:, None]
        nrm = np.stack([np.bincount(label, weights=pw * lo.normals[:, j], minlength=n)
                        for j in range(3)], axis=1)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        reach = np.linalg.norm(lo.points - cen[label], axis=1) + lo.radius_m
        radius = np.zeros(n)
        np.maximum.at(radius, label, reach)
        min_dot = np.ones(n)
        np.minimum.at(min_dot, label, np.einsum("ij,ij->i", lo.normals, nrm[label]))
        off = np.abs(np.einsum("ij,ij->i", lo.points - cen[label], nrm[label]))
        max_off = np.zeros(n)
        np.maximum.at(max_off, label, off)
        all_coh = np.ones(n, dtype=bool)
        np.logical_and.at(all_coh, label, lo.coherent)
        coherent = all_coh & (min_dot >= cos_max) & (max_off <= 0.05 * radius + 1e-9) & (tot > 0)
        order = np.argsort(label, kind="stable")
        count = np.bincount(label, minlength=n)
        starts = np.concatenate([[0], np.cumsum(count)[:-1]])
        children = np.full((n, 4), -1, dtype=np.intp)
        for slot in range(4):
            has = count > slot
            children[has, slot] = order[starts[has] + slot]
        path = np.bincount(label, weights=pw * lo.path_m, minlength=n) / safe
        area = np.bincount(label, weights=lo.area_m2, minlength=n)
        tree.append(_Level(cen, nrm, tot, area, path, radius, coherent, children, uniq))
    return tree


def _pairs(x, n, src: Sources, tree: list[_Level], occluder: _Occluder | None,
           cluster_distance: float):
    """Every light-exchanging (receiver, source) pair of receivers x (R, 3), as flat arrays.

    Barnes-Hut style: from the top of the source tree down, a coherent node farther than
    ``cluster_distance`` radii acts as one point source at its power centroid; a nearer (or
    incoherent) node is replaced by its children; the sources themselves use the member kernel.

    Returns ``(receiver index, irradiance per unit source albedo (W/m^2), path |y-e|+|x-y|,
    number of pairs examined)``.
    """
    top = tree[-1]
    nr = len(x)
    rec_l = np.repeat(np.arange(nr), len(top.power_w))
    node_l = np.tile(np.arange(len(top.power_w)), nr)
    examined = 0
    rec, wts, paths, ends = [], [], [], []
    for depth in range(len(tree) - 1, 0, -1):
        lev = tree[depth]
        examined += len(rec_l)
        d = lev.points[node_l] - x[rec_l]
        dist2 = np.einsum("ij,ij->i", d, d)
        expand = ~lev.coherent[node_l] | (dist2 < (cluster_distance * lev.radius_m[node_l]) ** 2)
        far = np.flatnonzero(~expand)
        if len(far):
            fr, fn = rec_l[far], node_l[far]
            w_f, r_f, _ = _point_kernel(x[fr], n[fr], lev.points[fn], lev.normals[fn],
                                        lev.power_w[fn], lev.area_m2[fn])
            keep = w_f > 0
            rec.append(fr[keep])
            wts.append(w_f[keep])
            paths.append(lev.path_m[fn[keep]] + r_f[keep])
            ends.append(lev.points[fn[keep]] + _EPS_M * lev.normals[fn[keep]])
        ex = np.flatnonzero(expand)
        kids = lev.children[node_l[ex]]  # (E, 4)
        rr = np.repeat(rec_l[ex], kids.shape[1])
        kk = kids.ravel()
        ok = kk >= 0
        rec_l, node_l = rr[ok], kk[ok]
    examined += len(rec_l)
    if len(rec_l):
        w_n, r_n = _member_kernel(x[rec_l], n[rec_l], src, node_l)
        keep = w_n > 0
        rec.append(rec_l[keep])
        wts.append(w_n[keep])
        paths.append(src.path_m[node_l[keep]] + r_n[keep])
        ends.append(src.points[node_l[keep]] + _EPS_M * src.normals[node_l[keep]])
    if not rec:
        z = np.zeros(0)
        return np.zeros(0, np.intp), z, z, examined
    rec = np.concatenate(rec)
    wts = np.concatenate(wts)
    paths = np.concatenate(paths)
    if occluder is not None and len(rec):
        blocked = occluder.blocked(x[rec] + _EPS_M * n[rec], np.concatenate(ends))
        keep = ~blocked
        rec, wts, paths = rec[keep], wts[keep], paths[keep]
    return rec, wts, paths, examined


def _polygon_form_factor(x, n, quad):
    """Form factor from a differential area (x (N, 3), normal n) to quads (N, 4, 3).

    Lambert's contour formula ``F = 1/(2 pi) sum_i gamma_i n . (R_i x R_{i+1}) / |R_i x R_{i+1}|``
    over the polygon clipped to the half-space in front of the receiver (Sutherland-Hodgman).
    """
    v = quad - x[:, None, :]
    dist = np.einsum("nkj,nj->nk", v, n) - _HORIZON_M
    # clip against n . v >= 0: every edge gives its start (if inside) and its crossing
    nxt = np.roll(v, -1, axis=1)
    d0, d1 = dist, np.roll(dist, -1, axis=1)
    inside0 = d0 >= 0
    cross = (d0 >= 0) != (d1 >= 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        tc = np.where(cross, d0 / (d0 - d1), 0.0)
    xing = v + tc[..., None] * (nxt - v)
    pts = np.stack([v, xing], axis=2).reshape(len(x), 8, 3)
    keep = np.stack([inside0, cross], axis=2).reshape(len(x), 8)
    # compact the kept vertices to the front, pad with the last kept one (zero-length edges)
    order = np.argsort(~keep, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    count = keep.sum(axis=1)
    last = np.maximum(count - 1, 0)
    slot = np.arange(8)[None, :]
    pad = slot > last[:, None]
    lastv = np.take_along_axis(pts, last[:, None, None].repeat(3, axis=2), axis=1)
    pts = np.where(pad[..., None], lastv, pts)
    u = pts / np.maximum(np.linalg.norm(pts, axis=2, keepdims=True), 1e-300)
    un = np.roll(u, -1, axis=1)
    cr = np.cross(u, un)
    crn = np.linalg.norm(cr, axis=2)
    gamma = np.arccos(np.clip(np.einsum("nkj,nkj->nk", u, un), -1.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        term = np.where(crn > 1e-15, gamma * np.einsum("nkj,nj->nk", cr, n) / crn, 0.0)
    form = np.abs(term.sum(axis=1)) / (2.0 * np.pi)
    return np.where(count >= 3, form, 0.0)



def _chunks(n_recv: int, n_src: int):
    step = max(1, _PAIR_BUDGET // max(n_src, 1))
    for i in range(0, n_recv, step):
        yield slice(i, min(i + step, n_recv))


def _need_visibility(scene: Scene, visibility: bool) -> _Occluder | None:
    return _Occluder(scene) if visibility else None


@dataclass(frozen=True)
class IndirectStats:
    """How the fast path spent its work: sources, clusters, computed nodes, exact and
    interpolated pixels, receiver-cluster pairs examined, returns emitted."""

    n_sources: int
    n_clusters: int
    n_nodes: int
    n_exact_px: int
    n_interpolated_px: int
    n_pairs: int
    n_returns: int


def indirect_reference(truth: GroundTruth, sources: Sources, /, *, scene: Scene,
                       etendue_m2sr: NDArray[np.float64], electrons_per_w: float,
                       reflectivity: float, frequencies_hz: ArrayLike,
                       visibility: bool = True) -> tuple[NDArray[np.complex128], NDArray]:
    """Brute-force indirect light: every source sample at every pixel, exact path per pair.

    No grid, no interpolation, no clustering, no path bins.

    Returns
    -------
    phasor : ndarray of complex128, shape (F, H, W)
        ``sum over pairs of electrons * exp(i 2 pi f L / c)``, L the full path (fundamental).
    electrons : ndarray of shape (H, W)
        Indirect signal electrons per sample.
    """
    f = np.atleast_1d(np.asarray(frequencies_hz, dtype=np.float64))
    h, w = truth.radial_m.shape
    idx = np.flatnonzero(truth.valid.ravel())
    x = truth.points.reshape(-1, 3)[idx]
    n = truth.normals.reshape(-1, 3)[idx]
    rad = truth.radial_m.ravel()[idx]
    scale = (reflectivity**2 / np.pi) * etendue_m2sr.ravel()[idx] * electrons_per_w
    occ = _need_visibility(scene, visibility)
    tree = _source_tree(sources, 0)
    z = np.zeros((len(f), h * w), dtype=np.complex128)
    e = np.zeros(h * w)
    k = 2.0 * np.pi * f / SPEED_OF_LIGHT
    for sl in _chunks(len(idx), len(sources)):
        rec, wts, path, _ = _pairs(x[sl], n[sl], sources, tree, occ, 0.0)
        nr = sl.stop - sl.start
        wts = wts * scale[sl][rec]
        total = path + rad[sl][rec]
        e[idx[sl]] = np.bincount(rec, weights=wts, minlength=nr)
        for i, ki in enumerate(k):
            re = np.bincount(rec, weights=wts * np.cos(ki * total), minlength=nr)
            im = np.bincount(rec, weights=wts * np.sin(ki * total), minlength=nr)
            z[i, idx[sl]] = re + 1j * im
    return z.reshape(len(f), h, w), e.reshape(h, w)


def _node_axis(size: int, step: int) -> NDArray[np.intp]:
    ax = np.arange(0, size, step, dtype=np.intp)
    if ax[-1] != size - 1:
        ax = np.append(ax, size - 1)
    return ax


def _refine_axis(ax: NDArray[np.intp]) -> NDArray[np.intp]:
    mid = (ax[:-1] + ax[1:]) // 2
    return np.unique(np.concatenate([ax, mid]))


class _Binner:
    """Histograms of irradiance over the path |y - e| + |x - y| in fixed bins, with a node cache."""

    def __init__(self, sources: Sources, x_all: NDArray[np.float64], bin_m: float,
                 n_pixels: int, occluder: _Occluder | None, *, cluster_levels: int,
                 cluster_distance: float) -> None:
        lo = np.minimum(x_all.min(axis=0), sources.points.min(axis=0))
        hi = np.maximum(x_all.max(axis=0), sources.points.max(axis=0))
        r_max = float(np.linalg.norm(hi - lo))
        self.sources = sources
        self.tree = _source_tree(sources, cluster_levels)
        self.cluster_distance = float(cluster_distance)
        self.occluder = occluder
        self.origin = float(sources.path_m.min())
        self.bin_m = float(bin_m)
        self.k = math.ceil((float(sources.path_m.max()) + r_max - self.origin) / bin_m) + 2
        self.row_of = np.full(n_pixels, -1, dtype=np.intp)  # pixel -> row in the store
        self.e = np.zeros((0, self.k))
        self.el = np.zeros((0, self.k))
        self.pairs = 0

    def histogram(self, x, n) -> tuple[NDArray, NDArray]:
        """(R, K) irradiance and irradiance * path per bin of receivers ``x`` (R, 3)."""
        nr = len(x)
        e = np.zeros(nr * self.k)
        el = np.zeros(nr * self.k)
        for sl in _chunks(nr, 16 * len(self.tree[-1].power_w)):
            rec, wts, path, examined = _pairs(x[sl], n[sl], self.sources, self.tree,
                                              self.occluder, self.cluster_distance)
            self.pairs += examined
            b = np.clip(((path - self.origin) / self.bin_m).astype(np.intp), 0, self.k - 1)
            flat = (rec + sl.start) * self.k + b
            e += np.bincount(flat, weights=wts, minlength=nr * self.k)
            el += np.bincount(flat, weights=wts * path, minlength=nr * self.k)
        return e.reshape(nr, self.k), el.reshape(nr, self.k)

    def nodes(self, pix: NDArray[np.intp], points, normals) -> NDArray[np.intp]:
        """Store rows of the flat pixels ``pix`` (computed once each)."""
        new = np.unique(pix[self.row_of[pix] < 0])
        if len(new):
            e, el = self.histogram(points[new], normals[new])
            self.row_of[new] = len(self.e) + np.arange(len(new))
            self.e = np.concatenate([self.e, e])
            self.el = np.concatenate([self.el, el])
        return self.row_of[pix]

    def phasor(self, rows: NDArray[np.intp], k_rad_per_m) -> NDArray[np.complex128]:
        """``sum_b E_b exp(i k L_b)`` per frequency of stored rows: (F, len(rows))."""
        return _phasor(self.e[rows], self.el[rows], k_rad_per_m)


def _phasor(e, el, k_rad_per_m) -> NDArray[np.complex128]:
    with np.errstate(invalid="ignore", divide="ignore"):
        path = np.where(e > 0, el / e, 0.0)
    return np.stack([np.sum(e * np.exp(1j * k * path), axis=1) for k in k_rad_per_m])


def indirect_returns(truth: GroundTruth, sources: Sources, /, *, scene: Scene,
                     etendue_m2sr: NDArray[np.float64], electrons_per_w: float,
                     reflectivity: float, frequencies_hz: ArrayLike, grid_step_px: int = 8,
                     refine_tolerance: float = 0.01, path_bin_m: float = 0.05,
                     cluster_levels: int = 3, cluster_distance: float = 12.0,
                     visibility: bool = True,
                     delay_m: NDArray[np.float64] | float = 0.0,
                     ) -> tuple[Returns, IndirectStats]:
    """Indirect light as MULTIPATH ``Returns``: adaptive coarse grid, bilinear interpolation.

    Parameters
    ----------
    truth : GroundTruth
        The pixels' scene points and normals (camera frame).
    sources : Sources
        The secondary sources (``flood_sources`` / ``spot_sources``).
    scene : Scene
        For the visibility tests.
    etendue_m2sr : ndarray of shape (H, W)
        Per-pixel light gathering (``light.pixel_etendue_m2sr``).
    electrons_per_w, reflectivity : float
        Photo-electrons per W on a pixel over one sample; the scene's albedo (both bounces).
    frequencies_hz : array_like
        Used by the smoothness test.
    grid_step_px : int
        Step (px) of the coarsest grid; 1 computes every pixel exactly (still binned).
    refine_tolerance : float
        A cell is interpolated when its corners' phasors agree with their mean within this
        fraction of its magnitude at every frequency (and its pixels see one smooth surface);
        otherwise it is split in four, down to single pixels (quadtree).
    path_bin_m : float
        Width of the path-length bins (m).
    cluster_levels : int
        Levels of the source tree: level l groups ``2^l x 2^l`` neighbours of the emitter grid
        (when they lie on one smooth surface); 0 switches the grouping off.
    cluster_distance : float
        A group acts as one point source at its power centroid for receivers farther than
        this many group radii (error ~ (1 / cluster_distance)^2 of its contribution, less as
        the first order cancels at the centroid); nearer receivers see its sub-groups.
    visibility : bool
        Occlusion tests (off: every pair facing each other exchanges light).
    delay_m : float or ndarray of shape (H, W)
        Electronic delay of each pixel's light, copied onto its indirect returns.

    Returns
    -------
    returns : Returns
        Kind MULTIPATH, one per pixel and occupied path bin.
    stats : IndirectStats
    """
    if grid_step_px < 1 or not path_bin_m > 0 or not refine_tolerance >= 0:
        msg = f"{grid_step_px=} must be >= 1, {path_bin_m=} > 0, {refine_tolerance=} >= 0"
        raise InputError("indirect_returns", "options", msg)
    h, w = truth.radial_m.shape
    valid = truth.valid
    if len(sources) == 0 or not valid.any():
        empty = Returns(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0),
                        np.zeros(0, np.uint8))
        return empty, IndirectStats(len(sources), 0, 0, 0, 0, 0, 0)
    f = np.atleast_1d(np.asarray(frequencies_hz, dtype=np.float64))
    k_rad = 2.0 * np.pi * f / SPEED_OF_LIGHT
    pts = truth.points.reshape(-1, 3)
    nrm = truth.normals.reshape(-1, 3)
    rad = truth.radial_m
    binner = _Binner(sources, pts[valid.ravel()], path_bin_m, h * w,
                     _need_visibility(scene, visibility), cluster_levels=cluster_levels,
                     cluster_distance=cluster_distance)

    pending = valid.copy()
    out_pix, out_e, out_el = [], [], []
    n_exact = n_interp = 0
    rn, cn = _node_axis(h, grid_step_px), _node_axis(w, grid_step_px)
    while pending.any():
        # pending pixels that are nodes of this level: exact
        node_px = np.zeros((h, w), dtype=bool)
        node_px[np.ix_(rn, cn)] = True
        here = pending & node_px
        if here.any():
            pix = np.flatnonzero(here.ravel())
            rows = binner.nodes(pix, pts, nrm)
            out_pix.append(pix)
            out_e.append(binner.e[rows])
            out_el.append(binner.el[rows])
            n_exact += len(pix)
            pending &= ~here
        if not pending.any() or (len(rn) < 2 and len(cn) < 2):
            break
        pr, pc = np.nonzero(pending)
        i0 = np.clip(np.searchsorted(rn, pr, side="right") - 1, 0, max(len(rn) - 2, 0))
        j0 = np.clip(np.searchsorted(cn, pc, side="right") - 1, 0, max(len(cn) - 2, 0))
        i1 = np.minimum(i0 + 1, len(rn) - 1)
        j1 = np.minimum(j0 + 1, len(cn) - 1)
        corners = [(i0, j0), (i0, j1), (i1, j0), (i1, j1)]
        corner_px = [rn[a] * w + cn[b] for a, b in corners]
        corner_ok = np.all([valid.ravel()[cp] for cp in corner_px], axis=0)
        corner_ok &= (rn[i1] > rn[i0]) & (cn[j1] > cn[j0])
        # geometry: the pixel lies on the corners' smooth surface
        ty = np.where(rn[i1] > rn[i0], (pr - rn[i0]) / np.maximum(rn[i1] - rn[i0], 1), 0.0)
        tx = np.where(cn[j1] > cn[j0], (pc - cn[j0]) / np.maximum(cn[j1] - cn[j0], 1), 0.0)
        bw = [(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx]
        with np.errstate(invalid="ignore"):
            bil = sum(b * rad.ravel()[cp] for b, cp in zip(bw, corner_px, strict=True))
            geo = np.abs(rad[pr, pc] - bil) <= 0.01 * rad[pr, pc]
            cos2 = math.cos(math.radians(2.0))
            for cp in corner_px:
                geo &= np.einsum("ij,ij->i", nrm[pr * w + pc], nrm[cp]) >= cos2
        cell = i0 * len(cn) + j0
        cell_geo = np.ones(len(rn) * len(cn), dtype=bool)
        np.logical_and.at(cell_geo, cell, geo & corner_ok)
        cand = cell_geo[cell]
        # radiometry: interpolating the corners reproduces the exact light at the cell's
        # centre and edge midpoints (the nodes the next level would add)
        smooth = np.zeros(len(pr), dtype=bool)
        if cand.any():
            ucell, first = np.unique(cell[cand], return_index=True)
            idx = np.flatnonzero(cand)[first]
            ra, rb = rn[i0[idx]], rn[i1[idx]]
            ca, cb = cn[j0[idx]], cn[j1[idx]]
            rm, cm = (ra + rb) // 2, (ca + cb) // 2
            good = np.ones(len(idx), dtype=bool)
            c_rows = [binner.nodes(cp[idx], pts, nrm) for cp in corner_px]
            for tr, tc in ((rm, cm), (ra, cm), (rb, cm), (rm, ca), (rm, cb)):
                test = good & ~(((tr == ra) | (tr == rb)) & ((tc == ca) | (tc == cb)))
                test &= valid[tr, tc]
                if not test.any():
                    continue
                t_ = np.flatnonzero(test)
                exact_rows = binner.nodes(tr[t_] * w + tc[t_], pts, nrm)
                my = (tr[t_] - ra[t_]) / (rb[t_] - ra[t_])
                mx = (tc[t_] - ca[t_]) / (cb[t_] - ca[t_])
                mw = [(1 - my) * (1 - mx), (1 - my) * mx, my * (1 - mx), my * mx]
                e_b = np.zeros((len(t_), binner.k))
                el_b = np.zeros_like(e_b)
                for b, rows in zip(mw, c_rows, strict=True):
                    e_b += b[:, None] * binner.e[rows[t_]]
                    el_b += b[:, None] * binner.el[rows[t_]]
                z_int = _phasor(e_b, el_b, k_rad)
                z_ex = binner.phasor(exact_rows, k_rad)
                err = np.abs(z_int - z_ex).max(axis=0)
                good[t_] = err <= refine_tolerance * np.abs(z_ex).min(axis=0)
            cell_smooth = np.zeros(len(rn) * len(cn), dtype=bool)
            cell_smooth[ucell] = good
            smooth = cell_smooth[cell] & cand
        if smooth.any():
            sel = np.flatnonzero(smooth)
            for start in range(0, len(sel), 4096):
                s_ = sel[start:start + 4096]
                e_b = np.zeros((len(s_), binner.k))
                el_b = np.zeros_like(e_b)
                for b, cp in zip(bw, corner_px, strict=True):
                    rows = binner.row_of[cp[s_]]
                    e_b += b[s_, None] * binner.e[rows]
                    el_b += b[s_, None] * binner.el[rows]
                out_pix.append(pr[s_] * w + pc[s_])
                out_e.append(e_b)
                out_el.append(el_b)
            n_interp += len(sel)
            pending[pr[sel], pc[sel]] = False
        rn, cn = _refine_axis(rn), _refine_axis(cn)

    pixel, e_all, el_all = [], [], []
    for p_, e_, el_ in zip(out_pix, out_e, out_el, strict=True):
        r_i, b_i = np.nonzero(e_ > 0)
        pixel.append(p_[r_i])
        e_all.append(e_[r_i, b_i])
        el_all.append(el_[r_i, b_i])
    pixel = np.concatenate(pixel).astype(np.int64)
    e_all = np.concatenate(e_all)
    el_all = np.concatenate(el_all)
    scale = (reflectivity**2 / np.pi) * etendue_m2sr.ravel()[pixel] * electrons_per_w
    path = el_all / e_all + rad.ravel()[pixel]
    delay = np.broadcast_to(np.asarray(delay_m, dtype=np.float64), (h, w)).ravel()[pixel]
    ret = Returns(pixel, e_all * scale, path, delay.copy(),
                  np.full(len(pixel), MULTIPATH, np.uint8))
    stats = IndirectStats(len(sources), len(binner.tree[-1].power_w), len(binner.e), n_exact,
                          n_interp, binner.pairs, len(ret))
    return ret, stats


# ---- the two-path form -------------------------------------------------------------------------


def two_path_bias_m(frequency_hz: ArrayLike, /, *, relative_amplitude: float,
                    extra_path_m: float) -> NDArray[np.float64]:
    """Distance bias (m, half path) of a second return of relative amplitude a, extra path dL.

    ``c / (4 pi f) * atan2(a sin(theta), 1 + a cos(theta))``, ``theta = 2 pi f dL / c``.

    Examples
    --------
    >>> round(float(two_path_bias_m(100e6, relative_amplitude=0.0, extra_path_m=0.5)), 12)
    0.0
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    theta = 2.0 * np.pi * f * extra_path_m / SPEED_OF_LIGHT
    a = relative_amplitude
    lag = np.arctan2(a * np.sin(theta), 1.0 + a * np.cos(theta))
    return SPEED_OF_LIGHT / (4.0 * np.pi * f) * lag


# ---- the effect --------------------------------------------------------------------------------


class MultipathParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    model: Literal["raycast", "two_path"] = Field(
        "raycast", description="one-bounce ray casting, or the parametric two-path form")
    flood_samples: tuple[int, int] = Field(
        (36, 48), description="(rows, cols) of emitter rays sampling the flood-lit scene")
    grid_step_px: int = Field(8, ge=1, description="coarsest grid step (px) of the fast path")
    refine_tolerance: float = Field(
        0.01, ge=0, description="relative error of the interpolated indirect phasor at a cell's "
        "centre and edge midpoints above which the cell is split (quadtree)")
    path_bin_m: float = Field(0.05, gt=0, description="path-length bin of the indirect returns (m)")
    cluster_levels: int = Field(
        3, ge=0, description="levels of the source tree (2^l x 2^l neighbours); 0: no grouping")
    cluster_distance: float = Field(
        12.0, gt=0, description="a source group acts as one point beyond this many radii")
    visibility: bool = Field(True, description="occlusion tests between receiver and source")
    relative_amplitude: float = Field(
        0.1, ge=0, description="two_path: second return's amplitude relative to the direct")
    extra_path_m: float = Field(0.3, ge=0, description="two_path: its extra path length (m)")


class Multipath(Effect):
    """One-bounce indirect light (``raycast``) or a second return (``two_path``)."""

    name = "multipath"
    Params = MultipathParams
    covariates = ("frequency_hz", "ray_x", "ray_y")
    signature = ("the one-bounce light of the set's own meshes (ray cast on its camera, albedo "
                 "free): scene-dependent, DIFFERS between frequencies; in spot mode, the "
                 "modulated light between the spots")
    reduced_by = ("spot-mode direct/global separation: the light between the spots measures "
                  "the indirect light of each new scene (tofeval.pipeline.separation)")

    def __init__(self, params=None) -> None:
        super().__init__(params)
        self._cache: dict = {}
        self.last_stats: IndirectStats | None = None

    def __getstate__(self) -> dict:
        # the cache holds scenes (Open3D objects) and large arrays: never pickled
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def returns(self, returns: Returns, ctx: Context) -> Returns:
        p = self.params
        if p.model == "two_path":
            d = returns.kind == DIRECT
            twin = Returns(returns.pixel[d], returns.electrons[d] * p.relative_amplitude,
                           returns.path_m[d] + p.extra_path_m, returns.delay_m[d],
                           np.full(int(d.sum()), MULTIPATH, np.uint8))
            return returns.concat(twin)
        if isinstance(ctx.scene, Plane):  # one plane cannot light itself
            return returns
        unit = self._unit_returns(ctx)
        if len(unit) == 0:
            return returns
        delay = _pixel_delay(returns, ctx.shape)
        scale = ctx.conditions.reflectivity**2 * ctx.electrons_per_w
        extra = Returns(unit.pixel, unit.electrons * scale, unit.path_m,
                        delay.ravel()[unit.pixel], unit.kind)
        return returns.concat(extra)

    def _unit_returns(self, ctx: Context) -> Returns:
        """Indirect returns for unit albedo and unit electrons per W (cached per geometry)."""
        p = self.params
        cfg = ctx.config
        key = (id(ctx.scene), tuple(np.round(ctx.emitter_offset_m, 12)),
               cfg.light.model_dump_json(), cfg.camera.model_dump_json(),
               tuple(ctx.frequencies_hz))
        hit = self._cache.get(key)
        if hit is not None and hit[0] is ctx.scene:
            return hit[1]
        src = sources_for(ctx, flood_samples=p.flood_samples)
        ret, stats = indirect_returns(
            ctx.truth, src, scene=ctx.scene, etendue_m2sr=ctx.etendue_m2sr, electrons_per_w=1.0,
            reflectivity=1.0, frequencies_hz=ctx.frequencies_hz, grid_step_px=p.grid_step_px,
            refine_tolerance=p.refine_tolerance, path_bin_m=p.path_bin_m,
            cluster_levels=p.cluster_levels, cluster_distance=p.cluster_distance,
            visibility=p.visibility)
        self.last_stats = stats
        if len(self._cache) >= 4:
            self._cache.clear()
        self._cache[key] = (ctx.scene, ret)
        return ret

    # ---- signature ---------------------------------------------------------------------------
    # The physics of the set's own scene: the ray-cast one-bounce ratio rho of every point
    # (point-table columns INDIRECT_COLUMNS, tofeval.effects.indirect), with the albedo factor a
    # free: bias = c / (4 pi f) arg(1 + a rho), refined by the fit's damped Gauss-Newton from
    # its linearisation at a = 0. Spot sets: the measured global/direct channel, linear.
    nonlinear = True

    def _columns(self, points, albedo: float):
        from tofeval.effects.indirect import bias_slope

        f = np.asarray(points["frequency_hz"], dtype=np.float64)
        cols, names = [], []
        rho = _indirect(points)
        if rho is not None:
            cols.append(bias_slope(rho, f, albedo))
            names.append("albedo")
        glob = _global_column(points)
        if glob is not None:
            cols.append(glob)
            names.append("global_gain")
        return cols, names

    def basis(self, points):
        cols, names = self._columns(points, 0.0)
        self.basis_names_ = tuple(names)
        return np.column_stack(cols) if cols else None

    def basis_at(self, points, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        a = float(coef[0]) if getattr(self, "basis_names_", ())[:1] == ("albedo",) else 0.0
        cols, _ = self._columns(points, a)
        return np.column_stack(cols) if cols else np.zeros((len(points), 0))

    def predict(self, points, coef):
        from tofeval.effects.indirect import bias_m

        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        names = getattr(self, "basis_names_", ())
        out = np.zeros(len(points))
        f = np.asarray(points["frequency_hz"], dtype=np.float64)
        for name, c in zip(names, coef, strict=False):
            col = _indirect(points) if name == "albedo" else _global_column(points)
            if col is None:  # rows without that light (planes, no light between spots)
                continue
            out += bias_m(col, f, float(c)) if name == "albedo" else c * col
        return out

    def identifiable(self, points) -> bool:
        """The set ships a mesh that lights itself (flood) or measures the light between its
        spots (spots): a bare plane cannot test multipath."""
        return _indirect(points) is not None or _global_column(points) is not None

    def untestable_reason(self, points) -> str:
        if getattr(points, "attrs", {}).get("illumination") == "spots":
            return "no spot of this set has light between the spots to measure"
        return ("the set's scenes are planes (one plane cannot light itself): ship the scene's "
                "meshes in scenes/ to test multipath")

    def parameters_from_fit(self, coef):
        names = getattr(self, "basis_names_", None)
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        if names is None or len(names) != len(coef):
            return super().parameters_from_fit(coef)
        return dict(zip(names, map(float, coef), strict=True))


#: the point-table columns of the ray-cast one-bounce ratio (``tofeval.effects.indirect``)
INDIRECT_COLUMNS = ("indirect_re", "indirect_im")


def _indirect(points) -> NDArray[np.complex128] | None:
    """The ray-cast ratio of every point, or None where the set has none (planes, spots)."""
    if not all(c in getattr(points, "columns", ()) for c in INDIRECT_COLUMNS):
        return None
    rho = (np.asarray(points["indirect_re"], dtype=np.float64)
           + 1j * np.asarray(points["indirect_im"], dtype=np.float64))
    rho = np.where(np.isfinite(rho), rho, 0.0)
    return rho if np.any(rho != 0) else None


def _global_column(points) -> NDArray[np.float64] | None:
    """Spot sets: the bias the measured global light makes, per unit gain (or None)."""
    if not all(c in getattr(points, "columns", ()) for c in GLOBAL_COLUMNS):
        return None
    f = np.asarray(points["frequency_hz"], dtype=np.float64)
    rho = (np.asarray(points["global_re"], dtype=np.float64)
           + 1j * np.asarray(points["global_im"], dtype=np.float64))
    col = -SPEED_OF_LIGHT / (4.0 * np.pi * f) * np.angle(1.0 - rho)
    col = np.where(np.isfinite(col), col, 0.0)
    return col if np.any(col != 0) else None


def _pixel_delay(returns: Returns, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Electronic delay (as path, m) of each pixel's direct light; elsewhere the median."""
    h, w = shape
    d = returns.kind == DIRECT
    if not d.any():
        return np.zeros((h, w))
    cnt = np.bincount(returns.pixel[d], minlength=h * w)
    tot = np.bincount(returns.pixel[d], weights=returns.delay_m[d], minlength=h * w)
    fill = float(np.median(returns.delay_m[d]))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(cnt > 0, tot / np.maximum(cnt, 1), fill)
    return out.reshape(h, w)


def _register() -> None:
    # tofeval.effects lists this class in REGISTRY itself; when this module is imported on its
    # own (after the catalog), register it there.
    import tofeval.effects as catalog

    reg = getattr(catalog, "register", None)
    if reg is not None:
        reg(Multipath)


_register()

__all__ = ["GLOBAL_COLUMNS", "INDIRECT_COLUMNS", "IndirectStats", "Multipath", "MultipathParams",
           "Sources", "flood_sources", "indirect_reference", "indirect_returns", "sources_for",
           "spot_sources", "two_path_bias_m"]

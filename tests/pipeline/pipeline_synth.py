"""Synthetic raw frames built from the equations alone (no simulator): shared by the pipeline tests.

``S_k = B + A cos(phi - theta_k)``, ``theta_k = k pi / 2``; ``phi = 2 pi f L / c`` for a light path
``L = |x - e| + |x|``.
"""

from __future__ import annotations

import numpy as np
from scipy.constants import c

THETA = np.arange(4) * np.pi / 2


def raw_from_phase(phase_rad, amplitude_dn, offset_dn=0.0):
    """Raw samples ``(..., 4, H, W)`` from phase ``(..., H, W)``; amplitude/offset broadcast."""
    phase = np.asarray(phase_rad, dtype=np.float64)
    amp = np.broadcast_to(np.asarray(amplitude_dn, dtype=np.float64), phase.shape)
    off = np.broadcast_to(np.asarray(offset_dn, dtype=np.float64), phase.shape)
    th = THETA.reshape((4,) + (1,) * 2)
    return off[..., None, :, :] + amp[..., None, :, :] * np.cos(phase[..., None, :, :] - th)


def path_phase(path_m, frequency_hz):
    """Unwrapped phase ``2 pi f L / c`` of a light path."""
    return 2 * np.pi * frequency_hz * np.asarray(path_m) / c


def plane_range(rays, normal, offset_m):
    """Range t along unit rays ``(..., 3)`` to the plane ``normal . x = offset``."""
    n = np.asarray(normal, dtype=np.float64)
    return offset_m / (np.asarray(rays) @ n)


def bistatic_path(points, emitter_offset_m):
    """``|x - e| + |x|`` for points ``(..., 3)``."""
    x = np.asarray(points, dtype=np.float64)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    return np.linalg.norm(x - e, axis=-1) + np.linalg.norm(x, axis=-1)


def gaussian_blobs(shape, centres_uv, sigma_px, peak, *, radius_px=6):
    """Point-sampled Gaussian blobs ``peak exp(-r^2 / 2 sigma^2)`` at sub-pixel (u, v) centres.

    Returns the image and, for each pixel, the index of the blob that contributes most (-1: none).
    """
    h, w = shape
    img = np.zeros(shape)
    best = np.zeros(shape)
    owner = np.full(shape, -1)
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (len(centres_uv),))
    pk = np.broadcast_to(np.asarray(peak, dtype=np.float64), (len(centres_uv),))
    for j, (u0, v0) in enumerate(centres_uv):
        r0, c0 = round(v0), round(u0)
        rs = slice(max(r0 - radius_px, 0), min(r0 + radius_px + 1, h))
        cs = slice(max(c0 - radius_px, 0), min(c0 + radius_px + 1, w))
        yy, xx = np.mgrid[rs, cs]
        g = pk[j] * np.exp(-((xx - u0) ** 2 + (yy - v0) ** 2) / (2 * sig[j] ** 2))
        img[rs, cs] += g
        better = g > best[rs, cs]
        owner[rs, cs] = np.where(better, j, owner[rs, cs])
        best[rs, cs] = np.maximum(best[rs, cs], g)
    return img, owner


def lattice_centres(shape, pitch_px, margin_px, rng, jitter_px=0.5):
    """Square lattice of (u, v) centres with uniform sub-pixel jitter of +-jitter_px."""
    h, w = shape
    v, u = np.mgrid[margin_px : h - margin_px : pitch_px, margin_px : w - margin_px : pitch_px]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    return uv + rng.uniform(-jitter_px, jitter_px, uv.shape)


def seen_surface_points(truth, rows, cols, intrinsics, scene):
    """The surface point each spot's representative pixel ``(rows, cols)`` sees, from the
    simulator's truth (``SpotTruth`` entries of those spots): imaged at
    ``q = c + w (x_bar - c)`` (docs/physics.md section 5.1), found by the scene's own ray
    cast."""
    from tofeval.camera import spot_light_origin

    qu = spot_light_origin(truth.u, cols, truth.sigma_px, truth.footprint_weight)
    qv = spot_light_origin(truth.v, rows, truth.sigma_px, truth.footprint_weight)
    rays = intrinsics.rays_at(qu, qv)
    return scene.cast(np.zeros(3), rays).t[:, None] * rays


def truth_subset(truth, index):
    """The ``SpotTruth`` of the spots ``index`` (every per-spot field indexed)."""
    import dataclasses

    return dataclasses.replace(truth, **{f.name: getattr(truth, f.name)[index]
                                         for f in dataclasses.fields(truth)})

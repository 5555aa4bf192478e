"""``mixed_returns``: a pixel whose footprint straddles two depths returns the sum of both.

A pixel's footprint on the scene is a square of rays, not its centre ray. Where it straddles a
depth edge, a fraction ``f`` of it lies on the near surface and ``1 - f`` on the far one, and the
pixel sums both returns as phasors:

    Z = f A1 e^{i phi1} + (1 - f) A2 e^{i phi2}

(A1, A2: the pixel's amplitude were it entirely on either surface; their ratio carries the
1 / d^2 of the flood's irradiance). Its phase lies between the surfaces' (a "flying pixel") and
differs between frequencies. Unlike ``flying_pixels`` (a fixed fraction of the neighbours'
phasor) the fraction here follows from the scene: forward model (flood light; the ``returns``
hook), every pixel next to a depth step larger than ``jump_m`` (or whose centre ray misses the
scene beside one that hits) is split into ``subsamples`` x ``subsamples`` sub-pixels, each with
its own ray, hit, irradiance, etendue (exact solid angle of its square) and path, which replace
the pixel's direct return. A delay or an electron scale that earlier ``returns`` hooks gave the
pixel's direct return is kept. Spot light is left unchanged (a spot's own footprint on a depth
edge is not modelled).

Signature: the mixture with the other surface's phasor, as ``flying_pixels`` fits it: at points
next to a depth edge, ``c / (4 pi f) arg((1 - m) + m R)`` with ``R`` the ideal phasor of the 8
neighbours relative to the point's own (``neighbour_phasor_re/_im``) and ``m`` the mean
fraction of the footprint that lies on the other surface, seen through the neighbours (a
straight edge through the footprint with fraction ``f`` beyond it puts about 3 of the 8
neighbours there: ``m ~ 8 f / 3``).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect
from tofeval.effects.flying_pixels import FlyingPixels, edge_pixels
from tofeval.sim.forward import DIRECT, Returns
from tofeval.sim.scene import GroundTruth


class MixedReturnsParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    subsamples: int = Field(4, ge=2, le=16, description="sub-pixels per side of a pixel split "
                            "at a depth edge (n x n rays)")
    jump_m: float = Field(0.05, gt=0, description="distance step (m) between neighbouring "
                          "pixels that makes an edge")


def _triangle_solid_angle(a, b, c):
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1.0 + np.einsum("...i,...i->...", a, b) + np.einsum("...i,...i->...", b, c) \
        + np.einsum("...i,...i->...", c, a)
    return 2.0 * np.arctan2(num, den)


def split_pixels(radial_m: np.ndarray, jump_m: float) -> np.ndarray:
    """``(H, W)`` pixels to split: next to a depth step, or missing the scene beside a hit."""
    seen = np.isfinite(radial_m)
    pad = np.pad(seen, 1, mode="constant")
    h, w = seen.shape
    beside = np.zeros_like(seen)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            beside |= pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
    return edge_pixels(radial_m, jump_m) | (beside & ~seen)


class MixedReturns(Effect):
    """Sub-pixel footprints at depth edges (flood): the pixel sums the surfaces it straddles."""

    name = "mixed_returns"
    Params = MixedReturnsParams
    covariates = ("depth_step_m",)
    signature = ("1 px at depth edges, between the surfaces, by the footprint's fraction on "
                 "each; differs between frequencies")
    separating_hint = ("a depth edge (a box in front of a wall) at several distances and "
                       "sub-pixel positions")
    reduced_by = "dropping the pixels at depth edges (the neighbours' depth step)"
    nonlinear = True
    #: named candidate only: its signature is flying_pixels' (a tie with it by construction)
    default_candidate = False
    #: draws nothing (the simulator may keep the signal)
    deterministic_signal = True

    def _signature(self) -> FlyingPixels:
        return FlyingPixels({"mix": 0.3, "jump_m": self.params.jump_m})

    # ---- forward ---------------------------------------------------------------------------
    def sub_returns(self, ctx, pixels: np.ndarray) -> Returns:
        """Direct returns of the ``n x n`` sub-pixels of flat ``pixels`` (pixel = its pixel)."""
        from tofeval.sim import light as light_mod

        n = self.params.subsamples
        cam = ctx.config.camera
        intr = ctx.intrinsics
        w = intr.width
        r, c = np.divmod(np.asarray(pixels, dtype=np.int64), w)
        edges = np.arange(n + 1) / n - 0.5  # sub-square corners, pixel units
        # corners (P, n + 1, n + 1): u = c + edges[b], v = r + edges[a]
        u = c[:, None, None] + edges[None, None, :]
        v = r[:, None, None] + edges[None, :, None]
        u, v = np.broadcast_arrays(u, v)
        corners = intr.rays_at(u.ravel(), v.ravel()).reshape(*u.shape, 3)
        a_, b_ = corners[:, :-1, :-1], corners[:, :-1, 1:]
        c_, d_ = corners[:, 1:, 1:], corners[:, 1:, :-1]
        omega = _triangle_solid_angle(a_, b_, c_) + _triangle_solid_angle(a_, c_, d_)
        mid = (edges[:-1] + edges[1:]) / 2
        uc = c[:, None, None] + mid[None, None, :]
        vc = r[:, None, None] + mid[None, :, None]
        uc, vc = np.broadcast_arrays(uc, vc)
        rays = intr.rays_at(uc.ravel(), vc.ravel()).reshape(-1, 3)
        etendue = (cam.aperture_area_m2 * rays[:, 2] * omega.ravel() * cam.lens_transmission
                   * cam.fill_factor)
        hits = ctx.scene.cast(np.zeros(3), rays)
        t = np.where(hits.hit, hits.t, np.nan)
        truth = GroundTruth(t[None, :], (t[:, None] * rays)[None], hits.normal[None])
        sub = light_mod.flood_returns(
            light_cfg=ctx.config.light, intrinsics=intr, truth=truth,
            emitter_offset_m=ctx.emitter_offset_m, reflectivity=ctx.conditions.reflectivity,
            etendue_m2sr=etendue[None, :], electrons_per_w=ctx.electrons_per_w)
        owner = np.repeat(np.asarray(pixels, dtype=np.int64), n * n)
        return Returns.direct(owner[sub.pixel], sub.electrons, sub.path_m)

    def returns(self, returns, ctx):
        if ctx.config.light.kind != "flood":
            return returns
        split = split_pixels(ctx.truth.radial_m, self.params.jump_m)
        if not split.any():
            return returns
        pixels = np.flatnonzero(split.ravel())
        sub = self.sub_returns(ctx, pixels)
        if len(sub) == 0:
            return returns
        replaced = (returns.kind == DIRECT) & split.ravel()[returns.pixel]
        # what earlier hooks did to a replaced direct return: its delay, its electron scale
        from tofeval.sim import light as light_mod

        pristine = light_mod.flood_returns(
            light_cfg=ctx.config.light, intrinsics=ctx.intrinsics, truth=ctx.truth,
            emitter_offset_m=ctx.emitter_offset_m, reflectivity=ctx.conditions.reflectivity,
            etendue_m2sr=ctx.etendue_m2sr, electrons_per_w=ctx.electrons_per_w)
        base = np.zeros(ctx.intrinsics.width * ctx.intrinsics.height)
        base[pristine.pixel] = pristine.electrons
        npix = base.size
        scale = np.full(npix, np.nan)
        delay = np.zeros(npix)
        idx = np.flatnonzero(replaced)
        px = returns.pixel[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale[px] = np.where(base[px] > 0, returns.electrons[idx] / base[px], np.nan)
        delay[px] = returns.delay_m[idx]
        known = scale[np.isfinite(scale)]
        fill = float(np.median(known)) if known.size else 1.0
        s = scale[sub.pixel]
        s = np.where(np.isfinite(s), s, fill)
        sub = Returns(sub.pixel, sub.electrons * s, sub.path_m, delay[sub.pixel], sub.kind)
        keep = ~replaced
        kept = Returns(returns.pixel[keep], returns.electrons[keep], returns.path_m[keep],
                       returns.delay_m[keep], returns.kind[keep])
        return kept.concat(sub)

    # ---- signature (flying_pixels' mixture with the neighbours' phasor) ---------------------
    def basis(self, points):
        return self._signature().basis(points)

    def basis_at(self, points, coef):
        return self._signature().basis_at(points, coef)

    def predict(self, points, coef):
        return self._signature().predict(points, coef)

    def parameters_from_fit(self, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        return {"other_surface_fraction": float(coef[0]) if coef.size else float("nan")}

    def identifiable(self, points) -> bool:
        """At least 20 points next to depth edges."""
        return self._signature().identifiable(points)

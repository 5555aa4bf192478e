"""``parallax``: the emitter sits beside the lens (baseline b).

Light paths become ``|x - e| + |x|`` (so a monostatic model errs by about ``-e . ray / 2``) and a
spot's image moves with distance as ``f b / z``. The offset is the light's ``emitter_offset_m``
unless the effect's own ``offset_m`` is given.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect


class ParallaxParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    offset_m: tuple[float, float, float] | None = Field(
        None, description="emitter position in the camera frame; None: light.emitter_offset_m"
    )


class Parallax(Effect):
    name = "parallax"
    Params = ParallaxParams
    covariates = ("ray_x", "ray_y")
    signature = "spot image moves as f*b/z; small path-length term -e.ray/2"

    def emitter(self, e, ctx):
        off = self.params.offset_m
        return np.asarray(ctx.config.light.emitter_offset_m if off is None else off, np.float64)

    separating_hint = ("captures at several distances: the emitter offset's path term changes "
                       "as 1/d and moves spots as f b / z, a fixed pixel pattern does not")

    def basis(self, points):
        """Path change of a wrong emitter position, to second order in the error delta.

        With ``u`` the unit vector from the declared emitter ``e0`` (``emitter_*_m`` columns, 0
        when absent) to the ideal point ``x = model_distance_m * ray`` and ``rho = |x - e0|``,
        half the path changes by ``-u . delta / 2 + (|delta|^2 - (u . delta)^2) / (4 rho)``:
        columns ``-u / 2`` (coefficients delta_x, delta_y, delta_z) and the three second-order
        terms in delta_x^2, delta_y^2, delta_x delta_y.
        """
        rays = np.column_stack([np.asarray(points[k], np.float64)
                                for k in ("ray_x", "ray_y", "ray_z")])
        if "model_distance_m" not in points:
            return -0.5 * rays
        t = np.asarray(points["model_distance_m"], dtype=np.float64)
        e0 = np.column_stack([np.asarray(points[k], np.float64) if k in points else np.zeros(len(t))
                              for k in ("emitter_x_m", "emitter_y_m", "emitter_z_m")])
        v = t[:, None] * rays - e0
        rho = np.linalg.norm(v, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = v / rho[:, None]
            inv = 1.0 / (4.0 * rho)
        cols = np.column_stack([-0.5 * u, (1 - u[:, 0] ** 2) * inv, (1 - u[:, 1] ** 2) * inv,
                                -2.0 * u[:, 0] * u[:, 1] * inv])
        return np.where(np.isfinite(cols), cols, 0.0)

    nonlinear = True

    def _geometry(self, points):
        rays = np.column_stack([np.asarray(points[k], np.float64)
                                for k in ("ray_x", "ray_y", "ray_z")])
        t = np.asarray(points["model_distance_m"], dtype=np.float64)
        e0 = np.column_stack([np.asarray(points[k], np.float64) if k in points else np.zeros(len(t))
                              for k in ("emitter_x_m", "emitter_y_m", "emitter_z_m")])
        return t[:, None] * rays, e0

    def basis_at(self, points, coef):
        """``-u / 2`` with u the unit vector from the emitter ``e0 + delta`` to the point."""
        if "model_distance_m" not in points:
            return self.basis(points)[:, :3]
        x, e0 = self._geometry(points)
        v = x - e0 - np.asarray(coef, dtype=np.float64)[:3]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = v / np.linalg.norm(v, axis=1)[:, None]
        return np.where(np.isfinite(u), -0.5 * u, 0.0)

    def predict(self, points, coef):
        """Exact change of half the path when the emitter moves from ``e0`` by ``coef[:3]``."""
        if "model_distance_m" not in points:
            return super().predict(points, coef)
        x, e0 = self._geometry(points)
        delta = np.asarray(coef, dtype=np.float64)[:3]
        out = 0.5 * (np.linalg.norm(x - e0 - delta, axis=1) - np.linalg.norm(x - e0, axis=1))
        return np.where(np.isfinite(out), out, 0.0)

    def parameters_from_fit(self, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        return dict(zip(("delta_e_x_m", "delta_e_y_m", "delta_e_z_m"), map(float, coef[:3]),
                        strict=True))

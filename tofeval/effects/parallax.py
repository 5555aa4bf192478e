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

    def basis(self, points):
        rays = np.column_stack([np.asarray(points[k], np.float64) for k in ("ray_x", "ray_y", "ray_z")])
        return -0.5 * rays

    def parameters_from_fit(self, coef):
        return dict(zip(("e_x_m", "e_y_m", "e_z_m"), map(float, coef), strict=True))

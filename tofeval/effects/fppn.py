"""``fppn``: fixed-pattern phase noise, a per-pixel delay (row and column drivers, pixel DRNU).

Each pixel's demodulation signal arrives through its own row and column drivers, so every pixel
has its own small fixed delay: a spatial pattern that is the same in every frame, at every
distance and temperature (docs/physics.md section 9; ESPROS quote +-30 cm before calibration).
Forward model: a delay map, fixed by ``pattern_seed`` (the same camera every run),

    offset_m[row, col] = sigma_m * n[row, col] + row_sigma_m * r[row] + col_sigma_m * k[col]

with ``n``, ``r``, ``k`` independent standard normal draws.

Signature: a per-pixel DELAY, the same metres at every frequency (a time delay is), estimated
as a random effect with the structure real sensors have (``tofeval.effects.random_effects``): row
drivers, column readout and the clock tree's twist as explicit terms, each pixel's own part
shrunk toward that structure by its empirical-Bayes factor, so that the candidate is scored by
its effective number of parameters (a few variance components when the pattern is near the
noise) and predicts held-out conditions from pixels seen at the others. It needs only that
pixels are seen under more than one condition.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect, Inverse, frequency_index


class FppnParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    sigma_m: float = Field(0.003, ge=0, description="per-pixel random offset sigma (m)")
    row_sigma_m: float = Field(0.0, ge=0, description="per-row offset sigma (m): row drivers")
    col_sigma_m: float = Field(0.002, ge=0,
                               description="per-column offset sigma (m): column drivers")
    pattern_seed: int = Field(20240, ge=0, description="seed of the camera's fixed pattern")


class Fppn(Effect):
    """Fixed per-pixel distance offset (same in every frame)."""

    name = "fppn"
    Params = FppnParams
    covariates = ("row", "col")
    signature = "fixed spatial pattern, stable over distance and time"
    delays_light = True
    separating_hint = ("the same pixels seen at several distances or temperatures (a per-pixel "
                       "pattern stays, scene- or condition-dependent errors move)")

    def pattern_m(self, shape: tuple[int, int]) -> np.ndarray:
        """The offset map ``(H, W)`` in m (deterministic for a given shape and seed)."""
        p = self.params
        h, w = shape
        rng = np.random.default_rng([p.pattern_seed, h, w])
        pix = rng.standard_normal((h, w))
        rows = rng.standard_normal(h)
        cols = rng.standard_normal(w)
        return p.sigma_m * pix + p.row_sigma_m * rows[:, None] + p.col_sigma_m * cols[None, :]

    def returns(self, returns, ctx):
        offset = self.pattern_m(ctx.shape).ravel()
        return returns.with_delay(2.0 * offset[returns.pixel])

    def groups(self, points):
        if "row" not in points or "col" not in points:
            return None
        row = np.asarray(points["row"], dtype=np.int64)
        col = np.asarray(points["col"], dtype=np.int64)
        f = frequency_index(points)
        n_f = int(f.max()) + 1 if f.size else 1
        width = int(col.max()) + 1 if col.size else 1
        self.label_width_, self.label_n_freq_ = width, n_f  # to decode labels (correction)
        # the structure's own exact tests (diagnosis): a free offset per row, per column
        self.test_labels_ = (row, col)
        return row * width + col  # one delay per pixel, the same metres at every frequency

    def shrink_offsets(self, labels, offsets_m, info):
        """Each pixel's fitted offset shrunk toward the row/column/twist structure
        (``structured_shrinkage``): ``(offsets_m, effective number of parameters)``."""
        from tofeval.effects.random_effects import structured_shrinkage

        rows, cols = np.divmod(np.asarray(labels, dtype=np.int64), self.label_width_)
        est = structured_shrinkage(rows, cols, offsets_m, info)
        self.components_ = {"row_sigma_m": est.row_sigma_m, "col_sigma_m": est.col_sigma_m,
                            "pixel_sigma_m": est.pixel_sigma_m, "twist_m": est.twist_m,
                            "k_effective": est.k_effective}
        self.pattern_ = est
        return est.offset_m, est.k_effective

    def predict_offsets(self, labels):
        """The last :meth:`shrink_offsets` estimate's structure at pixels it did not see (a spot
        that lands on other pixels at a held-out distance): row, column and twist, no pixel
        part."""
        labels = np.asarray(labels, dtype=np.int64)
        pattern = getattr(self, "pattern_", None)
        if pattern is None:  # no estimate yet: nothing is known of any pixel
            return np.zeros(labels.shape)
        rows, cols = np.divmod(labels, self.label_width_)
        return pattern.predict(rows, cols)

    def correction(self, coef, cov, offsets):
        """The fitted delay of every pixel the fit saw (at each frequency), with its uncertainty."""
        if offsets is None or len(offsets.labels) == 0:
            return None
        labels = np.asarray(offsets.labels, dtype=np.int64)
        n_f = self.label_n_freq_
        rows, cols = np.divmod(labels, self.label_width_)
        f = np.repeat(np.arange(n_f), labels.size)
        return Inverse.pixel_map(np.tile(rows, n_f), np.tile(cols, n_f), f,
                                 np.tile(offsets.offset_m, n_f), np.tile(offsets.sigma_m, n_f))

    def group_parameters(self, offsets_m):
        off = np.asarray(offsets_m, dtype=np.float64)
        off = off[np.isfinite(off)]
        if off.size == 0:
            return {"n_pixels": 0.0, "pattern_rms_m": float("nan")}
        out = {"n_pixels": float(off.size),
               "pattern_rms_m": float(np.sqrt(np.mean((off - off.mean()) ** 2)))}
        out.update(getattr(self, "components_", {}))
        return out

    def identifiable(self, points) -> bool:
        """Some pixel is seen in captures of at least two different conditions."""
        labels = self.groups(points)
        if labels is None or "capture_index" not in points:
            return False
        cond = (np.asarray(points["repeat_group"], dtype=np.int64) if "repeat_group" in points
                else np.asarray(points["capture_index"], dtype=np.int64))
        n_cond = int(cond.max()) + 1
        pairs = pd.unique(labels * n_cond + cond)  # distinct (pixel, condition) pairs
        counts = np.bincount(pd.factorize(pairs // n_cond)[0])
        return bool(np.any(counts >= 2))

"""The centroid near the image edge: exact answers for blobs whose centroid is known by hand.

Near the edge the centroid window shrinks SYMMETRICALLY to what fits (``select_spots`` notes):
``r_eff = min(r, row, H - 1 - row, col, W - 1 - col)``. Two consequences checked here:

- a blob symmetric about a pixel centre one pixel from the bottom-right corner has its centroid
  exactly on that pixel (a window reaching past the edge would read a replicated row/column and
  pull it outwards);
- an asymmetric three-pixel blob one pixel from the top-left corner has the centroid of its
  weights: ``du = 50 / 175``, ``dv = 25 / 175`` (window minimum 0).
"""

from __future__ import annotations

import numpy as np
import pytest

from tofeval.pipeline import select_spots

H, W = 12, 14


def _one_spot(img, **kw):
    s = select_spots(img, sigma_px=0, threshold_dn=10, window_px=3, subpixel="centroid",
                     centroid_radius_px=2, **kw)
    assert len(s) == 1
    return s


@pytest.mark.parametrize("sigma_px", [0.8, 1.2])
def test_symmetric_blob_next_to_the_far_corner_is_centred_exactly(sigma_px):
    r0, c0 = H - 2, W - 2  # r_eff = 1 there (radius 2 would reach past the last row/column)
    yy, xx = np.mgrid[0:H, 0:W]
    img = 100.0 * np.exp(-((xx - c0) ** 2 + (yy - r0) ** 2) / (2 * sigma_px**2))
    s = _one_spot(img)
    assert (int(s.rows[0]), int(s.cols[0])) == (r0, c0)
    # symmetric weights cancel pairwise: only float rounding is left
    assert s.u[0] == pytest.approx(c0, abs=1e-9)
    assert s.v[0] == pytest.approx(r0, abs=1e-9)


def test_asymmetric_blob_next_to_the_near_corner_has_its_hand_centroid():
    img = np.zeros((H, W))
    img[1, 1] = 100.0  # the representative pixel (row 1, col 1): r_eff = 1
    img[1, 2] = 50.0  # right of it: +1 in u
    img[2, 1] = 25.0  # below it: +1 in v
    s = _one_spot(img)
    assert (int(s.rows[0]), int(s.cols[0])) == (1, 1)
    assert s.u[0] == pytest.approx(1 + 50 / 175, abs=1e-12)
    assert s.v[0] == pytest.approx(1 + 25 / 175, abs=1e-12)
    # mirrored into the far corner: the same offsets with the opposite signs
    far = np.zeros((H, W))
    far[H - 2, W - 2] = 100.0
    far[H - 2, W - 3] = 50.0
    far[H - 3, W - 2] = 25.0
    s = _one_spot(far)
    assert s.u[0] == pytest.approx(W - 2 - 50 / 175, abs=1e-12)
    assert s.v[0] == pytest.approx(H - 2 - 25 / 175, abs=1e-12)

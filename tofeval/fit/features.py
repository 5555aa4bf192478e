"""Image features of the ideal geometry that the point table attaches to each point.

Depth steps and neighbour differences of the ideal radial distance, the lens-scatter halo of the
raw amplitude, the neighbour phasor a flying pixel mixes in, and the smoothed amplitude.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT


def depth_step(radial: NDArray[np.float64]) -> NDArray[np.float64]:
    """Largest |ideal distance step| to any of the 8 neighbours (m, ``(H, W)``); a neighbour
    that sees nothing is a step of 1e3 m; beyond the image edge the geometry is extrapolated."""
    h, w = radial.shape
    pad = np.pad(radial, 1, mode="reflect", reflect_type="odd")
    out = np.zeros((h, w))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                step = np.abs(pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] - radial)
                out = np.maximum(out, np.where(np.isfinite(step), step, 1e3))
    return out


def neighbour_delta(radial: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean ideal distance of the (finite) 8 neighbours minus the pixel's own, ``(H, W)``
    (pixels that see nothing are left out of the mean)."""
    h, w = radial.shape
    # odd reflection at the image edge: a linear extrapolation, no one-sided gradient term
    pad = np.pad(radial, 1, mode="reflect", reflect_type="odd")
    total = np.zeros((h, w))
    count = np.zeros((h, w))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            nb = pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
            ok = np.isfinite(nb)
            total += np.where(ok, nb, 0.0)
            count += ok
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    out = mean - radial
    return np.where(np.isfinite(out), out, 0.0)


def halo_widths_px(shape: tuple[int, int]) -> tuple[float, ...]:
    """Gaussian sigmas (px) of the halo columns: 1 %, 4 %, 15 % and 50 % of the image diagonal
    (at least 1 px)."""
    diag = math.hypot(*shape)
    return tuple(max(1.0, q * diag) for q in (0.01, 0.04, 0.15, 0.5))


def _blur(img: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    """Gaussian blur with a zero border (light beyond the sensor is lost); wide kernels on a
    downsampled image (a shrink by ``sigma / 4`` keeps the kernel >= 4 px wide)."""
    import cv2

    h, w = img.shape
    factor = int(sigma_px // 4)
    if factor < 2 or min(h, w) // factor < 4:
        return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_CONSTANT)
    small = cv2.resize(img, (max(1, w // factor), max(1, h // factor)),
                       interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / factor, borderType=cv2.BORDER_CONSTANT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def halo_at_points(raw: NDArray[np.float64], rows: NDArray[np.intp], cols: NDArray[np.intp],
             sigmas: Sequence[float]):
    """The frame's I + iQ light around the pixels ``[rows, cols]`` (full-resolution ``raw``).

    Returns ``(ring, halos)``: ``ring`` ``(F, N)`` the mean over each pixel's 8 neighbours, and
    per width ``(blurred (F, N), own-pixel weight, own I + iQ (F, N))``.
    """
    import cv2

    n_f = raw.shape[0]
    re = [np.ascontiguousarray(raw[j, 0] - raw[j, 2], dtype=np.float32) for j in range(n_f)]
    im = [np.ascontiguousarray(raw[j, 1] - raw[j, 3], dtype=np.float32) for j in range(n_f)]
    own = np.array([re[j][rows, cols] + 1j * im[j][rows, cols] for j in range(n_f)])
    kernel = np.ones((3, 3), np.float32)
    kernel[1, 1] = 0.0

    def at(img):
        return img[rows, cols].astype(np.float64)

    ring = np.array([(at(cv2.filter2D(re[j], -1, kernel, borderType=cv2.BORDER_REFLECT_101))
                      + 1j * at(cv2.filter2D(im[j], -1, kernel,
                                             borderType=cv2.BORDER_REFLECT_101))) / 8.0
                     for j in range(n_f)])
    halos = []
    for sg in sigmas:
        blurred = np.array([at(_blur(re[j], sg)) + 1j * at(_blur(im[j], sg)) for j in range(n_f)])
        weight = 1.0 / (2.0 * math.pi * sg * sg) if sg >= 1.5 else _centre_weight(sg)
        halos.append((blurred, weight, own))
    return ring, halos


def _centre_weight(sigma_px: float) -> float:
    """Centre weight of OpenCV's discrete Gaussian kernel (separable, normalised)."""
    import cv2

    k = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma_px)) + 1, sigma_px)
    return float(k[len(k) // 2, 0] ** 2)


def neighbour_phasor(radial: NDArray[np.float64], intrinsics, emitter_offset_m, frequencies_hz):
    """Ideal phasor of the 8 neighbours over the pixel's own, ``(F, H, W)`` complex.

    ``R = mean_k (t / t_k)^2 exp(i (phi_k - phi))`` from the ideal geometry (neighbours that see
    nothing count as zero light; amplitudes by the 1/t^2 of a Lambertian target of one albedo):
    what a pixel whose footprint reaches into its neighbours mixes in (``flying_pixels``).
    """
    t = np.where(np.isfinite(radial), radial, np.nan)
    rays = intrinsics.pixel_rays
    path = np.linalg.norm(t[..., None] * rays - emitter_offset_m, axis=-1) + t
    h, w = t.shape
    # beyond the image edge the geometry is extrapolated linearly (odd reflection), so that a
    # smooth surface gives R = 1 to first order there too
    path_p = np.pad(path, 1, mode="reflect", reflect_type="odd")
    t_p = np.pad(t, 1, mode="reflect", reflect_type="odd")
    out = np.zeros((len(frequencies_hz), h, w), dtype=np.complex128)
    for j, f in enumerate(frequencies_hz):
        with np.errstate(invalid="ignore", divide="ignore"):
            pad = np.exp(2j * np.pi * f * path_p / SPEED_OF_LIGHT) / t_p ** 2
        pad = np.where(np.isfinite(pad), pad, 0.0)
        z = pad[1:-1, 1:-1]
        acc = np.zeros((h, w), dtype=np.complex128)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    acc += pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[j] = np.where(z != 0, acc / 8.0 / z, 1.0)
    return np.where(np.isfinite(out), out, 1.0)


def smooth_amplitude(amplitude: NDArray[np.float64], valid: NDArray[np.bool_],
                      rows: NDArray[np.intp], cols: NDArray[np.intp], /, *,
                      sigma_px: float = 1.5) -> NDArray[np.float64]:
    """Amplitude ``(F, N)`` at the pixels ``[rows, cols]`` of the images ``(F, H, W)`` with its
    noise averaged down: a local quadratic fit of log amplitude over the valid pixels of a
    Gaussian window (sigma 1.5 px).

    A quadratic is exact for the smooth falloff of a flood image (vignetting, cos^n, 1/d^2 in
    log) and unbiased at the image edge and next to invalid pixels, where a plain blur is not;
    signatures that depend on the signal level would otherwise fit a noisy or biased covariate.
    """
    import cv2

    r = int(np.ceil(2.0 * sigma_px))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    g = np.exp(-(dx ** 2 + dy ** 2) / (2 * sigma_px ** 2))
    mono = [np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy]
    k = len(mono)

    def filt(img, kern):
        # correlation (cv2.filter2D does not flip the kernel); zero outside the image
        return cv2.filter2D(img, cv2.CV_64F, kern, borderType=cv2.BORDER_CONSTANT)

    m = valid.astype(np.float64)
    n = len(rows)
    mat = np.empty((n, k, k))
    for a in range(k):
        for b in range(a, k):
            mat[:, a, b] = mat[:, b, a] = filt(m, g * mono[a] * mono[b])[rows, cols]
    ok = mat[:, 0, 0] >= 0.5 * g.sum()  # enough valid neighbours for six coefficients
    mat[~ok] = np.eye(k)
    mat += 1e-9 * np.eye(k)
    out = np.array(amplitude[:, rows, cols], dtype=np.float64, copy=True)
    for j in range(amplitude.shape[0]):
        with np.errstate(divide="ignore", invalid="ignore"):
            la = np.log(amplitude[j], dtype=np.float64)  # float32 images: filtered in float64
        good = valid & np.isfinite(la)
        la = np.where(good, la, 0.0)
        rhs = np.stack([filt(la, g * mono[a])[rows, cols] for a in range(k)], -1)
        try:
            coef = np.linalg.solve(mat, rhs[..., None])[:, 0, 0]
        except np.linalg.LinAlgError:
            continue
        sm = np.exp(coef)
        keep = ok & good[rows, cols] & np.isfinite(sm)
        out[j] = np.where(keep, sm, out[j])
    return out

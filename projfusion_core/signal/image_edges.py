"""Image edge maps: oriented gradients with Levinson's inverse distance transform.

* :func:`image_edge_map` — grayscale → Gaussian blur → Sobel; two ORIENTED maps, ``|gx|`` for
  the along-ring LiDAR edges (scan lines run roughly horizontally through the image, so a
  discontinuity along a ring sits on a mostly vertical image edge) and ``|gy|`` for the
  across-ring ones; each normalised by a high percentile of the gradient magnitude, then
  Levinson's inverse distance transform ``D = α·E + (1 − α)·max_q E(q)·γ^{‖p − q‖_∞}`` (for the
  chessboard distance, exactly up to the range where ``γ^d`` falls below 1e-5: diagonal passes).
  The fall-off length is an angle (``decay_deg``) turned into pixels with the focal length, so
  the map has the same angular width on every camera.
* :func:`image_snr` — how far an image's strongest edges stand above its sensor noise (a dark,
  noisy night image's edge map is mostly noise).
"""
from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import as_strided

__all__ = [
    "image_edge_map",
    "image_snr",
    "noise_sigma",
    "pixel_factor",
]


def _cv2():
    import cv2  # noqa: PLC0415  (OpenCV is needed for the image filters only)

    return cv2


DECAY_TOLERANCE = 1e-5   # _max_decay_transform drops contributions E(q)·γ^d below this


def _max_decay_transform(E: np.ndarray, gamma: float, tol: float = DECAY_TOLERANCE) -> np.ndarray:
    """Return ``max_q E(q)·γ^{‖p − q‖_∞}`` of ``E`` (H, W) or of a stack (C, H, W) of maps.

    Levinson's inverse distance transform for the chessboard distance; the maps of a stack are
    transformed independently, for ``E`` in [0, 1]: exact for every pair ``p, q`` up to
    ``n = ⌈log(tol)/log(γ)⌉`` pixels apart; farther pairs, whose term is below ``tol``, are
    dropped (absolute error < ``tol``).

    In the log domain it is a generalised distance transform, ``−log D(p) = min_q (c(q) +
    λ·‖p − q‖_∞)`` with ``c = −log E`` and ``λ = −log γ`` (computed as its max-times twin on
    ``E``: a step adds ``λ`` to ``c``, multiplies ``E`` by ``γ``). The chessboard cone is not
    separable along the image axes, but it is along the diagonals:
    ``‖d‖_∞ = (|d_x + d_y| + |d_x − d_y|)/2``, so a displacement of even parity is ``a`` diagonal
    plus ``b`` anti-diagonal moves at ``λ`` each with ``max(|d_x|, |d_y|) = |a| + |b|``, and one
    of odd parity needs one axis move first (its cost λ keeps the total exact). So: one
    relaxation by the four axis neighbours, then a 1-D min-plus propagation (``b[k] = min(b[k],
    b[k ∓ 1] + λ)``, both ways) along every diagonal and then along every anti-diagonal. The
    image is sheared (a strided view of a wider buffer) so that diagonals become columns: each
    pass is a loop over rows with whole-row operations. The border is padded by ``n`` so that no
    path within range leaves the buffer.
    """
    single = E.ndim == 2
    if not (0.0 < gamma <= 1.0 and 0.0 < tol < 1.0):
        raise ValueError("_max_decay_transform: needs 0 < gamma <= 1 and 0 < tol < 1, "
                         f"got {gamma}, {tol}")
    # the min-plus passes below run as max-times ones on E itself (exp(−(c + λ)) = E·γ): no log
    # and exp of the whole map; float32, ≤ 1e-5 relative over the range
    C = np.asarray(E, dtype=np.float32)
    if single:
        C = C[None]
    maps, H, W = C.shape
    lam = -math.log(gamma)
    g = np.float32(gamma)
    # farther than max(H, W) − 1 no two pixels are; γ = 1 (no decay) needs that whole range
    reach = int(math.ceil(-math.log(tol) / lam)) if lam > 0 else max(H, W)
    pad = max(1, min(reach, max(H, W) - 1))
    Hp, Wp = H + 2 * pad, W + 2 * pad
    # one axis move (factor γ) before the diagonal ones
    r = C.copy()
    np.maximum(r[:, 1:], C[:, :-1] * g, out=r[:, 1:])
    np.maximum(r[:, :-1], C[:, 1:] * g, out=r[:, :-1])
    np.maximum(r[:, :, 1:], C[:, :, :-1] * g, out=r[:, :, 1:])
    np.maximum(r[:, :, :-1], C[:, :, 1:] * g, out=r[:, :, :-1])
    P = np.zeros((Hp, maps, Wp), np.float32)                 # rows outermost: one op a row
    P[pad:pad + H, :, pad:pad + W] = r.transpose(1, 0, 2)
    row = Wp + Hp - 1
    tmp = np.empty((maps, row), np.float32)
    for sheared_by in (1, -1):
        B = np.zeros((Hp, maps, row), np.float32)
        flat = B.reshape(-1)
        it = flat.itemsize
        if sheared_by > 0:    # V[y, :, x] = B[y, :, x + y]: a column of B is an anti-diagonal
            V = as_strided(flat, shape=(Hp, maps, Wp),
                           strides=((maps * row + 1) * it, row * it, it))
        else:                 # V[y, :, x] = B[y, :, x − y + Hp − 1]: a column is a diagonal
            V = as_strided(flat[Hp - 1:], shape=(Hp, maps, Wp),
                           strides=((maps * row - 1) * it, row * it, it))
        V[...] = P
        for y in range(1, Hp):
            np.multiply(B[y - 1], g, out=tmp)
            np.maximum(B[y], tmp, out=B[y])
        for y in range(Hp - 2, -1, -1):
            np.multiply(B[y + 1], g, out=tmp)
            np.maximum(B[y], tmp, out=B[y])
        P = V.copy()
    out = P[pad:pad + H, :, pad:pad + W].transpose(1, 0, 2)
    return out[0] if single else np.ascontiguousarray(out)


def pixel_factor(pixel_deg: float, fx: float) -> int:
    """Return the downsampling factor that makes a camera's pixel about ``pixel_deg`` degrees.

    ``max(1, round(pixel_deg / camera pixel angle))`` with the camera's pixel angle
    ``atan(1 / fx)`` (``fx`` in pixels); 1 for ``pixel_deg`` <= 0 (the camera's resolution).
    """
    if pixel_deg <= 0:
        return 1
    camera_pixel_deg = math.degrees(math.atan(1.0 / max(float(fx), 1e-9)))
    return max(1, int(round(pixel_deg / camera_pixel_deg)))


def _gradients(gray: np.ndarray, blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Sobel derivatives ``(gx, gy)`` (float32) of a grey image after a Gaussian blur (0: none)."""
    cv2 = _cv2()
    g = np.asarray(gray, dtype=np.float32)
    if blur_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_px)
    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)


#: Immerkær's noise-estimation mask: the difference of two Laplacians, which cancels planes and
#: linear ramps; for white noise of std σ, E|mask * I| = 6·σ·√(2/π)
_NOISE_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def noise_sigma(gray: np.ndarray) -> float:
    """Estimate the std (grey levels) of an image's additive white noise.

    Immerkær (CVIU 1996, "Fast noise variance estimation"): ``σ = √(π/2)·mean|N * I| / 6`` over
    the interior, ``N`` the mask above. Fine texture counts as noise too, so on clear real
    images it reads 0.4-2.5 grey levels.
    """
    g = np.asarray(gray, dtype=np.float32)
    if g.ndim != 2 or min(g.shape) < 3:
        raise ValueError(f"noise_sigma: expected a 2-D image of at least 3×3 pixels, got shape "
                         f"{g.shape}")
    response = _cv2().filter2D(g, -1, _NOISE_MASK)[1:-1, 1:-1]
    return math.sqrt(math.pi / 2.0) * float(np.mean(np.abs(response))) / 6.0


def image_snr(gray: np.ndarray, blur_px: float = 1.0, percentile: float = 99.0) -> float:
    """Return the image's edge contrast over its noise: ``P(|∇I|) / σ`` (unitless).

    ``P`` is the ``percentile`` of the gradient magnitude after the Gaussian blur and Sobel of
    :func:`image_edge_map` (the value its maps are normalised by), ``σ`` the
    :func:`noise_sigma` of the unblurred image. Measured at the refinement's finest level
    (0.08° a pixel): clear real frames of five rigs 113-440, synthetic clear 70-103, synthetic
    fog 37-93, synthetic night 4.3-5.4 (the scene lit at 8 %, sensor noise). Infinite for a
    noise-free image with edges, 0 for a flat one.
    """
    sigma = noise_sigma(gray)
    gx, gy = _gradients(gray, blur_px)
    mag = _cv2().magnitude(gx, gy).ravel()
    rank = int(round(percentile / 100.0 * (mag.size - 1)))     # nearest rank: a tenth of the
    contrast = float(np.partition(mag, rank)[rank])            # time of np.percentile
    if contrast <= 1e-3:          # a thousandth of a grey level: the blur's rounding, no edge
        return 0.0
    return contrast / sigma if sigma > 0 else math.inf


def image_edge_map(image: np.ndarray, fx: float, *, blur_px: float = 1.0,
                   decay_deg: float = 0.5, alpha: float = 1.0 / 3.0, norm_percentile: float = 99.0,
                   oriented: bool = True, local_mean_deg: float = 0.0) -> np.ndarray:
    """Image edge maps (2, H, W) float32 in [0, 1] with a smooth fall-off around edges.

    Grayscale → Gaussian blur (``blur_px``) → Sobel derivatives ``gx``, ``gy``. Map 0 is built
    from ``|gx|`` (vertical image edges, for LiDAR edges of kind 0), map 1 from ``|gy|``
    (horizontal edges, kind 1); with ``oriented=False`` both are the gradient magnitude. Each is
    normalised by the ``norm_percentile`` of the gradient magnitude, clipped to 1 and passed
    through Levinson's inverse distance transform
    ``D = α·E + (1 − α)·max_q E(q)·γ^{d_∞(p, q)}`` with ``γ = exp(−1/L)``, ``L = fx·tan(decay_deg)``
    pixels (the e-folding length, so the fall-off has the same angular width on every camera).

    ``local_mean_deg`` > 0: each map minus its mean over a box ``fx·tan(local_mean_deg)`` pixels
    wide (values in [−1, 1]): a LiDAR point moved into a textured region (foliage, facades)
    gains on average nothing, one moved onto an edge of a plain region gains the most.
    """
    cv2 = _cv2()
    img = np.asarray(image)
    if img.ndim == 3:
        gray = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2GRAY)
    else:
        gray = img
    gx, gy = _gradients(gray, blur_px)
    mag = np.sqrt(gx * gx + gy * gy)
    scale = float(np.percentile(mag, norm_percentile))
    if scale <= 0:
        return np.zeros((2,) + mag.shape, np.float32)
    L = max(float(fx) * math.tan(math.radians(decay_deg)), 1e-3)
    gam = math.exp(-1.0 / L)
    comps = np.stack((np.abs(gx), np.abs(gy)) if oriented else (mag,))
    E = np.clip(comps / scale, 0.0, 1.0)
    maps = alpha * E + (1.0 - alpha) * _max_decay_transform(E, gam)
    if local_mean_deg > 0:
        box = max(int(round(float(fx) * math.tan(math.radians(local_mean_deg)))) | 1, 3)
        for k in range(maps.shape[0]):
            maps[k] -= cv2.blur(maps[k], (box, box), borderType=cv2.BORDER_REFLECT)
    if maps.shape[0] == 1:
        maps = np.concatenate([maps, maps])
    return maps.astype(np.float32)

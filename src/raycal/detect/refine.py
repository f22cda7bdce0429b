"""Sub-pixel refinement of chessboard corners (X-junctions) by point symmetry, with covariance.

Model
    Around an X-junction ``c`` the image of a chessboard is point-symmetric to first order: a
    perspective (or any smooth) mapping is locally affine, an affine image of the four squares meeting
    at a corner is symmetric under the 180° rotation about the corner, and both the optics blur and
    the pixel integration (symmetric kernels) keep that symmetry. So ``I(c + δ) = I(c − δ)`` for all
    offsets ``δ`` in a window, whatever the angles of the two edge lines, their contrast or the blur.
    (Curvature of the edges by strong distortion breaks the symmetry only at second order in the
    window radius; the window is therefore scaled to the local square size.)

Second order
    Where lens distortion or perspective bends the edges, the local image is ``f(u) = c + A u +
    ½ Q(u, u) + O(u³)`` and the partner of ``p = f(u)`` is ``f(−u) = 2c − p + Q(u, u) + O(u⁴)``
    (the odd third-order terms cancel). With ``quadratic=True`` (default) the partner is
    ``2c − p + q(δ)``, ``q`` a quadratic form in ``δ/R`` (6 coefficients estimated with ``c``), which
    removes the curvature bias (on a 190° fisheye the mean squared Mahalanobis error drops from
    ≈15 to ≈2).

Estimator
    For integer pixels ``p_k`` in a window around the current estimate, with ``δ_k = p_k − c``,

        r_k(c, q) = Ĩ(p_k) − Ĩ(2c − p_k + q(δ_k)),      (ĉ, q̂) = argmin Σ_k w_k r_k²,

    ``Ĩ`` the cubic B-spline whose coefficients are the image pre-smoothed by a 0.7 px Gaussian
    (``interp="bspline"``, default; both sides are values of the same continuous function, at the
    window pixel by the stencil 1/6, 2/3, 1/6) and ``w_k = (1 − |δ_k|²/R²)²`` (biweight, ``R`` the
    window radius). Symmetric kernels keep the point symmetry. Why a B-spline: ``Ĩ(2c − p)`` is
    sampled at the sub-pixel phase ``2c mod 1``, and an interpolator leaves an error that depends
    on that phase (the replicas of the image spectrum at multiples of the sampling frequency that
    its kernel passes). Keys' bicubic interpolation (``interp="cubic"``) passes enough of them to
    bias the corner by ≈ 0.005 px at 1 px blur, periodic in the phase and invisible in the
    residuals; the cubic B-spline's spectrum (sinc⁴) has fourth-order zeros there, which leaves
    < 5e-4 px (tests: ``test_bspline_refinement_removes_the_phase_bias``).
    Damped Gauss–Newton with ``∂r/∂c = −∇Ĩᵀ (2 I − ∂q/∂δ)`` and ``∂r/∂q = −∇Ĩᵀ ∂q/∂coeffs``
    (the spline's exact gradient).

Covariance
    The estimate is a function of the pixel values; to first order
    ``dθ̂ = −M⁻¹ Σ_k w_k J_k dr_k`` with ``M = Σ w_k J_k J_kᵀ`` (all 8 parameters) and
    ``dr_k = Σ_j s_kj dI(p_kj) − Σ_j b_kj dI(q_kj)`` (``s_kj`` the stencil at the window pixel,
    ``b_kj`` the interpolation weights of the pixels
    ``q_kj`` around the partner point), both through the pre-smoothing kernel. Collecting the
    coefficient vector ``B_i`` of every raw pixel ``i``, independent pixel noise of variance
    ``σ_n²`` gives

        Cov(θ̂) = σ_n² · M⁻¹ (Σ_i B_i B_iᵀ) M⁻¹,    Cov(ĉ) = its 2×2 centre block,

    which reduces to Förstner's ``σ_n² N⁻¹`` (structure tensor ``N``) for an ideal symmetric pattern
    without interpolation, smoothing or warp; ``σ_n`` comes from
    :func:`raycal.detect.covariance.noise_sigma`. Checked by Monte Carlo (tests): empirical /
    predicted variance ≈ 0.8–0.9, mean squared Mahalanobis error ≈ 2 on rendered boards.

    The residuals also give an a-posteriori noise level ``σ̂² = Σ w_k r_k² / (E₁ − tr(M⁻¹ Σ_i B_i
    B_iᵀ))`` (``E₁`` the expected weighted residual energy for unit white pixel noise, through the
    interpolation and the pre-smoothing, less the share the fitted parameters absorb), unbiased
    for white noise (σ̂ ≈ σ_n on adequately sampled renders), with ``dof`` effective degrees of
    freedom. Where the image is not a point-symmetric X-junction (aliasing, JPEG, defocus
    asymmetry, occlusion) σ̂ exceeds the noise level. ``cov`` here is the white-noise propagation
    at ``σ_n`` (``inflate``: at ``max(σ_n, σ̂)``); the detector's covariance
    (:func:`raycal.detect.covariance.corner_covariance`) uses ``influence`` (the map of
    ``M⁻¹ B_i`` on a patch) to propagate correlated noise and adds the misfit beyond chance.

Implementation
    With the compiled core built, the B-spline estimator runs in ``raycal.core._detect``
    (``cpp/include/raycal/symmetric_corner.hpp``: the same iteration, tests and propagation, corner
    by corner; equal to the NumPy code below to round-off, ``tests/test_detect_native.py``); the
    NumPy code is the reference and the fallback.
    In NumPy all corners are solved together (over corners × window pixels). What keeps it fast, none
    of which changes a result beyond round-off (identity tests in ``tests/test_detect_chessboard.py``):
    the window is the disc ``|k| ≤ R_max + 1/√2`` around the rounded estimate (the exact extent of
    nonzero weights); corners whose window and partners provably lie inside the image skip the
    masks and clips; every bicubic tap is one flat ``take`` and the bilinear gradient is formed
    from the same 4×4 taps; the noise propagation is one sparse (CSC) product and one batched
    smoothing call; :func:`raycal.detect.chessboard.grid_extends` asks for no covariance.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse as _sparse

try:                                        # the compiled estimator (cpp/python/_detect.cpp)
    from ..core import _detect as _native
except ImportError:                         # not built: the NumPy implementation below
    _native = None
try:                                        # the compiled ring test (cpp/python/_detectfast.cpp)
    from ..core import _detectfast as _native_fast
except ImportError:
    _native_fast = None


@dataclass
class RefineResult:
    pixels: np.ndarray     # (N, 2)
    cov: np.ndarray        # (N, 2, 2) px²
    ok: np.ndarray         # (N,) bool: converged, inside the image, moved less than max_shift
    sigma_res: np.ndarray  # (N,) a-posteriori noise level from the symmetry residuals (grey levels)
    radius: np.ndarray     # (N,) window radius used (px)
    influence: np.ndarray | None = None    # (N, 2, S, S) ∂ĉ/∂I on the raw pixels of a patch
    patch_origin: np.ndarray | None = None  # (N, 2) int: raw (x, y) of the patch's first pixel
    dof: np.ndarray | None = None          # (N,) effective degrees of freedom of σ̂² (chi-square)
    kernel: np.ndarray | None = None       # 1-D kernel from raw pixels to a window pixel's value
    #: with ``acov`` (compiled estimator): ``(Σ_ij u_i u_jᵀ C(i − j), Σ_i u_i u_iᵀ)`` (N, 2, 2) each,
    #: the terms :func:`raycal.detect.covariance.corner_covariance` forms from ``influence``
    noise_terms: tuple | None = None


def _bilinear_weights(fx, fy):
    """Weights of the corners (x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1) at fractions fx, fy."""
    return (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy


def _bilinear(img, x, y):
    """Bilinear samples and the four (flat index, weight) pairs; points must be inside [0, W-1)×[0, H-1)."""
    h, w = img.shape
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x0 = np.clip(x0, 0, w - 2)
    y0 = np.clip(y0, 0, h - 2)
    w00, w10, w01, w11 = _bilinear_weights(x - x0, y - y0)
    v = (w00 * img[y0, x0] + w10 * img[y0, x0 + 1] + w01 * img[y0 + 1, x0] + w11 * img[y0 + 1, x0 + 1])
    return v, x0, y0, (w00, w10, w01, w11)


def _cubic_w(f, a=-0.5):
    """Keys cubic-convolution weights (a = −1/2) of the taps at −1, 0, 1, 2 for fraction f ∈ [0, 1)."""
    f2 = f * f
    f3 = f2 * f
    return [a * (f3 - 2 * f2 + f), (a + 2) * f3 - (a + 3) * f2 + 1,
            -(a + 2) * f3 + (2 * a + 3) * f2 - a * f, -a * (f3 - f2)]


def _bspline_w(f):
    """Cubic B-spline weights of the taps at −1, 0, 1, 2 for fraction f ∈ [0, 1), and their
    derivatives with respect to f (the exact gradient of the spline)."""
    g = 1.0 - f
    f2 = f * f
    f3 = f2 * f
    w = [g * g * g / 6.0, 0.5 * f3 - f2 + 2.0 / 3.0, -0.5 * f3 + 0.5 * f2 + 0.5 * f + 1.0 / 6.0, f3 / 6.0]
    d = [-0.5 * g * g, 1.5 * f2 - 2.0 * f, -1.5 * f2 + f + 0.5, 0.5 * f2]
    return w, d


# the spline at an integer pixel: taps −1, 0, 1 with these weights (fraction 0)
_BS_SELF = np.array([1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0])


def residual_kernel(presmooth: float = 0.7, interp: str = "bspline") -> np.ndarray:
    """The 1-D separable kernel from the raw pixels to the estimator's value at an integer pixel:
    the pre-smoothing Gaussian, convolved for ``interp="bspline"`` with the spline's stencil."""
    k = gaussian_kernel(presmooth) if presmooth > 0 else np.ones(1)
    return np.convolve(k, _BS_SELF) if interp == "bspline" else k


_TAP_DY, _TAP_DX = [t.ravel() for t in np.mgrid[-1:3, -1:3]]


def _interp(img, x, y):
    """Bicubic (Keys) samples; returns value, (x0, y0) = floor of the point, and the 4×4 taps
    ``[(dy, dx, weight)]`` relative to (x0, y0). Points must be at least 2 px inside the image."""
    h, w = img.shape
    x0 = np.clip(np.floor(x).astype(np.int64), 1, w - 3)
    y0 = np.clip(np.floor(y).astype(np.int64), 1, h - 3)
    wx = _cubic_w(x - x0)
    wy = _cubic_w(y - y0)
    flat = img.ravel()
    idx = (y0 * w + x0)[..., None] + (_TAP_DY * w + _TAP_DX)
    wts = np.stack([wy[j] * wx[i] for j in range(4) for i in range(4)], -1)
    v = np.sum(flat[idx] * wts, -1)
    taps = [(int(_TAP_DY[t]), int(_TAP_DX[t]), wts[..., t]) for t in range(16)]
    _interp.last_weights = (wx, wy)
    return v, x0, y0, taps


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian taps, radius ``ceil(3σ)``."""
    r = max(1, int(np.ceil(3.0 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def smooth(img: np.ndarray, sigma: float, out: np.ndarray | None = None) -> np.ndarray:
    """Separable Gaussian smoothing with replicated borders; ``out``: a float64 array of the
    image's shape to write it into (a work buffer; default a new array)."""
    if sigma <= 0:
        return np.asarray(img, dtype=np.float64)
    import cv2
    k = gaussian_kernel(sigma)
    return _filter_into(np.asarray(img, dtype=np.float64), k, out)


def _filter_into(img, k, out):
    """``cv2.sepFilter2D(img, CV_64F, k, k)`` with replicated borders, into ``out`` when it is
    a float64 array of ``img``'s shape (OpenCV then writes in place: the same values)."""
    import cv2
    if out is not None and out.shape == img.shape and out.dtype == np.float64 and out.flags.c_contiguous:
        res = cv2.sepFilter2D(img, cv2.CV_64F, k, k, dst=out, borderType=cv2.BORDER_REPLICATE)
        if res is out or np.shares_memory(res, out):
            return out
        out[...] = res
        return out
    return cv2.sepFilter2D(img, cv2.CV_64F, k, k, borderType=cv2.BORDER_REPLICATE)


class Prepared:
    """An image smoothed once for several refinements; its central-difference gradients
    (``np.gradient``) ``gx``, ``gy`` are computed on first use (bicubic sampling derives them from
    its own taps and needs them only at the border)."""

    def __init__(self, img, gx=None, gy=None, presmooth: float = 0.7, at_out=None):
        self.img = img
        self._g = (gx, gy) if gx is not None and gy is not None else None
        self.presmooth = float(presmooth)
        self._at_out = at_out          # a work buffer for at_pixels (None: a new array)

    def _grad(self):
        if self._g is None:
            gy, gx = np.gradient(self.img)
            self._g = (gx, gy)
        return self._g

    @property
    def at_pixels(self):
        """The cubic B-spline with coefficients ``img`` at the integer pixels (the stencil
        1/6, 2/3, 1/6 in x and y; replicated border)."""
        if getattr(self, "_at", None) is None:
            self._at = _filter_into(self.img, _BS_SELF, getattr(self, "_at_out", None))
        return self._at

    @property
    def gx(self):
        return self._grad()[0]

    @property
    def gy(self):
        return self._grad()[1]


def prepare(image, presmooth: float = 0.7, out=None, at_out=None) -> Prepared:
    """The image smoothed for :func:`refine_symmetric`; ``out``, ``at_out``: float64 work
    buffers of the image's shape for the smoothed image and its B-spline values at the pixels
    (a caller that refines many images reuses them instead of faulting in new pages; the
    values are the same)."""
    return Prepared(smooth(np.asarray(image, dtype=np.float64), presmooth, out=out),
                    presmooth=presmooth, at_out=at_out)


def _sample(prep, x, y, cubic, interior=False, bspline=False):
    """Image value at ``(x, y)`` (Keys bicubic, or bilinear) and the bilinear interpolation of the
    central-difference gradient images, in one pass.

    Returns ``v``, ``(gx, gy)``, ``(x0, y0)`` (tap origin), the 1-D tap weights ``wx, wy`` (lists of
    arrays: cubic at offsets −1..2, linear at 0..1) and the tap offsets. The points must lie in the
    valid domain of :func:`_interp` (cubic: at least 2 px inside) or :func:`_bilinear`; the values
    equal those functions' to round-off. Every tap is one flat ``take`` and the sums are unrolled
    (NumPy reductions over a short trailing axis are slow). In the cubic case the gradient needs no
    samples of its own: the four central differences around the point, ``(I[·, x+1] − I[·, x−1])/2``
    (``np.gradient`` in the interior), use only pixels of the 4×4 tap block."""
    img = prep.img
    h, w = img.shape
    flat = img.ravel()
    fx0 = np.floor(x).astype(np.int64)
    fy0 = np.floor(y).astype(np.int64)
    if cubic:
        if interior:            # caller guarantees 2 ≤ x ≤ w − 3, 2 ≤ y ≤ h − 3
            x0, y0 = fx0, fy0
        else:
            x0 = np.clip(fx0, 1, w - 3)
            y0 = np.clip(fy0, 1, h - 3)
        fx = x - x0
        fy = y - y0
        i0 = y0 * w + x0
        p = [[flat.take(i0 + ((j - 1) * w + (i - 1))) for i in range(4)] for j in range(4)]
        if bspline:
            # the spline with coefficients img: value and exact gradient from the same 4×4 taps
            wx, dx = _bspline_w(fx)
            wy, dy = _bspline_w(fy)
            rows = [wx[0] * p[j][0] + wx[1] * p[j][1] + wx[2] * p[j][2] + wx[3] * p[j][3] for j in range(4)]
            drows = [dx[0] * p[j][0] + dx[1] * p[j][1] + dx[2] * p[j][2] + dx[3] * p[j][3] for j in range(4)]
            v = wy[0] * rows[0] + wy[1] * rows[1] + wy[2] * rows[2] + wy[3] * rows[3]
            gx = wy[0] * drows[0] + wy[1] * drows[1] + wy[2] * drows[2] + wy[3] * drows[3]
            gy = dy[0] * rows[0] + dy[1] * rows[1] + dy[2] * rows[2] + dy[3] * rows[3]
            return v, (gx, gy), x0, y0, wx, wy, (-1, 0, 1, 2)
        wx = _cubic_w(fx)
        wy = _cubic_w(fy)
        v = 0.0
        for j in range(4):
            v = v + wy[j] * (wx[0] * p[j][0] + wx[1] * p[j][1] + wx[2] * p[j][2] + wx[3] * p[j][3])
        # bilinear weights of the gradient samples at (x0, y0) … (x0 + 1, y0 + 1): block index + 1
        ex, ey = 1 - fx, 1 - fy
        b00, b10, b01, b11 = ex * ey, fx * ey, ex * fy, fx * fy
        gx = 0.5 * (b00 * (p[1][2] - p[1][0]) + b10 * (p[1][3] - p[1][1])
                    + b01 * (p[2][2] - p[2][0]) + b11 * (p[2][3] - p[2][1]))
        gy = 0.5 * (b00 * (p[2][1] - p[0][1]) + b10 * (p[2][2] - p[0][2])
                    + b01 * (p[3][1] - p[1][1]) + b11 * (p[3][2] - p[1][2]))
        if not interior and np.any((x0 < 2) | (x0 > w - 4) | (y0 < 2) | (y0 > h - 4)):
            # within a pixel of the border np.gradient is one-sided: sample the gradient images
            gb = _bilinear(prep.gx, x, y)[0], _bilinear(prep.gy, x, y)[0]
            edge = (x0 < 2) | (x0 > w - 4) | (y0 < 2) | (y0 > h - 4)
            gx = np.where(edge, gb[0], gx)
            gy = np.where(edge, gb[1], gy)
        return v, (gx, gy), x0, y0, wx, wy, (-1, 0, 1, 2)
    bx0 = np.clip(fx0, 0, w - 2)
    by0 = np.clip(fy0, 0, h - 2)
    fx = x - bx0
    fy = y - by0
    w00, w10, w01, w11 = _bilinear_weights(fx, fy)
    i00 = by0 * w + bx0
    out = []
    for im in (flat, prep.gx.ravel(), prep.gy.ravel()):
        out.append(w00 * im.take(i00) + w10 * im.take(i00 + 1) + w01 * im.take(i00 + w)
                   + w11 * im.take(i00 + (w + 1)))
    return out[0], (out[1], out[2]), bx0, by0, [1 - fx, fx], [1 - fy, fy], (0, 1)


def _sym_cond_ok(a, limit=1e10):
    """``cond₂(a) < limit`` for a stack of symmetric positive semi-definite matrices (eigenvalues)."""
    fin = np.all(np.isfinite(a), axis=(-2, -1))
    ev = np.linalg.eigvalsh(np.where(fin[:, None, None], a, np.eye(a.shape[-1])))
    return fin & (ev[:, -1] < limit * ev[:, 0])


def _smooth_patches(bc, kern):
    """Convolve every patch of ``bc (m, side, side, channels)`` with the separable kernel, zeros
    outside each patch (``BORDER_CONSTANT``), in one OpenCV call on the patches stacked into a
    strip (zero-padded between patches unless their own border rows are already zero)."""
    import cv2
    m, side, _, nc = bc.shape
    kr = (len(kern) - 1) // 2
    if not (bc[:, :kr].any() or bc[:, side - kr:].any()):
        # every patch has kr zero rows at top and bottom: stacked directly, neighbours cannot mix
        out = cv2.sepFilter2D(np.ascontiguousarray(bc).reshape(m * side, side, nc), cv2.CV_64F,
                              kern, kern, borderType=cv2.BORDER_CONSTANT)
        return out.reshape(m, side, side, nc)
    sp = side + 2 * kr
    strip = np.zeros((m, sp, sp, nc))
    strip[:, kr:kr + side, kr:kr + side] = bc
    out = cv2.sepFilter2D(strip.reshape(m * sp, sp, nc), cv2.CV_64F, kern, kern,
                          borderType=cv2.BORDER_CONSTANT)
    return out.reshape(m, sp, sp, nc)[:, kr:kr + side, kr:kr + side]


def refine_symmetric(image, pixels, radius, *, sigma_n: float, max_iter: int = 30,
                     max_shift=2.0, tol: float = 1e-3, presmooth: float = 0.7,
                     interp: str = "bspline", quadratic: bool = True, settle: float = 0.02,
                     inflate: bool = False, want_cov: bool = True,
                     want_influence: bool = False, native: bool | None = None,
                     acov: np.ndarray | None = None,
                     final: dict | None = None) -> RefineResult:
    """Refine X-junctions at ``pixels (N, 2)`` with per-corner window ``radius (N,)`` (px).

    ``image``: 2-D array (grey levels) or a :class:`Prepared` one. The estimator works on the image
    smoothed by a Gaussian of ``presmooth`` px (symmetric, so it keeps the point symmetry) as the
    coefficients of a cubic B-spline (``interp="bspline"``, see module), or interpolates
    ``Ĩ(2c − p)`` bicubically (``"cubic"``, Keys) or bilinearly (``"linear"``); the covariance
    propagates the noise of the raw pixels through the interpolation and the smoothing.
    ``quadratic``: also estimate the second-order warp of the symmetry (see module); ``inflate``:
    scale the covariance by ``max(1, σ̂²/σ_n²)``; ``max_shift``: scalar or ``(N,)``;
    ``want_cov=False`` skips the noise propagation (``cov`` and ``sigma_res`` are then NaN; the
    positions and ``ok`` are unchanged); ``want_influence=True`` also returns the influence of
    every raw pixel on ``ĉ`` (``influence``, ``patch_origin``), for correlated noise
    (:func:`raycal.detect.covariance.corner_covariance`). ``native``: use the compiled estimator
    (``raycal.core._detect``, same results to round-off; ``interp="bspline"`` only); default: when
    it is built. ``acov`` (noise autocovariance, :func:`raycal.detect.covariance.noise_autocov`):
    the compiled estimator also returns the two sums that :func:`~raycal.detect.covariance.
    corner_covariance` forms from the influence maps (``noise_terms``) instead of the maps
    (``influence`` is then None); ignored by the NumPy implementation.
    ``final``: a dict filled with the final evaluation (residuals ``r``, weights ``wt``, Jacobian
    ``jac``, window offsets ``kx, ky``, ``c``, ``base``, the window's image values ``ip``), for
    diagnostics of the fit; the NumPy estimator only (its default then).

    All corners are solved together (vectorised over corners and window pixels; a corner leaves the
    iteration when it has converged). The window of offsets ``k`` around the rounded estimate
    ``base`` is the disc ``|k| ≤ R_max + 1/√2``: pixels outside it have zero weight for every corner,
    since ``|c − base|∞ ≤ 1/2`` at every evaluation.
    """
    prep = image if isinstance(image, Prepared) and image.presmooth == presmooth \
        else prepare(image, presmooth)
    img = prep.img
    h, w = img.shape
    if interp not in ("bspline", "cubic", "linear"):
        raise ValueError(f"refine_symmetric: interp must be 'bspline', 'cubic' or 'linear', got {interp!r}")
    bspline = interp == "bspline"
    cubic = interp != "linear"                  # 4×4 taps (spline or Keys)
    selfw = _BS_SELF if bspline else np.ones(1)  # the value at the window pixel: its stencil
    sm = 1 if bspline else 0                     # the stencil's reach
    at_px = prep.at_pixels if bspline else img
    c = np.array(pixels, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
    rad = np.clip(rad, 1.5, None)
    max_shift = np.broadcast_to(np.asarray(max_shift, dtype=np.float64), (n,))
    if n == 0:
        return RefineResult(c, np.zeros((0, 2, 2)), np.zeros(0, bool), np.zeros(0), rad)
    rmax = int(np.ceil(rad.max())) if n else 2
    if native is None:
        native = _native is not None and bspline and final is None
    if native and final is not None:
        raise ValueError("refine_symmetric: final= needs the NumPy estimator (native=False)")
    if native:
        if _native is None or not bspline:
            raise ValueError("refine_symmetric: the compiled estimator needs raycal.core._detect "
                             "(tools/dev-build) and interp='bspline'")
        return _refine_native(prep, at_px, c, rad, max_shift, rmax, sigma_n=sigma_n,
                              max_iter=max_iter, tol=tol, presmooth=presmooth, quadratic=quadratic,
                              settle=settle, inflate=inflate, want_cov=want_cov,
                              want_influence=want_influence and acov is None, acov=acov)
    ky, kx = np.mgrid[-rmax:rmax + 1, -rmax:rmax + 1]
    disc = (kx * kx + ky * ky <= (rmax + 0.7072) ** 2).ravel()
    kx = kx.ravel()[disc].astype(np.float64)
    ky = ky.ravel()[disc].astype(np.float64)
    lo = 2.0 if cubic else 0.0
    c0 = c.copy()
    base = np.round(c)
    npar = 8 if quadratic else 2
    quad = np.zeros((n, 6))           # partner offset q(δ) = [a0 u² + a1 uv + a2 v², a3 u² + ...], u = δ/R

    def evaluate(c, base, quad, rad):
        px = base[:, 0:1] + kx
        py = base[:, 1:2] + ky
        dx = px - c[:, 0:1]
        dy = py - c[:, 1:2]
        u = dx / rad[:, None]
        v = dy / rad[:, None]
        qx = c[:, 0:1] - dx
        qy = c[:, 1:2] - dy
        if quadratic:
            mono = np.stack([u * u, u * v, v * v], 1)                    # (n, 3, K)
            qx = qx + np.matmul(quad[:, None, :3], mono)[:, 0]
            qy = qy + np.matmul(quad[:, None, 3:], mono)[:, 0]
        d2 = u * u + v * v
        wt = np.clip(1.0 - d2, 0.0, None) ** 2
        # interior corners: every disc pixel (|k| ≤ R_max + 1, |δ| ≤ R_max + 3/2) and its partner
        # (|q(δ)| ≤ Σ|a|·max u²) lie inside the image, so the masks and clips below are no-ops
        reach = rmax + 1.5 + np.abs(quad).reshape(-1, 2, 3).sum(2) * (((rmax + 1.5) / rad) ** 2)[:, None]
        interior = bool(np.all((base >= rmax + 1 + sm) & (base <= np.array([w, h]) - 1 - (rmax + 1 + sm))
                               & (c - reach >= lo + 1e-6)
                               & (c + reach <= np.array([w, h]) - 1.000001 - lo - 1e-6)))
        if interior:
            pxi = px.astype(np.int64)
            pyi = py.astype(np.int64)
            qxc, qyc = qx, qy
        else:
            inside = ((px >= sm) & (px <= w - 1 - sm) & (py >= sm) & (py <= h - 1 - sm)
                      & (qx >= lo) & (qx < w - 1 - lo) & (qy >= lo) & (qy < h - 1 - lo))
            wt = np.where(inside, wt, 0.0)
            pxi = np.clip(px, 0, w - 1).astype(np.int64)
            pyi = np.clip(py, 0, h - 1).astype(np.int64)
            qxc = np.clip(qx, lo, w - 1.000001 - lo)
            qyc = np.clip(qy, lo, h - 1.000001 - lo)
        iq, (gxq, gyq), qx0, qy0, wx, wy, offs = _sample(prep, qxc, qyc, cubic, interior, bspline)
        r = at_px.ravel().take(pyi * w + pxi) - iq
        # Jacobian of r. Partner point π = c − δ + q(δ), δ = p − c: ∂π/∂c = 2 I − ∂q/∂δ
        if quadratic:
            a_ = quad / rad[:, None]
            dqx_dx = 2 * a_[:, 0:1] * u + a_[:, 1:2] * v
            dqx_dy = a_[:, 1:2] * u + 2 * a_[:, 2:3] * v
            dqy_dx = 2 * a_[:, 3:4] * u + a_[:, 4:5] * v
            dqy_dy = a_[:, 4:5] * u + 2 * a_[:, 5:6] * v
            jac = np.empty((u.shape[0], npar, u.shape[1]))                # (n, npar, K)
            jac[:, 0] = -(gxq * (2 - dqx_dx) - gyq * dqy_dx)
            jac[:, 1] = -(-gxq * dqx_dy + gyq * (2 - dqy_dy))
            jac[:, 2:5] = -gxq[:, None] * mono
            jac[:, 5:8] = -gyq[:, None] * mono
        else:
            jac = np.stack([-2.0 * gxq, -2.0 * gyq], 1)
        return wt, r, jac, (pxi, pyi, qx0, qy0, wx, wy, offs)

    converged = np.zeros(n, bool)
    last = np.full(n, np.inf)
    eye = np.eye(npar)
    for _ in range(max_iter):
        act = np.flatnonzero(~converged)
        if act.size == 0:
            break
        wt, r, jac, _ = evaluate(c[act], base[act], quad[act], rad[act])
        jw = jac * wt[:, None, :]
        mm = np.matmul(jw, jac.transpose(0, 2, 1))
        g = np.matmul(jw, r[..., None])[..., 0]
        scale = np.sqrt(np.maximum(np.einsum("nii->ni", mm), 1e-300))
        mmn = mm / scale[:, :, None] / scale[:, None, :] + 1e-3 * eye      # slight LM damping
        good = _sym_cond_ok(mmn)
        mmn = np.where(good[:, None, None], mmn, eye)
        minv = np.linalg.inv(mmn)
        step = -np.matmul(minv, (g / scale)[..., None])[..., 0] / scale
        step = np.where(good[:, None], step, 0.0)
        step[:, :2] = np.clip(step[:, :2], -1.0, 1.0)
        c[act] += step[:, :2]
        if quadratic:
            quad[act] += np.clip(step[:, 2:], -0.5, 0.5)
        # converged when the step is below tol or far below the noise-level uncertainty
        # σ_n·sqrt(tr M⁻¹_cc): in flat real-image patches the estimate wanders at that scale
        minv_it = minv[:, :2, :2] / scale[:, :2, None] / scale[:, None, :2]
        sd_it = sigma_n * np.sqrt(np.maximum(np.trace(minv_it, axis1=1, axis2=2), 0.0))
        lim = np.maximum(tol, 0.02 * sd_it)
        stepn = np.sqrt(np.sum(step[:, :2] ** 2, 1))
        converged[act] = good & (stepn < lim)
        last[act] = np.where(good, stepn, np.inf)
        moved = np.abs(c - base).max(1) > 0.5
        base[moved] = np.round(c[moved])
    # final evaluation at the solution: residuals, Jacobian, propagation matrix
    wt, r, jac, (pxi, pyi, qx0, qy0, wx, wy, offs) = evaluate(c, base, quad, rad)
    if final is not None:
        final.update(r=r, wt=wt, jac=jac, kx=kx, ky=ky, c=c.copy(), base=base.copy(),
                     ip=at_px.ravel().take(pyi * w + pxi))
    m = np.matmul(jac * wt[:, None, :], jac.transpose(0, 2, 1))
    sc = np.sqrt(np.maximum(np.einsum("nii->ni", m), 1e-300))
    mn = m / sc[:, :, None] / sc[:, None, :]
    # settled: converged, or still moving by less than ``settle`` px per iteration (flat real-image
    # patches make the 8-parameter fit wander at that scale; the covariance is far larger)
    ok = (converged | (last < settle)) & _sym_cond_ok(mn) & (np.abs(c - c0).max(1) <= max_shift)
    ok &= (c[:, 0] >= 0) & (c[:, 0] <= w - 1) & (c[:, 1] >= 0) & (c[:, 1] <= h - 1)
    if not want_cov:
        nan = np.full(n, np.nan)
        return RefineResult(c, np.full((n, 2, 2), np.nan), ok, nan, rad)
    kern = gaussian_kernel(presmooth) if presmooth > 0 else np.ones(1)
    kr = (len(kern) - 1) // 2
    off = rmax + 4 + sm + kr
    side = 2 * off + 1
    npatch = side * side
    bx = base[:, 0:1].astype(np.int64)
    by = base[:, 1:2].astype(np.int64)
    # coefficient vector B_i of every raw pixel i on the parameters: +w J at the window pixel (at
    # its stencil's taps), −(tap weight) w J at each interpolation tap of its partner point; one
    # scatter for all taps
    nt = len(offs)
    nk = wt.size
    ns = len(selfw)
    nself = ns * ns
    # sparse (n·npatch × n·K) map from window residuals to the (smoothed) pixels, one CSC column
    # per window pixel: entries 0 … nself−1 the pixel's stencil (+w·s_j·s_i), entries nself + j·nt
    # + i the partner's taps (−w·wy_j·wx_i); written column by column into the strided slots (no
    # temporaries of the full size)
    li = np.empty((nk, nself + nt * nt), np.int64)
    coef = np.empty((nk, nself + nt * nt))
    p0 = ((pyi - by + off) * side + (pxi - bx + off)).ravel()
    wtr = wt.ravel()
    for j in range(ns):
        for i in range(ns):
            li[:, j * ns + i] = p0 + ((j - sm) * side + (i - sm))
            coef[:, j * ns + i] = (selfw[j] * selfw[i]) * wtr
    t0 = ((qy0 - by + off) * side + (qx0 - bx + off)).ravel()
    nwt = -wt
    for j in range(nt):
        a_ = (wy[j] * nwt).ravel()
        for i in range(nt):
            t = nself + j * nt + i
            np.add(t0, offs[j] * side + offs[i], out=li[:, t])
            np.multiply(a_, wx[i].ravel(), out=coef[:, t])
    np.clip(li, 0, npatch - 1, out=li)
    li.reshape(n, -1)[...] += (np.arange(n) * npatch)[:, None]
    amap = _sparse.csc_matrix((coef.ravel(), li.ravel(), np.arange(0, li.size + 1, li.shape[1])),
                              shape=(n * npatch, nk))
    # times the Jacobian rows gives every B_i
    bcoef = np.asarray(amap @ jac.transpose(0, 2, 1).reshape(nk, npar)).reshape(n, side, side, npar)
    if kr > 0:
        # the smoothing is a symmetric convolution: the coefficients on raw pixels are the
        # coefficients on smoothed pixels convolved with the same kernel (its adjoint)
        bcoef = _smooth_patches(bcoef, kern)
    bcoef = bcoef.reshape(n, npatch, npar)
    bbt = np.matmul(bcoef.transpose(0, 2, 1), bcoef)
    minv = np.linalg.inv(np.where(ok[:, None, None], mn, eye)) / sc[:, :, None] / sc[:, None, :]
    cov = (minv @ bbt @ minv)[:, :2, :2]
    # expected Σ w r² for unit white pixel noise: ‖row of A‖² = Σ_ab c_a c_b K(x_a − x_b), K the
    # autocorrelation of the smoothing kernel (separable)
    k2 = np.convolve(kern, kern)
    k2r = (len(k2) - 1) // 2

    def _k(d):
        d = np.abs(d)
        return np.where(d <= k2r, k2[np.clip(d + k2r, 0, 2 * k2r)], 0.0)

    # the taps form separable blocks, so ‖A_k‖² = (sᵀK s)² + S_x S_y − 2 C_x C_y with s the
    # pixel's stencil, S = wᵀ K w over the partner's tap block and C = Σ s w k(p + o_s − tap)
    if not cubic:
        # the clipped fractions, as the original bilinear formula used them
        fx = np.clip(c[:, 0:1] - (pxi - c[:, 0:1]), lo, w - 1.000001 - lo) - qx0
        fy = np.clip(c[:, 1:2] - (pyi - c[:, 1:2]), lo, h - 1.000001 - lo) - qy0
        wx, wy = [1 - fx, fx], [1 - fy, fy]
    kmat = _k(np.subtract.outer(offs, offs))

    def _wkw(wv):                                # wᵀ K w, K symmetric
        out = 0.0
        for i in range(nt):
            out = out + kmat[i, i] * (wv[i] * wv[i])
            for j in range(i + 1, nt):
                out = out + (2.0 * kmat[i, j]) * (wv[i] * wv[j])
        return out

    # k(p − tap) by table look-up: tab[mid + d] = k(d)
    mid = 2 * rmax + 2 * k2r + 8
    tab = np.zeros(2 * mid + 1)
    dd = np.arange(-k2r, k2r + 1)
    tab[mid + dd] = k2[k2r + np.abs(dd)]

    def _wk(wv, pi, q0):                         # Σ_i w_i k(p − (q0 + o_i))
        d = pi - q0 + mid
        return sum(wv[i] * tab.take(np.clip(d - offs[i], 0, 2 * mid)) for i in range(nt))

    sx, sy = _wkw(wx), _wkw(wy)
    cx_ = sum(selfw[a] * _wk(wx, pxi + (a - sm), qx0) for a in range(ns))
    cy_ = sum(selfw[a] * _wk(wy, pyi + (a - sm), qy0) for a in range(ns))
    so = np.arange(ns) - sm
    sks = float(selfw @ _k(np.subtract.outer(so, so)) @ selfw)
    norm2 = sks ** 2 + sx * sy - 2.0 * cx_ * cy_
    # minus the energy the fit absorbs: E[Σ w r̂²] = σ² (E₁ − tr(M⁻¹ Σ_i B_i B_iᵀ)), the leverage
    # of the npar parameters (without it σ̂ ≈ 0.9 σ_n on pure noise)
    denom = np.sum(wt * norm2, 1) - np.einsum("nij,nji->n", minv, bbt)
    sres = np.sqrt(np.sum(wt * r * r, 1) / np.maximum(denom, 1e-300))
    scale = np.maximum(sigma_n ** 2, sres ** 2) if inflate else np.full(n, sigma_n ** 2)
    cov = cov * scale[:, None, None]
    cov = np.where(ok[:, None, None], cov, np.nan)
    # effective number of independent residuals: (Σw)²/Σw², divided by the correlation area of the
    # smoothed noise Σ_d ρ(d)² (separable) and by 2 (r(−δ) ≈ −r(δ): mirror pairs are one sample)
    ke = residual_kernel(presmooth, interp)
    ka = np.convolve(ke, ke)
    rho = ka / ka[(len(ka) - 1) // 2]
    dof = np.sum(wt, 1) ** 2 / np.maximum(np.sum(wt * wt, 1), 1e-300) / (2.0 * np.sum(rho * rho) ** 2)
    out = RefineResult(c, cov, ok, sres, rad, dof=dof, kernel=ke)
    if want_influence:
        out.influence = np.matmul(minv[:, :2], bcoef.transpose(0, 2, 1)).reshape(n, 2, side, side)
        out.patch_origin = np.concatenate([bx, by], 1) - off
    return out


_NO_ACOV = np.zeros((0, 0))
_KERNELS: dict = {}


def _native_kernels(presmooth):
    """The compiled estimator's constants for ``presmooth``: the pre-smoothing taps, the
    residual kernel and the degrees of freedom's divisor ``2 (Σ ρ²)²`` (computed once; the same
    values as afresh)."""
    out = _KERNELS.get(presmooth)
    if out is None:
        kern = gaussian_kernel(presmooth) if presmooth > 0 else np.ones(1)
        ke = residual_kernel(presmooth, "bspline")
        ka = np.convolve(ke, ke)
        rho = ka / ka[(len(ka) - 1) // 2]
        for a in (kern, ke):
            a.flags.writeable = False
        out = _KERNELS[presmooth] = (np.ascontiguousarray(kern), ke, float(2.0 * np.sum(rho * rho) ** 2))
    return out


def _refine_native(prep, at_px, c, rad, max_shift, rmax, *, sigma_n, max_iter, tol, presmooth,
                   quadratic, settle, inflate, want_cov, want_influence, acov=None):
    """:func:`refine_symmetric` (B-spline) by the compiled estimator, one call for all corners."""
    kern, ke, dof_div = _native_kernels(presmooth)
    ac = _NO_ACOV if acov is None else np.ascontiguousarray(acov, dtype=np.float64)
    px, ok, sres, dof, cov, infl, org, noise, q = _native.refine_symmetric(
        np.ascontiguousarray(prep.img, dtype=np.float64), np.ascontiguousarray(at_px, dtype=np.float64),
        np.ascontiguousarray(c), np.ascontiguousarray(rad), np.ascontiguousarray(max_shift, dtype=np.float64),
        kern, float(sigma_n), int(max_iter), float(tol), float(settle),
        bool(quadratic), bool(inflate), bool(want_cov), bool(want_influence), int(rmax),
        dof_div, ac)
    ok = np.asarray(ok, bool)
    if not want_cov:
        nan = np.full(len(c), np.nan)
        return RefineResult(px, np.full((len(c), 2, 2), np.nan), ok, nan, rad)
    out = RefineResult(px, cov, ok, sres, rad, dof=dof, kernel=ke)
    if want_influence:
        out.influence = infl
        out.patch_origin = org
    if acov is not None:
        out.noise_terms = (noise, q)
    return out


def _spline_hessian(prep, x, y):
    """Second derivatives ``(Ixx, Ixy, Iyy)`` of the cubic B-spline with coefficients ``prep.img``
    at points at least 2 px inside the image."""
    img = prep.img
    h, w = img.shape
    x0 = np.clip(np.floor(x).astype(np.int64), 1, w - 3)
    y0 = np.clip(np.floor(y).astype(np.int64), 1, h - 3)
    wx, dx = _bspline_w(x - x0)
    wy, dy = _bspline_w(y - y0)
    fx, fy = x - x0, y - y0
    ddx = [1.0 - fx, 3.0 * fx - 2.0, 1.0 - 3.0 * fx, fx]
    ddy = [1.0 - fy, 3.0 * fy - 2.0, 1.0 - 3.0 * fy, fy]
    flat = img.ravel()
    p = [[flat.take((y0 + j - 1) * w + (x0 + i - 1)) for i in range(4)] for j in range(4)]

    def s(a, b):
        return sum(b[j] * sum(a[i] * p[j][i] for i in range(4)) for j in range(4))
    return s(ddx, wy), s(dx, dy), s(wx, ddy)


def blur_curvature_shift(prep, pixels, tangents, curvatures, radius):
    """Displacement ``(N, 2)`` of the point-symmetric centre of the smoothed image from the
    geometric corner, caused by blur on curved edges, and the blur variance ``σ² (N,)`` used.

    Gaussian blur of variance σ² moves the level line of a curved edge by ``σ²κ/2`` towards its
    centre of curvature (to first order in κ: ``∫ G(x) Φ((y − κx²/2)/σ) dx = Φ((y − σ²κ/2)/σ)``).
    The refinement matches the level lines of both edges of the junction, so it finds the
    crossing of the displaced lines: ``n_iᵀ Δ = σ² κ_i / 2`` for the two edges (unit normals
    ``n_i``). The point-symmetric model absorbs Δ into the centre (no residual shows it); the
    detector subtracts it. ``tangents (N, 2, 2)``: the two edges' unit directions;
    ``curvatures (N, 2, 2)``: their curvature vectors ``κ_i n_i`` (towards the centre of
    curvature; from the grid of corners, :mod:`.chessboard`); ``radius (N,)`` the window radius.

    σ² is that of the function the refinement compares (optics blur, pixel area, the
    pre-smoothing and the spline), measured at the corner from the saddle of an ideal blurred
    junction ``m − (A/2) E(n₁ᵀδ) E(n₂ᵀδ)``, ``E(u) = erf(u/(√2 σ))``: its Hessian determinant is
    ``−(A sin θ / (π σ²))²`` (θ the angle between the edges); the contrast ``A`` comes from the
    spline at the four bisector points at ``0.6 R`` (corrected for their finite distance to the
    edges). Non-finite inputs give Δ = 0."""
    from scipy.special import erf
    c = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    t = np.asarray(tangents, dtype=np.float64).reshape(n, 2, 2)
    kn = np.asarray(curvatures, dtype=np.float64).reshape(n, 2, 2)
    rho = 0.6 * np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    h, w = prep.img.shape
    good = (np.all(np.isfinite(t.reshape(n, 4)), 1) & np.all(np.isfinite(kn.reshape(n, 4)), 1)
            & np.all(np.isfinite(c), 1))
    good &= np.all((c - rho[:, None] >= 3) & (c + rho[:, None] <= np.array([w, h]) - 4), 1)
    out, s2 = np.zeros((n, 2)), np.full(n, np.nan)
    if not good.any():
        return out, s2
    c, t, kn, rho = c[good], t[good], kn[good], rho[good]
    t1, t2 = t[:, 0], t[:, 1]
    sin = np.abs(t1[:, 0] * t2[:, 1] - t1[:, 1] * t2[:, 0])
    half = 0.5 * np.arccos(np.clip(np.abs(np.sum(t1 * t2, 1)), 0.0, 1.0))
    # the four bisector points of every corner in one (elementwise) sampling call
    q = np.concatenate([c + rho[:, None] * b / np.linalg.norm(b, axis=1, keepdims=True)
                        for b in (t1 + t2, t1 - t2, -t1 - t2, t2 - t1)])
    vals = _sample(prep, q[:, 0], q[:, 1], True, False, bspline=True)[0].reshape(4, -1)
    amp = 0.5 * np.abs(vals[0] + vals[2] - vals[1] - vals[3])          # (A/2)(E₁² + E₂²)
    hxx, hxy, hyy = _spline_hessian(prep, c[:, 0], c[:, 1])
    root = np.sqrt(np.maximum(-(hxx * hyy - hxy * hxy), 1e-300))
    var = amp * sin / (np.pi * root)
    for _ in range(3):                   # the bisector points' distances to the edges: ρ sin, ρ cos
        sd = np.sqrt(np.maximum(var, 1e-6)) * np.sqrt(2.0)
        e2 = 0.5 * (erf(rho * np.sin(half) / sd) ** 2 + erf(rho * np.cos(half) / sd) ** 2)
        var = amp / np.maximum(e2, 1e-3) * sin / (np.pi * root)
    nrm = np.stack([-t[..., 1], t[..., 0]], -1)                        # (m, 2, 2) unit normals
    rhs = 0.5 * var[:, None] * np.sum(nrm * kn, -1)
    ok = np.isfinite(var) & (sin > 0.2) & (var < (0.5 * rho) ** 2)      # a clear junction
    d = np.zeros_like(c)
    d[ok] = np.linalg.solve(nrm[ok], rhs[ok][..., None])[..., 0]
    out[good] = d
    s2[good] = np.where(ok, var, np.nan)
    return out, s2


_RING: dict = {}          # n_angles -> (cos, sin) of the ring's angles, for the compiled test


def xjunction_ok(image, pixels, radius, *, sigma_n: float, n_angles: int = 48,
                 native: bool | None = None) -> np.ndarray:
    """Is each point an X-junction? ``(N,) bool``.

    The intensity on a ring of radius ``0.6 R`` around the point, classified dark/bright at the
    midpoint of its range, must change class exactly four times (two dark and two bright sectors)
    and the range must exceed ``10 σ_n``. A square's centre, an edge point or a blob (all of which the
    point-symmetry estimator can also converge to) fail. ``native``: the compiled test
    (``raycal.core._detectfast``, the same arithmetic and verdicts), default when it is built.
    """
    c = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(c),))
    rho = np.maximum(0.6 * rad, 1.5)
    if native is None:
        native = _native_fast is not None
    if native and len(c):
        if n_angles not in _RING:
            t = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
            _RING[n_angles] = (np.cos(t), np.sin(t))
        return np.asarray(_native_fast.ring_test(
            np.ascontiguousarray(image, dtype=np.float64), np.ascontiguousarray(c),
            np.ascontiguousarray(rho), *_RING[n_angles], 10.0 * float(sigma_n)), bool)
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    t = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    x = c[:, 0:1] + rho[:, None] * np.cos(t)
    y = c[:, 1:2] + rho[:, None] * np.sin(t)
    inside = np.all((x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1), 1)
    v, _, _, _ = _bilinear(img, np.clip(x, 0, w - 1.000001), np.clip(y, 0, h - 1.000001))
    lo, hi = v.min(1, initial=np.inf), v.max(1, initial=-np.inf)
    cls = v > 0.5 * (lo + hi)[:, None]
    changes = np.sum(cls != np.roll(cls, 1, axis=1), 1)
    return inside & (changes == 4) & (hi - lo > 10.0 * sigma_n)

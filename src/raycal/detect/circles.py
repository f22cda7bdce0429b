"""Circular markers (001 §2.6): contour detection, Gaussian cross-correlation, star-operator
ellipse fitting, their combination, and the perspective/distortion bias of ellipse centres.

1. **Contours** (:func:`find_blobs`): Otsu threshold of dark blobs on white, outer contours, and
   the thesis's filters: equivalent radius ``sqrt(A/π)`` in ``[r_min, r_max]``, form factor
   ``P²/(4πA)`` (1 for a circle; the thesis prints "Circumference/(Area·4·π)", not dimensionless,
   erratum in the brief) below ``max_form`` — taken relative to the blob's moment ellipse, so
   elliptical images of circles pass — every contour pixel within 1 px + 10 % of the minor axis of
   that ellipse, and concavity (area / convex-hull area) above ``min_convexity``. Under 4 px
   radius the digitised contour inflates the perimeter and misses its hull by itself, so there the
   form factor is left out and concavity is area / moment-ellipse area. The centroid initialises the refined methods (0.25–0.5 px, 001 L918).
2. **Gaussian cross-correlation** (:func:`correlate_centre`): the image is correlated with a 2-D
   Gaussian mask whose 3σ equals the blob radius, ``C(c) = −Σ_p G(p − c) I(p)`` (dark blob), the
   mask evaluated analytically at the pixel positions (anti-aliased sub-pixel sampling) on a
   0.1 px grid around the start (001 L944-955), the maximum refined by a parabola through its
   neighbours. First-order covariance of the maximiser ``c*`` (``∇C(c*) = 0``):
   ``Cov = σ_n² H⁻¹ (Σ ∇G ∇Gᵀ) H⁻¹``, ``H`` the Hessian of ``C``.
3. **Star operator + ellipse** (:func:`star_ellipse`): from the centre, ``n_rays`` rays; on each
   the edge is the sub-pixel crossing of the mid-level between the blob's inside and the
   surrounding white; a conic ``a x² + b xy + c y² + d x + e y = 1`` (coordinates centred and
   scaled) is fitted by least squares and its centre taken. Covariance: the edge points' scatter
   about the fitted ellipse (a posteriori), propagated to the centre.
4. **Combination**: inverse-covariance weighted mean of 2 and 3. Both use the same pixels, so
   their errors are correlated; the reported covariance is the conservative fully-correlated
   bound ``(W₁S₁ + W₂S₂)(W₁S₁ + W₂S₂)ᵀ`` (``S`` symmetric square roots, ``W`` the weights).
5. **Bias correction** (:func:`correct_centres`): the image of a circle's centre is not the centre
   of its image (perspective, and distortion makes the image non-elliptic). With a camera model and
   an approximate pose, each marker's rim (64 points of the 3-D circle) is projected, fitted with
   the same ellipse estimator, and the difference between that ellipse centre and the projected
   3-D centre is subtracted from the measurement. Iterate: correct → re-estimate pose (and model)
   → correct again; the correction is smooth in the pose, so one or two rounds suffice.
"""
from __future__ import annotations

import numpy as np

from .chessboard import Detection, to_gray
from .covariance import noise_sigma


# ------------------------------------------------------------------ 1. contours
def find_blobs(gray, r_min: float = 2.0, r_max: float = 200.0, max_form: float = 1.35,
               min_convexity: float = 0.92):
    """Dark blobs passing the radius / form-factor / concavity filters:
    ``(centroids (K, 2), radii (K,))``."""
    import cv2
    g = to_gray(gray)
    _, bw = cv2.threshold(g, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(bw, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cents, radii = [], []
    for ct in contours:
        a = cv2.contourArea(ct)
        if a <= 3:
            continue
        p = cv2.arcLength(ct, True)
        r = np.sqrt(a / np.pi)
        if not (r_min <= r <= r_max):
            continue
        m = cv2.moments(ct)
        # the form factor relative to the blob's moment ellipse (semi-axes 2√λ of the second
        # moments), so that markers imaged as ellipses (oblique, or squeezed by a fisheye's
        # rim) pass; a circle gives the printed P²/(4πA)
        lam = np.linalg.eigvalsh(np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"])
        ea, eb = 2 * np.sqrt(max(lam[1], 1e-12)), 2 * np.sqrt(max(lam[0], 1e-12))
        hh = ((ea - eb) / (ea + eb)) ** 2
        pe = np.pi * (ea + eb) * (1 + 3 * hh / (10 + np.sqrt(4 - 3 * hh)))     # Ramanujan
        if r >= 4 and p * p / (pe * pe) > max_form:   # a few-pixel contour's length is
            continue                                   # inflated by its digitisation alone
        # and the contour must follow that ellipse (a rectangle has the form factor of an
        # ellipse but corners far outside it): every contour pixel within 1 px + 10 % of the
        # minor semi-axis of it (a digitised ellipse's contour runs ≈ 0.5 px inside)
        q = ct.reshape(-1, 2) - [m["m10"] / m["m00"], m["m01"] / m["m00"]]
        Mi = np.linalg.inv(4 * np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"])
        rho = np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", q, Mi, q), 1e-12))
        off = np.abs(rho - 1) * np.linalg.norm(q, axis=1) / rho
        if off.max() > 1.0 + 0.1 * eb:
            continue
        # concavity: area over hull area; a contour of few pixels misses its hull by its
        # digitisation alone, so small blobs (r < 4 px) are judged by how well the moment
        # ellipse fills them instead (two touching discs fill it to 0.89) and by the contour's
        # distance from that ellipse above
        if r >= 4:
            hull = cv2.convexHull(ct)
            if a / max(cv2.contourArea(hull), 1e-9) < min_convexity:
                continue
        elif m["m00"] / (np.pi * ea * eb) < min_convexity:
            continue
        cents.append([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        radii.append(r)
    return np.array(cents, float).reshape(-1, 2), np.array(radii, float)


# ------------------------------------------------------------------ 2. cross-correlation
def _gauss_terms(img, c, sigma, half):
    x0, y0 = int(round(c[0])), int(round(c[1]))
    ys, xs = np.mgrid[y0 - half:y0 + half + 1, x0 - half:x0 + half + 1]
    h, w = img.shape
    inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    v = np.where(inside, img[np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)], np.nan)
    return xs, ys, v


def correlate_centre(img, c0, radius, sigma_n, step: float = 0.1, span: float = 1.0):
    """Maximum of the correlation with a Gaussian mask (3σ = radius) on a ``step`` grid around
    ``c0``; returns ``(centre, cov)`` (first-order covariance, see module)."""
    s = max(radius / 3.0, 0.5)
    half = int(np.ceil(3 * s + span + 1))
    xs, ys, v = _gauss_terms(img, c0, s, half)
    if np.isnan(v).any():
        return None, None
    v = v - np.median(v)                                  # remove the white level
    offs = np.arange(-span, span + 1e-9, step)
    # the mask is separable, G(p − c) = g(x − cx) g(y − cy), so the whole grid of correlations
    # is one matrix product: grid[j, i] = −Σ_yx g(y − cy_j) v[y, x] g(x − cx_i)
    gx = np.exp(-(xs[0][None, :] - (c0[0] + offs)[:, None]) ** 2 / (2 * s * s))
    gy = np.exp(-(ys[:, 0][None, :] - (c0[1] + offs)[:, None]) ** 2 / (2 * s * s))
    grid = -(gy @ v @ gx.T)
    j, i = np.unravel_index(np.argmax(grid), grid.shape)
    if j in (0, len(offs) - 1) or i in (0, len(offs) - 1):
        return None, None
    # parabola through the neighbours
    dx = 0.5 * (grid[j, i - 1] - grid[j, i + 1]) / (grid[j, i - 1] - 2 * grid[j, i] + grid[j, i + 1])
    dy = 0.5 * (grid[j - 1, i] - grid[j + 1, i]) / (grid[j - 1, i] - 2 * grid[j, i] + grid[j + 1, i])
    c = np.array([c0[0] + offs[i] + dx * step, c0[1] + offs[j] + dy * step])
    # covariance: C(c) = −Σ G(p−c) v(p); ∇_c G = G (p−c)/s²; H = −Σ ∂²G/∂c² v
    ex, ey = xs - c[0], ys - c[1]
    g = np.exp(-(ex ** 2 + ey ** 2) / (2 * s * s))
    gx, gy = g * ex / s ** 2, g * ey / s ** 2
    hxx = np.sum(g * (ex ** 2 / s ** 4 - 1 / s ** 2) * v)
    hyy = np.sum(g * (ey ** 2 / s ** 4 - 1 / s ** 2) * v)
    hxy = np.sum(g * ex * ey / s ** 4 * v)
    H = -np.array([[hxx, hxy], [hxy, hyy]])
    Bt = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None, None
    return c, sigma_n ** 2 * Hi @ Bt @ Hi.T


# ------------------------------------------------------------------ 3. star operator + ellipse
def fit_ellipse(pts):
    """Least-squares conic ``a x² + b xy + c y² + d x + e y = 1`` through ``pts (K, 2)`` (centred,
    scaled); returns ``(centre (2,), residual rms in px, centre covariance (2, 2))`` or Nones."""
    pts = np.asarray(pts, float)
    if len(pts) < 6:
        return None, None, None
    m = pts.mean(0)
    sc = np.sqrt(np.mean(np.sum((pts - m) ** 2, 1)))
    q = (pts - m) / sc
    A = np.stack([q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2, q[:, 0], q[:, 1]], -1)
    p, *_ = np.linalg.lstsq(A, np.ones(len(q)), rcond=None)
    a, b, c, d, e = p
    M = np.array([[2 * a, b], [b, 2 * c]])
    if np.linalg.det(M) <= 0 or 4 * a * c - b * b <= 0:
        return None, None, None
    cen = np.linalg.solve(M, [-d, -e])
    # geometric residual ≈ algebraic residual / |∇F|
    F = A @ p - 1
    gx = 2 * a * q[:, 0] + b * q[:, 1] + d
    gy = b * q[:, 0] + 2 * c * q[:, 1] + e
    gn = np.hypot(gx, gy)
    res = F / np.maximum(gn, 1e-12) * sc
    dof = max(len(q) - 5, 1)
    s2 = float(np.sum(res ** 2) / dof)
    # centre covariance: parameter covariance (residuals in algebraic units) pushed through the
    # centre map cen(p) by finite differences
    sa2 = float(np.sum(F ** 2) / dof)
    try:
        Cp = sa2 * np.linalg.inv(A.T @ A)
    except np.linalg.LinAlgError:
        return None, None, None
    # analytic: M c = −(d, e) ⇒ ∂c/∂p = −M⁻¹ (∂M/∂p c + ∂(d, e)/∂p)
    cx, cy = cen
    J = -np.linalg.solve(M, np.array([[2 * cx, cy, 0.0, 1.0, 0.0], [0.0, cx, 2 * cy, 0.0, 1.0]]))
    cov = J @ Cp @ J.T * sc * sc
    return cen * sc + m, np.sqrt(s2), cov


def star_edges(img, c, radius, n_rays: int = 64):
    """Sub-pixel edge points on ``n_rays`` rays from ``c``: mid-level crossing between the blob's
    inside (median within 0.5 r) and the white outside (median at 1.5–2 r)."""
    h, w = img.shape
    t = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    ss = np.arange(0.0, 2.2 * radius + 3, 0.25)
    X = c[0] + np.outer(np.cos(t), ss)
    Y = c[1] + np.outer(np.sin(t), ss)
    if X.min() < 0 or Y.min() < 0 or X.max() > w - 2 or Y.max() > h - 2:
        return None
    from .refine import _bilinear
    prof, _, _, _ = _bilinear(img, X, Y)
    inner = np.median(prof[:, ss <= 0.5 * radius])
    outer = np.median(prof[:, (ss >= 1.5 * radius) & (ss <= 2.0 * radius + 1)])
    if outer - inner < 10:
        return None
    mid = 0.5 * (inner + outer)
    # first upward crossing of the mid-level on every ray beyond 0.3 r
    up = (prof[:, :-1] < mid) & (prof[:, 1:] >= mid) & (ss[:-1] >= 0.3 * radius)[None]
    has = up.any(1)
    j = np.argmax(up, 1)[has]
    k = np.nonzero(has)[0]
    f = (mid - prof[k, j]) / (prof[k, j + 1] - prof[k, j])
    s_ = ss[j] + f * (ss[j + 1] - ss[j])
    return np.stack([c[0] + s_ * np.cos(t[k]), c[1] + s_ * np.sin(t[k])], -1)


def star_ellipse(img, c0, radius, iterations: int = 2):
    """Ellipse centre by the star operator (re-centred ``iterations`` times); ``(centre, cov)``."""
    c = np.asarray(c0, float)
    cov = None
    for _ in range(iterations):
        pts = star_edges(img, c, radius)
        if pts is None or len(pts) < 12:
            return None, None
        cen, _, cov = fit_ellipse(pts)
        if cen is None:
            return None, None
        c = cen
    return c, cov


def _sqrtm(c):
    w, v = np.linalg.eigh(c)
    return v @ np.diag(np.sqrt(np.clip(w, 0, None))) @ v.T


def combine(c1, C1, c2, C2):
    """Inverse-covariance weighted mean with the fully-correlated (conservative) covariance."""
    I1, I2 = np.linalg.inv(C1), np.linalg.inv(C2)
    S = np.linalg.inv(I1 + I2)
    W1, W2 = S @ I1, S @ I2
    c = W1 @ c1 + W2 @ c2
    B = W1 @ _sqrtm(C1) + W2 @ _sqrtm(C2)
    return c, B @ B.T


def measure_marker(img, c0, radius, sigma_n, method: str = "combined"):
    """Centre of one dark circular marker: ``"correlation"``, ``"ellipse"`` or ``"combined"``."""
    cc, Cc = correlate_centre(img, c0, radius, sigma_n) if method != "ellipse" else (None, None)
    ce, Ce = star_ellipse(img, c0 if cc is None else cc, radius) if method != "correlation" else (None, None)
    if method == "correlation":
        return cc, Cc
    if method == "ellipse":
        return ce, Ce
    if cc is None:
        return ce, Ce
    if ce is None:
        return cc, Cc
    return combine(cc, Cc, ce, Ce)


# ------------------------------------------------------------------ 5. bias correction
def ellipse_bias(camera, target, rvec, tvec, ids, n_rim: int = 64):
    """Per-marker ``ellipse centre of the projected rim − projected centre`` ``(K, 2)`` px."""
    from ..geometry import so3
    R = so3.exp(np.asarray(rvec, float))
    t = np.asarray(tvec, float)
    rad = float(target.extra["radius"])
    P = target.lookup(ids)
    ang = np.linspace(0, 2 * np.pi, n_rim, endpoint=False)
    rim = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1) * rad   # in the board plane
    out = np.full((len(P), 2), np.nan)
    cen_px = camera.project(P @ R.T + t)
    for k, p in enumerate(P):
        uv = camera.project((p + rim) @ R.T + t)
        if not np.all(np.isfinite(uv)):
            continue
        ce, _, _ = fit_ellipse(uv)
        if ce is not None:
            out[k] = ce - cen_px[k]
    return out


def correct_centres(det: Detection, camera, target, rvec, tvec) -> Detection:
    """Subtract the ellipse-centre bias predicted by ``camera`` at pose ``(rvec, tvec)``."""
    b = ellipse_bias(camera, target, rvec, tvec, det.ids)
    ok = np.all(np.isfinite(b), 1)
    extra = dict(det.extra, bias_corrected=True)
    return Detection(det.ids[ok], det.pixels[ok] - b[ok], det.cov_px[ok], extra)


# ------------------------------------------------------------------ grid detection
def detect_circle_grid(image, target, *, method: str = "combined", mirrored: bool | None = False,
                       camera=None, pose=None) -> Detection | None:
    """Detect a symmetric grid of dark circles (kind ``circles``); ids ``r·cols + c``.

    OpenCV's ``findCirclesGrid`` orders the blobs; each is then measured (:func:`measure_marker`).
    A symmetric circle grid has no colour parity: of the grid symmetries with the requested
    handedness, the one whose first row points most along +x in the image is chosen. With
    ``camera`` and ``pose = (rvec, tvec)`` the centres are bias-corrected (:func:`correct_centres`).
    """
    import cv2
    from .chessboard import pick_orientation
    gray = to_gray(image)
    cols, rows = int(target.extra["cols"]), int(target.extra["rows"])
    ok, centres = cv2.findCirclesGrid(gray, (cols, rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    if not ok:
        return None
    g = centres.reshape(rows, cols, 2).astype(np.float64)
    best = pick_orientation(g, mirrored, lambda gg, flip: gg.shape[:2] == (rows, cols))
    if best is None:
        return None
    g = best[1]
    img = gray.astype(np.float64)
    sigma_n = noise_sigma(gray)
    blobs, radii = find_blobs(gray)
    ids, px, cov = [], [], []
    for r in range(rows):
        for c in range(cols):
            p0 = g[r, c]
            rad = None
            if len(blobs):
                k = int(np.argmin(np.linalg.norm(blobs - p0, axis=1)))
                if np.linalg.norm(blobs[k] - p0) < radii[k]:
                    p0, rad = blobs[k], radii[k]
            if rad is None:
                continue
            cen, C = measure_marker(img, p0, rad, sigma_n, method)
            if cen is None or not np.all(np.isfinite(C)):
                continue
            ids.append(r * cols + c)
            px.append(cen)
            cov.append(C)
    if len(ids) < 4:
        return None
    det = Detection(np.array(ids, np.int64), np.array(px), np.array(cov),
                    {"method": f"circles-{method}", "orientation": best[0], "sigma_n": sigma_n})
    if camera is not None and pose is not None:
        det = correct_centres(det, camera, target, *pose)
    return det

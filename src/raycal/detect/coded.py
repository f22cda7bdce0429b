"""Coded point groups and matching of detected points to a test stand (001 §2.5.3).

Pipeline for a 3-D test stand (kind ``points`` with ``extra["groups"]``, see
:mod:`raycal.targets.coded`):

1. :func:`decode_groups` tries every image point as the interior dot of a group with three of its
   six nearest neighbours as the triangle, reads its barycentric weights — affine invariants, so a
   small group needs no pose — and the turning sense of the vertices, and matches them to the code
   table within ±``tol``. Stands should keep other points at least one group side away from a
   group (a clear zone), so that the group's dots are among each other's nearest neighbours.
2. :func:`pose_from_groups` estimates an approximate pose from the decoded groups (4 points each,
   ≥ 2 groups or 1 group plus the planar P4P) through a central camera model's rays.
3. :func:`match_points` projects every stand point with the camera and that pose and assigns
   each detected point the id of the nearest projection when the two are mutual nearest
   neighbours within ``max_dist`` px (001 L843-850: minimum distance between measured and projected
   control points). Iterate 2–3 with all matched points for a better pose when distortion is large.
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError
from ..targets.coded import TRIPLES


def decode_groups(pixels, *, max_size: float = np.inf, tol: float = 0.04, mirrored: bool = False,
                  deviations: bool = False):
    """Decode coded groups among ``pixels (N, 2)``.

    Returns a list of ``(code, indices)`` with ``indices`` the 4 rows of ``pixels`` in the order
    V0, V1, V2, D of :func:`raycal.targets.coded_group_points` (with ``deviations``:
    ``(code, indices, deviation)``, the largest barycentric weight error, best first). Candidate groups spanning more than
    ``max_size`` px, whose weights match no code within ``tol``, whose code appears twice or that
    share a point with a better-matching candidate are left out.
    """
    from itertools import combinations

    from scipy.spatial import cKDTree
    P = np.asarray(pixels, float).reshape(-1, 2)
    if len(P) < 4:
        return []
    tree = cKDTree(P)
    k = min(len(P), 7)
    _, nn = tree.query(P, k=k)
    # every point as the candidate interior dot D, every 3 of its 6 nearest neighbours as the
    # triangle: barycentric weights of all candidates at once
    combos = np.array(list(combinations(range(1, k), 3)))               # (C, 3)
    tri = nn[:, combos]                                                 # (N, C, 3)
    A, B, Cv = P[tri[..., 0]], P[tri[..., 1]], P[tri[..., 2]]
    D = P[:, None, :]
    det = (A[..., 0] - Cv[..., 0]) * (B[..., 1] - Cv[..., 1]) - (B[..., 0] - Cv[..., 0]) * (A[..., 1] - Cv[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = ((D[..., 0] - Cv[..., 0]) * (B[..., 1] - Cv[..., 1]) - (B[..., 0] - Cv[..., 0]) * (D[..., 1] - Cv[..., 1])) / det
        l2 = ((A[..., 0] - Cv[..., 0]) * (D[..., 1] - Cv[..., 1]) - (D[..., 0] - Cv[..., 0]) * (A[..., 1] - Cv[..., 1])) / det
    lam = np.stack([l1, l2, 1 - l1 - l2], -1)                          # (N, C, 3)
    pts = np.stack([A, B, Cv, np.broadcast_to(D, A.shape)], -2)        # (N, C, 4, 2)
    size = np.max(np.linalg.norm(pts[..., :, None, :] - pts[..., None, :, :], axis=-1), axis=(-1, -2))
    order = np.argsort(-lam, axis=-1)
    dev_all = np.max(np.abs(TRIPLES[None, None] - np.take_along_axis(lam, order, -1)[:, :, None]), -1)
    t_all = np.argmin(dev_all, -1)
    dev = np.take_along_axis(dev_all, t_all[..., None], -1)[..., 0]
    ok = (np.abs(det) > 0) & np.all(lam > 0, -1) & (size <= max_size) & (dev <= tol)
    out = []
    for d in np.nonzero(ok.any(1))[0]:
        best = None
        for c in np.nonzero(ok[d])[0][np.argsort(dev[d][ok[d]])]:
            # clear zone: no other point within 1.3× the group's radius about its centre
            cen = pts[d, c].mean(0)
            rr = 1.3 * np.max(np.linalg.norm(pts[d, c] - cen, axis=1))
            if len(tree.query_ball_point(cen, rr)) == 4:
                best = (dev[d, c], int(t_all[d, c]), [int(tri[d, c, o]) for o in order[d, c]])
                break
        if best is None:
            continue
        dv, t, v = best
        a_, b_ = P[v[1]] - P[v[0]], P[v[2]] - P[v[0]]
        cross = a_[0] * b_[1] - a_[1] * b_[0]
        odd = (cross < 0) != bool(mirrored)
        out.append((dv, 2 * t + int(odd), [int(v[0]), int(v[1]), int(v[2]), int(d)]))
    # best matches first; a point belongs to one group and a code is read once
    out.sort(key=lambda x: x[0])
    used, codes, res = set(), set(), []
    for dev, code, idx in out:
        if code in codes or used.intersection(idx):
            continue
        used.update(idx)
        codes.add(code)
        res.append((code, idx, float(dev)) if deviations else (code, idx))
    return res


def pose_from_groups(pixels, groups, target, camera):
    """Approximate pose ``(rvec, tvec)`` from decoded groups through a central camera's rays."""
    import cv2
    gmap = {int(g["code"]): g["ids"] for g in target.extra.get("groups", [])}
    obj, img = [], []
    P = np.asarray(pixels, float)
    for code, idx in groups:
        if code in gmap:
            obj.append(target.lookup(gmap[code]))
            img.append(P[idx])
    if not obj:
        raise DegenerateError("coded points: no decoded group belongs to the stand; check the codes")
    obj = np.vstack(obj)
    img = np.vstack(img)
    L = camera.backproject(img)
    d = L[:, :3]
    if not np.all(np.isfinite(d)) or np.any(d[:, 2] <= 0.05):
        raise DegenerateError("coded points: the groups' rays are not all in front of the camera; "
                              "give an approximate pose instead")
    xy = d[:, :2] / d[:, 2:3]
    flag = cv2.SOLVEPNP_SQPNP if len(obj) >= 4 else cv2.SOLVEPNP_ITERATIVE
    ok, rv, tv = cv2.solvePnP(obj, xy, np.eye(3), None, flags=flag)
    if not ok:
        raise DegenerateError("coded points: the pose from the coded groups failed")
    return rv.ravel(), tv.ravel()


def match_points(pixels, target, camera, rvec, tvec, max_dist: float = 5.0) -> np.ndarray:
    """Ids for ``pixels (N, 2)`` by mutual nearest projected stand point within ``max_dist`` px;
    ``-1`` where unmatched."""
    from scipy.spatial import cKDTree
    from ..geometry import so3
    P = np.asarray(pixels, float).reshape(-1, 2)
    uv = camera.project(np.asarray(target.points) @ so3.exp(np.asarray(rvec, float)).T
                        + np.asarray(tvec, float))
    good = np.all(np.isfinite(uv), 1)
    ids = np.full(len(P), -1, np.int64)
    if not good.any() or not len(P):
        return ids
    tp = cKDTree(uv[good])
    tq = cKDTree(P)
    d1, j = tp.query(P)
    _, back = tq.query(uv[good][j])
    gid = np.asarray(target.ids)[good]
    mutual = (back == np.arange(len(P))) & (d1 <= max_dist)
    ids[mutual] = gid[j[mutual]]
    return ids


def _pose_from_points(obj, img, camera, rvec=None, tvec=None):
    import cv2
    L = camera.backproject(np.asarray(img, float))
    d = L[:, :3]
    good = np.all(np.isfinite(d), 1) & (d[:, 2] > 0.05)
    if good.sum() < 4:
        raise DegenerateError("coded points: fewer than 4 usable rays for the pose")
    xy = d[good, :2] / d[good, 2:3]
    if rvec is None:
        ok, rv, tv = cv2.solvePnP(obj[good], xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    else:
        ok, rv, tv = cv2.solvePnP(obj[good], xy, np.eye(3), None, np.array(rvec, float).reshape(3, 1),
                                  np.array(tvec, float).reshape(3, 1), True, cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise DegenerateError("coded points: pose estimation failed")
    return rv.ravel(), tv.ravel()


def measure_dots(image, *, method: str = "combined", r_min: float = 1.5):
    """Every dark dot of ``image``: centres ``(K, 2)`` and covariances ``(K, 2, 2)`` px²
    (:mod:`.circles`: contours, then Gaussian correlation and/or star-operator ellipse)."""
    from .chessboard import to_gray
    from .circles import find_blobs, measure_marker
    from .covariance import noise_sigma
    gray = to_gray(image)
    blobs, radii = find_blobs(gray, r_min=r_min)
    img = gray.astype(np.float64)
    sn = noise_sigma(gray)
    cen, cov = [], []
    for b, r in zip(blobs, radii):
        c, C = measure_marker(img, b, r, sn, method)
        if c is not None and np.all(np.isfinite(C)):
            cen.append(c)
            cov.append(C)
    return np.array(cen, float).reshape(-1, 2), np.array(cov, float).reshape(-1, 2, 2)


def detect_stand(image, target, camera, pose=None, *, method: str = "combined",
                 mirrored: bool = False, max_dist: float | None = None, rounds: int = 2):
    """Dark dots of a 3-D stand (kind ``points``): measure every blob (:mod:`.circles`), decode the
    coded groups, take the pose from them (or ``pose = (rvec, tvec)``), match all dots to the
    stand by projection, re-estimate the pose from all matches and match again (``rounds``).

    ``camera``: a central model (its rays give the pose). Returns a
    :class:`raycal.detect.Detection` or None.
    """
    from .chessboard import Detection, to_gray
    from .circles import find_blobs
    from .covariance import noise_sigma
    gray = to_gray(image)
    cen, cov = measure_dots(gray, method=method)
    if len(cen) < 4:
        return None
    radii = find_blobs(gray, r_min=1.5)[1]
    sn = noise_sigma(gray)
    if pose is None:
        groups = decode_groups(cen, max_size=40 * float(np.median(radii)), mirrored=mirrored)
        rv, tv = pose_from_groups(cen, groups, target, camera)
    else:
        rv, tv = np.asarray(pose[0], float), np.asarray(pose[1], float)
    md = max_dist if max_dist is not None else 2.0 * float(np.median(radii))
    ids = match_points(cen, target, camera, rv, tv, max_dist=md)
    for _ in range(rounds):
        m = ids >= 0
        if m.sum() < 6:
            break
        rv, tv = _pose_from_points(target.lookup(ids[m]), cen[m], camera, rv, tv)
        ids = match_points(cen, target, camera, rv, tv, max_dist=md)
    m = ids >= 0
    if m.sum() < 4:
        return None
    return Detection(ids[m], cen[m], cov[m], {"method": f"stand-{method}", "sigma_n": sn,
                                              "rvec": rv.tolist(), "tvec": tv.tolist()})

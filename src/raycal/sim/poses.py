"""Board pose generators for simulated calibrations (poses ``X_cam = R X_obj + t``).

Every generator works through the camera's back projection, so it serves central and
non-central cameras alike: a board is placed by choosing an *aim pixel* ``q`` in the camera's
valid image, walking a distance ``ρ`` along its ray ``L(q)`` (from the ray's foot point
relative to the model origin, which for a catadioptric preset is close to its caustic centre)
and turning the board to face back along the ray, then tilting it by a random angle up to
``max_tilt`` and rotating it in its plane at random.

* :func:`hemispheres` — 000 §5.1.3.1: boards on (hemi)spheres of several radii around the
  camera, directions spread over the whole field of view (aim pixels uniform over the valid
  image). For a ring-shaped catadioptric image the same construction puts the boards on rings
  around the camera (000 L3094); :func:`rings` is that case with elevation read from the image.
* :func:`with_coverage` — add boards until every valid pixel of a coarse grid is covered by at
  least ``k`` boards, aiming each new board at the least-covered region (000 L3058, L3090).
* :func:`virtual_plane_set` — one large "virtual image plane" board covering a large image area
  (000 §5.1.3, L1606), then further boards aimed inside its image region.
* Near-parallel boards are rejected: a new board whose normal is within ``min_angle_deg`` of an
  accepted board's normal *and* whose plane offset is within ``min_offset`` is skipped (parallel
  planes make the linear calibration singular, 000 L2391).

All generators are deterministic for a given ``seed`` (numpy ``default_rng``).
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError
from ..geometry import plucker, so3


def board_centre(target) -> np.ndarray:
    P = np.asarray(target.points, dtype=np.float64)
    return 0.5 * (P.min(0) + P.max(0))


def valid_grid(camera, step: float | None = None):
    """Pixel centres of a coarse grid (≈ 40 × 30 cells) that the camera can back-project."""
    w, h = camera.image_size
    step = step or max(w, h) / 40.0
    xs = np.arange(step / 2, w, step) - 0.5
    ys = np.arange(step / 2, h, step) - 0.5
    X, Y = np.meshgrid(xs, ys)
    q = np.stack([X.ravel(), Y.ravel()], -1)
    L = camera.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    return q[ok], L[ok], step


def pose_on_ray(L, rho, target, tilt_rad=0.0, tilt_dir=0.0, spin=0.0):
    """The pose that puts the board centre at distance ``rho`` along line ``L`` (from its foot
    point), its normal pointing back along the ray, tilted by ``tilt_rad`` about an in-plane
    axis at angle ``tilt_dir`` and spun by ``spin`` about the normal. Returns ``(rvec, tvec)``."""
    d = L[:3] / np.linalg.norm(L[:3])
    C = plucker.foot_point(L) + rho * d
    # board z axis (object normal) along the viewing direction: the camera looks at its front
    ez = d
    a = np.array([1.0, 0.0, 0.0]) if abs(ez[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ex = np.cross(a, ez); ex /= np.linalg.norm(ex)
    ey = np.cross(ez, ex)
    R0 = np.stack([ex, ey, ez], -1)
    axis = np.cos(tilt_dir) * ex + np.sin(tilt_dir) * ey
    Rt = so3.exp(axis * tilt_rad)
    Rs = so3.exp(np.array([0.0, 0.0, spin]))
    R = Rt @ R0 @ Rs
    c_obj = board_centre(target)
    t = C - R @ c_obj
    return so3.log(R), t


def _normal_offset(rvec, tvec):
    R = so3.exp(rvec)
    n = R[:, 2]
    return n, float(n @ tvec)


class _Accept:
    """Board acceptance: enough visible points, not near-parallel to an accepted board."""

    def __init__(self, camera, target, min_visible, min_angle_deg, min_offset):
        self.camera, self.target = camera, target
        self.min_visible = min_visible
        self.cos_min = np.cos(np.radians(min_angle_deg))
        self.min_offset = min_offset
        self.planes = []

    def visible(self, rvec, tvec):
        R = so3.exp(rvec)
        X = np.asarray(self.target.points) @ R.T + tvec
        uv = self.camera.project(X)
        ok = np.all(np.isfinite(uv), -1) & self.camera.in_image(uv)
        return ok

    def visible_fraction(self, poses, sample: bool = False) -> np.ndarray:
        """Fraction of target points inside the image for each pose ``(B, 6)`` (one batched
        projection: ray-traced cameras pay their per-call overhead once). ``sample``: estimate
        it from ≤ 25 points (the bounding-box corners and an even subset) as a cheap pre-filter."""
        poses = np.atleast_2d(poses)
        R = so3.exp(poses[:, :3])
        pts = np.asarray(self.target.points)
        if sample and len(pts) > 25:
            lo, hi = pts.min(0), pts.max(0)
            corner_idx = [int(np.argmin(np.linalg.norm(pts - c, axis=-1)))
                          for c in (lo, hi, [lo[0], hi[1], 0], [hi[0], lo[1], 0])]
            idx = np.unique(np.concatenate([corner_idx, np.linspace(0, len(pts) - 1, 21).astype(int)]))
            pts = pts[idx]
        X = np.einsum("bij,nj->bni", R, pts) + poses[:, None, 3:]
        uv = self.camera.project(X.reshape(-1, 3)).reshape(len(poses), -1, 2)
        ok = np.all(np.isfinite(uv), -1) & self.camera.in_image(uv)
        return ok.mean(-1)

    def __call__(self, rvec, tvec, frac=None) -> bool:
        if frac is None:
            frac = self.visible(rvec, tvec).mean()
        if frac < self.min_visible:
            return False
        n, off = _normal_offset(rvec, tvec)
        for n2, off2 in self.planes:
            if abs(n @ n2) > self.cos_min and abs(off - off2) < self.min_offset:
                return False
        self.planes.append((n, off))
        return True


def hemispheres(camera, target, n: int, radii=(0.5, 0.7, 0.94), *, max_tilt_deg: float = 40.0,
                min_visible: float = 1.0, min_angle_deg: float = 3.0, min_offset: float = 0.05,
                seed: int = 0, max_tries: int | None = None, aim=None, allow_fewer: bool = False):
    """``n`` board poses on spheres of the given radii (cycled) around the camera origin, aimed
    at pixels drawn uniformly over the valid image (or from ``aim``, an ``(M, 2)`` pixel pool).
    ``min_visible``: fraction of the board's points that must project into the image.
    Returns ``(V, 6)`` rows ``[rvec | tvec]`` (with ``allow_fewer``, possibly fewer than ``n``
    instead of raising)."""
    rng = np.random.default_rng(seed)
    q, L, _ = valid_grid(camera)
    if aim is not None:
        q = np.asarray(aim, dtype=np.float64)
        L = camera.backproject(q)
        ok = np.all(np.isfinite(L), -1)
        q, L = q[ok], L[ok]
    if len(q) == 0:
        raise DegenerateError("pose generator: the camera has no valid pixels")
    acc = _Accept(camera, target, min_visible, min_angle_deg, min_offset)
    out = []
    tries = 0
    max_tries = max_tries or 200 * n
    radii = list(radii)
    batch = 16
    while len(out) < n and tries < max_tries:
        cands = []
        for b in range(batch):
            k = rng.integers(len(q))
            rho = radii[(len(out) + b) % len(radii)] * rng.uniform(0.95, 1.05)
            tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform())
            rv, tv = pose_on_ray(L[k], rho, target, tilt, rng.uniform(0, 2 * np.pi), rng.uniform(-np.pi, np.pi))
            cands.append(np.concatenate([rv, tv]))
        cands = np.array(cands)
        frac = acc.visible_fraction(cands, sample=True)
        keep = frac >= min(min_visible, 1.0) - 0.15 if min_visible < 1.0 else frac >= 1.0
        tries += len(cands) - int(keep.sum())
        if keep.any():
            cands = cands[keep]
            frac = acc.visible_fraction(cands)
            for c, f in zip(cands, frac):
                tries += 1
                if len(out) < n and acc(c[:3], c[3:], f):
                    out.append(c)
    if len(out) < n and not allow_fewer:
        raise DegenerateError(f"pose generator: only {len(out)} of {n} boards fit the camera's view "
                              f"after {tries} tries; use a smaller board, other radii or fewer views")
    return np.array(out).reshape(-1, 6)


def rings(camera, target, n: int, radii=(0.75, 0.97, 1.19), **kw):
    """Boards on rings around a catadioptric camera (000 L3094): :func:`hemispheres` aimed at
    the camera's ring-shaped valid image, whose pixels look out sideways."""
    return hemispheres(camera, target, n, radii, **kw)


def coverage(camera, target, poses, grid=None) -> np.ndarray:
    """How many boards cover each pixel of ``grid`` (default :func:`valid_grid`): the pixel's
    ray hits the board's rectangle of points (front side)."""
    if grid is None:
        q, L, _ = valid_grid(camera)
    else:
        q = np.asarray(grid, dtype=np.float64)
        L = camera.backproject(q)
    P = np.asarray(target.points)
    lo, hi = P.min(0), P.max(0)
    cnt = np.zeros(len(q), np.int64)
    for p in np.atleast_2d(poses):
        R = so3.exp(p[:3]); t = p[3:]
        v = R[:, 2]
        X = plucker.intersect_plane(L, np.concatenate([v, [-v @ t]]))
        fwd = np.sum((X - plucker.foot_point(L)) * L[:, :3], -1) > 0
        Xo = (X - t) @ R
        inside = fwd & (Xo[:, 0] >= lo[0]) & (Xo[:, 0] <= hi[0]) & (Xo[:, 1] >= lo[1]) & (Xo[:, 1] <= hi[1])
        cnt += inside
    return cnt


def with_coverage(camera, target, k: int = 3, radii=(0.5, 0.7, 0.94), *, max_views: int = 300,
                  start=None, seed: int = 0, batch: int = 4, **kw):
    """Add boards (aimed at the least-covered grid pixels) until every valid grid pixel is seen
    by at least ``k`` boards or ``max_views`` is reached. Returns ``(poses, counts)``."""
    rng = np.random.default_rng(seed)
    q, _, _ = valid_grid(camera)
    poses = np.zeros((0, 6)) if start is None else np.atleast_2d(start)
    cnt = coverage(camera, target, poses, q) if len(poses) else np.zeros(len(q), np.int64)
    it = 0
    while cnt.min() < k and len(poses) < max_views:
        need = q[cnt == cnt.min()]
        new = hemispheres(camera, target, min(batch, max_views - len(poses)), radii,
                          seed=int(rng.integers(2 ** 31)), aim=need, min_visible=kw.pop("min_visible", 0.25), **kw)
        poses = np.concatenate([poses, new])
        cnt = cnt + coverage(camera, target, new, q)
        it += 1
    return poses, cnt


def virtual_plane_set(camera, big_target, target, n: int, *, distance: float | None = None,
                      radii=(0.5, 0.7), seed: int = 0, **kw):
    """One large board (the virtual image plane, 000 §5.1.3) facing the camera along the ray of
    the image centre (or of the valid pixel nearest to it), at ``distance`` (default: where it
    spans ≈ 80 % of the image width), then ``n`` further boards of
    ``target`` aimed at pixels inside the big board's image region. Returns
    ``(big_pose (6,), poses (n, 6))``."""
    q, L, _ = valid_grid(camera)
    w, h = camera.image_size
    k = int(np.argmin(np.hypot(q[:, 0] - (w - 1) / 2, q[:, 1] - (h - 1) / 2)))
    P = np.asarray(big_target.points)
    size = float(P[:, 0].max() - P[:, 0].min())
    if distance is None:
        # the board's width spans ≈ 80 % of the image width (angle between two rays)
        e = np.array([[0.0, 0.0], [0.4 * w, 0.0]]) + q[k]
        Ls = camera.backproject(e)
        ang = np.arccos(np.clip(Ls[0, :3] @ Ls[1, :3], -1, 1)) * 2
        distance = size / 2 / np.tan(max(ang, 1e-3) / 2) if np.isfinite(ang) else 1.0
    rv, tv = pose_on_ray(L[k], distance, big_target)
    big = np.concatenate([rv, tv])
    inside = coverage(camera, big_target, big[None], q) > 0
    aim = q[inside]
    if len(aim) == 0:
        raise DegenerateError("virtual plane: the big board is not visible")
    rest = hemispheres(camera, target, n, radii, aim=aim, seed=seed, min_visible=kw.pop("min_visible", 0.8), **kw)
    return big, rest


def balanced(camera, target, n: int, radii=(0.5, 0.7, 0.94), *, first: float = 0.5,
             edge_visible: float = 0.5, seed: int = 0, batch: int = 4, **kw):
    """Exactly ``n`` boards with even image coverage (000 L3090: every pixel seen by several
    boards): the first ``first · n`` on :func:`hemispheres` (fully visible, aimed anywhere), the
    rest aimed in batches at the grid pixels with the lowest coverage so far, accepting boards
    that are at least ``edge_visible`` inside the image (so the image border gets covered).
    Returns ``(V, 6)``."""
    rng = np.random.default_rng(seed)
    q, _, _ = valid_grid(camera)
    n0 = max(1, int(round(first * n)))
    P = hemispheres(camera, target, n0, radii, seed=int(rng.integers(2 ** 31)), allow_fewer=True,
                    max_tries=100 * n0, **kw)
    cnt = coverage(camera, target, P, q) if len(P) else np.zeros(len(q), np.int64)
    kw = dict(kw)
    kw.pop("min_visible", None)
    while len(P) < n:
        lo = cnt.min()
        need = q[cnt <= lo + 0]
        if len(need) < 8:
            need = q[cnt <= np.partition(cnt, 7)[7]]
        m = min(batch, n - len(P))
        try:
            new = hemispheres(camera, target, m, radii, seed=int(rng.integers(2 ** 31)), aim=need,
                              min_visible=edge_visible, max_tries=60 * m, **kw)
        except DegenerateError:
            # the least-covered pixels cannot host a board: widen the pool
            need = q[cnt <= np.percentile(cnt, 30)]
            new = hemispheres(camera, target, m, radii, seed=int(rng.integers(2 ** 31)), aim=need,
                              min_visible=edge_visible, **kw)
        P = np.concatenate([P, new])
        cnt = cnt + coverage(camera, target, new, q)
    return P

"""3-D test stands for single-shot calibration (001 §2.5, §6.3; brief §3.3) and their markers.

Both stands are :class:`~raycal.observations.Target` objects of kind ``points`` in the *stand
frame*, whose origin is the camera fixture (001 L858–860): a camera mounted in the fixture sits at
the origin looking along +z, so the stand pose is the identity up to the mounting tolerance
(:func:`mounting_pose`). Extra keys of the target (kept in observation files):

* ``radius`` — marker radius (m); ``normals`` — each marker's unit normal (facing the fixture);
* ``point_sets`` — general control points in sets of 4 (001 L1836): ``[[ids], ...]``;
* ``groups`` — coded point groups in the format of :mod:`raycal.targets.coded` (``[{"code",
  "ids"}, ...]``, four dots each whose barycentric geometry names the code); the perspective
  stand carries two per plate (the thesis's "coded point groups in sets of 8", 001 L1836);
* ``ring_codes`` — per marker a 12-bit ring code (its id with a start bit) for ring-coded
  markers; :func:`render_stand` draws the ring around the dot with ``coded=True``.

Appearance: as :mod:`raycal.targets` — dark dots on white; ``render_stand(..., active=True)``
draws bright dots on black instead (the active/retro-reflective points of 001 L829, L1867).

**Multi-plane perspective stand** (ME4P2, 001 L1812–1841; Table 6.4: z1 = 1000 mm,
h = 240 mm, x1 = 400…500 mm): ``planes`` vertical plates at depths ``z1 + k·h/(planes−1)``
staggered sideways like steps, each carrying a grid of markers; the thesis gives no point count
(brief D18), so the default (5 plates × 5 × 5 markers + two 4-dot coded groups each: 165 points) is our choice.

**Spherical-helix fisheye stand** (ME4E3, 001 L1856–1874): 215 points on a spherical spiral
around the camera covering polar angles up to ``theta_end`` (default 110°, beyond the NRC's
96° half-HFOV so that the image corners are covered, not extrapolated), their distance modulated
along the spiral between 0.25 m and 0.70 m (the truncated-icosahedron facets are approximated by a
smooth radius modulation), ten of them replaced by coded groups. The thesis gives the GSD at
0.37 m and 0.5 m but not the stand's depth range (brief D18); the range is our choice, made by
the pre-analysis (:func:`raycal.analysis.design.predict`): depth variation decouples the principal
point from the camera's rotation, and at 50 µm stand σ the thesis's 0.37–0.5 m would leave
≈ 0.16 px mean projection σ where 0.25–0.70 m gives ≈ 0.05 px (BENCHMARKS.md, stand design).
≥ 150 markers are visible to the NRC fisheye preset (tested).
"""
from __future__ import annotations

import numpy as np

from ..geometry import plucker, so3
from ..observations import Target
from ..targets.visibility import marker_normals, visible_markers  # noqa: F401  (re-exported)
from .rendered import RenderResult


def _ring_code(i: int, bits: int = 12) -> int:
    """A ring code for id ``i``: a start bit, then the id; the start bit makes rotations of the
    ring distinguishable (bit 0 always set, bit 1 always clear)."""
    return (1 | ((i & ((1 << (bits - 2)) - 1)) << 2)) & ((1 << bits) - 1)


def _finish(name, P, N, radius, groups=None):
    ids = np.arange(len(P), dtype=np.int64)
    sets = [ids[k:k + 4].tolist() for k in range(0, len(P), 4)]
    extra = {"radius": float(radius), "normals": np.asarray(N).tolist(), "point_sets": sets,
             "ring_codes": [_ring_code(int(i)) for i in ids]}
    if groups:
        extra["groups"] = groups
    return Target(name, "points", ids, np.asarray(P, dtype=np.float64), extra)


def multi_plane_stand(planes: int = 5, cols: int = 5, rows: int = 5, spacing: float = 0.045,
                      z1: float = 1.0, h: float = 0.24, x1: float = 0.45, radius: float = 0.004,
                      name: str = "stand") -> Target:
    """The multi-plane perspective stand (see the module docstring). Plate ``k`` is centred at
    ``x = (k − (planes−1)/2) · 2 x1/(planes−1)`` … scaled so the outer plates sit at ``±x1``,
    depth ``z1 + h k/(planes − 1)``; every plate faces the fixture (normal −z). Each plate adds two
    coded groups (:mod:`raycal.targets.coded`, 8 dots) below its grid. Plates do not overlap in a centred
    camera's image (occlusion between plates is not modelled)."""
    P, N, coded = [], [], []
    for k in range(planes):
        xc = 0.0 if planes == 1 else (-x1 + 2 * x1 * k / (planes - 1))
        z = z1 + (h * k / (planes - 1) if planes > 1 else 0.0)
        yc = 0.05 * ((k % 2) * 2 - 1)
        start = len(P)
        for r in range(rows):
            for c in range(cols):
                P.append([xc + (c - (cols - 1) / 2) * spacing, yc + (r - (rows - 1) / 2) * spacing, z])
                N.append([0.0, 0.0, -1.0])
        # two coded groups (raycal.targets.coded, codes 2k and 2k+1) below the plate's grid
        from ..targets.coded import coded_group_points
        gy = yc + ((rows - 1) / 2 + 1.3) * spacing
        for j, code in enumerate((2 * k, 2 * k + 1)):
            q = coded_group_points(code % 10, 1.5 * spacing)
            ox = xc + (j - 0.5) * 1.8 * spacing - 0.75 * spacing
            oy = gy + (0.0 if code % 2 == 0 else 1.3 * spacing)
            ids = []
            for u, v in q:
                ids.append(len(P))
                P.append([ox + u, oy + v, z])
                N.append([0.0, 0.0, -1.0])
            coded.append({"code": int(code % 10), "ids": ids})
    return _finish(name, np.array(P), np.array(N), radius, coded)


def _helix(n, te, r_min, r_max):
    k = np.arange(n) + 0.5
    cos_t = 1 - (1 - np.cos(te)) * k / n                  # equal-area steps on the cap
    th = np.arccos(cos_t)
    # one continuous helix (Saff–Kuijlaars): φ_k = φ_{k−1} + 3.6 / (√n_eq sin θ_k), n_eq the
    # number of points on the full sphere at this density
    n_eq = n * 2 / (1 - np.cos(te))
    phi = np.cumsum(3.6 / (np.sqrt(n_eq) * np.maximum(np.sin(th), 1e-3)))
    phi -= phi[0]
    rr = 0.5 * (r_min + r_max) + 0.5 * (r_max - r_min) * np.cos(5 * phi) * np.sin(th)
    d = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], -1)
    return rr[:, None] * d


def tiled_plane_stand(hfov_deg: float = 50.0, vfov_deg: float = 29.0, tiles=(5, 3), planes: int = 5,
                      z1: float = 2.0, h: float = 4.0, step_deg: float = 2.0,
                      radius_deg: float = 0.35, group_deg: float = 4.0, margin_deg: float = 1.0,
                      name: str = "stand") -> Target:
    """A multi-plane stand that fills a perspective camera's field of view (``hfov × vfov``, the
    MPC's ≈ 45–50° × 25–29°, 001 Table 6.1): the field is cut into ``tiles = (cols, rows)``
    angular tiles, each a fronto-parallel plate at one of ``planes`` depths ``z1 … z1 + h``,
    neighbouring tiles at different depths (depth index ``(i + 2 j) mod planes``), so that every
    part of the image sees the depth variation that separates focal length from distance (001
    §6.2.3). Markers lie on a grid of constant angular spacing ``step_deg`` (uniform image
    density), their radius ``radius_deg`` of arc at ``z1``; the first ten tiles carry a coded
    group (triangle side ``group_deg`` of arc) at their centre with the decoder's clear zone.

    The depth layout is the pre-analysis's choice (:func:`raycal.analysis.design.predict`, brief
    D18: the thesis gives no layout): with 50 µm stand σ and 0.02 px marker σ the geometry of 001
    Table 6.4 (plates at 1.0–1.24 m beside each other) predicts ≈ 0.4 px mean projection σ for the
    Tschebycheff model, tiles at 1.5–3.5 m 0.09 px and at 2–6 m 0.07 px (BENCHMARKS.md, stand
    design); the MPC's depth of field starts at 1.5 m (001 Table 6.1)."""
    from ..targets.coded import coded_group_points
    ax = np.radians(hfov_deg / 2 + margin_deg)
    ay = np.radians(vfov_deg / 2 + margin_deg)
    nc, nr = tiles
    step = np.radians(step_deg)
    P, N, coded = [], [], []
    code = 0
    for j in range(nr):
        for i in range(nc):
            z = z1 + h * ((i + 2 * j) % planes) / max(planes - 1, 1)
            a0, a1 = -ax + 2 * ax * i / nc, -ax + 2 * ax * (i + 1) / nc      # tile (angles)
            b0, b1 = -ay + 2 * ay * j / nr, -ay + 2 * ay * (j + 1) / nr
            ca, cb = np.arange(a0 + step / 2, a1, step), np.arange(b0 + step / 2, b1, step)
            cen = np.array([np.tan(0.5 * (a0 + a1)), np.tan(0.5 * (b0 + b1))]) * z
            gs = z * np.tan(np.radians(group_deg))
            grouped = code < 10
            for bb in cb:
                for aa in ca:
                    q = np.array([np.tan(aa), np.tan(bb)]) * z
                    if grouped and np.linalg.norm(q - cen) < 1.1 * gs:   # decoder: 1.3 × 0.6 gs
                        continue
                    P.append([q[0], q[1], z])
                    N.append([0.0, 0.0, -1.0])
            if grouped:
                g = coded_group_points(code, gs)
                g = g - g[:3].mean(0) + cen
                ids = []
                for u, v in g:
                    ids.append(len(P))
                    P.append([u, v, z])
                    N.append([0.0, 0.0, -1.0])
                coded.append({"code": int(code), "ids": ids})
                code += 1
    rad = float(z1 * np.tan(np.radians(radius_deg)))
    return _finish(name, np.array(P), np.array(N), rad, coded)


#: polar angles (deg) of the helix stand's coded groups, two opposite azimuths per ring
HELIX_GROUP_THETA = (8.0, 30.0, 52.0, 72.0, 88.0)


def spherical_helix_stand(n: int = 215, theta_end_deg: float = 110.0, r_min: float = 0.25,
                          r_max: float = 0.70, radius: float = 0.004, groups: bool = True,
                          group_size: float = 0.065, name: str = "stand") -> Target:
    """The spherical-helix fisheye stand: ``n`` points in all on a spiral of equal area spacing
    (Saff–Kuijlaars on the cap ``θ ≤ theta_end``), radius modulated between ``r_min`` and
    ``r_max``; normals face the fixture. With ``groups`` ten coded groups
    (:mod:`raycal.targets.coded`, triangle side ``group_size``) replace the helix points around ten
    directions spread over the cap (:data:`HELIX_GROUP_THETA`), each in the plane facing the
    fixture, with the decoder's clear zone kept free; the helix is made denser so that the total
    stays ``n`` (the thesis's 215, 001 L1865)."""
    from ..targets.coded import coded_group_points
    te = np.radians(theta_end_deg)
    if not groups:
        P = _helix(n, te, r_min, r_max)
        return _finish(name, P, -P / np.linalg.norm(P, axis=1, keepdims=True), radius)
    dirs = []
    for j, t in enumerate(HELIX_GROUP_THETA):
        for az in (0.0, np.pi):
            a = az + j * np.radians(72.0)
            th = np.radians(t)
            dirs.append([np.sin(th) * np.cos(a), np.sin(th) * np.sin(a), np.cos(th)])
    dirs = np.array(dirs)
    # clear zone: the decoder wants no other dot within 1.3× the group radius; keep 2× as margin
    clear = 2.0 * group_size
    m = n
    for _ in range(50):
        H = _helix(m, te, r_min, r_max)
        Hd = H / np.linalg.norm(H, axis=1, keepdims=True)
        rm = 0.5 * (r_min + r_max)
        keep = np.all(np.linalg.norm(Hd[:, None] * rm - dirs[None] * rm, axis=-1) > clear, axis=1)
        if keep.sum() + 4 * len(dirs) >= n:
            break
        m += n - int(keep.sum()) - 4 * len(dirs)
    H = H[keep][: n - 4 * len(dirs)]
    P = [H]
    glist = []
    nid = len(H)
    rm = 0.5 * (r_min + r_max)
    for code, d in enumerate(dirs):
        c = d * rm
        u = np.cross([0.0, 0.0, 1.0], d) if abs(d[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        q = coded_group_points(code, group_size)
        q = q - q[:3].mean(0)                 # centre the triangle on the direction
        P.append(c + q[:, :1] * u + q[:, 1:] * v)
        glist.append({"code": int(code), "ids": list(range(nid, nid + 4))})
        nid += 4
    P = np.vstack(P)
    return _finish(name, P, -P / np.linalg.norm(P, axis=1, keepdims=True), radius, glist)


def mounting_pose(seed: int = 0, rot_deg: float = 0.2, trans_m: float = 0.0005) -> np.ndarray:
    """A random camera mounting in the fixture: ``[rvec | tvec]`` of ``X_cam = R X_stand + t``
    with rotation ≤ ``rot_deg`` and translation ≤ ``trans_m`` per axis."""
    rng = np.random.default_rng(seed)
    r = np.radians(rot_deg) * rng.uniform(-1, 1, 3)
    t = trans_m * rng.uniform(-1, 1, 3)
    return np.concatenate([r, t])




def render_stand(camera, target, pose, *, supersample: int = 6, coded: bool = False,
                 active: bool = False, blur_sigma: float = 0.0, noise_sigma: float = 0.0, seed: int = 0):
    """Render the stand's markers through any camera: dark discs on white (the shared target
    appearance) or, with ``active``, bright discs on black (001 L829, L1867); ``coded``: with a
    12-sector ring code (``ring_codes``) between 1.6 and 2.4 radii. Each marker is ray-cast in the pixel box around its image
    (exact rays at the pixel corners, ``supersample²`` interpolated samples per pixel). Returns a :class:`raycal.sim.rendered.RenderResult`
    whose ``ids``/``pixels`` are the visible markers' exact centre projections."""
    w, h = camera.image_size
    background, bright = (0.08, 0.92) if active else (0.88, 0.12)
    img = np.full((h, w), background)
    cover = np.zeros((h, w), bool)
    R = so3.exp(np.asarray(pose[:3])); t = np.asarray(pose[3:])
    X = np.asarray(target.points) @ R.T + t
    Nn = marker_normals(target, pose)
    rad = float(target.extra.get("radius", 0.004))
    outer = 2.4 * rad if coded else rad
    vis = visible_markers(camera, target, pose)
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    for i in np.nonzero(vis)[0]:
        n = Nn[i]
        a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0]); a /= np.linalg.norm(a)
        b = np.cross(n, a)
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        rim = X[i] + outer * 1.05 * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
        uv = camera.project(rim)
        if not np.all(np.isfinite(uv)):
            continue
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, w - 1), min(y1, h - 1)
        if x1 < x0 or y1 < y0:
            continue
        # exact rays on the pixel-corner lattice of the box, marker-plane coordinates of the
        # sub-samples by bilinear interpolation (the map is smooth at this scale)
        lx = np.arange(x0, x1 + 2) - 0.5
        ly = np.arange(y0, y1 + 2) - 0.5
        LX, LY = np.meshgrid(lx, ly)
        L = camera.backproject(np.stack([LX.ravel(), LY.ravel()], -1))
        Pp = plucker.intersect_plane(L, np.concatenate([n, [-n @ X[i]]]))
        v = Pp - X[i]
        U = np.stack([v @ a, v @ b], -1).reshape(LX.shape + (2,))
        fx = (np.arange(x1 - x0 + 1)[:, None] + 0.5 + off).ravel()
        fy = (np.arange(y1 - y0 + 1)[:, None] + 0.5 + off).ravel()
        ix = np.minimum(np.floor(fx).astype(int), x1 - x0)
        iy = np.minimum(np.floor(fy).astype(int), y1 - y0)
        ax_ = (fx - ix)[None, :, None]
        ay_ = (fy - iy)[:, None, None]
        Ui = ((1 - ay_) * ((1 - ax_) * U[iy][:, ix] + ax_ * U[iy][:, ix + 1])
              + ay_ * ((1 - ax_) * U[iy + 1][:, ix] + ax_ * U[iy + 1][:, ix + 1]))
        u1, u2 = Ui[..., 0].ravel(), Ui[..., 1].ravel()
        xs, ys = fx, fy
        r = np.hypot(u1, u2)
        val = np.where(r <= rad, 1.0, 0.0)
        if coded:
            code = int(target.extra["ring_codes"][i])
            sector = (np.floor((np.arctan2(u2, u1) % (2 * np.pi)) / (2 * np.pi) * 12).astype(int)) % 12
            bit = (code >> sector) & 1
            val = np.where((r >= 1.6 * rad) & (r <= 2.4 * rad) & (bit == 1), 1.0, val)
        val = np.nan_to_num(val).reshape(len(ys) // supersample, supersample, len(xs) // supersample, supersample)
        frac = val.mean(axis=(1, 3))
        patch = img[y0:y1 + 1, x0:x1 + 1]
        mark = background + (bright - background) * frac
        img[y0:y1 + 1, x0:x1 + 1] = np.maximum(patch, mark) if active else np.minimum(patch, mark)
        cover[y0:y1 + 1, x0:x1 + 1] |= frac > 0
    if blur_sigma > 0:
        import cv2
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=blur_sigma, sigmaY=blur_sigma)
    img = img * 255.0
    if noise_sigma > 0:
        img = img + np.random.default_rng(seed).normal(0, noise_sigma, img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    uvc = camera.project(X[vis])
    return RenderResult(image, np.asarray(target.ids)[vis], uvc, cover)


STANDS = {"helix": spherical_helix_stand, "multiplane": tiled_plane_stand}


def measured_stand(stand: Target, sigma: float, seed: int = 0) -> Target:
    """The stand as its measurement knows it: every coordinate with independent N(0, σ²) error
    (the thesis's stands are measured to ≈ 50 µm, 001 L1839, L1874) and that σ as its covariance."""
    rng = np.random.default_rng(seed)
    P = np.asarray(stand.points) + (rng.normal(0.0, sigma, np.shape(stand.points)) if sigma > 0 else 0.0)
    cov = (np.eye(3) * float(sigma) ** 2)[None].repeat(len(P), 0)
    return Target(stand.name, stand.kind, np.asarray(stand.ids), P,
                  dict(stand.extra, point_cov=cov.tolist()))


def simulate_stand(camera, kind: str = "helix", *, seed: int = 0, mount_tolerance=(0.5, 0.2),
                   stand_sigma: float = 5e-5, noise=None, images: bool = False, render_kw=None):
    """One single shot of a test stand: the true stand (``kind``: ``helix`` or ``multiplane``),
    its measured coordinates (``stand_sigma`` m), a random mounting of the camera in the fixture
    within ``mount_tolerance = (mm, deg)`` per axis, the exact (or ``noise``-perturbed)
    observations of the visible markers and, with ``images``, the rendered image.

    Returns ``(true_stand, measured_stand, pose, observations, truth, image)``; the observations
    refer to the measured stand (what a user's stand file holds)."""
    from ..errors import InputError
    from .observe import observe
    if kind not in STANDS:
        raise InputError(f"unknown stand {kind!r}; stands: {', '.join(STANDS)}")
    mm, deg = mount_tolerance
    if mm < 0 or deg < 0:
        raise InputError("--mount-tolerance must be non-negative MM,DEG")
    rng = np.random.default_rng(seed)
    true = STANDS[kind]()
    meas = measured_stand(true, stand_sigma, seed=int(rng.integers(2 ** 31)))
    pose = mounting_pose(int(rng.integers(2 ** 31)), rot_deg=deg, trans_m=mm * 1e-3)
    vis = visible_markers(camera, true, pose, whole=True)
    sub = Target(true.name, true.kind, np.asarray(true.ids)[vis], np.asarray(true.points)[vis], {})
    obs, truth = observe(camera, sub, pose[None], noise=noise, seed=int(rng.integers(2 ** 31)),
                         image_names=["stand.png"], min_points=1,
                         source=f"raycal simulate --stand {kind} (seed {seed})")
    obs.targets = {meas.name: meas}
    image = None
    if images:
        kw = {"blur_sigma": 0.8, "noise_sigma": 2.0}
        kw.update(render_kw or {})
        image = render_stand(camera, true, pose, seed=int(rng.integers(2 ** 31)), **kw).image
    return true, meas, pose, obs, truth, image

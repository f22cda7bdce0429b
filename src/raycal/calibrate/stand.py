"""Single-shot calibration on a 3-D test stand (001 §2.5, §4.4, §6.3).

One image of a fixed field of circular markers with known 3-D coordinates (a ``raycal-stand/1``
file, :mod:`raycal.targets.standfile`) calibrates a camera: spatial resection with
self-calibration (001 L827), then optionally the free-function refinement.

1. **Markers** (:func:`raycal.detect.coded.measure_dots`): every dark blob's centre with its
   covariance.
2. **Identification**: the coded groups are read from the image alone (affine-invariant
   barycentric codes, :func:`raycal.detect.coded.decode_groups`); their points give an
   *identification camera* (``kannala-brandt``) fitted with the camera at the fixture's nominal
   pose — the fixture holds it to a fraction of a degree, and with the pose known a few groups
   determine the intrinsics; a group the others contradict is dropped. Every stand point
   projected near the identified dots is assigned to the detected dot that is its unambiguous
   mutual nearest neighbour within a fraction of the local dot spacing (001 L843–850: minimum
   distance between measured and projected control points); the camera is refitted with all
   matches and the identified region grows round by round until nothing changes.
3. **Resection with self-calibration** of the requested model on all identified points (pose
   free), started from the identification camera fitted to the requested family on the markers'
   rays. The stand's measured point covariance ``Σ_X`` enters as an equivalent image covariance
   ``Σ_px + J_X Σ_X J_Xᵀ`` (the Gauss–Helmert weighting of a point observed with error in both
   image and object space, linearised with the identification camera), so parameter σ are
   honest.
4. ``NAME+ff``: the free-function refinement of the result (001 ch. 4) where the model-error
   test finds systematic error (:mod:`.freefunction.gate`, as for boards).

The view's pose ``T_cam_stand`` is the camera's alignment in the fixture frame (001 L860, L1892);
it is returned with its covariance and written into the model's metadata.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry import so3
from ..observations import Observations, View

#: model of the bootstrap camera (any field of view up to ≈ 200°, 8 parameters)
BOOTSTRAP_MODEL = "kannala-brandt"
#: a projection matches a dot only within this fraction of the dot's nearest-neighbour distance
MATCH_FRACTION = 0.3
#: a round identifies dots only within this many dot spacings of dots already identified
GROW_SPACINGS = 3.0
MIN_GROUPS = 2
#: the bootstrap fit of the coded groups alone must reach this RMS; above it a group is a chance
#: configuration of plain dots (the groups' points are measured to ≪ 1 px)
GROUP_REJECT_PX = 2.0


@dataclass
class StandResult:
    """Outcome of :func:`calibrate_stand`."""
    model: object                  # the calibrated camera model (metadata: alignment)
    calibration: object            # the CalibrationResult of the final adjustment
    observations: Observations     # identified points: one view per input
    pose: np.ndarray               # (V, 6) T_cam_stand per input view
    pose_cov: np.ndarray | None    # (V, 6, 6)
    detected: list                 # dots measured per view
    identified: list               # dots identified per view
    rejected: int                  # identified points the adjustment rejected
    seconds: float
    info: dict = field(default_factory=dict)

    def alignment(self, view: int = 0) -> dict:
        """The camera's pose in the fixture (stand) frame: rotation (deg, rotation vector of
        ``R_stand_cam``) and position of the projection centre (mm), with σ."""
        p = self.pose[view]
        R = so3.exp(p[:3])
        c = -R.T @ p[3:]
        out = {"T_cam_stand": {"rvec": p[:3].tolist(), "tvec_m": p[3:].tolist()},
               "camera_position_mm": (1e3 * c).tolist(),
               "camera_rotation_deg": np.degrees(so3.log(R.T)).tolist()}
        if self.pose_cov is not None and np.all(np.isfinite(self.pose_cov[view])):
            C = self.pose_cov[view]
            # c = −Rᵀ t: σ from the first-order propagation over (r, t)
            J = np.zeros((3, 6))
            h = 1e-7
            for k in range(6):
                dp = np.zeros(6)
                dp[k] = h
                q = p + dp
                J[:, k] = (-so3.exp(q[:3]).T @ q[3:] - c) / h
            Cc = J @ C @ J.T
            out["sigma_position_mm"] = (1e3 * np.sqrt(np.clip(np.diag(Cc), 0, None))).tolist()
            out["sigma_rotation_deg"] = np.degrees(np.sqrt(np.clip(np.diag(C[:3, :3]), 0, None))).tolist()
        return out

    def to_json(self) -> dict:
        """The ``raycal stand calibrate --json`` object (CONVENTIONS §3)."""
        cal = self.calibration
        return {"model": self.info.get("model_name", self.model.kind), "rms_px": float(cal.rms_px),
                "points": int(cal.n_points), "identified": int(sum(self.identified)),
                "rejected": int(self.rejected), "pose": self.alignment(0),
                "seconds": float(self.seconds)}


# ------------------------------------------------------------------ identification
def _nn_spacing(dots):
    from scipy.spatial import cKDTree
    if len(dots) < 2:
        return np.full(len(dots), np.inf)
    d, _ = cKDTree(dots).query(dots, k=2)
    return d[:, 1]


def _match(dots, spacing, uv, ids, known=None):
    """Ids for the dots: a dot takes the id of the nearest projected stand point when that
    projection is within :data:`MATCH_FRACTION` of the dot's nearest-neighbour distance, the two
    are mutual nearest neighbours, and the second-nearest projection is at least twice as far (no
    ambiguity). With ``known`` (dots already identified) only projections within
    :data:`GROW_SPACINGS` dot spacings of a known dot are used: the camera is trusted where the
    identified points constrain it, and the identified region grows round by round."""
    from scipy.spatial import cKDTree
    out = np.full(len(dots), -1, np.int64)
    good = np.all(np.isfinite(uv), 1)
    if known is not None and known.any():
        reach = GROW_SPACINGS * float(np.median(spacing))
        dk, _ = cKDTree(dots[known]).query(np.where(good[:, None], uv, 0.0))
        good &= dk <= reach
    if good.sum() < 2 or not len(dots):
        return out
    uvg, idg = uv[good], ids[good]
    dist, near = cKDTree(uvg).query(dots, k=2)
    d1, d2, j = dist[:, 0], dist[:, 1], near[:, 0]
    _, back = cKDTree(dots).query(uvg[j])
    ok = (back == np.arange(len(dots))) & (d1 <= MATCH_FRACTION * spacing) & (d2 >= 2 * d1)
    out[ok] = idg[j[ok]]
    return out


def identify(dots, stand, image_size, *, pose=None, mirrored=False, max_rounds=20, name="image"):
    """``(ids, camera, info)``: ids of the detected ``dots (K, 2)`` (``−1`` unidentified), the
    identification camera (``.model``, fitted with the camera at the fixture's nominal ``pose``,
    default identity) and the groups/rounds used.

    Raises :class:`DegenerateError` when too few coded groups are read to start."""
    from ..detect.coded import decode_groups
    pose = np.zeros(6) if pose is None else np.asarray(pose, dtype=np.float64)
    spacing = _nn_spacing(dots)
    groups = decode_groups(dots, max_size=8 * float(np.median(spacing)) if len(dots) > 4 else np.inf,
                           mirrored=mirrored, deviations=True)
    gmap = {int(g["code"]): g["ids"] for g in stand.extra.get("groups", [])}
    groups = [(c, idx) for c, idx, _ in groups if c in gmap]      # best-matching codes first
    if len(groups) < MIN_GROUPS:
        raise DegenerateError(f"{name}: {len(groups)} coded group(s) of the stand read in the image, "
                              f"need at least {MIN_GROUPS} to identify the markers (check focus, "
                              "exposure and that the stand is in view)")
    ids, res, groups = _verified_groups(dots, stand, image_size, groups, gmap, name, pose)
    info = {"groups": len(groups)}
    for rnd in range(max_rounds):
        if rnd:
            res = _fit_nominal(dots, ids, stand, image_size, pose, start=res.model)
        uv = res.model.project(np.asarray(stand.points) @ so3.exp(pose[:3]).T + pose[3:])
        new = _match(dots, spacing, uv, np.asarray(stand.ids), known=ids >= 0)
        # coded-group identities are certain; keep them where the projection disagrees
        keep = ids >= 0
        new[keep] = ids[keep]
        if np.array_equal(new, ids):
            break
        ids = new
    info["rounds"] = rnd + 1
    return ids, res, info


class _RayFit:
    """A camera fitted to identified dots with the pose held at the fixture's nominal pose:
    ``model``, ``pose`` (the nominal one), ``rms_px``, ``n_points`` (dots the model projects)."""

    def __init__(self, model, pose, rms_px, n_points):
        self.model, self.pose, self.rms_px, self.n_points = model, pose, rms_px, n_points


def _fit_nominal(dots, ids, stand, image_size, pose, start=None):
    """Intrinsics of the bootstrap family from the identified dots, the camera at ``pose``
    (``T_cam_stand``; the fixture holds it to a fraction of a degree, 001 L858–860). With the
    pose known every marker's ray is known, so a handful of coded groups determine the camera —
    a free pose would trade distance against focal length on so few, clustered points."""
    from .init import fit_model_to_rays
    from ..models import registry
    m = ids >= 0
    X = stand.lookup(ids[m]) @ so3.exp(pose[:3]).T + pose[3:]
    d = X / np.linalg.norm(X, axis=1, keepdims=True)
    q = dots[m]
    if start is not None:
        from ..solver import solve
        from .init import _RayFitProblem
        prob = _RayFitProblem(start, d, q)
        lo, hi = start.bounds()
        sol = solve(prob, start.params, None, bounds=(lo, hi), loss="linear", reject=False)
        model = start.with_params(sol.g)
    else:
        c = (np.asarray(image_size, float) - 1) / 2
        th = np.arccos(np.clip(d[:, 2], -1, 1))
        r = np.linalg.norm(q - c, axis=1)
        near = th < np.radians(40)
        f = float(np.median((r / np.maximum(th, 1e-9))[near if near.sum() >= 3 else slice(None)]))
        model, _ = fit_model_to_rays(registry.get(BOOTSTRAP_MODEL), image_size, q, d, centre=c, focal=f)
    e = model.project(d) - q
    ok = np.all(np.isfinite(e), 1)
    rms = float(np.sqrt(np.mean(np.sum(e[ok] ** 2, 1)))) if ok.any() else np.inf
    return _RayFit(model, np.asarray(pose, float), rms, int(ok.sum()))


def _bootstrap(dots, stand, image_size, groups, gmap, pose):
    ids = np.full(len(dots), -1, np.int64)
    for code, idx in groups:
        ids[np.asarray(idx)] = gmap[code]
    try:
        return ids, _fit_nominal(dots, ids, stand, image_size, pose)
    except (DegenerateError, np.linalg.LinAlgError, ValueError):
        return ids, None


def _verified_groups(dots, stand, image_size, groups, gmap, name, pose):
    """Bootstrap camera from the decoded groups, dropping groups the others contradict.

    A chance configuration of plain dots can pass the decoder; one such group spoils the
    bootstrap fit of all. While the fit's RMS exceeds :data:`GROUP_REJECT_PX` (or a group point is
    unprojectable), groups are left out one at a time, the decoder's worst match first; the first
    omission that fits is taken, else the best one, and the loop repeats (≥ 3 groups remain)."""
    def bad(r, gs):                # every group point must be explained, none unprojectable
        return r is None or r.n_points < 4 * len(gs) or not r.rms_px <= GROUP_REJECT_PX

    groups = list(groups)
    ids, res = _bootstrap(dots, stand, image_size, groups, gmap, pose)
    while bad(res, groups):
        if len(groups) <= 3:
            raise DegenerateError(f"{name}: the {len(groups)} coded groups read do not agree on one "
                                  "camera (bootstrap RMS "
                                  f"{'n/a' if res is None else f'{res.rms_px:.1f} px'}); check the stand "
                                  "file against the stand in the image")
        # chance configurations match the code table worst: leave groups out from the end of
        # the decoder's ranking; the first omission that explains all others wins, else the best
        best = None
        for k in range(len(groups) - 1, -1, -1):
            trial = _bootstrap(dots, stand, image_size, groups[:k] + groups[k + 1:], gmap, pose)
            r = trial[1]
            score = np.inf if r is None or r.n_points < 4 * (len(groups) - 1) else r.rms_px
            if best is None or score < best[0]:
                best = (score, k, trial)
            if score <= GROUP_REJECT_PX:
                break
        _, k, (ids, res) = best
        groups.pop(k)
    return ids, res, groups


# ------------------------------------------------------------------ the stand's uncertainty
def equivalent_cov(model, stand, ids, pose, cov_px):
    """``Σ_px + J_X Σ_X J_Xᵀ`` per point: the stand's measured point covariance seen in the image
    (``J_X`` the projection Jacobian with respect to the stand coordinates at ``pose``)."""
    C = stand.extra.get("point_cov")
    if C is None:
        return cov_px
    C = np.asarray(C, dtype=np.float64)
    index = {int(i): k for k, i in enumerate(stand.ids)}
    Cx = C[[index[int(i)] for i in ids]]
    R = so3.exp(pose[:3])
    X = stand.lookup(ids) @ R.T + pose[3:]
    _, JP, _ = model.project(X, jacobians=True)
    J = JP @ R
    add = np.einsum("nij,njk,nlk->nil", J, Cx, J)
    base = np.zeros_like(add) if cov_px is None else cov_px
    return base + np.nan_to_num(add)


def _resection(obs, model, boot):
    """Resection with self-calibration of ``model`` (a name or a start instance). A named model
    starts from the identification camera ``boot`` converted to its family over the markers'
    image region — it already predicts every marker to a fraction of the spacing — and, without
    one (identified points given), from the generic linear start, falling back to a bootstrap
    camera fitted to all points when that start ends in a broken fit."""
    from . import calibrate
    from .init import fit_model_to_rays
    from ..models import registry
    if not isinstance(model, str):
        return calibrate(obs, model)
    if boot is None:
        try:
            return calibrate(obs, model)
        except DegenerateError:
            boot = calibrate(obs, BOOTSTRAP_MODEL, force=True).model
    start = boot
    if boot.kind != model:      # the requested family fitted to the camera's rays at the markers
        q = np.concatenate([v.pixels for v in obs.views])
        d = boot.backproject(q)[:, :3]
        ok = np.all(np.isfinite(d), 1)
        c = boot.project(np.array([[0.0, 0.0, 1.0]]))[0]
        a = np.radians(1.0)
        f = float(np.linalg.norm(boot.project(np.array([[np.sin(a), 0.0, np.cos(a)]]))[0] - c) / a)
        start, _ = fit_model_to_rays(registry.get(model), obs.image_size, q[ok],
                                     d[ok] / np.linalg.norm(d[ok], axis=1, keepdims=True),
                                     centre=c, focal=f)
    return calibrate(obs, start)


# ------------------------------------------------------------------ the pipeline
def calibrate_stand(inputs, stand, model, *, mirrored: bool = False, method: str = "combined",
                    ff_options=None) -> StandResult:
    """Calibrate ``model`` (a registered name, ``NAME+ff`` for the free-function refinement, or a
    model instance — the camera type's nominal model — to start the resection from) from
    one or more single shots of ``stand`` (a :class:`~raycal.observations.Target` of kind
    ``points``). ``inputs``: images (arrays or paths) and/or :class:`Observations` of the stand
    (already identified points, e.g. from ``--save-observations``). All views share the
    intrinsics; each has its own pose."""
    from . import calibrate
    t0 = time.perf_counter()
    if stand.kind != "points" or stand.planar:
        raise InputError("stand calibration needs a 3-D point field (a raycal-stand/1 file)")
    from ..models.base import CameraModel
    if isinstance(model, CameraModel):          # a nominal camera: the resection starts from it
        name, ff, base_name = model.kind, False, model
    else:
        name = str(model)
        ff = name.endswith("+ff")
        base_name = name[:-3] if ff else name
    views, detected, identified, size, infos, boot = [], [], [], None, [], None
    for k, item in enumerate(inputs):
        if isinstance(item, Observations):
            for v in item.views:
                t = item.targets[v.target]
                if t.kind != "points":
                    raise InputError(f"observations view {v.image!r}: target {v.target!r} is not a "
                                     "3-D point field; stand calibration reads stand views only")
                missing = set(int(i) for i in v.ids) - set(int(i) for i in stand.ids)
                if missing:
                    raise InputError(f"observations view {v.image!r}: ids {sorted(missing)[:5]} are "
                                     f"not markers of stand {stand.name!r}")
                views.append(View(v.image, stand.name, v.ids, v.pixels, v.cov_px, dict(v.extra)))
                detected.append(len(v.ids))
                identified.append(len(v.ids))
            if size is not None and tuple(item.image_size) != size:
                raise InputError("all inputs must come from one camera (image sizes differ)")
            size = tuple(item.image_size)
            continue
        from ..detect import read_gray
        from ..detect.coded import measure_dots
        label = str(item) if not isinstance(item, np.ndarray) else f"image {k}"
        gray = read_gray(item) if not isinstance(item, np.ndarray) else item
        isize = (gray.shape[1], gray.shape[0])
        if size is not None and isize != size:
            raise InputError(f"{label}: image size {isize} differs from the other inputs' {size}")
        size = isize
        dots, cov = measure_dots(gray, method=method)
        if len(dots) < 8:
            raise DegenerateError(f"{label}: {len(dots)} markers found; check exposure and focus")
        ids, idres, info = identify(dots, stand, size, mirrored=mirrored, name=label)
        boot = boot if boot is not None else idres.model
        m = ids >= 0
        img_name = label if isinstance(item, np.ndarray) else __import__("os").path.basename(label)
        views.append(View(img_name, stand.name, ids[m], dots[m], cov[m], {}))
        detected.append(len(dots))
        identified.append(int(m.sum()))
        infos.append(info)
    if not views:
        raise InputError("stand calibration: no inputs")
    obs = Observations(size, {stand.name: stand}, views, "m", "raycal stand calibrate")
    # the stand's measured coordinates are uncertain: every point is weighted by the equivalent
    # image covariance, linearised with the identification camera at the nominal pose where there
    # is one (the weights need only first-order accuracy), else at a first resection
    def weighted(model, poses):
        vw = [View(v.image, v.target, v.ids, v.pixels,
                   equivalent_cov(model, stand, v.ids, poses[i], v.cov_px)
                   if np.all(np.isfinite(poses[i])) else v.cov_px, v.extra)
              for i, v in enumerate(obs.views)]
        return Observations(size, obs.targets, vw, "m", obs.source)
    if stand.extra.get("point_cov") is None:
        res = _resection(obs, base_name, boot)
    elif boot is not None:
        obs = weighted(boot, np.zeros((len(obs.views), 6)))
        res = _resection(obs, base_name, boot)
    else:
        res = _resection(obs, base_name, None)
        obs = weighted(res.model, res.poses)
        res = calibrate(obs, res.model)
    if ff:
        # where the model-error test finds systematic error, as on the board path
        # (freefunction.gate; its verdicts in info["free_function_gate"])
        from .freefunction import refine_if_systematic
        res.observations = obs
        res = refine_if_systematic(res, **(ff_options or {}))
    out = StandResult(res.model, res, obs, np.asarray(res.poses), res.pose_cov, detected, identified,
                      int(res.n_outliers), time.perf_counter() - t0,
                      {"model_name": name, "identification": infos})
    # the angular field the data cover: beyond it the model extrapolates (repeatability and
    # reports restrict themselves to it)
    q = np.concatenate([v.pixels for v in obs.views])
    d = res.model.backproject(q)[:, :3]
    cover = float(np.degrees(np.nanmax(np.arccos(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))))
    res.model.metadata = dict(res.model.metadata, stand=stand.name, alignment=out.alignment(0),
                              coverage_deg=cover, tool="raycal stand calibrate")
    return out

"""Generic calibration of the surface model from board views (issue 12) against truth and against
parametric models.

Sections (each selectable with ``--only``):

* ``fisheye``: thesis-fisheye190 (000 §5.1.3.1), 114 views, σ = 0.1 px, per seed: the central
  surface (the pipeline's start selection unless ``--init``) rays vs the truth (``raycal
  compare``: mean angle, in the start model's frame, and after the best rotation), beside
  kannala-brandt on the same data. Target ≤ 0.05° (thesis 0.162°, §5.3, d_d = 28). On the
  same calibrations: the true rays against the calibrated ones in the reduced 4-D line space
  (rank 2 for a central surface), mean squared Mahalanobis distance against its expectation
  (the rank). Each seed's calibrations are cached (``--cache``, default
  ``build/bench_cache/fisheye``): an interrupted study resumes, the checks re-run on them.
* ``conic``: thesis-conic-catadioptric (000 §5.1.3.2), 86 views, σ = 0.1 px: central=auto must
  choose the non-central surface; rays vs truth after aligning the camera frame by the board
  poses (the generic model's frame is a gauge; the thesis fixes it with plane 1), beside the best
  parametric start. Target: below 0.61° / 8.34 mm (thesis §5.3). Calibrated with
  ``mirror=true`` (the camera sees the world through one mirror; planar boards cannot tell a
  camera from its mirror image) and compared after a proper rigid alignment.
  On the same calibrations: the true rays against the calibrated ones in the reduced line
  space (directions only for a central surface: 2-D), mean squared Mahalanobis distance against
  its expectation (the dimension), and its mean over the seeds.
* ``conic-axial``: the same data, the non-central surface by the pipeline's axial path stage by
  stage (start, axial fit, surface from it with the tip rule), every stage cached per seed
  (``--cache DIR``: a run resumes), so that 86-view seeds can run in the background.
* ``real``: OCamCalib MiniOmni and KaidanOmni (``../shared/data`` corners if present, else the
  repository subset): all-points RMS (plain least squares on every corner) of the surface vs the
  parametric models, and the held-out RMS (even views → odd views, ``raycal evaluate``).
* ``mc``: Monte Carlo of the ray covariance over noise draws of one small scene (the test's,
  ``tests/test_surface_covariance_mc.py``), the covariance before (``ba.SANDWICH = False``) and
  after the fix: predicted vs empirical trace (the clean test; the per-seed truth comparison
  above has one draw of errors shared by all pixels).
* ``timing``: wall and CPU time and peak memory against the number of views (50/100/200/400,
  thesis-fisheye190 scene), surface vs kannala-brandt in the same run (each in a fresh process
  for the memory figure; CPU time is the less load-dependent ratio on a shared machine).

``python benchmarks/bench_calibrate_surface.py [--seeds N] [--only SECTION ...]``
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from raycal.analysis.compare import compare, compare_fields  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate.surface import ba  # noqa: E402
from raycal.geometry import so3  # noqa: E402
from raycal.sim import presets  # noqa: E402


def _rot_align(truth, model, grid=128):
    """Mean angle after the best rotation of the model's frame onto the truth's."""
    f = compare_fields(truth, model, grid=grid)
    dA = truth.backproject(f["pixels"])[:, :3]
    dB = model.backproject(f["pixels"])[:, :3]
    dA /= np.linalg.norm(dA, axis=1, keepdims=True)
    dB /= np.linalg.norm(dB, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(dB.T @ dA)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return float(np.degrees(np.arccos(np.clip(np.sum((dB @ R.T) * dA, 1), -1, 1))).mean()), R


def _pose_align(sim, res, rotation_only=False, mirror=False):
    """Rigid motion mapping the calibrated camera frame onto the true one, from all board corners
    in camera coordinates (estimated poses vs true poses). ``mirror``: allow a reflection
    (``det R = −1``): planar boards cannot tell a camera from its mirror image (the reflected
    rays and boards predict the same corners), and a camera looking through one mirror is
    left-handed where every central parametric start is right-handed."""
    A, B = [], []
    for i, v in enumerate(sim.observations.views):
        if not np.all(np.isfinite(res.poses[i])):
            continue
        X = sim.observations.object_points(v)
        A.append(so3.transform(res.poses[i, :3], res.poses[i, 3:], X))
        B.append(so3.transform(sim.poses[i, :3], sim.poses[i, 3:], X))
    A, B = np.concatenate(A), np.concatenate(B)
    ca, cb = (np.zeros(3), np.zeros(3)) if rotation_only else (A.mean(0), B.mean(0))
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, 1.0 if mirror else np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return R, cb - R @ ca


def compare_moved(truth, model, R, t, distance=10.0, grid=128, near=None, radius=16.0):
    """``raycal compare``'s mean angle / distance with the model's rays moved by ``X' = R X + t``
    (exact for any model: lines are moved, nothing is refitted); with ``near`` (pixels) only the
    grid pixels within ``radius`` px of one of them (the image area the boards covered, as the
    thesis evaluates)."""
    from raycal.analysis.compare import grid_pixels
    q = grid_pixels(truth.image_size, grid)
    if near is not None:
        from scipy.spatial import cKDTree
        q = q[cKDTree(np.asarray(near, float)).query(q)[0] <= radius]
    LA = truth.backproject(q)
    LB0 = model.backproject(q)
    dB0 = LB0[:, :3] / np.linalg.norm(LB0[:, :3], axis=-1, keepdims=True)
    pB0 = np.cross(dB0, LB0[:, 3:] / np.linalg.norm(LB0[:, :3], axis=-1, keepdims=True))
    dB1, pB1 = dB0 @ np.asarray(R).T, pB0 @ np.asarray(R).T + t       # any orthogonal R
    LB = np.concatenate([dB1, np.cross(pB1, dB1)], -1)
    ok = np.all(np.isfinite(LA), -1) & np.all(np.isfinite(LB), -1)
    LA, LB = LA[ok], LB[ok]
    nA = np.linalg.norm(LA[:, :3], axis=-1, keepdims=True)
    nB = np.linalg.norm(LB[:, :3], axis=-1, keepdims=True)
    dA, dB, mA, mB = LA[:, :3] / nA, LB[:, :3] / nB, LA[:, 3:] / nA, LB[:, 3:] / nB
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(dA, dB), axis=-1), np.sum(dA * dB, -1)))
    P = np.cross(dA, mA) + distance * dA
    dist = np.linalg.norm(np.cross(P, dB) - mB, axis=-1) * 1000.0
    # the thesis's positional error d_e (000 Fig. 4.2.1, L1756): the caustic centre P_c (the
    # point closest to all true rays) projected onto the true and the calibrated ray
    fA, fB = np.cross(dA, mA), np.cross(dB, mB)
    Pm = np.eye(3)[None] - dA[:, :, None] * dA[:, None, :]
    Pc = np.linalg.lstsq(Pm.sum(0), np.einsum("nij,nj->i", Pm, fA), rcond=None)[0]
    pA = fA + np.sum((Pc - fA) * dA, -1)[:, None] * dA
    pB = fB + np.sum((Pc - fB) * dB, -1)[:, None] * dB
    de = np.linalg.norm(pA - pB, axis=-1) * 1000.0
    return {"mean_deg": float(ang.mean()), "mean_mm": float(dist.mean()),
            "de_mm": float(de.mean()), "pixels": int(ok.sum())}


def _moved(model, R, t):
    return model.with_params(ba.transform_lines(model.ctrl, R, t).reshape(-1))


def _mahalanobis_d2(sim, model, poses, ref, n_pix=400, seed=0):
    """Squared Mahalanobis distances of the true rays from the calibrated ones at ``n_pix``
    observed corner pixels (a fixed random sample per seed), reduced 4-D line space
    (:func:`raycal.analysis.ray_mahalanobis.ray_mahalanobis`): a central surface's blocks have
    rank 2 (its rays pass through the origin), so the expectation is 2 per ray, not 4. Three
    gauges:

    * ``compare``: the model file's own frame against the truth's, as ``raycal compare truth
      model`` (no alignment) measures — the start model's frame, into which the surface is
      turned (:mod:`raycal.calibrate.surface.frame_gauge`): the gauge of the Done-when;
    * ``ref``: the one the adjustment fixes (the reference view's rotation), the truth rotated
      by ``R_est,ref R_true,refᵀ``: every pixel shares the reference rotation's error, so one
      calibration's mean is nearly one χ²₃ draw (it scatters by a factor of ~2 between seeds);
    * ``free``: the frame rotation removed (an S-transformation of the errors and of the joint
      covariance of the ``n_pix`` rays), expectation still the rank.
    """
    from raycal.analysis.ray_mahalanobis import ray_mahalanobis
    Ra = so3.exp(poses[ref, :3]) @ so3.exp(sim.poses[ref, :3]).T
    q = np.concatenate([v.pixels for v in sim.observations.views])
    rng = np.random.default_rng(seed)
    q = q[rng.choice(len(q), n_pix, replace=False)]
    out = {}
    for g in ("compare", "ref", "free"):
        r = ray_mahalanobis(sim.camera, model, q, R=np.eye(3) if g == "compare" else Ra,
                            gauge="free" if g == "free" else "reference")
        out.update({f"maha_{g}_mean_d2": r["mean_d2"], f"maha_{g}_expected": r["expected"],
                    f"maha_{g}_ratio": r["ratio"], f"maha_{g}_median_d2": float(np.median(r["d2"])),
                    f"maha_{g}_rank_min": int(r["rank"].min()),
                    f"maha_{g}_outside_max": float(r["outside"].max()),
                    f"maha_{g}_dropped": r["dropped"]})
    return out


def covariance_mc(draws=24, views=8, control=8, sandwich=True, seed=3):
    """Monte Carlo over noise draws of one scene (the test's, larger at will): the truth is a
    surface (corners projected through it), each draw adds σ = 0.1 px and adjusts from the truth;
    predicted vs empirical trace of the direction covariance at 100 observed pixels, split into
    pixels whose support holds a regularised control point and the others, and the poses'
    translations. ``sandwich``: :data:`ba.SANDWICH` (False: the covariance before the fix)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_surface_covariance_mc import _truth_problem
    from threadpoolctl import threadpool_limits
    ba.SANDWICH = bool(sandwich)
    surf, base, R0, t0 = _truth_problem(views=views, control=(control, control), seed=seed)
    ref = int(np.argmax([len(b[1]) for b in base]))
    rng = np.random.default_rng(0)
    qe = np.concatenate([b[1] for b in base])
    qe = qe[rng.choice(len(qe), 100, replace=False)]
    dt = surf.backproject(qe)[:, :3]
    dt /= np.linalg.norm(dt, axis=1, keepdims=True)
    B = np.stack([np.linalg.svd(x[None, :])[2][1:] for x in dt])
    err, pred, te, tp = [], [], [], []
    for _ in range(draws):
        views_ = [(X, q + rng.normal(0.0, 0.1, q.shape), None) for X, q in base]
        prob = ba.SurfaceBA(surf, views_, R0, t0, central=True, ref_view=ref)
        out = ba.adjust(prob, loss="linear", reject=False)
        m = surf.with_params(out.ctrl.reshape(-1))
        m.covariance = out.ctrl_cov
        with threadpool_limits(1, user_api="blas"):
            L, C = m.backproject_cov(qe)
        d = L[:, :3] / np.linalg.norm(L[:, :3], axis=1, keepdims=True)
        err.append(np.einsum("nij,nj->ni", B, d - dt))
        pred.append(np.trace(B @ C[:, :3, :3] @ np.swapaxes(B, 1, 2), axis1=1, axis2=2))
        te.append(out.t - t0)
        tp.append(np.trace(out.pose_cov[:, 3:, 3:], axis1=1, axis2=2))
    err, pred = np.array(err), np.mean(pred, 0)
    emp = np.sum(err ** 2, 2).mean(0)
    uv = surf.to_uv(qe)
    idx, w = surf.surface().weights(uv[:, 0], uv[:, 1])
    touch = (prob.regularised.ravel()[idx] & (w > 1e-3)).any(1)
    te = np.array(te)
    row = dict(sandwich=bool(sandwich), draws=draws, views=views, control=f"{control}x{control}",
               regularised=int(prob.regularised.sum()), ratio=float(pred.sum() / emp.sum()),
               ratio_data_only=float(pred[~touch].sum() / emp[~touch].sum()),
               ratio_prior_touched=float(pred[touch].sum() / emp[touch].sum()),
               pixels_prior_touched=int(touch.sum()),
               pose_t_ratio=float(np.mean(tp, 0)[np.arange(len(t0)) != ref].sum()
                                  / np.sum(te ** 2, 2).mean(0)[np.arange(len(t0)) != ref].sum()))
    ba.SANDWICH = True
    print(json.dumps(row), flush=True)
    return row


#: version of the per-seed evaluation cached beside the calibrations (bump when it changes)
EVAL_VERSION = 2


def _fisheye_seed(s, views, init, cache):
    """One seed's calibrations (kannala-brandt and the surface, ``central=true``), cached in
    ``cache`` (``seed{s}.json`` with the figures, the two model files beside it): a study
    interrupted by the machine's load resumes where it stopped, and the covariance checks can be
    re-run on the same calibrations. Returns ``(row, sim, surface model, poses, ref_view)``."""
    from raycal.io import modelfile
    sim = presets.simulate("thesis-fisheye190", views=views, noise=0.1, seed=s)
    tag = f"seed{s}_v{views}_{(init or 'default').replace(',', '+')}"
    fj, fk, fs = (Path(cache) / f"{tag}{x}" for x in (".json", "_kb.json", "_surface.json"))
    if fj.exists() and fk.exists() and fs.exists():
        d = json.loads(fj.read_text())
        return d["row"], sim, modelfile.load(fk), modelfile.load(fs), np.array(d["poses"]), \
            int(d["reference_view"])
    t0 = time.time()
    kb = calibrate(sim.observations, "kannala-brandt")
    tk = time.time() - t0
    cfg = {"central": "true"}
    if init is not None:
        cfg["init"] = init
    t0 = time.time()
    su = calibrate(sim.observations, "surface", config=cfg)
    ts = time.time() - t0
    start = su.info["start"]
    row = dict(seed=s, kb_rms=kb.rms_px, surf_rms=su.rms_px,
               control=su.model.metadata["control"],
               regularised=su.model.metadata["regularised_control_points"],
               start=su.model.metadata["start_model"],
               chosen_by=start[0].get("chosen_by"),
               start_cv={r["model"]: [r.get("cv_score_px"), r.get("surface_cv_score_px")]
                         for r in start},
               t_kb=tk, t_surf=ts)
    Path(cache).mkdir(parents=True, exist_ok=True)
    modelfile.save(kb.model, fk)
    modelfile.save(su.model, fs)
    fj.write_text(json.dumps({"row": row, "poses": su.poses.tolist(),
                              "reference_view": int(su.info["reference_view"])}))
    return row, sim, kb.model, su.model, su.poses, int(su.info["reference_view"])


def fisheye(seeds, views=114, seed0=0, init=None, cache=None):
    """Per seed: kannala-brandt and the default surface pipeline (``central=true``; the start
    chosen by the pipeline's cross-validation unless ``init`` is given) on the same data, rays
    vs truth (``raycal compare``, and after the best frame rotation), and the surface's
    Mahalanobis check on the same calibration (:func:`_mahalanobis_d2`)."""
    rows = []
    cache = cache or ROOT / "build" / "bench_cache" / "fisheye"
    for s in range(seed0, seed0 + seeds):
        row, sim, kbm, sm, poses, ref = _fisheye_seed(s, views, init, cache)
        fe = Path(cache) / f"seed{s}_v{views}_{(init or 'default').replace(',', '+')}_eval.json"
        ev = json.loads(fe.read_text()) if fe.exists() else {}
        if ev.get("version") != EVAL_VERSION:
            ck, cs = compare(sim.camera, kbm), compare(sim.camera, sm)
            rot, _ = _rot_align(sim.camera, sm)
            rot_kb, _ = _rot_align(sim.camera, kbm)
            mh = _mahalanobis_d2(sim, sm, poses, ref, seed=s)
            ev = dict(version=EVAL_VERSION, kb_deg=ck["mean_deg"], kb_mm=ck["mean_mm"],
                      kb_rot_deg=rot_kb, surf_deg=cs["mean_deg"], surf_mm=cs["mean_mm"],
                      surf_rot_deg=rot, **mh)
            fe.write_text(json.dumps(ev))
        row = dict(row, **{k: v for k, v in ev.items() if k != "version"})
        rows.append(row)
        print(json.dumps(row), flush=True)
    if rows:
        a = np.array([x["surf_deg"] for x in rows])
        summ = {"summary": "fisheye", "seeds": len(rows),
                "surf_deg_max": float(a.max()), "surf_deg_mean": float(a.mean()),
                "kb_deg_mean": float(np.mean([x["kb_deg"] for x in rows])),
                "seeds_within_0.05": int((a <= 0.05).sum())}
        for g in ("compare", "ref", "free"):
            r = np.array([x[f"maha_{g}_ratio"] for x in rows])
            summ[f"maha_{g}_ratio_mean"] = float(r.mean())
            summ[f"maha_{g}_ratio_se"] = float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 \
                else None
        print(json.dumps(summ), flush=True)
    return rows


#: the thesis's figures for this camera (000 §5.3, L3126: d_d = 28, 29×20 control points)
THESIS_CONIC_DEG, THESIS_CONIC_MM = 0.61, 8.34


def _print_summary(kind, rows):
    """One JSON line: seeds run, how many beat the thesis, the worst angle and d_e."""
    if rows:
        print(json.dumps({"summary": kind, "seeds": len(rows),
                          "beats_thesis": int(sum(r["beats_thesis"] for r in rows)),
                          "deg_max": max(r["surf_deg"] for r in rows),
                          "de_mm_max": max(r["surf_de_mm"] for r in rows)}), flush=True)


def conic(seeds, views=86, seed0=0, init=None, mirror=True):
    """Per seed: the default surface pipeline (``central=auto``) with ``mirror=true`` — planar
    boards fix a camera only up to a reflection and this camera sees the world through one
    mirror, which its user knows — rays vs truth after the rigid (proper) motion that maps the
    calibrated camera frame onto the true one (from the board poses). The mirror-allowed
    alignment (best orthogonal map) is recorded beside it as a check: with ``mirror=true`` it
    must be the proper one (det +1)."""
    rows = []
    for s in range(seed0, seed0 + seeds):
        sim = presets.simulate("thesis-conic-catadioptric", views=views, noise=0.1, seed=s)
        cfg = {"mirror": "true" if mirror else "false"}
        if init is not None:
            cfg["init"] = init
        t0 = time.time()
        # kept when broken (the default refuses it): the row records why, and it does not count
        su = calibrate(sim.observations, "surface", config=cfg, force=True)
        ts = time.time() - t0
        R, t = _pose_align(sim, su)
        qd = np.concatenate([v.pixels for v in sim.observations.views])
        cs = compare_moved(sim.camera, su.model, R, t, near=qd)
        Rm, tm = _pose_align(sim, su, mirror=True)
        cm = compare_moved(sim.camera, su.model, Rm, tm, near=qd)
        start = su.info["start"]
        best = min((x for x in start if "rms_px" in x), key=lambda x: x["rms_px"])
        ncs = su.info.get("noncentral_start") or {}
        rows.append(dict(seed=s, views=views, central=su.model.metadata["central"],
                         start=su.model.metadata["start_model"],
                         noncentral_from=(ncs.get("candidates") or [None])[ncs.get("chosen", 0)]
                         if ncs else None,
                         surf_deg=cs["mean_deg"], surf_de_mm=cs["de_mm"],
                         surf_mm_at_10m=cs["mean_mm"], surf_rms=su.rms_px,
                         pixels=cs["pixels"], tip_mask=su.model.metadata.get("tip_mask"),
                         mirror_det=float(np.linalg.det(Rm)), surf_mirror_deg=cm["mean_deg"],
                         surf_mirror_de_mm=cm["de_mm"],
                         fit_failure=su.fit_failure,
                         candidates=ncs or None, central_test=su.info.get("central_test"),
                         beats_thesis=bool(not su.model.metadata["central"] and not su.fit_failure
                                           and cs["mean_deg"] < THESIS_CONIC_DEG
                                           and cs["de_mm"] < THESIS_CONIC_MM),
                         param=best["model"], param_rms=best["rms_px"],
                         control=su.model.metadata["control"], t_surf=ts))
        print(json.dumps(rows[-1]), flush=True)
    _print_summary("conic", rows)
    return rows


def _conic_views(obs, start):
    """The views the start posed, in board-plane frames (the surface pipeline's layout)."""
    from raycal.calibrate.init import plane_frame
    vs, R0, t0, use = [], [], [], []
    for i, v in enumerate(obs.views):
        if not np.all(np.isfinite(start.poses[i])):
            continue
        o, Q, *_ = plane_frame(obs.targets[v.target].points)
        X = obs.object_points(v)
        R = so3.exp(start.poses[i, :3])
        vs.append(((X - o) @ Q[:, :2], np.asarray(v.pixels, float), v.cov_px))
        R0.append(R @ Q)
        t0.append(R @ o + start.poses[i, 3:])
        use.append(i)
    return vs, np.array(R0), np.array(t0), use


def _cached(path, make):
    """``make()``'s result pickled at ``path`` (written atomically: a killed run resumes)."""
    import pickle
    if path.exists():
        return pickle.loads(path.read_bytes())
    obj = make()
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(obj))
    os.replace(tmp, path)
    return obj


def conic_axial(seeds, views=86, seed0=0, cache=None):
    """The conic's non-central surface by the pipeline's axial path, stage by stage, each stage
    cached per seed in ``cache`` (a run resumes where it stopped): (1) the scaramuzza start
    (``force``: a central model of this camera is a broken fit), (2) the axial fit from it
    (:func:`raycal.calibrate.surface.axial.fit_axial`), (3) the non-central surface adjusted
    from it on the density-rule grid (:func:`raycal.calibrate.surface.adjust_from_axial`, tip
    rule of :mod:`raycal.calibrate.surface.tip`), reported as its mirror image (the camera sees
    the world through one mirror: ``mirror=true``). Rays vs truth after the proper rigid motion
    from the board poses, over the grid pixels within 16 px of a corner outside the tip mask
    (the thesis masks the tip): mean angle, the thesis's d_e (caustic centre projected onto both
    rays, 000 L1756; its 8.34 mm) and the distance at 10 m (``raycal compare``'s mm)."""
    from types import SimpleNamespace

    from raycal.calibrate.init import plane_frame
    from raycal.calibrate.surface import adjust_from_axial, parse_config
    from raycal.calibrate.surface.axial import fit_axial
    from raycal.calibrate.surface.grid import choose_grid
    from raycal.io import modelfile
    from raycal.models.surface import SurfaceModel
    cache = Path(cache or ROOT / "build" / "bench_conic")
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for s in range(seed0, seed0 + seeds):
        done = cache / f"surface_{views}_{s}.json"
        if done.exists():
            rows.append(json.loads(done.read_text()))
            print(json.dumps(rows[-1]), flush=True)
            continue
        sim = presets.simulate("thesis-conic-catadioptric", views=views, noise=0.1, seed=s)
        obs = sim.observations

        def start_():
            t0_ = time.time()
            r = calibrate(obs, "scaramuzza", force=True)
            r.observations = None
            return {"result": r, "seconds": time.time() - t0_}
        st = _cached(cache / f"start_scaramuzza_{views}_{s}.pkl", start_)
        start = st["result"]
        vs, R0, t0, use = _conic_views(obs, start)

        def axial_():
            t0_ = time.time()
            fit = fit_axial(vs, start.model, R0, t0, obs.image_size)
            return {"fit": fit, "use": use, "seconds": time.time() - t0_}
        ax = _cached(cache / f"axial_{views}_{s}.pkl", axial_)
        rays, Ra, ta, info = ax["fit"]
        q = np.concatenate([v[1] for v in vs])
        vi = np.repeat(np.arange(len(vs)), [len(v[1]) for v in vs])
        region, (nv, nu), gst = choose_grid(q, obs.image_size, view=vi)
        x0, y0, x1, y1 = region
        dd = min((x1 - x0) / (2 * (nu - 1)), (y1 - y0) / (2 * (nv - 1)))
        surf0 = SurfaceModel.from_model(start.model, region=region, spacing=max(dd, 2.0),
                                        control=(nv, nu), mask_step=2.0)
        ref = int(np.argmax([len(v[1]) for v in vs]))
        t1 = time.time()
        _, prob, out, sa, info = adjust_from_axial(rays, Ra, ta, dict(info), vs, surf0,
                                                   obs.image_size, ref, parse_config({}))
        t_ba = time.time() - t1
        out = ba.mirror_frame(out)
        model = SurfaceModel(out.ctrl.reshape(-1), obs.image_size, config=dict(sa.config),
                             mask=sa.mask)
        modelfile.save(model, cache / f"surface_{views}_{s}.model.json")
        poses = np.full((len(obs.views), 6), np.nan)
        for k, i in enumerate(use):
            o, Q, *_ = plane_frame(obs.targets[obs.views[i].target].points)
            R = out.R[k] @ Q.T
            poses[i] = np.concatenate([so3.log(R), out.t[k] - R @ o])
        R, t = _pose_align(sim, SimpleNamespace(poses=poses))
        tipm = info["tip"]
        qd = q[np.hypot(*(q - rays.c).T) >= tipm["mask_radius_px"]]
        cs = compare_moved(sim.camera, model, R, t, near=qd)
        inl = np.concatenate(out.inliers)
        rr = np.concatenate(out.residuals)[inl]
        rows.append(dict(seed=s, views=views, central=False, axial_rms_px=info["rms_px"],
                         surf_rms_px=float(np.sqrt(np.mean(np.sum(rr ** 2, 1)))),
                         inliers=int(inl.sum()), corners=len(q),
                         corners_masked=tipm.get("representation", {}).get("corners_masked"),
                         mask_radius_px=tipm["mask_radius_px"],
                         rule_met=tipm.get("representation", {}).get("met"),
                         surf_deg=cs["mean_deg"], surf_de_mm=cs["de_mm"],
                         surf_mm_at_10m=cs["mean_mm"], pixels=cs["pixels"],
                         det=float(np.linalg.det(R)), control=f"{nu}x{nv}",
                         beats_thesis=bool(cs["mean_deg"] < THESIS_CONIC_DEG
                                           and cs["de_mm"] < THESIS_CONIC_MM),
                         t_start=st["seconds"], t_axial=ax["seconds"], t_surface=t_ba))
        done.write_text(json.dumps(rows[-1]))
        print(json.dumps(rows[-1]), flush=True)
    _print_summary("conic-axial", rows)
    return rows


def _real_obs(name):
    from raycal import observations
    full = ROOT.parent / "shared" / "data" / "ocamcalib" / name / "urban_subpixel.obs.json"
    sub = ROOT / "tests" / "data" / "real" / "ocamcalib" / name / "urban_subpixel.obs.json"
    return observations.load(full if full.exists() else sub), (full if full.exists() else sub)


def real():
    from raycal.analysis.evaluate import evaluate
    rows = []
    for name in ("MiniOmni", "KaidanOmni"):
        obs, path = _real_obs(name)
        ev = [i for i in range(len(obs.views)) if i % 2 == 0]
        od = [i for i in range(len(obs.views)) if i % 2 == 1]
        tr, te = obs.subset(ev), obs.subset(od)
        for model in ("surface", "kannala-brandt", "mei", "scaramuzza"):
            t0 = time.time()
            try:
                a = calibrate(obs, model, loss="linear", reject=False)
                h = calibrate(tr, model)
                ev = evaluate(h.model, te)
                ho = ev["rms_px"]
                row = dict(camera=name, model=model, all_points_rms=a.rms_px, heldout_rms=ho,
                           heldout_points=ev["points"], heldout_unprojectable=ev["unprojectable"],
                           seconds=time.time() - t0, file=str(path.relative_to(ROOT.parent)))
                if model == "surface":
                    row.update(central=a.model.metadata["central"],
                               control=a.model.metadata["control"],
                               start=a.model.metadata["start_model"],
                               heldout_central=h.model.metadata["central"],
                               heldout_control=h.model.metadata["control"],
                               heldout_start=h.model.metadata["start_model"],
                               heldout_chosen_by=h.info["start"][0].get("chosen_by"),
                               heldout_start_cv={r["model"]: [r.get("cv_score_px"),
                                                              r.get("surface_cv_score_px")]
                                                 for r in h.info["start"]},
                               heldout_prior=h.info["prior_toward_start"])
            except Exception as e:          # noqa: BLE001 - recorded in the table
                row = dict(camera=name, model=model, error=f"{type(e).__name__}: {e}"[:120])
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def _timing_child(model, views):
    sim = presets.simulate("thesis-fisheye190", views=views, noise=0.1, seed=7)
    t0, c0 = time.time(), time.process_time()
    cfg = {"central": "true"} if model == "surface" else None
    res = calibrate(sim.observations, model, config=cfg)
    dt, dc = time.time() - t0, time.process_time() - c0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    row = {"model": model, "views": views, "seconds": dt, "cpu_seconds": dc, "peak_mb": peak,
           "rms_px": res.rms_px}
    if model == "surface":
        row.update(start=res.model.metadata["start_model"],
                   control=res.model.metadata["control"],
                   cv_skipped=[r["model"] for r in res.info["start"]
                               if "skipped" in (r.get("cv") or {})])
    print(json.dumps(row))


def timing(view_counts=(50, 100, 200, 400)):
    rows = []
    for v in view_counts:
        row = {"views": v}
        for model in ("kannala-brandt", "surface"):
            p = subprocess.run([sys.executable, __file__, "--child", model, str(v)],
                               capture_output=True, text=True, env=dict(os.environ))
            out = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
            if p.returncode or not out:
                row[model] = {"error": p.stderr.strip().splitlines()[-1:]}
            else:
                row[model] = json.loads(out[-1])
        if all("cpu_seconds" in row.get(m, {}) for m in ("kannala-brandt", "surface")):
            row["ratio_wall"] = row["surface"]["seconds"] / row["kannala-brandt"]["seconds"]
            row["ratio_cpu"] = row["surface"]["cpu_seconds"] / row["kannala-brandt"]["cpu_seconds"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--only", nargs="*", default=["fisheye", "conic", "real", "timing"])
    ap.add_argument("--views", type=int, nargs="*", default=[50, 100, 200, 400])
    ap.add_argument("--child", nargs=2)
    ap.add_argument("--draws", type=int, default=24, help="Monte Carlo draws of the mc section")
    ap.add_argument("--seed0", type=int, default=0, help="first seed (to split a study)")
    ap.add_argument("--conic-views", type=int, default=86)
    ap.add_argument("--cache", default=None,
                    help="per-seed cache directory (fisheye: default build/bench_cache/fisheye; "
                         "conic-axial: default build/bench_conic)")
    ap.add_argument("--init", default=None, help="surface start models (default: the pipeline's)")
    ap.add_argument("--no-mirror", action="store_true",
                    help="conic: calibrate without mirror=true (the reflected image results)")
    a = ap.parse_args()
    if a.child:
        _timing_child(a.child[0], int(a.child[1]))
        return
    print(f"# {time.strftime('%Y-%m-%d', time.gmtime())} · {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()} · "
          f"command: python benchmarks/bench_calibrate_surface.py {' '.join(sys.argv[1:])}")
    out = {}
    if "fisheye" in a.only:
        out["fisheye"] = fisheye(a.seeds, seed0=a.seed0, init=a.init, cache=a.cache)
    if "conic" in a.only:
        out["conic"] = conic(a.seeds, seed0=a.seed0, views=a.conic_views, init=a.init,
                            mirror=not a.no_mirror)
    if "conic-axial" in a.only:
        out["conic-axial"] = conic_axial(a.seeds, seed0=a.seed0, views=a.conic_views,
                                         cache=a.cache)
    if "real" in a.only:
        out["real"] = real()
    if "mc" in a.only:
        out["mc"] = [covariance_mc(draws=a.draws, sandwich=sw) for sw in (False, True)]
    if "timing" in a.only:
        out["timing"] = timing(a.views)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
